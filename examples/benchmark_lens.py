"""Benchmark of the lens path: accuracy through a lens and an affine field, honest sigmas, calibration, speed.

Renders of examples/lens_render.py (the pattern evaluated at the distorted pixel positions,
the exact truth at the raw image centre), 856 x 1024 px at 9 px per period, dots from 600 to
3000 grey levels with white noise of 20 grey levels rms (a 12-bit camera), unless --quick.

Sections:

1. Accuracy (docs/method.md, "Lens distortion"): barrel distortion (corners moved 2 px,
   distortion centre up to 100 px off the image centre), symmetric shear 0.5 %, anisotropic
   scale 0.3 % and their combinations, periodic and coded targets, measured with the default
   ``measure`` (``field="auto"``): the models it chose, decoded right, centre error (median
   and max over the cases and seeds), local rotation error; ``field="rigid"`` beside it.
2. Resampling kernel: plane waves resampled through a lens against their exact values at
   the mapped positions (position and amplitude errors), and the centre error of the rigid
   fit of noise-free renders resampled through their true map, for the kernel used and
   the alternatives (OpenCV's cubic and Lanczos-4 with their 1/32 px tables, exact
   bilinear, scipy's cubic spline), with their time.
3. Honest sigmas: var / sigma^2 of the centre and the angle over noisy trials, with the
   lens estimated from each image, and with a calibration.
4. Calibration: k1, k2 and the centre from a few frames at different poses, each with its
   own affine part, over several seeds: (estimate - truth) / sigma, and the scatter of the
   estimates against their mean sigma.
5. Speed, as multiples of one float32 ``scipy.fft.rfft2`` of the image (one worker) timed
   in the same rounds (interleaved medians, with the default BLAS threads and with one):
   measure of an ideal render, measure through a calibration (a render, the shared real
   image with its own lens estimate as the calibration, a stack), the resampling alone
   against OpenCV's Lanczos-4, the lens estimated from one image, and the real image's
   default measure and lattice fit alone.
6. Real image (the shared sample, when present): the pattern point at the image centre and
   the angle from the whole field (the default, each field model, a calibration made from
   the image) against the measurement of its own central 256 x 256 px crop (as periodic
   lattices: the crop is too small to decode); the crop's own bias from the fitted field;
   the pattern point and angle predicted at the centres of 3 x 3 crops against each crop's
   own measurement.
7. Real image: the tiles' residual beyond the fitted lens and prism, against renders of
   the same view through that lens (8 bit, and JPEG), and its structure (smooth terms,
   rows, columns).
8. Time of the lens estimate, single thread, over one float32 ``scipy.fft.rfft2`` of the
   image (one worker) timed just before and after each call (medians): the default
   ``measure`` on the real image and on a coded lens render, stage by stage (the lattice
   fit with the automatic choice, the nine test tiles and the start map fitted to them,
   the first lattice predicted in the image resampled through it, each rigid measurement
   of a resampled image, each pass of tiles); then, interleaved, the coded measurement of
   an ideal render, of the lens render through its calibration, of the real image by
   default and through its calibration (its own lens estimate), and the real image's
   lattice fit alone.

Run: python examples/benchmark_lens.py [--quick] [--seeds N] [--trials N] [--reps N] [--only 1,3]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import scipy.fft as sfft
from scipy import ndimage
from scipy.linalg import polar

sys.path.insert(0, str(Path(__file__).resolve().parent))
import lens_render as lr
from benchmark_estimator import interleaved_times

import phasepose
from phasepose import _lens
from phasepose._calibrate import lens_options
from phasepose._resample import Resampler
from phasepose._threads import limited_blas

PERIODIC = phasepose.PeriodicPattern(period_um=9.0)
CODED = phasepose.MegarenaPattern(period_um=9.0, code_depth=12)
NOISE = 20.0


def centre_error(m, fld, shape, periodic):
    p0, th0, s0, _ = fld.truth(shape)
    d = np.asarray(m.center_um) - p0
    if periodic:
        d -= 9.0 * np.round(d / 9.0)
    dth = m.theta_rad - th0
    if periodic:
        dth = (dth + math.pi / 4) % (math.pi / 2) - math.pi / 4
    return float(np.hypot(*d)) / s0, float(dth), d / s0


CASES = [  # name, corner shift px, lens centre px, shear, aniso
    ("barrel 2 px, centred", 2.0, (0.0, 0.0), 0.0, 0.0),
    ("barrel 2 px, centre (-60, -65)", 2.0, (-60.0, -65.0), 0.0, 0.0),
    ("barrel 2 px, centre 100 px off", 2.0, (70.7, -70.7), 0.0, 0.0),
    ("shear 0.5 %", 0.0, (0.0, 0.0), 0.005, 0.0),
    ("anisotropic scale 0.3 %", 0.0, (0.0, 0.0), 0.0, 0.003),
    ("barrel + shear + aniso, centre 100 px off", 2.0, (-100.0, 0.0), 0.005, 0.003),
    ("barrel + shear, centre (-60, -65)", 2.0, (-60.0, -65.0), 0.005, 0.0),
    ("clean", 0.0, (0.0, 0.0), 0.0, 0.0),
]


def case_field(case, shape, rng, coded):
    _, shift, lc, shear, aniso = case
    k1 = lr.lens_for_corner_shift(shift, shape, lc) if shift else 0.0
    centre = (rng.uniform(20_000, 90_000), rng.uniform(20_000, 90_000)) if coded else tuple(rng.uniform(0, 9, 2))
    theta = rng.uniform(-math.pi, math.pi) if coded else rng.uniform(-0.7, 0.7)
    return lr.Field(center_um=centre, theta=theta, pixel_um=1.0, strain=lr.strain(shear, aniso, rng.uniform(0, 3)),
                    k1=k1, lens_center_px=lc)


def section_accuracy(shape, seeds):
    print("== 1. Accuracy through a lens and an affine field "
          f"({shape[0]} x {shape[1]} px, 9 px/period, noise {NOISE:g} of 2400 grey levels, {seeds} seeds)")
    print("| field | target | models chosen by default | centre error median / max px | rotation error max urad | "
          "decoded | field='rigid' max px |")
    print("|---|---|---|---|---|---|---|")
    allerr, allrot, ok = [], [], True
    for case in CASES:
        for coded in (False, True):
            pat = CODED if coded else PERIODIC
            errs, rots, rig, dec, models = [], [], [], True, set()
            for s in range(seeds):
                rng = np.random.default_rng(1000 * s + 7)
                fld = case_field(case, shape, rng, coded)
                img = lr.render(pat, fld, shape, noise=NOISE, rng=rng)
                m = phasepose.measure(img, pat)  # the default, field="auto"
                models.add(m.field.model)
                e, dth, _ = centre_error(m, fld, shape, not coded)
                errs.append(e)
                rots.append(abs(dth))
                try:
                    rig.append(centre_error(phasepose.measure(img, pat, field="rigid"), fld, shape, not coded)[0])
                except phasepose.MeasurementError:
                    rig.append(math.nan)
                if coded:
                    p0 = fld.truth(shape)[0]
                    dec &= (m.decoding.col_index, m.decoding.row_index) == (round(p0[0] / 9.0), round(p0[1] / 9.0))
            allerr += errs
            allrot += rots
            ok &= dec
            print(f"| {case[0]} | {'coded' if coded else 'periodic'} | {', '.join(sorted(models))} | "
                  f"{np.median(errs):.5f} / {np.max(errs):.5f} | "
                  f"{1e6 * np.max(rots):.2f} | {'yes' if dec else 'NO'} | {np.nanmax(rig):.4f} |")
    print(f"all cases: centre error median {np.median(allerr):.5f} px, max {np.max(allerr):.5f} px; rotation error "
          f"max {1e6 * np.max(allrot):.2f} urad; decoded right: {'all' if ok else 'NOT ALL'}")


def kernels(mx, my):
    """The resampling kernels compared: name -> function (float32 image -> resampled image)."""
    mx32, my32 = mx.astype(np.float32), my.astype(np.float32)
    fixed = cv2.convertMaps(mx32, my32, cv2.CV_16SC2)
    rs = Resampler(mx, my)
    coords = np.stack([my, mx])
    return {
        "OpenCV cubic (Keys, a = -0.75), 1/32 px table": lambda a: cv2.remap(a, *fixed, cv2.INTER_CUBIC,
                                                                             borderMode=cv2.BORDER_REPLICATE),
        "OpenCV Lanczos-4, 1/32 px table": lambda a: cv2.remap(a, *fixed, cv2.INTER_LANCZOS4,
                                                               borderMode=cv2.BORDER_REPLICATE),
        "OpenCV bilinear, exact positions": lambda a: cv2.remap(a, mx32, my32, cv2.INTER_LINEAR,
                                                                borderMode=cv2.BORDER_REPLICATE),
        "scipy map_coordinates, cubic spline": lambda a: ndimage.map_coordinates(a, coords, order=3, mode="nearest"),
        "2x upsampling + bilinear (used)": rs.resample,
    }


def section_kernel(shape, reps=5, trials=24):
    print("\n== 2. Resampling kernel")
    # the oracle: complex plane waves, evaluated exactly at the mapped positions of a lens (corners
    # moved by ~1 px about (-30, 20) px) and a sheared S; out / exact = (1 + amplitude error)
    # exp(i phase error), the phase error over the frequency a position error, px
    osh = (240, 320)
    T = _lens.FieldMap(0.004, -0.001, (-30.0, 20.0), phasepose.CameraCalibration(shape_px=osh).radius_px,
                       np.array([[1.002, 0.0025], [0.0025, 0.998]]))
    _, _, mx, my, _ = _lens.remap_maps(T, osh)
    yy, xx = np.mgrid[: osh[0], : osh[1]].astype(float)
    inner = np.zeros(osh, bool)
    inner[16:-16, 16:-16] = True
    ks = kernels(mx, my)
    print(f"  plane waves of amplitude 1000 at 5 angles through a lens and shear ({osh[0]} x {osh[1]} px): "
          "position error rms / |mean| px, amplitude error rms (relative)")
    oms = (0.2, 0.43, 0.7, 1.0, 1.4, 2.1)
    print("| kernel | " + " | ".join(f"{om} rad/px" for om in oms) + " |")
    print("|---|" + "---|" * len(oms))
    for name, fn in ks.items():
        cells = []
        for om in oms:
            rms, mean, amp = [], [], []
            for th in np.linspace(0.0, math.pi, 5, endpoint=False):
                k = om * np.array([math.cos(th), math.sin(th)])
                wave = lambda x, y: 1000.0 * np.exp(1j * (k[0] * x + k[1] * y + 0.3))  # noqa: B023
                img, exact = wave(xx, yy), wave(mx, my)
                r = ((fn(img.real.astype(np.float32)) + 1j * fn(img.imag.astype(np.float32))) / exact)[inner]
                d = np.angle(r) / om
                rms.append(np.sqrt(np.mean(d**2)))
                mean.append(abs(d.mean()))
                amp.append(np.sqrt(np.mean((np.abs(r) - 1) ** 2)))
            cells.append(f"{np.mean(rms):.1e} / {np.max(mean):.1e}, {np.mean(amp):.1e}")
        print(f"| {name} | " + " | ".join(cells) + " |")

    print(f"  rigid fit of noise-free renders ({shape[0]} x {shape[1]} px) resampled through their true map, "
          "and the time of the resampling over one float32 rfft2 of the image (interleaved medians)")
    lc = (-60.0, -65.0)
    k1 = lr.lens_for_corner_shift(2.0, shape, lc)
    radius = phasepose.CameraCalibration(shape_px=shape).radius_px
    fields = {
        "barrel 2 px at (-60, -65), shear 0.5 %, aniso 0.3 %": lr.Field(
            center_um=(3.3, 1.1), theta=0.2, pixel_um=1.0, strain=lr.strain(0.005, 0.003, 0.4), k1=k1,
            lens_center_px=lc),
        "anisotropic scale 0.04 % only (moves by 0.2 px at most)": lr.Field(
            center_um=(3.3, 1.1), theta=0.2, pixel_um=1.0, strain=lr.strain(0.0, 0.0004, 0.4)),
    }
    print("| kernel | " + " | ".join(f"{f}: centre px, rotation urad" for f in fields) + " | time / rfft2 |")
    print("|---|" + "---|" * (len(fields) + 1))
    rows, times = {}, None
    for fld in fields.values():
        img = lr.render(PERIODIC, fld, shape).astype(np.float32)
        # the true T: the lens, then the symmetric unimodular part of the strain (the rest is rigid)
        _, P = polar(np.eye(2) + fld.strain)
        S = P / math.sqrt(np.linalg.det(P))
        T = _lens.FieldMap(fld.k1, 0.0, fld.lens_center_px, radius, S)
        _, _, mx, my, _ = _lens.remap_maps(T, shape)
        p0, th0, _, _ = fld.truth(shape)
        ks = kernels(mx, my)
        if times is None:
            fns = {"rfft2": lambda a=img: sfft.rfft2(a, workers=1)}
            fns.update({name: (lambda fn=fn, a=img: fn(a)) for name, fn in ks.items()})
            times = interleaved(fns, reps)
        for name, fn in ks.items():
            m = phasepose.measure(fn(img), PERIODIC, roi=(8, shape[0] - 8, 8, shape[1] - 8))
            # the pattern point at the raw centre: p(T(0)), with p the rigid fit of the resampled image
            c, sn = math.cos(m.theta_rad), math.sin(m.theta_rad)
            Jr = m.pixel_size_um * np.array([[c, sn], [-sn, c]])
            origin = np.zeros((1, 2))
            centre = np.asarray(m.center_um) + Jr @ T.forward(origin)[0]
            J = Jr @ T.jacobian(origin)[0]
            d = centre - p0
            d -= 9.0 * np.round(d / 9.0)
            dth = math.atan2(J[0, 1] - J[1, 0], J[0, 0] + J[1, 1]) - th0
            rows.setdefault(name, []).append(f"{np.hypot(*d):.6f}, {1e6 * dth:+.2f}")
    for name, cells in rows.items():
        print(f"| {name} | " + " | ".join(cells) + f" | {times[name] / times['rfft2']:.2f} |")

    # the noise gain in the sigmas: measure(calibration=...) of noisy renders through the lens,
    # against the rigid measure of the same noise on an ideal render (its own var / sigma^2)
    gshape = (448, 512)
    k1 = lr.lens_for_corner_shift(2.0, gshape, lc)
    fld = lr.Field(center_um=(3.3, 1.1), theta=0.25, pixel_um=1.0, k1=k1, lens_center_px=lc)
    ideal = lr.Field(center_um=(3.3, 1.1), theta=0.25, pixel_um=1.0)
    cal = phasepose.CameraCalibration(k1=k1, center_px=lc, shape_px=gshape)
    ratios = {}
    for name, f, kw in (("through the calibration", fld, {"calibration": cal}), ("ideal render, rigid", ideal, {})):
        clean = lr.render(PERIODIC, f, gshape)
        v = []
        for t in range(trials):
            m = phasepose.measure(clean + np.random.default_rng(300 + t).normal(0.0, 60.0, gshape), PERIODIC, **kw)
            _, dth, d = centre_error(m, f, gshape, True)
            v.append((d[0], d[1], dth, m.sigma_center_u_um, m.sigma_center_v_um, m.sigma_theta_rad))
        v = np.array(v)
        ratios[name] = (v[:, :3].std(0, ddof=1) / v[:, 3:].mean(0)) ** 2
    rs = Resampler(*_lens.remap_maps(_lens.FieldMap.of_calibration(cal), gshape)[2:4])
    om = 2 * math.pi / 9.0 * np.array([[1.0, 0.0], [0.0, 1.0]])
    print(f"  noise gain (at the fundamentals {rs.noise_gain(om, np.ones(2)):.3f}): var / sigma^2 of centre u, v and "
          f"theta over {trials} noisy renders ({gshape[0]} x {gshape[1]} px, noise 60, barrel 2 px at (-60, -65)), "
          f"known to +-{math.sqrt(2 / (trials - 1)):.2f}")
    for name, r in ratios.items():
        print(f"    {name:24s} {r[0]:.2f} {r[1]:.2f} {r[2]:.2f}")


def section_sigmas(shape, trials):
    print(f"\n== 3. var / sigma^2 over {trials} noisy trials ({shape[0]} x {shape[1]} px, barrel 2 px at (-40, 30), "
          "shear 0.4 %, aniso 0.2 %)")
    lc = (-40.0, 30.0)
    k1 = lr.lens_for_corner_shift(2.0, shape, lc)
    fld = lr.Field(center_um=(3.3, 1.1), theta=0.25, pixel_um=1.0, strain=lr.strain(0.004, 0.002, 0.5), k1=k1,
                   lens_center_px=lc)
    ideal = lr.Field(center_um=(3.3, 1.1), theta=0.25, pixel_um=1.0)
    clean, clean_ideal = lr.render(PERIODIC, fld, shape), lr.render(PERIODIC, ideal, shape)
    cal = phasepose.CameraCalibration(k1=k1, center_px=lc, shape_px=shape)
    opts = lens_options(PERIODIC, {})
    runs = {
        "lens estimated from the image": (clean, fld, lambda im: phasepose.measure(im, PERIODIC, field="lens")),
        "calibrated lens, affine from the tiles": (clean, fld, lambda im: _lens.lens_field(
            im, PERIODIC, cal, options=opts, affine=True).measurement),
        "ideal image, rigid measure (reference)": (clean_ideal, ideal, lambda im: phasepose.measure(im, PERIODIC)),
    }
    print("| path | centre u | centre v | theta | mean sigma_u px |")
    print("|---|---|---|---|---|")
    for name, (base, f, fn) in runs.items():
        rows = []
        for t in range(trials):
            im = base + np.random.default_rng(100 + t).normal(0.0, 60.0, shape)
            m = fn(im)
            _, dth, d = centre_error(m, f, shape, True)
            rows.append((d[0], d[1], dth, m.sigma_center_u_um, m.sigma_center_v_um, m.sigma_theta_rad))
        v = np.array(rows)
        r = (v[:, :3].std(0, ddof=1) / v[:, 3:].mean(0)) ** 2
        print(f"| {name} | {r[0]:.2f} | {r[1]:.2f} | {r[2]:.2f} | {v[:, 3].mean():.2e} |")
    print(f"  (var / sigma^2 from {trials} trials is known to +-{math.sqrt(2 / (trials - 1)):.2f}, 1 sigma)")


def section_calibration(shape, seeds, frames):
    print(f"\n== 4. Calibration from {frames} frames (coded target, each frame its own pose and affine part), "
          f"{seeds} seeds")
    lc = (-60.0, 45.0)
    k1 = lr.lens_for_corner_shift(2.0, shape, lc)
    k2 = -0.3 * k1
    prism = (-0.001, 0.002)  # about the shared real image's (section 6)
    truth = np.array([k1, k2, *lc, *prism])
    z, est, sig = [], [], []
    for s in range(seeds):
        rng = np.random.default_rng(500 + s)
        imgs = []
        for _ in range(frames):
            fld = lr.Field(center_um=(rng.uniform(20_000, 90_000), rng.uniform(20_000, 90_000)),
                           theta=rng.uniform(-math.pi, math.pi), pixel_um=1.0,
                           strain=lr.strain(rng.uniform(-0.005, 0.005), rng.uniform(-0.003, 0.003), rng.uniform(0, 3)),
                           k1=k1, k2=k2, lens_center_px=lc, prism=prism)
            imgs.append(lr.render(CODED, fld, shape, noise=NOISE, rng=rng))
        cal = phasepose.calibrate(np.array(imgs), CODED)
        e = np.array([cal.k1, cal.k2, *cal.center_px, *cal.prism])
        sd = np.sqrt(np.diag(cal.covariance))
        est.append(e)
        sig.append(sd)
        z.append((e - truth) / sd)
    z, est, sig = np.array(z), np.array(est), np.array(sig)
    names = ("k1", "k2", "cx px", "cy px", "s1", "s2")
    print("| parameter | truth | mean estimate | mean sigma | scatter | max abs (est - truth)/sigma |")
    print("|---|---|---|---|---|---|")
    for k, n in enumerate(names):
        scatter = est[:, k].std(ddof=1) if seeds > 1 else math.nan
        print(f"| {n} | {truth[k]:.6g} | {est[:, k].mean():.6g} | {sig[:, k].mean():.3g} | {scatter:.3g} | "
              f"{np.max(np.abs(z[:, k])):.2f} |")


def interleaved(fns, reps):
    """Median wall time (s) of each function over ``reps`` interleaved rounds."""
    return {name: med for name, (med, _) in interleaved_times(fns, reps).items()}


def real_image():
    import os

    root = Path(os.environ.get("PHASEPOSE_SAMPLE_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
    path = root / "megarena-12bit-9um.jpg"
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.exists() else None


def real_calibration(real):
    """The shared real image's lens as estimated from the image itself, as a calibration."""
    est = _lens.lens_field(real, CODED, options=lens_options(CODED, {})).calibration
    return phasepose.CameraCalibration(est.k1, est.k2, est.center_px, est.radius_px, shape_px=real.shape,
                                       covariance=est.covariance, s1=est.s1, s2=est.s2)


