"""Stacks measured as a tracked sequence: each frame from the previous frame's fit.

The oracle is the single-frame path (phasepose.measure) on the same frames: tracked poses
must equal it within 0.1 standard deviation, and every frame where the tracked fit is in
doubt must be measured by that path itself (the same numbers, to the bit).
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest

import phasepose
import synth
from phasepose._tracking import MAX_STEP_PERIODS, Tracker, measure_tracked

PERIODIC = phasepose.PeriodicPattern(period_um=9.0)
CODED = phasepose.MegarenaPattern(period_um=9.0, code_depth=12)
PX = 9.0 / 14.7  # 14.7 px per period
SIGMAS = (("x_um", "sigma_x_um"), ("y_um", "sigma_y_um"), ("theta_rad", "sigma_theta_rad"),
          ("pixel_size_um", "sigma_pixel_size_um"))


def _moving(pattern, start, n, shape, seed=0):
    """Frames of a lattice moving 0.1 to 0.3 period per frame in random directions, turning
    2 urad per frame."""
    gen = np.random.default_rng(seed)
    step = gen.uniform(0.1, 0.3, (n, 2)) * pattern.period_um * gen.choice([-1, 1], (n, 2))
    pos = np.cumsum(step, axis=0)
    cam = synth.Camera(shape=shape, pixel_size_um=PX)
    poses = [(start[0] + pos[k, 0], start[1] + pos[k, 1], start[2] + 2e-6 * k) for k in range(n)]
    return [synth.render(pattern, p, cam, rng=100 + k) for k, p in enumerate(poses)], poses


def _render(pattern, pose, shape, rng):
    return synth.render(pattern, pose, synth.Camera(shape=shape, pixel_size_um=PX), rng=rng)


# The standard deviations of a tracked frame come from the same variance model and harmonic
# set as the single-frame ones, the variance model estimated on the crop from a fit started
# elsewhere: they differ by at most 2.0 % over the stacks of examples/benchmark_stack.py
# (coded, 2048 x 2048; 1.3 % on its 856 x 1024 coded stack, 0.6 % periodic).
SIGMA_TOL = 0.03


def _assert_close(m, ref, tol=0.1):
    """``m`` equals ``ref`` within ``tol`` of ref's standard deviations: the pose and the
    centre point (whose uncertainty, without the lever arm, is the smallest); and so do
    the standard deviations within SIGMA_TOL."""
    for v, s in SIGMAS:
        z = (getattr(m, v) - getattr(ref, v)) / getattr(ref, s)
        assert abs(z) <= tol, (v, z)
        assert abs(getattr(m, s) / getattr(ref, s) - 1.0) <= SIGMA_TOL, (s, getattr(m, s), getattr(ref, s))
    dc = np.subtract(m.center_um, ref.center_um) / [ref.sigma_center_u_um, ref.sigma_center_v_um]
    assert np.all(np.abs(dc) <= tol), dc
    assert m.absolute == ref.absolute and m.decoding == ref.decoding


def _same(m, ref):
    assert m == ref  # dataclass equality: every field to the bit


def _sequence(frames, pattern):
    state, out = None, []
    for f in frames:
        m, state, tracked = measure_tracked(f, pattern, state)
        out.append((m, tracked))
    return out


@pytest.mark.parametrize("pattern, start, shape", [
    (PERIODIC, (1.0, 2.0, 0.1), (512, 512)),
    (CODED, (-12000.0, -9000.0, 0.1), (856, 1024)),
], ids=["periodic", "coded"])
def test_tracked_equals_single_frame_on_a_moving_stack(pattern, start, shape):
    frames, _ = _moving(pattern, start, 6, shape)
    got = _sequence(frames, pattern)
    assert [t for _, t in got] == [False] + [True] * 5
    for (m, _), f in zip(got, frames):
        _assert_close(m, phasepose.measure(f, pattern))
    _same(got[0][0], phasepose.measure(frames[0], pattern))  # the first frame: the single-frame path


def _single_frame_orders(image, pattern):
    """The harmonic orders of the single-frame path's whole-field fit."""
    from phasepose._coded import decode_stages
    from phasepose._measure import check_options, measure_options
    from phasepose._periodic import periodic_stages

    o = measure_options({})
    stage = {k: o[k] for k in ("roi", "mask", "period_range_px", "harmonics", "false_alarm", "min_snr", "weighting")}
    if isinstance(pattern, phasepose.MegarenaPattern):
        guard = check_options(pattern, weighting=o["weighting"], max_p_wrong=o["max_p_wrong"],
                              guard_bits=o["guard_bits"], estimator=o["estimator"])
        return decode_stages(image, pattern, max_p_wrong=o["max_p_wrong"], guard_bits=guard,
                             max_bit_errors=o["max_bit_errors"], **stage).model.orders
    return periodic_stages(image, **stage)[2].orders


