"""Coded targets as real microscopes show them decode to the right position.

Two classes of images that a rigid, clean render does not cover:

- an 8-bit target at ~9.3 px per period: small bright dots on a dark background, dust,
  many empty coding lines (the view centred on the code's longest run of 0-bits), a pixel
  size that varies by 2.5 % over the field and lattice axes 22 mrad from perpendicular;
  1024 x 1024 px, and its 256 x 256 px tiles;
- a 12-bit target at ~20 px per period rotated by -2.86 rad, under uneven light (a
  gradient and vignetting) and debris; 1024 x 1024 px.

The renders are built here: Gaussian dots evaluated at the pixel positions mapped through
a smooth, non-rigid warp (:func:`warped_dots`), then light, dust and the sensor's noise.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
from pathlib import Path

import numpy as np
import pytest

import phasepose
from phasepose import MeasurementError, MegarenaPattern
from phasepose._pipeline import locate_carriers, prepare_image

# ---- a non-uniform field of Gaussian dots ------------------------------------------------------


def warped_dots(pattern, shape, pixel_um, pose, *, dot_sigma, scale_change=0.0, shear=0.0):
    """Noise-free intensity (0..1) of Gaussian dots seen through a non-rigid warp.

    Pixel ``(x, y)`` (px from the image centre, ``x`` along columns) sees object point
    ``pixel_um * warp(x, y)``, with ``warp(x, y) = (x + shear y + g x^2 / (2 L),
    y + g x y / L)``, ``L`` the image width and ``g = scale_change``: the local pixel size
    grows by ``g`` from the left edge to the right one, and the image axes map to object
    directions ``shear`` rad from perpendicular. The object point is mapped to the pattern
    by the pose (``X = R(theta) p + t``, docs/conventions.md) and every present dot within
    one cell contributes ``exp(-r^2 / (2 (dot_sigma P)^2))``.
    """
    H, W = shape
    y, x = np.mgrid[:H, :W].astype(float)
    x -= (W - 1) / 2.0
    y -= (H - 1) / 2.0
    X, Y = object_point(x, y, pixel_um, W, scale_change, shear)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    u = c * (X - pose[0]) + s * (Y - pose[1])  # p = R^T (X - t)
    v = -s * (X - pose[0]) + c * (Y - pose[1])
    P = pattern.period_um
    j0, i0 = np.rint(u / P).astype(np.int64), np.rint(v / P).astype(np.int64)
    ilo, jlo = i0.min() - 1, j0.min() - 1
    present = pattern.dot_present(np.arange(ilo, i0.max() + 2)[:, None], np.arange(jlo, j0.max() + 2)[None, :])
    k = -0.5 / (dot_sigma * P) ** 2
    eu = {d: np.exp(k * (u - (j0 + d) * P) ** 2) for d in (-1, 0, 1)}  # the dots' profile is separable
    ev = {d: np.exp(k * (v - (i0 + d) * P) ** 2) for d in (-1, 0, 1)}
    out = np.zeros(shape)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            out += present[i0 + di - ilo, j0 + dj - jlo] * eu[dj] * ev[di]
    return out


def object_point(x, y, pixel_um, width, scale_change, shear):
    """The object point (um, camera frame) seen at pixel offset ``(x, y)`` (see :func:`warped_dots`)."""
    g = scale_change / width
    return pixel_um * (x + shear * y + 0.5 * g * x * x), pixel_um * (y + g * x * y)


def truth_at(pose, x, y, pixel_um, width, scale_change, shear):
    """The pattern point (u, v), um, seen at pixel offset ``(x, y)`` from the image centre."""
    X, Y = object_point(x, y, pixel_um, width, scale_change, shear)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return (c * (X - pose[0]) + s * (Y - pose[1]), -s * (X - pose[0]) + c * (Y - pose[1]))


def pose_looking_at(cu, cv, theta):
    c, s = math.cos(theta), math.sin(theta)
    return (-(c * cu - s * cv), -(s * cu + c * cv), theta)


def blobs(shape, n, r_range, rng):
    """``n`` Gaussian blobs (peak 1) at random places, radii in ``r_range`` px, one per plane."""
    H, W = shape
    y, x = np.arange(H), np.arange(W)
    for _ in range(n):
        r = rng.uniform(*r_range)
        y0, x0 = rng.uniform(0, H), rng.uniform(0, W)
        yield np.outer(np.exp(-((y - y0) ** 2) / (2 * r * r)), np.exp(-((x - x0) ** 2) / (2 * r * r)))


def sensor(photons, rng, *, read_e=3.0, bits=8, full_e=None):
    """Shot and read noise, then an ADC whose top is ``full_e`` electrons (default the
    brightest mean): an image of ``bits`` bits."""
    full_e = float(photons.max()) if full_e is None else full_e
    e = rng.poisson(np.maximum(photons, 0.0)) + read_e * rng.standard_normal(photons.shape)
    top = 2**bits - 1
    return np.clip(np.rint(e * (top / full_e)), 0, top).astype(np.uint8 if bits == 8 else np.uint16)


# ---- an 8-bit target at ~9.3 px per period in a non-uniform field ----------------------------

P8 = 140.0  # um
PX8 = 15.0  # um per px at the centre: 9.33 px per period
CODED8 = MegarenaPattern(period_um=P8, code_depth=8, dot_size_um=0.4 * P8)
SCALE_CHANGE, SHEAR = 0.025, 0.022


def longest_zero_run(bits):
    """Start and length of the longest run of 0-bits of the code."""
    best, start, run = (0, 0), 0, 0
    for k, b in enumerate(bits):
        run = run + 1 if b == 0 else 0
        start = k - run + 1 if b == 0 else start
        best = max(best, (run, start))
    return best[1], best[0]


@functools.lru_cache(maxsize=1)
def eight_bit_view(seed, n=1024):
    """The 8-bit class: returns the uint8 image and its pose (``pose[2]`` random).

    The view is centred on the code's longest run of 0-bits along both axes (within two
    periods): 20 of the 36 coding lines per axis are empty, 7 of the 9 of the central
    256 px tile. Small Gaussian dots (sigma 0.12 P) at 15 % background, light
    falling by 25 % across the field, 30 dark specks and 8 bright debris blobs, shot and
    read noise, 8 bits.
    """
    rng = np.random.default_rng([seed, 8])
    k0, run = longest_zero_run(CODED8.bits)
    mid = (3 * (k0 + run / 2.0)) * P8  # the middle of the empty lines, um
    cu, cv = mid + rng.uniform(-2, 2) * P8, mid + rng.uniform(-2, 2) * P8
    pose = pose_looking_at(cu, cv, float(rng.uniform(-math.pi, math.pi)))
    dots = warped_dots(CODED8, (n, n), PX8, pose, dot_sigma=0.12, scale_change=SCALE_CHANGE, shear=SHEAR)
    y, x = np.mgrid[:n, :n] / n
    light = 1.0 - 0.25 * (0.6 * x + 0.4 * y)
    for blob in blobs((n, n), int(30 * (n / 1024) ** 2) + 2, (0.2 * P8 / PX8, 2.0 * P8 / PX8), rng):
        light *= 1.0 - rng.uniform(0.6, 1.0) * blob  # dark specks: dust on the target
    photons = 3000.0 * light * (0.15 + 0.85 * dots)
    for blob in blobs((n, n), int(8 * (n / 1024) ** 2) + 1, (2.0, 12.0), rng):
        photons += rng.uniform(500.0, 3000.0) * blob  # bright debris scattering light
    return sensor(photons, rng, full_e=3200.0), pose


def check_view(m, pose, x, y, period_um, *, pixel_um, width, scale_change, shear, tol_um):
    """The decoded index is the one under the pixel (x, y) and the centre error is below tol."""
    u, v = truth_at(pose, x, y, pixel_um, width, scale_change, shear)
    assert (m.decoding.row_index, m.decoding.col_index) == (round(v / period_um), round(u / period_um))
    err = float(np.hypot(m.center_um[0] - u, m.center_um[1] - v))
    assert err < tol_um, err
    return err


# The rigid fit of a warped field: the centre point is off by the warp's mean quadratic term
# over the fitted window, g L^2 / (6 W) px for a window of half-width L (the 1024 px field:
# 1.1 px = 16 um; a 256 px tile: 0.07 px), plus the dust's bias; a quarter period (35 um) is
# far below the half period at which the index would change.
TOL8 = 0.25 * P8


@pytest.mark.parametrize("seed", [0])
def test_eight_bit_non_uniform_field_decodes(seed):
    img, pose = eight_bit_view(seed)
    m = phasepose.measure(img, CODED8)
    check_view(m, pose, 0.0, 0.0, P8, pixel_um=PX8, width=1024, scale_change=SCALE_CHANGE, shear=SHEAR, tol_um=TOL8)
    assert m.decoding.p_wrong <= 1e-12


TILE, STRIDE = 256, 384  # a 3 x 3 grid of tiles, corners to corners


def check_tiles(img, pose):
    """Every tile decodes to the cell under its centre or is refused, never for a fit that
    does not converge; returns the number decoded."""
    n = img.shape[0]
    decoded = 0
    for r0 in range(0, 3 * STRIDE, STRIDE):
        for c0 in range(0, 3 * STRIDE, STRIDE):
            x, y = c0 + (TILE - 1) / 2 - (n - 1) / 2, r0 + (TILE - 1) / 2 - (n - 1) / 2
            try:
                m = phasepose.measure(img[r0:r0 + TILE, c0:c0 + TILE], CODED8)
            except MeasurementError as err:
                assert "did not converge" not in str(err)
                continue
            check_view(m, pose, x, y, P8, pixel_um=PX8, width=n, scale_change=SCALE_CHANGE, shear=SHEAR,
                       tol_um=TOL8)
            decoded += 1
    return decoded


@pytest.mark.parametrize("seed", [0])
def test_eight_bit_non_uniform_field_tiles_decode(seed):
    # 27.4 periods a side, 9 coding lines per axis (8 bits need 3(n + 2) = 30 periods to
    # decode in 99 % of views): each tile must decode to the cell under its centre or be
    # refused, never for a fit that does not converge, and never be wrong; most decode
    # (a bright debris blob can outweigh a tile's lattice in the spectrum).
    img, pose = eight_bit_view(seed)
    assert check_tiles(img, pose) >= 7


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(1, 7))
def test_eight_bit_non_uniform_field_more_views(seed):
    img, pose = eight_bit_view(seed)
    m = phasepose.measure(img, CODED8)
    check_view(m, pose, 0.0, 0.0, P8, pixel_um=PX8, width=img.shape[1], scale_change=SCALE_CHANGE, shear=SHEAR,
               tol_um=TOL8)
    assert check_tiles(img, pose) >= 7


# ---- a 12-bit target at ~20 px per period, rotated, under uneven light and debris ------------

CODED12 = MegarenaPattern(period_um=9.0, code_depth=12)
CODED10 = MegarenaPattern(period_um=9.0, code_depth=10)


def twelve_bit_view(c_um, theta, seed, n=1024):
    """The 12-bit class: a 1024 px view at 20 px per period (default optics), light falling
    by half across the field and vignetting to 60 % in the corners, 25 dark specks and 10
    bright debris blobs up to four periods wide, shot and read noise, an 8-bit JPEG file
    (quality 75), as the real image of this class is."""
    import cv2

    import synth

    rng = np.random.default_rng([seed, 12])
    cam = synth.Camera(shape=(n, n), pixel_size_um=9.0 / 20.0)
    inten = synth.intensity(CODED12, pose_looking_at(*c_um, theta), cam)
    y, x = (np.mgrid[:n, :n] - (n - 1) / 2) / n
    light = (1.0 - 0.5 * (x * math.cos(0.7) + y * math.sin(0.7) + 0.71) / 1.42) * (1.0 - 0.8 * (x * x + y * y))
    for blob in blobs((n, n), 25, (4.0, 40.0), rng):
        light *= 1.0 - rng.uniform(0.5, 0.9) * blob
    photons = 6000.0 * light * (0.2 + 0.8 * inten)
    for blob in blobs((n, n), 10, (4.0, 40.0), rng):
        photons += rng.uniform(1000.0, 4000.0) * blob
    img = sensor(photons, rng, full_e=6500.0)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 75])
    assert ok
    return cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)


@pytest.mark.parametrize("c_um, seed", [((34_827.7, 26_760.1), 0),
                                        pytest.param((81_234.5, 12_345.6), 1, marks=pytest.mark.slow)])
def test_twelve_bit_rotated_view_under_uneven_light_decodes(c_um, seed):
    theta = -2.86
    m = phasepose.measure(twelve_bit_view(c_um, theta, seed), CODED12)
    assert (m.decoding.row_index, m.decoding.col_index) == (round(c_um[1] / 9.0), round(c_um[0] / 9.0))
    # dust and the JPEG file bias the fine fit by a few nm (0.1 um is 1/90 of the period)
    assert np.hypot(*(np.array(m.center_um) - c_um)) < 0.1
    assert abs((m.theta_rad - theta + math.pi) % (2 * math.pi) - math.pi) < 1e-3
    assert m.decoding.p_wrong <= 1e-12


# ---- heavy blur on a fine lattice -------------------------------------------------------------


@pytest.mark.parametrize("theta, seed, contrast", [(0.4, 0, 0.8), (-2.2, 1, 0.8), (1.1, 2, -0.8)])
def test_heavy_blur_at_six_px_per_period_decodes(theta, seed, contrast):
    # A Gaussian blur of 2 px at 6 px per period keeps 11 % of the dots' fundamental
    # (exp(-2 pi^2 sigma^2 / p^2)) and 78 % of the 3x3 super-cell's at 18 px: the strongest
    # lattice in the spectrum is the super-cell. The dots themselves still stand 25 sigma
    # above the noise, and the code is read on the lattice three times finer.
    import synth

    c = (45_678.9, 23_456.7)
    cam = synth.Camera(shape=(270, 270), pixel_size_um=1.5, psf_sigma_um=3.0, pattern_contrast=contrast)  # 45 periods
    img = synth.render(CODED12, pose_looking_at(*c, theta), cam, rng=seed)
    want = "bright" if contrast > 0 else "dark"
    # So blurred, the super-cell misfits of the two readings of the contrast are too close
    # for the code's structure to choose: the code itself does (the other reading's cells
    # follow it hundreds of nats worse), and p_wrong counts the other reading.
    m = phasepose.measure(img, CODED12)
    assert m.polarity == want
    assert m.decoding.p_wrong <= 1e-12
    assert abs(m.period_px - 6.0) < 1e-3
    assert (m.decoding.row_index, m.decoding.col_index) == (round(c[1] / 9.0), round(c[0] / 9.0))
    assert np.hypot(*(np.array(m.center_um) - c)) < 0.05
    # the contrast given, as a user who knows it would, gives the same position
    given = phasepose.measure(img, phasepose.MegarenaPattern(9.0, 12, polarity=want))
    assert np.hypot(*(np.array(given.center_um) - m.center_um)) < 1e-6


# ---- an opaque occluder near the centre --------------------------------------------------------


def test_occluder_edge_is_not_taken_for_a_lattice():
    # A 10-bit target at 25 px per period, 948 px a side, an opaque disc over 10 % of the
    # field beside the centre. In the first carrier search's 300 px crop (12 periods) the
    # disc's edge is the strongest structure of the band: its peaks refine to a "lattice"
    # of 115 px, outside period_range_px. That is no lattice: the wider crop (38 periods)
    # finds the dots' own.
    import synth

    c, theta = (5854.09, 8921.84), -1.8068
    cam = synth.Camera(shape=(948, 948), pixel_size_um=9.0 / 25.0)
    img = synth.render(CODED10, pose_looking_at(*c, theta), cam, rng=5).astype(float)
    yy, xx = np.mgrid[:948, :948]
    img[(yy - 417.6) ** 2 + (xx - 477.3) ** 2 < 169.1**2] = cam.offset_dn
    m = phasepose.measure(img, CODED10)
    assert abs(m.period_px - 25.0) < 0.01
    assert (m.decoding.row_index, m.decoding.col_index) == (round(c[1] / 9.0), round(c[0] / 9.0))


# ---- lattices that the carrier search can take for the dots' own -------------------------------


def stress_view(condition, k):
    """View ``k`` of a condition of the stress table (examples/benchmark_decoding.py, seed
    2024): the image, its pattern and its spec (truth ``cu``, ``cv``, ``theta``)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "examples"))
    import benchmark_decoding as bd

    spec = bd.draw_stress(2024, condition, k)
    pat = MegarenaPattern(bd.P_UM, spec["depth"])
    cam = bd.stress_camera(spec)
    rng = np.random.default_rng(spec["render_seed"])
    light = np.ones(cam.shape)
    if condition == "dust":
        light = bd.speck_map(cam.shape, bd.DUST_COVER, spec["period_px"], rng)[0]
    inten = bd.synth.intensity(pat, pose_looking_at(spec["cu"], spec["cv"], spec["theta"]), cam)
    return bd.expose_lit(inten, cam, light, rng), pat, spec


