"""The robot paper's set-up: random views of a 12-bit Megarena target, decoded or refused.

The camera is ``synth.Camera.paper()`` (3088 x 2076 px at 0.24 um/px, the paper's IDS
camera behind a 10x objective, with its noise) and the target a 12-bit Megarena code of
9 um period: 37.5 px per period, 82 x 55 periods in view. Each trial puts a point drawn
uniformly over the target's extent less the view's half-diagonal (and 3 periods) at the
image centre, at a rotation drawn uniformly over the full turn, renders the frame and
measures it with the defaults of ``phasepose.measure``. A named case comes first: the
target's middle at theta = 0.

Every trial is classified right (the decoded lattice index of the truth, the centre within
half a period, theta within 0.1 rad), refused (``PatternNotFoundError`` or
``DecodingError``; the reasons are counted, with their numbers blanked), or WRONG (any
other answer: printed with a reproduction snippet; the script then exits with status 1).
The measure's time is reported per trial (median and 90th percentile; the render's apart).

Each trial is drawn from ``(seed, index)`` alone, so the figures do not depend on the
number of worker processes. With 500 trials, 99 % success means at most 5 refusals; if the
true rate were 98 %, 5 or fewer refusals in 500 would have a probability of 6 %.

Usage::

    python examples/benchmark_robot_setup.py            # 500 trials (~10 min on 2 cores)
    python examples/benchmark_robot_setup.py --quick    # 10 trials and the named case
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time
from collections import Counter
from multiprocessing import get_context

import numpy as np

import phasepose
import synth
from phasepose import DecodingError, MegarenaPattern, PatternNotFoundError

P_UM = 9.0  # the paper's target period, um
DEPTH = 12
RELIABLE = 0.99


def say(*a):
    print(*a, flush=True)


def pose_looking_at(cu_um, cv_um, theta_rad):
    """Pose that puts pattern point (cu, cv) at the image centre: ``t = -R c``."""
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    return (-(c * cu_um - s * cv_um), -(s * cu_um + c * cv_um), float(theta_rad))


def draw_trial(seed: int, k: int) -> dict:
    """Trial ``k``: a pure function of the seed and the index."""
    rng = np.random.default_rng([seed, k])
    pat = MegarenaPattern(P_UM, DEPTH)
    cam = synth.Camera.paper()
    H, W = cam.shape
    margin = 0.5 * math.hypot(H, W) * cam.pixel_size_um + 3 * P_UM
    cu, cv = rng.uniform(margin, pat.size_um - margin, 2)
    theta = float(rng.uniform(-math.pi, math.pi))
    return {"k": k, "name": f"random {k}", "cu": float(cu), "cv": float(cv), "theta": theta,
            "render_seed": int(rng.integers(2**31))}


def middle_case(seed: int) -> dict:
    """The named case: the target's middle at theta = 0."""
    half = MegarenaPattern(P_UM, DEPTH).size_um / 2
    return {"k": -1, "name": "middle, theta = 0", "cu": half, "cv": half, "theta": 0.0, "render_seed": seed}


def reason_of(message: str) -> str:
    """A refusal's message with its numbers blanked, so that like reasons count together."""
    return re.sub(r"-?\d+(\.\d+)?(e-?\d+)?", "#", message)[:150]


def run_trial(spec: dict) -> dict:
    """Render, measure and classify one trial."""
    pat = MegarenaPattern(P_UM, DEPTH)
    cam = synth.Camera.paper()
    t0 = time.perf_counter()
    img = synth.render(pat, pose_looking_at(spec["cu"], spec["cv"], spec["theta"]), cam, rng=spec["render_seed"])
    t1 = time.perf_counter()
    out = dict(spec)
    try:
        m = phasepose.measure(img, pat)
    except (DecodingError, PatternNotFoundError) as e:
        out.update(outcome="refused", error=type(e).__name__, message=str(e))
    except Exception as e:  # noqa: BLE001 - anything else is a bug of its own: report it
        out.update(outcome="WRONG", error=type(e).__name__, message=str(e))
    else:
        err = float(np.hypot(*(np.array(m.center_um) - (spec["cu"], spec["cv"]))))
        dth = (m.theta_rad - spec["theta"] + math.pi) % (2 * math.pi) - math.pi
        want = (round(spec["cv"] / P_UM), round(spec["cu"] / P_UM))
        got = (m.decoding.row_index, m.decoding.col_index)
        # a truth within 1 % of a period of a half-integer index may round either way
        tie = any(abs(abs(v / P_UM - round(v / P_UM)) - 0.5) < 0.01 for v in (spec["cu"], spec["cv"]))
        ok = (got == want or (tie and err < 0.01 * P_UM)) and err < P_UM / 2 and abs(dth) < 0.1
        out.update(outcome="right" if ok else "WRONG", err_um=err, dtheta_rad=float(dth), got=got, want=want,
                   p_wrong=m.decoding.p_wrong, bits=m.decoding.bits_visible)
    out.update(t_render=t1 - t0, t_measure=time.perf_counter() - t1)
    return out