@pytest.mark.parametrize("pattern, start, shape", [
    (PERIODIC, (1.0, 2.0, 0.1), (512, 512)),
    (CODED, (-12000.0, -9000.0, 0.1), (856, 1024)),
], ids=["periodic", "coded"])
def test_tracked_frames_model_the_single_frame_harmonics(pattern, start, shape):
    # Periodic: every harmonic kept is far above the threshold and every other candidate far
    # below, so the set is kept from frame to frame (no selection per frame). Coded: the
    # masked crop's least-squares amplitudes leave no close call on these renders either, so
    # the set is kept too; a frame that selects its own does so on a crop masked as the
    # single-frame path masks it.
    frames, _ = _moving(pattern, start, 5, shape, seed=8)
    state = None
    for k, f in enumerate(frames):
        _, state, tracked = measure_tracked(f, pattern, state)
        assert tracked == (k > 0)
        np.testing.assert_array_equal(state.fit.orders, _single_frame_orders(f, pattern))
        assert state.selection is not None
        np.testing.assert_array_equal(state.selection.orders, state.fit.orders)


def test_a_kept_harmonic_set_is_selected_afresh_when_the_carriers_drift():
    frames, _ = _moving(PERIODIC, (1.0, 2.0, 0.1), 3, (512, 512), seed=9)
    _, state, _ = measure_tracked(frames[0], PERIODIC, None)
    sel = state.selection
    assert sel is not None
    # the aliasing of the candidates was judged at other carriers: the set is selected again
    moved = dataclasses.replace(state, selection=dataclasses.replace(sel, theta=sel.theta + 1e-3))
    _, after, tracked = measure_tracked(frames[1], PERIODIC, moved)
    assert tracked and after.selection is not None
    assert after.selection.theta == after.fit.theta != moved.selection.theta
    # an unchanged one is kept as it is
    _, kept, tracked = measure_tracked(frames[1], PERIODIC, state)
    assert tracked and kept.selection is sel


def test_periodic_results_keep_the_single_frame_convention():
    # A lattice turning across theta = pi/4 and moving across a period: the tracked fit's
    # direction and phases are continuous, the reported ones wrap as the single frame's do.
    cam = synth.Camera(shape=(256, 256), pixel_size_um=PX)
    poses = [(3.5 + 2.5 * k, -4.0 + 1.5 * k, math.pi / 4 - 2e-4 + 1e-4 * k) for k in range(5)]
    frames = [synth.render(PERIODIC, p, cam, rng=k) for k, p in enumerate(poses)]
    got = _sequence(frames, PERIODIC)
    assert all(t for _, t in got[1:])
    for (m, _), f in zip(got, frames):
        ref = phasepose.measure(f, PERIODIC)
        assert -math.pi / 4 < m.theta_rad <= math.pi / 4
        assert np.all(np.abs(m.center_um) <= PERIODIC.period_um / 2 + 1e-9)
        _assert_close(m, ref)


def test_a_jump_falls_back_to_the_single_frame_path():
    pose = (1.0, 2.0, 0.1)
    shape = (256, 256)
    a = _render(PERIODIC, pose, shape, 1)
    half = _render(PERIODIC, (pose[0] + 0.5 * PERIODIC.period_um, pose[1], pose[2]), shape, 2)
    m, state, tracked = measure_tracked(a, PERIODIC, None)
    assert not tracked
    m, _, tracked = measure_tracked(half, PERIODIC, state)
    assert not tracked  # half a period: beyond MAX_STEP_PERIODS
    assert MAX_STEP_PERIODS < 0.5
    _same(m, phasepose.measure(half, PERIODIC))
    # another scale (a new magnification) is not tracked either
    other = synth.render(PERIODIC, pose, synth.Camera(shape=shape, pixel_size_um=PX * 1.1), rng=3)
    m, _, tracked = measure_tracked(other, PERIODIC, state)
    assert not tracked
    _same(m, phasepose.measure(other, PERIODIC))


