"""Layout facts of the Megarena absolute coded target: bit sequences and dot presence.

The layout follows the format facts of André et al., "Sensing one nanometer over ten
centimeters", IEEE/ASME Trans. Mechatronics 25 (2020), https://doi.org/10.1109/TMECH.2020.2965211:
a maximal-length binary sequence spread over every third line of a dot lattice, the same
sequence on rows and columns, and the dots ``(3k, 3l)`` left out to mark the orientation.
"""

from __future__ import annotations

from functools import cache

import numpy as np

__all__ = [
    "CODE_DEPTHS",
    "LFSR_TAPS",
    "check_depth",
    "code_bits",
    "dot_present",
    "line_sequence",
    "n_lines",
]

#: Tap indices (bit 0 is the newest bit) of the Fibonacci LFSR for each code depth.
LFSR_TAPS: dict[int, tuple[int, ...]] = {
    4: (0, 3),
    5: (1, 4),
    6: (0, 5),
    7: (2, 6),
    8: (0, 1, 6, 7),
    9: (3, 8),
    10: (6, 9),
    11: (1, 10),
    12: (0, 1, 7, 11),
}

#: Supported code depths ``n``.
CODE_DEPTHS = tuple(sorted(LFSR_TAPS))


def check_depth(code_depth: int) -> int:
    """A code depth as an ``int``, checked.

    Parameters
    ----------
    code_depth : int
        Code depth ``n``: bits per window of the code, 4..12.

    Returns
    -------
    int
        ``code_depth``.

    Raises
    ------
    ValueError
        Not an integer, or outside 4..12.
    """
    if isinstance(code_depth, bool) or int(code_depth) != code_depth:
        raise ValueError(f"code_depth must be an integer in 4..12 (got {code_depth!r})")
    n = int(code_depth)
    if n not in LFSR_TAPS:
        raise ValueError(f"code_depth must be in 4..12 (got {n})")
    return n


@cache
def _code_bits_cached(n: int) -> np.ndarray:
    taps = LFSR_TAPS[n]
    mask = (1 << n) - 1
    state = mask  # all ones
    bits = [1] * (n - 1) + [1]  # n-1 leading ones, then b_0 = 1 (newest bit of the start)
    for _ in range(2**n - 2):
        b = 0
        for t in taps:
            b ^= (state >> t) & 1
        state = ((state << 1) & mask) | b
        bits.append(b)
    out = np.array(bits, dtype=np.uint8)
    out.setflags(write=False)
    return out


def code_bits(code_depth: int) -> np.ndarray:
    """Coding bits ``B`` of depth ``n``: ``K = 2**n + n - 2`` bits, all n-bit windows distinct.

    Parameters
    ----------
    code_depth : int
        Code depth ``n`` in 4..12.

    Returns
    -------
    numpy.ndarray of uint8, shape (K,), read-only.

    Examples
    --------
    >>> "".join(map(str, code_bits(4)))
    '111101011001000111'
    """
    return _code_bits_cached(check_depth(code_depth))


@cache
def _line_sequence_cached(n: int) -> np.ndarray:
    bits = _code_bits_cached(n)
    seq = np.ones(3 * bits.size, dtype=np.uint8)
    seq[1::3] = bits
    seq.setflags(write=False)
    return seq


def line_sequence(code_depth: int) -> np.ndarray:
    """Line sequence ``S`` of the target's rows (and columns): ``S[3k] = S[3k+2] = 1``,
    ``S[3k+1] = B[k]`` with ``B`` the :func:`code_bits`.

    Parameters
    ----------
    code_depth : int
        Code depth ``n`` in 4..12.

    Returns
    -------
    numpy.ndarray of uint8, shape (3K,), read-only.

    Examples
    --------
    >>> line_sequence(4).size
    54
    """
    return _line_sequence_cached(check_depth(code_depth))


def n_lines(code_depth: int) -> int:
    """Number of lattice lines (rows, and columns) of the full target: ``3K``.

    Parameters
    ----------
    code_depth : int
        Code depth ``n`` in 4..12.

    Returns
    -------
    int
        ``3 (2**n + n - 2)``.

    Examples
    --------
    >>> n_lines(12)
    12318
    """
    n = check_depth(code_depth)
    return 3 * (2**n + n - 2)


def dot_present(code_depth: int, i, j) -> np.ndarray:
    """Whether dot ``(i, j)`` (row ``i``, column ``j``) exists on the target.

    Vectorised over broadcastable integer arrays; indices outside the target
    (``< 0`` or ``>= 3K``) have no dot. Only the 1-D line sequence is materialised, so a
    query anywhere on a 12-bit target (12318 x 12318 sites) costs the same as near the origin.

    Parameters
    ----------
    code_depth : int
        Code depth ``n`` in 4..12.
    i, j : array_like of int
        Row and column indices of the dots (broadcastable).

    Returns
    -------
    numpy.ndarray of bool
        The broadcast shape of ``i`` and ``j``.

    Raises
    ------
    ValueError
        Non-integer indices.

    Examples
    --------
    >>> dot_present(4, [0, 0, 1], [0, 1, 1]).tolist()
    [False, True, True]
    """
    seq = line_sequence(code_depth)
    i = np.asarray(i)
    j = np.asarray(j)
    if not (np.issubdtype(i.dtype, np.integer) and np.issubdtype(j.dtype, np.integer)):
        raise ValueError("dot indices i, j must be integer arrays")
    n = seq.size
    inside = (i >= 0) & (i < n) & (j >= 0) & (j < n)
    ic = np.clip(i, 0, n - 1)
    jc = np.clip(j, 0, n - 1)
    on = (seq[ic] == 1) & (seq[jc] == 1) & ~((ic % 3 == 0) & (jc % 3 == 0))
    return inside & on
