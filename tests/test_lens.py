"""The lens path: the radial map, the tiles, the resampling and its noise gain, the pose at the raw centre.

Renders come from examples/lens_render.py: the pattern evaluated analytically at the
distorted pixel positions, with the exact truth (the pattern point at the raw image centre
and the polar decomposition of the full Jacobian there).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import sample_data_dir

import phasepose
from phasepose import _lens
from phasepose._calibrate import lens_options
from phasepose._calibration import (
    half_diagonal,
    radial_distort,
    radial_jacobian,
    radial_undistort,
)
from phasepose._lens import FieldMap, lens_field, remap_maps
from phasepose._periodic import periodic_stages
from phasepose._tiles import tile_phases

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "examples"))
import lens_render as lr

PERIODIC = phasepose.PeriodicPattern(period_um=9.0)
CODED = phasepose.MegarenaPattern(period_um=9.0, code_depth=12)


def _centre_error_px(m, fld, shape, period=None):
    p0, th0, s0, _ = fld.truth(shape)
    d = np.asarray(m.center_um) - p0
    if period is not None:
        d -= period * np.round(d / period)
    return float(np.hypot(*d)) / s0, m.theta_rad - th0


# The radial map ---------------------------------------------------------------------------------


def test_radial_map_inverse_jacobian_and_corner_shift():
    rng = np.random.default_rng(3)
    x = rng.uniform(-500, 500, (200, 2))
    k1, k2, c, r = 0.003, -0.0008, (-60.0, 45.0), 667.0
    xu = radial_undistort(x, k1, k2, c, r)
    assert np.max(np.abs(radial_distort(xu, k1, k2, c, r) - x)) < 1e-9
    h = 1e-5
    J = radial_jacobian(x, k1, k2, c, r)
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        fd = (radial_undistort(x + e, k1, k2, c, r) - radial_undistort(x - e, k1, k2, c, r)) / (2 * h)
        assert np.max(np.abs(J[:, :, k] - fd)) < 1e-8
    # docs: a centred lens moves a point at the corner (rho = 1) by k1 * r_n px, outwards in x_u
    corner = np.array([[r / math.sqrt(2), r / math.sqrt(2)]])
    shift = np.hypot(*(radial_undistort(corner, 0.003, 0.0, (0, 0), r) - corner)[0])
    assert shift == pytest.approx(0.003 * r, rel=1e-12)


def test_prism_map_inverse_and_jacobian():
    # the thin prism: x_u gains r_n rho^2 (s1, s2), the same direction everywhere
    rng = np.random.default_rng(4)
    x = rng.uniform(-500, 500, (200, 2))
    k1, k2, c, r, s = -0.02, 0.001, (-55.0, -81.0), 667.0, (-0.001, 0.002)
    xu = radial_undistort(x, k1, k2, c, r, s)
    d = x - c
    rho2 = (d**2).sum(axis=1, keepdims=True) / r**2
    np.testing.assert_allclose(xu - radial_undistort(x, k1, k2, c, r), r * rho2 * np.array(s), rtol=0, atol=1e-10)
    # Newton's method stops at a step below 1e-10 px, the error left about its square
    assert np.max(np.abs(radial_distort(xu, k1, k2, c, r, s) - x)) < 1e-11
    # a prism too strong for the field is refused, not inverted wrongly
    with pytest.raises(ValueError, match="too large"):
        radial_distort(xu, k1, k2, c, r, (0.05, 0.05))
    h = 1e-5
    J = radial_jacobian(x, k1, k2, c, r, s)
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        fd = (radial_undistort(x + e, k1, k2, c, r, s) - radial_undistort(x - e, k1, k2, c, r, s)) / (2 * h)
        assert np.max(np.abs(J[:, :, k] - fd)) < 1e-8
    cal = phasepose.CameraCalibration(k1=k1, k2=k2, center_px=c, radius_px=r, s1=s[0], s2=s[1])
    assert np.allclose(cal.distort(cal.undistort(x)), x, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="thin prism"):
        phasepose.CameraCalibration(radius_px=r, s1=0.07)


def test_resampling_maps_follow_the_exact_inverse():
    shape = (300, 420)
    T = FieldMap(0.004, -0.001, (-30.0, 20.0), half_diagonal(shape), np.array([[1.002, 0.0025], [0.0025, 0.998]]))
    _, _, mx, my, valid = remap_maps(T, shape)
    H, W = shape
    X, Y = np.meshgrid(np.arange(W) - (W - 1) / 2, np.arange(H) - (H - 1) / 2)
    exact = T.inverse(np.stack([X, Y], -1))
    # splines on an 8 px grid of a smooth polynomial field: far below the 1e-4 px aimed at
    assert np.max(np.abs(mx - (W - 1) / 2 - exact[..., 0])) < 2e-6
    assert np.max(np.abs(my - (H - 1) / 2 - exact[..., 1])) < 2e-6
    assert valid[H // 2, W // 2] and not valid[0, 0]


# The tiles ---------------------------------------------------------------------------------------


def test_tiles_measure_the_map_at_their_centres_against_the_prediction():
    # The rigid fit of an undistorted render, and the same lattice rendered through a lens T.
    # Against a predicted map T_p, a tile at x_c measures T_p(x_c) plus about the mean over
    # the tile of the misfit T - T_p: exactly T(x_c) when T_p = T, whatever T's curvature.
    shape = (400, 480)
    base = lr.Field(center_um=(2.0, -1.5), theta=0.2, pixel_um=1.0)
    opts = lens_options(PERIODIC, {})
    prep, _, _, fit = periodic_stages(lr.render(PERIODIC, base, shape), roi=None, mask=None,
                                      period_range_px=opts["period_range_px"], harmonics=True,
                                      false_alarm=opts["false_alarm"], min_snr=opts["min_snr"], weighting="auto")
    img = lr.render(PERIODIC, lr.Field(center_um=(2.0, -1.5), theta=0.2, pixel_um=1.0, k1=0.006,
                                       lens_center_px=(-40.0, 30.0)), shape)
    img = img - img.mean()
    R = half_diagonal(shape)
    T = FieldMap(0.006, 0.0, (-40.0, 30.0), R)
    for pred in (FieldMap(radius=R), FieldMap(0.005, 0.0, (-35.0, 25.0), R), T):
        tiles = tile_phases(img, None, prep.xi, fit, None if pred.identity else pred)
        assert len(tiles.centers) == 16
        misfit_mean, misfit_c = [], []
        for (x0, x1, y0, y1), xc in zip(tiles.bounds, tiles.centers):
            g = np.stack(np.meshgrid(np.linspace(x0, x1, 25), np.linspace(y0, y1, 25)), -1).reshape(-1, 2)
            misfit_mean.append((T.forward(g) - pred.forward(g)).mean(0))
            misfit_c.append(T.forward(xc[None])[0] - pred.forward(xc[None])[0])
        expected = pred.forward(tiles.centers) + np.array(misfit_mean)
        curvature = np.max(np.abs(np.array(misfit_mean) - np.array(misfit_c)))
        err = np.max(np.abs(tiles.positions - expected))
        # noise-free: the tile fit's second-order terms leave 2e-4 px; "about the mean" is
        # within 10 % of the curvature term (0.05 px without a prediction)
        assert err < 0.1 * curvature + 3e-4, (err, curvature)
    assert np.max(np.abs(tiles.positions - T.forward(tiles.centers))) < 3e-4


# The pose through a lens -------------------------------------------------------------------------


@pytest.mark.parametrize("lens_center, shear, aniso", [((-60.0, -65.0), 0.0, 0.0), ((80.0, -40.0), 0.005, 0.003)])
def test_periodic_through_lens_and_affine(lens_center, shear, aniso):
    shape = (448, 512)
    k1 = lr.lens_for_corner_shift(2.0, shape, lens_center)
    fld = lr.Field(center_um=(3.3, 1.1), theta=0.25, pixel_um=1.0, strain=lr.strain(shear, aniso, 0.4), k1=k1,
                   lens_center_px=lens_center)
    img = lr.render(PERIODIC, fld, shape, noise=20.0, rng=1)
    rigid = phasepose.measure(img, PERIODIC, field="rigid")
    m = phasepose.measure(img, PERIODIC, field="lens")
    # the default finds the lens by itself (the affine test, then the tiles' curvature); it
    # starts from the map fitted to the test's tiles, field="lens" from the identity: both
    # stop once the correction is below 1e-4 px (1e-4 um at 1 um/px)
    auto = phasepose.measure(img, PERIODIC)
    assert auto.field.model == "lens" and auto.center_um == pytest.approx(m.center_um, abs=1e-4)
    err, dth = _centre_error_px(m, fld, shape, 9.0)
    # sigma of the centre ~ 2e-4 px here; the Done-when bound is 0.003 px at most, 20 urad
    assert err < 0.002, err
    assert abs(dth) < 20e-6, dth
    assert err < 0.1 * _centre_error_px(rigid, fld, shape, 9.0)[0]
    assert abs(dth) < 5 * m.sigma_theta_rad + 1e-6
    assert -math.pi / 4 < m.theta_rad <= math.pi / 4 and not m.absolute


def _coded_lens_render():
    shape = (448, 512)
    lc = (-90.0, 40.0)
    k1 = lr.lens_for_corner_shift(2.0, shape, lc)
    fld = lr.Field(center_um=(40_123.4, 35_678.9), theta=1.9, pixel_um=1.0, strain=lr.strain(0.004, -0.002, 1.0),
                   k1=k1, lens_center_px=lc)
    return lr.render(CODED, fld, shape, noise=20.0, rng=2), fld, shape, k1, lc


def test_coded_through_lens_decodes_and_measures():
    img, fld, shape, k1, lc = _coded_lens_render()
    res = lens_field(img, CODED, options=lens_options(CODED, {}))
    m = res.measurement
    err, dth = _centre_error_px(m, fld, shape)
    assert m.absolute
    assert m.decoding.col_index == round(fld.truth(shape)[0][0] / 9.0)
    assert m.decoding.row_index == round(fld.truth(shape)[0][1] / 9.0)
    assert err < 0.003, err
    assert abs(dth) < 20e-6, dth
    # the lens found within a few of its sigmas (noise 20 grey levels of 2400)
    cal = res.calibration
    assert abs(cal.k1 - k1) < 4 * cal.sigma_k1 + 1e-5
    assert np.all(np.abs(np.array(cal.center_px) - lc) < 4 * np.array(cal.sigma_center_px) + 0.5)


def test_lens_path_recovers_a_thin_prism():
    # a lens with a thin prism of about the size measured on the shared real image
    # (docs/lens.md): field="lens" finds k1, the centre and the prism within a few sigmas,
    # the pose within the bounds of the radial case; the default takes the lens path.
    shape = (448, 512)
    lc, prism = (-60.0, -65.0), (-0.0015, 0.003)
    k1 = lr.lens_for_corner_shift(2.0, shape, lc)
    fld = lr.Field(center_um=(3.3, 1.1), theta=0.25, pixel_um=1.0, strain=lr.strain(0.003, 0.0, 0.4), k1=k1,
                   lens_center_px=lc, prism=prism)
    img = lr.render(PERIODIC, fld, shape, noise=20.0, rng=6)
    res = lens_field(img, PERIODIC, options=lens_options(PERIODIC, {}))
    m = res.measurement
    err, dth = _centre_error_px(m, fld, shape, 9.0)
    # as for the radial lens: sigma ~2e-4 px, the Done-when bound 0.003 px, 20 urad
    assert err < 0.002 and abs(dth) < 20e-6, (err, dth)
    cal = res.calibration
    assert np.all(np.abs(np.subtract(cal.prism, prism)) < 4 * np.array(cal.sigma_prism)), (cal.prism, cal.sigma_prism)
    assert abs(cal.k1 - k1) < 4 * cal.sigma_k1
    # the default measures its first tiles against the raw image's own fit through the test
    # tiles' map (another pass of tiles than field="lens" from the identity): the centre the
    # same within the iteration's 1e-4 px (1e-4 um at 1 um/px), the prism within half its
    # sigma (0.3 sigma here)
    auto = phasepose.measure(img, PERIODIC)
    assert auto.field.model == "lens" and auto.center_um == pytest.approx(m.center_um, abs=1e-4)
    assert np.all(np.abs(np.subtract(auto.field.lens.prism, cal.prism)) < 0.5 * np.array(cal.sigma_prism))


def test_decentring_is_a_shift_of_the_centre():
    # Brown's decentring term about c with k2 = 0 is exactly a radial lens about
    # c + delta, delta = -(p1, p2) r_n / k1, up to an affine map (docs/lens.md, "The model"):
    # the lens path finds that centre and the pose, with no prism
    shape = (448, 512)
    lc, delta = (-60.0, -65.0), np.array([15.0, -10.0])
    k1 = lr.lens_for_corner_shift(2.0, shape, lc)
    rn = half_diagonal(shape)
    fld = lr.Field(center_um=(3.3, 1.1), theta=0.25, pixel_um=1.0, k1=k1, lens_center_px=lc,
                   decentring=tuple(-k1 * delta / rn))
    img = lr.render(PERIODIC, fld, shape, noise=20.0, rng=7)
    res = lens_field(img, PERIODIC, options=lens_options(PERIODIC, {}))
    err, dth = _centre_error_px(res.measurement, fld, shape, 9.0)
    assert err < 0.002 and abs(dth) < 20e-6, (err, dth)
    cal = res.calibration
    assert np.all(np.abs(np.subtract(cal.center_px, np.add(lc, delta))) < 4 * np.array(cal.sigma_center_px)), \
        (cal.center_px, cal.sigma_center_px)
    assert np.all(np.abs(cal.prism) < 4 * np.array(cal.sigma_prism))


def test_lens_fits_rule():
    from phasepose._lens import LENS_MAX_MISFIT_PX, LENS_MAX_MISFIT_SHARE, lens_fits

    assert lens_fits(0.009, 0.01, LENS_MAX_MISFIT_PX, LENS_MAX_MISFIT_SHARE)  # within the absolute bound
    assert lens_fits(0.05, 1.5, LENS_MAX_MISFIT_PX, LENS_MAX_MISFIT_SHARE)  # the lens takes up 99.9 %
    assert not lens_fits(0.05, 0.3, LENS_MAX_MISFIT_PX, LENS_MAX_MISFIT_SHARE)  # 97 %: not enough
    assert not lens_fits(math.inf, math.inf, LENS_MAX_MISFIT_PX, LENS_MAX_MISFIT_SHARE)


REAL = sample_data_dir() / "megarena-12bit-9um.jpg"


@pytest.mark.skipif(not REAL.exists(), reason="the real sample image is absent (set PHASEPOSE_SAMPLE_DATA: see the README)")
def test_real_image_default_goes_through_its_lens_and_agrees_with_its_crop():
    # docs/benchmarks.md, "Lens", "Real image": the default takes the lens path (a lens and
    # prism leave its tiles 0.05 px off, against 1.5 px off the best affine map) and the
    # pose at the centre agrees with the central 256^2 crop's own to 0.006 period, 0.03
    # mrad; the bounds are those of docs/benchmarks.md (0.011 period, 0.2 mrad).
    img = cv2.imread(str(REAL), cv2.IMREAD_UNCHANGED)
    H, W = img.shape
    m = phasepose.measure(img, PERIODIC)
    crop = phasepose.measure(img[H // 2 - 128: H // 2 + 128, W // 2 - 128: W // 2 + 128], PERIODIC)
    assert m.field.model == "lens"
    d = np.subtract(m.center_um, crop.center_um)
    d -= 9.0 * np.round(d / 9.0)
    assert np.hypot(*d) / 9.0 < 0.011
    assert abs(m.theta_rad - crop.theta_rad) < 0.2e-3
    # the prism is many sigmas from nil: the data call for it
    assert np.all(np.abs(m.field.lens.prism) > 5 * np.array(m.field.lens.sigma_prism))


def test_ideal_image_gives_the_rigid_measurement():
    shape = (320, 384)
    fld = lr.Field(center_um=(1.7, -2.2), theta=-0.15, pixel_um=1.0)
    img = lr.render(PERIODIC, fld, shape, noise=20.0, rng=4)
    m0 = phasepose.measure(img, PERIODIC)
    m = phasepose.measure(img, PERIODIC, field="lens")
    d = np.asarray(m.center_um) - np.asarray(m0.center_um)
    # no lens, no shear: the field found is nil within its noise, the pose the rigid one's.
    # On the same pixels the rigid fit is efficient here, so the difference of the two has
    # the variance sigma_lens^2 - sigma_rigid^2 (the field's own uncertainty at the centre,
    # prism included, is most of the lens path's sigma); 3.5 sigma per axis (0.05 % each),
    # plus 0.1 nm for the resampling's deterministic error.
    sd = np.sqrt(np.maximum(np.array([m.sigma_center_u_um, m.sigma_center_v_um]) ** 2
                            - np.array([m0.sigma_center_u_um, m0.sigma_center_v_um]) ** 2, 0.0))
    assert np.all(np.abs(d) < 3.5 * sd + 1e-4), (d, sd)
    assert abs(m.theta_rad - m0.theta_rad) < 3 * m0.sigma_theta_rad
    assert m.sigma_center_u_um >= m0.sigma_center_u_um * 0.9


def test_calibrated_path_and_its_errors():
    shape = (320, 384)
    lc = (30.0, -20.0)
    k1 = lr.lens_for_corner_shift(2.0, shape, lc)
    fld = lr.Field(center_um=(1.7, -2.2), theta=-0.15, pixel_um=1.0, k1=k1, lens_center_px=lc)
    img = lr.render(PERIODIC, fld, shape, noise=20.0, rng=5)
    cal = phasepose.CameraCalibration(k1=k1, center_px=lc, shape_px=shape)
    m = phasepose.measure(img, PERIODIC, calibration=cal)
    err, dth = _centre_error_px(m, fld, shape, 9.0)
    assert err < 0.002 and abs(dth) < 20e-6, (err, dth)
    with pytest.raises(ValueError, match="calibration is for 300 x 384 px frames"):
        phasepose.measure(img, PERIODIC, calibration=phasepose.CameraCalibration(k1=k1, shape_px=(300, 384)))
    with pytest.raises(ValueError, match="calibration must be a phasepose.CameraCalibration"):
        phasepose.measure(img, PERIODIC, calibration={"k1": k1})
    with pytest.raises(ValueError, match="estimator"):
        phasepose.measure(img, CODED, field="lens", estimator="vernier")
    with pytest.raises(ValueError, match="field='lens' estimates the lens"):
        phasepose.measure(img, PERIODIC, field="lens", calibration=cal)


def test_lanczos_resampling_is_the_accurate_choice():
    # A noise-free render resampled through its true map, measured by the rigid path: the
    # pose at the raw centre with each kernel (docs/method.md, "Lens distortion", 3.)
    shape = (448, 512)
    lc = (-60.0, -65.0)
    k1 = lr.lens_for_corner_shift(2.0, shape, lc)
    fld = lr.Field(center_um=(3.3, 1.1), theta=0.2, pixel_um=1.0, k1=k1, lens_center_px=lc)
    img = lr.render(PERIODIC, fld, shape).astype(np.float32)
    T = FieldMap(k1, 0.0, lc, half_diagonal(shape))
    mx, my, *_ = remap_maps(T, shape)
    p0 = fld.truth(shape)[0]
    errors = {}
    for kernel in (cv2.INTER_CUBIC, cv2.INTER_LANCZOS4):
        out = cv2.remap(img, mx, my, kernel, borderMode=cv2.BORDER_REPLICATE)
        m = phasepose.measure(out, PERIODIC, roi=(8, shape[0] - 8, 8, shape[1] - 8))
        c, s = math.cos(m.theta_rad), math.sin(m.theta_rad)
        centre = np.asarray(m.center_um) + m.pixel_size_um * np.array([[c, s], [-s, c]]) @ T.forward(np.zeros((1, 2)))[0]
        d = centre - p0
        errors[kernel] = float(np.hypot(*(d - 9.0 * np.round(d / 9.0))))
    # measured here: cubic 3.7e-3 px, Lanczos-4 1.6e-4 px (at 856 x 1024 px with shear 4e-4 and
    # 2e-5 px, docs/benchmarks.md, "Lens"); the bound is half the 1e-3 px aimed at
    assert errors[cv2.INTER_LANCZOS4] < 5e-4, errors
    assert errors[cv2.INTER_LANCZOS4] < errors[cv2.INTER_CUBIC] / 4


def test_default_finds_the_lens_of_synth_renders_and_stacks_follow_it():
    # synth's renderer (an independent model of the same lens, FIELD definitions of
    # docs/conventions.md): the default measure takes the lens path by itself, recovers the
    # lens, and a stack measured by default gives each frame's single-frame result.
    import synth

    shape = (448, 512)
    lens = synth.Distortion.barrel(2.0, shape, center_px=(-60.0, -65.0))
    cam = synth.Camera(shape=shape, pixel_size_um=1.0, distortion=lens)
    poses = [(0.3 * i, 0.1 * i, 0.2) for i in range(3)]
    frames = np.array([synth.render(PERIODIC, p, cam, rng=i) for i, p in enumerate(poses)])
    res = phasepose.measure_stack(frames, PERIODIC)
    for i, pose in enumerate(poses):
        m = phasepose.measure(frames[i], PERIODIC)
        assert m.field.model == "lens"
        truth = synth.local_pose(pose, cam)
        d = (np.subtract(m.center_um, truth.center_um) + 4.5) % 9.0 - 4.5
        # the centre's sigma is ~2.4e-4 um here; the bound of docs/method.md is 0.003 px
        assert np.hypot(*d) < 0.003 and abs(m.theta_rad - truth.theta_rad) < 20e-6
        assert abs(m.field.lens_k1 - lens.k1) < 5 * math.sqrt(m.field.lens.covariance[0, 0])
        assert res.table["field_model"][i] == "lens" and res.table["x_um"][i] == m.x_um


def test_a_calibration_makes_its_error_jacobian_once_and_frames_stay_the_same(monkeypatch):
    shape = (320, 384)
    lc = (30.0, -20.0)
    k1 = lr.lens_for_corner_shift(2.0, shape, lc)
    fld = lr.Field(center_um=(1.7, -2.2), theta=-0.15, pixel_um=1.0, k1=k1, lens_center_px=lc)
    img = lr.render(PERIODIC, fld, shape, noise=20.0, rng=5)
    cal = phasepose.CameraCalibration(k1=k1, center_px=lc, shape_px=shape, covariance=np.diag([1e-8] * 6))
    calls = []
    fresh = _lens._error_jacobian

    def counted(*a):
        calls.append(a)
        return fresh(*a)

    monkeypatch.setattr(_lens, "_error_jacobian", counted)
    monkeypatch.setattr(_lens, "_ERROR_JACOBIANS", _lens._Recent(8))
    m1 = phasepose.measure(img, PERIODIC, calibration=cal)
    res = phasepose.measure_stack(np.array([img, img + 1.0, img]), PERIODIC, calibration=cal, unwrap=False)
    assert len(calls) == 1  # four frames through one calibration: one Jacobian
    # the kept one is the fresh computation (read-only), and the frames' results are those of a
    # fresh computation: the same image gives the same pose and sigmas, bit for bit
    (p, radius, shp), = calls
    E = _lens._field_error_jacobian(p, radius, shp)
    assert not E.flags.writeable and np.array_equal(E, fresh(p, radius, shp))
    m2 = phasepose.measure(img, PERIODIC, calibration=cal)
    assert (m2.x_um, m2.y_um, m2.theta_rad, m2.sigma_x_um, m2.sigma_theta_rad) == (
        m1.x_um, m1.y_um, m1.theta_rad, m1.sigma_x_um, m1.sigma_theta_rad)
    assert res.table["x_um"][2] == m1.x_um and res.table["sigma_x_um"][2] == m1.sigma_x_um
    # lens estimates of other frames in between (their own fields, several each) do not push
    # the calibration's maps and Jacobian out
    maps = len(_lens._MAP_CACHE.items)
    for _ in range(3):
        phasepose.measure(img, PERIODIC, field="lens")
    n = len(calls)
    phasepose.measure(img, PERIODIC, calibration=cal)
    assert len(calls) == n and len(_lens._MAP_CACHE.items) == maps


def _coded_stage(shape=(448, 512), rng=2):
    fld = lr.Field(center_um=(40_123.4, 35_678.9), theta=1.9, pixel_um=1.0)
    img = lr.render(CODED, fld, shape, noise=20.0, rng=rng)
    opts = lens_options(CODED, {})
    return img, opts, _lens.measure_stage(img, CODED, None, opts, None)


def test_a_known_lattice_and_decoding_are_checked_before_they_are_used():
    img, opts, st = _coded_stage()
    m0 = st.measurement
    # the lattice as it is: the measurement from it is the full one's, within a small
    # fraction of its sigma (the crop fitted from the prediction, not from the carriers;
    # a tracked frame differs from its single-frame measurement by up to 0.05 sigma,
    # docs/benchmarks.md, "Tracked stacks")
    known = _lens.Known(st.fit, st.decoded, np.eye(2), np.zeros(2))
    kn = _lens.measure_known(img, CODED, None, opts, None, known)
    assert kn is not None
    m = kn.measurement
    assert (m.decoding.row_index, m.decoding.col_index) == (m0.decoding.row_index, m0.decoding.col_index)
    assert abs(m.x_um - m0.x_um) < 0.05 * m0.sigma_x_um and abs(m.y_um - m0.y_um) < 0.05 * m0.sigma_y_um
    assert abs(m.theta_rad - m0.theta_rad) < 0.05 * m0.sigma_theta_rad
    # predicted one period off along either axis (the cells then disagree with the decoded
    # indices), or 0.4 period off (the cells are read between the dots and the crop fit
    # leaves its start by more than a quarter period): never trusted
    period = 2 * math.pi / st.fit.kappa
    K = st.fit.carrier_matrix()
    for shift in (period * K[0] / st.fit.kappa, period * K[1] / st.fit.kappa, -period * K[1] / st.fit.kappa,
                  0.4 * period * K[0] / st.fit.kappa):
        assert _lens.measure_known(img, CODED, None, opts, None, _lens.Known(st.fit, st.decoded, np.eye(2), shift)) is None
    # ... and the stage falls back to the full measurement, which decodes afresh
    off = _lens.Known(st.fit, st.decoded, np.eye(2), period * K[0] / st.fit.kappa)
    again = _lens.measure_stage(img, CODED, None, opts, None, known=off).measurement
    assert (again.x_um, again.y_um) == (m0.x_um, m0.y_um)


@pytest.mark.parametrize("start_pass", [True, False])
def test_the_lens_path_remeasures_from_what_it_knows(monkeypatch, start_pass):
    img = _coded_lens_render()[0]
    if not start_pass:  # the first tiles against the lattice predicted in the image resampled through the start
        monkeypatch.setattr(_lens, "START_PASS_MAX_AFFINE_PX", 0.0)
    used = []
    known = _lens.measure_known

    def counted(*a, **k):
        st = known(*a, **k)
        used.append((st is not None, st is not None and st.measurement is None))
        return st

    monkeypatch.setattr(_lens, "measure_known", counted)
    m = phasepose.measure(img, CODED)
    assert m.field.model == "lens" and used and all(ok for ok, _ in used)
    # without the start pass, the first tiles are against the predicted lattice (no fit)
    assert used[0][1] is not start_pass
    # against the full measurement at every step
    monkeypatch.setattr(_lens, "measure_known", lambda *a, **k: None)
    m_full = phasepose.measure(img, CODED)
    assert abs(m.x_um - m_full.x_um) < 0.1 * m.sigma_x_um and abs(m.y_um - m_full.y_um) < 0.1 * m.sigma_y_um
    assert abs(m.theta_rad - m_full.theta_rad) < 0.1 * m.sigma_theta_rad
    assert m.sigma_x_um == pytest.approx(m_full.sigma_x_um, rel=0.01)


def test_maps_on_the_pixel_grid_are_their_closed_forms():
    xs, ys = np.arange(37) - 18.0 + 0.25, np.arange(29) * 7.0 - 90.0
    pts = np.stack(np.meshgrid(xs, ys), axis=-1)
    T = FieldMap(-0.02, 1e-4, (-55.0, -80.0), 667.0, np.array([[1.001, 0.0007], [0.0007, 0.999]]), (-1e-3, 2e-3))
    np.testing.assert_allclose(T.grid(xs, ys), T.forward(pts), rtol=0, atol=1e-11)
    p = np.array([0.3, -0.2, 1.001, 0.002, -0.001, 0.998, -55.0, -80.0, -0.02, 1e-4, -1e-3, 2e-3])
    L = _lens._LensAffineMap(p, 667.0)
    np.testing.assert_allclose(L.grid(xs, ys), L.forward(pts), rtol=0, atol=1e-11)
