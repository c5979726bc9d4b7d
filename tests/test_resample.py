"""The resampler of the lens path (phasepose/_resample.py) against band-limited oracles."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import phasepose
from phasepose import _resample
from phasepose._calibration import half_diagonal
from phasepose._lens import FieldMap, remap_maps
from phasepose._resample import (
    HALF_TAPS,
    REACH,
    Resampler,
    half_pixel_filter,
    kernel_weights,
    spline_weights,
    upsample2,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import lens_render as lr

SHAPE = (240, 320)
# a lens moving the corners by ~1 px about an off-centre point, and a sheared S
T_TEST = FieldMap(0.004, -0.001, (-30.0, 20.0), half_diagonal(SHAPE), np.array([[1.002, 0.0025], [0.0025, 0.998]]))


@pytest.fixture(scope="module")
def maps():
    _, _, mx, my, _ = remap_maps(T_TEST, SHAPE)
    return mx, my, Resampler(mx, my)


def _plane_wave(k, phase=0.3, amplitude=1000.0):
    return lambda x, y: amplitude * np.exp(1j * (k[0] * x + k[1] * y + phase))


def test_half_pixel_filter_passes_the_band():
    h = half_pixel_filter()
    assert len(h) == 2 * HALF_TAPS and np.allclose(h, h[::-1])
    t = np.arange(-HALF_TAPS + 1, HALF_TAPS + 1) - 0.5  # tap offsets from the half-pixel point
    for om in np.linspace(0.0, 2.2, 23):
        response = np.sum(h * np.exp(1j * om * t))
        # symmetric about the half pixel: no phase; the least-squares fit holds 1.5e-3 up to
        # 2.1 rad/px and 3.7e-3 at the band's end, 2.2 rad/px (measured)
        assert abs(response.imag) < 1e-12
        assert abs(response.real - 1.0) < (2e-3 if om <= 2.1 else 4e-3), om


def test_upsampled_grid_against_plane_waves():
    H, W = 64, 80
    yy, xx = np.mgrid[:H, :W].astype(float)
    f = _plane_wave((0.9, -0.5))
    img = f(xx, yy).real.astype(np.float32)
    U = upsample2(img)
    Y, X = np.mgrid[: 2 * H, : 2 * W] / 2.0
    inner = (slice(16, -16), slice(16, -16))
    assert np.array_equal(U[::2, ::2], img)  # the raw pixels are kept
    err = np.abs(U - f(X, Y).real)[inner]
    # the filter's response error (1e-3) of an amplitude of 1000, twice for the (1, 1) phase
    assert err.max() < 2.5, err.max()


def test_kernel_weights_are_what_the_resampler_applies(maps):
    mx, my, rs = maps
    rng = np.random.default_rng(2)
    img = rng.normal(1000.0, 50.0, SHAPE).astype(np.float32)
    out = rs.resample(img)
    for r, c in [(120, 160), (30, 40), (200, 290), (17, 300)]:
        n, m = int(np.floor(mx[r, c])), int(np.floor(my[r, c]))
        wx = kernel_weights([mx[r, c] - n])[0]
        wy = kernel_weights([my[r, c] - m])[0]
        patch = img[m - REACH[0]: m + REACH[1] + 1, n - REACH[0]: n + REACH[1] + 1].astype(float)
        # float32 arithmetic of three filters and four bilinear reads on values of ~1000
        # (measured: up to 3e-4)
        assert wy @ patch @ wx == pytest.approx(float(out[r, c]), abs=2e-3)


def test_resampled_plane_waves_against_the_exact_positions(maps):
    # The oracle: a plane wave evaluated exactly at the mapped positions. The complex wave's
    # ratio out / exact is (1 + amplitude error) exp(i phase error); the phase error over the
    # frequency is the position error, px. Measured (docs/benchmarks.md, "Resampling kernel"):
    # rms 4e-5 px at 0.43 rad/px, 2e-5 px at 0.7 rad/px, 2.6e-4 px at 2.1 rad/px, the largest
    # mean over an angle 4e-6, 4e-6 and 9e-5 px; the bounds are about twice those. Bilinear
    # interpolation of the doubled grid (its phase error ~theta^3 at the fraction between
    # samples) gave 2e-4, 5e-4 and 5e-3 px rms, means 6e-5, 1.5e-4 and 1.5e-3 px; OpenCV's
    # Lanczos-4, whose 1/32 px table rounds the positions, 1e-2 px at every frequency.
    mx, my, rs = maps
    yy, xx = np.mgrid[: SHAPE[0], : SHAPE[1]].astype(float)
    inner = np.zeros(SHAPE, bool)
    inner[16:-16, 16:-16] = True
    inner &= rs.valid
    mx32, my32 = mx.astype(np.float32), my.astype(np.float32)
    for om, bound_rms, bound_mean in ((0.43, 8e-5, 1e-5), (0.7, 5e-5, 1e-5), (2.1, 6e-4, 2e-4)):
        rms_new, rms_lanczos = [], []
        for th in np.linspace(0.0, math.pi, 5, endpoint=False):
            f = _plane_wave(om * np.array([math.cos(th), math.sin(th)]))
            img, exact = f(xx, yy), f(mx, my)
            out = rs.resample(img.real.astype(np.float32)) + 1j * rs.resample(img.imag.astype(np.float32))
            d = np.angle((out / exact)[inner]) / om
            lz = [cv2.remap(a.astype(np.float32), mx32, my32, cv2.INTER_LANCZOS4) for a in (img.real, img.imag)]
            dl = np.angle(((lz[0] + 1j * lz[1]) / exact)[inner]) / om
            rms_new.append(np.sqrt(np.mean(d**2)))
            rms_lanczos.append(np.sqrt(np.mean(dl**2)))
            assert abs(d.mean()) < bound_mean, (om, th, d.mean())
        assert np.mean(rms_new) < bound_rms, (om, rms_new)
        assert np.mean(rms_new) < np.mean(rms_lanczos), (om, rms_new, rms_lanczos)


def test_noise_gain_against_resampled_white_noise():
    # A constant sub-pixel shift: the resampled noise's variance is sum w^2 of the kernel, and
    # its spectral density at a frequency w over the input's is |H(w)|^2, both measured on the
    # resampled noise; noise_gain is their ratio at the component.
    rng = np.random.default_rng(7)
    shape = (512, 512)
    noise = rng.normal(0.0, 1.0, shape).astype(np.float32)
    s = (0.37, 0.61)
    X, Y = np.meshgrid(np.arange(shape[1]) + s[0], np.arange(shape[0]) + s[1])
    rs = Resampler(X, Y)
    out = rs.resample(noise)[16:-16, 16:-16]
    inp = noise[16:-16, 16:-16]
    wx, wy = kernel_weights([s[0]])[0], kernel_weights([s[1]])[0]
    g = np.sum(wx**2) * np.sum(wy**2)
    # the variance of 230k samples is known to 0.3 %; the gain histogram's bin centre is
    # within 1/128 px of the shift
    assert out.var() == pytest.approx(g, rel=0.02)
    omega = np.array([[0.7, 0.3]])
    fx = np.fft.fftfreq(out.shape[1]) * 2 * np.pi
    fy = np.fft.fftfreq(out.shape[0]) * 2 * np.pi
    near = (np.abs(fx[None, :] - 0.7) < 0.05) & (np.abs(fy[:, None] - 0.3) < 0.05)
    power = [np.mean(np.abs(np.fft.fft2(a)[near]) ** 2) for a in (out, inp)]
    ratio = rs.noise_gain(omega, np.ones(1))
    # the band's bins share the transfer to ~1 %
    assert power[0] / power[1] / g == pytest.approx(ratio, rel=0.03)
    assert ratio > 1.2  # the smoothing lowers the residual's variance more than the carrier's
    # no shift: the kernel still smooths (the spline), by the same ratio of
    # its gain at the component to its noise variance
    X0, Y0 = np.meshgrid(np.arange(64.0), np.arange(48.0))
    w0 = kernel_weights([0.0])[0]
    t = np.arange(-REACH[0], REACH[1] + 1)
    h0 = [abs(np.sum(w0 * np.exp(1j * om * t))) ** 2 for om in omega[0]]
    expect = h0[0] * h0[1] / np.sum(w0**2) ** 2
    assert Resampler(X0, Y0).noise_gain(omega, np.ones(1)) == pytest.approx(expect, rel=1e-9)


def test_masked_pixels_reach_the_outputs_that_read_them(maps):
    mx, my, rs = maps
    mask = np.zeros(SHAPE, bool)
    mask[100, 150] = True
    mask[40, 41] = True
    touched = rs.touched(mask)
    # brute force: every output whose kernel's footprint (floor - 5 .. floor + 6) holds a
    # masked pixel
    fx, fy = np.floor(mx), np.floor(my)
    expect = np.zeros(SHAPE, bool)
    for r, c in zip(*np.nonzero(mask)):
        expect |= (fx - REACH[0] <= c) & (c <= fx + REACH[1]) & (fy - REACH[0] <= r) & (r <= fy + REACH[1])
    assert np.array_equal(touched, expect)


def test_fit_window_leaves_out_the_pixels_the_kernel_cannot_read(maps):
    _, _, rs = maps
    img = np.zeros(SHAPE, np.float32)
    out, roi, bad = rs.for_fit(img, None)
    r0, r1, c0, c1 = roi
    assert rs.valid[r0:r1, c0:c1].all() and bad is None
    assert (r0, c0) > (0, 0) and out.shape == SHAPE
    assert rs.window(None) is rs.window(None)  # made once
    with pytest.raises(ValueError, match="resampling maps"):
        rs.resample(np.zeros((10, 10), np.float32))


def test_pose_through_a_known_lens():
    # A render through a lens, resampled through its true map and measured rigidly: the
    # pattern point at the raw centre, p(T(0)). Measured 1.2e-5 px at 856 x 1024 px
    # (docs/benchmarks.md, "Resampling kernel"); the bound is a tenth of the 1e-3 px aimed at.
    shape = (448, 512)
    lc = (-60.0, -65.0)
    k1 = lr.lens_for_corner_shift(2.0, shape, lc)
    pattern = phasepose.PeriodicPattern(period_um=9.0)
    fld = lr.Field(center_um=(3.3, 1.1), theta=0.2, pixel_um=1.0, k1=k1, lens_center_px=lc)
    img = lr.render(pattern, fld, shape).astype(np.float32)
    T = FieldMap(k1, 0.0, lc, half_diagonal(shape))
    _, _, mx, my, _ = remap_maps(T, shape)
    rs = Resampler(mx, my)
    out, roi, _ = rs.for_fit(img, None)
    m = phasepose.measure(out, pattern, roi=roi)
    c, s = math.cos(m.theta_rad), math.sin(m.theta_rad)
    centre = np.asarray(m.center_um) + m.pixel_size_um * np.array([[c, s], [-s, c]]) @ T.forward(np.zeros((1, 2)))[0]
    d = centre - fld.truth(shape)[0]
    assert float(np.hypot(*(d - 9.0 * np.round(d / 9.0)))) < 1e-4


def test_transfer_is_the_mean_gain_a_fit_finds(maps):
    # the amplitude a fit finds for a resampled plane wave, over the wave's: the mean of
    # out / exact over the valid pixels (its phase is ~1e-3 rad, so its modulus is the gain)
    mx, my, rs = maps
    yy, xx = np.mgrid[: SHAPE[0], : SHAPE[1]].astype(float)
    k = np.array([[1.9, 0.6], [0.4, 0.3], [-1.2, 0.9]])
    gains = rs.transfer(k)
    for kk, g in zip(k, gains):
        f = _plane_wave(kk)
        img = f(xx, yy)
        out = rs.resample(img.real.astype(np.float32)) + 1j * rs.resample(img.imag.astype(np.float32))
        measured = abs(np.mean((out / f(mx, my))[rs.valid]))
        # the histogram's bins of 1/64 px and the phase errors' cosine: 1e-4
        assert measured == pytest.approx(g, abs=5e-4), (kk, measured, g)
    # the spline flattens 2 rad/px by ~17 % ((2 + cos(w / 2)) / 3 per axis), 0.5 rad/px by 1 %
    assert gains[0] < 0.9 < gains[1], gains
    # at zero frequency: the raw samples' gain 1 and the half-pixel filter's sum, 1 - 6e-4
    assert rs.transfer(np.zeros((1, 2)))[0] == pytest.approx(1.0, abs=1e-3)


def test_phase_error_does_not_depend_on_the_sub_pixel_position():
    # The oracle: the kernel's exact response at a constant sub-pixel shift s (its weights,
    # which test_kernel_weights_are_what_the_resampler_applies ties to the resampler), against
    # the wave shifted by s. A map whose fractions do not sweep the whole pixel (a thin prism,
    # a lens near its centre) averages this error over a few fractions only, so its largest
    # value over s is what can move a pose. Measured: 1.4e-5 px at 0.7 rad/px, 6.6e-4 px at
    # 2.1 rad/px; bilinear interpolation of the doubled grid gives 9.9e-4 and 9.4e-3 px
    # (-(theta^3 / 6) f (1 - f)(1 - 2 f), theta the frequency per doubled-grid sample).
    s = np.linspace(0.0, 1.0, 81)[:-1]
    w = kernel_weights(s)
    taps = np.arange(-REACH[0], REACH[1] + 1)
    for om, bound in ((0.35, 1e-4), (0.7, 5e-5), (1.4, 3e-4), (2.1, 1.3e-3)):
        err = np.angle((w @ np.exp(1j * om * taps)) * np.exp(-1j * om * s)) / om
        assert np.max(np.abs(err)) < bound, (om, np.max(np.abs(err)))


def test_spline_weights():
    f = np.linspace(0.0, 1.0, 11)[:-1]
    w = spline_weights(f)
    assert np.allclose(w.sum(axis=1), 1.0) and (w >= 0).all()
    # the spline's first and third moments about the position are nil at every fraction:
    # why its phase error is of fifth order
    d = np.arange(-1, 3)[None, :] - f[:, None]
    assert np.allclose(np.sum(w * d, axis=1), 0.0) and np.allclose(np.sum(w * d**3, axis=1), 0.0)


def test_construction_is_the_per_pixel_arithmetic_on_whole_arrays():
    # Resampler makes its per-pixel arrays a block of pixels at a time, in place. The oracle:
    # the float32 arithmetic of the spline's reads written on whole arrays, bit for bit, over
    # a map of several blocks and a partial one, its sources inside, near and beyond the
    # kernel's reach of the edges; and, to float32 rounding, the spline's own weights.
    H, W = 97, 701
    assert H * W > 4 * _resample._BLOCK and H * W % _resample._BLOCK
    rng = np.random.default_rng(5)
    mx, my = rng.uniform(-10.0, W + 10.0, (H, W)), rng.uniform(-10.0, H + 10.0, (H, W))
    rs = Resampler(mx, my)
    fetches = []
    for m in (mx, my):
        m2 = 2.0 * m
        k = np.floor(m2)
        f = (m2 - k).astype(np.float32)
        g = 1.0 - f
        w1 = (2.0 / 3.0) - f * f + 0.5 * (f * f) * f
        w3 = (f * f) * f * (1.0 / 6.0)
        ga = g * g * g * (1.0 / 6.0) + w1
        gb = 1.0 - ga
        k32 = k.astype(np.float32)
        fetches.append([(ga, k32 + (w1 / ga - 1.0)), (gb, k32 + ((w3 / gb) + 1.0))])
        # the two reads against the spline's weights (float64) of the samples k - 1 .. k + 2:
        # float32 rounding of weights ~1 (6e-8) and of positions up to 1422 (6e-5)
        w = spline_weights(m2 - k)
        assert np.abs(ga - (w[..., 0] + w[..., 1])).max() < 1e-6
        assert np.abs(k32 + (w1 / ga - 1.0) - (k - 1.0 + w[..., 1] / (w[..., 0] + w[..., 1]))).max() < 2e-4
    expected = [(px, py, gx * gy) for gx, px in fetches[0] for gy, py in fetches[1]]
    for got, want in zip(rs._reads, expected, strict=True):
        for a, b in zip(got, want, strict=True):
            assert a.dtype == np.float32 and np.array_equal(a, b)
    maps = [(2.0 * m).astype(np.float32) for m in (mx, my)]
    assert all(np.array_equal(a, b) for a, b in zip(rs.maps, maps, strict=True))
    fx, fy = (np.floor(m * np.float32(0.5)) for m in maps)
    valid = (fx >= REACH[0]) & (fx <= W - 1 - REACH[1]) & (fy >= REACH[0]) & (fy <= H - 1 - REACH[1])
    assert np.array_equal(rs.valid, valid) and 0.5 < valid.mean() < 0.9
    # the gain's histogram of the sub-pixel positions, every other row and column
    sx, sy = ((h - np.floor(h))[valid[::2, ::2]].astype(float) for h in (m[::2, ::2] * np.float32(0.5) for m in maps))
    bx, by = (np.minimum((s * 64).astype(int), 63) for s in (sx, sy))
    hist = np.bincount(bx * 64 + by, minlength=64 * 64).reshape(64, 64)
    assert np.array_equal(rs._hist, hist / hist.sum())
    for got, b, s in zip(rs._weights, (bx, by), (sx, sy), strict=True):
        mean = np.bincount(b, weights=s, minlength=64) / np.maximum(np.bincount(b, minlength=64), 1)
        assert np.array_equal(got, kernel_weights(mean))


def test_pose_through_a_thin_prism():
    # A render through a known lens with a thin prism, measured through the exact calibration.
    # The prism moves every point along x by 0 to 0.3 px over this frame, so the sub-pixel
    # fractions of the map cover part of a pixel only: bilinear interpolation of the doubled
    # grid put the centre 0.90 nm (9e-4 px) off, the scale 8.5e-6 and the rotation 0.77 urad
    # (measured). The spline: 0.067 nm, 6.9e-7 and 0.058 urad, what is left being the
    # render's aliased harmonics (docs/lens.md, "Resampling"). The bounds lie between, about
    # three times the present errors and a quarter of bilinear interpolation's.
    shape = (448, 512)
    pattern = phasepose.PeriodicPattern(period_um=9.0)
    fld = lr.Field(center_um=(4.0, 3.0), theta=0.2, pixel_um=1.0, k1=1e-3, prism=(5e-4, 0.0))
    img = lr.render(pattern, fld, shape)
    cal = phasepose.CameraCalibration(k1=1e-3, center_px=(0.0, 0.0), s1=5e-4, s2=0.0, shape_px=shape)
    m = phasepose.measure(img, pattern, calibration=cal)
    p0, theta, size, _ = fld.truth(shape)
    d = np.asarray(m.center_um) - p0
    d -= 9.0 * np.round(d / 9.0)
    assert float(np.hypot(*d)) < 2e-4, d
    assert abs(m.pixel_size_um / size - 1.0) < 2e-6
    assert abs(m.theta_rad - theta) < 0.2e-6
