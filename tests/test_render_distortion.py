"""Renders through a non-rigid field (lens distortion, target tilt, non-square pixels).

The oracle (``oracle_value``) integrates ``K(d) I(p(x0 + d))`` without any local-affine
step: ``K`` the Gaussian PSF convolved with the square pixel aperture (separable,
``k(dx) k(dy)``) and ``p`` the exact map from observed pixels to the pattern, written
out here from docs/conventions.md ("The field model"), not taken from synth:

* square dots: by Green's theorem, ``int_dot k(dx) k(dy) = oint K(dx) k(dy) d(dy)`` along
  the dot's boundary (``K`` the antiderivative of ``k``, erf closed form). Each straight
  edge of a dot in the pattern is mapped back to the observed plane exactly (affine
  inverse, the radial lens inverted by Newton steps) and integrated by Gauss-Legendre
  nodes: the integrand is smooth along an edge, so the rule converges fast;
* raised-cosine dots (a smooth pattern): 2-D Gauss-Legendre over the kernel.

On rigid views the oracle reproduces synth's exact renderer to 4e-9 (checked below).
"""

import dataclasses
import itertools
import json
import math

import numpy as np
import pytest
from scipy import special

import phasepose
import synth
from synth import cli

LAT = phasepose.PeriodicPattern(9.0)
COSINE = phasepose.PeriodicPattern(9.0, profile="cosine")
CODED = phasepose.MegarenaPattern(9.0, 12)
SHAPE = (856, 1024)  # the frame of the real-optics benchmarks
#: Barrel distortion of 2 px at r_n, about a centre 88 px off the image centre: the
#: largest of the benchmark fields.
LENS = synth.Distortion.barrel(2.0, SHAPE, center_px=(-60.0, -65.0))


# --------------------------------------------------------------------------- the oracle
def field_map(pose, camera, tilt=(0.0, 0.0)):
    """``(p, p_inv)``: observed px (from the image centre) to pattern um, and back."""
    x_um, y_um, th = pose
    s = camera.pixel_size_um
    a = camera.pixel_aspect
    tx, ty = tilt
    tau = math.hypot(tx, ty)
    if tau > 0:
        k = np.array([tx, ty]) / tau
        m = np.array([-k[1], k[0]])
        tinv = np.outer(k, k) + np.outer(m, m) / math.cos(tau)  # inverse of the projection
    else:
        tinv = np.eye(2)
    c, sn = math.cos(th), math.sin(th)
    rt = np.array([[c, sn], [-sn, c]])
    mm = rt @ tinv @ np.diag([s / math.sqrt(a), s * math.sqrt(a)])  # ideal px -> pattern um
    off = -rt @ np.array([x_um, y_um])
    mi = np.linalg.inv(mm)
    lens = camera.distortion

    def p(xd, yd):
        xd = np.asarray(xd, float)
        yd = np.asarray(yd, float)
        if lens is not None:
            cx, cy = lens.center_px
            dx, dy = xd - cx, yd - cy
            r2 = (dx * dx + dy * dy) / lens.radius_px**2
            f = 1 + lens.k1 * r2 + lens.k2 * r2 * r2
            # the thin prism: r_n rho^2 (s1, s2)
            xd, yd = cx + dx * f + lens.radius_px * r2 * lens.s1, cy + dy * f + lens.radius_px * r2 * lens.s2
        return mm[0, 0] * xd + mm[0, 1] * yd + off[0], mm[1, 0] * xd + mm[1, 1] * yd + off[1]

    def p_inv(u, v):
        u = np.asarray(u, float) - off[0]
        v = np.asarray(v, float) - off[1]
        xu, yu = mi[0, 0] * u + mi[0, 1] * v, mi[1, 0] * u + mi[1, 1] * v
        if lens is None:
            return xu, yu
        if lens.s1 == 0 and lens.s2 == 0:
            return radial_inverse(xu, yu)
        # with a prism: 2-D Newton on the whole map, from the radial inverse
        cx, cy = lens.center_px
        rn = lens.radius_px
        xd, yd = radial_inverse(xu, yu)
        for _ in range(8):
            dx, dy = xd - cx, yd - cy
            r2 = (dx * dx + dy * dy) / rn**2
            f = 1 + lens.k1 * r2 + lens.k2 * r2 * r2
            gx = cx + dx * f + rn * r2 * lens.s1 - xu
            gy = cy + dy * f + rn * r2 * lens.s2 - yu
            df = 2 * (lens.k1 + 2 * lens.k2 * r2) / rn**2
            a = f + df * dx * dx + 2 * lens.s1 * dx / rn
            b = df * dx * dy + 2 * lens.s1 * dy / rn
            c = df * dx * dy + 2 * lens.s2 * dx / rn
            d = f + df * dy * dy + 2 * lens.s2 * dy / rn
            det = a * d - b * c
            xd, yd = xd - (d * gx - b * gy) / det, yd - (a * gy - c * gx) / det
        return xd, yd

    def radial_inverse(xu, yu):
        cx, cy = lens.center_px
        dx, dy = xu - cx, yu - cy
        ru = np.hypot(dx, dy)
        rn = lens.radius_px
        rd = ru.copy()
        for _ in range(30):  # Newton on rd (1 + k1 (rd/rn)^2 + k2 (rd/rn)^4) = ru
            q = (rd / rn) ** 2
            g = rd * (1 + lens.k1 * q + lens.k2 * q * q) - ru
            dg = 1 + 3 * lens.k1 * q + 5 * lens.k2 * q * q
            rd = rd - g / dg
        scale = np.where(ru > 0, rd / np.where(ru > 0, ru, 1.0), 1.0)
        return cx + dx * scale, cy + dy * scale

    return p, p_inv


