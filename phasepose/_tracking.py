"""Frames of a recording measured as a tracked sequence.

Consecutive frames of a recording move little: frame k starts from frame k-1's fit (its
wavenumber, direction and phases, and, on a coded target, its decoded indices), which
skips the carrier search and, on a coded target, the first crop fit and the decoding. The
phases of the new frame are estimated by projecting the central crop on the two
fundamentals at the previous carriers; from there the stages of
:mod:`phasepose._pipeline` run as in the single-frame path, each made cheaper by what the
previous frame left:

- on a periodic target, while the harmonic set is kept (below), the central crop is not
  fitted but sampled (:func:`phasepose._lattice.sample_start`): at the previous frame's wavenumber and
  direction, its phases, amplitudes and mean level by projection, and this frame's noise
  level and variance model from the crop's noise sample there, where a crop fit of one
  cheap pass samples them too (its step is not needed: the whole-field fit starts from a
  fit of a binned copy). Such a crop has no score of the affine model: ``field="auto"``
  tests the whole field's rigid fit alone (the single-frame path also tests the crop's,
  which on a rigid lattice alone calls for the affine model in 5e-4 of the frames). Else
  the crop fit (which estimates this frame's noise and variance model) starts with the
  previous crop fit's contraction and noise level, and so takes one cheap pass;
- on a coded target the crop is masked as the single-frame path masks it (by the cells
  read in the crop), so that it judges the harmonics alike, and always fitted to
  convergence, as the single-frame crop fit is (from the previous frame's fit): the
  harmonics taken out of its masked field before the whole-field fit are placed at the
  crop fit's phases and carriers (:func:`phasepose._pipeline.remove_fixed_harmonics`);
- the harmonic set is kept from frame to frame while none of its decisions is a close call
  (every harmonic kept far above the significance threshold, every other candidate far
  below, the carriers where the aliasing was judged), else selected on the frame's crop;
- the whole-field fit is the single-frame one (:func:`phasepose._pipeline.fit_field`).

The variance model and the harmonic set are this frame's on purpose: the weights of the
whole-field fit come from the variance model, and where the last harmonics kept are close
calls two alike frames keep different sets; either, carried over from another frame,
moves the pose by a tenth of a standard deviation or more. The whole-field fit is the
single-frame one on purpose too: its result is a one-step estimate from the fit of a
binned copy, a few hundredths of a standard deviation (up to a tenth on a coded target's
masked field) from the weighted optimum, and a start from the previous frame lands
elsewhere by as much; its weighted pass over the pixels alone is about half of a
single-frame measurement (``docs/benchmarks.md``), which bounds what tracking saves.

A tracked result is returned only when it passes every check of the single-frame path
(:func:`phasepose._pipeline.check_fit`) and these, else the frame is measured by the full
single-frame path (a *fallback*):

- the lattice moved by less than :data:`MAX_STEP_PERIODS` of a period along each axis
  since the previous frame (beyond, the cell a coded target's decoding refers to is
  ambiguous), and its wavenumber and direction changed little;
- the fit stayed within a quarter period of its start;
- its residual is not much above the previous frame's (a poor fit, another scene);
- coded targets: the cells read in the central crop (or, where it spans fewer than twice
  the code depth, in the code window) show the dots that the carried-over decoding
  predicts (a shifted or different target does not).

Results are reported in exactly the conventions of :func:`phasepose.measure` (periodic:
the dot nearest the image centre, ``theta`` in ``(-pi/4, pi/4]``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ._coded import absolute_measurement, decode_stages, fine_fit
from ._errors import MeasurementError
from ._lattice import Grid, LatticeFit, component_bases, component_sums, sample_start
from ._lens import Stage, decoding_holds, lens_called_for
from ._measure import check_options, measure, measure_options
from ._measurement import Measurement
from ._megarena import (
    Decoded,
    cell_indices,
    missing_dot_weights,
    node_fit,
    read_cells,
)
from ._patterns import MegarenaPattern
from ._periodic import periodic_measurement, periodic_stages
from ._pipeline import (
    CANDIDATE_ORDERS,
    CropFit,
    LatticeModel,
    Prepared,
    amplitude_sigma_per_noise,
    candidate_amplitudes,
    check_fit,
    crop_window,
    field_taper,
    fit_crop,
    fit_field,
    noise_rms,
    prepare_image,
    remove_fixed_harmonics,
    select_harmonics,
)
from ._threads import limited_blas

__all__ = ["MAX_STEP_PERIODS", "CropGeometry", "Selection", "TrackState", "Tracker", "measure_tracked"]

#: Largest motion between two frames that is tracked, in periods along each lattice axis.
MAX_STEP_PERIODS = 0.35
# Largest relative change of the wavenumber, and change of the direction times the field's
# half-width (rad of phase at the edge), between two tracked frames: beyond, another
# magnification or a rotated scene, which the carrier search should see afresh.
_MAX_KAPPA_CHANGE = 0.01
_MAX_EDGE_TURN = 0.5
# Largest growth of the residual rms over the previous frame's (noise and contrast drift
# slowly; a poor fit or another scene does not).
_MAX_RESIDUAL_GROWTH = 1.25
# A harmonic set is kept from frame to frame while none of its decisions is a close call:
# every harmonic kept at _KEEP_MARGIN crop standard deviations or more (the threshold is 4;
# an amplitude moves by about one from frame to frame), every other candidate under
# _OTHERS_MARGIN (pure noise exceeds it in 0.3 % of the candidates; a real harmonic near the
# threshold, or one left out for the cap on components, does not pass), and the carriers
# within _MAX_SELECTION_DRIFT (relative wavenumber; rad) of those where the aliasing of the
# candidates was judged, which moves every alias separation of orders up to 5 by less than
# 1.5 % of its threshold (half a bin of a crop of 24 periods). What can still differ from a
# frame's own selection is a candidate of pure noise crossing the threshold (6e-5 per
# candidate and frame), which moves the pose by about 1e-3 standard deviation.
_KEEP_MARGIN = 12.0
_OTHERS_MARGIN = 3.0
_MAX_SELECTION_DRIFT = 3e-5


@dataclass
class TrackState:
    """What the next frame of a sequence starts from.

    Attributes
    ----------
    fit : LatticeFit
        The last frame's whole-field fit, in the bright-dot gauge, its phases reduced to
        ``[-pi, pi)`` rad.
    shape : (int, int)
        Shape of the frames, px.
    decoded : Decoded or None
        Coded targets: the decoded indices the phases of ``fit`` refer to.
    contraction : float or None
        The last Gauss-Newton contraction seen in a crop fit (None: none seen).
    noise_var : float or None
        The last crop fit's noise variance per pixel, grey levels^2.
    selection : Selection or None
        The harmonic set that the next frame keeps (None: it selects its own).
    crop : CropGeometry or None
        The last crop fit's window, coordinates, taper and orders (None: a crop that the
        next frame does not reuse).
    """

    fit: LatticeFit
    shape: tuple[int, int]
    decoded: Decoded | None = None
    contraction: float | None = None
    noise_var: float | None = None
    selection: Selection | None = None
    crop: CropGeometry | None = None


@dataclass(frozen=True)
class CropGeometry:
    """What a crop fit's window, coordinates and taper were (:class:`phasepose._pipeline.CropFit`).

    Attributes
    ----------
    window : (slice, slice)
        Rows and columns of the crop.
    xi : (numpy.ndarray, numpy.ndarray)
        Pixel coordinates of its columns and rows from the image centre, px.
    taper : (numpy.ndarray, numpy.ndarray)
        Its edge taper along the columns and the rows.
    taper_px : float
        Width of the taper, px.
    orders : numpy.ndarray (M, 2) of int
        The orders the crop fit models.
    """

    window: tuple[slice, slice]
    xi: tuple[np.ndarray, np.ndarray]
    taper: tuple[np.ndarray, np.ndarray]
    taper_px: float
    orders: np.ndarray

    @classmethod
    def of(cls, crop: CropFit, prep: Prepared) -> CropGeometry | None:
        """The geometry of ``crop`` when a later frame can reuse it: a rigid fit of a crop
        smaller than the region."""
        if crop.fit.carriers is not None or crop.shape == prep.img.shape:
            return None
        return cls(crop.window, crop.xi, crop.taper, crop.taper_px, crop.fit.orders)


@dataclass(frozen=True)
class Selection:
    """A harmonic set whose every decision had a clear margin, kept from frame to frame.

    Attributes
    ----------
    orders : numpy.ndarray (M, 2) of int
        The orders selected (:func:`phasepose._pipeline.select_harmonics`), never a
        complete model.
    kappa, theta : float
        The whole-field wavenumber (rad/px) and direction (rad) where they were selected.
    sigma_per_noise : float
        Standard uncertainty of a crop amplitude per grey level of noise rms (1/px).
    """

    orders: np.ndarray
    kappa: float
    theta: float
    sigma_per_noise: float


class _Fallback(Exception):
    """The tracked fit is in doubt: measure the frame by the full single-frame path."""


def _phase_estimate(prep: Prepared, fit: LatticeFit) -> np.ndarray:
    """Phases (rad) of the two fundamentals at ``fit``'s wavenumber and direction, by
    projection of the central crop (missing dots and harmonics bias it a little: it is
    only a start)."""
    rs, cs = crop_window(prep, 2 * math.pi / fit.kappa)
    w = None if prep.weights is None else prep.weights[rs, cs]
    grid = Grid(prep.xi[0][cs], prep.xi[1][rs], w, None)
    orders = fit.orders[:2]
    S = component_sums(prep.img[rs, cs], np.zeros(2), component_bases(orders, fit.kappa, fit.theta, grid))
    return -np.angle(S)  # the image ~ (a/2) e^{i(Phi - phi)}: phi = -arg S at Phi = 0


def _wrap(a):
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def _continued(phi, prev: LatticeFit) -> np.ndarray:
    """Phases ``phi`` (rad) moved by whole turns to continue ``prev``'s (_Fallback when
    the lattice moved too far)."""
    step = _wrap(np.asarray(phi) - prev.phi)
    if np.max(np.abs(step)) > 2 * math.pi * MAX_STEP_PERIODS:
        raise _Fallback("moved too far")
    return prev.phi + step


def _start(prep: Prepared, state: TrackState) -> LatticeFit:
    """The previous fit with this frame's phases, continuous from the previous ones."""
    return dataclasses.replace(state.fit, phi=_continued(_phase_estimate(prep, state.fit), state.fit))