def assert_right_cell(m, spec):
    assert abs(m.period_px - spec["period_px"]) < 0.01
    assert (m.decoding.row_index, m.decoding.col_index) == (round(spec["cv"] / 9.0), round(spec["cu"] / 9.0))
    assert m.decoding.p_wrong <= 1e-12


def test_super_cell_harmonic_taken_for_the_lattice_is_recovered():
    # Dust, view 42: an 8-bit target at 25 px per period, 771 px a side, dark specks over
    # 3 % of the field. The strongest square lattice of the first carrier search is at
    # 18.8 px, the super-cell's fourth harmonic (3/4 of the period): the cells read on it
    # follow no super-cell, and the lattice 4/3 coarser is looked for and decodes.
    img, pat, spec = stress_view("dust", 42)
    prep = prepare_image(img, None, None)
    found = locate_carriers(prep, period_range_px=(3.0, 60.0), false_alarm=1e-6, superlattice=3, dot_fraction=0.5)
    assert abs(2 * math.pi / found.kappa - 0.75 * spec["period_px"]) < 0.2  # the class this test is about
    assert_right_cell(phasepose.measure(img, pat), spec)


def test_code_structure_too_coarse_for_the_view_is_no_lattice():
    # Blur, view 61: a 10-bit target at 6 px per period blurred by 2 px, 229 px a side
    # (38 periods). The strongest bin of the spectrum is at 46 px, fewer than 6 periods in
    # view: the code's line structure, whose bin at 90 degrees has a quarter of its power,
    # where the band's super-cell lattice has both of its fundamentals stronger. That is no
    # lattice too coarse for the view (which would have both), and the view decodes.
    img, pat, spec = stress_view("blur", 61)
    assert_right_cell(phasepose.measure(img, pat), spec)


