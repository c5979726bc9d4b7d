"""The coded path: the absolute pose on a Megarena target.

The stages of :mod:`phasepose._pipeline`, and those of the code: read the cells, decode,
mask the missing dots, refit (``docs/megarena.md``, "What decoding has to find"):

1. Prepare the image, find the carriers (allowing for the 3x3 super-cell), fit a central
   crop and check it. That fit is biased by the missing dots, but it places every cell.
2. Tell bright dots from dark ones (:mod:`phasepose._megarena.polarity`), read the cells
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
    choose_polarity,
    decode_cells,
    missing_dot_weights,
    node_fit,
    node_phase,
    read_cells,
    read_window,
)
from ._patterns import MegarenaPattern
from ._pipeline import (
    CropFit,
    LatticeModel,
    Prepared,
    affine_crop,
    affine_supported,
    check_fit,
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

__all__ = ["measure_coded", "CodedStages", "decode_stages", "fine_fit", "phase_change", "absolute_measurement"]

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
        # Under heavy blur the 3x3 super-cell's harmonic can outweigh the dots' own
        # fundamental so far that the carrier search takes it for the lattice: the cells
        # read at that period follow no code. The dots' lattice, three times finer, is then
        # looked for on its own, and must decode as any other would.
        finer = finer_carriers(prep, carriers, period_range_px, false_alarm, frac)
        if finer is None:
            raise
        try:
            return stages_from_carriers(prep, pattern, finer, **opts)
        except (DecodingError, PatternNotFoundError):
            raise err from None


def finer_carriers(prep: Prepared, carriers, period_range_px, false_alarm: float, dot_fraction: float):
    """The carriers of a lattice three times finer than ``carriers`` with the same axes, or None.

    Parameters
    ----------
    prep : Prepared
    carriers : CarrierEstimate
        A lattice found whose cells follow no code.
    period_range_px, false_alarm
        As for :func:`phasepose.measure`.
    dot_fraction : float
        Dot side over period.

    Returns
    -------
    CarrierEstimate or None
        The strongest lattice at periods below 0.4 of the one found (beyond the super-cell's
        second harmonic, at half of it), if its period is a third of it (within 5 %) and
        its axes are the same (within 0.05 rad); None otherwise.
    """
    period = 2 * math.pi / carriers.kappa
    lo = float(period_range_px[0])
    if period / 3 < lo:
        return None
    try:
        finer = locate_carriers(prep, period_range_px=(lo, 0.4 * period), false_alarm=false_alarm, superlattice=3,
                                dot_fraction=dot_fraction)
    except PatternNotFoundError:
        return None
    turn = (finer.theta - carriers.theta + math.pi / 4) % (math.pi / 2) - math.pi / 4
    if abs(finer.kappa / (3 * carriers.kappa) - 1) < 0.05 and abs(turn) < 0.05:
        return finer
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
    polarity, cells = choose_polarity(prep, fit, crop.window, frac, pattern.polarity)
    dark = polarity == "dark"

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

    # read the cells and decode
    for k, crop in enumerate(crops):
        model = select_harmonics(crop, harmonics=harmonics)
        fit = crop.fit
        check_fit(fit, min_snr)
        nodes = node_fit(fit, polarity)
        cells = read_cells(prep, nodes, *read_window(prep.img.shape, 2 * math.pi / fit.kappa, pattern.code_depth),
                           frac, dark=dark)
        try:
            decoded = decode_cells(cells, pattern.bits, pattern.code_depth, max_p_wrong=max_p_wrong,
                                   guard_bits=guard_bits, max_bit_errors=max_bit_errors)
            break
        except DecodingError:
            if k == len(crops) - 1:
                raise
    if dark:
        decoded = dataclasses.replace(decoded, polarity=polarity)

    # the whole field, with the missing dots masked
    H, W = prep.img.shape
    m1, m2 = cell_indices(prep, nodes, slice(0, H), slice(0, W))  # every cell of the field
    w = missing_dot_weights(prep, nodes, m1, m2, pattern.dot_present(*decoded.dot_indices(m1, m2)))
    # the fine fit starts from the affine crop where there is one (the field calls for it)
    if affine is not None and crop is not affine:
        crop, model = affine, select_harmonics(affine, harmonics=harmonics)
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
    masked *= w
    remove_fixed_harmonics(masked, w, prep, crop, model)  # the harmonics not fitted, estimated on the crop
    fine = fit_field(prep, crop, model, weighting=weighting, weights=w, masked_image=masked, field=field)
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
