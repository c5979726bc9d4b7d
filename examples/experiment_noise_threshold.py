"""Simulated noise threshold (the robot paper's Section VI-B): the robot holds still.

The robot holds its home position while the camera takes 100 frames of the 12-bit coded
target glued on the platform (0.154 s apart, the paper's 6.5 frames per second). The
frames are measured by phasepose and the platform pose is recovered through the
mounting (synth.chain). Printed: std_l (eq. 7) and std_a (eq. 8) of single frames and of
averages of 3 consecutive frames, beside the prediction (mean and 5-95 % interval for
that number of samples) and the paper's measured 8.2 nm / 2.6 urad (single) and
6.6 nm / 1.85 urad (averages of 3).

Two environments:

* ``camera``: no environment: only the sensor noise of the camera model;
* ``vibration+drift``: white platform vibration (10 nm per axis, 2 urad per frame) and a
  slow drift (0.5 nm/s in x, 0.05 urad/s). The vibration is part of the prediction; the
  drift is not (it is deterministic): its figures are printed raw and detrended, and only
  the detrended ones are expected to agree.

Each case is compared with two predictions of the measurement noise: phasepose's own
per-frame uncertainty (the main prediction) and the Cramer-Rao bound of the image (rows
"vs Cramer-Rao": the best any unbiased estimator can do), so that a disagreement says
which of the two the instrument misses; rows "vs true meas. scatter" use the actual
scatter of the per-frame errors against the truth (known only in simulation), a check
of the combination law (vibration + measurement, averaging) on its own.

The camera's fixed-pattern noise (PRNU, DSNU) is the same in every frame and the view
does not change: its error is a static bias of the hold, absent from the scatter.
phasepose's per-frame sigma, from one frame's residual, counts it (6-7 % for this
camera), so the prediction takes phasepose's efficiency against the bound *with* the
fixed-pattern noise and applies it to the bound *without* it (synth.chain). The static
error is printed beside its prediction.

``--seeds N`` repeats the camera-only hold for seeds 1..N and prints where each run's
std_l and std_a fall in their predicted distributions: if the prediction is right, these
percentiles are uniform over the seeds (Kolmogorov-Smirnov test), and about one run in ten
falls outside the 5-95 % interval in each column.

Usage: ``python examples/experiment_noise_threshold.py [--frames 100] [--seed 1] [--env both]
[--seeds N]`` (a few minutes: about 0.3 s per 448 x 448 frame).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import time

import numpy as np
from scipy.stats import chi2, kstest

import phasepose
import synth
from synth import chain
from synth.pcr import PlanarPCR

PAPER = {"single": (8.2, 2.6), "avg3": (6.6, 1.85)}

ENVIRONMENTS = {
    "camera": chain.Environment(),
    "vibration+drift": chain.Environment(vibration_um=(0.010, 0.010), vibration_rad=2e-6,
                                         drift_um_per_s=(0.0005, 0.0), drift_rad_per_s=5e-8),
}


def one(name, env, robot, pattern, n_frames, seed, bounds):
    sc = chain.Scenario(robot=robot, trajectory=chain.Trajectory.hold((0.0, 0.0, 0.0), n_frames), pattern=pattern,
                        environment=env)
    t0 = time.perf_counter()
    res = chain.run(sc, rng=seed)
    dt = time.perf_counter() - t0
    ok = res.ok
    print(f"\n[{name}] {n_frames} frames rendered and measured in {dt:.1f} s; {ok.sum()} measured, "
          f"{(~ok).sum()} failed")
    sig_th = float(np.nanmean(res.sigma[ok, 2]))
    sig_c = tuple(np.nanmean(res.sigma_center[ok], axis=0))
    scatter = chain.measurement_scatter(res)
    poses = res.measured_platform_pose[ok]
    time_s = res.truth.time_s[ok]
    if bounds is None:
        nominal = np.column_stack(robot.forward(sc.trajectory.q_um[:1]))[0]  # what predict() uses
        bounds = chain.measurement_bounds(pattern, sc.mounting.pattern_pose(nominal), sc.camera)
    bt, bf = bounds
    rows = []
    for k in (1, 3):
        p = phasepose.average_frames(poses, k)
        tk = phasepose.average_frames(time_s, k)
        kw = dict(frames_averaged=k, n=p.shape[0], bound=bt, frame_bound=bf, rng=seed)
        pred = chain.predict(sc, sigma_theta_rad=sig_th, sigma_center_um=sig_c, **kw)
        if k == 1:
            pred1 = pred
        lab = "single frames" if k == 1 else "averages of 3"
        rows.append(chain.compare(f"{lab}", p, pred.stats))
        low = chain.predict(sc, sigma_theta_rad=None, **kw)
        rows.append(chain.compare(f"{lab} vs Cramer-Rao", p, low.stats))
        orc = chain.predict(sc, sigma_theta_rad=None, frame_cov=scatter, **kw)
        rows.append(chain.compare(f"{lab} vs true meas. scatter", p, orc.stats))
        if env.has_drift:
            rows.append(chain.compare(f"{lab}, detrended", chain.detrend(p, tk), pred.stats))
    print(chain.format_table(rows))
    e = res.error[ok]
    print(f"  truth: measured - true platform pose: mean ({e[:, 0].mean() * 1e3:+.3f}, {e[:, 1].mean() * 1e3:+.3f}) nm, "
          f"{e[:, 2].mean() * 1e6:+.3f} urad; std ({e[:, 0].std(ddof=1) * 1e3:.3f}, {e[:, 1].std(ddof=1) * 1e3:.3f}) nm, "
          f"{e[:, 2].std(ddof=1) * 1e6:.3f} urad")
    f = pred1.efficiency_factor
    sm = np.sqrt(np.diag(pred1.measurement_cov)) * [1e3, 1e3, 1e6]
    print(f"  phasepose per frame (stated, fixed-pattern noise included): sigma_c {sig_c[0] * 1e3:.3f}, "
          f"{sig_c[1] * 1e3:.3f} nm, sigma_theta {sig_th * 1e6:.3f} urad; Cramer-Rao bound with / without the "
          f"fixed-pattern noise {bf.sigma_c_um[0] * 1e3:.3f} / {bt.sigma_c_um[0] * 1e3:.3f} nm, "
          f"{bf.sigma_theta_rad * 1e6:.3f} / {bt.sigma_theta_rad * 1e6:.3f} urad; efficiency {f[0]:.3f}, {f[1]:.3f}, "
          f"{f[2]:.3f}")
    print(f"  prediction of the scatter per frame (platform): {sm[0]:.3f}, {sm[1]:.3f} nm, {sm[2]:.3f} urad; "
          f"actual (truth) {e[:, 0].std(ddof=1) * 1e3:.3f}, {e[:, 1].std(ddof=1) * 1e3:.3f} nm, "
          f"{e[:, 2].std(ddof=1) * 1e6:.3f} urad; vibration {env.vibration_um[0] * 1e3:.1f} nm, "
          f"{env.vibration_rad * 1e6:.2f} urad")
    if not env.has_drift:
        # The static error of the hold: the mean error minus the estimator's own bias on the
        # noise-free image (no fixed pattern, no temporal noise) is this camera's
        # fixed-pattern error, one draw of a zero-mean error of covariance static_cov.
        pose0 = tuple(res.truth.pattern_pose[0])
        m0 = phasepose.measure(synth.render(pattern, pose0, sc.camera, noise=False), pattern)
        bias0 = sc.mounting.platform_pose(np.array([m0.center_um]), m0.theta_rad)[0] - res.truth.platform_pose[0]
        stat = e.mean(axis=0) - bias0
        cov_stat = pred1.static_cov + pred1.measurement_cov / e.shape[0]
        z2 = float(stat @ np.linalg.solve(cov_stat, stat))
        ss = np.sqrt(np.diag(pred1.static_cov)) * [1e3, 1e3, 1e6]
        print(f"  static error of the hold (mean error - noise-free bias {bias0[0] * 1e3:+.3f}, {bias0[1] * 1e3:+.3f} nm, "
              f"{bias0[2] * 1e6:+.3f} urad): {stat[0] * 1e3:+.3f}, {stat[1] * 1e3:+.3f} nm, {stat[2] * 1e6:+.3f} urad; "
              f"predicted fixed-pattern error sd {ss[0]:.3f}, {ss[1]:.3f} nm, {ss[2]:.3f} urad: chi^2(3) {z2:.2f} "
              f"(percentile {100 * chi2.cdf(z2, 3):.1f})")
    print(f"  paper (measured): single frames {PAPER['single'][0]} nm, {PAPER['single'][1]} urad; "
          f"averages of 3 {PAPER['avg3'][0]} nm, {PAPER['avg3'][1]} urad")
    return rows, bounds


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--env", choices=["camera", "vibration+drift", "both"], default="both")
    ap.add_argument("--seeds", type=int, default=0,
                    help="repeat the camera-only hold for seeds 1..N and test the percentiles for uniformity")
    args = ap.parse_args(argv)
    robot = PlanarPCR.paper()
    pattern = phasepose.MegarenaPattern(period_um=9.0, code_depth=12)
    if args.seeds:
        return over_seeds(robot, pattern, args.frames, args.seeds)
    names = list(ENVIRONMENTS) if args.env == "both" else [args.env]
    bounds = None
    allrows = []
    for name in names:
        rows, bounds = one(name, ENVIRONMENTS[name], robot, pattern, args.frames, args.seed, bounds)
        allrows += [(name, r) for r in rows]
    print("\n" + chain.format_agreement(allrows))


def over_seeds(robot, pattern, n_frames, n_seeds):
    """The camera-only hold for seeds 1..n_seeds: percentiles of the main prediction."""
    cols = ["single std_l", "single std_a", "avg-3 std_l", "avg-3 std_a"]
    table, bounds = [], None
    print(f"camera-only hold of {n_frames} frames, seeds 1..{n_seeds}: percentile of each measured figure in its "
          "predicted distribution")
    print("seed  " + "  ".join(f"{c:>12s}" for c in cols))
    for seed in range(1, n_seeds + 1):
        with contextlib.redirect_stdout(io.StringIO()):  # the per-run report, not needed here
            rows, bounds = one("camera", ENVIRONMENTS["camera"], robot, pattern, n_frames, seed, bounds)
        single = next(r for r in rows if r.label == "single frames")
        avg3 = next(r for r in rows if r.label == "averages of 3")
        pct = [single.std_l_percentile, single.std_a_percentile, avg3.std_l_percentile, avg3.std_a_percentile]
        table.append(pct)
        print(f"{seed:4d}  " + "  ".join(f"{v:12.1f}" for v in pct), flush=True)
    t = np.array(table)
    outside = int(np.sum((t < 5) | (t > 95)))
    print("mean  " + "  ".join(f"{v:12.1f}" for v in t.mean(axis=0)))
    print("KS p  " + "  ".join(f"{kstest(t[:, j] / 100, 'uniform').pvalue:12.2f}" for j in range(t.shape[1])))
    print(f"{outside} of {t.size} outside the 5-95 % interval ({0.1 * t.size:.0f} expected if the prediction is right)")


if __name__ == "__main__":
    main()