def test_diagonal_harmonic_taken_for_the_fundamentals_is_recovered(monkeypatch):
    # Where the (1, 1) and (1, -1) harmonics outweigh the fundamentals, the carrier search
    # finds a lattice sqrt(2) finer and turned by 45 degrees: it holds the interstices as
    # well as the dots, and the cells read on it follow no code. The search is made to
    # return that lattice here; the dots' own lattice must be looked for and decode.
    import synth
    from phasepose import _coded

    c, theta = (23_456.7, 12_345.6), 0.35
    cam = synth.Camera(shape=(640, 640), pixel_size_um=9.0 / 15.0, psf="none")
    img = synth.render(CODED10, pose_looking_at(*c, theta), cam, rng=3)
    calls = []
    real = _coded.locate_carriers

    def diagonal_first(prep, **kw):
        found = real(prep, **kw)
        calls.append(found)
        if len(calls) > 1:
            return found
        turned = (found.theta + math.pi / 4 + math.pi / 4) % (math.pi / 2) - math.pi / 4
        return dataclasses.replace(found, kappa=found.kappa * math.sqrt(2), theta=turned)

    monkeypatch.setattr(_coded, "locate_carriers", diagonal_first)
    m = phasepose.measure(img, CODED10)
    assert len(calls) > 1  # the diagonal lattice was refused and another looked for
    assert abs(m.period_px - 15.0) < 0.01
    assert (m.decoding.row_index, m.decoding.col_index) == (round(c[1] / 9.0), round(c[0] / 9.0))
    assert np.hypot(*(np.array(m.center_um) - c)) < 0.01
