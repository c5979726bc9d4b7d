"""The stages of a measurement, in the order they run.

1. :func:`prepare_image`: validate the image, apply the roi and mask, ignore saturated
   pixels, subtract the mean.
2. :func:`locate_carriers`: the two fundamental spatial frequencies, from the spectrum.
3. :func:`fit_crop`: the lattice model (fundamentals and first cross terms) fitted to a
   central crop.
4. :func:`select_harmonics`: the harmonics worth modelling, judged on the crop.
5. :func:`fit_field`: the model with those harmonics fitted to the whole prepared region,
   rigid or affine (``field``; :func:`affine_supported` decides for ``"auto"``).
6. :func:`check_fit`: converged, with significant carriers; phases in the bright-dot gauge.
7. :func:`pose_covariance_matrix`: the covariance of the fitted phases, angle and scale
   carried to the pose; :func:`pose_measurement` reports the result.

The periodic path (:mod:`phasepose._periodic`) runs them once each; the coded path
(:mod:`phasepose._coded`) runs the crop stages again with the missing dots masked.
The method is described in ``docs/method.md``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

from ._aliasing import aliased_harmonics, commensurate, with_alias_bound
from ._errors import PatternNotFoundError
from ._geometry import (
    local_pose,
    local_pose_derivatives,
    rotation_derivative,
    rotation_matrix,
)
from ._lattice import (
    Grid,
    LatticeFit,
    alias_separations,
    binned_start,
    carrier_snr,
    component_bases,
    component_frequencies,
    component_sums,
    edge_taper,
    fit_lattice,
    mask_columns,
    phase_identifiable,
    synthesis_factors,
    wrap_frequencies,
)
from ._lattice.passes import BLOCK_BYTES
from ._measurement import DecodingInfo, FieldModel, Measurement
from ._spectrum import CarrierEstimate, find_carriers
from ._threads import split_rows
from ._validate import as_grey_image, region_weights, saturation_level

__all__ = [
    "DEFAULT_MIN_SNR",
    "WEIGHTINGS",
    "FIELDS",
    "AFFINE_FALSE_ALARM",
    "check_field",
    "affine_supported",
    "CANDIDATE_ORDERS",
    "check_weighting",
    "noise_rms",
    "Prepared",
    "prepare_image",
    "locate_carriers",
    "CropFit",
    "crop_window",
    "fit_crop",
    "affine_crop",
    "LatticeModel",
    "candidate_amplitudes",
    "amplitude_sigma_per_noise",
    "select_harmonics",
    "MASKED_CANDIDATE_ORDERS",
    "remove_fixed_harmonics",
    "field_taper",
    "fit_field",
    "MIN_COHERENCE",
    "MIN_CROP_PERIODS",
    "agrees_with",
    "check_fit",
    "pose_covariance_matrix",
    "field_model",
    "pose_measurement",
]

log = logging.getLogger(__name__)

#: Minimum amplitude signal-to-noise ratio of each fundamental carrier after the fit.
DEFAULT_MIN_SNR = 8.0
#: The accepted values of ``weighting``.
WEIGHTINGS = ("auto", "uniform")
#: The accepted values of ``field`` (the lattice's field model; ``docs/method.md``, "The
#: field model").
FIELDS = ("auto", "rigid", "affine")
#: Largest probability that ``field="auto"`` chooses the affine model for a rigid lattice
#: (:func:`affine_supported`, applied to the crop's fit and to the whole region's: half
#: of it each). A false alarm costs little: the affine fit of a rigid lattice is unbiased,
#: with a covariance that says so, and costs a few passes more; a test that misses a real
#: strain leaves a bias. So the rate is not made tiny: at 1e-3 the threshold (15.2) is
#: passed in half the trials by a strain of 3.8 of its standard deviations (noncentral
#: chi-square), where 1e-6 would need 5.3.
AFFINE_FALSE_ALARM = 1e-3
# The score statistic's threshold: chi-square with 2 degrees of freedom, whose survival
# function is exp(-x / 2), at half the false-alarm rate (two tests).
_AFFINE_THRESHOLD = -2.0 * math.log(0.5 * AFFINE_FALSE_ALARM)
#: Least displacement (px) that the strain the test finds must make at the corners of the
#: fitted region for ``field="auto"`` to fit the affine model. The test is exact for
#: noise; a deterministic misfit that the model leaves out also moves it (harmonics aliased
#: next to a modelled one, at periods close to a whole number of pixels, look like a slow
#: phase gradient), and on a large field with little noise even a tiny strain is
#: significant. Below 0.01 px at the corners a strain changes the rigid fit's phases by
#: at most 2 pi 0.01 / period rad at the edge, which biases neither the centre nor the
#: rotation (the strain's displacement is odd about the centre) measurably.
AFFINE_MIN_DISPLACEMENT_PX = 0.01
# The crop is always fitted with uniform weights; with weighting="auto" it also estimates
# the noise model, by which the whole field is then weighted.

_FUNDAMENTALS = [(1, 0), (0, 1)]
_FIRST_CROSS = [(1, 1), (1, -1)]
# Harmonics beyond the fundamentals, lowest orders first (one of each +-pair).
_CANDIDATES = [(1, 1), (1, -1), (2, 0), (0, 2), (2, 1), (1, 2), (2, -1), (1, -2), (2, 2), (2, -2),
               (3, 0), (0, 3), (3, 1), (1, 3), (3, -1), (1, -3), (3, 2), (2, 3), (3, -2), (2, -3),
               (4, 0), (0, 4), (4, 1), (1, 4), (4, -1), (1, -4), (3, 3), (3, -3),
               (5, 0), (0, 5), (5, 1), (1, 5), (5, -1), (1, -5)]
#: The orders that :func:`select_harmonics` considers, the fundamentals first (read-only).
CANDIDATE_ORDERS = np.array(_FUNDAMENTALS + _CANDIDATES)
CANDIDATE_ORDERS.setflags(write=False)


def _orders_up_to(top: int) -> np.ndarray:
    """:data:`CANDIDATE_ORDERS`, then every other order with ``n1^2 + n2^2 <= top^2 + 1`` (one
    of each +-pair), lowest first."""
    known = {tuple(int(v) for v in o) for o in CANDIDATE_ORDERS}
    more = [(a, b) for a in range(top + 1) for b in range(-top, top + 1)
            if (a > 0 or b > 0) and (a, b) not in known and a * a + b * b <= top * top + 1]
    more.sort(key=lambda o: (max(abs(o[0]), abs(o[1])), abs(o[0]) + abs(o[1]), -o[0], -o[1]))
    out = np.array([tuple(o) for o in CANDIDATE_ORDERS] + more)
    out.setflags(write=False)
    return out


# On a masked field (the missing dots of a coded target) the components are no longer
# orthogonal over the pixels: the mask's spectrum (the code's rows and columns of missing
# cells) spreads every component over a band of frequencies, and a harmonic aliased within
# that band of a fitted one biases the fit by an amount that changes with the view (rows of
# missing cells entering and leaving the field together). The harmonics of a masked crop are
# therefore estimated up to a higher order, by least squares, and those not fitted are taken
# out of the field before its fit (select_harmonics, remove_fixed_harmonics).
_MASKED_TOP_ORDER = 9
#: The orders that :func:`select_harmonics` estimates on a masked crop (read-only):
#: :data:`CANDIDATE_ORDERS` first, then every other order with ``|n|^2 <= 82`` (the optics
#: and the pixels attenuate the harmonics alike in every direction).
MASKED_CANDIDATE_ORDERS = _orders_up_to(_MASKED_TOP_ORDER)
# Least masked share of a crop for that (a few dusty pixels are not a mask whose spectrum
# matters).
_MIN_MASKED_SHARE = 0.05
# Jacobi iterations of the amplitudes on a masked crop, and the projected amplitude (in
# sigmas) from which a candidate is iterated (below it, its own projection is kept).
_AMPLITUDE_ITERATIONS = 4
_JACOBI_SNR = 3.0
# Largest change of every amplitude in an iteration (in sigmas), the model kept, after which
# the iterations stop early: the next one changes them by that times the contraction (the
# leakage: at most 0.15 measured on the crops of examples/benchmark_view_error.py and of
# the 2048^2 render of examples/benchmark_decoding.py), 0.03 sigma, nothing beside the
# significance threshold of 4 sigma. (Noise-free frames, whose sigma is the misfit of the
# crop fit, mostly take every iteration.)
_CONVERGED = 0.2
# Largest change of an amplitude in the last Jacobi iteration, as a share of it (plus its
# sigma), for its estimate to be trusted as a fixed component: an estimate that still
# oscillates by a fifth of itself takes out most of its harmonic; where the leakage is a
# tenth of a fundamental (a lattice turned at a period close to a whole number of pixels)
# spurious ones move by more than themselves.
_SETTLED = 0.5
# Most components modelled (fundamentals included): beyond, the least informative (~ a^2
# |n|^2) are dropped and the edge taper keeps them from biasing the fit. Below that, every
# significant harmonic is kept: leaving out weak ones costs more in bias than it saves in
# time.
_MAX_COMPONENTS = 20
_MIN_INFO_SHARE = 0.0
# Largest share of saturated pixels accepted.
_MAX_SATURATED = 0.25
# Fields of at least this many pixels start their fit on a 2 x 2 binned copy
# (phasepose._lattice.binned_start).
_BIN_MIN_PIXELS = 512 * 512
#: Fewest periods across a crop that :func:`fit_crop` halves when its fit does not converge.
MIN_CROP_PERIODS = 12


def check_weighting(weighting: str) -> None:
    """Check a ``weighting`` option.

    Parameters
    ----------
    weighting : str
        The option given to :func:`phasepose.measure`.

    Raises
    ------
    ValueError
        Not one of :data:`WEIGHTINGS`.
    """
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting must be 'auto' or 'uniform' (got {weighting!r})")


def check_field(field: str) -> None:
    """Check a ``field`` option.

    Parameters
    ----------
    field : str
        The option given to :func:`phasepose.measure`.

    Raises
    ------
    ValueError
        Not one of :data:`FIELDS`.
    """
    if field not in FIELDS:
        raise ValueError(f"field must be 'auto', 'rigid', 'affine' or 'lens' (got {field!r})")


def affine_supported(fit: LatticeFit, xi) -> bool:
    """Whether the data of a rigid fit call for the affine model (the test of ``field="auto"``).

    Rao's score test at the rigid optimum (:attr:`LatticeFit.score`): the residual's
    gradient along the two strains the rigid model leaves out, against its covariance.
    On a rigid lattice it exceeds the threshold with probability :data:`AFFINE_FALSE_ALARM`
    (half of it: the crop and the whole region are tested). The strain it finds must also
    move the region's corners by :data:`AFFINE_MIN_DISPLACEMENT_PX` or more.

    Parameters
    ----------
    fit : LatticeFit
        A rigid fit.
    xi : (numpy.ndarray, numpy.ndarray)
        Pixel coordinates of the fitted region's columns and rows from the image centre, px.

    Returns
    -------
    bool
    """
    if fit.carriers is not None or not fit.score > _AFFINE_THRESHOLD:
        return False
    corner = math.hypot(float(np.max(np.abs(xi[0]))), float(np.max(np.abs(xi[1]))))
    return bool(float(np.hypot(*fit.strain)) * corner >= AFFINE_MIN_DISPLACEMENT_PX)


def noise_rms(fit: LatticeFit) -> float:
    """The pixel noise of a lattice fit.

    Parameters
    ----------
    fit : LatticeFit

    Returns
    -------
    float
        Grey levels rms: the fit's noise estimate where it has one (which leaves out the
        misfit of unmodelled harmonics), else its residual rms.
    """
    return fit.noise_rms if math.isfinite(fit.noise_rms) else fit.residual_rms


# 1. Prepare the image ----------------------------------------------------------------------------


@dataclass
class Prepared:
    """An image made ready for fitting.

    Attributes
    ----------
    shape : (int, int)
        Shape ``(H, W)`` of the whole image, px.
    rows, cols : slice
        The region fitted (the roi, or the whole image).
    img : numpy.ndarray of float32
        The region, mean-subtracted, zero where masked (grey levels).
    weights : numpy.ndarray of float32 or None
        0/1 weights over the region; None when every pixel counts.
    xi : (numpy.ndarray, numpy.ndarray)
        Pixel coordinates of the region's columns and rows from the image centre, px.
    """

    shape: tuple[int, int]
    rows: slice
    cols: slice
    img: np.ndarray
    weights: np.ndarray | None
    xi: tuple[np.ndarray, np.ndarray]


def _coords(shape, rows: slice, cols: slice):
    """Pixel coordinates (columns, rows) of ``rows x cols`` from the centre of an image of ``shape``."""
    H, W = shape
    xi_x = np.arange(cols.start, cols.stop) - (W - 1) / 2.0
    xi_y = np.arange(rows.start, rows.stop) - (H - 1) / 2.0
    return xi_x, xi_y


def _integer_sum(region: np.ndarray, lo, hi) -> int:
    """Exact sum of an integer image.

    8- and 16-bit unsigned images with contiguous rows: OpenCV's sum (a double
    accumulator of integers, exact below 2^53, which no image reaches: 2^37 pixels of
    65535), much faster than numpy's converting reduction. Else numpy, with a 32-bit
    accumulator where it cannot overflow (faster than a 64-bit one).
    """
    if region.dtype in (np.uint8, np.uint16) and region.strides[1] == region.itemsize:
        return int(cv2.sumElems(region)[0])
    wide = lo < 0 or float(hi) * region.size >= 2.0**32
    return int(region.sum(dtype=np.int64 if wide else np.uint32))


def _minus_mean(region: np.ndarray, mean: np.float32) -> np.ndarray:
    """``region - mean`` as float32. 8- and 16-bit images with contiguous rows: by OpenCV,
    faster than numpy's converting subtraction and the same to the bit (each pixel is an
    integer below 2^24 less one float32, rounded once)."""
    if region.dtype in (np.uint8, np.uint16) and region.strides[1] == region.itemsize:
        return cv2.subtract(region, float(mean), dtype=cv2.CV_32F)
    return np.subtract(region, mean, dtype=np.float32)


def prepare_image(image, roi=None, mask=None) -> Prepared:
    """Validate an image, apply ``roi`` and ``mask``, ignore saturated pixels, subtract the mean.

    Parameters
    ----------
    image, roi, mask
        As for :func:`phasepose.measure`.

    Returns
    -------
    Prepared

    Raises
    ------
    ValueError
        Wrong shape, dtype, NaN/inf, bad roi or mask.
    PatternNotFoundError
        More than a quarter of the pixels saturated, fewer than 10 % left after masking, or
        a constant image.
    """
    arr = as_grey_image(image)
    (rows, cols), weights = region_weights(arr.shape, roi, mask)
    region = arr[rows, cols]
    sat = saturation_level(arr)
    integer = np.issubdtype(arr.dtype, np.integer)
    hi = region.max() if integer else None
    # unsigned images are never below 0 (their constancy is told by the sum, below)
    lo = (0 if np.issubdtype(arr.dtype, np.unsignedinteger) else region.min()) if integer else None
    if sat is not None and hi >= sat:
        saturated = region >= sat
        n_sat = int(saturated.sum())
        if n_sat > _MAX_SATURATED * region.size:
            raise PatternNotFoundError(
                f"{100 * n_sat / region.size:.0f} % of the pixels are saturated (at {sat:g}); "
                "reduce the exposure or the illumination"
            )
        w_sat = (~saturated).astype(np.float32)
        weights = w_sat if weights is None else weights * w_sat
    n_used = region.size if weights is None else float(weights.sum())
    if n_used < 0.1 * region.size:
        raise PatternNotFoundError("fewer than 10 % of the pixels are left after masking")
    if weights is None:
        # integer images: an exact integer sum; the mean only centres the data (a0 is fitted)
        if not integer:
            total = region.sum(dtype=np.float64)
        else:
            total = _integer_sum(region, lo, hi)
            # every pixel at the maximum (unsigned), or minimum == maximum (signed): constant
            if lo == hi or int(total) == int(hi) * region.size:
                raise PatternNotFoundError("the image is constant: no lattice to measure")
        img = _minus_mean(region, np.float32(float(total) / n_used))
    else:
        img = np.array(region, dtype=np.float32)
        mean = float((img * weights).sum(dtype=np.float64)) / n_used
        img -= np.float32(mean)
        img *= weights
    if (not integer or weights is not None) and not np.any(img):
        raise PatternNotFoundError("the image is constant: no lattice to measure")
    return Prepared(arr.shape, rows, cols, img, weights, _coords(arr.shape, rows, cols))


# 2. Find the carriers ----------------------------------------------------------------------------


def locate_carriers(prep: Prepared, *, period_range_px, false_alarm: float, superlattice: int = 1,
                    dot_fraction: float = 0.5) -> CarrierEstimate:
    """The lattice's two fundamental carriers in the prepared image (:func:`phasepose._spectrum.find_carriers`).

    Parameters
    ----------
    prep : Prepared
    period_range_px : (float, float)
        Accepted lattice periods, px.
    false_alarm : float
        Probability that white noise alone passes the peak test.
    superlattice : int
        3 for the Megarena code's 3x3 super-cell, 1 for a periodic lattice.
    dot_fraction : float
        Dot side over period.

    Returns
    -------
    CarrierEstimate

    Raises
    ------
    PatternNotFoundError
        No significant square lattice in the period range, or too few periods in view.
    """
    return find_carriers(prep.img, prep.weights, period_range_px=period_range_px, false_alarm=false_alarm,
                         superlattice=superlattice, dot_fraction=dot_fraction)


# 3. Fit a central crop ---------------------------------------------------------------------------


@dataclass
class CropFit:
    """The lattice fit of a central crop, and what the following stages need of it.

    Attributes
    ----------
    fit : LatticeFit
        The fit of the fundamentals (and first cross terms when harmonics are modelled).
    window : (slice, slice)
        The crop's rows and columns within the prepared region.
    image : numpy.ndarray of float32
        The crop of the prepared image, times ``weights``.
    weights : numpy.ndarray or None
        0/1 weights over the crop, None when every pixel counts.
    xi : (numpy.ndarray, numpy.ndarray)
        Pixel coordinates of the crop's columns and rows from the image centre, px.
    taper : (numpy.ndarray, numpy.ndarray)
        The edge taper of the fit along the columns and the rows.
    taper_px : float
        Width of the edge taper, px.
    """

    fit: LatticeFit
    window: tuple[slice, slice]
    image: np.ndarray
    weights: np.ndarray | None
    xi: tuple[np.ndarray, np.ndarray]
    taper: tuple[np.ndarray, np.ndarray]
    taper_px: float

    @property
    def shape(self) -> tuple[int, int]:
        """Shape of the crop, px."""
        rs, cs = self.window
        return (rs.stop - rs.start, cs.stop - cs.start)


def crop_window(prep: Prepared, period: float) -> tuple[slice, slice]:
    """Central crop of about 24 periods of the prepared region.

    Parameters
    ----------
    prep : Prepared
    period : float
        Lattice period, px.

    Returns
    -------
    (slice, slice)
        Rows and columns of the crop: a square of ``max(256, 24 period)`` px, or less where
        the region is smaller.
    """
    side = int(max(256, 24 * period))
    H, W = prep.img.shape
    ch, cw = min(H, side), min(W, side)
    r0, c0 = (H - ch) // 2, (W - cw) // 2
    return slice(r0, r0 + ch), slice(c0, c0 + cw)


def fit_crop(prep: Prepared, kappa: float, theta: float, *, harmonics: bool, weighting: str, phi=None,
             crop_weights=None, window=None, contraction=None, noise_var=None) -> CropFit:
    """Fit the fundamentals (and, with ``harmonics``, the first cross terms) to a central crop.

    Parameters
    ----------
    prep : Prepared
    kappa, theta : float
        Starting wavenumber (rad/px) and direction (rad) of the first carrier.
    harmonics : bool
        Whether harmonics are to be modelled (the first cross terms are fitted here).
    weighting : {"auto", "uniform"}
        ``"auto"``: the noise model is estimated on the crop (the crop fit itself stays
        uniform-weighted).
    phi : array_like (2,), optional
        Starting phases, rad.
    crop_weights : numpy.ndarray, optional
        0/1 weights over ``window`` alone that replace the prepared weights there, e.g. to
        mask the missing dots of a coded target.
    window : (slice, slice), optional
        The crop (default :func:`crop_window`).
    contraction, noise_var : float, optional
        The expected Gauss-Newton contraction and the residual variance per pixel (grey
        levels^2) (:func:`fit_lattice`), e.g. of the previous frame's crop fit: a start
        already close to the optimum then takes one cheap pass.

    Returns
    -------
    CropFit
        When the crop is smaller than the region its fit skips the final synthesising pass
        (:func:`fit_lattice`): the whole-field fit that follows makes its own. When the fit
        of the default crop does not converge, that of the largest central crop of a half,
        a quarter ... of its side (at least :data:`MIN_CROP_PERIODS` periods and 64 px)
        that does, if any.
    """
    period = 2 * math.pi / kappa
    rs, cs = window if window is not None else crop_window(prep, period)
    if crop_weights is not None:
        sub_w = crop_weights
    else:
        sub_w = None if prep.weights is None else prep.weights[rs, cs]
    sub = prep.img[rs, cs] if sub_w is None else prep.img[rs, cs] * sub_w
    xi = (prep.xi[0][cs], prep.xi[1][rs])
    H, W = prep.img.shape
    orders = np.array(_FUNDAMENTALS + (_FIRST_CROSS if harmonics else []))
    # The crop fit is always tapered, over two periods (at most 1/8 of the side): the leakage
    # of the harmonics it does not model then no longer biases it, for a few % of variance.
    taper_px = min(2.0 * period, min(H, W) / 8.0)
    ch, cw = sub.shape
    taper = (edge_taper(cw, taper_px), edge_taper(ch, taper_px))
    fit = fit_lattice(sub, xi, sub_w, kappa=kappa, theta=theta, phi=phi, orders=orders,
                      weighting="uniform", estimate_variance=weighting == "auto", taper=taper,
                      finish=(ch, cw) == (H, W), contraction=contraction, noise_var=noise_var)
    crop = CropFit(fit, (rs, cs), sub, sub_w, xi, taper, taper_px)
    side = min(ch, cw) // 2
    while not crop.fit.converged and window is None and crop_weights is None and side >= max(
            MIN_CROP_PERIODS * period, 64):
        # The rigid model does not hold over the crop (a pixel size or axes that vary fast
        # over the field): a central crop of half the side, where it holds better. The
        # whole-field fit grows back from it (:func:`fit_field`).
        r0, c0 = rs.start + (ch - side) // 2, cs.start + (cw - side) // 2
        inner = fit_crop(prep, kappa, theta, harmonics=harmonics, weighting=weighting, phi=phi,
                         window=(slice(r0, r0 + side), slice(c0, c0 + side)))
        if inner.fit.converged:
            log.info("the fit of the %d x %d px crop did not converge; that of its central %d px did", ch, cw, side)
            return inner
        side //= 2
    return crop


def affine_crop(prep: Prepared, crop: CropFit) -> CropFit | None:
    """The crop refitted with the affine model, from its rigid fit, as the crop was fitted.

    Parameters
    ----------
    prep : Prepared
    crop : CropFit
        A rigid crop fit.

    Returns
    -------
    CropFit or None
        The same window, weights and taper with the affine fit of the crop's components;
        None when it does not converge or does not agree with the rigid one
        (:func:`agrees_with`).
    """
    fit = crop.fit
    H, W = prep.img.shape
    affine = fit_lattice(crop.image, crop.xi, crop.weights, kappa=fit.kappa, theta=fit.theta, phi=fit.phi,
                         orders=fit.orders, amps=fit.amps, a0=fit.a0, noise_var=noise_rms(fit) ** 2,
                         weighting="uniform", estimate_variance=False, variance=fit.variance, taper=crop.taper,
                         finish=crop.shape == (H, W), field="affine")
    if not (affine.converged and agrees_with(affine, fit)):
        return None
    affine.score, affine.strain = fit.score, fit.strain
    return CropFit(affine, crop.window, crop.image, crop.weights, crop.xi, crop.taper, crop.taper_px)


# 4. Select the harmonics -------------------------------------------------------------------------


@dataclass
class LatticeModel:
    """The components to fit to the whole field.

    Attributes
    ----------
    orders : numpy.ndarray of int, shape (M, 2)
        Harmonic orders, the two fundamentals first.
    amps : numpy.ndarray, shape (M,)
        Their starting amplitudes (grey levels).
    complete : bool
        Nothing significant left out: the whole-field fit then needs no edge taper.
    fixed_orders : numpy.ndarray of int, shape (F, 2), or None
        Significant harmonics of a masked field that are not fitted: their estimate on the
        crop is taken out of the field before its fit (:func:`remove_fixed_harmonics`).
        None: not estimated (then :func:`remove_fixed_harmonics` estimates them on a
        masked crop).
    fixed_amps : numpy.ndarray, shape (F,), or None
        Their amplitudes at the crop fit's phases (grey levels).
    """

    orders: np.ndarray
    amps: np.ndarray
    complete: bool
    fixed_orders: np.ndarray | None = None
    fixed_amps: np.ndarray | None = None


def _masked(crop: CropFit) -> bool:
    """Whether the crop is masked enough for the masked selection (:data:`MASKED_CANDIDATE_ORDERS`)."""
    return crop.weights is not None and 1.0 - float(np.mean(crop.weights)) >= _MIN_MASKED_SHARE


def _apart(wrapped: np.ndarray, min_sep: float, first=(), near=None) -> list[int]:
    """Indices of frequencies (lowest first) that are each at least ``min_sep`` from those
    taken before them and from their conjugates; ``first`` are taken whatever they are
    (``near``: ``alias_separations(wrapped) < min_sep``, if made already)."""
    if near is None:
        near = alias_separations(wrapped) < min_sep
    taken = list(first)
    blocked = near[taken].any(axis=0) if taken else np.zeros(len(wrapped), dtype=bool)
    blocked[taken] = True
    for j in range(len(wrapped)):
        if not blocked[j]:
            taken.append(j)
            blocked |= near[j]
    return taken


def candidate_amplitudes(crop: CropFit, orders: np.ndarray = CANDIDATE_ORDERS) -> tuple[np.ndarray, float]:
    """The amplitudes of candidate orders on the crop, as :func:`select_harmonics` judges them.

    Parameters
    ----------
    crop : CropFit
    orders : numpy.ndarray of int (K, 2)
        The orders (default :data:`CANDIDATE_ORDERS`), the fundamentals first.

    Returns
    -------
    amps : numpy.ndarray (K,)
        Signed amplitudes at the crop fit's phases (grey levels): by tapered projection,
        and on a masked crop by least squares (:func:`_masked_amplitudes`).
    sigma : float
        Their standard uncertainty under the crop fit's noise level (grey levels).
    """
    if _masked(crop):
        amps, _, sigma = _masked_projections(crop, orders)
        return amps, sigma
    amps, sigma, _ = _projections(crop, orders)
    return amps, sigma


def _projections(crop: CropFit, orders, bases=None) -> tuple[np.ndarray, float, Grid]:
    """The tapered projections of the crop on ``orders`` as amplitudes, their sigma, and the
    grid (``bases``: the orders' factors over it, if already made)."""
    fit, cand, xi = crop.fit, np.asarray(orders), crop.xi
    grid = Grid(xi[0], xi[1], crop.weights, crop.taper) if bases is None else bases.grid
    if bases is None:
        bases = component_bases(cand, fit.kappa, fit.theta, grid, fit.carriers)
    # The image is mean-subtracted (and weighted): the tapered projection is the amplitude of
    # each order. Untapered, the leakage of the strong components (~a / (pi * bins away))
    # made absent orders look significant.
    S = component_sums(crop.image, cand @ fit.phi, bases)
    # the noise alone: a large misfit from the harmonics not yet modelled must not hide them
    return S.real / (0.5 * grid.moments[0, 0]), noise_rms(fit) * amplitude_sigma_per_noise(grid), grid


def amplitude_sigma_per_noise(grid: Grid) -> float:
    """The standard uncertainty of an amplitude by tapered projection over ``grid`` (as
    :func:`candidate_amplitudes` makes them), per grey level of white pixel noise:
    ``sqrt(2 sum t^2) / sum t``, ``t`` the taper (times the mask) over the pixels.

    Parameters
    ----------
    grid : Grid

    Returns
    -------
    float
        Dimensionless (grey levels of amplitude per grey level rms of noise).
    """
    return math.sqrt(2.0 * grid.moments2[0, 0]) / grid.moments[0, 0]


def _masked_projections(crop: CropFit, orders) -> tuple[np.ndarray, np.ndarray, float]:
    """The least-squares amplitudes of ``orders`` on a masked crop (:func:`_masked_amplitudes`),
    whether each settled, and their sigma.

    A lattice of dots half a period wide (the Megarena target's) has the half-wave symmetry
    ``g(psi + pi) = 1 - g(psi)`` along each axis, which blur and pixel integration keep: its
    harmonics with an even index (other than 0) vanish. Where no candidate of
    :data:`CANDIDATE_ORDERS` (the orders up to 5 that the model may fit, 20 of them with an
    even index) with an even index is significant enough to enter the model of the
    iterations, the other orders with one (68 of the 130 :data:`MASKED_CANDIDATE_ORDERS`)
    are not estimated (amplitude 0, not settled): for dots of a width off half the period by
    ``d`` periods, the harmonics with an even index ``2m`` scale as ``sin(2 pi m d) / (2 pi
    m)``, about ``d`` at every ``m``, times the optics' and pixels' attenuation, which grows
    with the order; those left out are then no larger than the ones estimated, which are not
    significant. Otherwise every order is estimated.
    """
    fit, cand = crop.fit, np.asarray(orders)
    grid = Grid(crop.xi[0], crop.xi[1], crop.weights, crop.taper)
    sigma = noise_rms(fit) * amplitude_sigma_per_noise(grid)
    even = np.any((cand % 2 == 0) & (cand != 0), axis=1)
    low = np.any(np.all(cand[:, None, :] == CANDIDATE_ORDERS[None], axis=2), axis=1)
    half = low | ~even
    if not half.all():
        amps_h, settled_h = _least_squares(crop, grid, cand[half], sigma)
        threshold = max(_JACOBI_SNR * sigma, 1e-4 * float(np.max(np.abs(amps_h[:2]))))  # as the iterations'
        if not np.any(np.abs(amps_h[even[half]]) >= threshold):
            amps, settled = np.zeros(len(cand)), np.zeros(len(cand), dtype=bool)
            amps[half], settled[half] = amps_h, settled_h
            return amps, settled, sigma
    amps, settled = _least_squares(crop, grid, cand, sigma)
    return amps, settled, sigma


def _least_squares(crop: CropFit, grid: Grid, cand: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_masked_amplitudes` of the orders ``cand`` (the fundamentals first) on the crop."""
    fit = crop.fit
    bases = component_bases(cand, fit.kappa, fit.theta, grid, fit.carriers)
    project = _amplitude_projector(bases, grid, cand @ fit.phi)
    return _masked_amplitudes(crop, grid, cand, None, sigma, bases, project)


def _amplitude_projector(bases, grid: Grid, Phi: np.ndarray):
    """The amplitudes by tapered projection (as :func:`_projections`) of crop-sized images on
    the components of ``bases`` at phases ``Phi``, as a function of the image.

    The taper is applied to the factors once and the column factors cast to float32 once:
    the Jacobi iterations of :func:`_masked_amplitudes` project the crop's residual on
    every candidate several times.
    """
    K = bases.M
    cols32 = np.multiply(bases.col_cs, grid.tx[:, None], dtype=np.float32)  # (W, 2K): tx [cos, sin] of wx x
    cy, sy = bases.row_cs[:, :K] * grid.ty[:, None], bases.row_cs[:, K:] * grid.ty[:, None]  # ty [cos, sin] wy y
    scale = 0.5 * grid.moments[0, 0]
    c_phi, s_phi = np.cos(Phi) / scale, np.sin(Phi) / scale

    def project(D: np.ndarray) -> np.ndarray:
        Z = np.matmul(D, cols32).astype(float)  # per row: [C, S] = [sum D cos wx x, sum D sin wx x]
        C, S = Z[:, :K], Z[:, K:]
        # Re e^{i Phi} sum_rows (cy + i sy)(C + i S)
        re = np.einsum("rk,rk->k", cy, C) - np.einsum("rk,rk->k", sy, S)
        im = np.einsum("rk,rk->k", sy, C) + np.einsum("rk,rk->k", cy, S)
        return c_phi * re - s_phi * im

    return project


def _masked_amplitudes(crop: CropFit, grid: Grid, cand: np.ndarray, amps: np.ndarray, sigma: float,
                       bases=None, project=None) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares amplitudes of the candidates on a masked crop, from their projections
    (``bases``: the candidates' factors over ``grid``, and ``project`` their
    :func:`_amplitude_projector`, if already made).

    Under a large mask the projections are not orthogonal: the mask's spectrum spreads each
    component, and a strong one leaks into the projection of a weak one a few tenths of a
    radian per pixel away by a few % of its amplitude, enough to hide a fifth-order harmonic.
    Jacobi iterations give the least-squares amplitudes: the model of the significant
    candidates (those within half a frequency bin of a lower one cannot be told from it and
    are left out) is subtracted and every candidate's projection of the residual added to
    its amplitude; the contraction is that leakage. A candidate that the leakage hid at
    first is taken into the model once it shows. ``amps`` None: they start from the crop
    fit's own components (fitted under the mask: the strongest leakage, the fundamentals'
    and first cross terms', is out of the first projections) and the projections of its
    residual.
    """
    fit = crop.fit
    omega = component_frequencies(cand, fit.kappa, fit.theta) if fit.carriers is None else cand @ fit.carriers
    wrapped = wrap_frequencies(omega)
    min_sep = math.pi / min(crop.shape)
    if bases is None:
        bases = component_bases(cand, fit.kappa, fit.theta, grid, fit.carriers)
    M = bases.M
    Phi = cand @ fit.phi
    if project is None:
        project = _amplitude_projector(bases, grid, Phi)
    w = crop.weights
    if amps is None:
        # the crop fit's orders among the candidates (the fundamentals and first cross terms)
        where = [np.flatnonzero(np.all(cand == o, axis=1)) for o in fit.orders]
        found = [k for k, at in enumerate(where) if len(at)]
        own = np.array([where[k][0] for k in found], dtype=int)
        start = np.zeros(len(cand))
        start[own] = fit.amps[found]
        cs = np.concatenate([own, M + own])
        left, right_t = synthesis_factors(fit.a0, start[own], Phi[own],
                                          type(bases)(bases.col_cs[:, cs], bases.row_cs[:, cs], grid))
        residual = crop.image - (left @ right_t) * w
        amps = start + project(residual)
        a0 = fit.a0 + float(np.sum(residual)) / float(grid.n)
    else:
        a0 = float(np.sum(crop.image)) / float(grid.n)
    a_ref = float(np.max(np.abs(amps[:2])))
    est = amps.copy()  # the model's amplitudes (in the model) or the residual's projection (not)
    prev, last = est, None
    chosen: dict[bytes, np.ndarray] = {}  # the strong set is mostly the same from one iteration to the next
    near_first = None  # the pairs of the first strong set: later ones are mostly within it
    residual = np.empty_like(crop.image)
    for _ in range(_AMPLITUDE_ITERATIONS):
        strong = (np.abs(est) >= _JACOBI_SNR * sigma) & (np.abs(est) >= 1e-4 * a_ref)
        strong[:2] = True
        idx = np.flatnonzero(strong)
        key = idx.tobytes()
        if key not in chosen:
            if near_first is None:
                near_first = (idx, alias_separations(wrapped[idx]) < min_sep)
            base, near = near_first
            at = np.searchsorted(base, idx)
            within = at < len(base)
            within[within] = base[at[within]] == idx[within]
            sub_near = near[np.ix_(at, at)] if within.all() else None
            chosen[key] = idx[_apart(wrapped[idx], min_sep, first=(0, 1), near=sub_near)]
        idx = chosen[key]
        if last is not None and np.array_equal(idx, last) and np.max(np.abs(est - prev)) <= _CONVERGED * sigma:
            break  # the same model, and the next iteration would move no estimate by more
        prev, last = est, idx
        a = np.zeros(len(cand))
        a[idx] = est[idx]
        cs = np.concatenate([idx, M + idx])
        sub = type(bases)(bases.col_cs[:, cs], bases.row_cs[:, cs], grid)
        left, right_t = synthesis_factors(a0, a[idx], Phi[idx], sub)
        np.matmul(left, right_t, out=residual)
        residual *= w
        np.subtract(crop.image, residual, out=residual)
        est = a + project(residual)
        a0 += float(np.sum(residual)) / float(grid.n)
    # Where the leakage is large (near-integer periods, turned lattices: up to a tenth of a
    # fundamental's amplitude in a weak harmonic's projection) the iterations contract
    # slowly and the last estimates are still moving: those are not trusted.
    settled = np.abs(est - prev) <= _SETTLED * np.abs(est) + sigma
    return est, settled


def select_harmonics(crop: CropFit, *, harmonics: bool) -> LatticeModel:
    """The orders worth modelling, judged on the crop (cheap; what is insignificant there adds
    little on the whole field).

    Kept: the fundamentals, then the harmonics of significant amplitude whose phase can be
    identified and which do not alias onto a lower order already kept, at most
    ``_MAX_COMPONENTS`` in all (the most informative, ~ a^2 |n|^2). The model is complete
    when nothing significant is left out, and nothing significant sits at the highest
    candidate orders, beyond which more may hide. On a masked crop (the missing dots of a
    coded target) the amplitudes are least-squares ones, and the significant harmonics up
    to order :data:`_MASKED_TOP_ORDER` that are not kept, but can be told apart from those
    that are, are returned as fixed components (:func:`remove_fixed_harmonics`).

    Parameters
    ----------
    crop : CropFit
    harmonics : bool
        False: the fundamentals alone (an incomplete model).

    Returns
    -------
    LatticeModel
    """
    fit = crop.fit
    if not harmonics:
        return LatticeModel(fit.orders[:2], fit.amps[:2], False)
    masked = _masked(crop)
    every = MASKED_CANDIDATE_ORDERS if masked else CANDIDATE_ORDERS
    n_side = min(crop.shape)
    omega_all = component_frequencies(every, fit.kappa, fit.theta) if fit.carriers is None else every @ fit.carriers
    if masked:
        amp_all, settled, sigma = _masked_projections(crop, every)
    else:
        amp_all, sigma, _ = _projections(crop, every)
    K = len(CANDIDATE_ORDERS)
    cand, omega, amp = every[:K], omega_all[:K], amp_all[:K]
    complete = True
    min_sep = 2 * np.pi * 0.5 / n_side  # half a bin: closer aliases cannot be told apart
    wrapped = wrap_frequencies(omega)
    a_ref = float(np.max(np.abs(amp[:2])))
    # significant against the noise, and not numerically nil (noise-free images)
    significant = (np.abs(amp) >= 4.0 * sigma) & (np.abs(amp) >= 1e-4 * a_ref)
    # near DC or aliased onto its own conjugate (Nyquist): phase not identifiable
    identifiable = phase_identifiable(wrapped, min_sep)
    # the fundamentals, then the significant identifiable harmonics, lowest orders first
    cands = np.concatenate([[0, 1], 2 + np.flatnonzero((significant & identifiable)[2:])])
    # pairwise distances of their wrapped frequencies, and of one to the other's conjugate
    near = (alias_separations(wrapped[cands]) < min_sep).tolist()  # lists: the loop below is short
    high = (np.max(np.abs(cand[cands]), axis=1) >= 4).tolist()
    kept = [0, 1]  # indices into cands
    for j in range(2, len(cands)):
        if high[j]:
            complete = False  # significant high orders: still higher ones may matter
        if any(near[j][k] for k in kept):
            complete = False  # collides with a lower order already kept
        else:
            kept.append(j)
    # a harmonic whose sampled frequency an order left out shares (docs/method.md, "Commensurate periods")
    sub = cands[kept]
    aliased = aliased_harmonics(cand[sub], omega[sub], amp[sub], sigma, min_sep, fit.carrier_matrix(),
                                (cand, omega, amp, sigma))
    if np.any(aliased):
        complete = False
        kept = [k for k, a in zip(kept, aliased) if not a]
    keep = cands[kept].tolist()
    info = amp[keep] ** 2 * np.sum(cand[keep] ** 2, axis=1)  # position information ~ a^2 |n|^2
    rank = np.argsort(-info[2:]) + 2
    floor = _MIN_INFO_SHARE * float(info.sum())
    chosen = [k for k in rank[: _MAX_COMPONENTS - 2] if info[k] >= floor]
    if len(chosen) < len(keep) - 2:
        complete = False
    keep = [0, 1] + sorted(np.array(keep)[chosen].tolist())
    model = LatticeModel(cand[keep], amp[keep], complete)
    if masked:
        model.fixed_orders, model.fixed_amps = _fixed_harmonics(every, omega_all, amp_all, sigma, keep, min_sep,
                                                                settled)
    return model


def _fixed_for(crop: CropFit, orders: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The fixed components of a masked crop for a model of ``orders`` chosen elsewhere (the
    selection of an earlier frame): as :func:`select_harmonics` finds them."""
    fit, every = crop.fit, MASKED_CANDIDATE_ORDERS
    omega = component_frequencies(every, fit.kappa, fit.theta) if fit.carriers is None else every @ fit.carriers
    amps, settled, sigma = _masked_projections(crop, every)
    index = {tuple(int(v) for v in o): k for k, o in enumerate(every)}
    keep = [index[(int(a), int(b))] if (int(a), int(b)) in index else index[(-int(a), -int(b))] for a, b in orders
            if (int(a), int(b)) in index or (-int(a), -int(b)) in index]
    return _fixed_harmonics(every, omega, amps, sigma, keep, math.pi / min(crop.shape), settled)


def _fixed_harmonics(every, omega, amp, sigma: float, keep, min_sep: float, settled):
    """The significant identifiable candidates whose estimate settled, not in ``keep`` and
    apart from every kept one and from each other (lowest orders first): orders and
    amplitudes."""
    wrapped = wrap_frequencies(omega)
    a_ref = float(np.max(np.abs(amp[:2])))
    ok = (np.abs(amp) >= 4.0 * sigma) & (np.abs(amp) >= 1e-4 * a_ref) & phase_identifiable(wrapped, min_sep) & settled
    ok[keep] = False
    idx = np.concatenate([np.asarray(keep, dtype=int), np.flatnonzero(ok)])
    taken = _apart(wrapped[idx], min_sep, first=range(len(keep)))
    fixed = idx[[t for t in taken if t >= len(keep)]]
    return every[fixed], amp[fixed]


def remove_fixed_harmonics(image: np.ndarray, weights: np.ndarray | None, prep: Prepared, crop: CropFit,
                           model: LatticeModel, taper=None) -> Grid | None:
    """Subtract the model's fixed components (at the crop fit's phases) from an image and mask
    it: ``image = (image - fixed) * weights``, in place, in one pass over the pixels that
    also sums the mask's moments for the grid of the field's fit.

    On a masked field the fit's components are not orthogonal to the harmonics it leaves out
    (:func:`_masked_amplitudes`): a harmonic aliased within the band of the mask's spectrum
    of a fitted one biases the fit, by an amount that changes from view to view with the
    rows of missing cells in the field. Taken out at their crop estimate, they no longer do.

    Parameters
    ----------
    image : numpy.ndarray (H, W) float32
        The prepared image (or it times ``weights``: the same result); changed in place.
    weights : numpy.ndarray (H, W) or None
        The 0/1 weights of the fit (None: none).
    prep : Prepared
    crop : CropFit
        The crop whose fit's phases and carriers place the components.
    model : LatticeModel
        Its fixed components; where they were not estimated (None) and the crop is masked,
        those of the crop for the model's orders.
    taper : (tx (W,), ty (H,)) or None
        The taper of the field's fit (:func:`field_taper`).

    Returns
    -------
    Grid or None
        The grid of the field's fit (``prep.xi``, ``weights``, ``taper``), the mask's
        moments summed in this pass; None without ``weights``.
    """
    orders, amps = model.fixed_orders, model.fixed_amps
    if orders is None and _masked(crop):
        orders, amps = _fixed_for(crop, model.orders)
    # Where the period is commensurate with the pixel grid the harmonics share sampled
    # frequencies over the field: their crop estimates hold the components they alias onto,
    # and the fit's alias bound (phasepose._aliasing) counts them as left in the field. They
    # stay in (examples/benchmark_commensurate.py: taken out, they put a noise-free coded
    # 512 px frame at 6.02 px per period 47 nm off, at 6 sigmas).
    fixed = orders is not None and len(orders) > 0 and not commensurate(crop.fit.carrier_matrix(), image.shape)
    if not fixed and weights is None:
        return None
    if fixed:
        fit = crop.fit
        bases = component_bases(orders, fit.kappa, fit.theta, Grid(prep.xi[0], prep.xi[1], None), fit.carriers)
        left, right_t = synthesis_factors(0.0, amps, orders @ fit.phi, bases)
        left, right_t = left[:, :-1], right_t[:-1]  # (the mean level's term: nil)
    H, W = image.shape
    cols = None if weights is None else mask_columns(prep.xi[0], taper)
    moment_rows = None if weights is None else np.empty((H, cols.shape[1]), dtype=np.float32)
    rows = max(8, BLOCK_BYTES // (4 * max(W, 1)))  # as the fit's passes do

    def work(r_start, r_stop):  # the rows of one thread, by blocks, with its own buffer
        buf = np.empty((min(rows, r_stop - r_start), W), dtype=np.float32) if fixed else None
        for r0 in range(r_start, r_stop, rows):
            r1 = min(r_stop, r0 + rows)
            part = image[r0:r1]
            if fixed:
                block = buf[:r1 - r0]
                np.matmul(left[r0:r1], right_t, out=block)
                part -= block
            if weights is not None:
                part *= weights[r0:r1]
                np.matmul(weights[r0:r1], cols, out=moment_rows[r0:r1])  # the block is in cache

    split_rows(work, H, W, align=rows)
    return None if weights is None else Grid(prep.xi[0], prep.xi[1], weights, taper, rows=moment_rows)


def field_taper(prep: Prepared, crop: CropFit, model: LatticeModel):
    """The edge taper of the fit of ``model`` to the whole region (:func:`fit_field`): none
    when the model is complete, else one of the crop's taper width (px).

    Parameters
    ----------
    prep : Prepared
    crop : CropFit
    model : LatticeModel

    Returns
    -------
    (tx (W,), ty (H,)) or None
    """
    if model.complete:
        return None
    H, W = prep.img.shape
    return edge_taper(W, crop.taper_px), edge_taper(H, crop.taper_px)


# 5. Fit the whole field --------------------------------------------------------------------------


def _candidates(crop: CropFit):
    """The candidate orders, their frequencies and amplitudes on the crop (:func:`candidate_amplitudes`)."""
    return (CANDIDATE_ORDERS, CANDIDATE_ORDERS @ crop.fit.carrier_matrix(), *candidate_amplitudes(crop))


@with_alias_bound(_candidates)
def fit_field(prep: Prepared, crop: CropFit, model: LatticeModel, *, weighting: str, weights=None,
              masked_image=None, field: str = "auto", grid: Grid | None = None) -> LatticeFit:
    """Fit ``model`` to the whole prepared region, from the crop fit.

    Parameters
    ----------
    prep : Prepared
    crop : CropFit
    model : LatticeModel
    weighting : {"auto", "uniform"}
        As for :func:`phasepose.measure`.
    weights : numpy.ndarray, optional
        0/1 weights over the region that replace the prepared ones.
    masked_image : numpy.ndarray, optional
        ``prep.img * weights`` already (the caller may have formed it in place).
    field : {"rigid", "affine", "auto"}
        The field model (:func:`phasepose.measure`). ``"auto"``: the rigid fit, unless
        the score test of the crop's fit or of the rigid fit of the region calls for the
        affine model (:func:`affine_supported`) and the affine fit converges and agrees
        with the crop's, or the rigid fit does not hold over the region (below) and the
        affine one does. A crop fit that is affine already (:func:`affine_crop`) is
        carried on affine.
    grid : Grid, optional
        The grid of the region under ``weights`` with the rigid fit's taper
        (:func:`field_taper`), if made already (:func:`remove_fixed_harmonics`).

    Returns
    -------
    LatticeFit
        When the fit of ``model`` does not converge and ``model`` has other components
        than the crop fit, the fit of the crop fit's own components, tapered. When neither
        converges to a lattice that agrees with the crop's (:func:`agrees_with`), the
        lattice is not rigid over the whole region (a pixel size that varies over the
        field, axes that are not perpendicular): then the fit of the largest central
        window, grown from the crop's, over which it is (:func:`_grown_fit`).
    """
    if field == "affine":
        fit = _affine_field(prep, crop, model, weighting, weights, masked_image)
        if fit is None:
            raise PatternNotFoundError("the affine lattice fit did not converge to a lattice that agrees with "
                                       "the central crop's; try field='rigid' or 'auto'")
        return fit
    if field == "auto" and (crop.fit.carriers is not None or affine_supported(crop.fit, crop.xi)):
        # the crop already calls for the affine model: no rigid fit of the whole region
        affine = _affine_field(prep, crop, model, weighting, weights, masked_image)
        if affine is not None:
            affine.score, affine.strain = crop.fit.score, crop.fit.strain
            return affine
    rigid = _rigid_field(prep, crop, model, weighting, weights, masked_image, grid)
    if field == "rigid":
        return rigid if rigid is not None else _grown_fit(prep, crop, model, weighting, weights, masked_image)
    if rigid is not None and not affine_supported(rigid, prep.xi):
        return rigid
    affine = _affine_field(prep, crop, model, weighting, weights, masked_image, start=rigid)
    if affine is not None:
        affine.score, affine.strain = (rigid.score, rigid.strain) if rigid is not None else (math.nan, None)
        log.info("the affine field model is chosen (score %.3g above %.3g)", rigid.score if rigid else math.inf,
                 _AFFINE_THRESHOLD)
        return affine
    return rigid if rigid is not None else _grown_fit(prep, crop, model, weighting, weights, masked_image)


def _rigid_field(prep: Prepared, crop: CropFit, model: LatticeModel, weighting: str, weights,
                 masked_image, grid: Grid | None = None) -> LatticeFit | None:
    """The rigid fit of the whole region (:func:`fit_field`); None when it does not hold
    there (not converged, or not in agreement with the crop's)."""
    field = _fit_whole(prep, crop, model, weighting, weights, masked_image, grid)
    if not field.converged and not _same_orders(model, crop.fit):
        # The fit's Hessian takes the components as orthogonal. Harmonics aliased to within
        # a bin of another component are far from it, and the iterations can diverge (e.g. a
        # cosine lattice of 4.03 px per period, whose 3rd to 5th harmonics alias next to the
        # fundamentals and take their leakage for amplitudes).
        fit = crop.fit
        log.info("the fit with %d components did not converge; fitting the crop's %d instead",
                 len(model.orders), len(fit.orders))
        field = _fit_whole(prep, crop, LatticeModel(fit.orders, fit.amps, False), weighting, weights,
                           masked_image, grid)
    if (field.converged and agrees_with(field, crop.fit)) or crop.shape == prep.img.shape:
        return field
    return None


def _affine_field(prep: Prepared, crop: CropFit, model: LatticeModel, weighting: str, weights, masked_image,
                  start: LatticeFit | None = None) -> LatticeFit | None:
    """The affine fit of the whole region (:func:`fit_field`), or None when it does not
    converge to a lattice that agrees with the crop's.

    From ``start``, a rigid fit of the whole region; else from an affine fit of the crop's
    window (fitted as the crop was: uniform weights, tapered), then, where the start from
    that does not hold over the whole region, from windows grown from the crop's.
    """
    w_all = prep.weights if weights is None else weights
    img = masked_image if masked_image is not None else (
        prep.img if w_all is None or w_all is prep.weights else prep.img * w_all)
    H, W = prep.img.shape
    noise_var = noise_rms(crop.fit) ** 2
    taper_px = None if model.complete else crop.taper_px

    def fit_window(last: LatticeFit, rs: slice, cs: slice, crop_like: bool) -> LatticeFit:
        h, w = rs.stop - rs.start, cs.stop - cs.start
        whole = (h, w) == (H, W)
        taper = None if taper_px is None and whole else (edge_taper(w, crop.taper_px), edge_taper(h, crop.taper_px))
        start = {"kappa": last.kappa, "theta": last.theta, "phi": last.phi, "a0": last.a0,
                 "carriers": last.carrier_matrix(), "amps": last.amps if _same_orders(model, last) else model.amps}
        first_final = False
        # the slowest contraction seen by the fits this one starts from (as _fit_whole): it
        # keeps the one-step estimate from being trusted where the iterations contract slowly
        seen = [c for c in (crop.fit.contraction, last.contraction) if math.isfinite(c)]
        contraction = max(seen) if seen else None
        if whole and not crop_like and H * W >= _BIN_MIN_PIXELS:  # as _fit_whole: the start from a binned copy
            binned = binned_start(img, w_all, prep.xi, orders=model.orders, noise_var=noise_var, taper_px=taper_px,
                                  contraction=contraction, **start)
            if binned is not None:
                b, amps = binned
                start = {"kappa": b.kappa, "theta": b.theta, "phi": b.phi, "a0": b.a0, "carriers": b.carriers,
                         "amps": amps}
                if math.isfinite(b.contraction):
                    contraction = max(contraction or 0.0, b.contraction)
                first_final = True
        return fit_lattice(img[rs, cs], (prep.xi[0][cs], prep.xi[1][rs]), None if w_all is None else w_all[rs, cs],
                           orders=model.orders, noise_var=noise_var, variance=crop.fit.variance,
                           weighting="uniform" if crop_like else weighting, estimate_variance=not crop_like,
                           taper=taper, finish=not crop_like or whole, first_final=first_final, field="affine",
                           contraction=None if crop_like else contraction, **start)

    whole = (slice(0, H), slice(0, W))
    if start is not None:
        fit = fit_window(start, *whole, crop_like=False)
        return fit if fit.converged and agrees_with(fit, crop.fit) else None
    inner = crop.fit
    if inner.carriers is None:
        inner = fit_window(crop.fit, *crop.window, crop_like=True)
        if not (inner.converged and agrees_with(inner, crop.fit)):
            return None
    if crop.shape == (H, W):
        return inner
    fit = fit_window(inner, *whole, crop_like=False)
    if fit.converged and agrees_with(fit, inner):
        return fit
    # windows grown from the crop's, each fitted from the last
    last, side = inner, float(max(crop.shape))
    while True:
        side *= _GROWTH
        h, w = min(H, round(side)), min(W, round(side))
        r0, c0 = (H - h) // 2, (W - w) // 2
        fit = fit_window(last, slice(r0, r0 + h), slice(c0, c0 + w), crop_like=(h, w) != (H, W))
        if not (fit.converged and agrees_with(fit, last)):
            return None
        if (h, w) == (H, W):
            return fit
        last = fit


#: Least share of the crop fit's fundamental amplitudes that a fit of a larger region must
#: keep to agree with it (:func:`agrees_with`): where the lattice is not rigid, the rigid
#: model runs out of phase with it away from the centre and its fitted amplitudes fall.
MIN_COHERENCE = 0.5
# Largest change of the fundamentals' phases at the image centre (rad) between a fit and
# the fit of a smaller region that it agrees with: a rigid lattice moves them by a few sigma.
_MAX_PHASE_MOVE = math.pi / 4
# Growth of the side of the window from one fit to the next (:func:`_grown_fit`).
_GROWTH = math.sqrt(2.0)


def agrees_with(fit: LatticeFit, inner: LatticeFit) -> bool:
    """Whether the fit of a region describes the same lattice as that of a smaller region in it.

    Parameters
    ----------
    fit : LatticeFit
        The fit of the larger region.
    inner : LatticeFit
        The fit of the smaller region (e.g. the central crop).

    Returns
    -------
    bool
        Both fundamentals keep at least :data:`MIN_COHERENCE` of their amplitudes, and their
        phases at the image centre (sign of the amplitude included) move by less than
        pi / 4 rad.
    """
    a, b = np.asarray(fit.amps[:2], float), np.asarray(inner.amps[:2], float)
    if not np.all(np.abs(a) >= MIN_COHERENCE * np.abs(b)):
        return False
    flips = np.where(np.sign(a) != np.sign(b), math.pi, 0.0)
    move = (np.asarray(fit.phi) + flips - np.asarray(inner.phi) + math.pi) % (2 * math.pi) - math.pi
    return bool(np.all(np.abs(move) < _MAX_PHASE_MOVE))


def _grown_fit(prep: Prepared, crop: CropFit, model: LatticeModel, weighting: str, weights,
               masked_image) -> LatticeFit:
    """The fit of the largest central window over which the lattice stays rigid.

    Windows grow by :data:`_GROWTH` a side from the crop's, each fitted from the last
    (tapered as the crop is), until a fit does not converge or does not agree with the last
    (:func:`agrees_with`). Each start is then within the basin, which a start from the crop
    is not where the field's lattice is not rigid. Returns the last fit that agreed: at
    worst that of the crop's window with the model's components, or the crop fit itself.
    """
    H, W = prep.img.shape
    w_all = prep.weights if weights is None else weights
    img = masked_image if masked_image is not None else (
        prep.img if w_all is None or w_all is prep.weights else prep.img * w_all)
    last = crop.fit
    ch, cw = crop.shape
    shape = crop.shape  # of the window of ``last``
    noise_var = noise_rms(last) ** 2
    side = float(max(ch, cw))
    orders, amps = model.orders, model.amps
    while True:
        h, w = min(H, int(round(side))), min(W, int(round(side)))
        r0, c0 = (H - h) // 2, (W - w) // 2
        rs, cs = slice(r0, r0 + h), slice(c0, c0 + w)
        sub_w = None if w_all is None else w_all[rs, cs]
        whole = (h, w) == (H, W)
        taper = None if whole and model.complete else (edge_taper(w, crop.taper_px), edge_taper(h, crop.taper_px))
        same = _same_orders(model, last)
        fit = fit_lattice(img[rs, cs], (prep.xi[0][cs], prep.xi[1][rs]), sub_w, kappa=last.kappa,
                          theta=last.theta, phi=last.phi, orders=orders, amps=last.amps if same else amps,
                          a0=last.a0, noise_var=noise_var, variance=crop.fit.variance, weighting=weighting,
                          taper=taper)
        if not (fit.converged and agrees_with(fit, last)):
            break
        last, shape = fit, (h, w)
        if whole:
            break
        side *= _GROWTH
    log.warning("the lattice is not rigid over the %d x %d px field (a pixel size that varies, axes that are "
                "not perpendicular): measured on its central %d x %d px", H, W, *shape)
    return last


def _same_orders(model: LatticeModel, fit: LatticeFit) -> bool:
    """Whether ``model`` has exactly the components of ``fit``."""
    return len(model.orders) == len(fit.orders) and np.array_equal(model.orders, fit.orders)


def _fit_whole(prep: Prepared, crop: CropFit, model: LatticeModel, weighting: str, weights,
               masked_image, grid: Grid | None = None) -> LatticeFit:
    """One fit of ``model`` to the whole region (:func:`fit_field`; ``grid``: its grid, if
    made already)."""
    fit = crop.fit
    w_all = prep.weights if weights is None else weights
    if masked_image is not None:
        img = masked_image
    else:
        img = prep.img if w_all is None or w_all is prep.weights else prep.img * w_all
    H, W = prep.img.shape
    same = _same_orders(model, fit)
    if (H, W) == crop.shape and same and fit.variance is None and w_all is prep.weights and not model.complete:
        return fit  # the crop was the whole region, and nothing changes
    noise_var = noise_rms(fit) ** 2
    contraction = fit.contraction if math.isfinite(fit.contraction) else None
    start = dict(kappa=fit.kappa, theta=fit.theta, phi=fit.phi, amps=fit.amps if same else model.amps, a0=fit.a0)
    taper_px = None if model.complete else crop.taper_px
    first_final = False
    if H * W >= _BIN_MIN_PIXELS:
        binned = binned_start(img, w_all, prep.xi, orders=model.orders, noise_var=noise_var,
                              taper_px=taper_px, contraction=contraction, **start)
        if binned is not None:
            b, amps = binned
            start = dict(kappa=b.kappa, theta=b.theta, phi=b.phi, amps=amps, a0=b.a0)
            if math.isfinite(b.contraction):
                contraction = max(contraction or 0.0, b.contraction)
            first_final = True
    # Unless the model is complete the edges are tapered: the leakage of unmodelled
    # harmonics then no longer biases the fit.
    taper = field_taper(prep, crop, model)
    if grid is not None and not (grid.weights is w_all and _same_taper(grid.taper, taper)):
        grid = None  # made for another mask or taper
    return fit_lattice(img, prep.xi, w_all, orders=model.orders, noise_var=noise_var, variance=fit.variance,
                       weighting=weighting, contraction=contraction, first_final=first_final,
                       taper=taper, grid=grid,
                       **start)


def _same_taper(a, b) -> bool:
    """Whether two separable tapers (or None) are the same."""
    if a is None or b is None:
        return a is None and b is None
    return all(np.array_equal(x, y) for x, y in zip(a, b))


# 6. Check the fit --------------------------------------------------------------------------------


def check_fit(fit: LatticeFit, min_snr: float) -> None:
    """Check that the fit converged with significant carriers, then put it in the bright-dot gauge.

    Bright-dot gauge: phases shifted by pi where needed so that both fundamentals have
    positive amplitudes (the odd orders of that axis change sign).

    Parameters
    ----------
    fit : LatticeFit
        Changed in place.
    min_snr : float
        Minimum amplitude signal-to-noise ratio of each fundamental.

    Raises
    ------
    PatternNotFoundError
        The fit did not converge, or a carrier is not significant.
    """
    if not fit.converged:
        raise PatternNotFoundError(f"the lattice fit did not converge in {fit.iterations} iterations")
    snr = carrier_snr(fit)
    if not snr >= min_snr:
        raise PatternNotFoundError(
            f"the lattice carriers are not significant (amplitude SNR {snr:.1f} < {min_snr}); "
            "the image is too noisy or has too little contrast"
        )
    for axis in (0, 1):
        if fit.amps[axis] < 0:
            fit.phi[axis] += math.pi
            fit.amps = np.where(fit.orders[:, axis] % 2 == 1, -fit.amps, fit.amps)


# 7. Propagate the covariance ---------------------------------------------------------------------


def pose_covariance_matrix(fit: LatticeFit, theta: float, c: np.ndarray, period_um: float,
                           dc_dphi: np.ndarray) -> np.ndarray:
    """Covariance of the pose ``(x, y, theta, pixel size)`` from that of the fit's
    ``(phi1, phi2, theta, kappa)`` (or, affine, ``(phi1, phi2, k1x, k1y, k2x, k2y)``).

    Parameters
    ----------
    fit : LatticeFit
        Its ``cov`` is the covariance of ``(phi1, phi2, theta, kappa)`` (rad, rad, rad,
        rad/px), or of the affine parameters; then ``theta`` and the pixel size are those
        of the local map ``J = dc/dphi K`` (:func:`phasepose._geometry.local_pose`).
    theta : float
        The reported angle, rad.
    c : numpy.ndarray (2,)
        The pattern point at the image centre, um; ``t = -R(theta) c``.
    period_um : float
        Pattern period, um; the pixel size is ``kappa P / 2 pi``.
    dc_dphi : numpy.ndarray (2, 2)
        Derivative of ``c`` by the phases, um/rad.

    Returns
    -------
    numpy.ndarray (4, 4)
        Covariance in um^2, um rad, rad^2.
    """
    R = rotation_matrix(theta)
    dR = rotation_derivative(theta)
    if fit.carriers is not None:
        # theta and the pixel size are functions of J = A K alone; dJ = A dK
        A = np.asarray(dc_dphi, dtype=float)
        dth, dsc = local_pose_derivatives(A @ fit.carriers)
        dth_dk, dsc_dk = (A.T @ dth).ravel(), (A.T @ dsc).ravel()  # by (k1x, k1y, k2x, k2y)
        T = np.zeros((4, 6))
        T[:2, :2] = -R @ A
        T[:2, 2:] = np.outer(-dR @ c, dth_dk)
        T[2, 2:] = dth_dk
        T[3, 2:] = dsc_dk
        return T @ fit.cov @ T.T
    J = np.zeros((4, 4))
    J[:2, :2] = -R @ dc_dphi
    J[:2, 2] = -dR @ c
    J[2, 2] = 1.0
    J[3, 3] = period_um / (2 * math.pi)
    return J @ fit.cov @ J.T


def field_model(fit: LatticeFit, dc_dphi: np.ndarray) -> FieldModel:
    """The :class:`~phasepose.FieldModel` of a fit: the local map ``J = dc/dphi K`` and its affine part.

    Parameters
    ----------
    fit : LatticeFit
        Rigid or affine, checked.
    dc_dphi : numpy.ndarray (2, 2)
        Derivative of the pattern point at the image centre by the phases, um/rad.

    Returns
    -------
    FieldModel
        With standard uncertainties from the fit's covariance (those of the strains by
        central differences: they are smooth functions of ``J``).
    """
    A = np.asarray(dc_dphi, dtype=float)
    K = fit.carrier_matrix()
    J = A @ K
    # covariance of vec(J) (row-major) from that of the carriers: d vec(J) = kron(A, I) d vec(K)
    if fit.carriers is None:
        c, s = math.cos(fit.theta), math.sin(fit.theta)
        D = np.stack([(fit.kappa * np.array([[-s, c], [-c, -s]])).ravel(), np.array([[c, s], [-s, c]]).ravel()], 1)
        cov_k = D @ fit.cov[2:4, 2:4] @ D.T
    else:
        cov_k = fit.cov[2:, 2:]
    L = np.kron(A, np.eye(2))
    cov_j = L @ cov_k @ L.T
    lp = local_pose(J)
    sig_j = np.sqrt(np.maximum(np.diag(cov_j), 0.0)).reshape(2, 2)
    strains = {"anisotropy": 0.0, "shear": 0.0, "sigma_anisotropy": math.nan, "sigma_shear": math.nan,
               "tilt_rad": 0.0, "tilt_direction_rad": 0.0}
    if fit.carriers is not None:
        h = 1e-6 * float(np.max(np.abs(J)))
        grad = np.empty((2, 4))
        for k in range(4):
            dJ = np.zeros(4)
            dJ[k] = h
            up, down = local_pose(J + dJ.reshape(2, 2)), local_pose(J - dJ.reshape(2, 2))
            grad[:, k] = [(up.anisotropy - down.anisotropy) / (2 * h), (up.shear - down.shear) / (2 * h)]
        sig = np.sqrt(np.maximum(np.diag(grad @ cov_j @ grad.T), 0.0))
        strains = {"anisotropy": lp.anisotropy, "shear": lp.shear, "sigma_anisotropy": float(sig[0]),
                   "sigma_shear": float(sig[1]), "tilt_rad": lp.tilt, "tilt_direction_rad": lp.tilt_direction}
    return FieldModel(model=fit.field, jacobian_um_per_px=tuple(tuple(float(v) for v in r) for r in J),
                      sigma_jacobian_um_per_px=tuple(tuple(float(v) for v in r) for r in sig_j),
                      score=float(fit.score), score_threshold=_AFFINE_THRESHOLD, **strains)


def pose_measurement(c: np.ndarray, theta: float, pixel_um: float, cov_pose: np.ndarray, cov_c: np.ndarray,
                     fit: LatticeFit, *, period_px: float, n_pixels: float,
                     decoding: DecodingInfo | None = None, polarity: str = "bright",
                     dc_dphi: np.ndarray | None = None) -> Measurement:
    """The :class:`~phasepose.Measurement` of a pose.

    Parameters
    ----------
    c : numpy.ndarray (2,)
        Pattern point at the image centre, um; the pose is ``t = -R(theta) c``.
    theta : float
        Angle, rad.
    pixel_um : float
        Pixel size in object space, um.
    cov_pose : numpy.ndarray (4, 4)
        Covariance of ``(x, y, theta, pixel size)`` (:func:`pose_covariance_matrix`).
    cov_c : numpy.ndarray (2, 2)
        Covariance of ``c``, um^2.
    fit : LatticeFit
        The lattice fit, for the quality figures (carrier SNR, residual).
    period_px : float
        Pattern period in the image, px.
    n_pixels : float
        Pixels fitted (the number of periods in view is counted over their square root).
    decoding : DecodingInfo, optional
        The decoding of a coded target (then the pose is absolute).
    polarity : {"bright", "dark"}
        The dots the pose refers to.
    dc_dphi : numpy.ndarray (2, 2), optional
        Derivative of ``c`` by the fit's phases (um/rad), for the field model
        (:func:`field_model`); None: the measurement has none.

    Returns
    -------
    Measurement
    """
    t = -rotation_matrix(theta) @ c
    sig = np.sqrt(np.maximum(np.diag(cov_pose), 0.0))
    sig_c = np.sqrt(np.maximum(np.diag(cov_c), 0.0))
    m = Measurement(
        x_um=float(t[0]), y_um=float(t[1]), theta_rad=float(theta), pixel_size_um=float(pixel_um),
        sigma_x_um=float(sig[0]), sigma_y_um=float(sig[1]), sigma_theta_rad=float(sig[2]),
        sigma_pixel_size_um=float(sig[3]), absolute=decoding is not None, period_px=period_px,
        snr=carrier_snr(fit), residual=fit.residual_rms,
        n_periods=float(math.sqrt(n_pixels)) * fit.kappa / (2 * math.pi), decoding=decoding,
        sigma_center_u_um=float(sig_c[0]), sigma_center_v_um=float(sig_c[1]), polarity=polarity,
    )
    return m if dc_dphi is None else dataclasses.replace(m, field=field_model(fit, dc_dphi))
