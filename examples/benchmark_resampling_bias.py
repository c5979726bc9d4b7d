"""The pose through an exact calibration: the bias of the resampling kernel.

Noise-free renders (``examples/lens_render.py``: point-sampled dots, 9 px per period,
pixel 1 um, 856 x 1024 px) through a known lens, measured with ``phasepose.measure(...,
calibration=cal)`` where ``cal`` is the true lens: whatever error is left comes from the
resampling and the fit, not from the calibration. Fields: k1 = 1e-3 about the image centre
plus a thin prism (s1, 0), and barrel lenses moving the corners by 2 px, centred and 100 px
off; the target at 0 and 0.2 rad.

Two kernels (docs/lens.md, "Resampling"): the one used (the doubled grid read by a cubic
B-spline, as four bilinear interpolations) and, for comparison,
bilinear interpolation of the doubled grid alone (whose phase error depends on the
sub-pixel fraction, ``-(theta^3 / 6) f (1 - f)(1 - 2 f)``). Each row: the centre point's
error (nm, = 1e-3 px), the local rotation's (urad) and the scale's, and the sigmas the
measurement states; then the time of one resampling over one float32 ``rfft2`` of the image
(single thread, interleaved medians).

With ``--harmonics N`` the renders are replaced by sums of the lattice's harmonics up to
the order N along each axis (the square dots' Fourier coefficients times the Gaussian
blur's), sampled at the pixel centres: band-limited for N <= 4 at 9 px per period, aliased
beyond (the fifth harmonic at 3.5 rad/px, the seventh at 4.9 rad/px, which falls on the
second's frequency).

Run: python examples/benchmark_resampling_bias.py [--blur PX] [--harmonics N] [--reps N]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import scipy.fft as sfft

sys.path.insert(0, str(Path(__file__).resolve().parent))
import lens_render as lr

import phasepose
from phasepose import _lens
from phasepose._resample import Resampler, upsample2

SHAPE = (856, 1024)
PATTERN = phasepose.PeriodicPattern(period_um=9.0)


def bilinear_doubled(rs: Resampler, img32):
    """The comparison kernel: the doubled grid read by one bilinear interpolation."""
    return cv2.remap(upsample2(np.ascontiguousarray(img32, np.float32)), *rs.maps, cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


def fields():
    for theta in (0.0, 0.2):
        for s1 in (0.0, 2.5e-4, 5e-4, 1e-3, 2e-3):
            yield f"k1 1e-3, prism s1 {s1:.1e}", lr.Field(center_um=(4.0, 3.0), theta=theta, pixel_um=1.0, k1=1e-3,
                                                         prism=(s1, 0.0))
        for lc in ((0.0, 0.0), (60.0, -80.0)):
            k1 = lr.lens_for_corner_shift(2.0, SHAPE, lc)
            yield f"barrel 2 px about {lc}", lr.Field(center_um=(4.0, 3.0), theta=theta, pixel_um=1.0, k1=k1,
                                                      lens_center_px=lc)


def harmonic_render(fld, order: int, blur_px: float | None):
    """The pattern as a sum of its harmonics up to ``order`` along each axis, through ``fld``."""
    H, W = SHAPE
    P, a = PATTERN.period_um, PATTERN.dot_size_um
    blur = 0.6 * fld.pixel_um if blur_px is None else blur_px
    X, Y = np.meshgrid(np.arange(W) - (W - 1) / 2, np.arange(H) - (H - 1) / 2)
    p = fld.pattern_points(np.stack([X, Y], axis=-1), SHAPE) * (2.0 * np.pi / P)

    def coefficient(n):  # of a square dot of side a, blurred
        n = abs(n)
        return a / P if n == 0 else math.sin(n * math.pi * a / P) / (n * math.pi) * math.exp(-0.5 * (2 * math.pi * n * blur / P) ** 2)

    acc = np.zeros(X.shape)
    for nx in range(-order, order + 1):
        for ny in range(-order, order + 1):
            acc += coefficient(nx) * coefficient(ny) * np.cos(nx * p[..., 0] + ny * p[..., 1])
    return 600.0 + 2400.0 * acc


def measure_errors(img, fld):
    cal = phasepose.CameraCalibration(k1=fld.k1, center_px=fld.lens_center_px, s1=fld.prism[0], s2=fld.prism[1],
                                      shape_px=SHAPE)
    m = phasepose.measure(img, PATTERN, calibration=cal)
    p0, theta, size, _ = fld.truth(SHAPE)
    d = np.asarray(m.center_um) - p0
    d -= PATTERN.period_um * np.round(d / PATTERN.period_um)
    return (d * 1e3, (m.theta_rad - theta) * 1e6, m.pixel_size_um / size - 1.0,
            (m.sigma_center_u_um * 1e3, m.sigma_theta_rad * 1e6, m.sigma_pixel_size_um / size))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--blur", type=float, default=None, help="the renders' blur, px (default 0.6)")
    ap.add_argument("--harmonics", type=int, default=None, help="sums of the harmonics up to this order")
    ap.add_argument("--reps", type=int, default=7, help="repeats of the timing")
    args = ap.parse_args()
    used = Resampler.resample
    print("| theta rad | field | bilinear, doubled grid: centre nm, rotation urad, scale | used: centre nm, "
          "rotation urad, scale | stated sigmas: centre nm, rotation urad, scale |")
    print("|---|---|---|---|---|")
    for name, fld in fields():
        if args.harmonics is None:
            img = lr.render(PATTERN, fld, SHAPE, blur_um=args.blur)
        else:
            img = harmonic_render(fld, args.harmonics, args.blur)
        cells = []
        for kernel in (bilinear_doubled, used):
            Resampler.resample = kernel
            _lens._MAP_CACHE.clear()
            try:
                d, rot, scale, sig = measure_errors(img, fld)
            finally:
                Resampler.resample = used
            cells.append(f"({d[0]:+.3f}, {d[1]:+.3f}), {rot:+.3f}, {scale:+.1e}")
        print(f"| {fld.theta} | {name} | {cells[0]} | {cells[1]} | {sig[0]:.3f}, {sig[1]:.3f}, {sig[2]:.1e} |")
    # the time of one resampling through the prism's map
    cv2.setNumThreads(1)
    cal = phasepose.CameraCalibration(k1=1e-3, center_px=(0.0, 0.0), s1=1e-3, s2=0.0, shape_px=SHAPE)
    _, _, mx, my, _ = _lens.remap_maps(_lens.FieldMap.of_calibration(cal), SHAPE)
    rs = Resampler(mx, my)
    img = np.random.default_rng(1).normal(1000.0, 50.0, SHAPE).astype(np.float32)
    fns = {"rfft2": lambda: sfft.rfft2(img, workers=1), "bilinear, doubled grid": lambda: bilinear_doubled(rs, img),
           "used": lambda: rs.resample(img)}
    times = {k: [] for k in fns}
    for _ in range(args.reps):
        for k, f in fns.items():
            t = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t)
    ref = np.median(times["rfft2"])
    print("\ntime of one resampling / one float32 rfft2 (single thread, interleaved medians of "
          f"{args.reps}): " + ", ".join(f"{k} {np.median(v) / ref:.2f}" for k, v in times.items() if k != "rfft2"))


if __name__ == "__main__":
    main()
