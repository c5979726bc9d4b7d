"""Commensurate periods: the centre error against its stated sigma near whole and half pixels per period.

When the lattice period is close to a rational number of pixels along the pixel axes, the
pixel grid aliases harmonic orders onto each other (docs/method.md, "Commensurate
periods"). Sections:

1. Map: periodic (512 x 512 px) and coded (8-bit code, 512 x 512 px) targets of 9 um,
   square dots of half the period, rendered by synth with the default optics (Gaussian
   PSF, NA 0.28) and 1 px pixel integration, at 6, 7.5, 9 and 12 px per period plus 0 to
   0.1 px, and theta = 0, 1e-4, 1e-3, 1e-2 rad; with the default sensor noise and
   noise-free. Each cell: the largest |error| / sigma of the centre point (both axes,
   ``--positions`` random sub-period positions, noisy and noise-free frames) and, in
   brackets, that frame's error and sigma in nm; "refused" counts frames refused with
   PatternNotFoundError. With ``--reference PATH`` (a checkout of another version, e.g.
   the main branch) the same frames are measured by that code too, side by side.
2. Cause: at 6, 9 and 12 px per period, theta = 0, the pairs of orders (up to 7) that
   share a sampled frequency (their separation in frequency bins of the field at +0.01
   px), the amplitudes of those orders on a render of the same camera turned by 0.3 rad
   (where they do not alias) against the amplitude model of phasepose/_aliasing.py, with
   the Gaussian and the Airy optics.
3. Time: ``measure`` of an ordinary 856 x 1024 render (9.37 px per period, theta 0.2
   rad), this checkout against ``--reference`` (two worker processes timed in turn,
   medians of ``--reps``).

Run: python examples/benchmark_commensurate.py [--reference /path/to/other/checkout]
     [--positions N] [--only 1,2,3] [--quick]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

P_UM = 9.0
BASES = (6.0, 7.5, 9.0, 12.0)
DELTAS = (0.0, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1)
THETAS = (0.0, 1e-4, 1e-3, 1e-2)
ROOT = Path(__file__).resolve().parents[1]


def pose_looking_at(p0, theta):
    c, s = math.cos(theta), math.sin(theta)
    return (-(c * p0[0] - s * p0[1]), -(s * p0[0] + c * p0[1]), theta)


def cases(quick: bool, positions: int):
    bases, deltas, thetas = (BASES, DELTAS, THETAS) if not quick else ((9.0,), (0.0, 0.01, 0.1), (0.0, 1e-3))
    for kind in ("periodic", "coded"):
        for b in bases:
            for d in deltas:
                for th in thetas:
                    for noise in (True, False):
                        for pos in range(positions):
                            yield {"kind": kind, "ppp": b + d, "theta": th, "noise": noise, "pos": pos}


def measure_case(c):
    """One frame: the centre error and sigma (nm), or the refusal."""
    import phasepose
    import synth

    pat = (phasepose.PeriodicPattern(period_um=P_UM) if c["kind"] == "periodic"
           else phasepose.MegarenaPattern(period_um=P_UM, code_depth=8))
    cam = synth.Camera(shape=(512, 512), pixel_size_um=P_UM / c["ppp"])
    rng = np.random.default_rng(1000 + c["pos"])
    p0 = (3000.0 + rng.uniform(0, P_UM), 2000.0 + rng.uniform(0, P_UM))
    img = synth.render(pat, pose_looking_at(p0, c["theta"]), cam, rng=c["pos"], noise=c["noise"])
    try:
        m = phasepose.measure(img, pat)
    except phasepose.MeasurementError as e:
        return {**c, "refused": type(e).__name__ + ": " + str(e)}
    d = np.asarray(m.center_um) - p0
    if c["kind"] == "periodic":
        d -= P_UM * np.round(d / P_UM)
    return {**c, "err_nm": (d * 1e3).tolist(), "sigma_nm": [m.sigma_center_u_um * 1e3, m.sigma_center_v_um * 1e3]}


def worker(args):
    for c in cases(args.quick, args.positions):
        print(json.dumps(measure_case(c)), flush=True)


def run_worker(path, args):
    env = {**os.environ, "PYTHONPATH": str(path)}
    cmd = [sys.executable, __file__, "--worker", "--positions", str(args.positions)] + (["--quick"] if args.quick else [])
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def summarise(results):
    """{(kind, noise, ppp, theta): (worst z, its err nm, its sigma nm, refused, frames, mean sigma nm)}."""
    table = {}
    for r in results:
        key = (r["kind"], r["noise"], round(r["ppp"], 4), r["theta"])
        z, e, s, nref, n, ssum = table.get(key, (0.0, 0.0, 0.0, 0, 0, 0.0))
        n += 1
        if "refused" in r:
            nref += 1
        else:
            err, sig = np.abs(r["err_nm"]), np.asarray(r["sigma_nm"])
            ssum += float(np.mean(sig))
            k = int(np.argmax(err / sig))
            if err[k] / sig[k] >= z:
                z, e, s = float(err[k] / sig[k]), float(err[k]), float(sig[k])
        table[key] = (z, e, s, nref, n, ssum)
    return {k: (*v[:5], v[5] / max(v[4] - v[3], 1)) for k, v in table.items()}


def cell(v):
    z, e, s, nref, n, _ = v
    if nref == n:
        return "refused"
    txt = f"{z:.1f} ({e:.2f}/{s:.3f})"
    return txt + (f", {nref}/{n} refused" if nref else "")


def section_map(args):
    print("## 1. Centre error / stated sigma (error nm / sigma nm), worst frame of each cell")
    print(f"   {args.positions} positions per cell; 512 x 512 px, 9 um period, default optics")
    mine = summarise(run_worker(ROOT, args))
    ref = summarise(run_worker(Path(args.reference).resolve(), args)) if args.reference else None
    for kind in ("periodic", "coded"):
        for noise in (True, False):
            keys = [k for k in mine if k[0] == kind and k[1] == noise]
            thetas = sorted({k[3] for k in keys})
            print(f"\n### {kind}, {'default sensor noise' if noise else 'noise-free'}"
                  + (f": this checkout <- reference {args.reference}" if ref else "") + "\n")
            print("| px/period | " + " | ".join(f"theta {t:g}" for t in thetas) + " |")
            print("|---|" + "---|" * len(thetas))
            for ppp in sorted({k[2] for k in keys}):
                cells = []
                for t in thetas:
                    key = (kind, noise, ppp, t)
                    cells.append(cell(mine[key]) + (" <- " + cell(ref[key]) if ref else ""))
                print(f"| {ppp:.3f} | " + " | ".join(cells) + " |")
            worst = max(mine[k][0] for k in keys)
            sig = [mine[k][2] for k in keys if mine[k][3] < mine[k][4]]
            print(f"\nlargest |error| / sigma: {worst:.2f}"
                  + (f" (reference {max(ref[k][0] for k in keys):.2f})" if ref else ""))
            print(f"sigma (worst frames) from {min(sig):.3f} to {max(sig):.3f} nm")
            if ref:
                # mean sigma per cell, this / reference: where the period is 0.05 px or more
                # from commensurate, or the lattice turned by 1e-2 rad; and everywhere
                both = [k for k in keys if mine[k][3] == 0 and ref[k][3] == 0 and ref[k][5] > 0]
                far = [k for k in both if k[3] >= 1e-2 or min(abs(k[2] - b) for b in BASES) >= 0.05]
                for label, ks in (("away from commensurate", far), ("all cells", both)):
                    g = [mine[k][5] / ref[k][5] for k in ks]
                    if g:
                        print(f"mean sigma this / reference, {label}: median {np.median(g):.3f}, "
                              f"{min(g):.3f} to {max(g):.3f} ({len(g)} cells)")


def section_cause(args):
    import phasepose
    import synth
    from phasepose import _aliasing as al
    from phasepose._lattice import (
        Grid,
        component_bases,
        component_sums,
        edge_taper,
        wrap_frequencies,
    )
    from phasepose._periodic import periodic_stages

    print("\n## 2. Cause: orders that share a sampled frequency, their amplitudes\n")
    orders = np.array([(n1, n2) for n1 in range(8) for n2 in range(-7, 8) if (n1 > 0 or n2 > 0)])
    pat = phasepose.PeriodicPattern(period_um=P_UM)
    for psf in ("gaussian", "airy"):
        for ppp in (6.0, 9.0, 12.0):
            cam = synth.Camera(shape=(512, 512), pixel_size_um=P_UM / ppp, psf=psf)
            # a render turned by 0.3 rad, where no order aliases onto another: its amplitudes
            img = synth.render(pat, pose_looking_at((3000.0, 2000.0), 0.3), cam, noise=False)
            prep, _, _, fit = periodic_stages(img, roi=None, mask=None, period_range_px=(3, 60),
                                                     harmonics=True, false_alarm=1e-6, min_snr=8, weighting="uniform")
            t = (edge_taper(512, 2 * ppp), edge_taper(512, 2 * ppp))
            grid = Grid(prep.xi[0], prep.xi[1], None, t)
            S = component_sums(prep.img, orders @ fit.phi, component_bases(orders, fit.kappa, fit.theta, grid))
            measured = S.real / (0.5 * grid.moments[0, 0])
            K = fit.carrier_matrix()
            params = al.amplitude_model(fit.orders, fit.orders @ K, fit.amps)
            predicted = al.predicted_amplitudes(params, orders, orders @ K, fit.amps)
            # at theta = 0, +0.01 px: which orders share a sampled frequency
            k0 = 2 * np.pi / (ppp + 0.01)
            w0 = wrap_frequencies(orders * k0)
            print(f"{psf}, {ppp:g} px/period (model: dot {params[1]:.2f} period, blur {params[2]:.3f} px):")
            seen = set()
            for i in range(len(orders)):
                for j in range(len(orders)):
                    if i == j or (j, i) in seen:
                        continue
                    for sign in (1, -1):
                        d = wrap_frequencies(w0[i] - sign * w0[j])
                        bins = math.hypot(*d) * 512 / (2 * np.pi)
                        big, small = sorted((abs(measured[i]), abs(measured[j])), reverse=True)
                        if bins < 2 and big > 0.05 * fit.amps[0] and small > 2e-3 * fit.amps[0]:
                            seen.add((i, j))
                            o_i, o_j = tuple(int(v) for v in orders[i]), tuple(int(v) for v in orders[j])
                            print(f"  {o_i} ~ {'' if sign > 0 else '-'}{o_j}: {bins:.2f} bins apart at +0.01 px; "
                                  f"amplitude / fundamental {measured[i] / fit.amps[0]:+.4f} (model "
                                  f"{predicted[i] / fit.amps[0]:+.4f}), {measured[j] / fit.amps[0]:+.4f} (model "
                                  f"{predicted[j] / fit.amps[0]:+.4f})")
            ok = np.abs(measured) > 1e-3 * fit.amps[0]
            ratio = np.abs(measured[ok] / np.where(predicted[ok] == 0, np.nan, predicted[ok]))
            print(f"  measured / model over the {int(ok.sum())} orders above 1e-3 of the fundamental: "
                  f"{np.nanmin(ratio):.2f} to {np.nanmax(ratio):.2f}")


TIMER = r"""
import sys, time, numpy as np, phasepose, synth, math
pat = phasepose.PeriodicPattern(period_um=9.0)
cam = synth.Camera(shape=(856, 1024), pixel_size_um=9.0 / 9.37)
img = synth.render(pat, (-2000.0, -1000.0, 0.2), cam, rng=1)
phasepose.measure(img, pat)
for line in sys.stdin:
    t0 = time.perf_counter(); phasepose.measure(img, pat); print(time.perf_counter() - t0, flush=True)
