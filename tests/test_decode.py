"""Absolute decoding of the Megarena target: correct or DecodingError, never a wrong index."""

import math

import numpy as np
import pytest

import phasepose
import synth
from phasepose import DecodingError, MeasurementError, MegarenaPattern
from conftest import pose_looking_at, sample_data_dir

DATA = sample_data_dir()  # $PHASEPOSE_SAMPLE_DATA or ../shared/data


def render_view(pattern, c_um, theta, *, shape=(384, 384), period_px=6.5, rng=0, **camera):
    cam = synth.Camera(shape=shape, pixel_size_um=pattern.period_um / period_px, **camera)
    return synth.render(pattern, pose_looking_at(c_um[0], c_um[1], theta), cam, rng=rng)


def check_absolute(m, c_um, theta, pattern, tol_um):
    assert m.absolute
    dc = np.array(m.center_um) - np.asarray(c_um)
    dth = (m.theta_rad - theta + math.pi) % (2 * math.pi) - math.pi
    assert np.hypot(*dc) < tol_um, dc
    assert abs(dth) < 1e-4, dth
    assert -math.pi < m.theta_rad <= math.pi
    # decoded lattice indices of the dot nearest the centre
    assert m.decoding.col_index == round(c_um[0] / pattern.period_um)
    assert m.decoding.row_index == round(c_um[1] / pattern.period_um)


