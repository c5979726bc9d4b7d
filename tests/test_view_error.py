"""The coded target's fine pose on noise-free views: the missing dots' mask must not make it
move from view to view (``docs/method.md``, "The coded path"; figures in docs/benchmarks.md,
"View-dependent error").

The worst case is a lattice whose rows run along the pixel rows: the rows of missing cells
then enter and leave the field together, and every harmonic that the fit leaves out leaks
through the mask's spectrum into the fitted ones.
"""

import math

import numpy as np
import pytest
from conftest import pose_looking_at

import phasepose
import synth
from phasepose._coded import decode_stages
from phasepose._lattice import Grid
from phasepose._pipeline import (
    CANDIDATE_ORDERS,
    MASKED_CANDIDATE_ORDERS,
    LatticeModel,
    candidate_amplitudes,
    field_taper,
    prepare_image,
    remove_fixed_harmonics,
    select_harmonics,
)

P = 9.0
PATTERN = phasepose.MegarenaPattern(P, 12)
# The robot set-up's camera (synth.chain.DEFAULT_CAMERA): 448 px of 1.4 um, 6.43 px per period.
CAMERA = synth.Camera(shape=(448, 448), pixel_size_um=1.4)
OPTIONS = {"roi": None, "mask": None, "period_range_px": (3.0, 60.0), "harmonics": True, "false_alarm": 1e-6,
           "min_snr": 8.0, "weighting": "auto", "max_p_wrong": 1e-12, "guard_bits": None, "max_bit_errors": None,
           "field": "auto"}


def noise_free(c, theta):
    return synth.render_with_expected(PATTERN, pose_looking_at(*c, theta), CAMERA, noise=False)[1]


# Views near the target's middle dot, lattice rows along the pixel rows. With the harmonics
# under the mask left in the field (the reference of examples/benchmark_view_error.py) the
# fit is off by 0.065, 0.024, 0.038, 0.021 and 0.031 nm at these (up to half the sigma of the
# camera's noise, 0.128 nm); with them taken out, by at most 0.0015 nm.
VIEWS = [((18432.45, 18432.27), 2e-6), ((18432.9, 18432.54), 4e-6), ((18434.29, 18436.01), 1.51e-5),
         ((18437.6, 18440.9), 6.5e-6), ((18438.3, 18435.78), 2.8e-5)]


@pytest.mark.parametrize("c, theta", VIEWS)
def test_noise_free_fine_pose_does_not_move_with_the_view(c, theta):
    m = phasepose.measure(noise_free(c, theta), PATTERN)
    err_nm = (np.asarray(m.center_um) - c) * 1e3
    # 0.02 nm is 0.16 sigma: below the error of every one of these views with the harmonics
    # left in, 13 times the largest with them taken out
    assert np.max(np.abs(err_nm)) < 0.02, err_nm
    assert abs(m.theta_rad - theta) < 0.02e-6  # measured below 0.002 urad (sigma 0.51 urad)


def test_masked_amplitudes_are_those_of_the_lattice():
    # A square-dot lattice at theta = 0 has the same harmonics along both axes; the masked
    # crop's projections had the fifth order's as 6.8 and 112 grey levels (the fundamental's
    # leakage through the mask), which dropped one of them from the model.
    s = decode_stages(noise_free((18432.45, 18432.27), 2e-6), PATTERN, **OPTIONS)
    amps, sigma = candidate_amplitudes(s.crop, MASKED_CANDIDATE_ORDERS)
    orders = [tuple(int(v) for v in o) for o in MASKED_CANDIDATE_ORDERS]
    for a, b in [((5, 0), (0, 5)), ((3, 0), (0, 3)), ((5, 1), (1, 5)), ((7, 0), (0, 7))]:
        x, y = amps[orders.index(a)], amps[orders.index(b)]
        # the two axes' dot profiles are sampled at slightly different sub-pixel phases: a
        # few % between them (measured 0.3-10 % at orders 3-7), not a factor of 16
        assert abs(x - y) < 0.15 * max(abs(x), abs(y)) + 4 * sigma, (a, x, b, y)
    model = select_harmonics(s.crop, harmonics=True)
    fitted = {tuple(int(v) for v in o) for o in model.orders}
    fixed = {tuple(int(v) for v in o) for o in model.fixed_orders}
    assert {(5, 0), (0, 5)} <= fitted | fixed
    assert not fitted & fixed
    # the fixed ones are beyond the fitted set, and significant
    assert len(fixed) > 0 and np.all(np.abs(model.fixed_amps) >= 4 * sigma)


