"""Periods commensurate with the pixel grid: aliased harmonics must not make a silent wrong pose.

Oracles: synth renders with known truth (the default optics and 1 px pixel integration),
a closed-form amplitude model, and a lattice image made of plane waves whose alias is
known exactly.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import phasepose
import synth
from phasepose import _aliasing
from phasepose._lattice import fit_lattice, unmodelled_bias

P_UM = 9.0
PERIODIC = phasepose.PeriodicPattern(period_um=P_UM)
P0 = (3004.567, 2005.4321)  # the target point at the image centre, um


def _render(ppp, theta, *, noise=True, pattern=PERIODIC, shape=(512, 512)):
    c, s = math.cos(theta), math.sin(theta)
    pose = (-(c * P0[0] - s * P0[1]), -(s * P0[0] + c * P0[1]), theta)
    cam = synth.Camera(shape=shape, pixel_size_um=P_UM / ppp)
    return synth.render(pattern, pose, cam, rng=1, noise=noise)


def _z(m, periodic=True):
    d = np.asarray(m.center_um) - P0
    if periodic:
        d -= P_UM * np.round(d / P_UM)
    return np.abs(d) / np.array([m.sigma_center_u_um, m.sigma_center_v_um]), np.abs(d)


# Without the handling: 229, 88, 29 and 148 sigma (5 to 18 nm) on these frames. 4 sigma: a per-axis
# noise excursion beyond it has probability 6e-5, and the frames are seeded.
@pytest.mark.parametrize("ppp, theta", [(9.0, 0.0), (9.01, 0.0), (9.0, 1e-3), (12.0, 0.0), (6.0, 0.0),
                                        (6.002, 1e-4)])
def test_commensurate_periods_are_within_their_sigma(ppp, theta):
    z, _ = _z(phasepose.measure(_render(ppp, theta), PERIODIC))
    assert np.all(z <= 4.0), z


def test_coded_target_at_a_whole_pixel_period_is_within_its_sigma():
    coded = phasepose.MegarenaPattern(period_um=P_UM, code_depth=8)
    z, _ = _z(phasepose.measure(_render(9.0, 0.0, pattern=coded), coded), periodic=False)
    assert np.all(z <= 4.0), z


def test_a_coded_target_keeps_its_harmonics_in_a_commensurate_field():
    # 6.02 px per period, turned by 1e-4 rad, noise-free (a frame of
    # examples/benchmark_commensurate.py): with the harmonics under the mask taken out at
    # their crop estimates, which hold the components they alias onto, this frame is 47 nm
    # off at 6.0 sigmas; left in the field, 4.9 nm at 1.2 sigmas.
    coded = phasepose.MegarenaPattern(period_um=P_UM, code_depth=8)
    rng = np.random.default_rng(1001)
    p0 = (3000.0 + rng.uniform(0, P_UM), 2000.0 + rng.uniform(0, P_UM))
    theta = 1e-4
    c, s = math.cos(theta), math.sin(theta)
    pose = (-(c * p0[0] - s * p0[1]), -(s * p0[0] + c * p0[1]), theta)
    cam = synth.Camera(shape=(512, 512), pixel_size_um=P_UM / 6.02)
    m = phasepose.measure(synth.render(coded, pose, cam, rng=1, noise=False), coded)
    d = np.abs(np.asarray(m.center_um) - p0)
    assert np.all(d / np.array([m.sigma_center_u_um, m.sigma_center_v_um]) <= 4.0), d


def test_an_alias_onto_the_carriers_is_in_the_sigma():
    # at 6 px per period order 5 lands on the fundamental's conjugate: not identifiable,
    # bounded. The bound must cover the error and say so by a sigma far above the noise's
    # (0.09 nm at 6.1 px per period).
    m = phasepose.measure(_render(6.0, 0.0), PERIODIC)
    z, err = _z(m)
    assert np.all(z <= 1.0), z  # the bound is SAFETY = 2 times the predicted bias
    assert m.sigma_center_u_um > 10 * 0.09e-3 and np.max(err) > 1e-3  # a real bias, reported


def test_a_bias_beyond_the_limit_is_refused_with_the_cure():
    with pytest.raises(phasepose.PatternNotFoundError, match="commensurate.*rotate the target"):
        phasepose.measure(_render(4.0, 0.0), PERIODIC)


@pytest.mark.parametrize("ppp, theta", [(9.37, 0.2), (7.3, 0.0), (9.1, 0.0)])
def test_ordinary_periods_are_measured_as_without_the_alias_handling(ppp, theta, monkeypatch):
    img = _render(ppp, theta)
    m = phasepose.measure(img, PERIODIC)
    monkeypatch.setattr(_aliasing, "commensurate", lambda *a: False)
    monkeypatch.setattr(_aliasing, "aliased_harmonics", lambda orders, *a: np.zeros(len(orders), bool))
    import phasepose._pipeline as pipeline

    monkeypatch.setattr(pipeline, "aliased_harmonics", lambda orders, *a: np.zeros(len(orders), bool))
    assert phasepose.measure(img, PERIODIC) == m


def test_amplitude_model_recovers_its_closed_form():
    orders = np.array([(n1, n2) for n1 in range(6) for n2 in range(-5, 6) if n1 > 0 or n2 > 0])
    orders = np.concatenate([[(1, 0), (0, 1)], [o for o in orders if tuple(o) not in ((1, 0), (0, 1))]])
    kappa, theta = 2 * math.pi / 9.37, 0.2
    K = kappa * np.array([[math.cos(theta), math.sin(theta)], [-math.sin(theta), math.cos(theta)]])
    omega = orders @ K
    f, b = 0.4, 0.7  # on the model's grid
    dot = f * np.sinc(orders[:, 0] * f) * f * np.sinc(orders[:, 1] * f)
    amps = 1000.0 * dot * np.sinc(omega[:, 0] / (2 * np.pi)) * np.sinc(omega[:, 1] / (2 * np.pi)) * np.exp(
        -0.5 * b**2 * np.sum(omega**2, axis=1))
    A, f_fit, b_fit = _aliasing.amplitude_model(orders, omega, amps)
    assert (f_fit, b_fit) == pytest.approx((f, b), abs=1e-12)
    assert A == pytest.approx(1000.0, rel=1e-9)
    # dark dots (a fundamental negative) are the same model in the other gauge
    flipped = np.where(orders[:, 0] % 2 == 1, -amps, amps)
    assert _aliasing.amplitude_model(orders, omega, flipped)[1:] == pytest.approx((f, b), abs=1e-12)


def test_first_order_bias_matches_the_fit_of_a_known_alias():
    # fundamentals of 6 px per period along the pixel axes, and order 5 of the first axis,
    # which the grid puts on the first fundamental's conjugate; the fundamentals-only fit
    # is biased by it, and the first-order bias predicts by how much.
    H = W = 256
    xs, ys = np.arange(W) - (W - 1) / 2, np.arange(H) - (H - 1) / 2
    kappa, phi = 2 * math.pi / 6.0, np.array([0.7, -1.1])
    a1, a5 = 100.0, 1.0
    psi1 = kappa * xs[None, :] + phi[0]
    psi2 = kappa * ys[:, None] + phi[1]
    img = (a1 * np.cos(psi1) + a1 * np.cos(psi2) + a5 * np.cos(5 * psi1)).astype(np.float32)
    fit = fit_lattice(img, (xs, ys), None, kappa=kappa, theta=0.0, phi=phi, orders=np.array([(1, 0), (0, 1)]),
                      weighting="uniform", estimate_variance=False)
    actual = fit.phi - phi
    assert abs(actual[0]) > 3e-3  # a5 / a1 = 0.01 rad at most, here ~ sin(6 phi1)
    predicted = unmodelled_bias(fit, (xs, ys), None, None, np.array([(5, 0)]), np.array([a5]))
    # linearised at the fitted phases, off by the bias d: the alias's phase against the
    # carrier's (6 phi1) is off by 6 d ~ 0.05 rad, which moves the bias by a few per cent
    assert predicted[:2] == pytest.approx(actual, rel=0.1, abs=1e-6)