def _kernel_1d(sig, half):
    """Antiderivative of the normalised box(2 half) * Gaussian(sig) kernel."""
    def big_phi(z):  # antiderivative of Phi(t / sig) in t, times 1
        zz = z / sig
        return sig * (zz * 0.5 * (1 + special.erf(zz / math.sqrt(2))) + np.exp(-0.5 * zz * zz) / math.sqrt(2 * math.pi))

    def anti(t):
        return (big_phi(t + half) - big_phi(t - half)) / (2 * half)

    def dens(t):
        r = 1 / (math.sqrt(2) * sig)
        return 0.5 * (special.erf((t + half) * r) - special.erf((t - half) * r)) / (2 * half)

    return anti, dens


def pixel_value(pattern, maps, x0, y0, sigma_x, sigma_y, side, n_edge=48):
    """Oracle value at observed pixel centre ``(x0, y0)`` (px from the image centre).

    ``maps``: :func:`field_map`'s pair; ``sigma_x, sigma_y``: PSF sigmas along the pixel
    axes, px; ``side``: aperture side, px. Square dots of ``pattern`` (``dot_present``).
    """
    p, p_inv = maps
    P = pattern.period_um
    h = pattern.dot_size_um / 2
    rx = side / 2 + 9.0 * sigma_x
    ry = side / 2 + 9.0 * sigma_y
    anti_x, _ = _kernel_1d(sigma_x, side / 2)
    _, dens_y = _kernel_1d(sigma_y, side / 2)
    bx = x0 + np.array([-rx, rx, rx, -rx, 0, -rx, rx, 0])
    by = y0 + np.array([-ry, -ry, ry, ry, -ry, 0, 0, ry])
    u, v = p(bx, by)
    js = np.arange(math.floor(u.min() / P) - 1, math.ceil(u.max() / P) + 2)
    is_ = np.arange(math.floor(v.min() / P) - 1, math.ceil(v.max() / P) + 2)
    jj, ii = np.meshgrid(js, is_)
    keep = np.asarray(pattern.dot_present(ii, jj), bool)
    jj, ii = jj[keep], ii[keep]
    g, w = np.polynomial.legendre.leggauss(n_edge)
    t = 0.5 * (g + 1)
    w = 0.5 * w
    total = 0.0
    eps = 1e-6
    corners = [(-h, -h), (h, -h), (h, h), (-h, h), (-h, -h)]
    for k in range(4):
        (ua, va), (ub, vb) = corners[k], corners[k + 1]
        # Edge points (dots x nodes) and their observed positions; d(dy)/dt by central differences.
        uu = jj[:, None] * P + ua + (ub - ua) * t[None, :]
        vv = ii[:, None] * P + va + (vb - va) * t[None, :]
        xd, yd = p_inv(uu, vv)
        _, yp = p_inv(uu + (ub - ua) * eps, vv + (vb - va) * eps)
        _, ym = p_inv(uu - (ub - ua) * eps, vv - (vb - va) * eps)
        dy_dt = (yp - ym) / (2 * eps)
        total += float(np.sum(anti_x(xd - x0) * dens_y(yd - y0) * dy_dt * w[None, :]))
    return total


