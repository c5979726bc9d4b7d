"""The lattice fit's passes over the pixels against direct numpy computations (oracles).

The passes are written for speed (row blocks, threads, closed forms, float32/int32 bins);
here each is checked against the plain formula it replaces.
"""

import math

import numpy as np
import pytest

import phasepose._threads as threads
from phasepose._lattice import model, passes

ORDERS = np.array([(1, 0), (0, 1), (1, 1), (1, -1), (2, 0), (0, 2), (3, 1), (1, -3)])


def _setup(H=150, W=170, taper=True, seed=0):
    rng = np.random.default_rng(seed)
    xi_x = np.arange(W) - (W - 1) / 2
    xi_y = np.arange(H) - (H - 1) / 2
    tp = (model.edge_taper(W, 12.0), model.edge_taper(H, 12.0)) if taper else None
    weights = (rng.random((H, W)) > 0.2).astype(np.float32)
    grid = model.Grid(xi_x, xi_y, None, tp)
    kappa, theta = 2 * math.pi / 9.3, 0.31
    bases = model.component_bases(ORDERS, kappa, theta, grid)
    amps = rng.normal(0, 10, len(ORDERS))
    Phi = rng.uniform(-math.pi, math.pi, len(ORDERS))
    a0 = 60.0
    omega = model.component_frequencies(ORDERS, kappa, theta)
    psi = omega[:, 0, None, None] * xi_x[None, None, :] + omega[:, 1, None, None] * xi_y[None, :, None] + Phi[:, None, None]
    mu = a0 + np.tensordot(amps, np.cos(psi), axes=1)  # (H, W), float64
    image = (mu + rng.normal(0, 2.0, mu.shape)).astype(np.float32)
    return dict(grid=grid, bases=bases, amps=amps, Phi=Phi, a0=a0, mu=mu, image=image, weights=weights, psi=psi,
                xi=(xi_x, xi_y), kappa=kappa, theta=theta)


@pytest.mark.parametrize("n, x0, d", [(1024, -511.5, 1.0), (2048, -1023.5, 1.0), (333, 17.0, 3.0), (90, -44.5, 1.0)])
def test_plane_waves_match_extended_precision(n, x0, d):
    # the two-table product against cos/sin evaluated in long double: within a few 1e-13 at
    # the largest arguments here (5th harmonic of a 3-px lattice over 2048 px, ~1e4 rad), the
    # rounding of the float64 arguments themselves
    coord = x0 + d * np.arange(n)
    freqs = np.array([0.0, 0.3, -1.7, 2.094, 5 * 2.094])
    got = model._plane_waves(coord, freqs)
    arg = np.multiply.outer(coord.astype(np.longdouble), freqs.astype(np.longdouble))
    limit = 4e-16 * float(np.abs(arg).max()) + 1e-15
    assert np.abs(got.real - np.cos(arg)).max() < limit
    assert np.abs(got.imag - np.sin(arg)).max() < limit


def test_plane_waves_of_uneven_coordinates():
    coord = np.array([0.0, 1.0, 3.0, 4.5] * 40)
    freqs = np.array([0.7, -2.0])
    np.testing.assert_allclose(model._plane_waves(coord, freqs), np.exp(1j * np.outer(coord, freqs)), rtol=0, atol=1e-15)


def test_columns_and_synthesis_match_the_plane_waves():
    s = _setup()
    left, right_t = model.synthesis_factors(s["a0"], s["amps"], s["Phi"], s["bases"])
    np.testing.assert_allclose(left.astype(float) @ right_t.astype(float), s["mu"], atol=2e-4 * np.abs(s["amps"]).sum())
    xi_x = s["xi"][0]
    tx = s["grid"].tx
    cols = s["bases"].columns()
    omega = model.component_frequencies(ORDERS, s["kappa"], s["theta"])
    expect = np.concatenate([np.cos(np.outer(xi_x, omega[:, 0])), np.sin(np.outer(xi_x, omega[:, 0]))], axis=1)
    M = len(ORDERS)
    np.testing.assert_allclose(cols[:, :2 * M], expect * tx[:, None], atol=1e-12)
    np.testing.assert_allclose(cols[:, 2 * M:4 * M], expect * (tx * xi_x)[:, None], atol=1e-9)
    np.testing.assert_allclose(cols[:, 4 * M], tx)


def test_model_rows_closed_form_equals_the_projection_of_the_synthesised_model():
    s = _setup()
    Z = passes._model_rows(s["a0"], s["amps"], s["Phi"], s["bases"])
    np.testing.assert_allclose(Z, s["mu"] @ s["bases"].columns(), rtol=0, atol=1e-9 * np.abs(Z).max())


