"""Bright and dark dots on a Megarena target: how the contrast is told, and what it costs.

Two parts, each on random views (random point of the target and angle), every view rendered
twice with the same noise seed: bright dots (``synth.Camera(pattern_contrast=0.8)``) and
dark dots (``-0.8``); the pattern is ``MegarenaPattern(polarity="auto")``, the default.

1. **Margin** (``--views``): the super-cell misfit of the two readings of the central crop,
   on the dots and on the interstices (docs/megarena.md, "Dark dots"), over blurs of 0.3 to
   3 px at 4.5 to 12 px per period, and the contrast ``polarity="auto"`` chooses (or its
   refusal). Printed: the decisions (right, refused, wrong) and, over the views accepted,
   the largest misfit of the right reading, the smallest of the wrong one and the
   smallest gap between them. Then the whole decision of ``measure``, where the views that
   the super-cell cannot decide are decoded both ways (docs/megarena.md, "Dark dots"):
   right (position within 0.5 um and the right contrast), refused, wrong.
2. **Minimum view** (``--trials``): per trial and contrast, central crops of 12, 15, ...
   periods (one code bit is 3 periods) of a 60-period render at 6.5 px per period are
   measured; the trial's minimum view is the smallest crop from which every larger one
   decodes to the right position. Printed per depth: its median, 90th percentile and
   maximum for each contrast, the largest difference dark minus bright over the trials,
   and the wrong positions (a position more than 0.1 um off, or the wrong contrast).

The default camera's Gaussian point-spread function (0.3 px) is slow to render; part 2 uses
the pixel aperture alone (``psf="none"``), part 1 a Gaussian of the stated width.

Run::

    python examples/benchmark_polarity.py                 # 150 views, 30 trials per depth
    python examples/benchmark_polarity.py --views 40 --trials 5 --depths 8
"""

import argparse
import collections
import math

import numpy as np

import phasepose
import synth
from phasepose._megarena import choose_polarity
from phasepose._megarena.cells import read_cells
from phasepose._megarena.decoding import super_cell_fit
from phasepose._megarena.polarity import node_fit
from phasepose._pipeline import check_fit, fit_crop, locate_carriers, prepare_image

P = 9.0  # um


def pose_at(cu, cv, th):
    """The pose that puts target point (cu, cv) um at the image centre (t = -R c)."""
    c, s = math.cos(th), math.sin(th)
    return (-(c * cu - s * cv), -(s * cu + c * cv), th)


def margin(n_views, rng):
    right, wrong, gaps = [], [], []
    decisions, measured = collections.Counter(), collections.Counter()
    for k in range(n_views):
        pat = phasepose.MegarenaPattern(P, int(rng.choice([8, 10, 12])))
        period_px = rng.uniform(4.5, 12.0)
        blur_px = rng.uniform(0.3, 3.0)
        side = int(rng.uniform(20, 40) * period_px)
        c = rng.uniform(0.05, 0.95, 2) * pat.size_um
        th = rng.uniform(-math.pi, math.pi)
        for contrast, want in ((0.8, "bright"), (-0.8, "dark")):
            cam = synth.Camera(shape=(side, side), pixel_size_um=P / period_px, psf_sigma_um=blur_px * P / period_px,
                               pattern_contrast=contrast)
            img = synth.render(pat, pose_at(*c, th), cam, rng=k)
            try:
                m = phasepose.measure(img, pat)
            except phasepose.MeasurementError:
                measured["refused"] += 1
            else:
                good = bool(np.hypot(*(np.array(m.center_um) - c)) <= 0.5) and m.polarity == want
                measured["right" if good else "WRONG"] += 1
            try:
                prep = prepare_image(img, None, None)
                car = locate_carriers(prep, period_range_px=(3, 60), false_alarm=1e-6, superlattice=3,
                                      dot_fraction=0.5)
                crop = fit_crop(prep, car.kappa, car.theta, harmonics=True, weighting="auto")
                check_fit(crop.fit, 5.0)
            except phasepose.MeasurementError:
                decisions["no lattice fit"] += 1
                continue
            mis = {}
            for p in ("bright", "dark"):
                cells = read_cells(prep, node_fit(crop.fit, p), *crop.window, 0.5, dark=p == "dark")
                mis[p] = super_cell_fit(cells)[0]
            other = "dark" if want == "bright" else "bright"
            try:
                got, _ = choose_polarity(prep, crop.fit, crop.window, 0.5, "auto")
            except phasepose.DecodingError:
                decisions["refused"] += 1
                continue
            decisions["right" if got == want else "WRONG"] += 1
            right.append(mis[want])
            wrong.append(mis[other])
            gaps.append(mis[other] - mis[want])
    print(f"1. margin: {n_views} views x 2 contrasts, blur 0.3-3 px, 4.5-12 px/period")
    print(f"   decisions of the super-cell alone: {dict(decisions)}")
    if right:
        print(f"   accepted: right reading's misfit at most {max(right):.3f}; wrong reading's at least "
              f"{min(wrong):.3f}; gap at least {min(gaps):.3f} (median {np.median(gaps):.3f})")
    print(f"   measure (ambiguous views decoded both ways): {dict(measured)}")


