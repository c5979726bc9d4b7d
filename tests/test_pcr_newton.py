"""The robot's Newton solver: single-problem fast path, Jacobian skipping, chord steps.

Oracles: the batched residual (an independent assembly of the same equations) for the
single-problem residual; a fresh model evaluation at the returned point for the Jacobian
that the solver hands back; the solve with a Jacobian at every step for the solve with
chord steps; the arithmetic of the convergence model for the rule that skips Jacobians.
"""

import numpy as np
import pytest

import synth.pcr as pcr
from synth.pcr import _solver

TOL = 1e-13  # the robot's convergence threshold (rod lengths, rad, relative equilibrium)


@pytest.fixture(scope="module")
def robot():
    return pcr.PlanarPCR.paper()


def _start(robot, q_um):
    """The robot's own predicted start for ``q_um`` from home (dimensionless z, q)."""
    m, h = robot._m, robot._home
    qd = np.asarray(q_um, float)[None] / m.L
    guess = h["z"] + (h["forward_T"] @ qd[..., None])[..., 0] + 0.5 * np.einsum("ijk,bj,bk->bi", h["forward_H"], qd, qd)
    return guess, qd


def test_single_residual_matches_batched(robot, rng):
    # Off-equilibrium states, both models. The batched path forms r_i = R(Theta) b_i by a
    # matrix product and sums in another order: entries agree to a few rounding errors of
    # the largest term (measured 4.4e-16 relative), so 4e-15 of max(1, |entry|) is ample.
    m = robot._m
    for _ in range(10):
        q = rng.uniform(-900, 900, 3)
        z = robot.solve_forward(q, _full=True)[1] + rng.normal(0, 1e-3, (1, 12))
        U, P, Q = z[:, :9].reshape(1, 3, 3), z[:, 9:], q[None] / m.L
        for mode in ("forward", "inverse"):
            one = m.residual(mode, U, P, Q)
            two = m.residual(mode, np.repeat(U, 2, 0), np.repeat(P, 2, 0), np.repeat(Q, 2, 0))
            for a, b in zip(one, two):
                np.testing.assert_allclose(a[0], b[0], rtol=4e-15, atol=4e-15)
            # Without derivatives the rods run in real arithmetic (complex division rounds
            # differently): the same residual to rounding.
            r1 = m.residual(mode, U, P, Q, jac=False)
            np.testing.assert_allclose(r1[0], one[0], rtol=4e-15, atol=4e-15)
            assert r1[2] is None and r1[3] is None


def test_returned_jacobian_is_that_of_the_returned_point(robot, rng):
    m = robot._m
    for q in rng.uniform(-500, 500, (12, 3)):
        guess, qd = _start(robot, q)
        z, err, it, ok, J, Jf, _ = _solver.newton(m, "forward", guess, qd, tol=TOL, need_J=True)
        assert ok[0] and err[0] <= TOL
        _, _, J2, Jf2, _ = m.residual("forward", z[:, :9].reshape(1, 3, 3), z[:, 9:], qd)
        np.testing.assert_array_equal(J, J2)  # the same evaluation, bit for bit
        np.testing.assert_array_equal(Jf, Jf2)


def test_early_convergence_without_jacobian_is_evaluated_again(robot, rng, monkeypatch):
    # Force the rule to skip every Jacobian it may: each point that then meets the
    # tolerance without one must be evaluated again with it.
    m = robot._m
    monkeypatch.setattr(_solver, "_skip_jacobian", lambda e, e_prev, tl, need_J: np.isfinite(e_prev))
    for q in rng.uniform(-500, 500, (6, 3)):
        guess, qd = _start(robot, q)
        z, err, it, ok, J, Jf, _ = _solver.newton(m, "forward", guess, qd, tol=TOL, need_J=True)
        assert ok[0] and err[0] <= TOL
        np.testing.assert_array_equal(J, m.residual("forward", z[:, :9].reshape(1, 3, 3), z[:, 9:], qd)[2])


def test_chord_steps_reach_the_newton_solution(robot, rng):
    # Both solves end below TOL (3e-9 um of clamp mismatch for 30 mm rods) at the same
    # solution, so their poses agree well inside 1e-8 um and 1e-13 rad (as batched and
    # single solves do in test_pcr_robot); measured: 5e-11 um.
    m = robot._m
    for q in rng.uniform(-500, 500, (12, 3)):
        guess, qd = _start(robot, q)
        a = _solver.newton(m, "forward", guess, qd, tol=TOL, need_J=False)
        b = _solver.newton(m, "forward", guess, qd, tol=TOL, need_J=True)
        assert a[3][0] and b[3][0] and a[1][0] <= TOL
        assert np.all(np.abs(a[0][0, 9:11] - b[0][0, 9:11]) * m.L < 1e-8)
        assert abs(a[0][0, 11] - b[0][0, 11]) < 1e-13


@pytest.mark.parametrize("e_prev, e, skip_plain, skip_need_J", [
    # no history: never
    (np.inf, 1e-3, False, False),
    # pred = (1.2e-6)^3 / (1.4e-3)^2 = 8.8e-13 > TOL, chord 2 pred^2 / e = 1.3e-18: both skip
    (1.4e-3, 1.2e-6, True, True),
    # pred = 2.4e-20: the next point converges; only a solve that wants J there computes it
    (7.5e-6, 1.1e-10, True, False),
    # pred = (2e-5)^3 / (6.6e-3)^2 = 1.8e-10, chord 3.3e-15 > TOL / 100: neither skips
    (6.6e-3, 2.0e-5, False, False),
    # an exact residual (possible when min_steps asks for more steps): converged
    (1e-3, 0.0, True, False),
])
def test_skip_jacobian_rule(e_prev, e, skip_plain, skip_need_J):
    assert _solver._skip_jacobian(e, e_prev, TOL, False) is skip_plain
    assert _solver._skip_jacobian(e, e_prev, TOL, True) is skip_need_J


def test_single_problem_tolerance_matches_batched(rng):
    z = rng.normal(0, 1, (8, 12))
    z[:, 1:9:3] *= np.array([0.1, 3, 10, 30, 60, 200, 0, 1])[:, None]  # forces from ~0 to the cap
    z[7, 4] = np.nan  # a wild iterate: the floor of an unloaded rod
    batched = _solver.tolerance(z, TOL)
    single = np.array([_solver.tolerance(z[i:i + 1], TOL)[0] for i in range(8)])
    np.testing.assert_allclose(single, batched, rtol=4e-16, atol=0)  # math.exp vs np.exp: 1 ulp
    assert batched.min() == TOL and batched.max() == _solver.TOL_CAP
