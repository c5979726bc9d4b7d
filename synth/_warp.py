"""Rendering through a non-rigid field: lens distortion, target tilt, non-square pixels.

The PSF and the pixel aperture act in the observed (sensor) plane, where they are one
kernel ``K`` everywhere; the pattern reaches that plane through the non-linear map
``p(x_d)`` (:class:`synth._field.FieldMap`), so the image is ``K * (I o p)``. Over the
reach of ``K`` (a few px) the map is affine up to ``|H| r^2 / 2`` (``H`` its second
derivative, ~3e-5 px/px^2 at the corners of a frame whose corners move by 2 px). Each
method of :mod:`synth._render` is therefore applied with the *local* Jacobian of the map
for the kernel, while the pattern coordinates are evaluated exactly at every sample:

* periodic lattices (plane waves): each harmonic ``q`` is filtered by ``T(J^T q)``, with
  ``J`` the Jacobian at kernel nodes ``WAVE_TILE_PX`` px apart and the filtered values
  blended bilinearly between the four nodes around each pixel; the phase ``q . p(x)``
  is exact at every pixel. The sum over harmonics is one matrix product per cell
  (``exp(i q_u u) A exp(i q_v v)``);
* coded targets and finite lattices (line sums, Gaussian PSF): the separable expansion
  of ``T(J^T q)`` at each node (``LINE_TILE_PX`` px apart) filters the line sums
  (:func:`synth._lines.separable_transfer`), which are read at the exact pattern
  coordinates of each pixel and blended bilinearly between nodes; the Airy PSF refilters
  such a render made on a finer grid by FFT (as the rigid path does); without a PSF the
  aperture is integrated by Gauss-Legendre nodes at exact coordinates;
* sharp square dots (no PSF): the exact area of the pixel's aperture inside each dot,
  the dot mapped by the pixel's own Jacobian (a dot edge bends by < 1e-5 px within one
  pixel).

The bilinear blending errs by about ``(L^2 / 8) |J''|`` relative in the kernel (``L`` the
node spacing, ``J'' = 6 k1 / r_n^2`` for the ``k1`` term): a change of the filter's gain,
symmetric about every point, which moves no feature. The kernel's own curvature term (the mean of
``H d^2 / 2`` over the kernel, ~2e-5 px at the corners for a 1 px PSF) is not modelled.
tests/test_render_distortion.py measures the whole approximation against a brute-force
oracle that makes no local-affine step; nodes sit on a grid fixed to the frame, so a
region renders exactly as in the whole frame.
"""

from __future__ import annotations

import functools
import itertools
import math

import numpy as np
from scipy import fft as sfft
from threadpoolctl import ThreadpoolController

from phasepose import PeriodicPattern

from ._area import true_indices
from ._harmonic import OTF_EPS, axis_coefficients
from ._lines import (
    BAND_EPS,
    REACH_SIGMAS,
    S_MAX,
    TRANSFER_TOL,
    interp_step,
    lagrange4,
    line_spectrum,
    line_table,
    separable_transfer,
)
from ._optics import (
    airy_cutoff_rad_per_px,
    airy_otf,
    aperture_transfer,
    optics_otf,
    otf_radius,
)

__all__ = ["LINE_TILE_PX", "WAVE_MAX_ORDER", "WAVE_TILE_PX", "warp_transfer", "warped_intensity"]

#: Tile side (px) of the plane-wave path: one Jacobian for the kernel per tile.
WAVE_TILE_PX = 64
#: Tile side (px) of the line-sum path (its per-tile set-up costs more).
LINE_TILE_PX = 128
#: Largest per-axis harmonic order of the plane-wave path (else the line-sum path).
WAVE_MAX_ORDER = 14


def warp_transfer(camera, kx, ky) -> np.ndarray:
    """Optics OTF x aperture at pixel frequencies (rad/px), pixels of aspect ``a``.

    The PSF is round in object space: with column pitch ``s / sqrt(a)`` and row pitch
    ``s sqrt(a)`` its OTF is taken at ``(kx sqrt(a), ky / sqrt(a))`` in units of the mean
    pixel ``s``; the aperture is a square in pixels.
    """
    r = math.sqrt(camera.pixel_aspect)
    return optics_otf(camera, np.asarray(kx) * r, np.asarray(ky) / r) * aperture_transfer(kx, ky, camera.aperture_px)