def _sampled_crop(prep: Prepared, state: TrackState, o: dict) -> CropFit | None:
    """The crop of a tracked frame without a fit: at the previous frame's wavenumber and
    direction, the phases, amplitudes and mean level by projection, and this frame's noise
    level and variance model from the noise sample there
    (:func:`phasepose._lattice.sample_start`), where a crop fit of one cheap pass samples
    them too. None when the last crop's geometry does not carry over (another
    window)."""
    g, prev = state.crop, state.fit
    if g is None or crop_window(prep, 2 * math.pi / prev.kappa) != g.window:
        return None
    rs, cs = g.window
    sub_w = None if prep.weights is None else prep.weights[rs, cs]
    sub = prep.img[rs, cs] if sub_w is None else prep.img[rs, cs] * sub_w
    fit = sample_start(sub, g.xi, sub_w, kappa=prev.kappa, theta=prev.theta, orders=g.orders, taper=g.taper,
                       estimate_variance=o["weighting"] == "auto")
    fit.phi = _continued(fit.phi, prev)
    if state.contraction is not None:  # for the whole-field fit's start, as a crop fit of one pass carries it
        fit.contraction = state.contraction
    return CropFit(fit, g.window, sub, sub_w, g.xi, g.taper, g.taper_px)


def _check_tracked(fit: LatticeFit, start: LatticeFit, prev: LatticeFit, half_width: float, min_snr: float,
                   residual: bool = True) -> None:
    """The single-frame checks, and those of the module docstring (_Fallback when in doubt);
    ``residual=False`` for a crop's fit, whose residual is not the whole field's."""
    try:
        check_fit(fit, min_snr)
    except MeasurementError:
        raise _Fallback("check_fit") from None
    if np.max(np.abs(fit.phi - start.phi)) > math.pi / 2:
        raise _Fallback("left its start")
    if abs(fit.kappa / prev.kappa - 1.0) > _MAX_KAPPA_CHANGE or abs(fit.theta - prev.theta) * half_width > _MAX_EDGE_TURN:
        raise _Fallback("scale or direction changed")
    # (plus a thousandth of the carrier's amplitude: noise-free images' residuals are at the
    # rounding floor, where any ratio means nothing)
    if residual and not fit.residual_rms <= _MAX_RESIDUAL_GROWTH * prev.residual_rms + 1e-3 * abs(prev.amps[0]):
        raise _Fallback("poor fit")