def test_unmasked_selection_has_no_fixed_components():
    img = synth.render_with_expected(phasepose.PeriodicPattern(P), pose_looking_at(3.3, 1.2, 0.0), CAMERA,
                                     noise=False)[1]
    m = phasepose.measure(img, phasepose.PeriodicPattern(P))
    assert m.period_px == pytest.approx(P / 1.4, rel=1e-6)
    from phasepose._pipeline import fit_crop, locate_carriers

    prep = prepare_image(img)
    car = locate_carriers(prep, period_range_px=(3.0, 60.0), false_alarm=1e-6)
    crop = fit_crop(prep, car.kappa, car.theta, harmonics=True, weighting="auto")
    model = select_harmonics(crop, harmonics=True)
    assert model.fixed_orders is None  # none estimated, none taken out
    assert np.all(np.isin(model.orders, CANDIDATE_ORDERS))


def test_fixed_harmonics_are_removed_exactly():
    # an image made of a known fixed component, masked: removing it leaves zero
    img = noise_free((18432.45, 18432.27), 2e-6)
    s = decode_stages(img, PATTERN, **OPTIONS)
    fit = s.crop.fit
    orders = np.array([(7, 0), (2, 5)])
    amps = np.array([3.5, -1.25])
    x, y = np.meshgrid(s.prep.xi[0], s.prep.xi[1])
    c, sn = math.cos(fit.theta), math.sin(fit.theta)
    psi1 = fit.kappa * (c * x + sn * y) + fit.phi[0]
    psi2 = fit.kappa * (-sn * x + c * y) + fit.phi[1]
    truth = sum(a * np.cos(n1 * psi1 + n2 * psi2) for (n1, n2), a in zip(orders, amps))
    w = s.weights
    image = (truth * w).astype(np.float32)
    model = LatticeModel(s.model.orders, s.model.amps, False, orders, amps)
    taper = field_taper(s.prep, s.crop, model)
    grid = remove_fixed_harmonics(image, w, s.prep, s.crop, model, taper)
    # float32 synthesis of values up to 4.75 grey levels: ~1e-6 relative
    assert np.max(np.abs(image)) < 1e-4
    assert np.all(image[w == 0] == 0)
    # the mask's moments, summed in the same pass, are the grid's own (float32 sums of rows
    # of up to 448 products, in other blocks: ~1e-7 relative)
    own = Grid(s.prep.xi[0], s.prep.xi[1], w, taper)
    assert grid.weights is w and grid.n == own.n
    np.testing.assert_allclose(grid.moments, own.moments, rtol=1e-6, atol=1e-6 * own.moments[0, 0])
    np.testing.assert_allclose(grid.moments2, own.moments2, rtol=1e-6, atol=1e-6 * own.moments2[0, 0])