def _optics_matrix(camera):
    """``D`` with optics argument ``k' = D k`` (rad per mean pixel)."""
    r = math.sqrt(camera.pixel_aspect)
    return np.diag([r, 1.0 / r])


def _tiles(n, size):
    k = max(1, math.ceil(n / size))
    edges = np.linspace(0, n, k + 1).round().astype(int)
    return list(itertools.pairwise(edges))


class _Grid:
    """Sample points ``(col0 + step j, row0 + step r)`` (pixel index coordinates)."""

    def __init__(self, camera, grid=None):
        h_img, w_img = camera.shape
        if grid is None:
            grid = (1.0, camera.shape, (0.0, 0.0))
        self.step = float(grid[0])
        self.h, self.w = (int(v) for v in grid[1])
        c0, r0 = grid[2]
        self.x = c0 + self.step * np.arange(self.w) - (w_img - 1) / 2.0
        self.y = r0 + self.step * np.arange(self.h) - (h_img - 1) / 2.0
        self.x_frame = -(w_img - 1) / 2.0  # the frame's first pixel
        self.y_frame = -(h_img - 1) / 2.0

    def tiles(self, tile_px):
        n = max(1, round(tile_px / self.step))
        for r0, r1 in _tiles(self.h, n):
            for c0, c1 in _tiles(self.w, n):
                yield r0, r1, c0, c1

    def cells(self, tile_px):
        """Kernel nodes and the cells between them, for bilinear blending of kernels.

        Nodes sit every ``tile_px`` px from the frame's first pixel, whatever the grid, so
        a region of the frame is rendered with the same kernels as the whole frame.
        Returns the node coordinates ``(xn, yn)`` (px) and, per cell, ``(i, j, r0, r1,
        c0, c1, fx, fy)``: node indices of its upper-left corner, its samples and their
        bilinear weights towards the next node along x and y.
        """
        def axis(v, v0):
            k0 = math.floor((v[0] - v0) / tile_px)
            k1 = max(k0 + 1, math.ceil((v[-1] - v0) / tile_px))
            nodes = v0 + tile_px * np.arange(k0, k1 + 1, dtype=float)
            idx = np.searchsorted(v, nodes[1:-1], side="left")
            edges = [0, *idx.tolist(), v.size]
            return nodes, [(a, b) for a, b in itertools.pairwise(edges)]

        xn, xs = axis(self.x, self.x_frame)
        yn, ys = axis(self.y, self.y_frame)
        out = []
        for i, (r0, r1) in enumerate(ys):
            if r1 <= r0:
                continue
            fy = (self.y[r0:r1] - yn[i]) / (yn[i + 1] - yn[i])
            for j, (c0, c1) in enumerate(xs):
                if c1 <= c0:
                    continue
                fx = (self.x[c0:c1] - xn[j]) / (xn[j + 1] - xn[j])
                out.append((i, j, r0, r1, c0, c1, fx, fy))
        return xn, yn, out

    def boundary(self, n=64):
        xs = np.linspace(self.x[0], self.x[-1], n)
        ys = np.linspace(self.y[0], self.y[-1], n)
        bx = np.concatenate([xs, xs, np.full(n, xs[0]), np.full(n, xs[-1])])
        by = np.concatenate([np.full(n, ys[0]), np.full(n, ys[-1]), ys, ys])
        return bx, by


def _field_jacobians(field, grid):
    """Jacobians (um/px) at the grid's boundary, centre and corners (for bounds)."""
    bx, by = grid.boundary(16)
    bx = np.append(bx, 0.5 * (grid.x[0] + grid.x[-1]))
    by = np.append(by, 0.5 * (grid.y[0] + grid.y[-1]))
    return field.jacobian(bx, by)


def _inside_extent(pattern, field, grid, margin_um) -> bool:
    """Whether the warped view plus a margin lies inside a finite lattice's dot extent."""
    if pattern.n_rows is None and pattern.n_cols is None:
        return True
    bx, by = grid.boundary()
    u, v = field.pattern_um(bx, by)
    # An image-plane margin (um) spans up to |M| / s of the pattern (um).
    m = margin_um * float(np.linalg.norm(field.M, 2)) / field.pixel_size_um
    p = pattern.period_um
    ok = True
    if pattern.n_cols is not None:
        ok &= u.min() - m >= 0.5 * p and u.max() + m <= (pattern.n_cols - 1.5) * p
    if pattern.n_rows is not None:
        ok &= v.min() - m >= 0.5 * p and v.max() + m <= (pattern.n_rows - 1.5) * p
    return bool(ok)