def _selection(crop: CropFit, model: LatticeModel, fit: LatticeFit, harmonics: bool) -> Selection | None:
    """The harmonic set selected on ``crop`` (``fit``: the whole field's) to keep over the
    next frames, or None when one of its decisions was a close call."""
    if not harmonics or model.complete:
        return None  # (without harmonics the selection costs nothing)
    grid = Grid(crop.xi[0], crop.xi[1], crop.weights, crop.taper)
    per_noise = amplitude_sigma_per_noise(grid)
    # the kept orders' crop amplitudes are the model's: most close calls are seen without a projection
    if len(model.orders) > 2 and np.min(np.abs(model.amps[2:])) < _KEEP_MARGIN * per_noise * noise_rms(crop.fit):
        return None
    amps, sigma = candidate_amplitudes(crop)
    kept = (CANDIDATE_ORDERS[:, None, :] == model.orders[None, :, :]).all(axis=2).any(axis=1)
    if np.any(np.abs(amps[~kept]) >= _OTHERS_MARGIN * sigma):
        return None
    return Selection(model.orders, fit.kappa, fit.theta, per_noise)


def _kept(state: TrackState) -> Selection | None:
    """The harmonic set kept over the frames, while the carriers stay close to those where
    it was selected (None: the frame selects its own)."""
    sel, prev = state.selection, state.fit
    if (sel is not None and abs(prev.kappa / sel.kappa - 1.0) <= _MAX_SELECTION_DRIFT
            and abs(prev.theta - sel.theta) <= _MAX_SELECTION_DRIFT and np.array_equal(prev.orders, sel.orders)):
        return sel
    return None


