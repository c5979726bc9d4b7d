"""The coded path: the absolute pose on a Megarena target.

The stages of :mod:`phasepose._pipeline`, and those of the code: read the cells, decode,
mask the missing dots, refit (``docs/megarena.md``, "What decoding has to find"):

1. Prepare the image, find the carriers (allowing for the 3x3 super-cell; where the cells
   read on them follow no code, the lattices related to them, :data:`RELATED_LATTICES`),
   fit a central crop and check it. That fit is biased by the missing dots, but it places
   every cell.
2. Tell bright dots from dark ones (:mod:`phasepose._megarena.polarity`; where the 3x3
   super-cell cannot, steps 2 and 3 run for both and the code decides), read the cells
   of the crop on the dots and refit it with its missing dots masked; refit it with the
   affine model when the field model asks for it (``field``); select the harmonics on it.
3. Read the cells of a central square (10 periods per code bit) with that fit and decode
   the code: orientation over the full turn, then the absolute index along each axis,
   which must be vouched for (:mod:`phasepose._megarena.decoding`).
4. Mask the missing dots of the whole field (known from the decoded indices), fit it, check
   it, and combine the fine phases with the decoded indices.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import numpy as np

from ._errors import DecodingError, PatternNotFoundError
from ._geometry import rotation_derivative, rotation_matrix, wrap_angle
from ._lattice import LatticeFit, fit_affine_carriers
from ._measurement import DecodingInfo, Measurement
from ._megarena import (
    Decoded,
    cell_frame,
    cell_indices,
    code_evidence,
    decode_cells,
    missing_dot_weights,
    node_fit,
    node_phase,
    polarity_readings,
    read_cells,
    read_window,
    soft_decode,
)
from ._patterns import MegarenaPattern
from ._pipeline import (
    CropFit,
    LatticeModel,
    Prepared,
    affine_crop,
    affine_supported,
    check_fit,
    field_taper,
    fit_crop,
    fit_field,
    locate_carriers,
    noise_rms,
    pose_covariance_matrix,
    pose_measurement,
    prepare_image,
    remove_fixed_harmonics,
    select_harmonics,
)
from ._threads import run_aside

__all__ = ["CodedStages", "absolute_measurement", "decode_stages", "fine_fit", "measure_coded", "phase_change"]

log = logging.getLogger(__name__)


def measure_coded(image, pattern: MegarenaPattern, *, roi, mask, period_range_px, harmonics: bool,
                  false_alarm: float, min_snr: float, weighting: str, max_p_wrong: float, guard_bits,
                  max_bit_errors, estimator: str, field: str = "auto") -> Measurement:
    """The absolute pose of a Megarena target in one image (module docstring).

    Parameters
    ----------
    image, roi, mask, period_range_px, harmonics, false_alarm, min_snr, weighting, field
        As for :func:`phasepose.measure`, which checks them and calls this function.
    pattern : MegarenaPattern
    max_p_wrong, guard_bits, max_bit_errors, estimator
        As for :func:`phasepose.measure`.

    Returns
    -------
    Measurement
        Absolute, with its :class:`~phasepose.DecodingInfo`.

    Raises
    ------
    PatternNotFoundError
        No significant lattice, or a fit that does not converge.
    DecodingError
        The code cannot be read or its position cannot be vouched for.
    """
    s = decode_stages(image, pattern, roi=roi, mask=mask, period_range_px=period_range_px, harmonics=harmonics,
                      false_alarm=false_alarm, min_snr=min_snr, weighting=weighting, max_p_wrong=max_p_wrong,
                      guard_bits=guard_bits, max_bit_errors=max_bit_errors, field=field)
    if estimator == "vernier":
        return _vernier_measurement(s.prep, s.fit, s.weights, pattern, s.decoded)
    fine = fine_fit(s, weighting=weighting, min_snr=min_snr, field=field)
    return absolute_measurement(fine, pattern, s.decoded)


@dataclass
class CodedStages:
    """What the coded path's stages made, up to the fine fit (:func:`decode_stages`).

    Attributes
    ----------
    prep : Prepared
    crop : CropFit
        The central crop refitted with its missing dots masked, the start of the fine fit:
        the affine one when the field model asked for it, even where the cells were read
        along the rigid one (its ``fit`` is then not :attr:`fit`).
    model : LatticeModel
        The components to fit to the whole field.
    fit : LatticeFit
        The crop's fit, checked, in the bright-dot gauge; the decoded indices refer to its
        phases, shifted to the dots by ``decoded.polarity`` (:func:`node_fit`).
    decoded : Decoded
    weights : numpy.ndarray of float32
        0/1 weights over the prepared region: the missing dots (and masked pixels) at 0.
    """

    prep: Prepared
    crop: CropFit
    model: LatticeModel
    fit: LatticeFit
    decoded: Decoded
    weights: np.ndarray


def decode_stages(image, pattern: MegarenaPattern, *, roi, mask, period_range_px, harmonics: bool,
                  false_alarm: float, min_snr: float, weighting: str, max_p_wrong: float, guard_bits,
                  max_bit_errors, field: str = "auto") -> CodedStages:
    """Steps 1 to 3 of the module docstring, and the missing-dot weights of step 4.

    Parameters
    ----------
    image, pattern, roi, mask, period_range_px, harmonics, false_alarm, min_snr, weighting, max_p_wrong
        As for :func:`measure_coded`.
    field : {"auto", "rigid", "affine"}
        As for :func:`phasepose.measure`: the masked crop is refitted affine for
        ``"affine"``, and for ``"auto"`` when its score test calls for it; the cells are
        then read along the affine lattice.
    guard_bits, max_bit_errors
        As for :func:`measure_coded`.

    Returns
    -------
    CodedStages

    Raises
    ------
    PatternNotFoundError, DecodingError
        As for :func:`measure_coded`.
    """
    frac = pattern.dot_size_um / pattern.period_um
    prep = prepare_image(image, roi, mask)
    carriers = locate_carriers(prep, period_range_px=period_range_px, false_alarm=false_alarm, superlattice=3,
                               dot_fraction=frac)
    opts = {"harmonics": harmonics, "min_snr": min_snr, "weighting": weighting, "max_p_wrong": max_p_wrong,
            "guard_bits": guard_bits, "max_bit_errors": max_bit_errors, "field": field}
    try:
        return stages_from_carriers(prep, pattern, carriers, **opts)
    except DecodingError as err:
        # The cells read on the lattice found follow no code: the carrier search may have
        # taken another lattice of the image for the dots' own (RELATED_LATTICES). Each is
        # looked for on its own, and must decode as any other would.
        for factor, turn in RELATED_LATTICES:
            other = related_carriers(prep, carriers, factor, turn, period_range_px, false_alarm, frac)
            if other is None:
                continue
            try:
                return stages_from_carriers(prep, pattern, other, **opts)
            except (DecodingError, PatternNotFoundError):
                continue
        raise err from None


#: Lattices of a Megarena image that the carrier search can take for the dots' own, as
#: ``(factor, turn)``: the dots' period is the found one times ``factor``, their axes
#: turned by ``turn`` rad. In the order tried:
#:
#: - ``(1/3, 0)``: the 3x3 super-cell's fundamental, where heavy blur has weakened the
#:   dots' own (a blur of 2 px at 6 px per period keeps 11 % of it, 78 % of the
#:   super-cell's at 18 px);
#: - ``(4/3, 0)``: the super-cell's fourth harmonic, 4/3 of the dots' frequency, where
#:   dust or an occluder has put its broadband power there;
#: - ``(sqrt 2, pi/4)``: the diagonal harmonic (1, 1) of the dots, where it outweighs the
#:   fundamentals (their lattice, read as the dots, holds the interstices too).
RELATED_LATTICES = ((1.0 / 3.0, 0.0), (4.0 / 3.0, 0.0), (math.sqrt(2.0), math.pi / 4))


def related_carriers(prep: Prepared, carriers, factor: float, turn: float, period_range_px, false_alarm: float,
                     dot_fraction: float):
    """The carriers of the lattice ``factor`` times coarser than ``carriers``, turned by ``turn``, or None.

    Parameters
    ----------
    prep : Prepared
    carriers : CarrierEstimate
        A lattice found whose cells follow no code.
    factor : float
        Period of the lattice looked for over that of ``carriers``.
    turn : float
        Angle of its axes from those of ``carriers``, rad.
    period_range_px, false_alarm
        As for :func:`phasepose.measure`.
    dot_fraction : float
        Dot side over period.

    Returns
    -------
    CarrierEstimate or None
        The strongest lattice at periods within 10 % of ``factor`` times the one found
        (below 0.4 of it for ``factor = 1/3``: beyond the super-cell's second harmonic, at
        half of it), if it lies in ``period_range_px``, its period is ``factor`` times the
        one found (within 5 %) and its axes are turned by ``turn`` (within 0.05 rad); None
        otherwise.
    """
    period = 2 * math.pi / carriers.kappa
    lo, hi = float(period_range_px[0]), float(period_range_px[1])
    want = factor * period
    if not lo <= want <= hi:
        return None
    search = (lo, 0.4 * period) if factor < 0.4 else (max(lo, want / 1.1), min(hi, 1.1 * want))
    try:
        found = locate_carriers(prep, period_range_px=search, false_alarm=false_alarm, superlattice=3,
                                dot_fraction=dot_fraction)
    except PatternNotFoundError:
        return None
    off = (found.theta - carriers.theta - turn + math.pi / 4) % (math.pi / 2) - math.pi / 4
    if abs(factor * found.kappa / carriers.kappa - 1) < 0.05 and abs(off) < 0.05:
        return found
    return None


def stages_from_carriers(prep: Prepared, pattern: MegarenaPattern, carriers, *, harmonics: bool, min_snr: float,
                         weighting: str, max_p_wrong: float, guard_bits, max_bit_errors,
                         field: str = "auto") -> CodedStages:
    """:func:`decode_stages` from the carriers on: the crop fits, the cells and the code.

    Parameters
    ----------
    prep : Prepared
    pattern : MegarenaPattern
    carriers : CarrierEstimate
        Starting rotation and wavenumber.
    harmonics, min_snr, weighting, max_p_wrong, guard_bits, max_bit_errors, field
        As for :func:`measure_coded`.

    Returns
    -------
    CodedStages

    Raises
    ------
    PatternNotFoundError
        A crop fit that does not converge or whose carriers are not significant.
    DecodingError
        The cells follow no code, or its position cannot be vouched for.
    """
    frac = pattern.dot_size_um / pattern.period_um
    crop = fit_crop(prep, carriers.kappa, carriers.theta, harmonics=harmonics, weighting=weighting)
    fit = crop.fit
    check_fit(fit, min_snr)
    opts = {"harmonics": harmonics, "min_snr": min_snr, "weighting": weighting, "field": field}
    decode = {"max_p_wrong": max_p_wrong, "guard_bits": guard_bits, "max_bit_errors": max_bit_errors}
    readings = polarity_readings(prep, fit, crop.window, frac, pattern.polarity)
    if len(readings) == 1:
        polarity, cells = readings[0]
        return _decoded_stages(prep, pattern, polarity, _code_readings(prep, pattern, crop, polarity, cells, **opts),
                               decode, harmonics=harmonics)
    # The code's structure cannot tell bright dots from dark ones (heavy blur): the code
    # itself must. Both readings are decoded, each with the other's evidence as a rival
    # hypothesis in its posterior (rival_share), so that at most one can pass.
    tries = {}
    for p, c in readings:
        try:
            tries[p] = list(_code_readings(prep, pattern, crop, p, c, **opts))
        except PatternNotFoundError as err:  # a reading that cannot be weighed: as choose_polarity would
            raise DecodingError(f"cannot tell bright dots from dark ones: the code reads about as well both ways, "
                                f"and the fit for {p} dots fails ({err}); give the pattern polarity=\"bright\" or "
                                "\"dark\" if the contrast is known") from None
    evidence = {p: max(_log_evidence(r[4], pattern.bits) for r in rs) for p, rs in tries.items()}
    if any(math.isnan(e) for e in evidence.values()):
        raise DecodingError("cannot tell bright dots from dark ones: the code reads about as well both ways, and "
                            "one reading has too few cells to weigh it; give the pattern polarity=\"bright\" or "
                            "\"dark\" if the contrast is known")
    errors = []
    for p, _ in readings:
        rival = evidence["dark" if p == "bright" else "bright"]
        try:
            return _decoded_stages(prep, pattern, p, tries[p], dict(decode, rival_log_evidence=rival),
                                   harmonics=harmonics)
        except DecodingError as err:
            errors.append(f"read as {p} dots: {err}")
    raise DecodingError("cannot tell bright dots from dark ones, and neither reading decodes: " + "; ".join(errors))


def _log_evidence(cells, code) -> float:
    """The evidence of the cells for the code (:func:`code_evidence`), NaN if none can be had."""
    try:
        post, renormalised = soft_decode(cells, code, guard=False)
    except DecodingError:
        return math.nan
    return code_evidence(post, renormalised)


def _code_readings(prep: Prepared, pattern: MegarenaPattern, crop: CropFit, polarity: str, cells, *, harmonics: bool,
                   min_snr: float, weighting: str, field: str):
    """The readings of the code window for one contrast of the dots, in the order to decode them.

    The crop refitted with its missing dots (by ``cells``) masked, then affine when the
    field model asks for it; yields ``(affine, crop, model, nodes, cells)`` per crop whose
    cells are to be decoded (the affine crop first where the field calls for it, the rigid
    one as its fallback), lazily.
    """
    frac = pattern.dot_size_um / pattern.period_um
    fit = crop.fit
    # the crop refitted with its missing dots masked (they would bias it)
    present = cells.score >= 0.5  # unread (NaN) cells are masked too: they may be missing dots
    w = missing_dot_weights(prep, node_fit(fit, polarity), cells.m1, cells.m2, present, window=crop.window)
    crop = fit_crop(prep, fit.kappa, fit.theta, harmonics=harmonics, weighting=weighting, phi=fit.phi,
                    crop_weights=w, window=crop.window)
    affine = None
    if field == "affine" or (field == "auto" and affine_supported(crop.fit, crop.xi)):
        affine = affine_crop(prep, crop)
        if affine is None and field == "affine":
            raise PatternNotFoundError("the affine fit of the central crop did not converge")
    window = read_window(prep.img.shape, 2 * math.pi / crop.fit.kappa, pattern.code_depth)
    crops = [crop]
    if affine is not None and (field == "affine" or _rigid_cells_drift(crop.fit, prep, window)):
        # with "auto", the rigid crop stays the fallback: the affine one extrapolated to the
        # edges of a field that is not affine (a lens's distortion) can read worse
        crops = [affine] + (crops if field == "auto" else [])
    # The harmonics are selected on the crop the fine fit starts from: the affine one where
    # there is one, whichever crop's cells decode (_decoded_stages). The selection is needed
    # only after decoding: it runs aside while the cells are read and decoded (nothing
    # changes the crops meanwhile).
    affine_model = None if affine is None else run_aside(select_harmonics, affine, harmonics=harmonics)
    for crop in crops:
        check_fit(crop.fit, min_snr)
        model = affine_model if affine_model is not None else run_aside(select_harmonics, crop, harmonics=harmonics)
        nodes = node_fit(crop.fit, polarity)
        cells = read_cells(prep, nodes, *read_window(prep.img.shape, 2 * math.pi / crop.fit.kappa,
                                                     pattern.code_depth), frac, dark=polarity == "dark")
        yield affine, crop, model, nodes, cells


def _decoded_stages(prep: Prepared, pattern: MegarenaPattern, polarity: str, readings, decode: dict, *,
                    harmonics: bool) -> CodedStages:
    """The code decoded from the first of ``readings`` (:func:`_code_readings`) that decodes,
    and the missing-dot weights of the whole field.

    Raises
    ------
    DecodingError
        No reading decodes: the last one's refusal.
    """
    readings = iter(readings)
    item = next(readings)
    while True:
        affine, crop, model, nodes, cells = item
        try:
            decoded = decode_cells(cells, pattern.bits, pattern.code_depth, **decode)
            break
        except DecodingError:
            item = next(readings, None)
            if item is None:
                raise
    fit = crop.fit
    model = model.result()
    if polarity == "dark":
        decoded = dataclasses.replace(decoded, polarity=polarity)

    # the whole field, with the missing dots masked
    H, W = prep.img.shape
    m1, m2 = cell_indices(prep, nodes, slice(0, H), slice(0, W))  # every cell of the field
    w = missing_dot_weights(prep, nodes, m1, m2, pattern.dot_present(*decoded.dot_indices(m1, m2)))
    # the fine fit starts from the affine crop where there is one (the field calls for it),
    # whose harmonics ``model`` holds then (_code_readings)
    if affine is not None:
        crop = affine
    return CodedStages(prep, crop, model, fit, decoded, w)


# Largest displacement of the cells read along the rigid crop fit, at the corners of the
# read window, by the strain its score test found, as a share of the period: the cells are
# sampled at a quarter of the dot's side and half a period from their centres, so a drift of
# a twentieth of a period reads the same cells.
_MAX_CELL_DRIFT = 0.05


def _rigid_cells_drift(fit: LatticeFit, prep: Prepared, window) -> bool:
    """Whether the strain of a rigid crop fit moves the cells at the read window's corners by
    more than :data:`_MAX_CELL_DRIFT` of a period (then they are read along the affine fit)."""
    rows, cols = window
    corner = math.hypot(float(np.max(np.abs(prep.xi[0][cols]))), float(np.max(np.abs(prep.xi[1][rows]))))
    strain = math.inf if fit.strain is None else float(np.hypot(*fit.strain))
    return strain * corner > _MAX_CELL_DRIFT * 2 * math.pi / fit.kappa


def fine_fit(stages: CodedStages, *, weighting: str, min_snr: float, field: str = "auto") -> LatticeFit:
    """Step 4 of the module docstring: the whole field fitted with the missing dots masked.

    Parameters
    ----------
    stages : CodedStages
        Its prepared image is masked in place (it is not needed afterwards).
    weighting, min_snr, field
        As for :func:`phasepose.measure` (``field`` as for
        :func:`phasepose._pipeline.fit_field`).

    Returns
    -------
    LatticeFit
        Checked, in the bright-dot gauge, with phases continuous from those of
        ``stages.fit`` (to which the decoded indices refer).

    Raises
    ------
    PatternNotFoundError
        The fit did not converge or its carriers are not significant.
    DecodingError
        The fit moved by more than a quarter period from the decoded cells.
    """
    prep, crop, model, fit, w = stages.prep, stages.crop, stages.model, stages.fit, stages.weights
    # the prepared image is not needed any more: mask it in place (saves a copy of the field)
    masked = prep.img
    # the harmonics not fitted, estimated on the crop, taken out; the mask's moments summed in that pass
    grid = remove_fixed_harmonics(masked, w, prep, crop, model, field_taper(prep, crop, model))
    fine = fit_field(prep, crop, model, weighting=weighting, weights=w, masked_image=masked, field=field, grid=grid)
    if not fine.converged and crop.shape == prep.img.shape and crop.fit.converged:
        # The crop is the whole field (a small image): where the lattice is not rigid over it
        # (axes not perpendicular, a pixel size that varies), the untapered field fit can
        # fail to converge where the crop's tapered fit, missing dots masked, did.
        log.warning("the fit of the %d x %d px field did not converge; its fit with tapered edges is the "
                    "result (the lattice is not rigid over the field)", *prep.img.shape)
        fine = crop.fit
    check_fit(fine, min_snr)
    # the fine fit must stay on the cells it was decoded on (phase change below a quarter cell)
    fine.phi = fit.phi + phase_change(fine.phi, fit.phi, "the fine fit")
    return fine




def phase_change(phi, phi_decoded, what: str) -> np.ndarray:
    """``phi - phi_decoded`` wrapped into ``[-pi, pi)``.

    Parameters
    ----------
    phi, phi_decoded : numpy.ndarray (2,)
        Phases of the two fundamentals, rad.
    what : str
        The fit that gave ``phi``, for the message.

    Returns
    -------
    numpy.ndarray (2,)
        The change, rad.

    Raises
    ------
    DecodingError
        A change beyond a quarter period (the fit left the cells it was decoded on).
    """
    dphi = (phi - phi_decoded + math.pi) % (2 * math.pi) - math.pi
    if np.max(np.abs(dphi)) > math.pi / 2:
        raise DecodingError(f"{what} moved by more than a quarter period from the decoded cells")
    return dphi


def _decoding_info(Ic, decoded: Decoded) -> DecodingInfo:
    """The decoding details, in the pattern's row (i) and column (j) order."""
    axes, j_axis = decoded.axes, decoded.j_axis
    i_axis = 1 - j_axis
    return DecodingInfo(
        row_index=int(round(Ic[i_axis])), col_index=int(round(Ic[j_axis])),
        bits_visible=(axes[i_axis].visible, axes[j_axis].visible),
        bit_errors=(axes[i_axis].errors, axes[j_axis].errors),
        margin=(axes[i_axis].margin, axes[j_axis].margin),
        quadrant=decoded.quadrant, p_wrong=decoded.p_wrong,
    )


