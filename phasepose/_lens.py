"""The pose through a lens: the field estimated from tiles, the image undistorted, then measured.

The lattice fit is rigid. A lens (and a sheared or tilted target) is handled around it
(``docs/method.md``, "Lens distortion"):

1. measure the image with the rigid pipeline; measure tiles of the raw image against the
   lattice of that fit seen through the current field ``T`` (the identity at first;
   :mod:`phasepose._tiles`);
2. fit the tiles' positions with the field model ``y = b + M L(x_d)`` (``L`` the lens of
   :mod:`phasepose._calibration`, radial terms and a thin prism; ``M`` an affine map) by
   weighted least squares;
3. resample the raw image onto the coordinates ``T(x_d) = S L(x_d)``, where ``S`` is the
   symmetric unimodular part of ``M`` (its rotation, scale and ``b`` are the rigid fit's
   to find), and measure that image with the rigid pipeline (a coded target's from the
   lattice and decoding already known, checked by its cells: :func:`measure_known`);
   repeat from 1 with the new ``T`` until its change is negligible;
4. report the pose at the raw image centre: the pattern point ``p(T(0))`` and the polar
   decomposition of the full Jacobian ``J_r dT/dx_d(0)``.

The resampling is :mod:`phasepose._resample`'s. It correlates and smooths the noise: the
fit's white-noise covariance is scaled by the kernel's noise gain at the lattice's
frequencies (:meth:`~phasepose._resample.Resampler.noise_gain`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.interpolate import BSpline, RectBivariateSpline
from scipy.stats import norm

from ._calibration import (
    CameraCalibration,
    half_diagonal,
    radial_distort,
    radial_jacobian,
    radial_undistort,
)
from ._coded import (
    CodedStages,
    absolute_measurement,
    decode_stages,
    fine_fit,
    phase_change,
)
from ._errors import DecodingError, PatternNotFoundError
from ._geometry import local_pose
from ._lattice import LatticeFit, component_frequencies
from ._measurement import FieldModel, Measurement
from ._megarena import (
    Decoded,
    cell_indices,
    missing_dot_weights,
    node_fit,
    read_cells,
    read_window,
)
from ._patterns import MegarenaPattern
from ._periodic import periodic_measurement, periodic_stages
from ._pipeline import check_fit, crop_window, fit_crop, prepare_image, select_harmonics
from ._resample import Resampler
from ._rigidity import RIGIDITY_MAX_CHI2, crop_disagreement
from ._threads import limited_blas
from ._tiles import TilePhases, tile_phases
from ._validate import as_grey_image, saturation_level

log = logging.getLogger(__name__)

__all__ = [
    "START_PASS_MAX_AFFINE_PX",
    "FieldMap",
    "Known",
    "LensResult",
    "Stage",
    "decoding_holds",
    "fit_field_map",
    "known_of",
    "lens_called_for",
    "lens_field",
    "lens_fits",
    "lens_misfit",
    "lens_misfits",
    "lens_start",
    "lens_test",
    "map_of_params",
    "measure_fitted",
    "measure_known",
    "measure_stage",
    "nonrigid_part",
    "pooled_lens_fit",
    "remap_maps",
    "rigid_fit_disputed",
    "start_map",
]

# Iterations of the lens estimate, and the correction (px, non-rigid part, over the tiles)
# below which it stops: 1e-4 px is a tenth of the accuracy aimed at.
_MAX_ITER = 8
_TOL_PX = 1e-4
# The iteration converges linearly: each correction is at most about this share of the one
# before, once ``T`` is within a few 0.1 px (the renders of examples/benchmark_lens.py and
# the shared real image: 0.002-0.02; from the identity, 0.07). Without a previous one it is
# the rate assumed to predict the next.
_MAX_RATE = 0.03
# Prior on the distortion centre (about the image centre, in units of the normalising
# radius): it matters only where the radial terms are nil or nearly so (a thin prism alone),
# where the centre is undetermined (a prism about another centre is the same prism plus an
# affine map) and a wider prior lets the iteration wander off by hundreds of px and fail.
# Elsewhere it is far wider than the centre's sigma (the shared real image: 1.2 px, its
# centre 0.15 r_n off, pulled by 0.03 px).
_CENTER_PRIOR = 0.1
# Step of the coarse grid on which the resampling maps are computed exactly, px.
_MAP_STEP = 8


@dataclass(frozen=True)
class FieldMap:
    """``T(x_d) = S L(x_d)``: the lens ``L`` (radial and thin prism) then a symmetric unimodular ``S`` (px -> px)."""

    k1: float = 0.0
    k2: float = 0.0
    center: tuple[float, float] = (0.0, 0.0)
    radius: float = 1.0
    S: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(2))
    prism: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def of_calibration(cls, cal: CameraCalibration) -> FieldMap:
        return cls(cal.k1, cal.k2, tuple(cal.center_px), cal.radius_px, prism=cal.prism)

    def forward(self, x_d) -> np.ndarray:
        return radial_undistort(x_d, self.k1, self.k2, self.center, self.radius, self.prism) @ self.S.T

    def inverse(self, x_r) -> np.ndarray:
        z = np.asarray(x_r, float) @ np.linalg.inv(self.S).T
        return radial_distort(z, self.k1, self.k2, self.center, self.radius, self.prism)

    def jacobian(self, x_d) -> np.ndarray:
        return self.S @ radial_jacobian(x_d, self.k1, self.k2, self.center, self.radius, self.prism)

    def grid(self, xs, ys) -> np.ndarray:
        """:meth:`forward` at every pixel of the grid ``xs x ys`` (H, W, 2)."""
        return _lens_affine_grid(self.k1, self.k2, self.center, self.radius, self.prism, self.S, (0.0, 0.0), xs, ys)

    @property
    def identity(self) -> bool:
        return (self.k1 == 0 and self.k2 == 0 and self.prism[0] == 0 and self.prism[1] == 0
                and np.array_equal(self.S, np.eye(2)))


# The field model's parameters: p = [bx, by, M00, M01, M10, M11, cx, cy, k1, k2, s1, s2].
_N_PARAMS = 12
# Where (k1, k2, cx, cy, s1, s2), the order of CameraCalibration.covariance, are in p.
_LENS_INDEX = [8, 9, 6, 7, 10, 11]
# The parameters of the radial lens alone (the prism held at its value).
_RADIAL = np.arange(10)


def _model(p, x_dq, wq, radius):
    """The field model's mean over each tile: at ``x_dq`` (n, Q, 2) with quadrature weights ``wq`` (Q,)."""
    M = p[2:6].reshape(2, 2)
    return p[:2] + np.einsum("q,nqi->ni", wq, radial_undistort(x_dq, p[8], p[9], p[6:8], radius, p[10:12])) @ M.T


def _model_jacobian(p, x_dq, wq, radius):
    """d :func:`_model` / d p, (n, 2, 10)."""
    n, Q = x_dq.shape[:2]
    Jp = _point_jacobian(p, x_dq.reshape(-1, 2), radius).reshape(n, Q, 2, _N_PARAMS)
    return np.einsum("q,nqij->nij", wq, Jp)


def _point_jacobian(p, x_d, radius):
    """d (b + M L(x_d)) / d p at points ``x_d`` (n, 2): (n, 2, 12)."""
    n = len(x_d)
    M = p[2:6].reshape(2, 2)
    c = p[6:8]
    L = radial_undistort(x_d, p[8], p[9], c, radius, p[10:12])
    d = x_d - c
    r2 = np.sum(d * d, axis=1) / radius**2
    Jm = np.zeros((n, 2, _N_PARAMS))
    Jm[:, 0, 0] = Jm[:, 1, 1] = 1.0
    Jm[:, 0, 2], Jm[:, 0, 3] = L[:, 0], L[:, 1]
    Jm[:, 1, 4], Jm[:, 1, 5] = L[:, 0], L[:, 1]
    # dL/dc = I - dL/dx_d
    dLdc = np.eye(2) - radial_jacobian(x_d, p[8], p[9], c, radius, p[10:12])
    Jm[:, :, 6:8] = M @ dLdc
    Jm[:, :, 8] = (d * r2[:, None]) @ M.T
    Jm[:, :, 9] = (d * (r2 * r2)[:, None]) @ M.T
    Jm[:, :, 10] = radius * r2[:, None] * M[:, 0]
    Jm[:, :, 11] = radius * r2[:, None] * M[:, 1]
    return Jm


def _whitened(cov):
    """Per-point whitening matrices ``W`` with ``W cov W^T = I`` (n, 2, 2)."""
    Lc = np.linalg.cholesky(cov)
    return np.linalg.inv(Lc)