def section_speed(shape, reps, frames=8):
    from threadpoolctl import threadpool_limits

    print(f"\n== 5. Speed ({shape[0]} x {shape[1]} px coded target, medians of {reps} interleaved repeats, "
          "as multiples of one float32 scipy.fft.rfft2 of the image, workers=1)")
    lc = (-60.0, -65.0)
    k1 = lr.lens_for_corner_shift(2.0, shape, lc)
    fld = lr.Field(center_um=(40_000.0, 30_000.0), theta=0.3, pixel_um=1.0, k1=k1, lens_center_px=lc)
    ideal = lr.Field(center_um=(40_000.0, 30_000.0), theta=0.3, pixel_um=1.0)
    img = lr.render(CODED, fld, shape, noise=NOISE, rng=1).astype(np.float32)
    img_ideal = lr.render(CODED, ideal, shape, noise=NOISE, rng=1).astype(np.float32)
    cal = phasepose.CameraCalibration(k1=k1, center_px=lc, shape_px=shape)
    a32 = img.astype(np.float32)
    T = _lens.FieldMap.of_calibration(cal)
    _, _, mx, my, _ = _lens.remap_maps(T, shape)
    rs = Resampler(mx, my)
    fns = {
        "rfft2": lambda: sfft.rfft2(a32, workers=1),
        "measure, ideal render": lambda: phasepose.measure(img_ideal, CODED),
        "measure through a calibration, render": lambda: phasepose.measure(img, CODED, calibration=cal),
        "the resampling (image, roi, masks)": lambda: rs.for_fit(a32, None),
        "OpenCV Lanczos-4 remap, for comparison": lambda: cv2.remap(a32, mx.astype(np.float32), my.astype(np.float32),
                                                                    cv2.INTER_LANCZOS4),
        "lens estimated from the render (field='lens')": lambda: phasepose.measure(img, CODED, field="lens"),
    }
    real = real_image()
    if real is not None:
        # its lens as estimated from the image itself (radial, prism, covariance), then used as
        # a calibration
        cal_real = real_calibration(real)
        r32 = real.astype(np.float32)
        opts = lens_options(CODED, {})
        fns["rfft2, real image"] = lambda: sfft.rfft2(r32, workers=1)
        fns["measure, real image (default)"] = lambda: phasepose.measure(real, CODED)
        fns["measure through a calibration, real image"] = lambda: phasepose.measure(real, CODED, calibration=cal_real)
        # (under measure's own limit of the BLAS threads, as measure runs it)
        fns["the lattice fit of the real image alone (field='auto', no lens test)"] = limited_blas(
            lambda: _lens.measure_stage(real, CODED, None, opts, None, field="auto"))
    stack = np.repeat(img[None], frames, axis=0)
    fns[f"measure_stack(calibration=...), {frames} frames, per frame"] = lambda: phasepose.measure_stack(
        stack, CODED, calibration=cal, unwrap=False)
    print("| what | BLAS default | BLAS 1 thread |")
    print("|---|---|---|")
    rows = {}
    for label, limit in (("default", None), ("1 thread", 1)):
        if limit is None:
            t = interleaved(fns, reps)
        else:
            with threadpool_limits(limits=1, user_api="blas"):
                t = interleaved(fns, reps)
        for name, v in t.items():
            ref = t["rfft2, real image"] if "real image" in name else t["rfft2"]
            per = v / frames if name.startswith("measure_stack") else v
            rows.setdefault(name, []).append(f"{per / ref:.2f} ({1e3 * per:.1f} ms)")
    for name, cells in rows.items():
        print(f"| {name} | {cells[0]} | {cells[1]} |")


