"""Decoding the Megarena code from the cells read: orientation, bits, absolute indices.

1. The 3x3 super-cell (always-missing dots ``(3k, 3l)``, coding lines ``3k+1``) gives, per
   lattice axis, the residue of the lines and the direction in which the index grows, hence
   the orientation over the full turn (right-handed, never mirrored): a first guess from
   the mean presence per residue class, for which the scores are renormalised.
2. The scores of the cells whose state that guess fixes (present dots, missing marks) give
   a score model: a level and a spread per state, and a share of outliers
   (:class:`CellModel`).
3. Every position of the code -- the 36 orientation hypotheses times the offsets of the
   code along each axis -- gets its likelihood from all the cells read; each coding line
   contributes the log-likelihood ratio of its crossings, robust to a few bad ones. The
   decoded position is the most likely; ``p_wrong``, the posterior probability of all the
   others together (uniform prior), must not exceed ``max_p_wrong``
   (:func:`posterior`). Otherwise :class:`~phasepose.DecodingError` is raised with the
   figure and its most likely cause.
4. The hard bit figures (readable bits, bit errors, margin) are reported beside it; too
   many bit errors at the decoded position mean that the image does not show this code
   (wrong depth, another target), and refuse too.

The format is described in ``docs/megarena.md``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from .._errors import DecodingError
from .cells import Cells, renormalise

__all__ = [
    "DEFAULT_MAX_P_WRONG",
    "MAX_SUPER_CELL_MISFIT",
    "AxisDecode",
    "AxisEvidence",
    "CellModel",
    "Decoded",
    "Posterior",
    "cell_model",
    "code_evidence",
    "decode_cells",
    "hard_figures",
    "line_bits",
    "orientation",
    "posterior",
    "rival_share",
    "soft_decode",
    "super_cell_fit",
]

log = logging.getLogger(__name__)

# Presence score thresholds: a line is a 1 above, a 0 below; between them it is erased.
_BIT_HIGH, _BIT_LOW = 0.7, 0.3
# Cells needed on a coding line (its always-present crossings) to read its bit.
_MIN_LINE_CELLS = 3
# Quarter turns of the pattern in the fit frame, by the index directions (d1, d2).
_QUADRANTS = {(1, 1): 0, (-1, 1): 1, (-1, -1): 2, (1, -1): 3}


def _class_table(cells: Cells) -> np.ndarray:
    """Mean presence score per residue class (m1 mod 3, m2 mod 3); NaN for a class unread."""
    k = ((cells.m1 % 3)[None, :] * 3 + (cells.m2 % 3)[:, None]).ravel()
    v = cells.score.ravel()
    ok = np.isfinite(v)
    n = np.bincount(k[ok], minlength=9).astype(float)
    tot = np.bincount(k[ok], weights=v[ok], minlength=9)
    T = np.full(9, np.nan)
    np.divide(tot, n, out=T, where=n > 0)
    return T.reshape(3, 3)


def super_cell_fit(cells: Cells) -> tuple[float, tuple[int, int, int, int]]:
    """How well the cells follow the 3x3 super-cell, and its best orientation.

    Pattern class of fit index ``m`` along an axis: ``((m - r) d) mod 3``; class 0 lines
    hold the always-missing dots, class 1 lines the bits. Expected mean presence:
    (0,0) -> 0; classes in {0,2}^2 otherwise -> 1; (1, {0,2}) -> p1; ({0,2}, 1) -> p2;
    (1,1) -> p1 p2, with p the share of 1-bits in view.

    Parameters
    ----------
    cells : Cells

    Returns
    -------
    misfit : float
        RMS difference between the mean presence per residue class and its expectation,
        for the best orientation (presence scores: 0 missing, 1 present); NaN when a class
        of cells is unread.
    orientation : (int, int, int, int)
        ``(r1, r2, d1, d2)``: residues 0..2 and directions +-1 (ties: the first of the
        nested loops over r1, r2, d1, d2).
    """
    T = _class_table(cells)
    if not np.isfinite(T).all():
        return math.nan, (0, 0, 1, 1)
    # The 36 hypotheses (r1, r2, d1, d2) at once, in the order of the nested loops r1, r2, d1,
    # d2 (ties keep that order): the class of table entry [a, b] is (c1[a], c2[b]).
    r1, r2, d1, d2 = (g.ravel() for g in np.meshgrid(range(3), range(3), (1, -1), (1, -1), indexing="ij"))
    base = np.arange(3)
    C1 = (((base[None, :] - r1[:, None]) * d1[:, None]) % 3)[:, :, None]  # (36, 3, 1)
    C2 = (((base[None, :] - r2[:, None]) * d2[:, None]) % 3)[:, None, :]  # (36, 1, 3)
    sel1 = (C1 == 1) & (C2 != 1)  # two entries each
    sel2 = (C2 == 1) & (C1 != 1)
    p1 = np.clip(np.where(sel1, T, 0.0).sum(axis=(1, 2)) / 2.0, 0, 1)
    p2 = np.clip(np.where(sel2, T, 0.0).sum(axis=(1, 2)) / 2.0, 0, 1)
    E = np.where((C1 == 0) & (C2 == 0), 0.0, 1.0)
    E = np.where(sel1, p1[:, None, None], E)
    E = np.where(sel2, p2[:, None, None], E)
    E = np.where((C1 == 1) & (C2 == 1), (p1 * p2)[:, None, None], E)
    misfit = ((T[None] - E) ** 2).reshape(36, 9).sum(axis=1)
    i = int(np.argsort(misfit, kind="stable")[0])
    return math.sqrt(float(misfit[i]) / 9), (int(r1[i]), int(r2[i]), int(d1[i]), int(d2[i]))


#: Largest super-cell misfit (:func:`super_cell_fit`) of cells that are read as the code.
MAX_SUPER_CELL_MISFIT = 0.2


def orientation(cells: Cells) -> tuple[int, int, int, int]:
    """Residues ``r`` and index directions ``d`` per axis, ``(r1, r2, d1, d2)``, from the
    super-cell pattern (:func:`super_cell_fit`).

    Parameters
    ----------
    cells : Cells

    Returns
    -------
    (int, int, int, int)
        ``(r1, r2, d1, d2)``: residues 0..2 and directions +-1.

    Raises
    ------
    DecodingError
        A class of cells unread, or a table that does not fit the super-cell. (Two
        orientations that fit about as well are left to :func:`posterior`, which weighs them.)
    """
    rms, h = super_cell_fit(cells)
    if math.isnan(rms):
        raise DecodingError("too few lattice cells in view to see the 3x3 super-cell of the code")
    if rms > MAX_SUPER_CELL_MISFIT:
        raise DecodingError(
            f"the dots do not follow the Megarena 3x3 super-cell (misfit {rms:.2f}); inverted contrast, "
            "a different target or too much blur"
        )
    return h


def line_bits(cells: Cells, axis: int, r_a: int, d_a: int, r_b: int, d_b: int):
    """Bits of the coding lines along ``axis``, in index order.

    Parameters
    ----------
    cells : Cells
    axis : int
        0: the lines of constant ``m1``; 1: of constant ``m2``.
    r_a, d_a : int
        Residue and direction of that axis (:func:`orientation`).
    r_b, d_b : int
        Residue and direction of the other axis.

    Returns
    -------
    lines : numpy.ndarray of int
        Fit indices of the coding lines.
    bits : numpy.ndarray of uint8
        Their bits (0/1).
    valid : numpy.ndarray of bool
        Whether each bit was read (enough cells, an unambiguous level).
    scores : numpy.ndarray
        Mean presence score of each line.
    """
    m_a, m_b = (cells.m1, cells.m2) if axis == 0 else (cells.m2, cells.m1)
    score = cells.score if axis == 0 else cells.score.T  # rows: m_b, cols: m_a
    coding = m_a[((m_a - r_a) * d_a) % 3 == 1]
    cross = ((m_b - r_b) * d_b) % 3 == 2  # always-present crossings
    lines = np.sort(coding * d_a) * d_a  # ascending pattern index
    col = score[np.ix_(cross, np.searchsorted(m_a, lines))]  # (crossings, lines)
    read = np.isfinite(col)
    n = read.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        vals = np.where(read, col, 0.0).sum(axis=0) / n  # NaN where no crossing is read
    valid = (n >= _MIN_LINE_CELLS) & ((vals >= _BIT_HIGH) | (vals <= _BIT_LOW))
    return lines, (vals >= 0.5).astype(np.uint8), valid, vals


@dataclass
class AxisDecode:
    """The code decoded along one fit axis.

    Attributes
    ----------
    index0 : int
        Pattern index of the fit cell ``m = 0`` along this axis.
    visible : int
        Readable bits.
    errors : int
        Bit errors of the decoded offset.
    margin : int
        Bit errors of the next-best offset minus ``errors``.
    """

    index0: int
    visible: int
    errors: int
    margin: int


def hard_figures(code: np.ndarray, lines, bits, valid, index0: int, d_a: int,
                 with_local: bool = True) -> tuple[AxisDecode, int]:
    """The bit-count figures of a decoded axis: readable bits, bit errors, margin.

    Parameters
    ----------
    code : numpy.ndarray of uint8
        The target's bits.
    lines, bits, valid
        As returned by :func:`line_bits`.
    index0 : int
        The decoded pattern index of the fit cell ``m = 0`` along this axis.
    d_a : int
        Index direction of the axis (+-1).
    with_local : bool
        Whether to compute ``d_local`` (0 otherwise).

    Returns
    -------
    AxisDecode
        Its ``errors`` are the readable bits that disagree with the code at the decoded
        offset, its ``margin`` the errors of the best other offset minus those.
    d_local : int
        Readable bits in which the nearest other window of the code differs from the
        decoded one (a wrong decoding needs ``d_local - errors`` bit errors).
    """
    n_valid = int(valid.sum())
    if n_valid == 0:
        return AxisDecode(index0=index0, visible=0, errors=0, margin=0), 0
    idx = np.flatnonzero(valid)
    lo, hi = idx[0], idx[-1] + 1
    lines, bits, valid = lines[lo:hi], bits[lo:hi], valid[lo:hi]
    L = bits.size
    windows = sliding_window_view(code, L)  # (K - L + 1, L)
    # coding line t = 0 (fit index lines[0]) has pattern index index0 + d_a lines[0] = 3 k + 1
    k = (index0 + d_a * int(lines[0]) - 1) // 3
    if not 0 <= k < windows.shape[0]:
        return AxisDecode(index0=index0, visible=n_valid, errors=n_valid, margin=0), 0
    mism = ((windows != bits[None, :]) & valid[None, :]).sum(axis=1)
    e = int(mism[k])
    others = np.delete(mism, k)
    e_second = int(others.min()) if others.size else L
    if not with_local:
        d_local = 0
    else:
        d_local = ((windows != windows[k][None, :]) & valid[None, :]).sum(axis=1)
        d_local = int(np.delete(d_local, k).min()) if windows.shape[0] > 1 else L
    return AxisDecode(index0=index0, visible=n_valid, errors=e, margin=e_second - e), d_local


# ----------------------------------------------------------------------------- soft decision

#: Default bound on ``p_wrong``, the posterior probability that another position is the true one.
DEFAULT_MAX_P_WRONG = 1e-12
# Share of the coding x coding crossings expected to hold a dot (both bits 1, half the bits 1).
_Q_BOTH = 0.25
# Outlier component of the per-cell likelihood: a uniform density over a span of 4 in score
# (dust, scratches, specks can put a cell anywhere), and its weight bounds.
_OUTLIER_DENSITY = 0.25
_OUTLIER_MIN, _OUTLIER_MAX = 0.01, 0.3
# Dust blobs hit runs of neighbouring crossings together, which independent outliers would
# make very unlikely: each coding line may also carry one blob, with this prior, that frees
# up to _BLOB_CROSSINGS consecutive crossings from the model.
_BLOB_PRIOR = 0.3
_BLOB_CROSSINGS = 3
# A cell further than this many spreads from its class level counts as an outlier.
_OUTLIER_Z = 4.0
# Floor of the score spreads (a noise-free render would otherwise give infinite evidence).
_SIGMA_MIN = 0.05
# A coding line whose evidence is below this log-likelihood ratio (nats) is not counted readable.
_READABLE_LLR = math.log(1e3)


@dataclass
class CellModel:
    """The per-cell likelihood of a presence score: a Gaussian per state and an outlier share.

    Attributes
    ----------
    mu0, sigma0 : float
        Level and spread of the scores of missing dots (the super-cell marks).
    mu1, sigma1 : float
        Level and spread of the scores of present dots (the always-present cells).
    outlier : float
        Share of cells that follow neither (dust, scratches): uniform density
        ``_OUTLIER_DENSITY`` per unit score.
    """

    mu0: float
    sigma0: float
    mu1: float
    sigma1: float
    outlier: float

    @property
    def separation(self) -> float:
        """Distance between the two levels in pooled spreads (the contrast figure d')."""
        return (self.mu1 - self.mu0) / math.sqrt(0.5 * (self.sigma0**2 + self.sigma1**2))

    def loglik(self, score: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Log-likelihoods ``(log p(s | missing), log p(s | present))`` per cell; 0 where unread.

        A score beyond a level (brighter than the present dots, darker than the marks) is
        taken at that level: it is evidence for that state, not against both (the local
        level of the present dots varies over the field more than their spread).
        """
        s = np.clip(np.where(np.isfinite(score), score, 0.0), min(self.mu0, self.mu1), max(self.mu0, self.mu1))
        e = self.outlier
        out = math.log(e * _OUTLIER_DENSITY)

        def one(mu, sg):  # log(1 - e) - 0.5 ((s - mu) / sg)^2 - log(sg sqrt(2 pi)), then the outliers
            g = s - mu
            g /= sg
            np.square(g, out=g)
            g *= 0.5
            np.subtract(math.log(1 - e), g, out=g)
            g -= math.log(sg * math.sqrt(2 * math.pi))
            return np.logaddexp(g, out, out=g)

        l0, l1 = one(self.mu0, self.sigma0), one(self.mu1, self.sigma1)
        bad = ~np.isfinite(score)
        l0[bad] = 0.0
        l1[bad] = 0.0
        return l0, l1


def _classes(m: np.ndarray, r: int, d: int) -> np.ndarray:
    """Pattern class (0..2) of fit indices ``m`` along an axis of residue ``r`` and direction ``d``."""
    return ((m - r) * d) % 3


def cell_model(cells: Cells, r1: int, d1: int, r2: int, d2: int) -> CellModel:
    """The score model of the cells, estimated from the image itself.

    The levels and spreads are the medians and scaled median absolute deviations of the
    scores of the cells whose state is known once the super-cell is: the always-present
    dots and the always-missing marks. They include everything that scatters the scores
    (pixel noise, blur, uneven light, the residue of the cell placement), which a pixel
    noise model alone would miss. The outlier share is that of the known cells further
    than ``_OUTLIER_Z`` spreads from their level.

    Parameters
    ----------
    cells : Cells
        Scores renormalised for this orientation (:func:`~.cells.renormalise`).
    r1, d1, r2, d2 : int
        The orientation (:func:`orientation`).

    Returns
    -------
    CellModel
    """
    C1, C2 = np.meshgrid(_classes(cells.m1, r1, d1), _classes(cells.m2, r2, d2))
    ok = np.isfinite(cells.score)
    marks = cells.score[ok & (C1 == 0) & (C2 == 0)]
    present = cells.score[ok & (C1 != 1) & (C2 != 1) & ~((C1 == 0) & (C2 == 0))]

    def level(v, default):
        if v.size < 3:
            return default, 0.5
        mu = float(np.median(v))
        return mu, max(_SIGMA_MIN, 1.4826 * float(np.median(np.abs(v - mu))))

    mu0, s0 = level(marks, 0.0)
    mu1, s1 = level(present, 1.0)
    n_out = np.count_nonzero(np.abs(marks - mu0) > _OUTLIER_Z * s0) + np.count_nonzero(
        np.abs(present - mu1) > _OUTLIER_Z * s1)
    share = n_out / max(1, marks.size + present.size)
    return CellModel(mu0, s0, mu1, s1, float(np.clip(share, _OUTLIER_MIN, _OUTLIER_MAX)))


@dataclass
class AxisEvidence:
    """The evidence of the coding lines of one axis, under one orientation.

    Attributes
    ----------
    lines : numpy.ndarray of int
        Fit indices of the coding lines in view, in the order of the pattern index (erased
        lines at both ends left out).
    llr : numpy.ndarray
        Log-likelihood ratio of bit 1 against bit 0 per line, nats.
    scores : numpy.ndarray of float
        Log-likelihood (up to a constant) of each offset ``k`` of the code: the window
        ``code[k:k + len(lines)]`` on the lines.
    best : int
        The most likely offset.
    lse : float
        ``log(sum(exp(scores)))``.
    rest : float
        ``sum(exp(scores - scores[best]))`` over the other offsets.
    """

    lines: np.ndarray
    llr: np.ndarray
    scores: np.ndarray
    best: int
    lse: float
    rest: float

    @property
    def readable(self) -> int:
        """Coding lines whose bit is read with odds of at least 1000 to 1."""
        return int(np.count_nonzero(np.abs(self.llr) >= _READABLE_LLR))

    def index0(self, d: int) -> int:
        """Pattern index of the fit cell ``m = 0`` along this axis, for index direction ``d``."""
        return 3 * self.best + 1 - d * int(self.lines[0])


def line_loglik(X0: np.ndarray, X1: np.ndarray, read: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Log-likelihoods of bit 0 and bit 1 of lines, from their crossings.

    A line's crossings are independent given its bit (per-cell likelihoods ``X0``, ``X1``),
    except that with prior ``_BLOB_PRIOR`` one blob covers ``_BLOB_CROSSINGS`` consecutive
    crossings (at any place along the line, equally likely), whose values are then
    uninformative (density ``_OUTLIER_DENSITY``).

    Parameters
    ----------
    X0, X1 : numpy.ndarray, shape (crossings, lines)
        ``log p(s | missing)`` and ``log p(s | present)`` of each crossing, in order along
        the lines; 0 for an unread cell.
    read : numpy.ndarray, shape (crossings, lines)
        1 for a read cell, 0 for an unread one.

    Returns
    -------
    L0, L1 : numpy.ndarray, shape (lines,)
    """
    n, n_lines = X0.shape
    w = min(_BLOB_CROSSINGS, n)
    cs = np.empty((n + 1, n_lines))  # running sums along the lines, from 0
    cs[0] = 0.0
    count = read[:n - w + 1].copy()  # crossings read in each run of w (small integers: exact)
    for j in range(1, w):
        count += read[j:n - w + 1 + j]
    free = math.log(_OUTLIER_DENSITY) * count
    alt = np.empty_like(free)
    out = []
    for X in (X0, X1):
        A = X.sum(axis=0)
        np.cumsum(X, axis=0, out=cs[1:])
        np.subtract(cs[w:], cs[:-w], out=alt)
        np.subtract(A[None, :], alt, out=alt)
        alt += free
        top = alt.max(axis=0)
        alt -= top
        np.exp(alt, out=alt)
        lme = top + np.log(alt.mean(axis=0))
        out.append(np.logaddexp(math.log(1 - _BLOB_PRIOR) + A, math.log(_BLOB_PRIOR) + lme))
    return out[0], out[1]


def _axis_lines(m: np.ndarray, dl: np.ndarray, count: np.ndarray, r: int, d: int):
    """Coding lines of one axis in pattern-index order and their LLRs, from the per-line sums
    of the crossings' LLRs (``dl``, ``count``: per fit index ``m``), erased lines at both
    ends left out; None when no line is read."""
    coding = _classes(m, r, d) == 1
    order = np.argsort(m[coding] * d, kind="stable")
    lines = m[coding][order]
    llr = dl[coding][order]
    seen = np.flatnonzero(count[coding][order] > 0)
    if seen.size == 0:
        return None
    lo, hi = seen[0], seen[-1] + 1
    return lines[lo:hi], llr[lo:hi]


def _axis_evidence(code_f: np.ndarray, lines: np.ndarray, llr: np.ndarray) -> AxisEvidence:
    """:class:`AxisEvidence` of lines whose LLRs are known (``code_f``: the code as floats)."""
    scores = np.correlate(code_f, llr, mode="valid")  # scores[k] = code[k:k + L] @ llr
    best = int(np.argmax(scores))
    top = scores[best]
    e = np.exp(scores - top)
    e[best] = 0.0
    rest = float(e.sum())
    return AxisEvidence(lines, llr, scores, best, float(top + math.log1p(rest)), rest)


# Hypotheses whose log-likelihood bound falls this far below the best one's are left out:
# their posterior mass, below exp(-750), is zero in double precision.
_PRUNE_NATS = 750.0


def _block(v: np.ndarray, m_rows: np.ndarray, b: int, m_cols: np.ndarray, a: int) -> np.ndarray:
    """``v[rows of m_rows % 3 == b, columns of m_cols % 3 == a]``, contiguous: a strided copy
    where the indices are consecutive (as the cells read are), the same as the fancy index."""
    if m_rows.size and m_cols.size and np.all(np.diff(m_rows) == 1) and np.all(np.diff(m_cols) == 1):
        return np.ascontiguousarray(v[(b - m_rows[0]) % 3::3, (a - m_cols[0]) % 3::3])
    return v[np.ix_(m_rows % 3 == b, m_cols % 3 == a)]


# The F(h) of each hypothesis (r1, r2, d1, d2) in the order of posterior's loops, as the
# weights of the residue-class sums S["q"], S["0"], S["1"] (entry [a, b]: residues a of m1,
# b of m2; class c1 of a, c2 of b): 1 where the sum counts.
def _class_weights():
    hyps = [(r1, r2, d1, d2) for r1 in range(3) for r2 in range(3) for d1 in (1, -1) for d2 in (1, -1)]
    W = np.zeros((3, len(hyps), 3, 3))
    for i, (r1, r2, d1, d2) in enumerate(hyps):
        c1, c2 = _classes(np.arange(3), r1, d1), _classes(np.arange(3), r2, d2)
        for a in range(3):
            for b in range(3):
                if c1[a] == 1 and c2[b] == 1:
                    W[0, i, a, b] = 1.0
                elif c1[a] == 1 or c2[b] == 1 or (c1[a] == 0 and c2[b] == 0):
                    W[1, i, a, b] = 1.0
                else:
                    W[2, i, a, b] = 1.0
    return hyps, W


_CLASS_WEIGHTS = _class_weights()
# per hypothesis, the sum (0: S["q"], 1: S["0"], 2: S["1"]) that each entry [a, b] counts in
_CLASS_KINDS = {h: np.argmax(_CLASS_WEIGHTS[1][:, i], axis=0).tolist() for i, h in enumerate(_CLASS_WEIGHTS[0])}


def _rough_bounds(cells: Cells, l0: np.ndarray, l1: np.ndarray, S: dict, outlier: float) -> dict:
    """An upper bound of each hypothesis's bound in :func:`posterior`, without the line model.

    A coding line's log-likelihoods ``L0, L1`` (:func:`line_loglik`) exceed the sums ``A0,
    A1`` of its crossings' by at most ``log(0.7 + 0.3 e^(-3 log e))`` (a blob frees at most
    three crossings, each worth at most ``-log e`` nats, ``e`` the outlier share), so the
    line's term ``max(L0, L1) - A0`` of the bound is at most ``max(A1 - A0, 0)`` plus that.
    ``A1 - A0`` comes from per-line sums of ``l1 - l0`` by the crossings' residue class. One
    nat covers the rounding of the exact bound's sums.
    """
    gain = math.log(1 - _BLOB_PRIOR + _BLOB_PRIOR * math.exp(-_BLOB_CROSSINGS * math.log(outlier)))
    delta = l1 - l0
    res1, res2 = cells.m1 % 3, cells.m2 % 3
    # per line of each axis, the sum of delta over the crossings of each residue class
    one1 = (res1[None, :] == np.arange(3)[:, None]).astype(float)  # (3, columns)
    one2 = (res2[None, :] == np.arange(3)[:, None]).astype(float)  # (3, rows)
    D = (one2 @ delta, one1 @ delta.T)  # (3, lines of the axis)
    U = np.empty((2, 3, 3))  # [axis, residue of its coding lines, residue of the other axis's]
    for axis, one in ((0, one1), (1, one2)):
        total = D[axis].sum(axis=0)
        for c_o in range(3):
            U[axis, :, c_o] = one @ (np.maximum(total - D[axis][c_o], 0.0) + gain)
    hyps, W = _CLASS_WEIGHTS
    F = np.einsum("khab,kab->h", W, np.array([S["q"], S["0"], S["1"]]))
    out = {}
    for i, (r1, r2, d1, d2) in enumerate(hyps):
        a1, a2 = (r1 + d1) % 3, (r2 + d2) % 3  # residues of the coding lines
        out[r1, r2, d1, d2] = float(F[i] + U[0, a1, a2] + U[1, a2, a1]) + 1.0
    return out


@dataclass
class Posterior:
    """The posterior over orientations and offsets of the code (:func:`posterior`).

    Attributes
    ----------
    orientation : (int, int, int, int)
        The most likely ``(r1, r2, d1, d2)``.
    axes : (AxisEvidence, AxisEvidence)
        The evidence along each fit axis under that orientation.
    model : CellModel
        The score model.
    p_wrong : float
        Posterior probability that the true position (orientation and offsets) is another
        than the most likely one.
    p_orientation : float
        Posterior probability of the other orientations (any offsets).
    p_axis : (float, float)
        Posterior probability of another offset along each axis, at the best orientation.
    log_evidence : float
        Log of the cells' likelihood averaged over every position (orientations and
        offsets, uniform prior), nats: how well they follow the code, wherever it is.
    """

    orientation: tuple[int, int, int, int]
    axes: tuple[AxisEvidence, AxisEvidence]
    model: CellModel
    p_wrong: float
    p_orientation: float
    p_axis: tuple[float, float]
    log_evidence: float = math.nan


def posterior(cells: Cells, code: np.ndarray, model: CellModel) -> Posterior:
    """The posterior of every position of the code given the cell scores.

    Each read cell contributes a likelihood under the orientation ``h = (r1, r2, d1, d2)``
    and the code offsets ``(k1, k2)`` of the two axes: a mark ``(0, 0)`` is missing, the
    other cells of classes 0 and 2 on both axes are present, a crossing of a coding line
    with a line of class 0 or 2 holds a dot exactly when the line's bit is 1, and a
    crossing of two coding lines holds one with probability ``_Q_BOTH`` (its two bits
    are left out of the evidence, which keeps the two axes separable). The per-cell
    likelihood is :class:`CellModel`'s, whose outlier component bounds what one cell can
    say, so that a dirty crossing cannot flip a line read on clean ones. With a uniform
    prior over ``h`` and the offsets, the log-posterior is ``F(h) + G1(h, k1) + G2(h, k2)``
    up to a constant, where ``G_a(h, k)`` is the sum, over the coding lines ``t`` of axis
    ``a``, of ``code[k + t]`` times the line's log-likelihood ratio.

    Parameters
    ----------
    cells : Cells
        Scores renormalised for the most likely orientation.
    code : numpy.ndarray of uint8
        The target's bits.
    model : CellModel

    Returns
    -------
    Posterior

    Raises
    ------
    DecodingError
        No coding line read along an axis under any orientation.
    """
    l0, l1 = model.loglik(cells.score)
    lq = np.logaddexp(math.log(_Q_BOTH) + l1, math.log(1 - _Q_BOTH) + l0)
    n_read = np.isfinite(cells.score).astype(float)
    res1, res2 = cells.m1 % 3, cells.m2 % 3
    # per residue class (res1 a, res2 b): sums of l0, l1, lq; per line: LLR sums by the other
    # axis's residue
    S = {name: np.array([[_block(v, cells.m2, b, cells.m1, a).sum() for b in range(3)] for a in range(3)])
         for name, v in (("0", l0), ("1", l1), ("q", lq))}
    code_f = code.astype(float)
    lines_cache, evidence_cache, loglik_cache = {}, {}, {}

    def line_cache(which, coding_o):
        """Line likelihoods of every line of an axis, given the residue of the other
        axis's coding lines (their crossings with those are left out): ``(L0, L1)``, the
        sum of the crossings' bit-0 log-likelihoods and the crossings read, per line."""
        key = (which, coding_o)
        if key not in loglik_cache:
            res_o = res2 if which == 0 else res1
            sel = res_o != coding_o  # crossings with the other axis's lines of class 0, 2
            X0, X1, R = ((v[sel] if which == 0 else v[:, sel].T) for v in (l0, l1, n_read))
            loglik_cache[key] = (*line_loglik(X0, X1, R), X0.sum(axis=0), R.sum(axis=0))
        return loglik_cache[key]

    def lines_of(which, r, d, r_o, d_o):
        key = (which, r, d, (r_o + d_o) % 3)
        if key not in lines_cache:
            # the coding lines are those of residue r + d; the index direction d only
            # orders them, so the other direction's lines are these reversed
            twin = (which, (r + 2 * d) % 3, -d, key[3])
            if twin in lines_cache:
                got, corr = lines_cache[twin]
                if got is not None:
                    got = (got[0][::-1].copy(), got[1][::-1].copy())
            else:
                m = cells.m1 if which == 0 else cells.m2
                L0, L1, A0, count = line_cache(which, key[3])
                coding = _classes(m, r, d) == 1
                got = _axis_lines(m, L1 - L0, count, r, d)
                # F(h) counts the crossings of the coding lines as missing dots (S["0"]); the
                # line model's bit-0 likelihood replaces that
                corr = float((L0 - A0)[coding].sum())
                got = None if got is None or got[0].size > code.size else got
            lines_cache[key] = got, corr
        return key, lines_cache[key]

    def evidence(key, got):
        if key not in evidence_cache:
            evidence_cache[key] = _axis_evidence(code_f, *got)
        return evidence_cache[key]

    sums = (S["q"], S["0"], S["1"])

    def candidate(h):
        """``(bound, F, h, ...)`` of a hypothesis: F(h), and F(h) plus the best any offset
        could give each axis; None when an axis has no coding line read."""
        r1, r2, d1, d2 = h
        k1, (g1, corr1) = lines_of(0, r1, d1, r2, d2)
        k2, (g2, corr2) = lines_of(1, r2, d2, r1, d1)
        if g1 is None or g2 is None:
            return None
        kind = _CLASS_KINDS[h]
        F = corr1 + corr2
        for a in range(3):
            for b in range(3):
                F += sums[kind[a][b]][a, b]
        bound = F + np.maximum(g1[1], 0).sum() + np.maximum(g2[1], 0).sum()
        return bound, F, h, k1, g1, k2, g2

    # The hypotheses kept are those whose bound is within _PRUNE_NATS of the best
    # log-likelihood. A bound of each bound, from cell sums alone, spares the line
    # likelihoods of the hypotheses it rules out: they are evaluated in its order, until it
    # falls that far below the best one found.
    order = [(r1, r2, d1, d2) for r1 in range(3) for r2 in range(3) for d1 in (1, -1) for d2 in (1, -1)]
    rough = _rough_bounds(cells, l0, l1, S, model.outlier)
    found, top_seen = {}, -math.inf
    for h in sorted(order, key=lambda h: -rough[h]):
        if rough[h] < top_seen - _PRUNE_NATS:
            break
        cand = found[h] = candidate(h)
        if cand is not None:
            a1, a2 = evidence(cand[3], cand[4]), evidence(cand[5], cand[6])
            top_seen = max(top_seen, cand[1] + a1.scores[a1.best] + a2.scores[a2.best])
    # in the order of the bounds (ties: of the hypotheses), down to the first pruned one
    cands = [found[h] for h in order if found.get(h) is not None]
    cands.sort(key=lambda c: -c[0])
    hyps = []
    for bound, F, h, k1, g1, k2, g2 in cands:
        if hyps and bound < max(t[0] for t in hyps) - _PRUNE_NATS:
            break
        a1, a2 = evidence(k1, g1), evidence(k2, g2)
        hyps.append((F + a1.scores[a1.best] + a2.scores[a2.best], F + a1.lse + a2.lse, h, a1, a2))
    if not hyps:
        raise DecodingError("no coding line could be read in the field of view")
    i_best = max(range(len(hyps)), key=lambda i: hyps[i][0])
    top, _, h, a1, a2 = hyps[i_best]
    # mass of every other position relative to the best one, summed without cancellation
    within = a1.rest + a2.rest + a1.rest * a2.rest
    across = sum(math.exp(t - top) for i, (_, t, *_r) in enumerate(hyps) if i != i_best)
    rest = within + across
    p_wrong = rest / (1.0 + rest)
    n_positions = 36 * a1.scores.size * a2.scores.size
    evidence = float(np.logaddexp.reduce([t for _, t, *_r in hyps])) - math.log(n_positions)
    return Posterior(h, (a1, a2), model, p_wrong, across / (1.0 + rest),
                     (a1.rest / (1.0 + a1.rest), a2.rest / (1.0 + a2.rest)), evidence)


@dataclass
class Decoded:
    """The absolute indices of the fit's cells.

    Attributes
    ----------
    axes : (AxisDecode, AxisDecode)
        The decoding along the first and the second fit axis.
    dirs : (int, int)
        Direction (+1 or -1) in which the pattern index grows along each fit axis.
    quadrant : int
        Quarter turns (0..3) of the pattern in the fit frame.
    j_axis : int
        The fit axis (0 or 1) along which the pattern's column index ``j`` runs.
    p_wrong : float
        Posterior probability that another position is the true one (:func:`posterior`).
    polarity : {"bright", "dark"}
        The dots the cells were read on. For dark dots the indices refer to the fit's
        phases lowered by pi on both axes (:func:`~phasepose._megarena.polarity.node_fit`).
    """

    axes: tuple[AxisDecode, AxisDecode]
    dirs: tuple[int, int]
    quadrant: int
    j_axis: int
    p_wrong: float = math.nan
    polarity: str = "bright"

    def dot_indices(self, m1: np.ndarray, m2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pattern indices of fit cells.

        Parameters
        ----------
        m1, m2 : numpy.ndarray of int
            Cell indices along the two fit axes.

        Returns
        -------
        i, j : numpy.ndarray of int
            Row and column indices on the target of the cells ``[m2 - m2[0], m1 - m1[0]]``,
            shaped to broadcast to them.
        """
        I1 = (self.axes[0].index0 + self.dirs[0] * m1)[None, :]
        I2 = (self.axes[1].index0 + self.dirs[1] * m2)[:, None]
        jj, ii = (I1, I2) if self.j_axis == 0 else (I2, I1)
        return ii, jj

    def centre_point(self, phi, period_um: float):
        """The pattern point at the image centre.

        Parameters
        ----------
        phi : array_like (2,)
            Fitted phases of the two fundamentals at the image centre, rad.
        period_um : float
            Pattern period, um.

        Returns
        -------
        Ic : list of float
            Continuous pattern indices of the image centre along the two fit axes.
        c : numpy.ndarray (2,)
            The pattern point ``(u, v)`` there, um.
        A : numpy.ndarray (2, 2)
            ``dc/dphi``, um/rad.
        """
        axes, dirs, j_axis = self.axes, self.dirs, self.j_axis
        P = period_um
        # I_a(phi_a / 2 pi) along fit axis a; c_u from the j axis, c_v from the i axis
        Ic = [axes[a].index0 + dirs[a] * phi[a] / (2 * math.pi) for a in (0, 1)]
        i_axis = 1 - j_axis
        c = np.array([P * Ic[j_axis], P * Ic[i_axis]])
        A = np.zeros((2, 2))
        A[0, j_axis] = P * dirs[j_axis] / (2 * math.pi)
        A[1, i_axis] = P * dirs[i_axis] / (2 * math.pi)
        return Ic, c, A


def soft_decode(cells: Cells, code: np.ndarray, *, guard: bool = True) -> tuple[Posterior, Cells]:
    """The posterior of the code's position from the cells read, whatever its confidence.

    The super-cell's class table gives a first orientation, for which the scores are
    renormalised and the score model estimated (:func:`cell_model`); when the most likely
    orientation of the posterior is another, the scores are renormalised for it and the
    posterior computed again.

    Parameters
    ----------
    cells : Cells
        As read (:func:`~phasepose._megarena.cells.read_cells`).
    code : numpy.ndarray of uint8
        The target's bits.
    guard : bool
        Whether to refuse a class table that does not fit the super-cell (its best
        orientation is the first guess otherwise).

    Returns
    -------
    Posterior
    Cells
        The cells renormalised for the posterior's orientation.

    Raises
    ------
    DecodingError
        Too few cells to see the super-cell, or (``guard``) a class table that does not fit it.
    """
    if guard:
        h = orientation(cells)
    else:
        rms, h = super_cell_fit(cells)
        if math.isnan(rms):
            raise DecodingError("too few lattice cells in view to see the 3x3 super-cell of the code")
    for _ in range(2):
        r1, r2, d1, d2 = h
        renorm = renormalise(cells, r1, d1, r2, d2)
        post = posterior(renorm, code, cell_model(renorm, r1, d1, r2, d2))
        if post.orientation == h:
            break
        h = post.orientation
    return post, renorm


def _refusal_cause(post: Posterior, visible, code_depth: int) -> str:
    """The most likely reason for an uncertain position, with what to do about it."""
    names = ("first", "second")
    few = [(v, names[a]) for a, v in enumerate(visible) if v < code_depth]
    if few:
        v, name = min(few)
        return (f"view too small: only {v} readable bits along the {name} axis, {code_depth} needed for a "
                f"{code_depth}-bit code; use a larger field of view (at least 3(n+1) periods) or check the code depth")
    sep = post.model.separation
    if sep < 4.0:
        return (f"low dot contrast: present and missing dots are only {sep:.1f} noise widths apart; "
                "blur, defocus, low light or a wrong dot size")
    if post.p_orientation >= max(post.p_axis):
        return ("the orientation of the 3x3 super-cell is uncertain (too few coding lines with both bit values "
                "in view); use a larger field of view")
    a = int(np.argmax(post.p_axis))
    return (f"the bits along the {names[a]} axis leave other positions plausible ({visible[a]} readable bits); "
            "use a larger field of view, focus, or clean the target")


def code_evidence(post: Posterior, cells: Cells) -> float:
    """How much better the code explains the cells than no structure at all, nats.

    The log Bayes factor of the code (:attr:`Posterior.log_evidence`) against the same
    cells without the code's structure: each cell present or missing independently with
    one share of present dots (fitted), under the same score model. Cells read on the
    dots give hundreds of nats; cells read on the interstices of a lattice too blurred for
    the super-cell to tell the two apart give far fewer (``docs/megarena.md``, "Dark dots").

    Parameters
    ----------
    post : Posterior
        The posterior of ``cells``.
    cells : Cells
        As renormalised for it (:func:`soft_decode`).

    Returns
    -------
    float
    """
    l0, l1 = post.model.loglik(cells.score)
    read = np.isfinite(cells.score)
    l0, l1 = l0[read], l1[read]
    w = 0.5
    for _ in range(50):  # EM for the share of present dots
        r = 1.0 / (1.0 + np.exp(np.log((1 - w) / w) + l0 - l1))
        w = float(np.clip(r.mean(), 1e-6, 1 - 1e-6))
    null = float(np.logaddexp(math.log(w) + l1, math.log(1 - w) + l0).sum())
    return post.log_evidence - null


def rival_share(log_evidence: float, rival_log_evidence: float | None) -> float:
    """Posterior probability of a rival reading of the same image, against this one.

    Two readings of one image (the cells on the bright features or on the dark ones) are
    two hypotheses about it: under each, its own reading follows the code and the other
    reading's cells, those of the features between the dots, have no structure of their
    own. With equal priors, the rival holds the share ``B' / (B + B')`` of the posterior,
    ``B = exp(log_evidence)`` a reading's Bayes factor of the code against no structure
    (:func:`code_evidence`).

    Parameters
    ----------
    log_evidence : float
        This reading's evidence for the code (:func:`code_evidence`), nats.
    rival_log_evidence : float or None
        The rival's, nats; None: no rival (share 0).

    Returns
    -------
    float
        In ``[0, 1]``.
    """
    if rival_log_evidence is None:
        return 0.0
    d = rival_log_evidence - log_evidence
    if d >= 0:
        return 1.0 / (1.0 + math.exp(-d))
    e = math.exp(max(d, -800.0))  # 0 below exp(-745)
    return e / (1.0 + e)


def decode_cells(cells: Cells, code: np.ndarray, code_depth: int, max_p_wrong: float = DEFAULT_MAX_P_WRONG,
                 guard_bits: int | None = None, max_bit_errors: int | None = None,
                 rival_log_evidence: float | None = None) -> Decoded:
    """Orientation, bits and absolute indices from the cells read (module docstring).

    Parameters
    ----------
    cells : Cells
        Read on the field (:func:`~phasepose._megarena.cells.read_cells`).
    code : numpy.ndarray of uint8
        The target's bits (:func:`~phasepose._megarena.layout.code_bits`).
    code_depth : int
        Their depth ``n``.
    max_p_wrong : float
        Largest posterior probability of another position accepted.
    guard_bits : int or None
        When given, the bit-count rule too: any other offset must disagree with at least
        this many more readable bits than the decoded one.
    max_bit_errors : int or None
        Most readable bits per axis that may disagree with the code at the decoded offset
        (None: ``max(1, readable bits // 6)``); more means the image is not this code.
    rival_log_evidence : float or None
        The evidence for the code of a rival reading of the same image (the other contrast
        of the dots, :func:`code_evidence`): its share of the posterior
        (:func:`rival_share`) is part of ``p_wrong``, every position of the rival being
        another than the decoded one.

    Returns
    -------
    Decoded

    Raises
    ------
    DecodingError
        ``p_wrong`` above ``max_p_wrong``, too many bit errors, or the guard not met.
    """
    post, cells = soft_decode(cells, code)
    rival = 0.0 if rival_log_evidence is None else rival_share(code_evidence(post, cells), rival_log_evidence)
    if rival > 0.0:
        post = dataclasses.replace(post, p_wrong=post.p_wrong + (1.0 - post.p_wrong) * rival)
    r1, r2, d1, d2 = post.orientation
    names = ("first", "second")
    axes, locals_ = [], []
    for a, (r_a, d_a, r_b, d_b) in enumerate(((r1, d1, r2, d2), (r2, d2, r1, d1))):
        lines, bits, valid, _ = line_bits(cells, a, r_a, d_a, r_b, d_b)
        ax, d_local = hard_figures(code, lines, bits, valid, post.axes[a].index0(d_a), d_a,
                                   with_local=guard_bits is not None)
        axes.append(ax)
        locals_.append(d_local)
    visible = [ax.visible for ax in axes]
    log.debug("decoding: orientation %s, p_wrong %.3g (orientation %.3g, axes %.3g %.3g), bits %s, errors %s, "
              "model %s", post.orientation, post.p_wrong, post.p_orientation, *post.p_axis, visible,
              [ax.errors for ax in axes], post.model)
    if not post.p_wrong <= max_p_wrong:
        cause = (_refusal_cause(post, visible, code_depth) if not rival > 0.5 * post.p_wrong else
                 f"the cells read as the other contrast of the dots follow the code about as well (its share "
                 f"{rival:.2g}); blur or too few cells in view; "
                 'give the pattern polarity="bright" or "dark" if the contrast is known')
        raise DecodingError(
            f"the absolute position is not certain enough: p_wrong = {post.p_wrong:.2g} (the probability that "
            f"another position is the true one) exceeds max_p_wrong = {max_p_wrong:.2g}; " + cause
        )
    for a, ax in enumerate(axes):
        cap = max(1, ax.visible // 6) if max_bit_errors is None else int(max_bit_errors)
        if ax.errors > cap:
            raise DecodingError(
                f"the bits along the {names[a]} axis do not follow a {code_depth}-bit code: {ax.errors} of "
                f"{ax.visible} readable bits disagree with it at the most likely position (at most {cap} "
                "tolerated); wrong code depth, a different target, or heavy dust"
            )
        if guard_bits is not None and locals_[a] - ax.errors < guard_bits:
            raise DecodingError(
                f"the code along the {names[a]} axis cannot be vouched for by bit counts: {ax.visible} readable "
                f"bits, {ax.errors} bit errors, margin {ax.margin}; another position would need only "
                f"{locals_[a] - ax.errors} more bit errors (guard {guard_bits})"
            )
    # axis index I_a(m) = index0 + d_a m; which axis carries columns j depends on the quadrant
    quadrant = _QUADRANTS[(d1, d2)]
    return Decoded((axes[0], axes[1]), (d1, d2), quadrant, 0 if quadrant in (0, 2) else 1, post.p_wrong)