def cosine_pixel_value(pattern, p, x0, y0, sigma_x, sigma_y, side, n=96):
    """Oracle of an infinite raised-cosine lattice: 2-D Gauss-Legendre over the kernel."""
    P = pattern.period_um
    rx = side / 2 + 9.0 * sigma_x
    ry = side / 2 + 9.0 * sigma_y
    _, dx = _kernel_1d(sigma_x, side / 2)
    _, dy = _kernel_1d(sigma_y, side / 2)
    g, w = np.polynomial.legendre.leggauss(n)
    tx, wx = g * rx, w * rx * dx(g * rx)
    ty, wy = g * ry, w * ry * dy(g * ry)
    u, v = p(x0 + tx[None, :], y0 + ty[:, None])
    f = 0.25 * (1 + np.cos(2 * np.pi * u / P)) * (1 + np.cos(2 * np.pi * v / P))
    return float(wy @ f @ wx)


def sharp_pixel_value(pattern, maps, x0, y0, side, n=16):
    """Oracle of sharp square dots (no PSF): the aperture's mean of the dot indicator.

    Green's theorem with the box kernel: along each dot edge mapped to the observed plane,
    ``K(dx) 1[|dy| < side/2] d(dy)``, ``K`` the box's (piecewise linear) antiderivative;
    each edge is split where ``dx`` or ``dy`` crosses ``+-side/2`` (bisection), and each
    smooth piece integrated by Gauss-Legendre nodes.
    """
    p, p_inv = maps
    P = pattern.period_um
    hd = pattern.dot_size_um / 2
    ha = side / 2
    u, v = p(x0 + np.array([-ha, ha, ha, -ha]), y0 + np.array([-ha, -ha, ha, ha]))
    g, w = np.polynomial.legendre.leggauss(n)
    corners = [(-hd, -hd), (hd, -hd), (hd, hd), (-hd, hd), (-hd, -hd)]
    total = 0.0
    for i in range(math.floor(v.min() / P) - 1, math.ceil(v.max() / P) + 2):
        for j in range(math.floor(u.min() / P) - 1, math.ceil(u.max() / P) + 2):
            if not bool(pattern.dot_present(np.array(i), np.array(j))):
                continue
            for k in range(4):
                (ua, va), (ub, vb) = corners[k], corners[k + 1]

                def at(t, ua=ua, va=va, ub=ub, vb=vb, i=i, j=j):
                    xd, yd = p_inv(j * P + ua + (ub - ua) * t, i * P + va + (vb - va) * t)
                    return xd - x0, yd - y0

                ts = np.linspace(0.0, 1.0, 65)
                dx, dy = at(ts)
                cuts = [0.0, 1.0]
                for vals, comp in ((dx, 0), (dy, 1)):
                    for level in (-ha, ha):
                        for m in np.nonzero(np.sign(vals[:-1] - level) * np.sign(vals[1:] - level) < 0)[0]:
                            lo, hi = ts[m], ts[m + 1]
                            for _ in range(40):  # 1e-12 of the edge
                                mid = 0.5 * (lo + hi)
                                if np.sign(at(mid)[comp] - level) == np.sign(at(lo)[comp] - level):
                                    lo = mid
                                else:
                                    hi = mid
                            cuts.append(0.5 * (lo + hi))
                cuts = np.sort(cuts)
                for a_, b_ in itertools.pairwise(cuts):
                    t = a_ + (b_ - a_) * 0.5 * (g + 1)
                    eps = 1e-4 * (b_ - a_)  # central differences: O(eps^2) on nearly straight edges
                    dxt, dyt = at(t)
                    ddy = (at(t + eps)[1] - at(t - eps)[1]) / (2 * eps)
                    kx = np.clip((dxt + ha) / side, 0.0, 1.0)
                    ky = (np.abs(dyt) < ha) / side
                    total += float(np.sum(kx * ky * ddy * w)) * 0.5 * (b_ - a_)
    return total


def _oracle(pattern, pose, cam, tilt, pixels):
    """Oracle values at ``(row, col)`` pixels of ``cam``'s frame."""
    maps = field_map(pose, cam, tilt or (0.0, 0.0))
    h, w = cam.shape
    r = math.sqrt(cam.pixel_aspect)
    sx, sy = cam.psf_sigma_px * r, cam.psf_sigma_px / r  # the PSF is round in object space
    out = []
    for row, col in pixels:
        x0, y0 = col - (w - 1) / 2, row - (h - 1) / 2
        if cam.psf == "none":
            out.append(sharp_pixel_value(pattern, maps, x0, y0, cam.aperture_px))
        elif pattern.profile == "cosine":
            out.append(cosine_pixel_value(pattern, maps[0], x0, y0, sx, sy, cam.aperture_px))
        else:
            out.append(pixel_value(pattern, maps, x0, y0, sx, sy, cam.aperture_px))
    return np.array(out)


