"""End-to-end chain (synth.chain): frames, truth, prediction, and the measured pose."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

import phasepose
import synth
from synth import chain
from synth.pcr import PlanarPCR
from synth.pcr import analysis as A


@pytest.fixture(scope="module")
def robot():
    return PlanarPCR.paper()


def _R(a):
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


# --------------------------------------------------------------------------- frames
def test_mounting_composition_matches_explicit_point_maps():
    """Oracle: map pattern points through platform and camera with explicit matrices."""
    mnt = chain.Mounting(pattern_point_um=(5000.0, 7000.0), pattern_angle_rad=0.2,
                         camera_point_um=(30.0, -40.0), camera_angle_rad=-0.3)
    g = np.random.default_rng(0)
    plat = np.column_stack([g.uniform(-3000, 3000, 5), g.uniform(-3000, 3000, 5), g.uniform(-0.05, 0.05, 5)])
    pp = mnt.pattern_pose(plat)
    u = g.uniform(0, 10000, (4, 2))
    for p, q in zip(plat, pp):
        on_platform = (_R(0.2) @ (u - [5000.0, 7000.0]).T).T          # pattern -> platform
        in_base = (_R(p[2]) @ on_platform.T).T + p[:2]                 # platform -> base
        in_cam = (_R(0.3) @ (in_base - [30.0, -40.0]).T).T             # base -> camera
        via_pose = (_R(q[2]) @ u.T).T + q[:2]                          # conventions.md
        # 1e-9 um: float64 rounding of 1e4 um coordinates through three rotations.
        np.testing.assert_allclose(via_pose, in_cam, atol=1e-9, rtol=0)


def test_mounting_inverse_from_centre_point():
    mnt = chain.Mounting(pattern_point_um=(5000.0, 7000.0), pattern_angle_rad=0.2,
                         camera_point_um=(30.0, -40.0), camera_angle_rad=-0.3)
    g = np.random.default_rng(1)
    plat = np.column_stack([g.uniform(-3000, 3000, 6), g.uniform(-3000, 3000, 6), g.uniform(-0.05, 0.05, 6)])
    pp = mnt.pattern_pose(plat)
    c = np.array([-_R(t).T @ q[:2] for q, t in zip(pp, pp[:, 2])])
    back = mnt.platform_pose(c, pp[:, 2])
    np.testing.assert_allclose(back, plat, atol=1e-9, rtol=0)  # um and rad, rounding only
    # The measurement Jacobian against central differences (linear in c: exact; theta: 1e-6 step).
    G = mnt.measurement_jacobian(c[:1], pp[:1, 2])[0]
    h = np.array([1e-3, 1e-3, 1e-6])
    num = np.zeros((3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = h[k]
        hi = mnt.platform_pose(c[:1] + d[:2], pp[:1, 2] + d[2])[0]
        lo = mnt.platform_pose(c[:1] - d[:2], pp[:1, 2] - d[2])[0]
        num[:, k] = (hi - lo) / (2 * h[k])
    # theta column: central-difference error ~ lever * h^2 ~ 1e4 um * 1e-12 = 1e-8 um/rad.
    np.testing.assert_allclose(G, num, atol=1e-6, rtol=1e-9)


def test_validation_messages():
    with pytest.raises(ValueError, match="q_um must be finite actuator positions of shape"):
        chain.Trajectory(q_um=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="frames_per_visit must be an integer >= 1"):
        chain.Trajectory(q_um=np.zeros(3), frames_per_visit=0)
    with pytest.raises(ValueError, match="noisy_actuators must be indices in 0..2"):
        chain.Trajectory(q_um=np.zeros(3), noisy_actuators=(3,))
    with pytest.raises(ValueError, match="vibration_um must be >= 0"):
        chain.Environment(vibration_um=(-1.0, 0.0))
    with pytest.raises(ValueError, match="camera_point_um must be two finite numbers"):
        chain.Mounting(camera_point_um=(math.nan, 0.0))
    with pytest.raises(ValueError, match="cov must be a finite"):
        chain.expected_statistics(np.eye(2), 10)
    with pytest.raises(ValueError, match="positive semi-definite"):
        chain.expected_statistics(-np.eye(3), 10)


# --------------------------------------------------------------------------- truth
def test_truth_follows_the_robot_and_the_noise_models(robot):
    """Actuator draws per visit through the full forward model against J Cov(q) J^T."""
    m = 1500
    tr = chain.Trajectory.repeat((100.0, 0.0, 0.0), m, 2, sigma_q_nm=18.02, noisy_actuators=(0,))
    env = chain.Environment(vibration_um=(0.004, 0.002), vibration_rad=1e-6, drift_um_per_s=(0.001, 0.0))
    sc = chain.Scenario(robot=robot, trajectory=tr, pattern=phasepose.MegarenaPattern(9.0, 12), environment=env)
    t = sc.truth(rng=7)
    assert t.n_frames == 2 * m
    # Frames of a visit share the actuated pose; the commanded pose is the robot's forward.
    np.testing.assert_array_equal(t.robot_pose[0::2], t.robot_pose[1::2])
    np.testing.assert_allclose(t.commanded_pose[0], robot.forward([100.0, 0.0, 0.0]), atol=1e-12)
    np.testing.assert_allclose(t.robot_pose[:3], np.column_stack(robot.forward(t.q_um[:3])), atol=1e-12)
    dq = (t.q_um - t.q_cmd_um)[0::2]
    assert np.all(dq[:, 1:] == 0)
    # Sample variances: relative sd sqrt(2/m) = 3.7 %; 15 % is 4 sd.
    assert abs(dq[:, 0].std() / 18.02e-3 - 1) < 0.15
    dev = (t.robot_pose - t.commanded_pose)[0::2]
    C = chain.robot_covariance(robot, np.array([100.0, 0.0, 0.0]), 18.02, (0,))
    np.testing.assert_allclose(np.diag(np.cov(dev.T)), np.diag(C), rtol=0.15)
    # Vibration and drift on top of the robot pose.
    extra = t.platform_pose - t.robot_pose
    lin = np.column_stack([0.001 * t.time_s, 0 * t.time_s, 0 * t.time_s])
    vib = extra - lin
    np.testing.assert_allclose(vib.std(axis=0, ddof=1), [0.004, 0.002, 1e-6], rtol=0.15)
    np.testing.assert_allclose(t.pattern_pose, sc.mounting.pattern_pose(t.platform_pose), atol=0)
    # Same seed, same truth.
    np.testing.assert_array_equal(sc.truth(rng=7).platform_pose, t.platform_pose)


# --------------------------------------------------------------------------- prediction
def test_expected_statistics_isotropic_and_chi2():
    s = 0.010  # um per axis, 10 nm
    st = chain.expected_statistics(np.diag([s * s, s * s, 4e-12]), 400, rng=0, n_rep=4000)
    # Large n: std_l = s sqrt(2 - pi/2) (Rayleigh distances); the mean over 400 samples is
    # within 0.5 % of it (bias ~1/n, replicate error 0.1 %).
    assert st.std_l_nm_mean == pytest.approx(10 * math.sqrt(2 - math.pi / 2), rel=0.01)
    # std_a: exact chi^2 quantiles; the percentile function inverts them.
    assert st.std_a_urad == pytest.approx(2.0, rel=1e-12)
    assert st.std_a_percentile(st.std_a_urad_5) == pytest.approx(5.0, abs=1e-9)
    assert st.std_a_percentile(st.std_a_urad_95) == pytest.approx(95.0, abs=1e-9)
    lo, hi = np.sqrt(chi2.ppf([0.05, 0.95], 399) / 399) * 2.0
    assert (st.std_a_urad_5, st.std_a_urad_95) == pytest.approx((lo, hi), rel=1e-12)
    assert st.std_l_percentile(st.std_l_nm_5) == pytest.approx(5.0, abs=0.5)


def test_prediction_equals_robot_model_without_measurement(robot):
    """Oracle: synth.pcr.analysis.linear_precision (its own Jacobian product and replicates)."""
    C = chain.robot_covariance(robot, np.array([100.0, 0.0, 0.0]), 18.02, (0,))
    st = chain.expected_statistics(C, 30, rng=1, n_rep=20000)
    lp = A.linear_precision(robot, np.array([100.0, 0.0, 0.0]), 18.02, actuators=(0,), n=30, rng=2, n_rep=20000)
    # Two independent replicate sets of 20000: the means agree to ~0.5 %; 2 % is 4 sd.
    assert st.std_l_nm_mean == pytest.approx(lp.std_l_nm_mean, rel=0.02)
    assert st.std_a_urad_mean == pytest.approx(lp.std_a_urad_mean, rel=1e-9)
    assert st.std_a_urad_95 == pytest.approx(lp.std_a_urad_95, rel=1e-9)


def test_measurement_bound_matches_closed_form_crlb():
    """Oracle: phasepose.crlb, the analytic Fisher matrix of a harmonic lattice model."""
    cam = synth.Camera.ideal(shape=(64, 64), pixel_size_um=1.0)
    pat = phasepose.PeriodicPattern(period_um=8.0, profile="cosine")
    pose = (1.3, -0.7, 0.05)
    b = chain.measurement_bound(pat, pose, cam)
    mu = synth.expected_electrons(pat, pose, cam, fixed_pattern=False)
    H, W = mu.shape
    yy, xx = np.mgrid[:H, :W].astype(float)
    xx -= (W - 1) / 2
    yy -= (H - 1) / 2
    th, k = pose[2], 2 * math.pi / 8.0
    c0 = -_R(th).T @ np.array(pose[:2])
    e1 = k * (math.cos(th) * xx + math.sin(th) * yy) + k * c0[0]
    e2 = k * (-math.sin(th) * xx + math.cos(th) * yy) + k * c0[1]
    orders = [(1, 0), (0, 1), (1, 1), (1, -1)]
    cols = [np.ones_like(xx)] + [np.cos(n1 * e1 + n2 * e2) for n1, n2 in orders]
    coef = np.linalg.lstsq(np.stack([c.ravel() for c in cols], 1), mu.ravel(), rcond=None)[0]
    ref = phasepose.crlb((H, W), period_px=8.0, theta_rad=th, amplitudes=dict(zip(orders, coef[1:])),
                         background=coef[0], read_noise=math.sqrt(1 / 12), gain=1.0, period_um=8.0,
                         phases_rad=(k * c0[0], k * c0[1]))
    # The nuisance sets differ (one illumination gain here, one amplitude per harmonic
    # there): measured difference 0.3 %; 1 % tolerance.
    assert b.sigma_c_um[0] == pytest.approx(ref.sigma_x_um, rel=0.01)
    assert b.sigma_c_um[1] == pytest.approx(ref.sigma_y_um, rel=0.01)
    assert b.sigma_theta_rad == pytest.approx(ref.sigma_theta_rad, rel=0.01)


# --------------------------------------------------------------------------- measured
@pytest.mark.slow
def test_platform_move_appears_in_the_measured_pose(robot):
    """+100 um of the platform along base x, through a turned camera and pattern."""
    pat = phasepose.MegarenaPattern(period_um=9.0, code_depth=12)
    base = chain.Mounting.centred(pat, robot)
    mnt = chain.Mounting(pattern_point_um=base.pattern_point_um, pattern_angle_rad=0.2,
                         camera_point_um=(0.0, 0.0), camera_angle_rad=-0.1)
    cam = synth.Camera(**chain.DEFAULT_CAMERA)
    plat = np.array([[3.0, -2.0, 1e-3], [103.0, -2.0, 1e-3]])
    pp = mnt.pattern_pose(plat)
    ms = [phasepose.measure(synth.render(pat, tuple(p), cam, rng=i), pat) for i, p in enumerate(pp)]
    c = np.array([m.center_um for m in ms])
    th = np.array([m.theta_rad for m in ms])
    # The move seen by the camera: t changes by R(-phi_c) (100, 0), c by -R(theta)^T of it.
    dt_expected = _R(0.1) @ [100.0, 0.0]
    dc_expected = -_R(pp[0, 2]).T @ dt_expected
    # Measurement noise of c ~0.3 nm, theta ~1 urad (and a bias of ~2 urad seen at some
    # angles) times the 100 um lever: 10 nm bounds it by > 20 sigma.
    np.testing.assert_allclose(c[1] - c[0], dc_expected, atol=0.01)
    got = mnt.platform_pose(c, th)
    np.testing.assert_allclose(got[1] - got[0], [100.0, 0.0, 0.0], atol=0.01)
    np.testing.assert_allclose(got[:, :2], plat[:, :2], atol=0.01)
    np.testing.assert_allclose(got[:, 2], plat[:, 2], atol=2e-5)  # 20 urad: 20 x the frame noise


@pytest.mark.slow
def test_run_measures_every_frame_near_the_truth(robot, tmp_path):
    sc = chain.demo_scenario(robot, n_visits=2, frames_per_visit=1)
    res = chain.run(sc, rng=3)
    # The stack written to disk holds the same frames: measure_stack reads back the same poses.
    truth = sc.write_stack(tmp_path / "stack.tif", 3)
    np.testing.assert_array_equal(truth.platform_pose, res.truth.platform_pose)
    st = phasepose.measure_stack(str(tmp_path / "stack.tif"), sc.pattern)
    np.testing.assert_array_equal(np.column_stack([st.table["x_um"], st.table["y_um"], st.table["theta_rad"]]),
                                  res.measured_pattern_pose)
    assert list(res.status) == ["ok", "ok"]
    assert np.all(res.sigma[:, 2] > 0)
    # Per-frame errors: ~0.3 nm and ~1-2 urad (bias included); 10 nm / 10 urad bound them.
    assert np.all(np.abs(res.error[:, :2]) < 0.01)
    assert np.all(np.abs(res.error[:, 2]) < 1e-5)
    s = res.samples(1)
    np.testing.assert_array_equal(s, res.measured_platform_pose)
    with pytest.raises(ValueError, match="k must divide frames_per_visit"):
        res.samples(2)


def test_predict_refuses_samples_that_are_not_independent(robot):
    sc = chain.demo_scenario(robot, n_visits=3, frames_per_visit=2)
    with pytest.raises(ValueError, match="frames_averaged must equal frames_per_visit = 2"):
        chain.predict(sc, sigma_theta_rad=1e-6, frames_averaged=1, n=6)


def test_measurement_scatter_is_the_covariance_of_the_frame_errors(robot):
    """Oracle: np.cov of errors put in by hand on top of the truth (no rendering)."""
    sc = chain.demo_scenario(robot, n_visits=5, frames_per_visit=1)
    t = sc.truth(rng=4)
    g = np.random.default_rng(5)
    d = g.normal(0, [3e-4, 2e-4, 1e-6], (5, 3))
    tp = t.pattern_pose
    c_true = np.array([-_R(p[2]).T @ p[:2] for p in tp])
    th = tp[:, 2] + d[:, 2]
    c = c_true + d[:, :2]
    meas = np.column_stack([np.array([-_R(a) @ cc for a, cc in zip(th, c)]), th])
    res = chain.ChainResult(scenario=sc, truth=t, measured_pattern_pose=meas, center_um=c,
                            measured_platform_pose=sc.mounting.platform_pose(c, th), error=np.zeros((5, 3)),
                            sigma=np.ones((5, 4)), status=np.array(["ok"] * 5))
    # c_true is recomputed from t = -R c over a 55 mm lever: rounding ~1e-11 um.
    np.testing.assert_allclose(chain.measurement_scatter(res), np.cov(d.T), rtol=1e-6, atol=1e-16)
