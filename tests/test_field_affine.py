"""The affine field model: the lattice fit with both carriers free, the score test that
chooses it, and the local pose it reports (docs/method.md, "The field model").

Oracle: lattices of Gaussian dots evaluated analytically at the pixel centres mapped to the
pattern by a known affine map ``p(x) = c + J x`` (``J = s R(theta)^T [[1 + a, g], [g, 1 -
a]]``, so the local pose at the image centre is exactly ``c``, ``theta``, and the
stretch's anisotropy ``a`` and shear ``g``); the renderer is examples/benchmark_field.py's. Dots of sigma 0.2 period have harmonics of
order n of relative amplitude exp(-0.79 n^2): above the 4th (3e-6) they are below any
figure tested here, so the model of phasepose describes these images completely.
"""

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

import phasepose
from phasepose._geometry import local_pose, rotation_matrix
from phasepose._lattice import fit_lattice
from phasepose._pipeline import AFFINE_MIN_DISPLACEMENT_PX

# the renderer of examples/benchmark_field.py: one oracle for the tests and the benchmark
_spec = importlib.util.spec_from_file_location(
    "benchmark_field", Path(__file__).resolve().parent.parent / "examples" / "benchmark_field.py")
_bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_bench)
affine_render, jacobian = _bench.affine_render, _bench.jacobian

PER = phasepose.PeriodicPattern(period_um=9.0)
COD = phasepose.MegarenaPattern(period_um=9.0, code_depth=12)


def periodic_error(m, c, s):
    """Error of the centre point of a periodic measurement, px (modulo the period)."""
    P = PER.period_um
    return ((np.array(m.center_um) - c + P / 2) % P - P / 2) / s


# --- the local pose of a map ---------------------------------------------------------------------


def test_local_pose_of_a_rigid_map_is_its_rotation_and_scale():
    # J = s R(theta)^T for the rigid pose (docs/conventions.md): the sign of theta checked
    lp = local_pose(0.6 * rotation_matrix(-2.5).T)
    assert lp.theta == pytest.approx(-2.5, abs=1e-15)
    assert lp.scale == pytest.approx(0.6, rel=1e-15)
    assert (lp.anisotropy, lp.shear) == pytest.approx((0.0, 0.0), abs=1e-15)
    assert lp.tilt == pytest.approx(0.0, abs=1e-7)


def test_symmetric_shear_does_not_turn_theta():
    for a, g in [(0.003, 0.0), (0.0, 0.005), (-0.02, 0.04)]:
        lp = local_pose(jacobian(0.5, 0.7, a, g))
        assert lp.theta == pytest.approx(0.7, abs=1e-15)
        assert (lp.anisotropy, lp.shear) == pytest.approx((a, g), rel=1e-12)
        assert lp.scale == pytest.approx(0.5 * math.sqrt((1 + a) * (1 - a) - g * g), rel=1e-14)


def test_tilt_of_a_foreshortened_target():
    # a target tilted by tau about the camera's y axis: seen foreshortened along x, so one
    # pixel covers 1 / cos(tau) more of it along x
    tau = math.radians(4.4)
    J = 0.6 * rotation_matrix(0.3).T @ np.diag([1 / math.cos(tau), 1.0])
    lp = local_pose(J)
    assert lp.tilt == pytest.approx(tau, rel=1e-10)
    assert lp.tilt_direction == pytest.approx(0.0, abs=1e-10)


def test_local_pose_refuses_a_mirror_image():
    with pytest.raises(ValueError, match="determinant"):
        local_pose(np.diag([1.0, -1.0]))


# --- noise-free affine lattices ------------------------------------------------------------------


@pytest.mark.parametrize("period_px", [6.0, 9.0, 14.0, 20.0])
@pytest.mark.parametrize("a, g", [(0.003, 0.0), (0.0, 0.005), (0.003, 0.005), (-0.002, -0.004)])
def test_affine_lattice_is_measured_exactly(period_px, a, g):
    s = PER.period_um / period_px
    c = np.array([3.1, -2.2])
    img = affine_render(PER, jacobian(s, 0.3, a, g), c, (256, 300))
    m = phasepose.measure(img, PER)  # field="auto"
    assert m.field.model == "affine"
    # measured at most 3e-5 px, 3e-7 rad and 1e-6 of strain: the figures are 0.001 px
    # and 20 urad
    assert np.max(np.abs(periodic_error(m, c, s))) < 1e-4
    assert abs(m.theta_rad - 0.3) < 1e-6
    assert m.field.anisotropy == pytest.approx(a, abs=3e-6)
    assert m.field.shear == pytest.approx(g, abs=3e-6)
    assert m.pixel_size_um == pytest.approx(s * math.sqrt(1 - a * a - g * g), rel=1e-6)
    J = jacobian(s, 0.3, a, g)
    assert np.allclose(m.field.jacobian_um_per_px, J, rtol=0, atol=3e-6 * s)
    # the rigid model of the same image misses the strain: 0.3 px or more at the edges
    r = phasepose.measure(img, PER, field="rigid")
    assert r.field.model == "rigid"
    assert (abs(r.field.anisotropy - a) + abs(r.field.shear - g)) * 150 > 0.3