def _regions(cam, size=4):
    """Small regions at the corners, edges and centre of the frame (node and mid-cell pixels)."""
    h, w = cam.shape
    starts = [(0, 0), (h - size, w - size), (h - size, 0), (0, w - size), (h // 2 - 2, w // 2 - 2),
              (30, 94), (200, 610), (700, 350)]
    return [(r0, r0 + size, c0, c0 + size) for r0, c0 in starts]


def test_oracle_reproduces_the_exact_rigid_renderer():
    cam = synth.Camera(shape=(40, 48), pixel_size_um=1.0, psf_sigma_um=1.0)
    pose = (-500.3, -700.7, 0.3)
    img = synth.intensity(LAT, pose, cam)
    pix = [(0, 0), (5, 7), (20, 30), (39, 47)]
    err = np.abs(_oracle(LAT, pose, cam, None, pix) - img[tuple(np.array(pix).T)])
    assert err.max() < 2e-8, err  # measured 4e-9 (synth's renderer is exact to 1e-10)


# Measured maxima over these pixels (sigma 1 px, 1 um pixels, 9 um period): waves
# 5e-6, line sums 8e-5 (kernel Jacobian interpolated bilinearly between nodes 64 and
# 128 px apart: (L^2/8)|J''| ~ 8e-5 relative at 128 px, J'' = 6 k1 / r_n^2); the rest
# is the kernel's curvature term |H| (1/12 + sigma^2) / 2 ~ 2e-5 px at the corners.
@pytest.mark.parametrize("pattern, tol", [(COSINE, 2e-5), (LAT, 2e-5), (CODED, 2e-4)], ids=["cosine", "square", "coded"])
@pytest.mark.parametrize("case", ["lens", "lens+tilt+aspect", "lens+prism"])
def test_render_through_a_lens_matches_the_bruteforce_oracle(pattern, tol, case):
    extra = {"pixel_aspect": 1.003} if case == "lens+tilt+aspect" else {}
    tilt = (0.05, -0.03) if case == "lens+tilt+aspect" else None
    # the prism of about the size measured on the shared real image (docs/lens.md)
    lens = dataclasses.replace(LENS, s1=-0.001, s2=0.002) if case == "lens+prism" else LENS
    cam = synth.Camera(shape=SHAPE, pixel_size_um=1.0, psf_sigma_um=1.0, distortion=lens, **extra)
    pose = (-500.3, -700.7, 0.3)
    worst = 0.0
    for r0, r1, c0, c1 in _regions(cam):
        img = synth.Scene([(pattern, pose, (r0, r1, c0, c1))], cam, tilt=tilt).intensity()[r0:r1, c0:c1]
        pix = [(r, c) for r in range(r0, r1, 3) for c in range(c0, c1, 3)]
        ref = _oracle(pattern, pose, cam, tilt, pix)
        got = np.array([img[r - r0, c - c0] for r, c in pix])
        worst = max(worst, float(np.abs(got - ref).max()))
    assert worst < tol, worst


@pytest.mark.parametrize("pattern, ideal", [(LAT, False), (CODED, False), (COSINE, False), (CODED, True)],
                         ids=["square", "coded", "cosine", "sharp"])
def test_affine_fields_render_exactly(pattern, ideal):
    # A tilt and non-square pixels make one affine map: every method is then exact (the
    # oracle itself agrees with the rigid renderer to 4e-9). Strong values, so that the
    # PSF's anisotropy in pixels (round in object space) matters.
    kw = {"shape": (40, 48), "pixel_size_um": 0.9, "pixel_aspect": 1.2, "fill_factor": 0.8}
    cam = synth.Camera.ideal(**kw) if ideal else synth.Camera(psf_sigma_um=1.1, **kw)
    pose, tilt = (-500.3, -700.7, 0.3), (0.3, -0.2)
    img = synth.intensity(pattern, pose, cam, tilt=tilt)
    pix = [(0, 0), (5, 7), (20, 30), (39, 47)]
    err = np.abs(_oracle(pattern, pose, cam, tilt, pix) - img[tuple(np.array(pix).T)])
    assert err.max() < 2e-8, err  # measured 4e-9


def test_sharp_dots_through_a_lens_match_the_oracle():
    # Without a PSF each pixel's aperture meets the dots mapped by its own Jacobian: exact
    # for an affine field; through the lens a dot edge bends by |H| (a/2)^2 / 2 < 1e-5 px
    # within one pixel (H ~ 3e-5 px/px^2 at the corners).
    cam = synth.Camera.ideal(shape=SHAPE, pixel_size_um=1.0, fill_factor=0.6, distortion=LENS)
    pose, tilt = (-500.3, -700.7, 0.3), (0.05, -0.03)
    worst = 0.0
    for r0, r1, c0, c1 in _regions(cam, size=2):
        img = synth.Scene([(CODED, pose, (r0, r1, c0, c1))], cam, tilt=tilt).intensity()[r0:r1, c0:c1]
        pix = [(r, c) for r in range(r0, r1) for c in range(c0, c1)]
        ref = _oracle(CODED, pose, cam, tilt, pix)
        worst = max(worst, float(np.abs(np.array([img[r - r0, c - c0] for r, c in pix]) - ref).max()))
    assert worst < 1e-5, worst


def test_oracle_of_sharp_dots_reproduces_the_exact_rigid_renderer():
    cam = synth.Camera.ideal(shape=(24, 32), pixel_size_um=1.3)
    pose = (-150.3, -170.2, 0.4)
    img = synth.intensity(CODED, pose, cam)
    pix = [(r, c) for r in range(0, 24, 5) for c in range(0, 32, 5)]
    err = np.abs(_oracle(CODED, pose, cam, None, pix) - img[tuple(np.array(pix).T)])
    assert err.max() < 1e-9, err


# --------------------------------------------------------------------------- every path
CAMERAS = {
    "gaussian": synth.Camera(shape=(48, 64), pixel_size_um=0.8),
    "airy": synth.Camera(shape=(40, 48), pixel_size_um=0.5, psf="airy"),
    "fill": synth.Camera(shape=(48, 40), pixel_size_um=0.6, fill_factor=0.7, psf_sigma_um=0.9),
    "none": synth.Camera.ideal(shape=(40, 48), pixel_size_um=1.0),
}
PATTERNS = {"square": LAT, "cosine": COSINE, "coded": CODED,
            "finite-cosine": phasepose.PeriodicPattern(9.0, n_rows=12, n_cols=15, profile="cosine")}


@pytest.mark.parametrize("cam_name, pat_name", [(c, p) for c in CAMERAS for p in PATTERNS
                                                 if (c, p) != ("airy", "finite-cosine")])  # airy: coded suffices
def test_a_vanishing_tilt_renders_as_the_rigid_pose(cam_name, pat_name):
    # The non-rigid paths (per-tile plane waves, tiled line sums, Airy refiltering,
    # aperture quadrature) against the rigid renderer (exact to ~1e-10): a tilt of 1e-9
    # rad changes the image by < 1e-9.
    cam, pattern = CAMERAS[cam_name], PATTERNS[pat_name]
    pose = (-50.1, -40.2, 0.05) if pat_name.startswith("finite") else (1.0, -2.0, 0.05)
    rigid = synth.intensity(pattern, pose, cam)
    tilted = synth.intensity(pattern, pose, cam, tilt=(1e-9, 0.0))
    assert np.abs(tilted - rigid).max() < 1e-9


def test_plane_waves_and_line_sums_agree_through_a_lens(monkeypatch):
    # Two independent methods on the same distorted view of a square lattice: the plane
    # waves, and the line sums (which every lattice takes beyond WAVE_MAX_ORDER). A corner
    # region of the benchmark frame, where the lens bends the lattice most.
    cam = synth.Camera(shape=SHAPE, pixel_size_um=1.0, psf_sigma_um=1.2, distortion=LENS)
    pose, tilt, region = (-400.2, -300.3, 0.2), (0.02, 0.01), (0, 150, 0, 140)
    a = synth.Scene([(LAT, pose, region)], cam, tilt=tilt).intensity()
    monkeypatch.setattr("synth._warp.WAVE_MAX_ORDER", 0)
    b = synth.Scene([(LAT, pose, region)], cam, tilt=tilt).intensity()
    # Both interpolate the kernel's Jacobian between nodes 64 and 128 px apart:
    # (L^2/8)|J''| with J'' = 6 k1 / r_n^2 is 8e-5 relative at 128 px; measured 5e-5.
    assert np.abs(a - b).max() < 1e-4
    assert np.abs(a - b).max() > 0  # two methods, not one code path


def test_regions_of_a_distorted_frame_are_the_whole_frame_render():
    cam = synth.Camera(shape=(96, 160), pixel_size_um=0.6, distortion=synth.Distortion(k1=0.02, center_px=(8, -4)))
    tilt = (0.03, 0.0)
    left, right = (0, 96, 0, 80), (10, 90, 80, 160)
    p_left, p_right = (1.0, 2.0, 0.3), (-20000.0, -15000.0, -2.0)
    scene = synth.Scene([(LAT, p_left, left), (CODED, p_right, right)], cam, tilt=tilt)
    optical = scene.intensity()
    for pattern, pose, (r0, r1, c0, c1) in ((LAT, p_left, left), (CODED, p_right, right)):
        alone = synth.intensity(pattern, pose, cam, tilt=tilt)
        np.testing.assert_allclose(optical[r0:r1, c0:c1], alone[r0:r1, c0:c1], rtol=0, atol=1e-9)
    truth = scene.local_poses((0.5, 0.0, 0.01))[1]
    alone = synth.local_pose(synth.apply_drift(p_right, (0.5, 0.0, 0.01)), cam, tilt=tilt)
    assert (truth.center_um, truth.theta_rad, truth.pixel_size_um) == (alone.center_um, alone.theta_rad,
                                                                       alone.pixel_size_um)
    np.testing.assert_array_equal(truth.jacobian, alone.jacobian)


# --------------------------------------------------------------------------- the truth
def _rot(t):
    return np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])