"""


def section_time(args):
    print("\n## 3. Time of measure, ordinary 856 x 1024 render\n")
    paths = {"this checkout": ROOT} | ({"reference": Path(args.reference).resolve()} if args.reference else {})
    procs = {k: subprocess.Popen([sys.executable, "-c", TIMER], env={**os.environ, "PYTHONPATH": str(p)},
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True) for k, p in paths.items()}
    times = {k: [] for k in procs}
    for _ in range(args.reps):
        for k, p in procs.items():
            p.stdin.write("go\n")
            p.stdin.flush()
            times[k].append(float(p.stdout.readline()))
    for p in procs.values():
        p.stdin.close()
        p.wait()
    for k, v in times.items():
        print(f"{k}: median {1e3 * float(np.median(v)):.1f} ms over {args.reps}")
    if args.reference:
        print(f"ratio this / reference: {np.median(times['this checkout']) / np.median(times['reference']):.3f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reference", help="a checkout of another version, measured beside this one")
    ap.add_argument("--positions", type=int, default=2, help="sub-period positions per cell (default 2)")
    ap.add_argument("--reps", type=int, default=21, help="timing rounds (default 21)")
    ap.add_argument("--only", default="1,2,3", help="sections to run, e.g. 1,3")
    ap.add_argument("--quick", action="store_true", help="a few cells only")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        return worker(args)
    only = {int(s) for s in args.only.split(",")}
    t0 = time.time()
    if 1 in only:
        section_map(args)
    if 2 in only:
        section_cause(args)
    if 3 in only:
        section_time(args)
    print(f"\n({time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main()
