"""The periodic path: the pose of a lattice without code, modulo its period and quarter turn.

Every stage of :mod:`phasepose._pipeline` runs once. The pose is reported for the dot
nearest the image centre, with ``theta`` in ``(-pi/4, pi/4]`` (``docs/conventions.md``); the
pattern's ``polarity`` says whether the dots are the bright features or the dark ones.
"""

from __future__ import annotations

import math

import numpy as np

from ._geometry import quarter_turn_matrix, reduce_quarter_turn, turn_phases
from ._lattice import LatticeFit
from ._measurement import Measurement
from ._megarena import node_phase
from ._pipeline import (
    DEFAULT_MIN_SNR,
    CropFit,
    LatticeModel,
    Prepared,
    check_field,
    check_fit,
    check_weighting,
    fit_crop,
    fit_field,
    locate_carriers,
    pose_covariance_matrix,
    pose_measurement,
    prepare_image,
    select_harmonics,
)
from ._spectrum import DEFAULT_FALSE_ALARM, DEFAULT_PERIOD_RANGE
from ._threads import limited_blas

__all__ = ["fit_periodic", "periodic_stages", "periodic_measurement"]


@limited_blas
def fit_periodic(
    image,
    *,
    roi=None,
    mask=None,
    period_range_px=DEFAULT_PERIOD_RANGE,
    harmonics: bool = True,
    false_alarm: float = DEFAULT_FALSE_ALARM,
    min_snr: float = DEFAULT_MIN_SNR,
    weighting: str = "auto",
    field: str = "auto",
) -> tuple[LatticeFit, tuple[np.ndarray, np.ndarray], tuple[int, int]]:
    """Fit the lattice model to an image, whatever the pattern.

    Parameters
    ----------
    image, roi, mask, period_range_px, harmonics, false_alarm, min_snr, weighting, field
        As for :func:`phasepose.measure`.

    Returns
    -------
    fit : LatticeFit
        The whole-field fit, checked, in the bright-dot gauge.
    xi : (numpy.ndarray, numpy.ndarray)
        Pixel coordinates of the fitted columns and rows from the image centre, px.
    shape : (int, int)
        Shape of the image, px.

    Raises
    ------
    ValueError
        A bad image, roi, mask, ``weighting`` or ``field``.
    PatternNotFoundError
        No significant lattice (:func:`phasepose.measure`).
    """
    check_weighting(weighting)
    check_field(field)
    prep, _, _, fit = periodic_stages(image, roi=roi, mask=mask, period_range_px=period_range_px,
                                      harmonics=harmonics, false_alarm=false_alarm, min_snr=min_snr,
                                      weighting=weighting, field=field)
    return fit, prep.xi, prep.shape


def periodic_stages(image, *, roi, mask, period_range_px, harmonics: bool, false_alarm: float, min_snr: float,
                    weighting: str, field: str = "auto") -> tuple[Prepared, CropFit, LatticeModel, LatticeFit]:
    """Every stage of :mod:`phasepose._pipeline`, once each, and what each one made.

    Parameters
    ----------
    image, roi, mask, period_range_px, harmonics, false_alarm, min_snr, weighting, field
        As for :func:`phasepose.measure` (``weighting`` and ``field`` already checked).

    Returns
    -------
    prep : Prepared
    crop : CropFit
    model : LatticeModel
    fit : LatticeFit
        The whole-field fit, checked, in the bright-dot gauge.

    Raises
    ------
    ValueError, PatternNotFoundError
        As for :func:`fit_periodic`.
    """
    prep = prepare_image(image, roi, mask)
    carriers = locate_carriers(prep, period_range_px=period_range_px, false_alarm=false_alarm)
    crop = fit_crop(prep, carriers.kappa, carriers.theta, harmonics=harmonics, weighting=weighting)
    model = select_harmonics(crop, harmonics=harmonics)
    fit = fit_field(prep, crop, model, weighting=weighting, field=field)
    check_fit(fit, min_snr)
    return prep, crop, model, fit


def periodic_measurement(fit: LatticeFit, period_um: float, polarity: str) -> Measurement:
    """The :class:`~phasepose.Measurement` of a periodic pattern from a lattice fit.

    Parameters
    ----------
    fit : LatticeFit
        A checked fit in the bright-dot gauge (:func:`fit_periodic`).
    period_um : float
        Pattern period, um.
    polarity : {"bright", "dark"}
        Which features are the dots: the bright ones, at the fit's phase zero, or the dark
        ones, half a period from them along both axes.

    Returns
    -------
    Measurement
        ``theta`` in ``(-pi/4, pi/4]``; ``t`` of the dot nearest the image centre.
    """
    theta, k = reduce_quarter_turn(fit.theta)
    # The relabelling of the axes is a signed permutation of the phases: carry it into the covariance.
    phi = turn_phases(fit.phi - node_phase(polarity), k)
    flip = quarter_turn_matrix(k)
    c = phi * period_um / (2 * math.pi)  # the pattern point at the centre, um
    c = c - period_um * np.round(c / period_um)  # of the dot nearest the centre
    pixel = fit.kappa * period_um / (2 * math.pi)
    A = flip * period_um / (2 * math.pi)  # dc/dphi, um/rad
    cov = pose_covariance_matrix(fit, theta, c, period_um, A)
    return pose_measurement(c, theta, pixel, cov, A @ fit.cov[:2, :2] @ A.T, fit,
                            period_px=2 * math.pi / fit.kappa, n_pixels=fit.n_pixels, polarity=polarity,
                            dc_dphi=A)