def progress(results, total: int, save: str) -> list:
    """The results as they come, with a line every 50 (right and refused so far), each
    written to ``save`` (a JSON line) when given."""
    out = []
    f = open(save, "w") if save else None  # noqa: SIM115 - written as the results come
    for r in results:
        out.append(r)
        if f:
            f.write(json.dumps(r) + "\n")
            f.flush()
        if len(out) % 50 == 0 or len(out) == total:
            n_right = sum(x["outcome"] == "right" for x in out)
            say(f"  {len(out)}/{total} done: {n_right} right, {len(out) - n_right} not")
    if f:
        f.close()
    return out


def reproduction(r: dict) -> str:
    return (
        "import math, phasepose, synth\n"
        f"pat = phasepose.MegarenaPattern({P_UM}, {DEPTH})\n"
        f"cu, cv, th = {r['cu']!r}, {r['cv']!r}, {r['theta']!r}\n"
        "pose = (-(math.cos(th)*cu - math.sin(th)*cv), -(math.sin(th)*cu + math.cos(th)*cv), th)\n"
        f"img = synth.render(pat, pose, synth.Camera.paper(), rng={r['render_seed']})\n"
        "m = phasepose.measure(img, pat)\n"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=500, help="random views (default 500)")
    ap.add_argument("--quick", action="store_true", help="10 random views and the named case")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--save", default="", help="write one JSON line per trial to this file")
    args = ap.parse_args(argv)
    n = 10 if args.quick else args.trials
    specs = [middle_case(args.seed)] + [draw_trial(args.seed, k) for k in range(n)]
    cam = synth.Camera.paper()
    say(f"robot paper's set-up: {cam.shape[1]} x {cam.shape[0]} px at {cam.pixel_size_um} um/px, "
        f"{DEPTH}-bit target of {P_UM} um period ({P_UM / cam.pixel_size_um:.1f} px/period); "
        f"the named case and {n} random views, {args.workers} worker(s)")
    t0 = time.perf_counter()
    if args.workers > 1:
        # one BLAS thread per worker (they inherit the environment): parallelism comes from the workers
        for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(v, "1")
        with get_context("spawn").Pool(args.workers) as pool:
            res = progress(pool.imap_unordered(run_trial, specs), len(specs), args.save)
    else:
        res = progress(map(run_trial, specs), len(specs), args.save)
    res.sort(key=lambda r: r["k"])
    wall = time.perf_counter() - t0

    named, rand = res[0], res[1:]
    say(f"\nnamed case ({named['name']}): {named['outcome']}"
        + (f", centre error {named['err_um'] * 1e3:.2f} nm, p_wrong {named['p_wrong']:.1e}"
           if named["outcome"] == "right" else f": {named.get('message', '')}"))
    counts = Counter(r["outcome"] for r in rand)
    right = counts["right"]
    say(f"\nrandom views: {right} right, {counts['refused']} refused, {counts['WRONG']} wrong of {len(rand)} "
        f"({100 * right / len(rand):.1f} % right)")
    reasons = Counter(f"{r['error']}: {reason_of(r['message'])}" for r in rand if r["outcome"] == "refused")
    if reasons:
        say("refusals by reason (numbers blanked):")
        for why, v in reasons.most_common():
            say(f"  {v:>4}  {why}")
    oks = [r for r in res if r["outcome"] == "right"]
    if oks:
        e = np.array([r["err_um"] for r in oks]) * 1e3
        say(f"decoded: centre error median {np.median(e):.2f} nm, max {e.max():.2f} nm")
    tm = np.array([r["t_measure"] for r in res])
    tr = np.array([r["t_render"] for r in res])
    say(f"time per measure: median {1e3 * np.median(tm):.0f} ms, 90th percentile {1e3 * np.percentile(tm, 90):.0f} ms "
        f"(render {np.median(tr):.1f} s); wall {wall:.0f} s")
    bad = [r for r in res if r["outcome"] == "WRONG"]
    for r in bad:
        say(f"\n!!! WRONG {r['name']}: {r}")
        say(reproduction(r))
    refused = [r for r in res if r["outcome"] == "refused"]
    for r in refused[:10]:
        say(f"\nrefused {r['name']}: {r['message'][:200]}\n{reproduction(r)}")
    ok_rate = right / len(rand) >= RELIABLE and named["outcome"] == "right"
    say(f"\n>= {RELIABLE:.0%} right and the named case right: {'yes' if ok_rate else 'NO'}; wrong positions: {len(bad)}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
