"""Rendering of coded (Megarena) and finite dot lattices.

The dot layout of both is a difference of separable products of line sequences: Megarena
dot ``(i, j)`` is present iff ``S_i S_j - m_i m_j = 1`` with ``m_i = [i mod 3 == 0]``
(docs/megarena.md; the lines ``i = 0 mod 3`` always have ``S_i = 1``), a finite lattice has
``E^row_i E^col_j`` (extent indicators). So the unblurred intensity is exactly

    ``F(u, v) = A_c(u) A_r(v) - C_c(u) C_r(v) = Re[Z_c(u) Z_r(v)]``,  ``Z = A + i C``,

with the 1-D line sums ``A(w) = sum_j S_j p(w - jP)``, ``C(w) = sum_j m_j p(w - jP)`` and
``p`` the 1-D dot profile (box or raised cosine). Only lines near the view enter, so the
cost does not depend on where on the target the camera looks.

Three evaluations of the pixel values (``F`` through optics and pixel aperture):

* :func:`spectral_intensity` (Gaussian PSF, the default path): the 2-D transfer
  ``T(kappa, lambda)`` (OTF x aperture, pattern-frame frequencies) is expanded into a few
  separable terms ``sum_r phi_r(kappa) psi_r(lambda)`` (SVD + Nystrom, rank 4-5 for a
  sup-norm residual below 1e-10); each filtered line sum ``Z * f_r`` is tabulated exactly
  by an inverse FFT of its analytic spectrum;
* :func:`airy_intensity` (Airy PSF, whose circular cut-off is not low-rank): the view plus
  a margin by :func:`spectral_intensity` with a narrow Gaussian, refiltered by FFT;
* :func:`quadrature_intensity`: ``s x s`` Gauss-Legendre nodes over the aperture of the
  closed-form blurred field (raised cosine without PSF, and an independent check).

Tables are read by 4-point Lagrange interpolation (error at most ``0.0234 h^4`` times the
largest 4th derivative, ``h`` chosen for ``INTERP_TOL``). The table step is a whole
fraction of the pixel-to-pixel increment of the coordinate, so along one image row (or
column) the interpolation weights are constant and the taps are strided slices.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from scipy import special

from phasepose import MegarenaPattern

from ._optics import airy_cutoff_rad_per_px, airy_otf, otf_radius, transfer

__all__ = [
    "lines_intensity",
    "spectral_intensity",
    "airy_intensity",
    "quadrature_intensity",
    "separable_transfer",
    "profile_ft",
    "line_kernel",
    "quadrature_order",
    "line_table",
    "lagrange4",
    "interp_step",
    "line_spectrum",
    "axis_lines",
    "QUAD_TOL",
    "INTERP_TOL",
]

log = logging.getLogger(__name__)

#: Per-plane-wave, per-axis bound of the Gauss-Legendre aperture rule (full scale 1).
QUAD_TOL = 1e-9
#: Bound of the 4-point interpolation error of the line sums (full scale 1).
INTERP_TOL = 1e-9
#: Kernel reach in PSF sigmas beyond the dot edge (Gaussian tail < 1e-16 there).
REACH_SIGMAS = 8.5
#: Largest aperture rule order used.
S_MAX = 12
_MAX_HE3 = 0.5525  # max |He_3(x) phi(x)|, bounds the 3rd derivative of a Gaussian pdf


def _phi(z):
    """Standard normal CDF, real or complex argument."""
    return 0.5 * (1.0 + special.erf(z / math.sqrt(2.0)))


def line_kernel(profile: str, w, dot_px: float, period_px: float, sigma_px: float) -> np.ndarray:
    """1-D blurred dot profile ``g(w)`` (pixels), peak 1 for a wide unblurred dot.

    ``"square"``: box of width ``dot_px`` convolved with a Gaussian of ``sigma_px``.
    ``"cosine"``: the raised cosine ``(1 + cos(2 pi w / P)) / 2`` on one period
    ``|w| <= P/2``, convolved with the Gaussian (closed form with the complex error
    function: ``int e^{iqz} G(z) dz = e^{-s^2 q^2 / 2} [Phi((b - i s^2 q)/s) - Phi(...)]``).
    """
    w = np.asarray(w, dtype=float)
    if profile == "square":
        half = dot_px / 2.0
        if sigma_px == 0:
            return (np.abs(w) < half).astype(float) + 0.5 * (np.abs(w) == half)
        r = 1.0 / (math.sqrt(2.0) * sigma_px)
        return 0.5 * (special.erf((w + half) * r) - special.erf((w - half) * r))
    half = period_px / 2.0
    q = 2.0 * math.pi / period_px
    if sigma_px == 0:
        return np.where(np.abs(w) <= half, 0.5 * (1.0 + np.cos(q * w)), 0.0)
    s = sigma_px
    box = _phi((w + half) / s) - _phi((w - half) / s)
    shift = 1j * s * s * q
    cos_part = np.exp(1j * q * w - 0.5 * (s * q) ** 2) * (_phi((half - w - shift) / s) - _phi((-half - w - shift) / s))
    return 0.5 * (box + cos_part.real)


def _gl_error(s: int, side: float, sigma: float) -> float:
    """Max over k of the s-point GL error on the mean of exp(ikx) over a side, OTF-damped."""
    k_max = math.sqrt(2.0 * math.log(1e17)) / sigma if sigma > 0 else 200.0
    k = np.linspace(0.0, k_max, 4001)
    x, wt = np.polynomial.legendre.leggauss(s)
    x = x * side / 2.0
    wt = wt / 2.0
    exact = np.sinc(k * side / (2.0 * np.pi))
    approx = np.cos(np.outer(k, x)) @ wt
    damp = np.exp(-0.5 * sigma * sigma * k * k) if sigma > 0 else 1.0
    return float(np.max(np.abs(exact - approx) * damp))


def quadrature_order(sigma_px: float, side_px: float = 1.0, tol: float = QUAD_TOL) -> int:
    """Smallest Gauss-Legendre order ``s`` whose OTF-damped plane-wave error is ``<= tol``."""
    for s in range(1, S_MAX + 1):
        if _gl_error(s, side_px, sigma_px) <= tol:
            return s
    return S_MAX


def axis_lines(pattern, axis: str):
    """Line weights ``(A, C)`` per line index along ``axis`` ("col" or "row"), and count."""
    if isinstance(pattern, MegarenaPattern):
        seq = pattern.line_sequence.astype(float)
        m3 = (np.arange(seq.size) % 3 == 0).astype(float)
        return seq, m3, seq.size
    n = pattern.n_cols if axis == "col" else pattern.n_rows
    return None, None, n  # all-ones within the extent (None: unbounded), no C part


def line_table(pattern, axis, sign, w0, h, n_tab, sigma_px, period_px, dot_px):
    """Complex table ``Z(w0 + k h) = A + i C`` of the axis function ``w -> Z(sign * w)``."""
    reach = (dot_px if pattern.profile == "square" else period_px) / 2.0 + REACH_SIGMAS * sigma_px
    wk = w0 + h * np.arange(n_tab)
    x = sign * wk  # argument of the unmirrored line sum
    j_lo = int(math.floor((x.min() - reach) / period_px))
    j_hi = int(math.ceil((x.max() + reach) / period_px))
    a_w, c_w, n_lines = axis_lines(pattern, axis)
    lo = j_lo if n_lines is None else max(j_lo, 0)
    hi = j_hi if n_lines is None else min(j_hi, n_lines - 1)
    z = np.zeros(n_tab, dtype=complex)
    if hi < lo:
        return z
    d = int(math.ceil(reach / period_px)) + 1
    jn = np.rint(x / period_px).astype(np.int64)
    for delta in range(-d, d + 1):
        j = jn + delta
        ok = (j >= lo) & (j <= hi)
        if not ok.any():
            continue
        g = line_kernel(pattern.profile, x[ok] - j[ok] * period_px, dot_px, period_px, sigma_px)
        if a_w is None:
            z[ok] += g
        else:
            z[ok] += g * (a_w[j[ok]] + 1j * c_w[j[ok]])
    return z


def lagrange4(f):
    """Weights of the 4-point Lagrange interpolation at nodes -1, 0, 1, 2 for frac ``f``."""
    f = np.asarray(f)
    return np.stack(
        [-f * (f - 1) * (f - 2) / 6, (f + 1) * (f - 1) * (f - 2) / 2,
         -(f + 1) * f * (f - 2) / 2, (f + 1) * f * (f - 1) / 6],
        axis=-1,
    )


def _strided_rows(table, base, stride: int, n: int, out: np.ndarray, tmp: np.ndarray):
    """``out[r, j] = interp(table, base[r] + stride * j)``, 4-point Lagrange, per-row weights."""
    i0 = np.floor(base).astype(np.int64)
    wts = lagrange4(base - i0)
    span = stride * n
    for r in range(out.shape[0]):
        k = i0[r] - 1
        row = out[r]
        w = wts[r]
        np.multiply(table[k:k + span:stride], w[0], out=row)
        for tap in (1, 2, 3):
            np.multiply(table[k + tap:k + tap + span:stride], w[tap], out=tmp)
            row += tmp


def interp_step(pattern, sigma_px, period_px):
    """Table step (px) meeting INTERP_TOL with the 4-point Lagrange bound."""
    # |Z''''| <= (edges within reach) * max|G'''| = 4 * 0.5525 / sigma^4 (two edges per line,
    # A and C parts); Lagrange-4 error <= (9/16)/24 h^4 |f''''|.
    steps = []
    if sigma_px > 0:
        steps.append(sigma_px * (INTERP_TOL / (0.0234 * 4 * _MAX_HE3)) ** 0.25)
    if pattern.profile == "cosine":
        q = 2 * math.pi / period_px
        steps.append((INTERP_TOL / (0.0234 * 2 * 0.5 * q**4)) ** 0.25)
    if not steps:
        raise ValueError("square dots without a PSF are rendered by the exact area method")
    return min(steps)


# --------------------------------------------------------------------------- geometry
class _View:
    """Camera view expressed in the primed pattern frame (``|theta'| <= pi/4``).

    ``theta = theta' + q pi/2``; the pattern point is ``p = R(-q pi/2) p'`` and
    ``p' = R(theta')^T (X - t)``: ``u' = c (X - tx) + s (Y - ty)``,
    ``v' = -s (X - tx) + c (Y - ty)`` (pixels). Per quarter turn, the function of ``u'`` is
    the column (``u``) or row (``v``) line sum, possibly mirrored (module doc).
    """

    _AXES = {0: ("col", 1, "row", 1), 1: ("row", -1, "col", 1), 2: ("col", -1, "row", -1), 3: ("row", 1, "col", -1)}

    def __init__(self, pose, camera, step: float = 1.0, shape=None, origin=(0.0, 0.0)):
        x_um, y_um, theta = pose
        px = camera.pixel_size_um
        q = int(np.round(theta / (np.pi / 2))) % 4
        th = theta - q * (np.pi / 2)
        self.theta = (th + np.pi) % (2 * np.pi) - np.pi
        self.c, self.s = math.cos(self.theta), math.sin(self.theta)
        self.u_axis, self.u_sign, self.v_axis, self.v_sign = self._AXES[q]
        # Sample grid: sample (r, j) sits at pixel coordinates (origin + step * (j, r)).
        self.h, self.w = camera.shape if shape is None else shape
        self.step = float(step)
        ch, cw = camera.shape
        self.x0 = origin[0] - (cw - 1) / 2.0 - x_um / px  # X - tx at sample column 0
        self.y0 = origin[1] - (ch - 1) / 2.0 - y_um / px  # Y - ty at sample row 0

    def ranges(self, pad: float):
        """``(u_lo, u_hi), (v_lo, v_hi)`` of the primed coordinates over the grid, +- pad."""
        xs = np.array([self.x0 - pad, self.x0 + self.step * (self.w - 1) + pad])
        ys = np.array([self.y0 - pad, self.y0 + self.step * (self.h - 1) + pad])
        u = self.c * xs[:, None] + self.s * ys[None, :]
        v = -self.s * xs[:, None] + self.c * ys[None, :]
        return (u.min(), u.max()), (v.min(), v.max())


class _AxisPlan:
    """How one primed coordinate is read from its table along image rows or columns.

    The coordinate advances by ``d_col`` per sample column and ``d_row`` per sample row
    (pixels). If ``|d_col| >= ROW_MIN`` it is read along rows (output ``(H, W)``), else
    along columns (output ``(W, H)``, transposed). The table step is ``|inc| / L`` (``inc``
    the advance along the read direction, ``L`` whole), so consecutive samples are ``L``
    table steps apart and the interpolation weights are constant along a line of samples.
    """

    ROW_MIN = 0.005

    def __init__(self, d_col: float, d_row: float, h_target: float):
        self.by_rows = abs(d_col) >= self.ROW_MIN
        inc = d_col if self.by_rows else d_row
        self.d_col, self.d_row = d_col, d_row
        self.stride = max(1, int(math.ceil(abs(inc) / h_target)))
        self.step = abs(inc) / self.stride
        self.reverse = inc < 0

    def read(self, table, t0, w00, h_img, w_img, out):
        """``out`` (``(H, W)`` or ``(W, H)``) = table interpolated at ``w00 + d_col j + d_row r``."""
        if self.by_rows:
            base = (w00 + self.d_row * np.arange(h_img) - t0) / self.step
            n_line, lines = w_img, out
        else:
            base = (w00 + self.d_col * np.arange(w_img) - t0) / self.step
            n_line, lines = h_img, out
        if self.reverse:  # read the line backwards so that the table stride is positive
            base = base - self.stride * (n_line - 1)
            lines = out[:, ::-1]
        lo = math.floor(base.min()) - 1
        hi = math.floor(base.max()) + 2 + self.stride * (n_line - 1)
        if lo < 0 or hi >= table.size:
            raise RuntimeError(f"internal: table too short ({lo}..{hi} of {table.size}); report this pose")
        _strided_rows(table, base, self.stride, n_line, lines, np.empty(n_line, dtype=table.dtype))


def _accumulate(out, zu, zu_rows, zv, zv_rows, weight, block=64):
    """``out += weight * Re[zu zv]`` where either factor may be stored transposed."""
    h = out.shape[0]
    tmp = np.empty((block, out.shape[1]), dtype=complex)
    for r0 in range(0, h, block):
        r1 = min(h, r0 + block)
        a = zu[r0:r1] if zu_rows else zu[:, r0:r1].T
        b = zv[r0:r1] if zv_rows else zv[:, r0:r1].T
        t = tmp[: r1 - r0]
        np.multiply(a, b, out=t)
        if weight == 1.0:
            out[r0:r1] += t.real
        else:
            out[r0:r1] += weight * t.real


def _plans(view, h_target):
    """Reading plans of ``u'`` (``d_col = c, d_row = s``) and ``v'`` (``-s, c``), per sample."""
    d = view.step
    return _AxisPlan(view.c * d, view.s * d, h_target), _AxisPlan(-view.s * d, view.c * d, h_target)


def _buffers(view, plans):
    return [np.empty((view.h, view.w) if p.by_rows else (view.w, view.h), dtype=complex) for p in plans]


def _evaluate(view, plans, bufs, tab_u, t0_u, tab_v, t0_v, out, xa=0.0, yb=0.0, weight=1.0):
    """``out += weight * Re[Z_u(u') Z_v(v')]`` at the points ``(col + xa, row + yb)``."""
    pu, pv = plans
    c, s = view.c, view.s
    w00_u = c * (view.x0 + xa) + s * (view.y0 + yb)
    w00_v = -s * (view.x0 + xa) + c * (view.y0 + yb)
    pu.read(tab_u, t0_u, w00_u, view.h, view.w, bufs[0])
    pv.read(tab_v, t0_v, w00_v, view.h, view.w, bufs[1])
    _accumulate(out, bufs[0], pu.by_rows, bufs[1], pv.by_rows, weight)


# --------------------------------------------------------------------------- spectral path
#: Sup-norm bound of the low-rank residual of the 2-D transfer function.
TRANSFER_TOL = {"gaussian": 1e-10}
#: Largest rank of the separable transfer expansion.
RANK_MAX = 64
#: The Gaussian OTF is cut where it is below this value.
BAND_EPS = 1e-14


def profile_ft(profile: str, kappa, dot_px: float, period_px: float) -> np.ndarray:
    """1-D Fourier transform (``int p(w) e^{-i kappa w} dw``) of the unblurred dot profile."""
    kappa = np.asarray(kappa, dtype=float)
    if profile == "square":
        return dot_px * np.sinc(kappa * dot_px / (2 * np.pi))
    q = 2 * np.pi / period_px
    box = lambda k: period_px * np.sinc(k * period_px / (2 * np.pi))  # noqa: E731
    return 0.5 * box(kappa) + 0.25 * (box(kappa - q) + box(kappa + q))


def _transfer_2d(camera, view, kap, lam):
    """Optics OTF x pixel aperture at primed-pattern-frame frequencies (rad/px).

    A view with its own ``transfer_2d(kap, lam)`` (a non-rigid local map) supplies it.
    """
    own = getattr(view, "transfer_2d", None)
    if own is not None:
        return own(kap, lam)

    kx = view.c * kap - view.s * lam
    ky = view.s * kap + view.c * lam
    return transfer(camera, kx, ky)


def separable_transfer(camera, view, k_band: float, tol: float, kappa_u, kappa_v):
    """Low-rank expansion ``T(kappa, lambda) ~ sum_r phi_r(kappa) psi_r(lambda)``.

    The transfer is point-symmetric; it is split into its even-even and odd-odd parts in
    ``(kappa, lambda)``, each sampled on a Gauss-Legendre grid of ``[-k_band, k_band]`` and
    decomposed by SVD. The factors are extended off the grid by the Nystrom formula
    ``phi_r(kappa) = sum_j T(kappa, lambda_j) w_j v_r(lambda_j) / sqrt(s_r)`` (no division
    by small values). Terms are added, largest first, until the sup-norm residual on a finer
    check grid is below ``tol``; parity-matched pairs keep ``Re[Z_u Z_v]`` exact.

    Returns
    -------
    phi : ndarray (rank, len(kappa_u))
        Factors at the frequencies ``kappa_u``.
    psi : ndarray (rank, len(kappa_v))
    residual : float
        Sup-norm residual on the check grid.
    """
    n_g = 96 if camera.psf == "gaussian" else 192
    g, wg = np.polynomial.legendre.leggauss(n_g)
    k = g * k_band
    sw = np.sqrt(wg * k_band)
    kc = np.linspace(-k_band, k_band, 257)
    t_chk = _transfer_2d(camera, view, kc[:, None], kc[None, :])

    # Both parities need T(a, b) and T(-a, b) on the same grids: each pair is evaluated once.
    grids = {"kk": (k[:, None], k[None, :]), "kc_k": (kc[:, None], k[None, :]), "k_kc": (k[:, None], kc[None, :]),
             "ku_k": (np.asarray(kappa_u)[:, None], k[None, :]), "k_kv": (k[:, None], np.asarray(kappa_v)[None, :])}
    pairs = {}

    def t_part(grid, sign):
        if grid not in pairs:
            a, b = grids[grid]
            pairs[grid] = (_transfer_2d(camera, view, a, b), _transfer_2d(camera, view, -a, b))
        plus, minus = pairs[grid]
        return 0.5 * (plus + sign * minus)

    terms = []
    for sign in (1.0, -1.0):
        tp = t_part("kk", sign)
        u, sv, vt = np.linalg.svd(sw[:, None] * tp * sw[None, :])
        keep = sv > sv[0] * 1e-15 if sv[0] > 0 else np.zeros(sv.size, bool)
        n = int(min(keep.sum(), RANK_MAX))
        if n == 0:
            continue
        scale = 1.0 / np.sqrt(sv[:n])
        vw = (vt[:n] * sw[None, :]).T * scale  # (n_g, n)
        uw = (u[:, :n] * sw[:, None]) * scale  # (n_g, n)
        # Nystrom extensions at the check grid and at the requested frequencies.
        phi_c = t_part("kc_k", sign) @ vw
        psi_c = (t_part("k_kc", sign).T @ uw)
        phi_u = t_part("ku_k", sign) @ vw
        psi_v = t_part("k_kv", sign).T @ uw
        for r in range(n):
            terms.append((sv[r], phi_c[:, r], psi_c[:, r], phi_u[:, r], psi_v[:, r]))
    terms.sort(key=lambda t: -t[0])
    approx = np.zeros_like(t_chk)
    residual = float(np.abs(t_chk).max())
    rank = 0
    for rank, (_, pc, qc, _, _) in enumerate(terms[:RANK_MAX], start=1):
        approx += np.outer(pc, qc)
        residual = float(np.abs(t_chk - approx).max())
        if residual <= tol:
            break
    if residual > tol:
        log.warning("separable transfer: residual %.2g above %.2g at rank %d", residual, tol, rank)
    phi = np.array([t[3] for t in terms[:rank]]).reshape(rank, -1)
    psi = np.array([t[4] for t in terms[:rank]]).reshape(rank, -1)
    return phi, psi, residual


def line_spectrum(pattern, axis, sign, kappa, t0, w_lo, w_hi, reach, period_px, dot_px):
    """``p^(kappa) sum_j (a_j + i c_j) exp(-i kappa (x_j - t0))`` over lines near the range."""
    a_w, c_w, n_lines = axis_lines(pattern, axis)
    # Lines x_j = sign * j * P with x_j in [w_lo - reach, w_hi + reach].
    lo_x, hi_x = w_lo - reach, w_hi + reach
    if sign > 0:
        j_lo, j_hi = math.ceil(lo_x / period_px), math.floor(hi_x / period_px)
    else:
        j_lo, j_hi = math.ceil(-hi_x / period_px), math.floor(-lo_x / period_px)
    if n_lines is not None:
        j_lo, j_hi = max(j_lo, 0), min(j_hi, n_lines - 1)
    out = np.zeros(kappa.size, dtype=complex)
    if j_hi < j_lo:
        return out
    j = np.arange(j_lo, j_hi + 1)
    gamma = np.ones(j.size, dtype=complex) if a_w is None else a_w[j] + 1j * c_w[j]
    xj = sign * j * period_px - t0
    for k0 in range(0, kappa.size, 4096):
        kk = kappa[k0:k0 + 4096]
        out[k0:k0 + 4096] = np.exp(-1j * np.outer(kk, xj)) @ gamma
    return out * profile_ft(pattern.profile, kappa, dot_px, period_px)


def spectral_intensity(pattern, pose, camera, *, tol: float | None = None, grid=None) -> np.ndarray:
    """Pixel-averaged intensity of a Megarena or finite lattice, Gaussian PSF.

    The optical image is ``F * T`` sampled at the pixel centres, ``F = Re[Z_u Z_v]`` the
    unblurred field, ``T`` the 2-D transfer (OTF times pixel aperture). With the separable
    expansion ``T ~ sum_r phi_r(kappa) psi_r(lambda)`` (:func:`separable_transfer`),
    ``F * T = sum_r Re[(Z_u * f_r)(u') (Z_v * g_r)(v')]``; each filtered line sum is
    tabulated exactly by an inverse FFT of its analytic spectrum (line positions and dot
    profile are known in closed form) on a grid with margins against wrap-around, and read
    at the pixel centres by 4-point Lagrange interpolation.

    ``grid = (step, (rows, cols), (col0, row0))`` samples the same optical image on another
    grid of pixel coordinates ``(col0 + step j, row0 + step r)`` (used by the Airy path).
    """
    if camera.psf != "gaussian" or camera.psf_sigma_px <= 0:
        raise ValueError("spectral_intensity needs a Gaussian PSF with sigma > 0; use lines_intensity")
    view = _View(pose, camera) if grid is None else _View(pose, camera, grid[0], grid[1], grid[2])
    px = camera.pixel_size_um
    period_px = pattern.period_um / px
    dot_px = pattern.dot_size_um / px

    sig = camera.psf_sigma_px
    k_band = otf_radius(camera, BAND_EPS)
    reach = (dot_px if pattern.profile == "square" else period_px) / 2 + REACH_SIGMAS * sig + camera.aperture_px
    h_target = interp_step(pattern, sig, period_px)
    tol = TRANSFER_TOL[camera.psf] if tol is None else tol
    plans = _plans(view, h_target)
    pad = camera.aperture_px + 1.0
    (u_lo, u_hi), (v_lo, v_hi) = view.ranges(pad)
    margin = 2.0 * reach + 8.0 + 4 * max(p.step for p in plans)
    from scipy import fft as sfft

    tables = []
    for plan, axis, sign, lo, hi in ((plans[0], view.u_axis, view.u_sign, u_lo, u_hi),
                                     (plans[1], view.v_axis, view.v_sign, v_lo, v_hi)):
        t0 = lo - margin
        n = sfft.next_fast_len(int(math.ceil((hi - lo + 2 * margin) / plan.step)) + 1)
        kap = 2 * np.pi * sfft.fftfreq(n, d=plan.step)
        band = np.abs(kap) <= k_band
        spec = line_spectrum(pattern, axis, sign, kap[band], t0, lo, hi, reach, period_px, dot_px)
        tables.append((t0, n, kap[band], band, spec, plan.step))
    phi, psi, residual = separable_transfer(camera, view, k_band, tol, tables[0][2], tables[1][2])
    log.debug("spectral render: rank %d (residual %.2g), table steps %.4g/%.4g px, tables %d + %d",
              phi.shape[0], residual, plans[0].step, plans[1].step, tables[0][1], tables[1][1])
    out = np.zeros((view.h, view.w))
    bufs = _buffers(view, plans)
    spectra = [np.zeros(t[1], dtype=complex) for t in tables]
    for r in range(phi.shape[0]):
        tabs = []
        for (t0, n, kap, band, spec, step), fac, buf in zip(tables, (phi[r], psi[r]), spectra):
            buf[band] = spec * fac
            tabs.append(sfft.ifft(buf) / step)
        _evaluate(view, plans, bufs, tabs[0], tables[0][0], tabs[1], tables[1][0], out)
    return out


# --------------------------------------------------------------------------- Airy path
#: Margin (pixels) rendered around the view for the Airy refiltering, per unit of
#: ``2 / k_c`` (the Airy "optical unit"): the PSF energy beyond radius r decays ~ 1/r.
AIRY_MARGIN_UNITS = 96


def airy_intensity(pattern, pose, camera, margin_px: int | None = None) -> np.ndarray:
    """Pixel-averaged intensity of a Megarena or finite lattice, Airy (diffraction) PSF.

    The circular pupil's OTF is not separable, so the image is computed in two steps:
    (1) the view plus a margin is rendered exactly by :func:`spectral_intensity` with a
    narrow Gaussian PSF ``sigma_0`` on a grid ``q`` times finer than the pixels, where
    ``q pi >= 2 k_c`` and ``sigma_0`` makes the aliased part of that sampled image below
    1e-10 inside the Airy band; (2) its FFT is multiplied by ``OTF_airy / OTF_gauss``
    (zero beyond the cut-off) and transformed back. The only approximation besides
    rounding is the margin: light from outside it wraps around instead of entering from
    the true neighbourhood (Airy tails decay slowly); tests state the measured error.
    """
    from scipy import fft as sfft


    kc = airy_cutoff_rad_per_px(camera)
    q = max(1, int(math.ceil(2.0 * kc / math.pi)))
    kn = q * math.pi  # Nyquist of the fine grid
    # Aliases of the fine sampling sit at |k| >= 2 kn - kc: damp them by exp(-23) relative
    # to the band edge.
    sigma0 = math.sqrt(46.0 / ((2 * kn - kc) ** 2 - kc**2))
    if margin_px is None:
        margin_px = int(math.ceil(AIRY_MARGIN_UNITS * 2.0 / kc))
    m = int(margin_px)
    h, w = camera.shape
    shape = (q * (h + 2 * m), q * (w + 2 * m))
    cam0 = camera.replace(psf="gaussian", psf_sigma_um=sigma0 * camera.pixel_size_um)
    fine = spectral_intensity(pattern, pose, cam0, grid=(1.0 / q, shape, (-float(m), -float(m))))
    ky = 2 * np.pi * sfft.fftfreq(shape[0], d=1.0 / q)
    kx = 2 * np.pi * sfft.rfftfreq(shape[1], d=1.0 / q)
    k2 = ky[:, None] ** 2 + kx[None, :] ** 2
    k = np.sqrt(k2)
    filt = np.where(k < kc, airy_otf(k, kc) * np.exp(np.minimum(0.5 * sigma0**2 * k2, 700.0)), 0.0)
    img = sfft.irfft2(sfft.rfft2(fine) * filt, s=shape)
    return img[q * m:q * (m + h):q, q * m:q * (m + w):q].copy()


# --------------------------------------------------------------------------- quadrature path
def quadrature_intensity(pattern, pose, camera, s: int | None = None, sigma_px: float | None = None) -> np.ndarray:
    """Pixel-averaged intensity by an ``s x s`` Gauss-Legendre rule over the aperture.

    The blurred field ``Re[Z_u Z_v]`` is tabulated from the closed-form blurred dot
    profile (:func:`line_kernel`) and evaluated at the rule's nodes. Used for the raised-
    cosine profile without a PSF (finite lattices) and as an independent check of
    :func:`spectral_intensity`.
    """
    view = _View(pose, camera)
    px = camera.pixel_size_um
    period_px = pattern.period_um / px
    dot_px = pattern.dot_size_um / px
    sig = camera.psf_sigma_px if sigma_px is None else float(sigma_px)
    side = camera.aperture_px
    if s is None:
        s = quadrature_order(sig, side) if sig > 0 else S_MAX
    nodes, wq = np.polynomial.legendre.leggauss(s)
    nodes = nodes * side / 2.0
    wq = wq / 2.0
    h_target = interp_step(pattern, sig, period_px)
    plans = _plans(view, h_target)
    pad = side + 1.0 + 4 * max(p.step for p in plans)
    (u_lo, u_hi), (v_lo, v_hi) = view.ranges(pad)
    tabs = []
    for plan, axis, sign, lo, hi in ((plans[0], view.u_axis, view.u_sign, u_lo, u_hi),
                                     (plans[1], view.v_axis, view.v_sign, v_lo, v_hi)):
        n = int(math.ceil((hi - lo) / plan.step)) + 4
        tabs.append(line_table(pattern, axis, sign, lo, plan.step, n, sig, period_px, dot_px))
    out = np.zeros((view.h, view.w))
    bufs = _buffers(view, plans)
    for a, xa in enumerate(nodes):
        for b, yb in enumerate(nodes):
            _evaluate(view, plans, bufs, tabs[0], u_lo, tabs[1], v_lo, out, xa, yb, wq[a] * wq[b])
    return out


def lines_intensity(pattern, pose, camera) -> np.ndarray:
    """Pixel-averaged intensity of a Megarena or finite lattice (any PSF but square+none)."""
    if camera.psf == "airy":
        return airy_intensity(pattern, pose, camera)
    if camera.psf == "gaussian" and camera.psf_sigma_px > 0:
        return spectral_intensity(pattern, pose, camera)
    return quadrature_intensity(pattern, pose, camera)