# --------------------------------------------------------------------------- plane waves
def _wave_order(pattern, camera, jacs) -> int:
    """Per-axis harmonic order beyond which the optics pass nothing above OTF_EPS anywhere."""
    if pattern.profile == "cosine":
        return 1
    k_max = otf_radius(camera, OTF_EPS)
    if not math.isfinite(k_max):
        return WAVE_MAX_ORDER + 1  # sharp square dots: no useful series
    d = _optics_matrix(camera)
    # |k'| = |D J^T q| >= s_min |q| (smallest singular value over the field).
    s_min = min(_singular_values(d @ j.T)[1] for j in jacs)
    q_max = k_max / s_min  # rad/um
    return math.floor(q_max * pattern.period_um / (2.0 * math.pi))


def _corner_weights(fx, fy):
    """Bilinear weights of the four cell corners (0,0), (0,1), (1,0), (1,1) (row, col)."""
    gx, gy = fx[None, :], fy[:, None]
    return ((1 - gy) * (1 - gx), (1 - gy) * gx, gy * (1 - gx), gy * gx)


def _waves_intensity(pattern, field, camera, grid, m_max):
    p = pattern.period_um
    m = np.arange(-m_max, m_max + 1)
    c = axis_coefficients(pattern, m)
    q = 2.0 * np.pi * m / p  # rad/um, per axis
    # The image is real: harmonics (m, n) and (-m, -n) are conjugate, so the sum is
    # Re[row m=0 + 2 sum_{m>0} row m] (row 0 is real by itself).
    half = m >= 0
    qu, qv = np.meshgrid(q[half], q, indexing="ij")  # A[m, n]: u-harmonic m >= 0, v-harmonic n
    coef = np.outer(c[half] * np.where(m[half] > 0, 2.0, 1.0), c)
    offset = np.mod(field.offset, p)  # the lattice repeats: far origins lose no phase
    xn, yn, cells = grid.cells(WAVE_TILE_PX)
    jn = field.jacobian(xn[None, :], yn[:, None])  # (ny, nx, 2, 2)
    kx = jn[..., 0, 0, None, None] * qu + jn[..., 1, 0, None, None] * qv  # k = J^T q, rad/px
    ky = jn[..., 0, 1, None, None] * qu + jn[..., 1, 1, None, None] * qv
    a_nodes = coef * warp_transfer(camera, kx, ky)  # (ny, nx, M+1, 2M+1)
    nq = q.size
    out = np.empty((grid.h, grid.w))
    for i, j, r0, r1, c0, c1, fx, fy in cells:
        xd, yd = np.meshgrid(grid.x[c0:c1], grid.y[r0:r1])
        u, v = field.pattern_um(xd, yd, offset=offset)
        a4 = np.concatenate([a_nodes[i, j], a_nodes[i, j + 1], a_nodes[i + 1, j], a_nodes[i + 1, j + 1]], axis=1)
        eu = np.exp(1j * np.outer(u.ravel(), q[half]))
        ev = np.exp(1j * np.outer(v.ravel(), q))
        s4 = ((eu @ a4).reshape(-1, 4, nq) * ev[:, None, :]).sum(axis=2).real  # (npix, 4)
        val = sum(w * s4[:, k].reshape(u.shape) for k, w in enumerate(_corner_weights(fx, fy)))
        out[r0:r1, c0:c1] = val
    return out


# --------------------------------------------------------------------------- line sums
class _LocalView:
    """Transfer of one tile in pattern-frame frequencies (rad per pattern px ``um / s``)."""

    def __init__(self, camera, jac):
        self.camera = camera
        self.b = jac / camera.pixel_size_um  # pattern px per image px

    def transfer_2d(self, kap, lam):
        b = self.b
        kx = b[0, 0] * kap + b[1, 0] * lam
        ky = b[0, 1] * kap + b[1, 1] * lam
        return warp_transfer(self.camera, kx, ky)