def test_local_pose_of_a_rigid_field_is_the_pose():
    cam = synth.Camera(shape=(64, 80), pixel_size_um=0.37)
    for pose in [(1.0, 2.0, 0.3), (-41250.0, -17500.0, 2.9), (3.0, -4.0, -3.0)]:
        lp = synth.local_pose(pose, cam)
        c = -_rot(pose[2]).T @ np.array(pose[:2])  # docs/conventions.md, "The centre point"
        assert lp.center_um == (c[0], c[1]) or np.allclose(lp.center_um, c, rtol=0, atol=1e-12)
        assert lp.theta_rad == pytest.approx(math.remainder(pose[2], 2 * math.pi), abs=1e-15)
        assert lp.pixel_size_um == 0.37
        np.testing.assert_allclose(lp.jacobian, 0.37 * _rot(pose[2]).T, rtol=0, atol=1e-15)
        # The polar-decomposition formula gives the same angle (the rigid sign check).
        j = lp.jacobian
        assert math.atan2(j[0, 1] - j[1, 0], j[0, 0] + j[1, 1]) == pytest.approx(lp.theta_rad, abs=1e-14)


@pytest.mark.parametrize("tilt", [(0.07, 0.0), (0.0, -0.05), (0.04, 0.03)])
def test_a_tilt_stretches_without_turning(tilt):
    cam = synth.Camera(shape=(64, 80), pixel_size_um=0.5)
    pose = (10.0, -3.0, 0.4)
    lp = synth.local_pose(pose, cam, tilt=tilt)
    tau = math.hypot(*tilt)
    sv = np.linalg.svd(lp.jacobian, compute_uv=False)
    assert sv[1] / sv[0] == pytest.approx(math.cos(tau), rel=1e-14)
    assert sv[1] == pytest.approx(0.5, rel=1e-14)  # along the tilt axis nothing is foreshortened
    assert lp.theta_rad == pytest.approx(0.4, abs=1e-14)  # a symmetric stretch does not turn
    assert lp.pixel_size_um == pytest.approx(0.5 / math.sqrt(math.cos(tau)), rel=1e-14)
    assert lp.tilt_rad == pytest.approx(tau, rel=1e-9)
    assert lp.center_um == pytest.approx(synth.local_pose(pose, cam).center_um, abs=1e-12)
    # Orthographic: +tilt and -tilt project alike.
    np.testing.assert_array_equal(synth.tilt_projection(tilt), synth.tilt_projection((-tilt[0], -tilt[1])))
    # The tilt axis is the direction of the smaller singular value of the stretch.
    _w, v = np.linalg.eigh(lp.stretch)
    axis = np.array(tilt) / tau
    assert abs(abs(v[:, 0] @ (_rot(0.0) @ axis))) == pytest.approx(1.0, abs=1e-12)


