"""Newton's residual-curvature terms of the lattice fit against finite differences, and
Newton's convergence where Gauss-Newton's is slow (a lattice whose period varies over the
field, as a real lens's distortion makes it)."""

import math
import sys

import numpy as np
import pytest

from phasepose._lattice import hessian, model, passes
from phasepose._lattice import fit as lf
from phasepose._lattice.newton import newton_step, residual_curvature
from conftest import sample_data_dir

ORDERS = np.array([(1, 0), (0, 1), (1, 1), (1, -1)])
KAPPA, THETA = 2 * math.pi / 9.3, 0.31
AMPS = np.array([20.0, 18.0, 6.0, 5.0])
A0 = 60.0
PHI = np.array([0.4, -1.1])


def _model(xi_x, xi_y, p, amps=AMPS):
    om = model.component_frequencies(ORDERS, p[3], p[2])
    psi = (om[:, 0, None, None] * xi_x[None, None, :] + om[:, 1, None, None] * xi_y[None, :, None]
           + (ORDERS @ p[:2])[:, None, None])
    return A0 + np.tensordot(amps, np.cos(psi), axes=1)


def _misfit_image(H=150, W=170, seed=0):
    # the model at a shifted pose times a contrast ramp: a large structured residual
    rng = np.random.default_rng(seed)
    xi_x = np.arange(W) - (W - 1) / 2
    xi_y = np.arange(H) - (H - 1) / 2
    p0 = np.array([PHI[0], PHI[1], THETA, KAPPA])
    ramp = 0.4 + 1.2 * (np.arange(W) / W)[None, :]
    img = A0 + (_model(xi_x, xi_y, p0 + np.array([0.05, -0.03, 2e-4, 1e-4])) - A0) * ramp + rng.normal(0, 1, (H, W))
    return img, xi_x, xi_y, p0


@pytest.mark.parametrize("taper", [False, True])
def test_residual_curvature_matches_finite_differences(taper):
    # F = 1/2 sum w r^2 with w the separable taper; its exact Hessian minus J^T W J is the
    # residual term. Central differences (steps 1e-4 rad in the phases, 1e-6 in theta and
    # kappa) are exact to ~1e-8 relative here; the code's terms agree to ~1e-6 (float64
    # sums of 25k pixels), so 1e-4 of each block's largest entry is a clear margin.
    img, xi_x, xi_y, p0 = _misfit_image()
    H, W = img.shape
    tp = (model.edge_taper(W, 12.0), model.edge_taper(H, 12.0)) if taper else None
    w = np.outer(tp[1], tp[0]) if taper else np.ones((H, W))

    def F(p, amps=AMPS):
        r = img - _model(xi_x, xi_y, p, amps)
        return 0.5 * np.sum(w * r * r)

    h = np.array([1e-4, 1e-4, 1e-6, 1e-6])
    E = np.diag(h)
    Hnum = np.array([[(F(p0 + E[i] + E[j]) - F(p0 + E[i] - E[j]) - F(p0 - E[i] + E[j]) + F(p0 - E[i] - E[j]))
                      / (4 * h[i] * h[j]) for j in range(4)] for i in range(4)])
    J = np.stack([(_model(xi_x, xi_y, p0 + E[k]) - _model(xi_x, xi_y, p0 - E[k])) / (2 * h[k]) for k in range(4)])
    JWJ = np.einsum("kij,ij,lij->kl", J, w, J)
    da = 1e-3
    Cnum = np.empty((4, len(AMPS)))
    for i in range(4):
        for m in range(len(AMPS)):
            a = np.zeros(len(AMPS))
            a[m] = da
            Cnum[i, m] = (F(p0 + E[i], AMPS + a) - F(p0 + E[i], AMPS - a) - F(p0 - E[i], AMPS + a)
                          + F(p0 - E[i], AMPS - a)) / (4 * h[i] * da)
    psi0 = np.stack([_model(xi_x, xi_y, p0, np.eye(len(AMPS))[m]) - A0 for m in range(len(AMPS))])  # cos(Psi_m)
    JWa = np.einsum("kij,ij,mij->km", J, w, psi0)

    grid = model.Grid(xi_x, xi_y, None, tp)
    bases = model.component_bases(ORDERS, KAPPA, THETA, grid)
    Phi = ORDERS @ p0[:2]
    D = img - _model(xi_x, xi_y, p0)
    Z = passes.tapered_rows(D @ bases.columns(curvature=True), grid)
    S, Sx, Sy, _ = passes.reduce_rows(Z, Phi, bases, grid)
    omega = model.component_frequencies(ORDERS, KAPPA, THETA)
    R, C = residual_curvature(AMPS, ORDERS, omega, KAPPA, hessian.pose_design(ORDERS, omega, KAPPA), S, Sx, Sy,
                              *passes.curvature_sums(Z, Phi, bases))
    ref_R, ref_C = Hnum - JWJ, Cnum - JWa
    assert np.abs(ref_R).max() > 1e-3 * np.abs(JWJ).max()  # the misfit makes the term matter
    assert np.abs(R - ref_R).max() < 1e-4 * np.abs(ref_R).max()
    assert np.abs(C - ref_C).max() < 1e-4 * np.abs(ref_C).max()