def fit_field_map(x_d, wq, y, cov, radius: float, *, lens: bool = True, prism: bool = True, p0=None,
                  iterations: int = 20):
    """Weighted least-squares fit of ``y = b + M L(x_d)`` (module docstring).

    Parameters
    ----------
    x_d : numpy.ndarray (n, Q, 2)
        Raw positions of Q quadrature points over each tile: the tile measures the mean of
        the field over it (:class:`phasepose._tiles.TilePhases`), px.
    wq : numpy.ndarray (Q,)
        The quadrature weights (sum 1).
    y : numpy.ndarray (n, 2)
        The tiles' positions in the rigid fit's coordinates, px.
    cov : numpy.ndarray (n, 2, 2)
        Covariance of each ``y``, px^2.
    radius : float
        The normalising radius, px.
    lens : bool
        Fit ``k1, k2`` and the centre; False: the affine part alone.
    prism : bool
        With ``lens``: fit the thin prism ``s1, s2`` too (else held at ``p0``'s).
    p0 : numpy.ndarray (12,), optional
        Start.

    Returns
    -------
    p : numpy.ndarray (12,)
        ``[bx, by, M00, M01, M10, M11, cx, cy, k1, k2, s1, s2]``.
    cov_p : numpy.ndarray (12, 12)
        Its covariance, scaled by the reduced chi-square when that exceeds 1 (a misfit the
        tiles' noise does not explain widens the uncertainty).
    """
    Wt = _whitened(cov)
    p = np.array([0, 0, 1, 0, 0, 1, 0, 0, 0, 0, 0, 0], float) if p0 is None else np.array(p0, float)
    free = (np.arange(_N_PARAMS) if prism else _RADIAL) if lens else np.arange(6)
    prior_w = 1.0 / (_CENTER_PRIOR * radius)
    for _ in range(iterations):
        r = np.einsum("nij,nj->ni", Wt, y - _model(p, x_d, wq, radius)).ravel()
        A = np.einsum("nij,njk->nik", Wt, _model_jacobian(p, x_d, wq, radius)).reshape(-1, _N_PARAMS)[:, free]
        if lens:  # the prior rows on the centre
            prior = np.zeros((2, len(free)))
            prior[0, 6], prior[1, 7] = prior_w, prior_w
            A = np.vstack([A, prior])
            r = np.concatenate([r, -prior_w * p[6:8]])
        step, *_ = np.linalg.lstsq(A, r, rcond=None)
        p[free] += step
        if np.max(np.abs(step[:6])) < 1e-12 and (not lens or np.max(np.abs(step[6:8])) < 1e-9):
            break
    r = np.einsum("nij,nj->ni", Wt, y - _model(p, x_d, wq, radius)).ravel()
    dof = max(len(r) - len(free), 1)
    chi2 = float(r @ r) / dof
    cov_p = np.zeros((_N_PARAMS, _N_PARAMS))
    cov_p[np.ix_(free, free)] = np.linalg.inv(A.T @ A) * max(chi2, 1.0)
    return p, cov_p


def _polar(M):
    """``M = (s Q) S``: ``Q`` a rotation, ``s > 0``, ``S`` symmetric positive definite of determinant 1."""
    U, sv, Vt = np.linalg.svd(M)
    Q = U @ Vt
    P = Vt.T @ np.diag(sv) @ Vt
    s = math.sqrt(float(np.prod(sv)))
    return s, Q, P / s


def map_of_params(p, radius: float) -> FieldMap:
    """The :class:`FieldMap` of the fitted parameters (the symmetric unimodular part of ``M``)."""
    _, _, S = _polar(p[2:6].reshape(2, 2))
    return FieldMap(float(p[8]), float(p[9]), (float(p[6]), float(p[7])), radius, S, (float(p[10]), float(p[11])))


def nonrigid_part(T: FieldMap, T0: FieldMap, pts) -> np.ndarray:
    """``T - T0`` over ``pts`` less its best similarity (the part the rigid fit does not absorb), px."""
    d = T.forward(pts) - T0.forward(pts)
    x, y = pts[:, 0], pts[:, 1]
    one, zero = np.ones_like(x), np.zeros_like(x)
    A = np.concatenate([np.stack([one, zero, x, -y], 1), np.stack([zero, one, y, x], 1)])
    q, *_ = np.linalg.lstsq(A, np.concatenate([d[:, 0], d[:, 1]]), rcond=None)
    res = np.concatenate([d[:, 0], d[:, 1]]) - A @ q
    return res.reshape(2, -1).T, q


# Resampling ----------------------------------------------------------------------------------