def test_non_square_pixels_are_a_symmetric_stretch():
    cam = synth.Camera(shape=(64, 80), pixel_size_um=0.5, pixel_aspect=1.02)
    lp = synth.local_pose((0.0, 0.0, 0.25), cam)
    assert lp.theta_rad == pytest.approx(0.25, abs=1e-14)
    assert lp.pixel_size_um == pytest.approx(0.5, rel=1e-14)  # the geometric-mean pitch
    np.testing.assert_allclose(lp.stretch, np.diag([0.5 / math.sqrt(1.02), 0.5 * math.sqrt(1.02)]), atol=1e-15)


def test_local_pose_through_an_off_centre_lens_against_the_oracle_map():
    cam = synth.Camera(shape=SHAPE, pixel_size_um=0.8, distortion=LENS, pixel_aspect=0.997)
    pose, tilt = (-3000.0, 1200.0, 2.2), (0.02, -0.01)
    lp = synth.local_pose(pose, cam, tilt=tilt)
    p, _ = field_map(pose, cam, tilt)
    assert lp.center_um == pytest.approx(tuple(float(v) for v in p(0.0, 0.0)), abs=1e-9)
    # The lens moves the centre: its ideal position is c (1 - f), |c| k1 (|c| / r_n)^2 =
    # 4.6e-3 px here (0.8 um pixels, a tilt and aspect of a few 1e-3 change it a little).
    shift = np.hypot(*np.subtract(lp.center_um, synth.local_pose(pose, cam.replace(distortion=None),
                                                                    tilt=tilt).center_um))
    c = math.hypot(*LENS.center_px)
    assert shift == pytest.approx(0.8 * c * LENS.k1 * (c / LENS.radius_px) ** 2, rel=0.01)
    h = 1e-3  # central differences of the oracle's map: error ~ h^2 |p'''| < 1e-12
    num = np.column_stack([(np.array(p(h, 0.0)) - np.array(p(-h, 0.0))) / (2 * h),
                           (np.array(p(0.0, h)) - np.array(p(0.0, -h))) / (2 * h)])
    np.testing.assert_allclose(lp.jacobian, num, rtol=0, atol=1e-9)
    j = num
    assert lp.theta_rad == pytest.approx(math.atan2(j[0, 1] - j[1, 0], j[0, 0] + j[1, 1]), abs=1e-9)
    assert lp.pixel_size_um == pytest.approx(math.sqrt(np.linalg.det(j)), rel=1e-9)