def _harmonics(crop: CropFit, state: TrackState, harmonics: bool) -> tuple[LatticeModel, Selection | None]:
    """The harmonic set of a tracked frame: the one kept (:func:`_kept`), else selected on
    the frame's crop; and the selection it keeps (None: selected here)."""
    sel = _kept(state)
    if sel is not None:
        return LatticeModel(sel.orders, state.fit.amps, False), sel
    return select_harmonics(crop, harmonics=harmonics), None


def _kept_selection(crop: CropFit, model: LatticeModel, fit: LatticeFit, kept: Selection | None,
                    harmonics: bool) -> Selection | None:
    """What the next frame keeps: a kept selection while the whole-field amplitudes of its
    harmonics stay clear of the threshold, or the selection just made if it was clear."""
    if kept is None:
        return _selection(crop, model, fit, harmonics)
    floor = _KEEP_MARGIN * kept.sigma_per_noise * noise_rms(crop.fit)
    return kept if len(fit.amps) == 2 or np.min(np.abs(fit.amps[2:])) >= floor else None


def _fit_tracked_crop(prep: Prepared, start: LatticeFit, state: TrackState, o: dict, **window) -> CropFit:
    """The crop fit of a tracked frame: from ``start``, with the contraction and noise level
    of the last crop fit, so that one cheap pass suffices. A fit of one pass sees no
    contraction of its own: it carries the last one seen, for the whole-field fit's start
    (:func:`phasepose._pipeline.fit_field`), as a crop fit of two passes would."""
    crop = fit_crop(prep, start.kappa, start.theta, harmonics=o["harmonics"], weighting=o["weighting"], phi=start.phi,
                    contraction=state.contraction, noise_var=state.noise_var, **window)
    if not math.isfinite(crop.fit.contraction) and state.contraction is not None:
        crop.fit = dataclasses.replace(crop.fit, contraction=state.contraction)
    return crop