def _gather(table, t0, step, w):
    """4-point Lagrange interpolation of ``table`` (sampled at ``t0 + k step``) at ``w``."""
    pos = (w - t0) / step
    i0 = np.floor(pos).astype(np.int64)
    wts = lagrange4(pos - i0)
    if i0.min() < 1 or i0.max() + 2 >= table.size:
        raise RuntimeError("internal: table too short for the warped view; report this pose and camera")
    out = table[i0 - 1] * wts[..., 0]
    for tap in (1, 2, 3):
        out = out + table[i0 - 1 + tap] * wts[..., tap]
    return out


def _kernel_sigmas(camera, jac):
    """Smallest and largest PSF sigma in pattern px along any direction, for a tile."""
    # PSF covariance in pixels sigma^2 diag(a, 1/a); in pattern px B diag(..) B^T, whose
    # square-root singular values are those of sigma B D^-1.
    b = jac / camera.pixel_size_um
    r = math.sqrt(camera.pixel_aspect)
    s1, s2 = _singular_values(camera.psf_sigma_px * (b @ np.diag([r, 1.0 / r])))
    return s2, s1


def _lines_gaussian(pattern, field, camera, grid):
    """Gaussian PSF: per cell, the line sums filtered by the kernels of its four corner
    nodes (separable expansions shared between cells), read at exact coordinates and
    blended bilinearly."""
    px = camera.pixel_size_um
    period_px = pattern.period_um / px
    dot_px = pattern.dot_size_um / px
    xn, yn, cells = grid.cells(LINE_TILE_PX)
    jn = field.jacobian(xn[None, :], yn[:, None])
    views = [[_LocalView(camera, jn[i, j]) for j in range(xn.size)] for i in range(yn.size)]
    sig_lo = min(_kernel_sigmas(camera, v.b * px)[0] for row in views for v in row)
    sig_hi = max(_kernel_sigmas(camera, v.b * px)[1] for row in views for v in row)
    b_norm = max(_singular_values(v.b)[0] for row in views for v in row)
    d = _optics_matrix(camera)
    k_band = otf_radius(camera, BAND_EPS) / min(_singular_values(d @ v.b.T)[1] for row in views for v in row)
    reach = (dot_px if pattern.profile == "square" else period_px) / 2 + REACH_SIGMAS * sig_hi \
        + camera.aperture_px * b_norm * math.sqrt(2.0)
    step = interp_step(pattern, sig_lo, period_px)
    margin = 2.0 * reach + 8.0 + 4 * step
    pad = 4 * step + 1.0
    # Pattern coordinates (pattern px) of every cell; one table length for all cells, so
    # that every node's expansion is evaluated once on one frequency grid.
    coords = []
    span = 0.0
    for i, j, r0, r1, c0, c1, fx, fy in cells:
        xd, yd = np.meshgrid(grid.x[c0:c1], grid.y[r0:r1])
        u, v = field.pattern_um(xd, yd)
        u, v = u / px, v / px
        span = max(span, float(u.max() - u.min()), float(v.max() - v.min()))
        coords.append((u, v))
    n = sfft.next_fast_len(math.ceil((span + 2 * pad + 2 * margin) / step) + 1)
    kap = 2 * np.pi * sfft.fftfreq(n, d=step)
    band = np.abs(kap) <= k_band
    kb = kap[band]
    expansions = {}

    def expansion(i, j):
        if (i, j) not in expansions:
            phi, psi, _ = separable_transfer(camera, views[i][j], k_band, TRANSFER_TOL["gaussian"], kb, kb)
            expansions[i, j] = (phi, psi)
        return expansions[i, j]

    out = np.zeros((grid.h, grid.w))
    buf = np.zeros(n, dtype=complex)
    for (i, j, r0, r1, c0, c1, fx, fy), (u, v) in zip(cells, coords):
        specs, pos = [], []
        for axis, w in (("col", u), ("row", v)):
            lo, hi = float(w.min()) - pad, float(w.max()) + pad
            t0 = lo - margin
            specs.append(line_spectrum(pattern, axis, 1, kb, t0, lo, hi, reach, period_px, dot_px))
            p = (w - t0) / step
            i0 = np.floor(p).astype(np.int64)
            if i0.min() < 1 or i0.max() + 2 >= n:
                raise RuntimeError("internal: table too short for the warped view; report this pose and camera")
            pos.append((i0 - 1, lagrange4(p - i0)))
        acc = out[r0:r1, c0:c1]
        for (ci, cj), wgt in zip(((i, j), (i, j + 1), (i + 1, j), (i + 1, j + 1)), _corner_weights(fx, fy)):
            phi, psi = expansion(ci, cj)
            val = np.zeros(u.shape)
            for r in range(phi.shape[0]):
                zs = []
                for spec, fac, (i0, wts) in zip(specs, (phi[r], psi[r]), pos):
                    buf[band] = spec * fac
                    tab = sfft.ifft(buf) / step
                    z = tab[i0] * wts[..., 0]
                    for tap in (1, 2, 3):
                        z += tab[i0 + tap] * wts[..., tap]
                    zs.append(z)
                val += (zs[0] * zs[1]).real
            acc += wgt * val
    return out