# --------------------------------------------------------------------------- the lens model
def test_distortion_map_and_jacobian():
    lens = synth.Distortion(k1=0.003, k2=-0.001, center_px=(-60.0, -65.0), radius_px=667.0)
    x = np.array([[400.0, -300.0], [-60.0, -65.0], [0.0, 0.0]])
    d = x - [-60.0, -65.0]
    rho2 = (d**2).sum(axis=1) / 667.0**2
    expected = [-60.0, -65.0] + d * (1 + 0.003 * rho2 - 0.001 * rho2**2)[:, None]
    np.testing.assert_allclose(lens.undistort(x), expected, rtol=0, atol=1e-12)
    assert lens.undistort(x).shape == (3, 2) and lens.undistort(x[0]).shape == (2,)
    h = 1e-4
    for pt in x:
        num = np.column_stack([(lens.undistort(pt + [h, 0]) - lens.undistort(pt - [h, 0])) / (2 * h),
                               (lens.undistort(pt + [0, h]) - lens.undistort(pt - [0, h])) / (2 * h)])
        np.testing.assert_allclose(lens.jacobian(pt), num, rtol=0, atol=1e-9)
    # k1 > 0 is barrel: a corner at r_n seen k1 * r_n px closer to the centre than it is.
    centred = synth.Distortion.barrel(2.0, SHAPE)
    r_n = 0.5 * math.hypot(1024, 856)
    assert centred.k1 == pytest.approx(2.0 / r_n) and centred.radius_px == r_n
    assert centred.undistort([r_n, 0.0])[0] - r_n == pytest.approx(2.0, rel=1e-12)


def test_prism_map_and_jacobian():
    lens = synth.Distortion(k1=-0.02, center_px=(-55.0, -81.0), radius_px=667.0, s1=-0.001, s2=0.002)
    x = np.array([[400.0, -300.0], [-55.0, -81.0], [0.0, 0.0], [-500.0, 420.0]])
    d = x - [-55.0, -81.0]
    rho2 = (d**2).sum(axis=1) / 667.0**2
    expected = [-55.0, -81.0] + d * (1 - 0.02 * rho2)[:, None] + 667.0 * rho2[:, None] * [-0.001, 0.002]
    np.testing.assert_allclose(lens.undistort(x), expected, rtol=0, atol=1e-12)
    # a point at rho = 1 moves by r_n (s1, s2), the same way everywhere
    at_rn = synth.Distortion(radius_px=667.0, s1=-0.001, s2=0.002)
    for direction in ([1.0, 0.0], [0.0, -1.0], [0.6, 0.8]):
        x0 = 667.0 * np.array(direction)
        np.testing.assert_allclose(at_rn.undistort(x0) - x0, [-0.667, 1.334], rtol=0, atol=1e-12)
    h = 1e-4
    for pt in x:
        num = np.column_stack([(lens.undistort(pt + [h, 0]) - lens.undistort(pt - [h, 0])) / (2 * h),
                               (lens.undistort(pt + [0, h]) - lens.undistort(pt - [0, h])) / (2 * h)])
        np.testing.assert_allclose(lens.jacobian(pt), num, rtol=0, atol=1e-9)
    assert synth.Distortion.from_dict(lens.to_dict()) == lens
    assert "s1" not in synth.Distortion(k1=0.003).to_dict()  # no prism: the file is as without one


