"""Bright or dark dots: which features of the image are the lattice's dots.

The lattice fit is put in the bright-dot gauge (:func:`phasepose._pipeline.check_fit`): its
fundamentals have positive amplitudes, so its phases are zero on the bright features. An
image of dark dots on a bright background is, to within its mean, the negative of the
bright-dot image; its bright features are the interstices, the centres of the squares of
four dots, half a period from the dots along both lattice axes. On such an image the dots
lie at phases ``(pi, pi)`` of the fit (:func:`node_fit` shifts them to zero).

A coded target tells the two contrasts apart by its own structure (:func:`choose_polarity`):

1. **The code.** Read on the right features, the cells follow the 3x3 super-cell of the
   code: the dots ``(3k, 3l)`` are always missing, the others present unless a coding line
   says otherwise (:func:`~phasepose._megarena.decoding.super_cell_fit`, misfit about 0.01
   on a clear image). Read on the interstices, every cell mixes the four dots around it:
   its score takes the values 0, 1/4, ... 1 and no residue class is always empty, a misfit
   of 0.2 or more.
2. **The dot shape.** The (1, 1) and (1, -1) harmonics of bright dots are positive in the
   bright-dot gauge and those of dark dots negative (square dots of any size, round dots
   smaller than 0.86 of the period, seen through optics whose transfer function is
   positive: any focused lens). They serve as a check: where both are significant they
   must agree with the code.

The dots are taken as bright or dark when the code's structure says so with a margin and
the harmonics do not contradict it (:func:`choose_polarity`). This choice is the guard:
the decoding's posterior assumes the cells were read on the dots, and the interstices'
scores, read as dots, can mimic a code well enough to pass it (``docs/megarena.md``,
"Dark dots"). Where the harmonics contradict the code, :class:`~phasepose.DecodingError`
names the ambiguity. Where the two readings fit the super-cell about as well (heavy
blur), :func:`polarity_readings` leaves both open, and the code itself decides: each
reading is decoded with the other as a rival hypothesis in its posterior
(:func:`~phasepose._megarena.decoding.rival_share`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING

import numpy as np

from .._errors import DecodingError
from .cells import Cells, read_cells
from .decoding import MAX_SUPER_CELL_MISFIT, super_cell_fit

if TYPE_CHECKING:
    from .._lattice import LatticeFit
    from .._pipeline import Prepared

__all__ = [
    "POLARITIES",
    "check_contrast",
    "check_polarity_option",
    "choose_polarity",
    "harmonic_polarity",
    "node_fit",
    "node_phase",
    "polarity_readings",
]

#: The contrasts of the dots: brighter or darker than the background between them.
POLARITIES = ("bright", "dark")
# Significance of a cross harmonic (amplitude over its standard uncertainty) for its sign to
# count as evidence.
_HARMONIC_Z = 5.0
# Super-cell misfit by which the other contrast must fit worse than the chosen one: with only
# the code's structure to go by, 0.1 (on random renders, examples/benchmark_polarity.py:
# 0.13 or more between the two readings of every view accepted, 0.2 on clear images; the
# readings of a lattice too blurred to hold its code come within 0.045 of each other, either
# way round); with significant harmonics that agree, half of it.
_MISFIT_GAP = 0.1
_MISFIT_GAP_CONFIRMED = 0.05


def check_polarity_option(value, allowed: tuple[str, ...]) -> str:
    """``value`` if it is one of ``allowed``; ValueError naming them otherwise.

    Parameters
    ----------
    value
        The ``polarity`` given to a pattern.
    allowed : tuple of str
        Its accepted values.

    Returns
    -------
    str
    """
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"polarity must be one of {', '.join(repr(a) for a in allowed)} (got {value!r}): "
                         "'bright' for dots brighter than the background, 'dark' for darker ones")
    return value


def node_phase(polarity: str) -> float:
    """Phase of the dots in the bright-dot gauge along each axis: 0 (bright) or pi (dark), rad.

    Parameters
    ----------
    polarity : {"bright", "dark"}

    Returns
    -------
    float
    """
    return math.pi if polarity == "dark" else 0.0


def node_fit(fit: LatticeFit, polarity: str) -> LatticeFit:
    """The fit with its phases zero on the dots.

    Parameters
    ----------
    fit : LatticeFit
        In the bright-dot gauge.
    polarity : {"bright", "dark"}

    Returns
    -------
    LatticeFit
        ``fit`` itself for bright dots; for dark dots a copy with both phases lowered by pi
        (the amplitudes of the orders odd along an axis change sign with it).
    """
    if polarity != "dark":
        return fit
    odd = (fit.orders[:, 0] + fit.orders[:, 1]) % 2 == 1
    return dataclasses.replace(fit, phi=fit.phi - math.pi, amps=np.where(odd, -fit.amps, fit.amps))


def harmonic_polarity(fit: LatticeFit) -> tuple[str | None, np.ndarray]:
    """What the signs of the (1, 1) and (1, -1) harmonics say.

    Parameters
    ----------
    fit : LatticeFit
        In the bright-dot gauge.

    Returns
    -------
    polarity : {"bright", "dark"} or None
        "bright" when both are positive by more than 5 standard uncertainties, "dark" when
        both are negative by as much, None otherwise (not fitted, not significant, or of
        different signs).
    z : numpy.ndarray
        Their amplitudes over their standard uncertainties (empty when not fitted).
    """
    rows = [k for k, o in enumerate(fit.orders.tolist()) if o in ([1, 1], [1, -1])]
    z = fit.amps[rows] / fit.sigma_amps[rows]
    if len(rows) == 2 and np.all(z > _HARMONIC_Z):
        return "bright", z
    if len(rows) == 2 and np.all(z < -_HARMONIC_Z):
        return "dark", z
    return None, z


def _fix(polarity: str) -> str:
    return f'polarity="{polarity}" or "auto"'


def check_contrast(fit: LatticeFit, polarity: str) -> None:
    """Refuse an image whose dots plainly have the other contrast than the one given.

    Parameters
    ----------
    fit : LatticeFit
        A checked fit in the bright-dot gauge.
    polarity : {"bright", "dark"}
        The contrast the pattern prescribes.

    Raises
    ------
    DecodingError
        Both cross harmonics of the other contrast's sign by more than 5 sigma; the
        message names the fix.
    """
    said, z = harmonic_polarity(fit)
    if said is not None and said != polarity:
        shown = ("dark dots on a bright background (inverted contrast)" if said == "dark"
                 else "bright dots on a dark background")
        raise DecodingError(
            f"the image shows {shown}, but the pattern says {polarity} dots (the (1, +-1) harmonics are "
            f"{z[0]:+.0f} and {z[1]:+.0f} sigma): give the pattern {_fix(said)}"
        )


def choose_polarity(prep: Prepared, fit: LatticeFit, window: tuple[slice, slice], dot_fraction: float,
                    polarity: str) -> tuple[str, Cells]:
    """The contrast of a coded target's dots (module docstring), and its cells read on ``window``.

    Parameters
    ----------
    prep : Prepared
    fit : LatticeFit
        A checked fit in the bright-dot gauge.
    window : (slice, slice)
        Rows and columns of the prepared region to read.
    dot_fraction : float
        Dot side over period.
    polarity : {"auto", "bright", "dark"}
        The pattern's: "auto" decides; "bright" and "dark" are refused where the
        harmonics (:func:`check_contrast`) or the code's structure plainly say otherwise.

    Returns
    -------
    polarity : {"bright", "dark"}
    cells : Cells
        Read on the dots of that contrast (:func:`node_fit`).

    Raises
    ------
    DecodingError
        A prescribed contrast that the harmonics or the code contradict; with "auto",
        neither reading that follows the code, two that follow it about as well, or
        harmonics that say otherwise than the code.
    """
    readings, figures, gap = _readings(prep, fit, window, dot_fraction, polarity)
    if len(readings) > 1:
        raise DecodingError(
            f"cannot tell bright dots from dark ones: the code reads about as well both ways ({figures}; a "
            f"difference of {gap} needed); blur or too few cells in view; "
            'give the pattern polarity="bright" or "dark" if the contrast is known'
        )
    return readings[0]


def polarity_readings(prep: Prepared, fit: LatticeFit, window: tuple[slice, slice], dot_fraction: float,
                      polarity: str) -> list[tuple[str, Cells]]:
    """The contrasts of the dots that the code's structure leaves open, with their cells.

    As :func:`choose_polarity`, except where the super-cell misfits of the two readings
    are too close for it to choose between them: both readings are returned then (the
    better first), and the code itself must tell (:func:`~.decoding.rival_share`).

    Parameters
    ----------
    prep, fit, window, dot_fraction, polarity
        As for :func:`choose_polarity`.

    Returns
    -------
    list of (str, Cells)
        One or two ``(polarity, cells)``.

    Raises
    ------
    DecodingError
        As for :func:`choose_polarity`, except for two readings about as good.
    """
    return _readings(prep, fit, window, dot_fraction, polarity)[0]


def _readings(prep, fit, window, dot_fraction, polarity):
    """The readings left open (:func:`polarity_readings`), the misfit figures and the gap needed."""
    if polarity != "auto":
        check_contrast(fit, polarity)
    read = {p: read_cells(prep, node_fit(fit, p), *window, dot_fraction, dark=p == "dark") for p in POLARITIES}
    misfit = {p: super_cell_fit(c)[0] for p, c in read.items()}
    misfit = {p: (math.inf if math.isnan(v) else v) for p, v in misfit.items()}
    figures = f"super-cell misfit {misfit['bright']:.2f} as bright dots, {misfit['dark']:.2f} as dark dots"
    if polarity != "auto":
        # the decoding's own bound on the misfit (0.2) is too close to that of the other
        # contrast's reading (0.2 to 0.3) to be the only guard against it
        other = "dark" if polarity == "bright" else "bright"
        if misfit[other] <= MAX_SUPER_CELL_MISFIT and math.inf > misfit[polarity] >= misfit[other] + _MISFIT_GAP:
            raise DecodingError(
                f"the code reads as {other} dots, but the pattern says {polarity} dots ({figures}): give the "
                f"pattern {_fix(other)}"
            )
        return [(polarity, read[polarity])], figures, None
    best = min(POLARITIES, key=lambda p: misfit[p])  # ties: bright
    other = "dark" if best == "bright" else "bright"
    said, z = harmonic_polarity(fit)
    if not misfit[best] <= MAX_SUPER_CELL_MISFIT:
        if math.isinf(misfit[best]):
            raise DecodingError("too few lattice cells in view to see the 3x3 super-cell of the code")
        raise DecodingError(
            f"the dots do not follow the Megarena 3x3 super-cell, read as bright or as dark dots ({figures}; at "
            f"most {MAX_SUPER_CELL_MISFIT} expected): a different target or too much blur"
        )
    if said is not None and said != best:
        raise DecodingError(
            f"cannot tell bright dots from dark ones: the code reads as {best} dots ({figures}) but the dot "
            f"shape as {said} ((1, +-1) harmonics {z[0]:+.0f} and {z[1]:+.0f} sigma); defocus or unusual dots; "
            'give the pattern polarity="bright" or "dark" if the contrast is known'
        )
    gap = _MISFIT_GAP_CONFIRMED if said == best else _MISFIT_GAP
    if not misfit[other] - misfit[best] >= gap:
        return [(best, read[best]), (other, read[other])], figures, gap
    return [(best, read[best])], figures, gap