def _half_width(prep: Prepared) -> float:
    return float(max(np.abs(prep.xi[0]).max(), np.abs(prep.xi[1]).max()))


def _track_periodic(image, pattern, state: TrackState, o: dict) -> tuple[Measurement, TrackState]:
    prep = prepare_image(image, o["roi"], o["mask"])
    # With the harmonic set kept, the crop is only sampled (its phases, noise and variance
    # model); else it is fitted, for the selection.
    crop = _sampled_crop(prep, state, o) if _kept(state) is not None else None
    if crop is not None:
        start = dataclasses.replace(state.fit, phi=crop.fit.phi)
    else:
        start = _start(prep, state)
        crop = _fit_tracked_crop(prep, start, state, o)
    model, kept = _harmonics(crop, state, o["harmonics"])
    fit = fit_field(prep, crop, model, weighting=o["weighting"], field=o["field"])
    _check_tracked(fit, start, state.fit, _half_width(prep), o["min_snr"])
    m = periodic_measurement(fit, pattern.period_um, pattern.polarity)
    return m, _next_state(fit, prep, None, crop, state, _kept_selection(crop, model, fit, kept, o["harmonics"]))


def _track_coded(image, pattern: MegarenaPattern, state: TrackState, o: dict) -> tuple[Measurement, TrackState]:
    prep = prepare_image(image, o["roi"], o["mask"])
    start = _start(prep, state)
    decoded = state.decoded
    frac = pattern.dot_size_um / pattern.period_um
    period = 2 * math.pi / start.kappa
    nodes = node_fit(start, decoded.polarity)  # phases zero on the dots
    dark = decoded.polarity == "dark"
    # The crop is masked as in the single-frame path, by the cells read in it (unread cells
    # at its edges masked too), so that it judges the harmonics alike.
    window = crop_window(prep, period)
    crop_cells = read_cells(prep, nodes, *window, frac, dark=dark)
    # The carried-over decoding must still hold: the cells read (before the image is masked
    # in place) show the dots it predicts (the check of phasepose._lens.decoding_holds).
    if not decoding_holds(prep, nodes, crop_cells, window, pattern, decoded):
        raise _Fallback("decoding changed")
    H, W = prep.img.shape
    m1, m2 = cell_indices(prep, nodes, slice(0, H), slice(0, W))
    w = missing_dot_weights(prep, nodes, m1, m2, pattern.dot_present(*decoded.dot_indices(m1, m2)))
    w_crop = missing_dot_weights(prep, nodes, crop_cells.m1, crop_cells.m2, crop_cells.score >= 0.5, window=window)
    # The crop is fitted to convergence, as in the single-frame path, even where the harmonic
    # set is kept: the fixed harmonics taken out of the masked field (remove_fixed_harmonics)
    # are placed at the crop fit's phases and carriers, n times their error at order n (up
    # to 9). At the sampled crop's (previous carriers, projected phases) they moved the pose
    # by up to 0.4 sigma from the single-frame result, after one cheap pass of the crop fit
    # by 0.3 sigma on 2048 x 2048 frames (examples/benchmark_stack.py).
    crop = fit_crop(prep, start.kappa, start.theta, harmonics=o["harmonics"], weighting=o["weighting"],
                    phi=start.phi, crop_weights=w_crop, window=window)
    _check_tracked(crop.fit, start, state.fit, _half_width(prep), o["min_snr"], residual=False)
    model, kept = _harmonics(crop, state, o["harmonics"])
    masked = prep.img  # the prepared image is not needed any more (as in the single-frame path)
    # masked, the fixed harmonics out, as single frames
    grid = remove_fixed_harmonics(masked, w, prep, crop, model, field_taper(prep, crop, model))
    fit = fit_field(prep, crop, model, weighting=o["weighting"], weights=w, masked_image=masked, field=o["field"],
                    grid=grid)
    _check_tracked(fit, start, state.fit, _half_width(prep), o["min_snr"])
    m = absolute_measurement(fit, pattern, decoded)
    return m, _next_state(fit, prep, decoded, crop, state, _kept_selection(crop, model, fit, kept, o["harmonics"]))