@pytest.mark.parametrize("theta", [0.1, 1.7, -2.9, -1.3, math.pi])
def test_all_quadrants_12bit_far_on_the_target(theta):
    pat = MegarenaPattern(period_um=9.0, code_depth=12)
    c = (83_456.7, 27_001.3)  # um, far from the origin of the 110.9 mm target
    img = render_view(pat, c, theta, shape=(448, 448), period_px=5.5, rng=1)
    m = phasepose.measure(img, pat)
    # shot + read noise: sigma of the centre ~ 1 nm here; 20 nm is a >10-sigma bound
    check_absolute(m, c, theta, pat, tol_um=0.02)
    assert m.decoding.quadrant == int(round(((theta + math.pi / 4) % (2 * math.pi)) // (math.pi / 2))) % 4


@pytest.mark.parametrize("depth", [8, 10])
def test_other_depths_and_pose_reporting(depth):
    pat = MegarenaPattern(period_um=9.0, code_depth=depth)
    rng = np.random.default_rng(depth)
    c = tuple(rng.uniform(0.2, 0.8, 2) * pat.size_um)
    theta = float(rng.uniform(-math.pi, math.pi))
    img = render_view(pat, c, theta, rng=2)
    m = phasepose.measure(img, pat)
    check_absolute(m, c, theta, pat, tol_um=0.02)
    # pose t is the camera position of the true origin: c = -R^T t
    R = np.array([[math.cos(m.theta_rad), -math.sin(m.theta_rad)], [math.sin(m.theta_rad), math.cos(m.theta_rad)]])
    np.testing.assert_allclose(-R.T @ [m.x_um, m.y_um], m.center_um, atol=1e-9)
    assert m.decoding.bit_errors == (0, 0)
    assert min(m.decoding.bits_visible) >= depth


def test_noise_free_fine_position_is_exact():
    # The missing dots are masked in the fine fit: no bias from them (square dots, 12 bits).
    pat = MegarenaPattern(period_um=9.0, code_depth=12)
    cam = synth.Camera(shape=(400, 400), pixel_size_um=9.0 / 6.7)
    c, theta = (40_003.21, 61_110.87), 0.77
    img = synth.render_with_expected(pat, pose_looking_at(*c, theta), cam, noise=False)[1]
    m = phasepose.measure(img, pat)
    dc = np.array(m.center_um) - c
    # float image: only the truncation of the harmonic model remains (~1e-4 px measured)
    assert np.hypot(*dc) < 1e-3 * cam.pixel_size_um * 10, dc
    assert abs(m.theta_rad - theta) < 1e-6


def test_too_few_periods_refused():
    # 2n periods in view hold only ~2n/3 coding lines: fewer than n bits, must refuse.
    pat = MegarenaPattern(period_um=9.0, code_depth=12)
    img = render_view(pat, (50_000.0, 50_000.0), 0.3, shape=(24 * 6, 24 * 6), period_px=6.0)
    with pytest.raises(DecodingError, match=r"p_wrong = .* exceeds max_p_wrong.*view too small.*readable bits"):
        phasepose.measure(img, pat)


def test_inverted_contrast_refused_when_bright_dots_are_prescribed():
    pat = MegarenaPattern(period_um=9.0, code_depth=10, polarity="bright")
    img = render_view(pat, (12_345.0, 6_789.0), -0.4, pattern_contrast=-0.8)
    with pytest.raises(DecodingError, match=r'dark dots on a bright background.*polarity="dark" or "auto"'):
        phasepose.measure(img, pat)


def test_wrong_code_depth_refused():
    img = render_view(MegarenaPattern(9.0, 10), (12_345.0, 16_789.0), 0.2, shape=(448, 448))
    with pytest.raises(DecodingError):
        phasepose.measure(img, MegarenaPattern(9.0, 12))


def test_heavy_blur_refused():
    pat = MegarenaPattern(period_um=9.0, code_depth=12)
    img = render_view(pat, (50_000.0, 40_000.0), 0.3, psf_sigma_um=3.5)  # sigma 2.5 px at 6.5 px/period
    with pytest.raises(MeasurementError):
        phasepose.measure(img, pat)


def test_guard_bits_still_applies_with_a_deprecation_warning():
    # The former bit-count rule, when asked for, is an additional constraint.
    pat = MegarenaPattern(period_um=9.0, code_depth=8)
    img = render_view(pat, (2_000.0, 3_100.0), 0.5)
    m = phasepose.measure(img, pat)
    with pytest.warns(FutureWarning, match="guard_bits"):
        m3 = phasepose.measure(img, pat, guard_bits=1)
    assert m3.center_um == m.center_um
    with pytest.warns(FutureWarning), pytest.raises(DecodingError, match="vouched"):
        phasepose.measure(img, pat, guard_bits=min(m.decoding.margin) + 50)


def test_dust_specks_do_not_produce_a_wrong_index():
    pat = MegarenaPattern(period_um=9.0, code_depth=12)
    rng = np.random.default_rng(5)
    c, theta = (70_000.5, 20_000.25), -0.9
    img = render_view(pat, c, theta, shape=(448, 448), period_px=5.5, rng=3).astype(float)
    yy, xx = np.mgrid[:448, :448]
    covered = np.zeros(img.shape, bool)
    while covered.mean() < 0.04:  # dark specks covering 4 % of the field
        y0, x0, r = rng.uniform(0, 448), rng.uniform(0, 448), rng.uniform(2, 8)
        covered |= (yy - y0) ** 2 + (xx - x0) ** 2 < r * r
    img[covered] *= 0.2
    try:
        m = phasepose.measure(img, pat)
    except DecodingError:
        return  # refusing is allowed; a wrong index is not
    dc = np.array(m.center_um) - c
    assert np.hypot(*dc) < 0.5, dc  # right cell (dust biases the fine fit a little)


@pytest.mark.skipif(not (DATA / "megarena-12bit-9um.jpg").exists(), reason="the real sample image is absent (set PHASEPOSE_SAMPLE_DATA: see the README)")
def test_real_image_decodes_to_the_reference():
    cv2 = pytest.importorskip("cv2")
    img = cv2.imread(str(DATA / "megarena-12bit-9um.jpg"), cv2.IMREAD_UNCHANGED)
    # the reference is a rigid estimator: so is the one compared with it (the default, field="auto",
    # fits this image's field as affine: the same cells, a centre 0.04 um away)
    m = phasepose.measure(img, MegarenaPattern(period_um=9.0, code_depth=12), field="rigid")
    # Reference (the Vernier library on the sample image, docs/conventions.md, in our conventions):
    # decoded lines (3870, 2973), pattern point at the centre (34827.522, 26759.970) um.
    assert (m.decoding.col_index, m.decoding.row_index) == (3870, 2973)
    assert m.decoding.bit_errors == (0, 0)
    assert m.decoding.p_wrong <= 1e-12
    dc = np.array(m.center_um) - (34827.522, 26759.970)
    # This image has a strong field distortion (local period 14.66 px at the centre, 15.14 px
    # in a corner) and 1.5 mrad of shear between the lattice axes, so estimators that weight
    # the field differently disagree by a fraction of a pixel (0.6 um) at the centre. The
    # bound below is a third of a pixel: still 20x finer than the 9 um period that an
    # indexing error would cost.
    assert np.hypot(*dc) < 0.3, dc
    assert abs(m.theta_rad - 2.998949) < 2e-3
    assert abs(m.pixel_size_um / 0.611845 - 1) < 1e-2


@pytest.mark.skipif(not (DATA / "megarena-12bit-9um.jpg").exists(), reason="the real sample image is absent (set PHASEPOSE_SAMPLE_DATA: see the README)")
def test_real_image_vernier_estimator_matches_the_reference_figures():
    cv2 = pytest.importorskip("cv2")
    img = cv2.imread(str(DATA / "megarena-12bit-9um.jpg"), cv2.IMREAD_UNCHANGED)
    m = phasepose.measure(img, MegarenaPattern(period_um=9.0, code_depth=12), estimator="vernier")
    # Against the reference figures of the sample image (docs/conventions.md) (0.2 um, 2e-4 rad, 1e-4). The
    # reference's theta is its first pattern axis' carrier angle and its pixel size the
    # second axis' period, both of a centre-weighted (Hann) fit; estimator="vernier"
    # computes the same quantities.
    assert (m.decoding.col_index, m.decoding.row_index) == (3870, 2973)
    dc = np.array(m.center_um) - (34827.522, 26759.970)
    assert np.hypot(*dc) < 0.2, dc
    assert abs(m.theta_rad - 2.998949) < 2e-4
    assert abs(m.pixel_size_um / 0.611845 - 1) < 1e-4


def test_vernier_estimator_agrees_with_the_default_on_an_undistorted_render():
    # No distortion, no shear: the two estimators measure the same pose; they differ by
    # their noise (the windowed fundamentals-only fit has a few times the variance).
    pat = MegarenaPattern(period_um=9.0, code_depth=8)
    c = (0.37 * pat.size_um, 0.61 * pat.size_um)
    img = render_view(pat, c, 0.8, shape=(420, 400), period_px=6.0, rng=3)
    a = phasepose.measure(img, pat)
    b = phasepose.measure(img, pat, estimator="vernier")
    assert (a.decoding.row_index, a.decoding.col_index) == (b.decoding.row_index, b.decoding.col_index)
    check_absolute(b, c, 0.8, pat, tol_um=0.05)
    for name in ("theta_rad", "pixel_size_um"):
        diff = getattr(b, name) - getattr(a, name)
        sig = math.hypot(getattr(a, "sigma_" + name), getattr(b, "sigma_" + name))
        assert abs(diff) < 5 * sig, (name, diff, sig)
    dc = np.array(b.center_um) - np.array(a.center_um)
    sig_c = np.hypot([a.sigma_center_u_um, a.sigma_center_v_um], [b.sigma_center_u_um, b.sigma_center_v_um])
    assert np.all(np.abs(dc) < 5 * sig_c), (dc, sig_c)


def test_estimator_argument_is_checked():
    img = render_view(MegarenaPattern(period_um=9.0, code_depth=8), (300.0, 400.0), 0.2, shape=(128, 128))
    with pytest.raises(ValueError, match="estimator"):
        phasepose.measure(img, MegarenaPattern(period_um=9.0, code_depth=8), estimator="best")
    with pytest.raises(ValueError, match="coded targets"):
        phasepose.measure(img, phasepose.PeriodicPattern(period_um=9.0), estimator="vernier")


@pytest.mark.parametrize("p1, p2", [(0.6, 0.3), (0.45, 0.5), (0.7, 0.1)])
def test_orientation_finds_each_of_the_36_super_cell_hypotheses(p1, p2, monkeypatch):
    # Oracle: the class table that each hypothesis (r1, r2, d1, d2) predicts, written from the
    # documented model (class ((m - r) d) mod 3 per axis; (0, 0): no dot; a coding line's
    # class 1: the share p of 1-bits; the rest: 1). Its own table must select it.
    from phasepose._megarena import decoding
    found = []
    for r1 in range(3):
        for r2 in range(3):
            for d1 in (1, -1):
                for d2 in (1, -1):
                    c1 = ((np.arange(3) - r1) * d1) % 3
                    c2 = ((np.arange(3) - r2) * d2) % 3
                    T = np.ones((3, 3))
                    for a in range(3):
                        for b in range(3):
                            if c1[a] == 0 and c2[b] == 0:
                                T[a, b] = 0.0
                            elif c1[a] == 1 or c2[b] == 1:
                                T[a, b] = (p1 if c1[a] == 1 else 1.0) * (p2 if c2[b] == 1 else 1.0)
                    monkeypatch.setattr(decoding, "_class_table", lambda cells, T=T: T)
                    found.append(decoding.orientation(None) == (r1, r2, d1, d2))
    assert all(found)