def test_sample_start_is_the_start_of_a_fit_of_one_cheap_pass():
    # The oracle: a crop fit that ends after one cheap pass samples its noise at its start
    # (the parameters before its step); sample_start must give that start and that sample,
    # to the bit, without the pass.
    from phasepose._lattice import edge_taper, fit_lattice, sample_start

    img = _render(PERIODIC, (1.0, 2.0, 0.1), (512, 512), 4)
    prep = phasepose._pipeline.prepare_image(img)
    ref = phasepose.measure(img, PERIODIC)
    rs, cs = slice(80, 432), slice(80, 432)
    sub, xi = prep.img[rs, cs], (prep.xi[0][cs], prep.xi[1][rs])
    taper = (edge_taper(352, 29.4), edge_taper(352, 29.4))
    kappa = 2 * math.pi * ref.pixel_size_um / PERIODIC.period_um
    theta = ref.theta_rad + 1e-4
    orders = np.array([(1, 0), (0, 1), (1, 1), (1, -1)])
    # without phases: those of the fundamentals' projections, as fit_lattice takes them
    free = sample_start(sub, xi, None, kappa=kappa, theta=theta, orders=orders, taper=taper)
    start = fit_lattice(sub, xi, None, kappa=kappa, theta=theta, phi=None, orders=orders, weighting="uniform",
                        taper=taper, max_iter=0)
    np.testing.assert_array_equal(free.phi, start.phi)
    np.testing.assert_array_equal(free.amps, start.amps)
    assert free.a0 == start.a0
    # from phases near the optimum, one cheap pass suffices and the fit samples its start
    phi = free.phi + 1e-3
    one = fit_lattice(sub, xi, None, kappa=kappa, theta=theta, phi=phi, orders=orders, weighting="uniform",
                      taper=taper, finish=False, contraction=1e-3, noise_var=free.noise_rms**2)
    assert one.iterations == 1 and one.converged
    got = sample_start(sub, xi, None, kappa=kappa, theta=theta, orders=orders, phi=phi, taper=taper)
    assert got.noise_rms == one.noise_rms and got.residual_rms == one.residual_rms
    assert got.variance == one.variance and got.variance is not None
    assert got.iterations == 0 and got.kappa == kappa and got.theta == theta
    np.testing.assert_array_equal(got.phi, phi)


def test_frames_that_keep_their_harmonics_sample_the_crop(monkeypatch):
    # 512 x 512: the crop (24 periods) is smaller than the frame, and the periodic renders'
    # harmonic set is kept, so tracked frames only sample the crop: no crop fit.
    frames, _ = _moving(PERIODIC, (1.0, 2.0, 0.1), 4, (512, 512), seed=3)
    _, state, _ = measure_tracked(frames[0], PERIODIC, None)
    assert state.crop is not None and state.selection is not None
    import phasepose._tracking as tracking

    def no_crop_fit(*args, **kwargs):
        raise AssertionError("the crop was fitted")

    monkeypatch.setattr(tracking, "fit_crop", no_crop_fit)
    for f in frames[1:]:
        m, state, tracked = measure_tracked(f, PERIODIC, state)
        assert tracked
        _assert_close(m, phasepose.measure(f, PERIODIC))


def test_a_jump_falls_back_from_a_sampled_crop():
    pose, shape = (1.0, 2.0, 0.1), (512, 512)
    a = _render(PERIODIC, pose, shape, 1)
    _, state, _ = measure_tracked(a, PERIODIC, None)
    assert state.crop is not None  # the next frame samples its crop
    for moved in (_render(PERIODIC, (pose[0] + 0.5 * PERIODIC.period_um, pose[1], pose[2]), shape, 2),
                  synth.render(PERIODIC, pose, synth.Camera(shape=shape, pixel_size_um=PX * 1.1), rng=3),
                  _render(PERIODIC, (pose[0], pose[1], pose[2] + 0.02), shape, 5)):
        m, _, tracked = measure_tracked(moved, PERIODIC, state)
        assert not tracked
        _same(m, phasepose.measure(moved, PERIODIC))


@pytest.mark.parametrize("shift_periods", [1.0, 0.7, 40.0])
def test_a_coded_target_moved_by_whole_cells_is_decoded_afresh(shift_periods):
    # One period along x (or 0.7, which looks like -0.3 modulo the lattice, or 40, another
    # code position): the phases alone cannot tell; the code window read with the carried
    # decoding shows other dots, so the frame is decoded afresh, never shifted by a period.
    shape = (856, 1024)
    pose = (-12000.0, -9000.0, 0.1)
    a = _render(CODED, pose, shape, 1)
    b = _render(CODED, (pose[0] + shift_periods * CODED.period_um, pose[1], pose[2]), shape, 2)
    _, state, _ = measure_tracked(a, CODED, None)
    m, _, tracked = measure_tracked(b, CODED, state)
    assert not tracked
    _same(m, phasepose.measure(b, CODED))