def _smooth_field(fun, xs, ys):
    """``fun`` ((..., 2) -> (..., 2), a smooth polynomial field) on the grid ``xs x ys``, its two
    components (H, W) each: exact on an 8 px grid, cubic splines between (they follow it to
    ~1e-6 px, tests/test_lens.py), evaluated as products with their sparse B-spline bases
    along each axis."""
    gx = np.linspace(xs[0] - 1, xs[-1] + 1, max(4, len(xs) // _MAP_STEP + 2))
    gy = np.linspace(ys[0] - 1, ys[-1] + 1, max(4, len(ys) // _MAP_STEP + 2))
    coarse = fun(np.stack(np.meshgrid(gx, gy), axis=-1))
    out = []
    for k in (0, 1):
        ty, tx, c = RectBivariateSpline(gy, gx, coarse[..., k]).tck
        if k == 0:  # the same knots for both components (the grid's)
            By = BSpline.design_matrix(ys, ty, 3).tocsr()
            Bx = BSpline.design_matrix(xs, tx, 3).tocsr()
        out.append(By @ (Bx @ c.reshape(len(ty) - 4, len(tx) - 4).T).T)
    return out


def _lens_affine_grid(k1, k2, center, radius, prism, A, b, xs, ys) -> np.ndarray:
    """``b + A L(x)`` (``L`` the lens, :func:`~phasepose._calibration.radial_undistort`) at every
    pixel ``x`` of the grid ``xs x ys``: (H, W, 2), px. The closed form, its radius separable
    in the two axes (a few passes over the grid)."""
    cx, cy = float(center[0]), float(center[1])
    dx, dy = np.asarray(xs, float) - cx, np.asarray(ys, float) - cy
    r2 = np.add.outer(dy * dy / radius**2, dx * dx / radius**2)
    f = k2 * r2
    f += k1
    f *= r2
    f += 1.0
    # in place on three grid-sized buffers besides the result (r2, f, ly; a fourth for a
    # prism): f becomes lx, r2 the scratch once the prism has read it
    ly = f * dy[:, None]
    lx = np.multiply(f, dx[None, :], out=f)
    lx += cx
    ly += cy
    if prism[0] or prism[1]:
        lx += (radius * float(prism[0])) * r2
        ly += np.multiply(r2, radius * float(prism[1]), out=r2)
    A = np.asarray(A, float)
    out = np.empty((len(ys), len(xs), 2))
    for i in (0, 1):
        np.multiply(lx, A[i, 0], out=out[..., i])
        out[..., i] += np.multiply(ly, A[i, 1], out=r2)
        out[..., i] += float(b[i])
    return out


def _pixel_coords(shape):
    H, W = shape
    return np.arange(W) - (W - 1) / 2.0, np.arange(H) - (H - 1) / 2.0


def remap_maps(T: FieldMap, shape):
    """Source positions of every output pixel of ``T`` (columns, rows; float32, then float64) and the
    pixels whose source lies at least 3 px inside the frame below and 4 px above (a Lanczos-4
    reach; :class:`~phasepose._resample.Resampler` finds its own window from the positions)."""
    H, W = shape
    mx, my = _source_maps(T, shape)
    valid = (mx >= 3) & (mx <= W - 5) & (my >= 3) & (my <= H - 5)
    return mx.astype(np.float32), my.astype(np.float32), mx, my, valid


def _source_maps(T: FieldMap, shape):
    """The source column and row of every output pixel of ``T`` (float64, px from the top-left
    pixel's centre)."""
    H, W = shape
    mx, my = _smooth_field(T.inverse, *_pixel_coords(shape))
    mx += (W - 1) / 2.0
    my += (H - 1) / 2.0
    return mx, my


# Measuring one resampled image ---------------------------------------------------------------


@dataclass
class Stage:
    """One measurement of an image and what the tiles need of it: its lattice fit, the
    missing-dot (and mask) weights over the region fitted, the region and its pixel
    coordinates (px from the image centre)."""

    measurement: Measurement | None  # None: a lattice predicted, not fitted (measure_known)
    fit: LatticeFit
    weights: np.ndarray | None  # over the region, in the resampled image
    region: tuple  # (rows, cols) of the region fitted
    xi: tuple
    decoded: Decoded | None = None  # a coded target's decoded indices, to which fit's phases refer
    crop: LatticeFit | None = None  # the central crop's fit, for the rigidity test (phasepose._rigidity)


@dataclass(frozen=True)
class Known:
    """What a measurement of a resampled image starts from: the lattice ``fit`` of an earlier
    measurement (phases ``K y + phi`` over its coordinates ``y``), the map ``y = A x + b`` from
    the coordinates ``x`` of the image to measure to those, and the decoded indices the
    fit's phases refer to."""

    fit: LatticeFit
    decoded: Decoded
    A: np.ndarray
    b: np.ndarray

    def predicted(self) -> LatticeFit:
        """The rigid lattice nearest to ``fit`` seen through the map (phases continuous with
        ``fit``'s, so that the decoded indices still refer to them)."""
        K = self.fit.carrier_matrix() @ self.A
        theta = math.atan2(K[0, 1] - K[1, 0], K[0, 0] + K[1, 1])
        kappa = math.sqrt(max(float(np.linalg.det(K)), 0.0))
        phi = np.asarray(self.fit.phi, float) + self.fit.carrier_matrix() @ self.b
        return dataclasses.replace(self.fit, kappa=kappa, theta=theta, phi=phi, carriers=None)


def known_of(st: Stage, p, T: FieldMap, frame=None) -> Known | None:
    """How the lattice of ``st`` is seen in an image resampled through ``T``, where ``p``
    (:func:`fit_field_map`'s parameters) is the map ``y = b + M L(x_d)`` from raw pixels to
    the coordinates of ``st``'s fit and ``T = S L`` shares its lens: ``y = b + M S^-1 T(x_d)``.
    ``frame`` ``(A0, b0)``: ``p`` maps to ``y' `` with ``y = A0 y' + b0``. None without a
    decoded stage."""
    if st.decoded is None:
        return None
    A = np.asarray(p[2:6], float).reshape(2, 2) @ np.linalg.inv(T.S)
    b = np.asarray(p[:2], float)
    if frame is not None:
        A0, b0 = frame
        A, b = A0 @ A, A0 @ b + b0
    return Known(st.fit, st.decoded, A, b)


# Largest share of the cells read whose presence may disagree with the decoded indices
# carried from an earlier measurement (as a tracked frame's: a lattice placed one period off
# disagrees on most missing dots, noise on far fewer than 1 %).
_MAX_CELL_MISMATCH = 0.01


def decoding_holds(prep, nodes: LatticeFit, crop_cells, window, pattern: MegarenaPattern, decoded: Decoded) -> bool:
    """Whether the cells read on the lattice ``nodes`` (phases zero on the dots) show the dots
    that ``decoded`` predicts there: those of the central crop ``crop_cells`` (read over
    ``window``) where it spans twice the code depth (a position of the code is unique over
    that many cells along each axis), else those of the code window; at most
    :data:`_MAX_CELL_MISMATCH` of the cells read may disagree."""
    period = 2 * math.pi / nodes.kappa
    cells = crop_cells
    if min(r.stop - r.start for r in window) < 2 * pattern.code_depth * period:
        cells = read_cells(prep, nodes, *read_window(prep.img.shape, period, pattern.code_depth),
                           pattern.dot_size_um / pattern.period_um, dark=decoded.polarity == "dark")
    read = np.isfinite(cells.score)
    expected = pattern.dot_present(*decoded.dot_indices(cells.m1, cells.m2))
    mismatch = int(np.count_nonzero(read & ((cells.score >= 0.5) != expected)))
    if not read.any() or mismatch > _MAX_CELL_MISMATCH * int(read.sum()):
        log.debug("the cells read on the predicted lattice disagree with the decoding (%d of %d)", mismatch,
                  int(read.sum()))
        return False
    return True


def measure_known(img, pattern: MegarenaPattern, mask, opts, roi, known: Known, fit: bool = True) -> Stage | None:
    """The rigid measurement of a resampled coded image whose lattice and decoded indices are
    known from an earlier measurement (:class:`Known`), without the carrier search, the first
    crop fit and the decoding; None where the cells read at the predicted places do not show
    the dots the decoded indices predict, or the fit leaves its start: the full measurement
    (:func:`measure_stage`) is then needed. ``fit=False``: no fit, the predicted lattice
    and the missing-dot weights on it (the stage's ``measurement`` None), for tiles.

    As a tracked frame (:mod:`phasepose._tracking`): the central crop's cells are read on the
    predicted lattice (the code window's where the crop spans fewer than twice the code
    depth) and must show the predicted dots; the crop is fitted from the prediction with its
    missing dots masked, the harmonics selected on it, the whole field fitted with the
    missing dots masked as the single-frame path does (:func:`phasepose._coded.fine_fit`).
    """
    start = known.predicted()
    decoded = known.decoded
    prep = prepare_image(img, roi, mask)
    frac = pattern.dot_size_um / pattern.period_um
    period = 2 * math.pi / start.kappa
    dark = decoded.polarity == "dark"
    nodes = node_fit(start, decoded.polarity)
    window = crop_window(prep, period)
    crop_cells = read_cells(prep, nodes, *window, frac, dark=dark)
    if not decoding_holds(prep, nodes, crop_cells, window, pattern, decoded):
        return None
    H, W = prep.img.shape
    if not fit:
        m1, m2 = cell_indices(prep, nodes, slice(0, H), slice(0, W))
        w = missing_dot_weights(prep, nodes, m1, m2, pattern.dot_present(*decoded.dot_indices(m1, m2)))
        return Stage(None, start, w, (prep.rows, prep.cols), prep.xi, decoded)
    harmonics, weighting, min_snr = opts["harmonics"], opts["weighting"], opts["min_snr"]
    w_crop = missing_dot_weights(prep, nodes, crop_cells.m1, crop_cells.m2, crop_cells.score >= 0.5, window=window)
    try:
        crop = fit_crop(prep, start.kappa, start.theta, harmonics=harmonics, weighting=weighting, phi=start.phi,
                        crop_weights=w_crop, window=window)
        check_fit(crop.fit, min_snr)
        crop.fit.phi = start.phi + phase_change(crop.fit.phi, start.phi, "the crop fit")
        model = select_harmonics(crop, harmonics=harmonics)
        nodes = node_fit(crop.fit, decoded.polarity)
        m1, m2 = cell_indices(prep, nodes, slice(0, H), slice(0, W))
        w = missing_dot_weights(prep, nodes, m1, m2, pattern.dot_present(*decoded.dot_indices(m1, m2)))
        fine = fine_fit(CodedStages(prep, crop, model, crop.fit, decoded, w), weighting=weighting, min_snr=min_snr,
                        field="rigid")
    except (PatternNotFoundError, DecodingError) as err:
        log.debug("the measurement from the predicted lattice failed (%s)", err)
        return None
    m = absolute_measurement(fine, pattern, decoded)
    return Stage(m, fine, w, (prep.rows, prep.cols), prep.xi, decoded)


def measure_stage(img, pattern, mask, opts, roi, field: str = "rigid", known: Known | None = None) -> Stage:
    """The measurement of ``img`` (raw or resampled) with the lattice fit's ``field`` model,
    and what the tiles need of it (:class:`Stage`); ``opts`` as for :func:`lens_field`.
    ``known``: a rigid measurement of a coded target from a known lattice and decoding
    (:func:`measure_known`), the full one where that fails."""
    if known is not None and field == "rigid" and isinstance(pattern, MegarenaPattern):
        st = measure_known(img, pattern, mask, opts, roi, known)
        if st is not None:
            return st
    # rigid by default: the map T takes up the affine part, what is left of the resampled
    # image is rigid
    common = {"roi": roi, "mask": mask, "period_range_px": opts["period_range_px"], "harmonics": opts["harmonics"],
              "false_alarm": opts["false_alarm"], "min_snr": opts["min_snr"], "weighting": opts["weighting"],
              "field": field}
    if isinstance(pattern, MegarenaPattern):
        s = decode_stages(img, pattern, max_p_wrong=float(opts["max_p_wrong"]), guard_bits=opts["guard_bits"],
                          max_bit_errors=opts["max_bit_errors"], **common)
        fine = fine_fit(s, weighting=opts["weighting"], min_snr=opts["min_snr"], field=field)
        m = absolute_measurement(fine, pattern, s.decoded)
        return Stage(m, fine, s.weights, (s.prep.rows, s.prep.cols), s.prep.xi, s.decoded, crop=s.crop.fit)
    prep, crop, _, fit = periodic_stages(img, **common)
    return Stage(periodic_measurement(fit, pattern.period_um, pattern.polarity), fit, prep.weights, (prep.rows, prep.cols),
                 prep.xi, crop=crop.fit)


def _information(fit: LatticeFit):
    omega = component_frequencies(fit.orders, fit.kappa, fit.theta)
    info = np.asarray(fit.amps, float) ** 2 * np.sum(np.asarray(fit.orders, float) ** 2, axis=1)
    return omega, info


# The result ----------------------------------------------------------------------------------


@dataclass
class LensResult:
    """What :func:`lens_field` found.

    Attributes
    ----------
    measurement : Measurement
        The pose at the raw image centre (module docstring), with its uncertainty.
    field_map : FieldMap
        The map ``T`` the image was resampled with.
    params, cov_params : numpy.ndarray (10,), (10, 10)
        The last fit of the tiles (:func:`fit_field_map`), px and dimensionless.
    tiles : TilePhases
        The last tiles, measured on the raw image.
    tile_points : (numpy.ndarray, numpy.ndarray, numpy.ndarray)
        ``(x_d, wq, y, cov)``: the raw positions of quadrature points over each tile and
        their weights, the tiles' positions in the last rigid fit's coordinates and their
        covariance, px (the tiles are measured on the raw image: white noise).
    iterations : int
        Rigid measurements made.
    noise_gain : float
        The noise gain of the last resampling (:meth:`~phasepose._resample.Resampler.noise_gain`).
    """

    measurement: Measurement
    field_map: FieldMap
    params: np.ndarray
    cov_params: np.ndarray
    tiles: TilePhases | None
    tile_points: tuple | None
    iterations: int
    noise_gain: float

    @property
    def calibration(self) -> CameraCalibration:
        """The lens part as a :class:`~phasepose.CameraCalibration` (with its covariance)."""
        T = self.field_map
        return CameraCalibration(T.k1, T.k2, T.center, T.radius, covariance=self.cov_params[np.ix_(_LENS_INDEX, _LENS_INDEX)],
                                 frames=1, s1=T.prism[0], s2=T.prism[1])


def _prepare(image, pattern, calibration, opts):
    if opts["estimator"] != "phasepose":
        raise ValueError("the lens path measures with estimator='phasepose' only")
    arr = as_grey_image(image)
    if calibration is not None:
        if not isinstance(calibration, CameraCalibration):
            raise ValueError(f"calibration must be a phasepose.CameraCalibration (got {type(calibration).__name__}); "
                             "load one with phasepose.CameraCalibration.load(path)")
        calibration.check_shape(arr.shape)
    user_mask = None if opts["mask"] is None else np.asarray(opts["mask"], bool)
    if user_mask is not None and user_mask.shape != arr.shape:
        raise ValueError(f"mask must have the image's shape {arr.shape} (got {user_mask.shape})")
    sat = saturation_level(arr)
    sat_mask = None if sat is None else arr >= sat
    if sat_mask is not None and not sat_mask.any():
        sat_mask = None
    return arr, arr.astype(np.float32), user_mask, sat_mask


class _Recent:
    """The values of the last few keys (oldest dropped first): what depends only on a map
    and the frame's shape is the same for every frame through one calibration."""

    def __init__(self, size: int):
        self.size = size
        self.items: dict = {}

    def get(self, key, make):
        hit = self.items.get(key)
        if hit is None:
            hit = make()
            if len(self.items) >= self.size:
                self.items.pop(next(iter(self.items)))
            self.items[key] = hit
        return hit


# The resamplers of the last few calibrations' fields (a calibrated lens is the same for every
# frame); the lens path's own fields, each used once, are not kept, so that they never push
# a calibration's out.
_MAP_CACHE = _Recent(4)


def _cached_resampler(T: FieldMap, shape, keep: bool = False) -> Resampler:
    """The :class:`~phasepose._resample.Resampler` of ``T`` (its maps and what depends on them
    only), kept for the next frames where ``keep`` (a calibration's field)."""
    key = (T.k1, T.k2, T.center, T.radius, T.prism, T.S.tobytes(), tuple(shape))

    def make():
        return Resampler(*_source_maps(T, shape))

    return _MAP_CACHE.get(key, make) if keep else make()


def _measure_through(T: FieldMap, arr, arr32, user_mask, sat_mask, pattern, opts, field: str = "rigid",
                     known: Known | None = None, keep: bool = False):
    """Resample through ``T`` (not at all for the identity; its maps kept where ``keep``) and
    measure (from ``known``, where given: :func:`measure_stage`): (stage, noise gain)."""
    if T.identity:
        return measure_stage(arr, pattern, user_mask, opts, opts["roi"], field), 1.0
    rs = _cached_resampler(T, arr.shape, keep)
    img, roi, bad = rs.for_fit(arr32, opts["roi"], (user_mask, sat_mask))
    st = measure_stage(img, pattern, bad, opts, roi, field, known)
    omega, info = _information(st.fit)
    gain = rs.noise_gain(omega, info)
    # the tiles fit the raw image with this fit's components: give them the raw image's
    # amplitudes (the kernel flattens the harmonics by a few per cent)
    st.fit = dataclasses.replace(st.fit, amps=np.asarray(st.fit.amps, float) / rs.transfer(omega))
    return st, gain


def _predicted_through(T: FieldMap, arr32, user_mask, sat_mask, pattern, opts, known: Known) -> Stage | None:
    """The lattice ``known`` predicts in the image resampled through ``T``, with that image's
    missing-dot weights, where its cells show the dots the decoding predicts (no fit:
    :func:`measure_known`); None otherwise."""
    rs = _cached_resampler(T, arr32.shape)
    img, roi, bad = rs.for_fit(arr32, opts["roi"], (user_mask, sat_mask))
    return measure_known(img, pattern, bad, opts, roi, known, fit=False)


def _raw_weights(st: Stage, T: FieldMap, shape, Y, user_mask, sat_mask):
    """0/1 weights over the region of the raw image: the resampled image's (its missing
    dots, masked pixels) carried back through ``T`` (``Y``: ``T`` at every pixel), and the raw
    masks."""
    rows, cols = st.region
    if st.weights is None and user_mask is None and sat_mask is None:
        return None
    H, W = shape
    w = np.ones((H, W), np.float32)
    if st.weights is not None:
        full = np.zeros((H, W), np.float32)
        full[rows, cols] = st.weights
        if T.identity:
            w = full
        else:
            fx = (Y[..., 0] + (W - 1) / 2.0).astype(np.float32)
            fy = (Y[..., 1] + (H - 1) / 2.0).astype(np.float32)
            # valid where every resampled neighbour is (a missing dot moves by < 1 px)
            w = (cv2.remap(full, fx, fy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT) > 0.999).astype(
                np.float32)
    for m in (user_mask, sat_mask):
        if m is not None:
            w[m] = 0.0
    return w[rows, cols]


# 3 x 3 Gauss-Legendre over a tile: the field's mean over it, exact for its polynomial terms
# up to the 5th degree per axis.
_GL_NODES = 0.5 * np.array([-math.sqrt(0.6), 0.0, math.sqrt(0.6)])
_GL_WEIGHTS = np.outer(*2 * [np.array([5.0, 8.0, 5.0]) / 18.0]).ravel()


def _tile_quadrature(tiles: TilePhases) -> np.ndarray:
    """The 3 x 3 Gauss-Legendre points over each tile's pixels, (n, 9, 2) px."""
    x0, x1, y0, y1 = (tiles.bounds + np.array([-0.5, 0.5, -0.5, 0.5])).T
    qx = 0.5 * (x0 + x1)[:, None] + (x1 - x0)[:, None] * _GL_NODES[None, :]
    qy = 0.5 * (y0 + y1)[:, None] + (y1 - y0)[:, None] * _GL_NODES[None, :]
    return np.stack(np.broadcast_arrays(qx[:, None, :], qy[:, :, None]), axis=-1).reshape(len(x0), 9, 2)


def _tile_points(st: Stage, T, arr32, user_mask, sat_mask, raw_stage: bool = False):
    """The tiles of the raw image against the rigid fit through ``T``, and their fit points
    (``raw_stage``: ``st`` is a measurement of the raw image, its weights are the raw
    pixels')."""
    rows, cols = st.region
    Y = None if T.identity else T.grid(*_pixel_coords(arr32.shape))  # T at every pixel
    w = _raw_weights(st, FieldMap() if raw_stage else T, arr32.shape, Y, user_mask, sat_mask)
    img = arr32[rows, cols].astype(float)
    if w is not None:
        img = img * w
    tiles = tile_phases(img, w, st.xi, st.fit, None if T.identity else T,
                        mapped=None if Y is None else Y[rows, cols])
    if len(tiles.centers) < 6:
        raise PatternNotFoundError(f"only {len(tiles.centers)} tiles of the field could be measured: too few to "
                                   "estimate a lens (the field is too small or mostly masked)")
    q = _tile_quadrature(tiles)
    # A tile measures T(x_c) plus about the mean of the misfit F - T over it: as data for
    # the mean of F (the model of fit_field_map), shift it by the mean of T less T(x_c).
    y = tiles.positions
    if not T.identity:
        y = y + np.einsum("q,nqi->ni", _GL_WEIGHTS, T.forward(q)) - T.forward(tiles.centers)
    return tiles, (q, _GL_WEIGHTS, y, tiles.cov)


# The test of field="auto" for a lens: a 3 x 3 set of small tiles (about 8 periods a side,
# a few per cent of the pixels) at the corners, the edges' middles and the centre of the
# field, measured against the whole-field fit. An affine field leaves them on an affine
# map; a lens bends it (the cubic term of a radial distortion, whatever its centre). The
# lens is called for when the centred radial term fitted to them is significant (z-score)
# and moves the frame's corners by more than a floor: noise-free renders of rigid lattices
# show |k1| r_n of a few 1e-5 px from the tiles' own aliasing errors, and a lens that moves
# the corners by 0.005 px moves the centre point by ~0.0004 px at a centre 100 px off.
LENS_TEST_Z = 5.0
LENS_TEST_MIN_CORNER_PX = 0.005
# ... and the nine tiles must lie on a lens and affine map, within an absolute bound or a
# share of their misfit to the best affine map. Absolute: measured against the rigid or
# affine fit (a plane wave over each tile), a lens moving the corners by 2 px biases a
# corner tile of 8 periods by ~0.006 px through its curvature, so the bound is looser than
# that of the lens path's own, converged tiles (LENS_MAX_MISFIT_PX). Relative: a real
# target's own errors (dot placement, dust) leave small tiles a few 0.01 px off any smooth map
# (the shared real image's nine: 0.08 px from the lens map, 2.2 px from the affine one, a
# share of 0.04; with its missing dots, decoded: 0.4 of 2.9, 0.14); with 18 numbers for 12
# parameters the share is loose, the lens path's own tiles decide (LENS_MAX_MISFIT_SHARE).
# This only spares the lens path's cost where the field is plainly no lens.
LENS_TEST_MAX_MISFIT_PX = 0.03
LENS_TEST_MAX_MISFIT_SHARE = 0.25
_LENS_TEST_PERIODS = 8.0
# Tiles of the 3 x 3 that must be measured, and the least share of valid pixels in each (a
# coded target's missing dots mask up to about half of a small tile)
_LENS_TEST_MIN_TILES = 7
_LENS_TEST_MIN_VALID = 0.25


def lens_test(image, st: Stage, shape) -> tuple[float, float, float, float] | None:
    """The test statistic of ``field="auto"`` for a lens (comment above).

    Parameters
    ----------
    image : numpy.ndarray (H, W)
        The raw image (already validated).
    st : Stage
        Its measurement with the lattice fit's field model (rigid or affine).
    shape : (int, int)
        ``(H, W)`` of the frame, px.

    Returns
    -------
    (z, corner_px, misfit_px, affine_misfit_px) or None
        The z-score of the centred radial term, its displacement at the frame's corners
        (``|k1| r_n``, px), the rms misfit of the tiles to the whole lens and affine map
        (its centre and prism free) beyond their noise, px, and that to the best affine map
        alone, px; None where the field is too small for the 3 x 3 tiles.
    """
    tp = _test_tiles(image, st)
    return None if tp is None else _test_statistic(tp, half_diagonal(shape))


def _test_tiles(image, st: Stage) -> TilePhases | None:
    """The 3 x 3 test tiles of :func:`lens_test` (None where the field is too small for them)."""
    rows, cols = st.region
    H, W = rows.stop - rows.start, cols.stop - cols.start
    side = round(_LENS_TEST_PERIODS * 2 * math.pi / st.fit.kappa)
    if 3 * side > min(H, W):
        return None
    r0s = np.linspace(0, H - side, 3).round().astype(int)
    c0s = np.linspace(0, W - side, 3).round().astype(int)
    tiles = [(slice(r, r + side), slice(c, c + side)) for r in r0s for c in c0s]
    region = np.asarray(image)[rows, cols]
    tp = tile_phases(region, st.weights, st.xi, st.fit, tiles=tiles, min_valid=_LENS_TEST_MIN_VALID)
    if len(tp.centers) < _LENS_TEST_MIN_TILES:
        return None
    return tp


def _test_statistic(tp: TilePhases, radius: float, p=None):
    """:func:`lens_test`'s statistic of its tiles (``p``: their lens and affine map, if fitted)."""
    x = tp.centers
    d = tp.positions - x  # displacements from the fit's map, px
    r2 = (x**2).sum(axis=1) / radius**2
    # d = a + B x + k1 x r^2 (r in units of r_n), generalised least squares over the tiles
    n = len(x)
    A = np.zeros((2 * n, 7))
    A[0::2, 0], A[1::2, 1] = 1.0, 1.0
    A[0::2, 2], A[0::2, 3] = x[:, 0], x[:, 1]
    A[1::2, 4], A[1::2, 5] = x[:, 0], x[:, 1]
    A[0::2, 6], A[1::2, 6] = x[:, 0] * r2, x[:, 1] * r2
    Winv = np.zeros((2 * n, 2 * n))
    try:
        for i, c in enumerate(tp.cov):
            Winv[2 * i:2 * i + 2, 2 * i:2 * i + 2] = np.linalg.inv(c)
        cov = np.linalg.inv(A.T @ Winv @ A)
    except np.linalg.LinAlgError:  # (a tile without noise, as on a noise-free render: no test)
        return None
    k1 = float((cov @ (A.T @ Winv @ d.ravel()))[6])
    sigma = math.sqrt(max(float(cov[6, 6]), 0.0))
    z = abs(k1) / sigma if sigma > 0 else math.inf
    corner = abs(k1) * radius
    # A thin prism, r_n r^2 (s1, s2), fitted with them: an even field, which the radial term
    # does not take up. Its chi-squared of 2 degrees of freedom is reported as the z-score
    # of the same false-alarm rate, where it exceeds the radial one.
    Ap = np.concatenate([A, np.zeros((2 * n, 2))], axis=1)
    Ap[0::2, 7], Ap[1::2, 8] = radius * r2, radius * r2
    try:
        cov_p = np.linalg.inv(Ap.T @ Winv @ Ap)
        s = (cov_p @ (Ap.T @ Winv @ d.ravel()))[7:]
        chi2 = float(s @ np.linalg.solve(cov_p[7:, 7:], s))
    except np.linalg.LinAlgError:
        chi2 = math.nan
    if chi2 > 0:
        z_prism = float(norm.isf(0.5 * math.exp(-0.5 * chi2))) if chi2 < 1400 else math.sqrt(chi2)
        if z_prism > z:
            z, corner = z_prism, float(np.hypot(*s)) * radius
    # the same tiles fitted with the whole lens and affine map (centre free): a field that is
    # not a radial distortion leaves them far off it
    q = _tile_quadrature(tp)
    return (z, corner, *_misfits(q, _GL_WEIGHTS, tp.positions, tp.cov, radius, p))


def lens_start(image, st: Stage, shape) -> tuple[tuple[float, float, float, float] | None, np.ndarray | None]:
    """:func:`lens_test`'s statistic, and the parameters (:func:`fit_field_map`'s) of the lens
    and affine map fitted to its nine tiles, in the coordinates ``y`` of the lattice fit
    ``st`` (its phases ``K y + phi``, affine or rigid): the lens path's start (None where
    it cannot be fitted; :func:`start_map` for the map to resample with)."""
    tp = _test_tiles(image, st)
    if tp is None:
        return None, None
    radius = half_diagonal(shape)
    try:
        p, _ = fit_field_map(_tile_quadrature(tp), _GL_WEIGHTS, tp.positions, tp.cov, radius)
    except (np.linalg.LinAlgError, ValueError):
        p = None
    # (the statistic's lens and affine misfit is that of the same fit)
    stat = _test_statistic(tp, radius, p)
    if stat is None:
        return None, None
    return stat, None if p is None else np.array(p, float)


def start_map(p, fit: LatticeFit, radius: float) -> tuple[FieldMap, np.ndarray]:
    """The map to resample with of the lens and affine map ``p`` fitted in the coordinates of
    ``fit``, and its parameters: the pattern is linear in the phases ``K y + phi``, so it
    is the lens then the symmetric unimodular part of ``K M``."""
    q = np.array(p, float)
    _, _, S = _polar(fit.carrier_matrix() @ q[2:6].reshape(2, 2))
    q[:2] = 0.0
    q[2:6] = S.ravel()
    return map_of_params(q, radius), q


@dataclass(frozen=True)
class _LensAffineMap:
    """``y = b + M L(x_d)`` of parameters ``p`` (:func:`fit_field_map`'s), px -> px."""

    p: np.ndarray
    radius: float
    identity = False

    def forward(self, x_d) -> np.ndarray:
        p = self.p
        return p[:2] + radial_undistort(x_d, p[8], p[9], p[6:8], self.radius, p[10:12]) @ p[2:6].reshape(2, 2).T

    def jacobian(self, x_d) -> np.ndarray:
        p = self.p
        return p[2:6].reshape(2, 2) @ radial_jacobian(x_d, p[8], p[9], p[6:8], self.radius, p[10:12])

    def grid(self, xs, ys) -> np.ndarray:
        """:meth:`forward` at every pixel of the grid ``xs x ys`` (H, W, 2)."""
        p = self.p
        return _lens_affine_grid(p[8], p[9], p[6:8], self.radius, p[10:12], p[2:6].reshape(2, 2), p[:2], xs, ys)


def _misfits(q, wq, y, cov, radius, p=None) -> tuple[float, float]:
    """Excess rms misfits (px) of tile points to the lens and affine map (``p``, or fitted)
    and to the best affine map alone (inf where a fit fails)."""
    out = []
    for lens in (True, False):
        try:
            if not lens or p is None:
                p_fit, _ = fit_field_map(q, wq, y, cov, radius, lens=lens)
            else:
                p_fit = p
            out.append(_excess_rms(_model(p_fit, q, wq, radius) - y, cov))
        except (np.linalg.LinAlgError, ValueError):
            out.append(math.inf)
    return out[0], out[1]


def lens_fits(misfit: float, affine_misfit: float, bound_px: float, share: float) -> bool:
    """Whether tiles that lie ``misfit`` px off a lens and affine map, ``affine_misfit`` px off
    the best affine map, are described by the lens: within ``bound_px``, or within ``share``
    of the affine misfit (the lens takes up all but ``share**2`` of the variance of the
    field's departure from an affine map)."""
    return math.isfinite(misfit) and (misfit <= bound_px or misfit <= share * affine_misfit)


def lens_called_for(image, st: Stage) -> bool:
    """Whether ``field="auto"`` measures ``image`` through a lens: only where the lattice fit
    chose the affine model (a lens strains the field too: its radial term projects onto the
    affine strains over most fields) or where its rigid fit does not hold over the field
    (its central crop measures another lattice: :mod:`phasepose._rigidity`, which sees the
    fields without an affine strain, such as a lens centred on a square frame or a thin
    prism), so that rigid images, all but the two tests' false alarms, pay nothing for the
    tiles; and :func:`lens_test` finds one."""
    return _lens_call(image, st)[0]


def rigid_fit_disputed(st: Stage) -> bool:
    """Whether ``st``'s rigid whole-field fit is contradicted by its central crop's
    (:func:`phasepose._rigidity.crop_disagreement` above :data:`RIGIDITY_MAX_CHI2`)."""
    if st.crop is None or st.crop is st.fit:
        return False
    return crop_disagreement(st.crop, st.fit) > RIGIDITY_MAX_CHI2


def _lens_call(image, st: Stage) -> tuple[bool, np.ndarray | None, bool]:
    """:func:`lens_called_for`, the map fitted to the test's tiles (:func:`lens_start`), and
    whether the lens path's first tiles may be measured against ``st`` through it."""
    fld = st.measurement.field
    affine = fld is not None and fld.model == "affine"
    if not affine and not (fld is not None and fld.model == "rigid" and rigid_fit_disputed(st)):
        return False, None, False
    arr = np.asarray(image)
    t, start = lens_start(arr, st, arr.shape[:2])
    called = (t is not None and t[0] > LENS_TEST_Z and t[1] > LENS_TEST_MIN_CORNER_PX
              and lens_fits(t[2], t[3], LENS_TEST_MAX_MISFIT_PX, LENS_TEST_MAX_MISFIT_SHARE))
    return called, start, t is not None and t[3] <= START_PASS_MAX_AFFINE_PX


# The lens path's first tiles are measured against the raw image's own (affine) lattice fit
# seen through the test tiles' map, without a rigid measurement, where the nine test tiles
# lie within this distance (rms, px) of an affine map: that fit's missing-dot masks lie
# along its affine lattice, off the dots by the field's departure from an affine map. The
# renders of examples/benchmark_lens.py (lenses moving the corners by 2 px) lie 0.26-0.30
# px off, and their lens so measured is within 0.002 px of the converged one; the shared
# real image 2.9 px, where the tiles measured so lie 0.15 px off the lens map against
# 0.05 px through a resampled image.
START_PASS_MAX_AFFINE_PX = 0.5


def measure_fitted(image, pattern, options: dict) -> Measurement:
    """:func:`phasepose.measure` without a calibration: the lattice fit with ``field``'s model,
    and for ``field="auto"`` the lens path where :func:`lens_called_for` says so.

    Parameters
    ----------
    image, pattern
        As for :func:`phasepose.measure`.
    options : dict
        Every option of :func:`phasepose.measure`, checked (``field`` not ``"lens"``).

    Returns
    -------
    Measurement
    """
    st = measure_stage(image, pattern, options["mask"], options, options["roi"], field=options["field"])
    if options["field"] != "auto":
        return st.measurement
    called, start, start_pass = _lens_call(image, st)
    if not called:
        return st.measurement
    try:
        try:
            res = lens_field(image, pattern, None, options=options, start=None if start is None else (start, st),
                             start_pass=start_pass)
        except ValueError:  # MeasurementError is one
            if start is None:
                raise
            # a start from nine small tiles that folds the image over or loses the lattice:
            # the lens path from the identity, as without one
            res = lens_field(image, pattern, None, options=options)
    except ValueError as err:
        # a field the radial model does not describe (its estimate folds the image over, or
        # leaves too few tiles): the affine measurement stands, as without the test
        log.warning("the field is not affine, but no lens describes it (%s): the affine model is the result", err)
        return st.measurement
    misfit, affine_misfit = lens_misfits(res)
    if not lens_fits(misfit, affine_misfit, LENS_MAX_MISFIT_PX, LENS_MAX_MISFIT_SHARE):
        log.warning("the field is not affine, but a lens leaves the tiles %.3f px rms off (%.3f px off an affine "
                    "map): the affine model is the result", misfit, affine_misfit)
        return st.measurement
    log.info("measured through a lens estimated from this image (k1 %.4g, centre (%.0f, %.0f) px): with "
             "phasepose.calibrate made once (phasepose calibrate on the command line), calibration= measures "
             "such frames several times faster", res.measurement.field.lens.k1, *res.measurement.field.lens.center_px)
    return res.measurement


# Largest rms misfit of the lens path's tiles to the lens and affine map for field="auto"
# to report the lens, absolute or as a share of their misfit to the best affine map:
# beyond both the field is not a lens (a pixel size that varies over the field, a warped
# target) and the map extrapolated to the image centre is not to be trusted. The lens's
# own tiles on the renders of examples/benchmark_lens.py fit it to a few 1e-4 px; a real
# target's own errors (dot placement, dust; not the estimator nor JPEG: docs/lens.md) leave
# tiles of 12 periods a few 0.01 px off any smooth map (the shared real image's: 0.05 px, against 1.5-1.65 px off the best affine
# map, a share of 0.03-0.04). A share of 0.1 asks the lens to take up 99 % of the variance
# of the field's departure from an affine map; a field of the two quadratic terms no lens
# makes (x^2 - y^2, -2 x y), moving the corners by 2 px, leaves a share of 0.5.
LENS_MAX_MISFIT_PX = 0.01
LENS_MAX_MISFIT_SHARE = 0.1


def lens_misfit(res: LensResult) -> float:
    """RMS distance of the tiles from the lens and affine map fitted to them, px, less the
    part their own noise explains (their covariance's trace)."""
    return lens_misfits(res)[0]


def lens_misfits(res: LensResult) -> tuple[float, float]:
    """:func:`lens_misfit`, and the same for the best affine map fitted to the tiles, px."""
    q, wq, y, cov = res.tile_points
    return _misfits(q, wq, y, cov, res.field_map.radius, res.params)


def _excess_rms(r: np.ndarray, cov: np.ndarray) -> float:
    """RMS of the tiles' misfits ``r`` (n, 2) beyond what their covariances (n, 2, 2) explain, px."""
    excess = float(np.mean((r**2).sum(axis=1))) - float(np.mean(np.trace(cov, axis1=1, axis2=2)))
    return math.sqrt(max(excess, 0.0))


@limited_blas
def lens_field(image, pattern, calibration: CameraCalibration | None = None, *, options: dict,
               affine: bool = False, max_iter: int = _MAX_ITER, tol_px: float = _TOL_PX,
               stage_field: str = "rigid", start: tuple | None = None, start_pass: bool = False) -> LensResult:
    """Measure an image through its lens (module docstring).

    Parameters
    ----------
    image, pattern
        As for :func:`phasepose.measure`.
    calibration : CameraCalibration, optional
        The lens, known: the image is resampled through it and measured (no tiles, unless
        ``affine``).
    affine : bool
        With ``calibration``: estimate the affine part from the tiles too (the lens fixed).
    options : dict
        Every option of :func:`phasepose.measure`, checked (``guard_bits`` as an int or None).
    stage_field : {"rigid", "auto", "affine"}
        With ``calibration`` and not ``affine``: the field model of the lattice fit of the
        resampled image (the tiles' path always fits it rigidly: their map takes up the
        affine part).
    max_iter : int
        Most rigid measurements.
    tol_px : float
        The iteration stops when the correction's non-rigid part is below this over the
        tiles, px, or is predicted to be at the next step (the last correction times its
        ratio to the one before: the iteration converges linearly): the image is then
        measured once more, through the corrected map, without tiles.
    start : (numpy.ndarray (12,), Stage), optional
        Without ``calibration``: a lens and affine map (:func:`fit_field_map`'s parameters)
        in the coordinates of the lattice fit of a measurement of the raw image (the
        :class:`Stage`), e.g. :func:`lens_start`'s: the first map ``T`` (default the
        identity). On a coded target the first tiles are measured against the lattice
        that stage predicts in the image resampled through it, where that image's cells
        confirm the decoding (no rigid measurement: :func:`measure_known`); later rigid
        measurements start from the last lattice and decoding.
    start_pass : bool
        With ``start``: measure the first pass of tiles against that fit seen through that
        map, without a rigid measurement (where the fit's missing-dot masks lie on the
        dots: :data:`START_PASS_MAX_AFFINE_PX`).

    Returns
    -------
    LensResult

    Raises
    ------
    ValueError, PatternNotFoundError, DecodingError
        As for :func:`phasepose.measure`; ``estimator="vernier"``; a calibration for frames
        of another shape; too few tiles to estimate a lens.
    """
    opts = dict(options)
    arr, arr32, user_mask, sat_mask = _prepare(image, pattern, calibration, opts)
    H, W = arr.shape
    if calibration is None:
        radius, p, cov_lens, fit_lens = half_diagonal((H, W)), None, None, True
        T = FieldMap(radius=radius)
    else:
        T = FieldMap.of_calibration(calibration)
        radius, fit_lens = T.radius, False
        cov_lens = np.zeros((_N_PARAMS, _N_PARAMS))
        if calibration.covariance is not None:
            cov_lens[np.ix_(_LENS_INDEX, _LENS_INDEX)] = calibration.covariance
        p = np.array([0, 0, 1, 0, 0, 1, *T.center, T.k1, T.k2, *T.prism], float)
        if not affine:
            # the resampled image measured with the lattice fit's own field model: a tilted
            # target is affine once the lens is taken out
            st, gain = _measure_through(T, arr, arr32, user_mask, sat_mask, pattern, opts, stage_field, keep=True)
            m = _raw_centre_measurement(st, T, gain, p, cov_lens, pattern, (H, W), keep=True)
            return LensResult(m, T, p, cov_lens, None, None, 1, gain)
    previous = math.inf
    n_measured = 0
    known = None  # what the next rigid measurement starts from (none: the full one)
    p_T = np.array([0, 0, *T.S.ravel(), *T.center, T.k1, T.k2, *T.prism], float)  # T's parameters
    if start is not None and calibration is None and not start_pass:
        T, p = start_map(start[0], start[1].fit, radius)
        known = known_of(start[1], start[0], T)
        p_T = p.copy()
    elif start is not None and calibration is None:
        T, p, cov_p, tiles, pts, previous, frame = _start_pass(start, arr32, user_mask, sat_mask, radius)
        p_T = np.array([0, 0, *T.S.ravel(), *T.center, T.k1, T.k2, *T.prism], float)
        T = map_of_params(p, radius)
        known = known_of(start[1], p, T, frame)
        if previous * _MAX_RATE < tol_px or _negligible(_MAX_RATE, p, p_T, cov_p, radius, (H, W)):
            st, gain = _measure_through(T, arr, arr32, user_mask, sat_mask, pattern, opts, known=known)
            m = _raw_centre_measurement(st, T, gain, p, cov_p, pattern, (H, W))
            return LensResult(m, T, p, cov_p, tiles, pts, 1, gain)
        p_T = p.copy()
    for it in range(1, max_iter + 1):
        # From the start's map, the tiles are measured against the lattice predicted in the
        # image resampled through it, where its cells confirm the decoding: that lattice
        # differs from the image's rigid fit by a similarity, which the field's affine part
        # takes up.
        st = None
        if it == 1 and start is not None and known is not None:
            st = _predicted_through(T, arr32, user_mask, sat_mask, pattern, opts, known)
        if st is None:
            # (a calibration's own field first: its maps are kept for the next frames)
            st, gain = _measure_through(T, arr, arr32, user_mask, sat_mask, pattern, opts, known=known,
                                        keep=calibration is not None and it == 1)
            n_measured += 1
        tiles, pts = _tile_points(st, T, arr32, user_mask, sat_mask)
        p0 = None if p is None else np.array([0, 0, 1, 0, 0, 1, *p[6:]], float)
        p, cov_p = fit_field_map(*pts, radius, p0=p0, lens=fit_lens)
        if cov_lens is not None:
            cov_p = cov_p + cov_lens
        T_new = map_of_params(p, radius)
        nonrigid, _ = nonrigid_part(T_new, T, tiles.centers)
        change = float(np.max(np.hypot(*nonrigid.T)))
        log.debug("lens iteration %d: correction %.3g px", it, change)
        if change < tol_px:
            if st.measurement is None:  # the lattice was predicted: measure through T
                st, gain = _measure_through(T, arr, arr32, user_mask, sat_mask, pattern, opts,
                                            known=Known(st.fit, st.decoded, np.eye(2), np.zeros(2)))
                n_measured += 1
            break
        T = T_new
        known = known_of(st, p, T)
        rate = change / previous if math.isfinite(previous) else _MAX_RATE
        if (change * rate < tol_px or _negligible(rate, p, p_T, cov_p, radius, (H, W))) and it < max_iter:
            # the next correction would be negligible: the last measurement, through T_new
            st, gain = _measure_through(T, arr, arr32, user_mask, sat_mask, pattern, opts, known=known)
            n_measured += 1
            break
        previous, p_T = change, p.copy()
    m = _raw_centre_measurement(st, T, gain, p, cov_p, pattern, (H, W))
    return LensResult(m, T, p, cov_p, tiles, pts, n_measured, gain)


def _start_pass(start, arr32, user_mask, sat_mask, radius: float):
    """The first pass of tiles, against the raw image's own lattice fit seen through the
    start's lens and affine map (no rigid measurement): ``(T_start, p, cov_p, tiles,
    tile points, correction px, (A^-1, b))``, ``p`` and the tile points in the coordinates of
    the map to resample with (``y' = A (y - b)``, ``A = (s Q)^-1 K`` of the polar
    decomposition ``K M = s Q S``: a linear change of the data, refitted)."""
    p_start, st0 = start
    T0, _ = start_map(p_start, st0.fit, radius)
    tiles, (q, wq, y, cov) = _tile_points(st0, _LensAffineMap(np.asarray(p_start, float), radius), arr32,
                                          user_mask, sat_mask, raw_stage=True)
    p, _ = fit_field_map(q, wq, y, cov, radius, p0=np.array([0, 0, 1, 0, 0, 1, *p_start[6:]], float))
    K = st0.fit.carrier_matrix()
    s, Q, _ = _polar(K @ p[2:6].reshape(2, 2))
    A = np.linalg.inv(s * Q) @ K
    b = p[:2].copy()
    pts = (q, wq, (y - b) @ A.T, np.einsum("ij,njk,lk->nil", A, cov, A))
    _, p0 = start_map(p, st0.fit, radius)
    p, cov_p = fit_field_map(*pts, radius, p0=p0)
    nonrigid, _ = nonrigid_part(map_of_params(p, radius), T0, tiles.centers)
    change = float(np.max(np.hypot(*nonrigid.T)))
    log.debug("lens start: correction %.3g px", change)
    return T0, p, cov_p, tiles, pts, change, (np.linalg.inv(A), b)


# The next correction is negligible where it would move the reported pose (centre,
# rotation, scale) by less than this share of the field's own contribution to its standard
# uncertainty: a real target's own errors leave its lens with a sigma of ~0.01-0.05 px at
# the corners, and converging the map a hundred times further changes nothing measured.
_NEGLIGIBLE_SIGMA = 0.1


def _negligible(rate: float, p, p_T, cov_p, radius: float, shape) -> bool:
    """Whether the correction after the one from ``p_T`` to ``p`` (``rate`` times it) moves
    the pose at the raw centre by less than :data:`_NEGLIGIBLE_SIGMA` of the field's sigma."""
    E = _field_error_jacobian(p, radius, shape)
    sigma = np.sqrt(np.maximum(np.diag(E @ cov_p @ E.T), 0.0))
    step = np.abs(E @ (np.asarray(p, float) - np.asarray(p_T, float))) * rate
    return bool(np.all(step < _NEGLIGIBLE_SIGMA * sigma))


def _raw_centre_measurement(st: Stage, T: FieldMap, gain: float, p, cov_p, pattern, shape,
                            keep: bool = False) -> Measurement:
    """The pose at the raw image centre from the rigid measurement of the resampled image
    (the field's error Jacobian kept for the next frames where ``keep``: a calibration's)."""
    m = st.measurement
    s, th = m.pixel_size_um, m.theta_rad
    c, sn = math.cos(th), math.sin(th)
    Jr = s * np.array([[c, sn], [-sn, c]])  # dp/dx_r, um/px
    if m.field is not None and m.field.model == "affine":  # the resampled image's own affine map
        Jr = np.array(m.field.jacobian_um_per_px, float)
    origin = np.zeros((1, 2))
    T0 = T.forward(origin)[0]
    J = Jr @ T.jacobian(origin)[0]
    centre = np.asarray(m.center_um, float) + Jr @ T0
    theta = math.atan2(J[0, 1] - J[1, 0], J[0, 0] + J[1, 1])
    pixel = math.sqrt(float(np.linalg.det(J)))
    if not isinstance(pattern, MegarenaPattern):  # the dot nearest the centre, as the periodic path reports
        P = pattern.period_um
        centre = centre - P * np.round(centre / P)
    # the rigid fit's uncertainty, with the resampling's noise gain
    var_c = gain * np.array([m.sigma_center_u_um, m.sigma_center_v_um]) ** 2
    var_th = gain * m.sigma_theta_rad**2
    var_s = gain * m.sigma_pixel_size_um**2
    # the field's: its non-rigid part at the centre (the rigid fit takes up the rest)
    E = _field_error_jacobian(p, T.radius, shape, keep)  # (4, 10): centre px (2), rotation, log scale
    cov_e = E @ cov_p @ E.T
    cov_centre = np.diag(var_c) + Jr @ cov_e[:2, :2] @ Jr.T
    var_th += cov_e[2, 2]
    var_s += s * s * cov_e[3, 3]
    c_th, s_th = math.cos(theta), math.sin(theta)
    R = np.array([[c_th, -s_th], [s_th, c_th]])
    dR = np.array([[-s_th, -c_th], [c_th, -s_th]])
    t = -R @ centre
    cov_t = R @ cov_centre @ R.T + var_th * np.outer(dR @ centre, dR @ centre)
    return dataclasses.replace(
        m, x_um=float(t[0]), y_um=float(t[1]), theta_rad=float(theta), pixel_size_um=pixel,
        field=lens_field_model(J, T, cov_p),
        sigma_x_um=float(math.sqrt(cov_t[0, 0])), sigma_y_um=float(math.sqrt(cov_t[1, 1])),
        sigma_theta_rad=float(math.sqrt(var_th)), sigma_pixel_size_um=float(math.sqrt(var_s)),
        sigma_center_u_um=float(math.sqrt(cov_centre[0, 0])), sigma_center_v_um=float(math.sqrt(cov_centre[1, 1])),
        period_px=pattern.period_um / pixel)


def lens_field_model(J: np.ndarray, T: FieldMap, cov_p: np.ndarray) -> FieldModel:
    """The :class:`~phasepose.FieldModel` of a measurement through a lens: the local map ``J``
    at the raw centre (um/px), its stretch, and the lens (k1, k2, centre) with its covariance."""
    lp = local_pose(J)
    lens = CameraCalibration(T.k1, T.k2, T.center, T.radius, covariance=cov_p[np.ix_(_LENS_INDEX, _LENS_INDEX)],
                             frames=1, s1=T.prism[0], s2=T.prism[1])
    nan2 = ((math.nan, math.nan), (math.nan, math.nan))
    return FieldModel(model="lens", jacobian_um_per_px=tuple(map(tuple, np.asarray(J, float).tolist())),
                      sigma_jacobian_um_per_px=nan2, anisotropy=lp.anisotropy, shear=lp.shear,
                      tilt_rad=lp.tilt, tilt_direction_rad=lp.tilt_direction, lens=lens)


# The error Jacobians of the last few calibrations' fields (the same for every frame), and
# of the last fields of the lens path (the last one's is needed twice: the stopping rule,
# then the pose).
_ERROR_JACOBIANS = _Recent(8)
_LAST_ERROR_JACOBIANS = _Recent(2)


def _field_error_jacobian(p, radius, shape, keep: bool = False) -> np.ndarray:
    """:func:`_error_jacobian` of the field ``p``, made once per field and frame shape
    (read-only), kept among the calibrations' where ``keep``."""
    p = np.asarray(p, float)

    def make():
        E = _error_jacobian(p, radius, shape)
        E.flags.writeable = False
        return E

    return (_ERROR_JACOBIANS if keep else _LAST_ERROR_JACOBIANS).get((p.tobytes(), float(radius), tuple(shape)), make)


def _error_jacobian(p, radius, shape) -> np.ndarray:
    """How an error of the field's parameters moves the reported pose (4 x 12).

    A change ``dT`` of the map moves the reported centre by its value at the raw centre
    less the similarity that the rigid fit of the resampled image takes up (fitted over
    the field), and turns and scales the reported Jacobian by the non-rigid part of its
    derivative there. Rows: centre x, y (px), rotation (rad), log scale.
    """
    H, W = shape
    gx = np.linspace(-(W - 1) / 2, (W - 1) / 2, 9)
    gy = np.linspace(-(H - 1) / 2, (H - 1) / 2, 9)
    pts = np.stack(np.meshgrid(gx, gy), -1).reshape(-1, 2)
    pts0 = np.vstack([np.zeros((1, 2)), pts])
    T0 = map_of_params(p, radius)
    E = np.zeros((4, _N_PARAMS))
    h = 1e-3
    steps = np.array([h, h, h * 1e-3, h * 1e-3, h * 1e-3, h * 1e-3, 1e-2, 1e-2, 1e-6, 1e-6, 1e-6, 1e-6])
    for k in range(_N_PARAMS):
        cols = []
        for sgn in (1, -1):
            q = np.array(p, float)
            q[k] += sgn * steps[k]
            Tk = map_of_params(q, radius)
            d = Tk.forward(pts0) - T0.forward(pts0)
            _res, sim = nonrigid_part(Tk, T0, pts)
            # the value at the centre less the similarity's there (its translation)
            centre = d[0] - sim[:2]
            Jd = Tk.jacobian(np.zeros((1, 2)))[0] - T0.jacobian(np.zeros((1, 2)))[0]
            Jd = Jd - np.array([[sim[2], -sim[3]], [sim[3], sim[2]]])
            cols.append(np.array([centre[0], centre[1], 0.5 * (Jd[1, 0] - Jd[0, 1]), 0.5 * (Jd[0, 0] + Jd[1, 1])]))
        E[:, k] = (cols[0] - cols[1]) / (2 * steps[k])
    return E


@limited_blas
def pooled_lens_fit(points, radius: float, iterations: int = 30):
    """One lens (k1, k2, centre, thin prism) over several frames, each with its own affine part.

    Parameters
    ----------
    points : list of (x_d, wq, y, cov)
        Each frame's tile points (:class:`LensResult` ``tile_points``), px.
    radius : float
        Normalising radius, px.

    Returns
    -------
    lens : numpy.ndarray (6,)
        ``(k1, k2, cx, cy, s1, s2)``.
    cov : numpy.ndarray (6, 6)
        Its covariance (scaled by the reduced chi-square when above 1).
    """
    F = len(points)
    nl = len(_LENS_INDEX)
    n = nl + 6 * F
    p = np.zeros(n)
    for f in range(F):
        p[nl + 6 * f: nl + 6 + 6 * f] = [0, 0, 1, 0, 0, 1]
    whit = [_whitened(pt[3]) for pt in points]
    prior_w = 1.0 / (_CENTER_PRIOR * radius)
    lens_at = np.array(_LENS_INDEX)  # where each lens parameter sits in one frame's p

    def system(p):
        rows, rs = [], []
        for f, (x_d, wq, y, _) in enumerate(points):
            q = np.zeros(_N_PARAMS)
            q[:6] = p[nl + 6 * f: nl + 6 + 6 * f]
            q[lens_at] = p[:nl]
            r = np.einsum("nij,nj->ni", whit[f], y - _model(q, x_d, wq, radius)).ravel()
            Jq = np.einsum("nij,njk->nik", whit[f], _model_jacobian(q, x_d, wq, radius)).reshape(-1, _N_PARAMS)
            A = np.zeros((len(r), n))
            A[:, nl + 6 * f: nl + 6 + 6 * f] = Jq[:, :6]
            A[:, :nl] = Jq[:, lens_at]
            rows.append(A)
            rs.append(r)
        prior = np.zeros((2, n))
        prior[0, 2] = prior[1, 3] = prior_w
        rows.append(prior)
        rs.append(-prior_w * p[2:4])
        return np.vstack(rows), np.concatenate(rs)

    for _ in range(iterations):
        A, r = system(p)
        step, *_ = np.linalg.lstsq(A, r, rcond=None)
        p += step
        if np.max(np.abs(step[2:4])) < 1e-9 and np.max(np.abs(step[[0, 1, 4, 5]])) < 1e-12:
            break
    A, r = system(p)
    dof = max(len(r) - 2 - n, 1)
    chi2 = float(r[:-2] @ r[:-2]) / dof
    cov = np.linalg.inv(A.T @ A) * max(chi2, 1.0)
    return p[:nl], cov[:nl, :nl]
