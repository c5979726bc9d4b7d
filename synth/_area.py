"""Exact rendering of sharp square dots (no PSF): the area of aperture-dot overlaps.

Without a PSF the Fourier series of square dots converges too slowly to be useful, but
the pixel value has a closed form: the area of the intersection of the pixel's square
aperture (axis-aligned in the camera frame, side ``a``) with each present dot (a square
of side ``d``, axis-aligned in the pattern frame), divided by ``a^2``.

Per pixel and dot, with ``x, y`` the offsets inside the aperture, the dot is
``u1 <= uc + c x + s y <= u2`` and ``v1 <= vc - s x + c y <= v2``: for fixed ``y`` the
covered ``x`` form one interval whose ends are the max/min of six linear functions of
``y``. Its length is piecewise linear in ``y`` with breakpoints where two of those lines
cross, so integrating exactly needs only the midpoint of each piece between sorted
breakpoints. Pixels whose aperture lies wholly inside a dot or far from every dot are set
directly. The result is exact to rounding (about 1e-15), for any rotation.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["square_dots_intensity", "overlap_fraction", "true_indices"]

#: Below this |sin theta'| the slanted dot edges are treated as parallel to the aperture's
#: (the edge moves by less than 1e-12 px over the aperture).
SIN_EPS = 1e-12


def overlap_fraction(uc, vc, u1, u2, v1, v2, c: float, s: float, a: float) -> np.ndarray:
    """Fraction of the square aperture ``[-a/2, a/2]^2`` (camera offsets) inside a dot.

    ``(uc, vc)``: pattern coordinates of the aperture centre; the dot is
    ``[u1, u2] x [v1, v2]`` (pattern frame); ``c, s`` the cosine and sine of the rotation
    with ``c > 0``. Arrays broadcast; all lengths in pixels.
    """
    uc, vc, u1, u2, v1, v2 = np.broadcast_arrays(*(np.asarray(t, dtype=float) for t in (uc, vc, u1, u2, v1, v2)))
    h = a / 2.0
    n = uc.size
    shape = uc.shape
    uc, vc, u1, u2, v1, v2 = (t.reshape(n) for t in (uc, vc, u1, u2, v1, v2))
    # x-bounds as lines x = alpha + beta * y.
    lines_lo = [(np.full(n, -h), 0.0), ((u1 - uc) / c, -s / c)]
    lines_hi = [(np.full(n, h), 0.0), ((u2 - uc) / c, -s / c)]
    ybreak = [np.full(n, -h), np.full(n, h)]
    flat = abs(s) < SIN_EPS
    if flat:
        # v-constraint does not depend on x: y in [(v1 - vc)/c, (v2 - vc)/c].
        y_lo = (v1 - vc) / c
        y_hi = (v2 - vc) / c
        ybreak += [y_lo, y_hi]
    else:
        a1, a2 = (vc - v2) / s, (vc - v1) / s  # -s x + c y + vc in [v1, v2]  <=>  x in ...
        if s > 0:
            lines_lo.append((a1, c / s))
            lines_hi.append((a2, c / s))
        else:
            lines_lo.append((a2, c / s))
            lines_hi.append((a1, c / s))
    all_lines = lines_lo + lines_hi
    for i in range(len(all_lines)):
        for j in range(i + 1, len(all_lines)):
            (ai, bi), (aj, bj) = all_lines[i], all_lines[j]
            if bi == bj:
                continue
            ybreak.append((aj - ai) / (bi - bj))
    yb = np.clip(np.stack(ybreak, axis=1), -h, h)
    yb.sort(axis=1)
    mid = 0.5 * (yb[:, 1:] + yb[:, :-1])
    dy = yb[:, 1:] - yb[:, :-1]
    lo = np.maximum.reduce([al[:, None] + be * mid for al, be in lines_lo])
    hi = np.minimum.reduce([al[:, None] + be * mid for al, be in lines_hi])
    length = np.clip(hi - lo, 0.0, None)
    if flat:
        length = np.where((mid >= y_lo[:, None]) & (mid <= y_hi[:, None]), length, 0.0)
    return ((length * dy).sum(axis=1) / (a * a)).reshape(shape)


def square_dots_intensity(pattern, pose, camera) -> np.ndarray:
    """Pixel-averaged intensity of sharp square dots (no PSF), exact.

    Works for every pattern kind: dot presence comes from ``pattern.dot_present``.
    """
    x_um, y_um, theta = pose
    px = camera.pixel_size_um
    p = pattern.period_um / px
    d = pattern.dot_size_um / px
    a = camera.aperture_px
    # Quarter turns leave a square aperture unchanged: theta' in [-pi/4, pi/4], c > 0; the
    # lattice indices rotate with them.
    q = int(np.round(theta / (np.pi / 2))) % 4
    th = theta - q * (np.pi / 2)
    c, s = math.cos(th), math.sin(th)
    h_img, w_img = camera.shape
    X = (np.arange(w_img) - (w_img - 1) / 2.0) - x_um / px
    Y = (np.arange(h_img) - (h_img - 1) / 2.0) - y_um / px
    # Primed pattern coordinates of the pixel centres.
    up = c * X[None, :] + s * Y[:, None]
    vp = -s * X[None, :] + c * Y[:, None]
    # Lattice site (j', i') nearest to each centre in the primed frame; sites map to the
    # true indices by the quarter turn p = R(-q pi/2) p'.
    jp0 = np.rint(up / p).astype(np.int64)
    ip0 = np.rint(vp / p).astype(np.int64)
    rho = a / math.sqrt(2.0)  # aperture fits in a disc of this radius
    out = np.zeros((h_img, w_img))
    reach = 1 if (p - d) <= 2 * rho else 0
    for di in range(-reach, reach + 1):
        for dj in range(-reach, reach + 1):
            jp = jp0 + dj
            ip = ip0 + di
            ur = up - jp * p
            vr = vp - ip * p
            i, j = true_indices(q, ip, jp)
            present = pattern.dot_present(i, j)
            inside = present & (np.abs(ur) <= d / 2 - rho) & (np.abs(vr) <= d / 2 - rho)
            touch = present & ~inside & (np.abs(ur) < d / 2 + rho) & (np.abs(vr) < d / 2 + rho)
            out[inside] += 1.0
            if touch.any():
                out[touch] += overlap_fraction(ur[touch], vr[touch], -d / 2, d / 2, -d / 2, d / 2, c, s, a)
    return out


def true_indices(q: int, ip, jp):
    """Lattice indices ``(i, j)`` of the primed site ``(i', j')`` after ``q`` quarter turns.

    ``p = R(-q pi/2) p'`` with ``p = (u, v) = (j P, i P)``:
    q=0: (u, v) = (u', v'); q=1: (v', -u'); q=2: (-u', -v'); q=3: (-v', u').
    """
    if q == 0:
        return ip, jp
    if q == 1:
        return -jp, ip
    if q == 2:
        return -ip, -jp
    return jp, -ip