def absolute_measurement(fit: LatticeFit, pattern: MegarenaPattern, decoded: Decoded) -> Measurement:
    """The absolute pose from the fine fit and the decoded indices.

    Parameters
    ----------
    fit : LatticeFit
        The fine fit, checked, its phases those to which ``decoded`` refers.
    pattern : MegarenaPattern
    decoded : Decoded

    Returns
    -------
    Measurement
        Absolute; ``theta`` in ``(-pi, pi]``.
    """
    P = pattern.period_um
    Ic, c, A = decoded.centre_point(fit.phi - node_phase(decoded.polarity), P)
    theta = wrap_angle(fit.theta + decoded.quadrant * math.pi / 2)
    pixel = fit.kappa * P / (2 * math.pi)
    cov = pose_covariance_matrix(fit, theta, c, P, A)
    return pose_measurement(c, theta, pixel, cov, A @ fit.cov[:2, :2] @ A.T, fit, period_px=P / pixel,
                            n_pixels=fit.n_pixels, decoding=_decoding_info(Ic, decoded), polarity=decoded.polarity,
                            dc_dphi=A)


def _vernier_measurement(prep: Prepared, fit: LatticeFit, weights, pattern: MegarenaPattern,
                         decoded: Decoded) -> Measurement:
    """The decoded pose by the reference library's definition of its figures.

    A Hann-weighted fit of the two fundamental carriers, each with its own vector
    (:func:`phasepose._lattice.fit_affine_carriers`), with the missing dots masked
    (``weights``: their pattern follows the code, which would bias an unmasked fit of the
    pixel size); ``theta`` is the angle of the pattern's first axis (its columns ``j``),
    the pixel size comes from the period of its second axis (rows ``i``), and ``c`` from
    the phases at the image centre. On an image without distortion or shear this agrees
    with the default estimator within the noise; on a distorted one it reproduces the
    reference's centre-weighted figures.
    """
    P = pattern.period_um
    Q = cell_frame(fit)
    noise = noise_rms(fit)
    af = fit_affine_carriers(prep.img, prep.xi, k=fit.kappa * Q, phi=fit.phi, noise_var=noise**2, mask=weights)
    if not af.converged:
        raise PatternNotFoundError(f"the two-carrier fit did not converge in {af.iterations} iterations")
    phi = fit.phi + phase_change(af.phi, fit.phi, "the two-carrier fit")
    Ic, c, A = decoded.centre_point(phi - node_phase(decoded.polarity), P)
    dirs, j = decoded.dirs, decoded.j_axis
    i = 1 - j
    row_u = P * dirs[j] * af.k[j] / (2 * math.pi)  # d(pattern u)/d(pixel), um/px
    row_v = P * dirs[i] * af.k[i] / (2 * math.pi)
    theta = math.atan2(row_u[1], row_u[0])
    pixel = float(np.hypot(*row_v))
    R = rotation_matrix(theta)
    dR = rotation_derivative(theta)
    # Jacobian of (x, y, theta, pixel) on (phi1, phi2, k1x, k1y, k2x, k2y)
    kj, ki = af.k[j], af.k[i]
    T = np.zeros((4, 6))
    T[:2, :2] = -R @ A
    dtheta = np.zeros(6)
    dtheta[2 + 2 * j: 4 + 2 * j] = np.array([-kj[1], kj[0]]) / float(kj @ kj)
    T[:2] += np.outer(-dR @ c, dtheta)
    T[2] = dtheta
    T[3, 2 + 2 * i: 4 + 2 * i] = P * ki / (2 * math.pi * float(np.hypot(*ki)))
    return pose_measurement(c, theta, pixel, T @ af.cov @ T.T, A @ af.cov[:2, :2] @ A.T, fit, period_px=P / pixel,
                            n_pixels=prep.img.size, decoding=_decoding_info(Ic, decoded), polarity=decoded.polarity)