def test_amplitude_iterations_stop_early_only_where_converged(monkeypatch):
    # On a noisy crop the iterations stop once one keeps the model and moves no amplitude by
    # _CONVERGED sigma (0.2): the next one would move them by that times the contraction
    # (the leakage: successive changes measured in a ratio of at most 0.15), 0.03 sigma,
    # nothing beside the significance threshold of 4 sigma. So the early estimates equal the
    # full iterations' within that (measured: at most 0.004 sigma on 8 px renders), and
    # decide alike.
    from phasepose import _pipeline

    # 8 px per period, turned by 0.9 rad (the speed benchmark's view): 4 projections of the
    # crop instead of 5 (1 + _AMPLITUDE_ITERATIONS)
    cam = synth.Camera(shape=(512, 512), pixel_size_um=P / 8)
    img = synth.render(PATTERN, pose_looking_at(0.42 * PATTERN.size_um, 0.58 * PATTERN.size_um, 0.9), cam, rng=5)
    crop = decode_stages(img, PATTERN, **OPTIONS).crop
    calls = []
    projector = _pipeline._amplitude_projector

    def counted(*args):
        project = projector(*args)
        return lambda D: calls.append(1) or project(D)

    monkeypatch.setattr(_pipeline, "_amplitude_projector", counted)
    early, settled, sigma = _pipeline._masked_projections(crop, MASKED_CANDIDATE_ORDERS)
    n_early = len(calls)
    monkeypatch.setattr(_pipeline, "_CONVERGED", 0.0)
    full, settled_full, _ = _pipeline._masked_projections(crop, MASKED_CANDIDATE_ORDERS)
    assert n_early < len(calls) - n_early  # it stopped early
    assert np.max(np.abs(early - full)) <= 0.03 * sigma
    assert np.array_equal(settled, settled_full)


def test_even_harmonics_beyond_the_candidate_orders_are_left_out_only_for_dots_half_a_period_wide():
    # Dots half a period wide: the half-wave symmetry makes every harmonic with an even index
    # nil, so those beyond CANDIDATE_ORDERS are not estimated; the full least squares (the oracle)
    # finds none of them significant, and the same amplitudes for the others within what
    # the early stop of the iterations leaves (0.03 sigma, as above).
    from phasepose import _pipeline

    orders = MASKED_CANDIDATE_ORDERS
    even = np.any((orders % 2 == 0) & (orders != 0), axis=1)
    beyond = even & (np.arange(len(orders)) >= len(CANDIDATE_ORDERS))  # (CANDIDATE_ORDERS come first)
    assert np.count_nonzero(beyond) == 68
    cam = synth.Camera(shape=(512, 512), pixel_size_um=P / 8)
    for seed, theta in [(5, 0.9), (6, 0.0)]:
        img = synth.render(PATTERN, pose_looking_at(0.42 * PATTERN.size_um, 0.58 * PATTERN.size_um, theta), cam,
                           rng=seed)
        crop = decode_stages(img, PATTERN, **OPTIONS).crop
        amps, settled, sigma = _pipeline._masked_projections(crop, orders)
        assert np.all(amps[beyond] == 0) and not np.any(settled[beyond])
        grid = Grid(crop.xi[0], crop.xi[1], crop.weights, crop.taper)
        full, _ = _pipeline._least_squares(crop, grid, orders, sigma)
        assert np.max(np.abs(full[beyond])) < 3.0 * sigma  # below the iterations' threshold (_JACOBI_SNR)
        assert np.max(np.abs(full[~beyond] - amps[~beyond])) <= 0.03 * sigma
    # Dots of 0.4 period: (2, 0) is significant, and every candidate is estimated.
    wide = phasepose.MegarenaPattern(P, 12, dot_size_um=0.4 * P)
    c, theta = VIEWS[0]
    img = synth.render_with_expected(wide, pose_looking_at(*c, theta), CAMERA, noise=False)[1]
    crop = decode_stages(img, wide, **OPTIONS).crop
    amps, _, sigma = _pipeline._masked_projections(crop, orders)
    assert abs(amps[np.flatnonzero(np.all(orders == (2, 0), axis=1))[0]]) > 100 * sigma
    assert np.count_nonzero(amps[beyond]) == np.count_nonzero(beyond)


def test_run_aside_runs_in_place_with_one_pass_thread(monkeypatch):
    from phasepose import _threads

    monkeypatch.setattr(_threads, "PASS_THREADS", 1)
    caller = []
    done = _threads.run_aside(lambda: caller.append(__import__("threading").get_ident()) or 7)
    assert done.done() and done.result() == 7 and caller == [__import__("threading").get_ident()]
    failed = _threads.run_aside(lambda: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        failed.result()
    monkeypatch.setattr(_threads, "PASS_THREADS", 2)
    assert _threads.run_aside(lambda: 3).result() == 3