def test_a_blank_frame_resets_tracking_in_measure_stack():
    frames, _ = _moving(PERIODIC, (1.0, 2.0, 0.1), 6, (256, 256), seed=3)
    frames[2] = np.full_like(frames[2], 100)
    res = phasepose.measure_stack(np.stack(frames), PERIODIC)
    t = res.table
    assert list(t["status"]) == ["ok", "ok", "pattern_not_found", "ok", "ok", "ok"]
    assert "constant" in t["message"][2]
    assert list(t["tracked"]) == [False, True, False, False, True, True]
    assert res.meta["options"]["tracking"] is True
    for k in (0, 1, 3, 4, 5):
        ref = phasepose.measure(frames[k], PERIODIC)
        if k in (0, 3):  # the full path: the same numbers
            assert t["x_um"][k] == ref.x_um and t["theta_rad"][k] == ref.theta_rad
        for v, s in SIGMAS:
            assert abs(t[v][k] - getattr(ref, v)) <= 0.1 * getattr(ref, s)


def test_tracker_starts_afresh_after_an_error():
    frames, _ = _moving(PERIODIC, (1.0, 2.0, 0.1), 3, (256, 256), seed=4)
    tr = Tracker(PERIODIC)
    assert tr.measure(frames[0])[1] is False
    with pytest.raises(phasepose.PatternNotFoundError):
        tr.measure(np.zeros((256, 256)))
    assert tr.state is None
    assert tr.measure(frames[1])[1] is False
    assert tr.measure(frames[2])[1] is True


def test_without_tracking_the_stack_is_the_single_frame_path():
    frames, _ = _moving(CODED, (-12000.0, -9000.0, 0.1), 3, (856, 1024), seed=5)
    res = phasepose.measure_stack(np.stack(frames), CODED, tracking=False)
    assert res.meta["options"]["tracking"] is False
    assert not res.table["tracked"].any()
    for k, f in enumerate(frames):
        ref = phasepose.measure(f, CODED)
        for v, s in SIGMAS:
            assert res.table[v][k] == getattr(ref, v)
            assert res.table[s][k] == getattr(ref, s)


def test_cli_no_tracking_is_bit_identical_to_measure(tmp_path):
    frames, _ = _moving(PERIODIC, (1.0, 2.0, 0.1), 4, (256, 256), seed=6)
    stack = tmp_path / "stack.npy"
    np.save(stack, np.stack(frames))
    pat = tmp_path / "pattern.json"
    phasepose.save_pattern(PERIODIC, pat)
    tables = {}
    for flag in ("--no-tracking", None):
        out = tmp_path / f"poses{flag or ''}.csv"
        cmd = [sys.executable, "-m", "phasepose", "measure", str(stack), "-p", str(pat), "-o", str(out),
               "--no-progress"] + ([flag] if flag else [])
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        assert proc.returncode == 0, proc.stderr
        tables[flag] = phasepose.read_poses(out)
    off, on = tables["--no-tracking"], tables[None]
    assert list(off["tracked"]) == [False] * 4 and list(on["tracked"]) == [False, True, True, True]
    for k, f in enumerate(frames):
        ref = phasepose.measure(f, PERIODIC)
        for v, s in SIGMAS:
            assert off[v][k] == getattr(ref, v)  # the CSV keeps every digit (repr)
            assert abs(on[v][k] - getattr(ref, v)) <= 0.1 * getattr(ref, s)


@pytest.mark.slow
def test_tracking_with_two_workers_gives_the_serial_rows():
    frames, _ = _moving(PERIODIC, (1.0, 2.0, 0.1), 8, (256, 256), seed=7)
    stack = np.stack(frames)
    serial = phasepose.measure_stack(stack, PERIODIC).table
    par = phasepose.measure_stack(stack, PERIODIC, workers=2, chunk_size=3).table
    # each task of 3 frames starts with the full path
    assert list(par["tracked"]) == [False, True, True, False, True, True, False, True]
    assert list(par["status"]) == ["ok"] * 8
    for v, s in SIGMAS:
        assert np.all(np.abs(par[v] - serial[v]) <= 0.1 * serial[s])


def test_old_tables_without_the_tracked_column_are_read(tmp_path):
    from phasepose._output import COLUMNS

    res = phasepose.measure_stack(np.stack(_moving(PERIODIC, (1.0, 2.0, 0.1), 2, (128, 128))[0]), PERIODIC,
                                  output=tmp_path / "p.csv")
    lines = (tmp_path / "p.csv").read_text().splitlines()
    k = COLUMNS.index("tracked")
    old = [",".join(c for j, c in enumerate(line.split(",")) if j != k) for line in lines]
    (tmp_path / "old.csv").write_text("\n".join(old) + "\n")
    t = phasepose.read_poses(tmp_path / "old.csv")
    assert not t["tracked"].any()
    np.testing.assert_array_equal(t["x_um"], res.table["x_um"])