def min_view(depths, trials, rng):
    period_px = 6.5
    sizes = list(range(12, 61, 3))
    side = round(60 * period_px) // 2 * 2
    print(f"2. minimum view: {trials} trials per depth, 6.5 px/period, crops of {sizes[0]}..{sizes[-1]} periods")
    for depth in depths:
        pat = phasepose.MegarenaPattern(P, depth)
        mins = {"bright": [], "dark": []}
        wrong = collections.Counter()
        for _ in range(trials):
            c = rng.uniform(0.02, 0.98, 2) * pat.size_um
            th = rng.uniform(-math.pi, math.pi)
            seed = int(rng.integers(1 << 30))
            for contrast, want in ((0.8, "bright"), (-0.8, "dark")):
                cam = synth.Camera(shape=(side, side), pixel_size_um=P / period_px, pattern_contrast=contrast,
                                   psf="none")
                img = synth.render(pat, pose_at(*c, th), cam, rng=seed)
                ok = []
                for n in sizes:
                    h = round(n * period_px) // 2 * 2
                    o = (side - h) // 2  # (side - h) even: the crop keeps the image centre
                    try:
                        m = phasepose.measure(img[o:o + h, o:o + h], pat)
                    except phasepose.MeasurementError:
                        ok.append(False)
                        continue
                    good = bool(np.hypot(*(np.array(m.center_um) - c)) <= 0.1) and m.polarity == want
                    wrong[want] += not good
                    ok.append(good)
                k = len(sizes)
                while k > 0 and ok[k - 1]:
                    k -= 1
                mins[want].append(sizes[k] if k < len(sizes) else math.inf)
        for want in ("bright", "dark"):
            v = np.array(mins[want])
            print(f"   depth {depth:2d} {want:6s}: minimum view median {np.median(v):.0f}, 90 % {np.quantile(v, 0.9):.0f}, "
                  f"max {v.max():.0f} periods; wrong positions {wrong[want]}", flush=True)
        both = np.isfinite(mins["dark"]) & np.isfinite(mins["bright"])
        d = np.array(mins["dark"])[both] - np.array(mins["bright"])[both]
        print(f"   depth {depth:2d} dark - bright, per trial: mean {d.mean():+.2f}, largest {np.abs(d).max():.0f} periods")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=150)
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--depths", default="8,10,12")
    ap.add_argument("--seed", type=int, default=2026)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    if args.views:
        margin(args.views, rng)
    if args.trials:
        min_view([int(d) for d in args.depths.split(",")], args.trials, rng)


if __name__ == "__main__":
    main()
