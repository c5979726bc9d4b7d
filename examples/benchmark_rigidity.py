"""Fields that a rigid fit cannot see, and the test that sends them through the lens.

A radial lens centred on a square frame, the same lens a little off centre, and a thin
prism alone strain the lattice without an affine part: the affine score test does not
fire, and a rigid fit reports the field's means (mean magnification, mean displacement)
instead of the local map at the image centre. ``field="auto"`` compares the rigid fit
with its central crop's own (phasepose/_rigidity.py, docs/method.md "When the rigid fit
does not hold") and measures such frames through a lens.

Prints, for synth renders (optics, pixel integration, sensor noise) of a periodic and a
coded target, 9 px per period, through each field: the model the default ``measure``
chose, the errors of its centre point (px), pixel size (relative) and rotation (urad)
against ``synth.local_pose``, the same for ``field="rigid"``, and the square root of the
crop disagreement; then the distribution of that statistic on rigid renders (its false
alarms above the threshold).

Usage::

    python examples/benchmark_rigidity.py            # about two minutes
    python examples/benchmark_rigidity.py --seeds 1 --ideal 8
"""

from __future__ import annotations

import argparse
import math

import numpy as np

import phasepose
import synth
from phasepose._lens import measure_stage
from phasepose._measure import measure_options
from phasepose._rigidity import RIGIDITY_MAX_CHI2, crop_disagreement

PERIOD_UM = 9.0
PERIODIC = phasepose.PeriodicPattern(period_um=PERIOD_UM)
CODED = phasepose.MegarenaPattern(period_um=PERIOD_UM, code_depth=12)

#: (label, frame shape, synth.Distortion keywords): corner shifts of 2 px for the lenses.
FIELDS = (
    ("lens centred, square frame", (1024, 1024), {"k1": 2.0 / 724.1}),
    ("lens (20, -15) px off centre, square frame", (1024, 1024), {"k1": 2.0 / 724.1, "center_px": (20.0, -15.0)}),
    ("lens centred, 0.5 px at the corners, square frame", (1024, 1024), {"k1": 0.5 / 724.1}),
    ("thin prism s1 = 2.5e-4 alone", (856, 1024), {"s1": 2.5e-4}),
    ("thin prism (2e-4, -3e-4) alone", (856, 1024), {"s1": 2e-4, "s2": -3e-4}),
)


def pose_for(pattern, rng):
    if isinstance(pattern, phasepose.MegarenaPattern):  # well inside the 36.9 mm target
        return (-rng.uniform(8000, 20000), -rng.uniform(8000, 20000), rng.uniform(-0.3, 0.3))
    return (rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-0.4, 0.4))


def errors(m, truth, pattern):
    """Centre point (px), pixel size (relative) and rotation (urad) errors; a periodic
    target's centre point is known modulo the period."""
    d = np.subtract(m.center_um, truth.center_um)
    if isinstance(pattern, phasepose.PeriodicPattern):
        d = (d + PERIOD_UM / 2) % PERIOD_UM - PERIOD_UM / 2
    return (float(np.hypot(*d)) / truth.pixel_size_um, m.pixel_size_um / truth.pixel_size_um - 1.0,
            (m.theta_rad - truth.theta_rad) * 1e6)


def disagreement(img, pattern):
    opts = measure_options({})
    opts["guard_bits"] = None
    st = measure_stage(img, pattern, None, opts, None, field="auto")
    return math.sqrt(max(crop_disagreement(st.crop, st.fit), 0.0)) if st.crop is not None else math.nan


def section_fields(seeds):
    print(f"\n== Fields without an affine part ({seeds} seeds each; synth renders, 9 px per period; "
          "errors against synth.local_pose, the worst over the seeds)")
    print("| field | target | default: model | centre px | pixel size | rotation urad "
          "| field='rigid': centre px | pixel size | sqrt(crop disagreement) |")
    print("|---|---|---|---|---|---|---|---|---|")
    rng = np.random.default_rng(7)
    for label, shape, dist in FIELDS:
        cam = synth.Camera(shape=shape, pixel_size_um=1.0, distortion=synth.Distortion(**dist))
        for name, pattern in (("periodic", PERIODIC), ("coded", CODED)):
            models, worst, worst_rigid, stat = set(), np.zeros(3), np.zeros(2), []
            for s in range(seeds):
                pose = pose_for(pattern, rng)
                img = synth.render(pattern, pose, cam, rng=s)
                truth = synth.local_pose(pose, cam)
                m = phasepose.measure(img, pattern)
                models.add(m.field.model)
                worst = np.maximum(worst, np.abs(errors(m, truth, pattern)))
                worst_rigid = np.maximum(worst_rigid, np.abs(errors(phasepose.measure(img, pattern, field="rigid"),
                                                                    truth, pattern))[:2])
                stat.append(disagreement(img, pattern))
            print(f"| {label} | {name} | {', '.join(sorted(models))} | {worst[0]:.5f} | {worst[1]:.1e} | "
                  f"{worst[2]:.2f} | {worst_rigid[0]:.4f} | {worst_rigid[1]:.1e} | {min(stat):.0f}-{max(stat):.0f} |")


def section_ideal(n):
    print(f"\n== The statistic on rigid renders ({n} per row; threshold sqrt({RIGIDITY_MAX_CHI2:.0f}) = "
          f"{math.sqrt(RIGIDITY_MAX_CHI2):.2f})")
    print("| target | frame | px per period | median | max | above the threshold, of those compared |")
    print("|---|---|---|---|---|---|")
    rng = np.random.default_rng(11)
    for name, pattern in (("periodic", PERIODIC), ("coded", CODED)):
        # (a coded view must span 3(n + 1) periods to decode: 8 px per period at 512 x 512)
        small = 14.0 if pattern is PERIODIC else 8.0
        for shape, ppp in (((512, 512), small), ((856, 1024), 9.0), ((1024, 1024), 6.5)):
            cam = synth.Camera(shape=shape, pixel_size_um=PERIOD_UM / ppp)
            z = np.array([disagreement(synth.render(pattern, pose_for(pattern, rng), cam, rng=s), pattern)
                          for s in range(n)])
            # (NaN: not compared, where the crop's fit is affine)
            print(f"| {name} | {shape[0]} x {shape[1]} | {ppp} | {np.nanmedian(z):.2f} | {np.nanmax(z):.2f} | "
                  f"{int(np.sum(z**2 > RIGIDITY_MAX_CHI2))} of {int(np.sum(np.isfinite(z)))} |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="renders per field and target (default 3)")
    ap.add_argument("--ideal", type=int, default=16, help="rigid renders per row of the second table (default 16)")
    a = ap.parse_args()
    section_fields(a.seeds)
    section_ideal(a.ideal)


if __name__ == "__main__":
    main()