def _lines_quadrature(pattern, field, camera, grid):
    """No PSF: Gauss-Legendre nodes over each pixel's aperture at exact coordinates."""
    px = camera.pixel_size_um
    period_px = pattern.period_um / px
    dot_px = pattern.dot_size_um / px
    side = camera.aperture_px
    nodes, wq = np.polynomial.legendre.leggauss(S_MAX)
    nodes = nodes * side / 2.0
    wq = wq / 2.0
    step = interp_step(pattern, 0.0, period_px)
    out = np.zeros((grid.h, grid.w))
    for r0, r1, c0, c1 in grid.tiles(LINE_TILE_PX):
        xd, yd = np.meshgrid(grid.x[c0:c1], grid.y[r0:r1])
        pts = [(a, b, field.pattern_um(xd + xa, yd + yb)) for a, xa in enumerate(nodes) for b, yb in enumerate(nodes)]
        tabs = []
        for k, axis in ((0, "col"), (1, "row")):
            lo = min(float(p[2][k].min()) for p in pts) / px - 4 * step - 1.0
            hi = max(float(p[2][k].max()) for p in pts) / px + 4 * step + 1.0
            n = math.ceil((hi - lo) / step) + 4
            tabs.append((lo, line_table(pattern, axis, 1, lo, step, n, 0.0, period_px, dot_px)))
        acc = out[r0:r1, c0:c1]
        for a, b, (u, v) in pts:
            zu = _gather(tabs[0][1], tabs[0][0], step, u / px)
            zv = _gather(tabs[1][1], tabs[1][0], step, v / px)
            acc += wq[a] * wq[b] * (zu * zv).real
    return out


#: As synth._lines.AIRY_MARGIN_UNITS: margin of the Airy refiltering, per 2 / k_c.
AIRY_MARGIN_UNITS = 96


def _lines_airy(pattern, field, camera, grid):
    kc = airy_cutoff_rad_per_px(camera)
    d = _optics_matrix(camera)
    kc_px = kc / min(d[0, 0], d[1, 1])  # the cut-off ellipse fits in this pixel-frequency disc
    q = max(1, math.ceil(2.0 * kc_px / math.pi))
    kn = q * math.pi
    # Aliases of the fine sampling sit at pixel frequencies >= 2 kn - kc_px, where the
    # optics argument is >= min(D) (2 kn - kc_px): damp them by exp(-23) against the band edge.
    sigma0 = math.sqrt(46.0 / ((min(d[0, 0], d[1, 1]) * (2 * kn - kc_px)) ** 2 - kc**2))
    m = math.ceil(AIRY_MARGIN_UNITS * 2.0 / kc)
    shape = (q * (grid.h + 2 * m), q * (grid.w + 2 * m))
    h_img, w_img = camera.shape
    col0 = grid.x[0] + (w_img - 1) / 2.0 - m
    row0 = grid.y[0] + (h_img - 1) / 2.0 - m
    cam0 = camera.replace(psf="gaussian", psf_sigma_um=sigma0 * camera.pixel_size_um)
    s0 = cam0.psf_sigma_px
    fine = _lines_gaussian(pattern, field, cam0, _Grid(camera, (1.0 / q, shape, (col0, row0))))
    ky = 2 * np.pi * sfft.fftfreq(shape[0], d=1.0 / q)
    kx = 2 * np.pi * sfft.rfftfreq(shape[1], d=1.0 / q)
    k2 = (d[1, 1] * ky[:, None]) ** 2 + (d[0, 0] * kx[None, :]) ** 2
    k = np.sqrt(k2)
    filt = np.where(k < kc, airy_otf(k, kc) * np.exp(np.minimum(0.5 * s0**2 * k2, 700.0)), 0.0)
    img = sfft.irfft2(sfft.rfft2(fine) * filt, s=shape)
    return img[q * m:q * (m + grid.h):q, q * m:q * (m + grid.w):q].copy()