def test_field_option_is_checked():
    img = affine_render(PER, jacobian(1.0, 0.3), (0.0, 0.0), (128, 128))
    with pytest.raises(ValueError, match="field must be"):
        phasepose.measure(img, PER, field="lens ")


def test_rigid_choice_changes_nothing():
    # a rigid lattice: "auto" keeps the rigid fit, to the bit, and says so
    img = affine_render(PER, jacobian(0.9, -0.2), (1.0, 2.0), (256, 256), noise=20.0, rng=3)
    auto, rigid = phasepose.measure(img, PER), phasepose.measure(img, PER, field="rigid")
    assert auto == rigid
    assert auto.field == rigid.field and auto.field.model == "rigid"
    assert (auto.field.anisotropy, auto.field.shear) == (0.0, 0.0)
    d = auto.to_dict()
    assert d["field_model"] == "rigid" and d["field_score"] == auto.field.score


# --- noisy affine lattices: the stated uncertainty -----------------------------------------------


def test_affine_uncertainty_is_the_scatter():
    # 40 noisy trials: each error over its stated sigma is N(0, 1), so the mean square is
    # chi-square(40) / 40, within [0.47, 1.86] but for 1e-3 of the runs; the mean within
    # 3.5 / sqrt(40) of 0
    s, a, g, th = 1.0, 0.003, 0.005, 0.3
    J = jacobian(s, th, a, g)
    c = np.array([2.0, 1.0])
    z = []
    for k in range(40):
        img = affine_render(PER, J, c, (160, 192), noise=60.0, rng=100 + k)
        m = phasepose.measure(img, PER, field="affine")
        f = m.field
        e = periodic_error(m, c, s) * s
        z.append([e[0] / m.sigma_center_u_um, e[1] / m.sigma_center_v_um, (m.theta_rad - th) / m.sigma_theta_rad,
                  (f.anisotropy - a) / f.sigma_anisotropy, (f.shear - g) / f.sigma_shear])
    z = np.array(z)
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], len(z)) / len(z)
    ms = np.mean(z**2, axis=0)
    assert np.all((ms > lo) & (ms < hi)), ms
    assert np.all(np.abs(z.mean(axis=0)) < 3.5 / math.sqrt(len(z))), z.mean(axis=0)


def test_affine_fit_covariance_is_the_crlb():
    # the fit's own parameters (phases and carriers): the Mahalanobis distance of the error
    # by the stated covariance is chi-square(6) per trial; over 40 trials chi-square(240) /
    # 240 within [0.73, 1.31] but for 1e-3 of the runs. A cosine lattice: the model is exact.
    H, W = 128, 144
    X, Y = np.meshgrid(np.arange(W) - (W - 1) / 2.0, np.arange(H) - (H - 1) / 2.0)
    K = 2 * math.pi / 7.0 * rotation_matrix(0.2).T @ np.array([[1.004, 0.006], [0.006, 0.996]])
    phi = np.array([0.5, -1.0])
    p1, p2 = K[0, 0] * X + K[0, 1] * Y + phi[0], K[1, 0] * X + K[1, 1] * Y + phi[1]
    clean = 40 * np.cos(p1) + 40 * np.cos(p2) + 10 * np.cos(p1 + p2) + 10 * np.cos(p1 - p2)
    orders = np.array([[1, 0], [0, 1], [1, 1], [1, -1]])
    rng = np.random.default_rng(5)
    d2 = []
    for _ in range(40):
        img = (clean + rng.normal(0, 30, clean.shape)).astype(np.float32)
        f = fit_lattice(img, (X[0], Y[:, 0]), None, kappa=2 * math.pi / 7.0, theta=0.2, phi=phi, orders=orders,
                        field="affine", weighting="uniform", estimate_variance=False)
        assert f.converged and f.field == "affine"
        e = np.concatenate([f.phi - phi, (f.carriers - K).ravel()])
        d2.append(e @ np.linalg.solve(f.cov, e))
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], 6 * len(d2)) / (6 * len(d2))
    assert lo < np.mean(d2) / 6 < hi


# --- the score test: its false-alarm rate and its power -------------------------------------------