@pytest.mark.parametrize("n_threads", [1, 3])
def test_residual_rows_by_blocks_and_threads_equal_the_direct_formula(monkeypatch, n_threads):
    s = _setup(H=300, W=200)
    monkeypatch.setattr(passes, "BLOCK_BYTES", 8 * 200 * 4)  # blocks of 8 rows: many blocks
    monkeypatch.setattr(threads, "PASS_THREADS", n_threads)
    monkeypatch.setattr(threads, "_MIN_PIXELS_PER_THREAD", 1000)  # shared even at this size
    left, right_t = model.synthesis_factors(s["a0"], s["amps"], s["Phi"], s["bases"])
    cols = s["bases"].columns32()
    mu = left.astype(float) @ right_t.astype(float)
    img, w = s["image"], s["weights"]
    alpha, beta = 3.0, 0.05
    for variance, mu_min in [(None, 0.0), ((alpha, beta, 0.05 * (alpha + beta * s["a0"])), -1e9),
                             ((alpha, beta, 0.05 * (alpha + beta * s["a0"])), 1e9)]:
        for weights in (None, w):
            Z, factor = passes.residual_rows(img, weights, left, right_t, cols, variance, mu_min)
            D = img - mu
            if weights is not None:
                D = D * weights
            if variance is not None:
                D = D / np.maximum(alpha + beta * mu, variance[2])
            expect = D @ cols.astype(float)
            np.testing.assert_allclose(Z * factor, expect, rtol=0, atol=2e-5 * np.abs(expect).max())


def test_phase_bins_equal_the_floor_of_the_phases():
    s = _setup(H=97, W=131)
    p = (0.4, -2.2, s["theta"], s["kappa"])
    xs, ys = s["xi"]
    idx = model.phase_bins(xs, ys, p, 32)
    c, sn = math.cos(p[2]), math.sin(p[2])
    psi1 = p[3] * (c * xs[None, :] + sn * ys[:, None]) + p[0]
    psi2 = p[3] * (-sn * xs[None, :] + c * ys[:, None]) + p[1]
    b1 = np.floor(np.mod(psi1, 2 * math.pi) * 32 / (2 * math.pi)).astype(int) % 32
    b2 = np.floor(np.mod(psi2, 2 * math.pi) * 32 / (2 * math.pi)).astype(int) % 32
    expect = (b1 * 32 + b2).ravel()
    # float32 rounding may move a pixel lying within ~1e-4 bin of an edge to its neighbour
    frac1 = np.mod(psi1, 2 * math.pi) * 32 / (2 * math.pi) % 1.0
    frac2 = np.mod(psi2, 2 * math.pi) * 32 / (2 * math.pi) % 1.0
    at_edge = (np.minimum(frac1, 1 - frac1) < 1e-3) | (np.minimum(frac2, 1 - frac2) < 1e-3)
    assert np.all((idx == expect) | at_edge.ravel())
    assert np.mean(idx == expect) > 0.99


def test_mask_moments_in_one_pass_equal_direct_sums():
    s = _setup()
    xi_x, xi_y = s["xi"]
    w = s["weights"]
    tp = (s["grid"].tx, s["grid"].ty)
    g = model.Grid(xi_x, xi_y, w, tp)
    X, Y = np.meshgrid(xi_x, xi_y)
    for mom, (tx, ty) in ((g.moments, tp), (g.moments2, (tp[0] ** 2, tp[1] ** 2))):
        ww = w * ty[:, None] * tx[None, :]
        v = [np.ones_like(X), X, Y]
        expect = np.array([[np.sum(ww * a * b) for b in v] for a in v])
        np.testing.assert_allclose(mom, expect, rtol=1e-6, atol=1e-6 * expect[0, 0])
    assert g.n == pytest.approx(float(w.sum()))


def test_model_minimum_is_a_lower_bound():
    # up to the highest candidate orders (5), where the 32-point cell grid is coarse
    orders = np.array([(1, 0), (0, 1), (1, 1), (1, -1), (3, 0), (0, 3), (5, 0), (0, 5), (5, 1), (1, -5), (3, 3)])
    rng = np.random.default_rng(3)
    t = np.linspace(0, 2 * math.pi, 600, endpoint=False)
    p1, p2 = np.meshgrid(t, t, indexing="ij")
    waves = np.array([np.cos(n1 * p1 + n2 * p2) for n1, n2 in orders])
    for k in range(40):
        amps = rng.normal(0, 1, len(orders)) * (1.0 if k % 2 else 1.0 / (1 + np.abs(orders).sum(axis=1)))
        mu = np.tensordot(amps, waves, axes=1)
        bound = model.model_minimum(0.0, amps, orders)
        assert bound <= mu.min()
        assert bound >= mu.min() - 0.3 * np.abs(amps).sum()  # and not uselessly low
