"""Speed of phasepose.measure_stack on recorded stacks: tracking, throughput and memory.

Measures, in one run and on this machine:

1. tracking: the time of ``measure_stack`` (each frame from the previous frame's fit) over
   that of as many independent ``phasepose.measure`` calls, in this process, one worker,
   the two ways interleaved several times (ratio of the medians), on a slowly moving
   lattice (0.1 to 0.3 period and 2 urad per frame) for periodic and coded targets and
   frame sizes from 512 x 512 to 2048 x 2048, in wall time and in this process's CPU time
   (steadier on a shared machine); with the largest differences between the two ways'
   results (pose and centre point in standard deviations, the standard deviations
   relative), and the stack runner's own time per frame (reading, the row, the CSV)
   measured with a trivial estimator;
2. frames per second on a moving stack of TIFF frames with 1 worker (in process), 2
   worker processes, and a local Dask cluster of 2 worker processes (tasks of
   ``--chunk-size`` consecutive frames, each tracked from its first frame); the parallel
   figures are also given as ratios to the serial one measured in the same run;
3. the peak memory (maximum resident set size of a fresh process) of measure_stack on a
   long stack (default 5000 frames of 256 x 256; ``--memory-size 1024`` for full frames,
   10 GiB of temporary disk) and on one ten times shorter: bounded memory means the two
   peaks are about equal, whatever the length (the table of results, ~2 kB a frame, is
   all that grows).

The stacks are rendered with synth into a temporary folder that is removed at the end.

Usage::

    python examples/benchmark_stack.py                       # defaults below
    python examples/benchmark_stack.py --quick               # a smoke run, well under a minute
    python examples/benchmark_stack.py --frames 120 --memory-frames 5000 --memory-size 256
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np


def render_frames(n_distinct, size, rng=0):
    import phasepose
    import synth

    pat = phasepose.PeriodicPattern(period_um=9.0)
    # The default 0.24 um pixels, coarser for small frames so that >= 12 periods are seen.
    cam = synth.Camera(shape=(size, size), pixel_size_um=max(0.24, 9.0 * 12 / size))
    gen = np.random.default_rng(rng)
    return pat, [synth.render(pat, (gen.uniform(-4, 4), gen.uniform(-4, 4), gen.uniform(-0.3, 0.3)), cam,
                              rng=gen) for _ in range(n_distinct)]


#: Frame shapes of the tracking comparison (rows, columns).
TRACKING_SHAPES = ((512, 512), (856, 1024), (1024, 1024), (2048, 2048))


def moving_frames(kind, shape, n, rng=0):
    """``n`` frames of a lattice moving 0.1 to 0.3 period per frame (random directions) and
    turning 2 urad per frame; 14.7 px per period, and 8 on coded frames under 800 px, which
    would show too little of the code to decode it at 14.7."""
    import phasepose
    import synth

    if kind == "periodic":
        pat, start = phasepose.PeriodicPattern(period_um=9.0), (1.0, 2.0, 0.1)
    else:
        pat, start = phasepose.MegarenaPattern(period_um=9.0, code_depth=12), (-12000.0, -9000.0, 0.1)
    period_px = 14.7 if kind == "periodic" or min(shape) >= 800 else 8.0
    cam = synth.Camera(shape=shape, pixel_size_um=9.0 / period_px)
    gen = np.random.default_rng(rng)
    pos = np.cumsum(gen.uniform(0.1, 0.3, (n, 2)) * 9.0 * gen.choice([-1, 1], (n, 2)), axis=0)
    return pat, [synth.render(pat, (start[0] + pos[k, 0], start[1] + pos[k, 1], start[2] + 2e-6 * k), cam, rng=k)
                 for k in range(n)]


def tracking_ratio(kind, shape, n, reps):
    """Median wall and CPU times of measure_stack (tracking) and of n measure calls,
    interleaved; the frames tracked; the largest differences from the single-frame results:
    of the pose and of the centre point in standard deviations, and of the standard
    deviations relative."""
    import phasepose

    pat, frames = moving_frames(kind, shape, n)
    stack = np.stack(frames)
    t_stack, t_single = [], []
    res = single = None
    for _ in range(reps):
        res, dt = timed(lambda: phasepose.measure_stack(stack, pat), cpu=True)
        t_stack.append(dt)
        single, dt = timed(lambda: [phasepose.measure(f, pat) for f in frames], cpu=True)
        t_single.append(dt)
    assert res.n_ok == n, res.counts
    t = res.table
    worst = worst_center = worst_sigma = 0.0
    for k, m in enumerate(single):
        for v, sv in (("x_um", "sigma_x_um"), ("y_um", "sigma_y_um"), ("theta_rad", "sigma_theta_rad"),
                      ("pixel_size_um", "sigma_pixel_size_um")):
            worst = max(worst, abs(t[v][k] - getattr(m, v)) / getattr(m, sv))
            worst_sigma = max(worst_sigma, abs(t[sv][k] / getattr(m, sv) - 1.0))
        for v, sv, c in (("center_u_um", "sigma_center_u_um", 0), ("center_v_um", "sigma_center_v_um", 1)):
            worst_center = max(worst_center, abs(t[v][k] - m.center_um[c]) / getattr(m, sv))
    wall = float(np.median([a for a, _ in t_stack])), float(np.median([a for a, _ in t_single]))
    cpu = float(np.median([b for _, b in t_stack])), float(np.median([b for _, b in t_single]))
    return wall, cpu, int(t["tracked"].sum()), worst, worst_center, worst_sigma


def stage_shares(shape, n, reps):
    """CPU time of each stage of the single-frame periodic path (phasepose._pipeline), in
    shares of their sum, medians over ``reps`` passes over ``n`` moving frames: what a
    tracked frame can skip, and what it runs as well (the whole-field fit)."""
    from phasepose._pipeline import (
        fit_crop,
        fit_field,
        locate_carriers,
        prepare_image,
        select_harmonics,
    )
    from phasepose._spectrum import DEFAULT_FALSE_ALARM, DEFAULT_PERIOD_RANGE
    from phasepose._threads import limited_blas

    _, frames = moving_frames("periodic", shape, n)
    names = ("prepare", "carriers", "crop fit", "harmonics", "whole field")
    per = {k: [] for k in names}

    @limited_blas
    def one(img):
        c = [time.process_time()]
        prep = prepare_image(img)
        c.append(time.process_time())
        car = locate_carriers(prep, period_range_px=DEFAULT_PERIOD_RANGE, false_alarm=DEFAULT_FALSE_ALARM)
        c.append(time.process_time())
        crop = fit_crop(prep, car.kappa, car.theta, harmonics=True, weighting="auto")
        c.append(time.process_time())
        model = select_harmonics(crop, harmonics=True)
        c.append(time.process_time())
        fit_field(prep, crop, model, weighting="auto")
        c.append(time.process_time())
        return np.diff(c)

    for _ in range(reps):
        t = np.sum([one(f) for f in frames], axis=0)
        for k, v in zip(names, t):
            per[k].append(v)
    med = {k: float(np.median(v)) for k, v in per.items()}
    total = sum(med.values())
    return {k: v / total for k, v in med.items()}, total / n


def tracked_shares(shape, n, reps):
    """CPU time of the parts of a tracked periodic frame (phasepose._tracking), in shares of
    the single-frame measurement of the same frames (``phasepose.measure``), medians over
    ``reps`` interleaved passes over ``n`` moving frames: what a tracked frame still runs."""
    import phasepose
    import phasepose._pipeline as pipeline
    import phasepose._tracking as tracking

    _, frames = moving_frames("periodic", shape, n)
    parts = {"prepare": (tracking, "prepare_image"), "crop": (tracking, "_sampled_crop"),
             "whole field": (tracking, "fit_field"), "  of it the binned start": (pipeline, "binned_start"),
             "measurement": (tracking, "periodic_measurement")}
    spent = dict.fromkeys(parts, 0.0)
    saved = {k: getattr(mod, name) for k, (mod, name) in parts.items()}

    def timer(key, fun):
        def timed_part(*args, **kwargs):
            c = time.process_time()
            try:
                return fun(*args, **kwargs)
            finally:
                spent[key] += time.process_time() - c
        return timed_part

    per = {k: [] for k in parts}
    single, total = [], []
    for _ in range(reps):
        for k, (mod, name) in parts.items():
            setattr(mod, name, timer(k, saved[k]))
        spent.update(dict.fromkeys(parts, 0.0))
        try:
            state, c = None, 0.0
            for f in frames:
                c0 = time.process_time()
                _, state, tracked = tracking.measure_tracked(f, phasepose.PeriodicPattern(period_um=9.0), state)
                c += time.process_time() - c0 if tracked else 0.0
        finally:
            for k, (mod, name) in parts.items():
                setattr(mod, name, saved[k])
        total.append(c)
        for k in parts:
            per[k].append(spent[k])
        c0 = time.process_time()
        for f in frames[1:]:
            phasepose.measure(f, phasepose.PeriodicPattern(period_um=9.0))
        single.append(time.process_time() - c0)
    ref = float(np.median(single))
    return {k: float(np.median(v)) / ref for k, v in per.items()}, float(np.median(total)) / ref, ref / (n - 1)


def runner_overhead(path, n, out_dir):
    """Seconds per frame of measure_stack itself (reading the TIFF, the row, the CSV), with
    an estimator that returns a fixed result at once."""
    import phasepose

    fixed = phasepose.Measurement(x_um=0.0, y_um=0.0, theta_rad=0.0, pixel_size_um=1.0, sigma_x_um=1e-3,
                                  sigma_y_um=1e-3, sigma_theta_rad=1e-6, sigma_pixel_size_um=1e-6,
                                  absolute=False)
    _, dt = timed(lambda: phasepose.measure_stack(path, phasepose.PeriodicPattern(period_um=9.0),
                                                  output=os.path.join(out_dir, "overhead.csv"),
                                                  _measure=lambda img, pat, **kw: fixed))
    return dt / n


def write_stack(path, frames, n):
    import tifffile

    with tifffile.TiffWriter(path, bigtiff=True) as w:
        for k in range(n):
            w.write(frames[k % len(frames)], contiguous=False)


def timed(fn, cpu=False):
    """``fn()``, and its wall time (s); with ``cpu=True`` its (wall, CPU) times: the CPU time
    of this process (all its threads) is the steadier figure on a machine shared with other
    work."""
    t0, c0 = time.perf_counter(), time.process_time()
    res = fn()
    wall, used = time.perf_counter() - t0, time.process_time() - c0
    return res, ((wall, used) if cpu else wall)


def throughput(path, path_small, pat, n, out_dir, chunk_size):
    """Frames per second of each backend: wall time of the whole call (start-up included),
    and the steady rate once workers are up, (n - 2) / (t_n - t_2), where t_2 is the time of
    the same call on a 2-frame stack (start-up and one frame per worker)."""
    from phasepose import measure_stack

    rows = {}

    def run(name, **kw):
        res, dt = timed(lambda: measure_stack(path, pat, output=os.path.join(out_dir, f"{name}.csv"), **kw))
        assert res.n_ok == n, res.counts
        _, dt2 = timed(lambda: measure_stack(path_small, pat, output=os.path.join(out_dir, f"{name}-2.csv"), **kw))
        rows[name] = (n / dt, (n - 2) / max(dt - dt2, 1e-9), dt2)

    # Warm-up: imports, FFT plans and caches, so the serial figure is not penalised.
    measure_stack(path_small, pat, output=None)
    run("serial (workers=1)")
    run("serial, no tracking", tracking=False)
    run("processes (workers=2)", workers=2, chunk_size=chunk_size)
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        client.run(lambda: __import__("phasepose"))  # workers import the estimator first
        run("dask LocalCluster (2 processes x 1 thread)", scheduler=client, chunk_size=chunk_size)
    return rows


def memory_child(path, out):
    """Run in a fresh process: measure the whole stack, print the peak RSS in MiB."""
    import phasepose
    from phasepose import measure_stack

    pat = phasepose.PeriodicPattern(period_um=9.0)
    t0 = time.perf_counter()
    res = measure_stack(path, pat, output=out)
    dt = time.perf_counter() - t0
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB
    print(json.dumps({"frames": res.n_frames, "ok": res.n_ok, "peak_rss_mib": peak_mib, "seconds": dt}))


def memory(path_long, n_long, path_short, n_short, out_dir):
    out = {}
    for path, n in ((path_short, n_short), (path_long, n_long)):
        r = subprocess.run([sys.executable, __file__, "--_memory-child", path, os.path.join(out_dir, f"m{n}.csv")],
                           capture_output=True, text=True, check=True)
        out[n] = json.loads(r.stdout.strip().splitlines()[-1])
        assert out[n]["ok"] == n, out[n]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true",
                    help="a smoke run: small frames, few frames and repetitions (figures only indicative)")
    ap.add_argument("--tracking-frames", type=int, default=24, help="frames of each tracking stack (default 24)")
    ap.add_argument("--tracking-reps", type=int, default=3,
                    help="interleaved repetitions of the tracking comparison (default 3)")
    ap.add_argument("--frames", type=int, default=120, help="frames of the throughput stack (default 120)")
    ap.add_argument("--size", type=int, default=1024, help="frame side in pixels for the throughput (default 1024)")
    ap.add_argument("--chunk-size", type=int, default=8,
                    help="consecutive frames per task of the parallel backends (default 8)")
    ap.add_argument("--memory-frames", type=int, default=5000, help="frames of the long stack (default 5000)")
    ap.add_argument("--memory-size", type=int, default=256,
                    help="frame side for the memory test (default 256: 5000 frames of 1024 take 10 GiB of disk)")
    ap.add_argument("--tracking-shapes", default=None,
                    help="frame shapes of the tracking comparison, e.g. 512x512,856x1024 (default: all four)")
    ap.add_argument("--tracking-kinds", default="periodic,coded",
                    help="targets of the tracking comparison (default periodic,coded)")
    ap.add_argument("--skip-stages", action="store_true", help="skip the stage shares of the single-frame path")
    ap.add_argument("--skip-tracking", action="store_true")
    ap.add_argument("--skip-memory", action="store_true")
    ap.add_argument("--skip-throughput", action="store_true")
    ap.add_argument("--_memory-child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._memory_child:
        memory_child(*args._memory_child)
        return 0
    shapes = TRACKING_SHAPES
    if args.tracking_shapes:
        shapes = tuple(tuple(int(v) for v in s.split("x")) for s in args.tracking_shapes.split(","))
    if args.quick:
        shapes = ((512, 512), (856, 1024))
        args.tracking_frames, args.tracking_reps = 6, 2
        args.frames, args.size, args.chunk_size = 12, 256, 4
        args.memory_frames, args.memory_size = 200, 128
    print(f"cores: {os.cpu_count()}; numpy {np.__version__}")
    with tempfile.TemporaryDirectory(prefix="phasepose-bench-") as d:
        if not args.skip_tracking:
            print(f"\ntracking: measure_stack over {args.tracking_frames} independent measure calls, "
                  f"{args.tracking_frames} frames, in this process, median of {args.tracking_reps} interleaved runs")
            print(f"  {'target':9s} {'frame':>11s} {'stack s':>8s} {'measure s':>9s} {'ratio':>6s} {'cpu ratio':>9s} "
                  f"{'tracked':>8s} {'pose':>6s} {'centre':>6s} {'sigmas':>7s}")
            for kind in args.tracking_kinds.split(","):
                for shape in shapes:
                    (t_st, t_m), (c_st, c_m), n_tr, worst, w_c, w_s = tracking_ratio(
                        kind, shape, args.tracking_frames, args.tracking_reps)
                    print(f"  {kind:9s} {shape[0]:5d}x{shape[1]:<5d} {t_st:8.3f} {t_m:9.3f} {t_st / t_m:6.2f} "
                          f"{c_st / c_m:9.2f} {n_tr:4d}/{args.tracking_frames:<3d} {worst:6.3f} {w_c:6.3f} "
                          f"{100 * w_s:6.2f}%")
            print("  (ratio: wall time, cpu ratio: CPU time of this process; pose, centre: largest |difference| "
                  "from measure over the stack in its standard deviations; sigmas: largest relative difference "
                  "of the standard deviations)")
            if not args.skip_stages:
                shares, per_frame = stage_shares((856, 1024), args.tracking_frames, args.tracking_reps)
                print(f"  stages of the single-frame periodic path, 856 x 1024 ({per_frame * 1e3:.1f} ms CPU a frame): "
                      + ", ".join(f"{k} {100 * v:.0f} %" for k, v in shares.items()))
                shares, whole, per_frame = tracked_shares((856, 1024), args.tracking_frames, args.tracking_reps)
                print(f"  a tracked periodic frame, 856 x 1024, in shares of a single-frame measurement "
                      f"({per_frame * 1e3:.1f} ms CPU): {100 * whole:.0f} % in all, "
                      + ", ".join(f"{k.strip()} {100 * v:.0f} %" for k, v in shares.items()))
        if not args.skip_throughput:
            pat, frames = moving_frames("periodic", (args.size, args.size), args.frames, rng=2)
            p, p2 = os.path.join(d, "throughput.tif"), os.path.join(d, "two.tif")
            write_stack(p, frames, args.frames)
            write_stack(p2, frames[:2], 2)
            per_frame = runner_overhead(p, args.frames, d)
            print(f"\nstack runner's own time (TIFF reading, row, CSV; a trivial estimator): "
                  f"{per_frame * 1e3:.2f} ms per frame of {args.size} x {args.size}")
            rows = throughput(p, p2, pat, args.frames, d, args.chunk_size)
            base = rows["serial (workers=1)"][1]
            print(f"\nthroughput, {args.frames} frames of {args.size} x {args.size} uint16 of a moving lattice, "
                  f"tracking (parallel: tasks of {args.chunk_size} frames) "
                  "(whole call | steady rate after start-up | time of a 2-frame call):")
            for name, (fps, steady, t2) in rows.items():
                print(f"  {name:45s} {fps:7.2f} frames/s | {steady:7.2f} frames/s, x{steady / base:.2f} of serial "
                      f"| {t2:5.2f} s")
        if not args.skip_memory:
            _, frames = render_frames(4, args.memory_size, rng=1)
            n_short = max(10, args.memory_frames // 10)
            pl, ps = os.path.join(d, "long.tif"), os.path.join(d, "short.tif")
            (_, t_w) = timed(lambda: write_stack(pl, frames, args.memory_frames))
            write_stack(ps, frames, n_short)
            gib = os.path.getsize(pl) / 2**30
            print(f"\nmemory: long stack {args.memory_frames} frames of {args.memory_size} x {args.memory_size} "
                  f"({gib:.2f} GiB on disk, written in {t_w:.0f} s)")
            res = memory(pl, args.memory_frames, ps, n_short, d)
            for n, r in sorted(res.items()):
                print(f"  {n:6d} frames: peak RSS {r['peak_rss_mib']:7.1f} MiB, {r['ok']} measured, "
                      f"{r['frames'] / r['seconds']:.1f} frames/s")
            a, b = res[n_short]["peak_rss_mib"], res[args.memory_frames]["peak_rss_mib"]
            print(f"  peak(long) / peak(short) = {b / a:.3f} for a stack {args.memory_frames // n_short}x longer "
                  f"(the whole long stack would take {gib * 1024:.0f} MiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