def test_score_statistic_is_chi_square_on_a_rigid_lattice():
    # the rigid fit's score statistic on 120 noisy rigid lattices: chi-square with 2 degrees
    # of freedom. Its 10 % point (4.61) is passed by a binomial(120, 0.1) count, within
    # [3, 24] but for 1e-3 of the runs; its mean (2) within 2 +- 3.3 * 2 / sqrt(120).
    H, W = 128, 144
    X, Y = np.meshgrid(np.arange(W) - (W - 1) / 2.0, np.arange(H) - (H - 1) / 2.0)
    K = 2 * math.pi / 7.3 * rotation_matrix(0.3).T
    phi = np.array([0.4, -1.1])
    p1, p2 = K[0, 0] * X + K[0, 1] * Y + phi[0], K[1, 0] * X + K[1, 1] * Y + phi[1]
    # a harmonic left out of the model (2, 0), as the taper of a real fit must cope with
    clean = 30 * np.cos(p1) + 30 * np.cos(p2) + 8 * np.cos(p1 + p2) + 8 * np.cos(p1 - p2) + 5 * np.cos(2 * p1)
    orders = np.array([[1, 0], [0, 1], [1, 1], [1, -1]])
    from phasepose._lattice import edge_taper
    rng = np.random.default_rng(2)
    score = []
    for k in range(120):
        img = (clean + rng.normal(0, 20, clean.shape)).astype(np.float32)
        taper = (edge_taper(W, 14), edge_taper(H, 14)) if k % 2 else None
        f = fit_lattice(img, (X[0], Y[:, 0]), None, kappa=2 * math.pi / 7.3, theta=0.3, phi=phi, orders=orders,
                        taper=taper, weighting="uniform", estimate_variance=False)
        score.append(f.score)
    score = np.array(score)
    lo, hi = stats.binom.ppf([0.0005, 0.9995], len(score), 0.1)
    assert lo <= np.sum(score > stats.chi2.ppf(0.9, 2)) <= hi
    assert abs(score.mean() - 2.0) < 3.3 * 2.0 / math.sqrt(len(score))


def test_auto_keeps_rigid_lattices_rigid():
    # 60 noisy rigid renders of phasepose's own defaults (square dots through the camera
    # model are not needed: Gaussian dots, a complete model): auto chooses the affine model
    # with probability 1e-3 at most, so more than one choice among 60 would happen in 2e-3
    # of the runs
    affine = 0
    for k in range(60):
        th = -0.7 + 1.4 * k / 60
        img = affine_render(PER, jacobian(0.9, th), (0.3 * k, -0.1 * k), (128, 128), noise=30.0, rng=k)
        affine += phasepose.measure(img, PER).field.model == "affine"
    assert affine <= 1


def test_auto_finds_a_small_strain():
    # a strain of 3e-4 (a 2.5 deg tilt) on 256 x 300 px moves the corners by 0.06 px, six
    # times the floor of the test, and is some 30 standard deviations: it is found every time
    s, a = 1.0, 3e-4
    J = jacobian(s, 0.3, a, 0.0)
    assert a * math.hypot(128, 150) > 5 * AFFINE_MIN_DISPLACEMENT_PX
    for k in range(8):
        img = affine_render(PER, J, (1.0, 1.0), (256, 300), noise=30.0, rng=200 + k)
        m = phasepose.measure(img, PER)
        assert m.field.model == "affine"
        assert abs(m.field.anisotropy - a) < 4 * m.field.sigma_anisotropy


# --- coded targets: the cells read along the affine lattice ---------------------------------------


@pytest.mark.parametrize("period_px", [6.0, 14.0, 20.0])
@pytest.mark.parametrize("a, g", [(0.0, 0.005), (0.003, 0.0)])
def test_sheared_coded_target_decodes_right(period_px, a, g):
    # axes 10 mrad from perpendicular (shear 0.5 %) or anisotropic scale 0.3 %: decoded at
    # the right position, centre within 0.003 px and rotation within 20 urad (the issue's
    # figures; measured at most 1.5e-4 px and 0.3 urad)
    s, th = COD.period_um / period_px, 2.2
    c = np.array([21000.3, 15000.7])
    img = affine_render(COD, jacobian(s, th, a, g), c, (800, 960), noise=3.0, rng=int(period_px))
    m = phasepose.measure(img, COD)
    assert m.absolute and m.field.model == "affine"
    assert np.max(np.abs(np.array(m.center_um) - c)) / s < 0.003
    assert abs(m.theta_rad - th) < 20e-6
    assert (m.field.anisotropy, m.field.shear) == pytest.approx((a, g), abs=1e-5)


def test_field_columns_in_the_pose_table(tmp_path):
    # the CSV carries the field model, strains, tilt and score as written by measure_stack
    frames = np.stack([affine_render(PER, jacobian(0.9, 0.3, 0.003, 0.005), (0.2 * k, 0.0), (160, 192), noise=5.0,
                                     rng=k) for k in range(2)]).astype(np.float32)
    res = phasepose.measure_stack(frames, PER, output=str(tmp_path / "poses.csv"))
    table = phasepose.read_poses(tmp_path / "poses.csv")
    m = phasepose.measure(frames[0], PER)
    assert list(table["field_model"]) == ["affine", "affine"]
    assert table["field_anisotropy"][0] == pytest.approx(m.field.anisotropy, abs=1e-12)
    assert table["field_shear"][0] == pytest.approx(0.005, abs=1e-5)
    assert table["field_tilt_rad"][0] == pytest.approx(m.field.tilt_rad, abs=1e-9)
    assert np.isfinite(table["field_sigma_shear"]).all() and np.isfinite(table["field_score"]).all()
    assert list(res.table["field_model"]) == ["affine", "affine"]