def _next_state(fit: LatticeFit, prep: Prepared, decoded: Decoded | None, crop_fit: CropFit,
                prev: TrackState | None, selection: Selection | None) -> TrackState:
    """What the next frame starts from: ``fit`` with its phases reduced to ``[-pi, pi)``
    (the decoded indices shifted to match), so that they stay small however far a
    sequence moves."""
    n = np.round(fit.phi / (2 * math.pi))
    fit = dataclasses.replace(fit, phi=fit.phi - 2 * math.pi * n)
    if decoded is not None and np.any(n):
        axes = tuple(dataclasses.replace(ax, index0=ax.index0 + d * int(k))
                     for ax, d, k in zip(decoded.axes, decoded.dirs, n))
        decoded = dataclasses.replace(decoded, axes=axes)
    # (a crop fit of one pass, or a sampled crop, sees no contraction: the last one seen is kept)
    crop = crop_fit.fit
    contraction = crop.contraction if math.isfinite(crop.contraction) else (prev and prev.contraction)
    geometry = prev.crop if prev is not None and prev.crop is not None and prev.crop.window == crop_fit.window \
        else CropGeometry.of(crop_fit, prep)
    return TrackState(fit, prep.shape, decoded, contraction, noise_rms(crop) ** 2, selection, geometry)


def _full_path(image, pattern, o: dict) -> tuple[Measurement, TrackState]:
    """The single-frame measurement, and the state that starts the next frame."""
    stage_opts = {k: o[k] for k in ("roi", "mask", "period_range_px", "harmonics", "false_alarm", "min_snr",
                                    "weighting", "field")}
    if isinstance(pattern, MegarenaPattern):
        s = decode_stages(image, pattern, max_p_wrong=o["max_p_wrong"], guard_bits=o["guard_bits"],
                          max_bit_errors=o["max_bit_errors"], **stage_opts)
        fit = fine_fit(s, weighting=o["weighting"], min_snr=o["min_snr"], field=o["field"])
        m = absolute_measurement(fit, pattern, s.decoded)
        if o["field"] == "auto" and _through_lens(image, m, fit, s.weights, s.prep, s.crop.fit):
            raise _ThroughLens
        sel = _selection(s.crop, s.model, fit, o["harmonics"])
        return m, _next_state(fit, s.prep, s.decoded, s.crop, None, sel)
    prep, crop, model, fit = periodic_stages(image, **stage_opts)
    m = periodic_measurement(fit, pattern.period_um, pattern.polarity)
    if o["field"] == "auto" and _through_lens(image, m, fit, prep.weights, prep, crop.fit):
        raise _ThroughLens
    sel = _selection(crop, model, fit, o["harmonics"])
    return m, _next_state(fit, prep, None, crop, None, sel)


class _ThroughLens(Exception):
    """The frame is measured through a lens (``field="auto"`` found one): frame by frame."""


def _through_lens(image, m: Measurement, fit: LatticeFit, weights, prep: Prepared, crop: LatticeFit) -> bool:
    """Whether single-frame ``measure`` would take the lens path for this frame (its test)."""
    return lens_called_for(image, Stage(m, fit, weights, (prep.rows, prep.cols), prep.xi, crop=crop))