# --------------------------------------------------------------------------- sharp dots
def linear_overlap(uc, vc, jac, half_dot, a):
    """Fraction of the square aperture ``[-a/2, a/2]^2`` (px) inside one dot, per pixel.

    In aperture offsets ``d`` the dot ``[-h, h]^2`` (pattern px, relative to its centre)
    is ``-h <= uc + J00 dx + J01 dy <= h`` and ``-h <= vc + J10 dx + J11 dy <= h`` with
    ``J`` the pixel's local Jacobian (``|J00|`` the dominant entry of its row, > 0). For
    fixed ``dy`` the covered ``dx`` are one interval whose ends are the max / min of
    linear functions of ``dy``; its length is piecewise linear between the crossings of
    those lines, so the midpoint rule on each piece is exact. A v-constraint that does
    not depend on ``dx`` (``|J10|`` below ``FLAT_EPS``) bounds ``dy`` instead.
    """
    n = uc.size
    h = a / 2.0
    j00, j01, j10, j11 = (jac[..., i, k].reshape(n) for i, k in ((0, 0), (0, 1), (1, 0), (1, 1)))
    uc, vc = uc.reshape(n), vc.reshape(n)
    big = 4.0 * h + 1.0
    lines_lo = [(np.full(n, -h), np.zeros(n)), ((-half_dot - uc) / j00, -j01 / j00)]
    lines_hi = [(np.full(n, h), np.zeros(n)), ((half_dot - uc) / j00, -j01 / j00)]
    flat = np.abs(j10) < FLAT_EPS
    safe = np.where(flat, 1.0, j10)
    a1, a2 = (-half_dot - vc) / safe, (half_dot - vc) / safe
    slope = -j11 / safe
    pos = j10 > 0
    lo_v = np.where(flat, -big, np.where(pos, a1, a2))
    hi_v = np.where(flat, big, np.where(pos, a2, a1))
    slope = np.where(flat, 0.0, slope)
    lines_lo.append((lo_v, slope))
    lines_hi.append((hi_v, slope))
    y_lo = np.where(flat, np.maximum((-half_dot - vc) / j11, -h), -h)
    y_hi = np.where(flat, np.minimum((half_dot - vc) / j11, h), h)
    breaks = [np.full(n, -h), np.full(n, h), np.clip(y_lo, -h, h), np.clip(y_hi, -h, h)]
    every = lines_lo + lines_hi
    for i in range(len(every)):
        for k in range(i + 1, len(every)):
            (ai, bi), (ak, bk) = every[i], every[k]
            d = bi - bk
            ok = np.abs(d) > 1e-300
            breaks.append(np.where(ok, (ak - ai) / np.where(ok, d, 1.0), -h))
    yb = np.clip(np.stack(breaks, axis=1), -h, h)
    yb.sort(axis=1)
    mid = 0.5 * (yb[:, 1:] + yb[:, :-1])
    dy = yb[:, 1:] - yb[:, :-1]
    lo = np.maximum.reduce([al[:, None] + be[:, None] * mid for al, be in lines_lo])
    hi = np.minimum.reduce([al[:, None] + be[:, None] * mid for al, be in lines_hi])
    length = np.clip(hi - lo, 0.0, None) * ((mid >= y_lo[:, None]) & (mid <= y_hi[:, None]))
    return (length * dy).sum(axis=1) / (a * a)


#: Below this |J10| (pattern px per px) a dot's v-edges are parallel to the aperture's x
#: edges (they tilt by less than 1e-12 px over the aperture).
FLAT_EPS = 1e-12