def test_camera_resolves_and_records_the_distortion():
    cam = synth.Camera(shape=(856, 1024), distortion=synth.Distortion(k1=0.003))
    assert cam.distortion.radius_px == 0.5 * math.hypot(1024, 856)
    # A crop keeps the resolved radius: the lens does not change with the frame.
    assert cam.replace(shape=(256, 256)).distortion.radius_px == cam.distortion.radius_px
    d = json.loads(json.dumps(cam.to_dict()))
    assert d["distortion"] == {"k1": 0.003, "k2": 0.0, "center_px": [0.0, 0.0], "radius_px": cam.distortion.radius_px}
    assert synth.Camera(**d) == cam
    assert synth.Distortion.from_dict(d["distortion"]) == cam.distortion
    assert synth.Camera().to_dict()["distortion"] is None and synth.Camera().pixel_aspect == 1.0


@pytest.mark.parametrize("kwargs, match", [
    ({"k1": float("nan")}, "k1 must be a finite"),
    ({"k2": 50.0}, "k2 must be a finite number in"),
    ({"radius_px": -3.0}, "radius_px must be > 0"),
    ({"center_px": (1.0,)}, "center_px must be two numbers"),
    ({"s1": 0.05, "s2": 0.05}, r"prism \(s1, s2\) .* must have \|s\| < 0.06"),
    ({"s2": 0.1}, "s2 must be a finite number in"),
])
def test_bad_distortion(kwargs, match):
    with pytest.raises(ValueError, match=match):
        synth.Distortion(**kwargs)


def test_bad_field_inputs_name_the_problem():
    with pytest.raises(ValueError, match="folds the image over"):
        synth.Camera(shape=(64, 64), distortion=synth.Distortion(k1=-0.5))
    with pytest.raises(ValueError, match="radius_px is not set"):
        synth.Distortion(k1=0.01).undistort([1.0, 2.0])
    with pytest.raises(ValueError, match="unknown distortion key"):
        synth.Distortion.from_dict({"k3": 1.0})
    with pytest.raises(ValueError, match="pixel_aspect must be in"):
        synth.Camera(pixel_aspect=3.0)
    with pytest.raises(ValueError, match="tilt must be at most"):
        synth.intensity(LAT, (0, 0, 0), synth.Camera(shape=(16, 16)), tilt=(1.5, 0.0))
    with pytest.raises(ValueError, match="tilt must be two numbers"):
        synth.render(LAT, (0, 0, 0), synth.Camera(shape=(16, 16)), tilt=0.1)


def test_cli_renders_through_a_lens_and_a_tilt(tmp_path, capsys):
    out = tmp_path / "lens.npy"
    assert cli.main(["render", "-o", str(out), "--shape", "32,40", "--no-noise", "--distortion-k1", "0.01",
                     "--distortion-center=-3,2", "--tilt", "0.05,0"]) == 0
    cam = synth.Camera(shape=(32, 40), distortion=synth.Distortion(k1=0.01, center_px=(-3.0, 2.0)))
    pose = (-CODED.size_um / 2, -CODED.size_um / 2, 0.0)  # the default: the target's centre in view
    assert np.array_equal(np.load(out), synth.render(CODED, pose, cam, noise=False, tilt=(0.05, 0.0)))
    capsys.readouterr()
    assert cli.main(["render", "-o", str(out), "--distortion-k1", "50"]) == 2
    assert capsys.readouterr().err.startswith("synth: error: --distortion-k1 must be")
    assert cli.main(["render", "-o", str(out), "--tilt", "2,0"]) == 2
    assert capsys.readouterr().err.startswith("synth: error: --tilt must be at most")
    with pytest.raises(SystemExit):
        cli.main(["render", "-o", str(out), "--tilt", "0.1"])
    assert "--tilt must be TX,TY in rad" in capsys.readouterr().err
