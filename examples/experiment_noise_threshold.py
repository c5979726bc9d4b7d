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

Each case is compared with two predictions of the measurement noise: phasepose's own
per-frame uncertainty (the main prediction) and the Cramer-Rao bound of the image (rows
"vs Cramer-Rao": the best any unbiased estimator can do), so that a disagreement says
which of the two the instrument misses; rows "vs true meas. scatter" use the actual
scatter of the per-frame errors against the truth (known only in simulation), a check
of the combination law (vibration + measurement, averaging) on its own.
* ``vibration+drift``: white platform vibration (10 nm per axis, 2 urad per frame) and a
  slow drift (0.5 nm/s in x, 0.05 urad/s). The vibration is part of the prediction; the
  drift is not (it is deterministic): its figures are printed raw and detrended, and only
  the detrended ones are expected to agree.

Usage: ``python examples/experiment_noise_threshold.py [--frames 100] [--seed 1] [--env both]``
(a few minutes: about 2 s per 448 x 448 frame).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import phasepose
from synth import chain
from synth.pcr import PlanarPCR

PAPER = {"single": (8.2, 2.6), "avg3": (6.6, 1.85)}

ENVIRONMENTS = {
    "camera": chain.Environment(),
    "vibration+drift": chain.Environment(vibration_um=(0.010, 0.010), vibration_rad=2e-6,
                                         drift_um_per_s=(0.0005, 0.0), drift_rad_per_s=5e-8),
}


def one(name, env, robot, pattern, n_frames, seed, bound):
    sc = chain.Scenario(robot=robot, trajectory=chain.Trajectory.hold((0.0, 0.0, 0.0), n_frames), pattern=pattern,
                        environment=env)
    t0 = time.perf_counter()
    res = chain.run(sc, rng=seed)
    dt = time.perf_counter() - t0
    ok = res.ok
    print(f"\n[{name}] {n_frames} frames rendered and measured in {dt:.1f} s; {ok.sum()} measured, "
          f"{(~ok).sum()} failed")
    sig_th = float(np.nanmean(res.sigma[ok, 2]))
    scatter = chain.measurement_scatter(res)
    poses = res.measured_platform_pose[ok]
    time_s = res.truth.time_s[ok]
    rows = []
    for k in (1, 3):
        p = phasepose.average_frames(poses, k)
        tk = phasepose.average_frames(time_s, k)
        pred = chain.predict(sc, sigma_theta_rad=sig_th, frames_averaged=k, n=p.shape[0], bound=bound, rng=seed)
        bound = pred.bound
        lab = "single frames" if k == 1 else "averages of 3"
        rows.append(chain.compare(f"{lab}", p, pred.stats))
        low = chain.predict(sc, sigma_theta_rad=None, frames_averaged=k, n=p.shape[0], bound=bound, rng=seed)
        rows.append(chain.compare(f"{lab} vs Cramer-Rao", p, low.stats))
        orc = chain.predict(sc, sigma_theta_rad=None, frames_averaged=k, n=p.shape[0], bound=bound,
                            frame_cov=scatter, rng=seed)
        rows.append(chain.compare(f"{lab} vs true meas. scatter", p, orc.stats))
        if env.has_drift:
            rows.append(chain.compare(f"{lab}, detrended", chain.detrend(p, tk), pred.stats))
    print(chain.format_table(rows))
    e = res.error[ok]
    print(f"  truth: measured - true platform pose: mean ({e[:, 0].mean() * 1e3:+.3f}, {e[:, 1].mean() * 1e3:+.3f}) nm, "
          f"{e[:, 2].mean() * 1e6:+.3f} urad; std ({e[:, 0].std(ddof=1) * 1e3:.3f}, {e[:, 1].std(ddof=1) * 1e3:.3f}) nm, "
          f"{e[:, 2].std(ddof=1) * 1e6:.3f} urad")
    print(f"  prediction per frame: measurement sigma_c = {np.sqrt(pred.measurement_cov[0, 0]) * 1e3:.3f}, "
          f"{np.sqrt(pred.measurement_cov[1, 1]) * 1e3:.3f} nm, sigma_theta = {sig_th * 1e6:.3f} urad "
          f"(phasepose; Cramer-Rao bound {pred.bound.sigma_theta_rad * 1e6:.3f} urad, "
          f"{pred.bound.sigma_c_um[0] * 1e3:.3f} nm: efficiency factor {pred.efficiency_factor:.2f}); "
          f"vibration {env.vibration_um[0] * 1e3:.1f} nm, {env.vibration_rad * 1e6:.2f} urad")
    print(f"  paper (measured): single frames {PAPER['single'][0]} nm, {PAPER['single'][1]} urad; "
          f"averages of 3 {PAPER['avg3'][0]} nm, {PAPER['avg3'][1]} urad")
    return rows, bound


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--env", choices=["camera", "vibration+drift", "both"], default="both")
    args = ap.parse_args(argv)
    robot = PlanarPCR.paper()
    pattern = phasepose.MegarenaPattern(period_um=9.0, code_depth=12)
    names = list(ENVIRONMENTS) if args.env == "both" else [args.env]
    bound = None
    allrows = []
    for name in names:
        rows, bound = one(name, ENVIRONMENTS[name], robot, pattern, args.frames, args.seed, bound)
        allrows += [(name, r) for r in rows]
    print("\n" + chain.format_agreement(allrows))


if __name__ == "__main__":
    main()
