"""Renders of a dot lattice through a lens and an affine map, with the exact truth (a test oracle).

Every pixel centre ``x_d`` (px from the image centre) is mapped to the ideal position
``x_u = c + (x_d - c)(1 + k1 rho^2 + k2 rho^4) + r_n rho^2 (s1, s2)`` (docs/lens.md: the
radial terms and a thin prism), then to
the pattern point ``p = p0 + s R(theta)^T (I + E) x_u`` (``E`` a symmetric strain: shear
and anisotropic scale), where the pattern is evaluated analytically: square dots of side
``a`` blurred by a Gaussian of ``blur_um``, each present or not as the pattern says
(``pattern.dot_present``). The pattern is point-sampled at the pixel centres (the blur keeps
it band-limited enough). The truth is what docs/method.md reports: the pattern point at the
raw image centre and the polar decomposition of the full Jacobian there.

Used by tests/test_lens.py, tests/test_calibration.py and examples/benchmark_lens.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.special import erf


@dataclass
class Field:
    """The map from raw pixels to the pattern (module docstring). Lengths um, px; angles rad."""

    center_um: tuple[float, float]  # the pattern point at the IDEAL origin x_u = 0
    theta: float
    pixel_um: float
    strain: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))  # symmetric E
    k1: float = 0.0
    k2: float = 0.0
    lens_center_px: tuple[float, float] = (0.0, 0.0)
    radius_px: float | None = None
    prism: tuple[float, float] = (0.0, 0.0)  # (s1, s2)
    # Brown's decentring (p1, p2), about the distortion centre in units of r_n (not in the
    # model of phasepose: with k2 = 0 it is a shift of the centre, docs/lens.md)
    decentring: tuple[float, float] = (0.0, 0.0)

    def radius(self, shape) -> float:
        return self.radius_px if self.radius_px is not None else 0.5 * math.hypot(shape[0], shape[1])

    def undistort(self, x_d, shape):
        c = np.asarray(self.lens_center_px, float)
        d = np.asarray(x_d, float) - c
        rn = self.radius(shape)
        r2 = np.sum(d * d, axis=-1, keepdims=True) / rn**2
        out = c + d * (1 + self.k1 * r2 + self.k2 * r2 * r2) + rn * r2 * np.asarray(self.prism, float)
        p1, p2 = self.decentring
        if p1 or p2:
            u, v = d[..., 0] / rn, d[..., 1] / rn
            out = out + rn * np.stack([p1 * (3 * u * u + v * v) + 2 * p2 * u * v,
                                       2 * p1 * u * v + p2 * (u * u + 3 * v * v)], axis=-1)
        return out

    def affine(self) -> np.ndarray:
        """``dp / dx_u``, um/px."""
        c, s = math.cos(self.theta), math.sin(self.theta)
        Rt = np.array([[c, s], [-s, c]])
        return self.pixel_um * Rt @ (np.eye(2) + np.asarray(self.strain, float))

    def pattern_points(self, x_d, shape):
        return np.asarray(self.center_um, float) + self.undistort(x_d, shape) @ self.affine().T

    def truth(self, shape):
        """``(center_um, theta_rad, pixel_size_um, J)`` at the raw image centre."""
        h = 1e-4
        p0 = self.pattern_points(np.zeros(2), shape)
        J = np.empty((2, 2))
        for k in range(2):
            e = np.zeros(2)
            e[k] = h
            J[:, k] = (self.pattern_points(e, shape) - self.pattern_points(-e, shape)) / (2 * h)
        theta = math.atan2(J[0, 1] - J[1, 0], J[0, 0] + J[1, 1])
        return p0, theta, math.sqrt(np.linalg.det(J)), J


def strain(shear: float = 0.0, aniso: float = 0.0, angle: float = 0.0) -> np.ndarray:
    """A symmetric strain: ``shear`` (off-diagonal) and ``aniso`` (scale of x over y, +-aniso/2),
    turned by ``angle`` rad."""
    E = np.array([[aniso / 2, shear / 2], [shear / 2, -aniso / 2]])
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, -s], [s, c]])
    return R @ E @ R.T


def _profile(t, a, blur):
    if blur <= 0:
        return (np.abs(t) <= a / 2).astype(float)
    k = 1.0 / (math.sqrt(2.0) * blur)
    return 0.5 * (erf((t + a / 2) * k) - erf((t - a / 2) * k))


def render(pattern, fld: Field, shape, *, blur_um: float | None = None, background: float = 600.0,
           contrast: float = 2400.0, noise: float = 0.0, rng=None, block: int = 128) -> np.ndarray:
    """The image (float64, grey levels) of ``pattern`` seen through ``fld``.

    ``blur_um`` defaults to 0.6 px. ``noise``: rms of white Gaussian noise added, grey levels.
    """
    H, W = shape
    P = pattern.period_um
    a = pattern.dot_size_um
    blur = 0.6 * fld.pixel_um if blur_um is None else blur_um
    out = np.empty((H, W))
    xs = np.arange(W) - (W - 1) / 2
    for r0 in range(0, H, block):
        ys = np.arange(r0, min(H, r0 + block)) - (H - 1) / 2
        X, Y = np.meshgrid(xs, ys)
        p = fld.pattern_points(np.stack([X, Y], axis=-1), shape)
        u, v = p[..., 0], p[..., 1]
        j0, i0 = np.round(u / P).astype(np.int64), np.round(v / P).astype(np.int64)
        acc = np.zeros(u.shape)
        for di in (-1, 0, 1):
            fv = _profile(v - (i0 + di) * P, a, blur)
            for dj in (-1, 0, 1):
                present = pattern.dot_present(i0 + di, j0 + dj)
                acc += present * fv * _profile(u - (j0 + dj) * P, a, blur)
        out[r0:r0 + len(ys)] = background + contrast * acc
    if noise > 0:
        out += np.random.default_rng(rng).normal(0.0, noise, out.shape)
    return out


def lens_for_corner_shift(shift_px: float, shape, lens_center_px=(0.0, 0.0)) -> float:
    """``k1`` that moves the farthest corner of ``shape`` by ``shift_px`` (k2 = 0)."""
    H, W = shape
    rn = 0.5 * math.hypot(H, W)
    c = np.asarray(lens_center_px, float)
    corners = np.array([[sx * (W - 1) / 2, sy * (H - 1) / 2] for sx in (-1, 1) for sy in (-1, 1)])
    r = np.max(np.hypot(*(corners - c).T))
    return shift_px / (r * (r / rn) ** 2)