def _sharp_squares(pattern, field, camera, grid):
    """Sharp square dots: exact aperture-dot overlap with each pixel's own Jacobian."""
    px = camera.pixel_size_um
    p = pattern.period_um / px
    half = pattern.dot_size_um / px / 2.0
    a = camera.aperture_px
    # Quarter turns relabel the lattice so that the pattern's u axis runs closest to the
    # image's x axis (|theta'| <= pi/4 at the image centre): then J'00 > 0 dominates.
    j0 = field.jacobian(0.0, 0.0)
    theta = math.atan2(j0[0, 1] - j0[1, 0], j0[0, 0] + j0[1, 1])
    q = int(np.round(theta / (np.pi / 2))) % 4
    c4, s4 = round(math.cos(q * np.pi / 2)), round(math.sin(q * np.pi / 2))
    turn = np.array([[c4, -s4], [s4, c4]])  # p' = R(q pi/2) p, as synth._area's primed frame
    out = np.zeros((grid.h, grid.w))
    for r0, r1, c0, c1 in grid.tiles(WAVE_TILE_PX):
        xd, yd = np.meshgrid(grid.x[c0:c1], grid.y[r0:r1])
        u, v = field.pattern_um(xd, yd)
        jac = field.jacobian(xd, yd) / px
        up = (turn[0, 0] * u + turn[0, 1] * v) / px
        vp = (turn[1, 0] * u + turn[1, 1] * v) / px
        jp = np.einsum("ij,...jk->...ik", turn, jac)
        # The aperture's image in the pattern lies within this radius of the centre.
        rho = a / math.sqrt(2.0) * np.sqrt((jp**2).sum(axis=(-2, -1)))
        jq0 = np.rint(up / p).astype(np.int64)
        iq0 = np.rint(vp / p).astype(np.int64)
        acc = out[r0:r1, c0:c1]
        reach = math.ceil((float(rho.max()) + half) / p)
        for di in range(-reach, reach + 1):
            for dj in range(-reach, reach + 1):
                jq, iq = jq0 + dj, iq0 + di
                ur, vr = up - jq * p, vp - iq * p
                i, j = true_indices(q, iq, jq)
                present = np.asarray(pattern.dot_present(i, j), bool)
                inside = present & (np.abs(ur) <= half - rho) & (np.abs(vr) <= half - rho)
                touch = present & ~inside & (np.abs(ur) < half + rho) & (np.abs(vr) < half + rho)
                acc[inside] += 1.0
                if touch.any():
                    acc[touch] += linear_overlap(ur[touch], vr[touch], jp[touch], half, a)
    return out


# --------------------------------------------------------------------------- entry point
@functools.lru_cache(maxsize=1)
def _blas():
    return ThreadpoolController()


def warped_intensity(pattern, field, camera, grid=None, *, psf_margin_um=0.0) -> np.ndarray:
    """Pixel-averaged intensity (0..1) through a non-rigid field (module docstring).

    ``grid = (step, (rows, cols), (col0, row0))`` samples the optical image at pixel index
    coordinates ``(col0 + step j, row0 + step r)`` (default: the camera's pixels).
    """
    # Many small products and decompositions (one set per tile): a multi-threaded BLAS on
    # a busy machine makes them many times slower, its threads waiting for cores.
    with _blas().limit(limits=1, user_api="blas"):
        return _warped(pattern, field, camera, grid, psf_margin_um)


def _singular_values(m):
    """Singular values ``(s1, s2)``, ``s1 >= s2 >= 0``, of a 2x2 matrix (closed form)."""
    a, b, c, d = m[0, 0], m[0, 1], m[1, 0], m[1, 1]
    s_sum = math.hypot(a + d, c - b)
    s_dif = math.hypot(a - d, b + c)
    return 0.5 * (s_sum + s_dif), 0.5 * abs(s_sum - s_dif)


def _warped(pattern, field, camera, grid, psf_margin_um):
    g = _Grid(camera, grid)
    sharp_square = pattern.profile == "square" and (
        camera.psf == "none" or (camera.psf == "gaussian" and camera.psf_sigma_um == 0)
    )
    if sharp_square:
        return _sharp_squares(pattern, field, camera, g)
    if isinstance(pattern, PeriodicPattern) and _inside_extent(pattern, field, g, psf_margin_um):
        m_max = _wave_order(pattern, camera, _field_jacobians(field, g))
        if m_max <= WAVE_MAX_ORDER:
            return _waves_intensity(pattern, field, camera, g, m_max)
    if camera.psf == "airy":
        return _lines_airy(pattern, field, camera, g)
    if camera.psf == "gaussian" and camera.psf_sigma_px > 0:
        return _lines_gaussian(pattern, field, camera, g)
    return _lines_quadrature(pattern, field, camera, g)