def _real_image():
    import os

    root = Path(os.environ.get("PHASEPOSE_SAMPLE_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
    path = root / "megarena-12bit-9um.jpg"
    if not path.exists():
        print(f"  skipped: {path} not found (PHASEPOSE_SAMPLE_DATA)")
        return None
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def _theta(J):
    return math.atan2(J[0, 1] - J[1, 0], J[0, 0] + J[1, 1])


def _similarity_over(T, xk, a, step=4.0):
    """The best similarity (least squares, uniform weight) of ``T - T(xk)`` over the square of
    half-side ``a`` px about ``xk``: what a rigid fit of that crop sees. Returns (shift px (2,),
    its linear part (2, 2)): the shift is the crop's bias at its centre."""
    yy, xx = np.mgrid[-a + step / 2:a:step, -a + step / 2:a:step]
    g = np.stack([xx.ravel(), yy.ravel()], 1)
    d = T.forward(g + xk) - T.forward(xk[None])[0] - g
    one, zero = np.ones(len(g)), np.zeros(len(g))
    A = np.concatenate([np.stack([one, zero, g[:, 0], -g[:, 1]], 1), np.stack([zero, one, g[:, 1], g[:, 0]], 1)])
    q, *_ = np.linalg.lstsq(A, np.concatenate([d[:, 0], d[:, 1]]), rcond=None)
    return q[:2], np.array([[1.0 + q[2], -q[3]], [q[3], 1.0 + q[2]]])


def section_real_image():
    print("\n== 6. Real image: the whole field against its own 256 x 256 px crops")
    img = _real_image()
    if img is None:
        return
    H, W = img.shape
    P = PERIODIC.period_um

    def off(m, ref):
        # a decoded pose's angle is the periodic one's plus k quarter turns, its pattern
        # point the periodic one's turned by them (p = s R(theta)^T x)
        k = round((m.theta_rad - ref.theta_rad) / (math.pi / 2))
        c, sn = math.cos(k * math.pi / 2), math.sin(k * math.pi / 2)
        d = np.asarray(m.center_um) - np.array([[c, sn], [-sn, c]]) @ np.asarray(ref.center_um)
        d -= P * np.round(d / P)
        return np.hypot(*d) / P, 1e3 * (m.theta_rad - ref.theta_rad - k * math.pi / 2)

    crop = phasepose.measure(img[H // 2 - 128: H // 2 + 128, W // 2 - 128: W // 2 + 128], PERIODIC)
    res = _lens.lens_field(img, PERIODIC, options=lens_options(PERIODIC, {}))
    radial_only = _lens.fit_field_map

    def no_prism(*a, **k):
        return radial_only(*a, **{**k, "prism": False})

    _lens.fit_field_map = no_prism
    try:
        res_radial = _lens.lens_field(img, PERIODIC, options=lens_options(PERIODIC, {}))
    finally:
        _lens.fit_field_map = radial_only
    cal = phasepose.calibrate(img, PERIODIC)
    runs = [
        ("default `measure` (periodic)", phasepose.measure(img, PERIODIC)),
        ("default `measure` (decoded)", phasepose.measure(img, CODED)),
        ("`field=\"rigid\"`", phasepose.measure(img, PERIODIC, field="rigid")),
        ("`field=\"affine\"`", phasepose.measure(img, PERIODIC, field="affine")),
        ("`field=\"lens\"`", res.measurement),
        ("`field=\"lens\"`, radial lens alone (no prism)", res_radial.measurement),
        ("`calibration=phasepose.calibrate(img)`", phasepose.measure(img, PERIODIC, calibration=cal)),
    ]
    print(f"  the crop's own default measurement: model {crop.field.model}")
    print("| whole field | model | centre point off the crop's, period | theta off the crop's, mrad |")
    print("|---|---|---|---|")
    for name, m in runs:
        e, dth = off(m, crop)
        print(f"| {name} | {m.field.model} | {e:.4f} | {dth:+.3f} |")
    lens = res.calibration
    print(f"  lens (field='lens'): k1 = {lens.k1:.4f} +- {lens.sigma_k1:.4f}, k2 = {lens.k2:.4f} +- {lens.sigma_k2:.4f}, "
          f"centre ({lens.center_px[0]:.1f}, {lens.center_px[1]:.1f}) +- ({lens.sigma_center_px[0]:.1f}, "
          f"{lens.sigma_center_px[1]:.1f}) px, prism (s1, s2) = ({1e3 * lens.s1:.2f}, {1e3 * lens.s2:.2f}) +- "
          f"({1e3 * lens.sigma_prism[0]:.2f}, {1e3 * lens.sigma_prism[1]:.2f}) x 1e-3 (at r_n: "
          f"({lens.s1 * lens.radius_px:+.2f}, {lens.s2 * lens.radius_px:+.2f}) px)")
    for name, r in (("lens and prism", res), ("radial lens alone", res_radial)):
        mis, aff = _lens.lens_misfits(r)
        print(f"  tiles of the lens path ({len(r.tiles.centers)}), {name}: {mis:.3f} px rms off the lens map, "
              f"{aff:.3f} px off the best affine map (share {mis / aff:.3f}; field='auto' asks <= "
              f"{_lens.LENS_MAX_MISFIT_SHARE})")
    # the crop's own bias: its rigid fit sees the best similarity of the field over it
    T, m = res.field_map, res.measurement
    J = np.array(m.field.jacobian_um_per_px)
    Jr = J @ np.linalg.inv(T.jacobian(np.zeros((1, 2)))[0])
    a = 128.0
    xc = np.array([W / 2 - 0.5 - (W - 1) / 2, H / 2 - 0.5 - (H - 1) / 2])  # the crop's centre, px
    for name, Tb in (("the fitted field", T), ("its radial part alone", dataclasses.replace(T, prism=(0.0, 0.0))),
                     ("its prism alone", dataclasses.replace(T, k1=0.0, k2=0.0))):
        b, lin = _similarity_over(Tb, xc, a)
        rot = _theta(Jr @ lin) - _theta(Jr @ Tb.jacobian(xc[None])[0])
        print(f"  the central crop's bias from {name}: ({b[0]:+.3f}, {b[1]:+.3f}) px = "
              f"{np.hypot(*(Jr @ b)) / P:.4f} period, rotation {1e3 * rot:+.4f} mrad")
    rn, c = T.radius, np.asarray(T.center)
    print(f"  closed form, radial part: k1 (4 a^2 / 3) |c| / r_n^2 = {abs(T.k1) * 4 * a * a / 3 * np.hypot(*c) / rn**2:.3f} "
          f"px; prism part: |s| (2 a^2 / 3) / r_n = {np.hypot(*T.prism) * 2 * a * a / 3 / rn:.3f} px")
    # predict and compare: the pattern point at each crop's centre, from the whole-field fits
    print("| crop centre (x, y) px | crop's model | lens fit - crop, period | lens fit with the crop's bias - crop, "
          "period | rigid fit - crop, period | theta: lens fit, with bias, rigid - crop, mrad |")
    print("|---|---|---|---|---|---|")
    rigid = runs[2][1]
    c0, T0 = np.asarray(m.center_um), T.forward(np.zeros((1, 2)))[0]
    s, th = rigid.pixel_size_um, rigid.theta_rad
    Jrig = s * np.array([[math.cos(th), math.sin(th)], [-math.sin(th), math.cos(th)]])
    worst = np.zeros(3)
    for oy in (-100, 0, 190):  # crops higher up hold too few dots to be found as a lattice
        for ox in (-300, 0, 300):
            r0, q0 = H // 2 - 128 + oy, W // 2 - 128 + ox
            try:
                mc = phasepose.measure(img[r0:r0 + 256, q0:q0 + 256], PERIODIC)
            except phasepose.MeasurementError:
                print(f"| ({ox:+d}, {oy:+d}) | not measured | | | | |")
                continue
            xk = xc + np.array([ox, oy])
            Tx = T.forward(xk[None])[0]
            b, lin = _similarity_over(T, xk, a)
            preds = (c0 + Jr @ (Tx - T0), c0 + Jr @ (Tx + b - T0), np.asarray(rigid.center_um) + Jrig @ xk)
            es = []
            for p in preds:
                d = p - np.asarray(mc.center_um)
                es.append(np.hypot(*(d - P * np.round(d / P))) / P)
            Jk = Jr @ T.jacobian(xk[None])[0]
            ths = (_theta(Jk), _theta(Jr @ lin), th)
            dths = [1e3 * (t - mc.theta_rad) for t in ths]
            worst = np.maximum(worst, [es[1], abs(dths[1]), es[2]])
            print(f"| ({xk[0]:+.0f}, {xk[1]:+.0f}) | {mc.field.model} | {es[0]:.4f} | {es[1]:.4f} | {es[2]:.4f} | "
                  f"{dths[0]:+.3f}, {dths[1]:+.3f}, {dths[2]:+.3f} |")
    print(f"  worst over the crops: lens fit with the crop's bias {worst[0]:.4f} period, {worst[1]:.3f} mrad; "
          f"rigid fit {worst[2]:.4f} period")
    print(f"  (a 256 px crop's own share of the image's residual beyond the lens, section 7: about "
          f"0.071 px x (88 / 256)^0.5 = {0.071 * (88 / 256) ** 0.5:.3f} px)")


def _fine_tiles(img, pattern, side):
    """The lens path's fit of ``img``, and square tiles of ``side`` px measured against it:
    (result, centres px, residuals to the fitted lens map px, the tiles' noise rms px,
    their fit points ``(x_d, wq, y, cov)``)."""
    from phasepose._tiles import tile_phases

    opts = lens_options(pattern, {})
    res = _lens.lens_field(img, pattern, options=opts)
    T = res.field_map
    arr32 = np.asarray(img, np.float32)
    st, _ = _lens._measure_through(T, arr32.astype(float), arr32, None, None, pattern, opts)
    rows, cols = st.region
    Y = T.grid(*_lens._pixel_coords(arr32.shape))
    w = _lens._raw_weights(st, T, arr32.shape, Y, None, None)
    im = arr32[rows, cols].astype(float)
    if w is not None:
        im = im * w
    h, wd = im.shape
    tiles = [(slice(r, r + side), slice(c, c + side)) for r in range(0, h - side + 1, side)
             for c in range(0, wd - side + 1, side)]
    tp = tile_phases(im, w, st.xi, st.fit, T, mapped=Y[rows, cols], tiles=tiles, min_valid=0.25)
    q = _lens._tile_quadrature(tp)
    wq = _lens._GL_WEIGHTS
    y = tp.positions + np.einsum("q,nqi->ni", wq, T.forward(q)) - T.forward(tp.centers)
    r = y - _lens._model(res.params, q, wq, T.radius)
    return res, tp.centers, r, math.sqrt(float(np.mean(np.trace(tp.cov, axis1=1, axis2=2)))), (q, wq, y, tp.cov)


def _extra_terms(points, radius):
    """The tiles' excess misfit (px) to the radial lens and affine map, and with extra terms
    fitted beside it (linearised about that fit): decentring, prism, quadratic, cubic, and
    displacements that depend on the row (or the column) alone."""
    q, wq, y, cov = points
    p, _ = _lens.fit_field_map(q, wq, y, cov, radius, prism=False)
    r = y - _lens._model(p, q, wq, radius)
    J = _lens._model_jacobian(p, q, wq, radius)[:, :, _lens._RADIAL]
    Wt = _lens._whitened(cov)
    x, yy = q[..., 0] / radius, q[..., 1] / radius

    def both(f):  # a scalar field in x and in y
        return [(f, 0 * f), (0 * f, f)]

    sets = {
        "radial lens alone": [],
        "+ decentring (p1, p2)": [(3 * x * x + yy * yy, 2 * x * yy), (2 * x * yy, x * x + 3 * yy * yy)],
        "+ thin prism (s1, s2)": both(x * x + yy * yy),
        "+ any quadratic field": [t for i in range(3) for t in both(x ** i * yy ** (2 - i))],
        "+ any cubic field": [t for d in (2, 3) for i in range(d + 1) for t in both(x ** i * yy ** (d - i))],
        "+ any function of the row (degree 6)": [t for k in range(2, 7) for t in both(yy ** k)],
        "+ any function of the column (degree 6)": [t for k in range(2, 7) for t in both(x ** k)],
    }
    out = {}
    for name, extra in sets.items():
        cols = [J[:, :, k] for k in range(J.shape[2])]
        cols += [np.stack([fx @ wq, fy @ wq], -1) for fx, fy in extra]
        A = np.stack(cols, -1)
        Aw = np.einsum("nij,njk->nik", Wt, A).reshape(-1, A.shape[-1])
        step, *_ = np.linalg.lstsq(Aw, np.einsum("nij,nj->ni", Wt, r).ravel(), rcond=None)
        out[name] = _lens._excess_rms(r - np.einsum("nik,k->ni", A, step), cov)
    return out


def section_real_residual():
    print("\n== 7. Real image: what its tiles show beyond the lens and prism (decoded, missing dots masked)")
    img = _real_image()
    if img is None:
        return
    res, *_, points = _fine_tiles(img, CODED, 88)
    print(f"  tiles of 88 px ({len(points[2])}): their misfit beyond their noise to")
    for name, v in _extra_terms(points, res.field_map.radius).items():
        print(f"    {name:42s} {v:.3f} px")
    m, cal = res.measurement, res.calibration
    fld = lr.Field(center_um=tuple(m.center_um), theta=m.theta_rad, pixel_um=m.pixel_size_um, k1=cal.k1, k2=cal.k2,
                   lens_center_px=cal.center_px, prism=cal.prism)
    lo, hi = np.percentile(img, [1, 99])
    syn = lr.render(CODED, fld, img.shape, background=lo, contrast=hi - lo, noise=3.0, rng=1)
    syn8 = np.clip(np.round(syn), 0, 255).astype(np.uint8)
    jpeg = cv2.imdecode(cv2.imencode(".jpg", syn8, [cv2.IMWRITE_JPEG_QUALITY, 50])[1], cv2.IMREAD_GRAYSCALE)
    images = (("the real image", img), ("render through its fitted lens, 8 bit", syn8),
              ("the same, JPEG quality 50", jpeg))
    sides = (44, 88, 176)
    print("| image | " + " | ".join(f"tiles of {s} px: rms off the lens map / noise, px" for s in sides) + " |")
    print("|---|" + "---|" * len(sides))
    for name, im in images:
        cells = []
        for side in sides:
            _, _, r, noise, _ = _fine_tiles(im, CODED, side)
            cells.append(f"{math.sqrt(float(np.mean((r**2).sum(1)))):.3f} / {noise:.3f}")
        print(f"| {name} | " + " | ".join(cells) + " |")
    # the structure of the real image's residual (tiles of 6 periods)
    _, c, r, noise, _ = _fine_tiles(img, CODED, 88)
    rms = math.sqrt(float(np.mean((r**2).sum(1))))
    print(f"  tiles of 88 px: {len(r)}, residual rms {rms:.3f} px, median {np.median(np.hypot(*r.T)):.3f}, "
          f"max {np.hypot(*r.T).max():.3f} px, noise {noise:.3f} px")
    x = c / res.field_map.radius
    for deg in (2, 3, 5):
        A = np.stack([x[:, 0] ** i * x[:, 1] ** j for i in range(deg + 1) for j in range(deg + 1 - i)], 1)
        left = np.stack([r[:, k] - A @ np.linalg.lstsq(A, r[:, k], rcond=None)[0] for k in range(2)], 1)
        print(f"  a polynomial of degree {deg} in x, y ({A.shape[1]} terms per axis) leaves "
              f"{math.sqrt(float(np.mean((left**2).sum(1)))):.3f} px rms")
    for k, name in ((1, "row"), (0, "column")):
        keys = np.round(c[:, k])
        groups = [r[keys == v] for v in np.unique(keys)]
        prof = np.array([g.mean(0) for g in groups])
        n = len(r) / len(prof)
        share = sum(len(g) * float((g.mean(0) ** 2).sum()) for g in groups) / float((r**2).sum())
        print(f"  the residual's mean along each {name} of tiles: {math.sqrt(float(np.mean((prof**2).sum(1)))):.3f} px "
              f"rms (a field of no {name} dependence: ~{rms / math.sqrt(n):.3f}); a function of the {name} alone "
              f"takes up {100 * share:.0f} % of its variance (by chance: ~{100 / n:.0f} %)")


class _StageClock:
    """Times spent in the lens path's stages (wrapping the module's own functions)."""

    def __init__(self):
        self.times = {}
        self.saved = {}

    def __enter__(self):
        for name in ("measure_stage", "_lens_call", "_predicted_through", "_measure_through", "_tile_points"):
            fun = getattr(_lens, name)
            self.saved[name] = fun

            def timed(*a, _fun=fun, _name=name, **k):
                t0 = time.perf_counter()
                try:
                    return _fun(*a, **k)
                finally:
                    self.times.setdefault(_name, []).append(time.perf_counter() - t0)

            setattr(_lens, name, timed)
        return self

    def __exit__(self, *exc):
        for name, fun in self.saved.items():
            setattr(_lens, name, fun)


def _over_rfft2(fn, f32):
    """The wall time of ``fn()`` over that of one float32 ``scipy.fft.rfft2`` of ``f32`` (one
    worker), the smaller of two timed just before and just after it; and that time, s."""
    t0 = time.perf_counter()
    sfft.rfft2(f32, workers=1)
    ref = time.perf_counter() - t0
    t0 = time.perf_counter()
    fn()
    total = time.perf_counter() - t0
    t0 = time.perf_counter()
    sfft.rfft2(f32, workers=1)
    ref = min(ref, time.perf_counter() - t0)
    return total / ref, ref


def section_lens_time(reps):
    print(f"\n== 8. Time of the lens estimate (single thread: OPENBLAS_NUM_THREADS=1 as run; medians of {reps} "
          "repeats, each over one float32 scipy.fft.rfft2 of the image, workers=1, timed just before and after)")
    shape = (856, 1024)
    lc = (-60.0, -65.0)
    k1 = lr.lens_for_corner_shift(2.0, shape, lc)
    fld = lr.Field(center_um=(40_000.0, 30_000.0), theta=0.3, pixel_um=1.0, k1=k1, lens_center_px=lc,
                   strain=lr.strain(0.005, 0.0, 1.0))
    render = lr.render(CODED, fld, shape, noise=NOISE, rng=1)
    ideal = lr.render(CODED, lr.Field(center_um=(40_000.0, 30_000.0), theta=0.3, pixel_um=1.0), shape, noise=NOISE,
                      rng=1)
    cal = phasepose.CameraCalibration(k1=k1, center_px=lc, shape_px=shape)
    images = [("lens render, coded, 9 px/period", render)]
    real = _real_image()
    if real is not None:
        images.insert(0, ("real image, coded, 14.7 px/period", real))
    print("| image | default measure / rfft2 | model | rigid measurements | tile passes | lattice fit, auto | "
          "test tiles + start | first lattice predicted | each rigid measurement | each tile pass | rest |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, img in images:
        f32 = np.asarray(img, np.float32)
        m = phasepose.measure(img, CODED)
        ratios, parts = [], []
        for _ in range(reps):
            with _StageClock() as clock:
                ratio, ref = _over_rfft2(lambda img=img: phasepose.measure(img, CODED), f32)
            ratios.append(ratio)
            tm = clock.times
            # _measure_through calls measure_stage: the first measure_stage is the lattice fit
            first, test = tm["measure_stage"][0], sum(tm.get("_lens_call", []))
            predicted = sum(tm.get("_predicted_through", []))
            through, tiles = tm.get("_measure_through", []), tm.get("_tile_points", [])
            rest = ratio * ref - first - test - predicted - sum(through) - sum(tiles)
            parts.append([first / ref, test / ref, np.mean(through) / ref if through else math.nan,
                          np.mean(tiles) / ref if tiles else math.nan, rest / ref, len(through), len(tiles),
                          predicted / ref])
        pm = np.median(np.array(parts), axis=0)
        print(f"| {name} | {np.median(ratios):.1f} | {m.field.model} | {int(pm[5])} | {int(pm[6])} | {pm[0]:.1f} | "
              f"{pm[1]:.1f} | {pm[7]:.1f} | {pm[2]:.1f} | {pm[3]:.1f} | {pm[4]:.1f} |")
    # the coded measurement of each kind of image, and the lattice fit alone (where the
    # real image's own fit is compared)
    rows = [("ideal render (no lens), default measure", ideal, lambda: phasepose.measure(ideal, CODED)),
            ("lens render through a calibration", render, lambda: phasepose.measure(render, CODED, calibration=cal))]
    if real is not None:
        cal_real = real_calibration(real)
        opts = lens_options(CODED, {})
        rows += [("real image, default measure", real, lambda: phasepose.measure(real, CODED)),
                 ("real image through its calibration", real,
                  lambda: phasepose.measure(real, CODED, calibration=cal_real)),
                 ("real image, the lattice fit alone (field='auto', the lens test left out)", real,
                  limited_blas(lambda: _lens.measure_stage(real, CODED, None, opts, None, field="auto")))]
    print("\n| coded measurement, 856 x 1024 px | over one rfft2 (median) |")
    print("|---|---|")
    for _, _, fn in rows:  # (the maps and a calibration's error Jacobian are made once)
        fn()
    ratios = {name: [] for name, _, _ in rows}
    for _ in range(reps):  # interleaved
        for name, img, fn in rows:
            ratios[name].append(_over_rfft2(fn, np.asarray(img, np.float32))[0])
    for name, _, _ in rows:
        print(f"| {name} | {np.median(ratios[name]):.1f} |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small images, few seeds and trials (a smoke test)")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--trials", type=int, default=24)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--only", default="1,2,3,4,5,6,7,8", help="sections to run, e.g. 1,3")
    args = ap.parse_args(argv)
    only = {int(v) for v in args.only.split(",")}
    shape = (448, 512) if args.quick else (856, 1024)
    seeds = 1 if args.quick else args.seeds
    trials = 4 if args.quick else args.trials
    if 1 in only:
        section_accuracy(shape, seeds)
    if 2 in only:
        section_kernel(shape, args.reps, trials)
    if 3 in only:
        section_sigmas((320, 384) if args.quick else (448, 512), trials)
    if 4 in only:
        section_calibration((448, 512) if args.quick else (640, 768), 2 if args.quick else max(seeds, 4),
                            2 if args.quick else 4)
    if 5 in only:
        section_speed(shape, 2 if args.quick else args.reps)
    if 6 in only:
        section_real_image()
    if 7 in only:
        section_real_residual()
    if 8 in only:
        section_lens_time(2 if args.quick else args.reps)


if __name__ == "__main__":
    main()