@limited_blas
def measure_tracked(image, pattern, state: TrackState | None = None, **options
                    ) -> tuple[Measurement, TrackState | None, bool]:
    """Measure one frame of a sequence, starting from the previous frame's fit.

    Parameters
    ----------
    image, pattern
        As for :func:`phasepose.measure`.
    state : TrackState or None
        What the previous frame left (None: the first frame, or after a frame that could
        not be measured).
    **options
        The keyword options of :func:`phasepose.measure`, with its defaults; the same for
        every frame of a sequence.

    Returns
    -------
    measurement : Measurement
        The pose, in the conventions of :func:`phasepose.measure`, equal to its result
        within a small fraction of the standard uncertainties.
    state : TrackState or None
        What the next frame starts from (None with ``estimator="vernier"``, which is never
        tracked).
    tracked : bool
        Whether the frame was tracked (False: measured by the full single-frame path,
        as the first frame, or a frame where the tracked fit was in doubt).

    Raises
    ------
    ValueError, PatternNotFoundError, DecodingError
        As for :func:`phasepose.measure`, from the single-frame path.

    Examples
    --------
    >>> import numpy as np, phasepose
    >>> from phasepose._tracking import measure_tracked
    >>> yy, xx = np.mgrid[:128, :128] - 63.5
    >>> pat = phasepose.PeriodicPattern(period_um=8.0, profile="cosine")
    >>> state = None
    >>> for shift in (1.25, 1.5):
    ...     img = (1 + np.cos(2 * np.pi * (xx - shift) / 8)) * (1 + np.cos(2 * np.pi * yy / 8))
    ...     m, state, tracked = measure_tracked(img, pat, state)
    >>> round(m.x_um, 6), tracked
    (1.5, True)
    """
    o = measure_options(options)
    estimator = o.pop("estimator")
    o["guard_bits"] = check_options(pattern, weighting=o["weighting"], max_p_wrong=o["max_p_wrong"],
                                    guard_bits=o["guard_bits"], estimator=estimator, field=o["field"])
    # the reference estimator and the lens path (resampled frames) are measured frame by frame
    if estimator != "phasepose" or o["field"] == "lens" or o["calibration"] is not None:
        return measure(image, pattern, estimator=estimator, **o), None, False
    del o["calibration"]
    if state is not None and tuple(np.shape(image)) == state.shape:
        try:
            if isinstance(pattern, MegarenaPattern):
                m, new = _track_coded(image, pattern, state, o)
            else:
                m, new = _track_periodic(image, pattern, state, o)
            return m, new, True
        except _Fallback:
            pass
    try:
        m, new = _full_path(image, pattern, o)
    except _ThroughLens:
        return measure(image, pattern, estimator=estimator, **o), None, False
    return m, new, False


class Tracker:
    """Measure the frames of one sequence in order, each from the previous one's fit.

    Parameters
    ----------
    pattern : PeriodicPattern or MegarenaPattern
    **options
        Options of :func:`phasepose.measure`, the same for every frame.

    Attributes
    ----------
    state : TrackState or None
        What the next frame starts from; reset to None by a frame that cannot be measured.
    """

    def __init__(self, pattern, **options):
        self.pattern, self.options, self.state = pattern, options, None

    def reset(self) -> None:
        """Start the next frame afresh (by the full single-frame path)."""
        self.state = None

    def measure(self, image) -> tuple[Measurement, bool]:
        """Measure the next frame.

        Parameters
        ----------
        image : array_like (H, W)
            The frame.

        Returns
        -------
        measurement : Measurement
        tracked : bool
            Whether it was tracked (:func:`measure_tracked`).

        Raises
        ------
        ValueError, PatternNotFoundError, DecodingError
            As for :func:`phasepose.measure`; the next frame is then measured by the full
            path.
        """
        try:
            m, self.state, tracked = measure_tracked(image, self.pattern, self.state, **self.options)
        except BaseException:
            self.state = None  # the next frame must not start from before a frame that failed
            raise
        return m, tracked