def test_curvature_columns_extend_the_plain_ones():
    img, xi_x, xi_y, _ = _misfit_image()
    grid = model.Grid(xi_x, xi_y, None, (model.edge_taper(xi_x.size, 9.0), model.edge_taper(xi_y.size, 9.0)))
    bases = model.component_bases(ORDERS, KAPPA, THETA, grid)
    plain, full = bases.columns(), bases.columns(curvature=True)
    M = len(ORDERS)
    assert np.array_equal(full[:, :4 * M + 1], plain)
    np.testing.assert_allclose(full[:, 4 * M + 1:], plain[:, :2 * M] * (xi_x**2)[:, None], rtol=1e-15)
    np.testing.assert_allclose(bases.gram(curvature=True), bases.col_cs.T @ full, rtol=1e-13, atol=1e-9)
    assert bases.columns32(curvature=True).dtype == np.float32


def test_newton_step_solves_the_joint_system_and_refuses_an_indefinite_one():
    rng = np.random.default_rng(1)
    M = 3
    A = rng.normal(size=(4 + 1 + M, 4 + 1 + M))
    H = A @ A.T + 0.5 * np.eye(4 + 1 + M)
    H[:4, 4] = H[4, :4] = 0.0  # no pose-a0 coupling, as in the model
    scale = np.sqrt([1e6, 1e6, 1e9, 1e12, 1.0, 1.0, 1.0, 1.0])  # the blocks' scales differ widely
    H = H * scale[:, None] * scale[None, :]
    g = rng.normal(size=4)
    ga = rng.normal(size=1 + M)
    R = np.zeros((4, 4))
    dp, da = newton_step(H[:4, :4], H[4:, 4:], R, H[:4, 5:], g, ga)
    np.testing.assert_allclose(np.concatenate([dp, da]), np.linalg.solve(H, np.concatenate([g, ga])), rtol=1e-9)
    R_bad = -2.0 * H[:4, :4]  # a residual term that makes the pose block negative definite
    assert newton_step(H[:4, :4], H[4:, 4:], R_bad, H[:4, 5:], g, ga) is None


def _misfit_lattice(H=400, W=460, period=14.7, theta=-0.14, growth=0.0, cross=(-0.4, 1.0), noise=1.0, seed=0):
    """A cosine lattice whose local period grows radially by ``growth`` (relative) at the
    corners, with cross harmonics of phases ``cross`` (the model ties them to the
    fundamentals': -0.4 and 1.0 here; other values are dots that are not symmetric)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:H, 0:W].astype(float)
    x -= (W - 1) / 2
    y -= (H - 1) / 2
    s = 1.0 / (1.0 + growth * (x**2 + y**2) / ((W / 2) ** 2 + (H / 2) ** 2))
    k, c, sn = 2 * math.pi / period, math.cos(theta), math.sin(theta)
    u, v = (c * x + sn * y) * s, (-sn * x + c * y) * s
    img = (100 + 30 * np.cos(k * u + 0.3) + 30 * np.cos(k * v - 0.7) + 8 * np.cos(k * (u + v) + cross[0])
           + 8 * np.cos(k * (u - v) + cross[1]))
    return (img + rng.normal(0, noise, img.shape)).astype(np.float32)


@pytest.mark.parametrize("growth, cross", [(0.02, (0.1, -0.2))], ids=["asymmetric dots, distorted"])
def test_newton_converges_in_fewer_passes_to_the_same_fit(growth, cross, monkeypatch):
    # Misfits the model cannot absorb: Gauss-Newton's steps alternate between the pose and
    # the amplitudes and contract slowly (measured: 6 passes; Newton 4). Both fits stop once
    # a step is below 1 % of sigma; Gauss-Newton's alternating steps (two alike, then ten
    # times smaller) may leave as much again, 0.01 sigma, Newton far less: they must agree
    # within 0.03 sigma (measured: 0.007 sigma). (Without the distortion, the asymmetric
    # dots alone converge in 4 Gauss-Newton passes: tests/test_harmonic_selection.py.)
    fit_periodic = sys.modules["phasepose._periodic"].fit_periodic
    img = _misfit_lattice(growth=growth, cross=cross)
    fit = fit_periodic(img, weighting="uniform", field="rigid")[0]
    monkeypatch.setattr(lf, "_NEWTON_CONTRACTION", math.inf)  # Gauss-Newton only
    ref = fit_periodic(img, weighting="uniform", field="rigid")[0]
    assert fit.iterations < ref.iterations
    sigma = np.sqrt(np.diag(fit.cov))
    d = np.r_[fit.phi - ref.phi, fit.theta - ref.theta, fit.kappa - ref.kappa]
    assert np.all(np.abs(d) < 0.03 * sigma)


def test_newton_stays_out_of_fits_that_converge_fast(monkeypatch):
    # Lattices the model fits well enough (symmetric dots; the period varying by up to 2 %
    # over this 400 x 460 field): Gauss-Newton converges fast and Newton's terms are never
    # computed (so such fits are exactly what they were without them).
    calls = []
    real = passes.curvature_sums
    monkeypatch.setattr(passes, "curvature_sums", lambda *a: calls.append(1) or real(*a))
    fit_periodic = sys.modules["phasepose._periodic"].fit_periodic
    for growth in (0.0, 0.02):
        fit_periodic(_misfit_lattice(growth=growth), weighting="uniform", field="rigid")
    assert not calls


DATA = sample_data_dir()  # $PHASEPOSE_SAMPLE_DATA or ../shared/data


@pytest.mark.skipif(not (DATA / "megarena-12bit-9um.jpg").exists(), reason="the real sample image is absent (set PHASEPOSE_SAMPLE_DATA: see the README)")
def test_real_coded_image_takes_fewer_passes_for_the_same_pose(monkeypatch):
    # On the real image (lens distortion), Gauss-Newton contracts by ~0.4 per pass in the
    # final, synthesising passes (7 of them); Newton needs 2 (9 passes over the pixels in
    # all instead of 14). Gauss-Newton stops once a step is below 0.01 sigma, which with a
    # contraction of 0.4 leaves at most 0.007 sigma; Newton's error is far smaller. So the
    # two agree within 0.02 sigma (measured: 0.005 sigma for the centre, 3e-4 for theta).
    cv2 = pytest.importorskip("cv2")
    import phasepose

    img = cv2.imread(str(DATA / "megarena-12bit-9um.jpg"), cv2.IMREAD_GRAYSCALE)
    pattern = phasepose.MegarenaPattern(9.0, 12)
    counts = []
    real_rows = passes.residual_rows

    def counting(*args, **kwargs):
        counts[-1] += 1
        return real_rows(*args, **kwargs)

    monkeypatch.setattr(passes, "residual_rows", counting)
    counts.append(0)
    m = phasepose.measure(img, pattern)
    monkeypatch.setattr(lf, "_NEWTON_CONTRACTION", math.inf)
    counts.append(0)
    ref = phasepose.measure(img, pattern)
    assert counts[0] < counts[1] - 2
    assert abs(m.center_um[0] - ref.center_um[0]) < 0.02 * m.sigma_center_u_um
    assert abs(m.center_um[1] - ref.center_um[1]) < 0.02 * m.sigma_center_v_um
    assert abs(m.theta_rad - ref.theta_rad) < 0.02 * m.sigma_theta_rad
