"""The field model: how often ``field="auto"`` turns affine on rigid lattices, and what the
default ``measure`` makes of sheared and tilted targets.

Renders: lattices of Gaussian dots (sigma 0.2 period) evaluated analytically at the pixel
centres mapped to the pattern by a known affine map ``p(x) = c + J x``, ``J = s R(theta)^T
[[1 + a, g], [g, 1 - a]]`` (anisotropy ``a``, symmetric shear ``g``): the local pose at the
image centre is exactly ``c`` and ``theta`` (``docs/conventions.md``).

1. False alarms: noisy rigid renders (random pose, period 5-15 px, 192 x 192 px): how
   many times the default ``measure`` fits the affine model (stated rate: at most 1e-3),
   with the Clopper-Pearson 95 % upper bound; and the share of the rigid fits' score
   statistics above chi-square(2)'s 10 % point (0.1 if the statistic is calibrated).
2. Sheared and tilted coded targets (856 x 1024 px, 12-bit, the issue's table): symmetric
   shear 0.5 % (axes 10 mrad from perpendicular), anisotropic scale 0.3 %, both, and none,
   at 6, 9, 14 and 20 px per period; centre error (px) and rotation error (rad) of the
   default ``measure`` and, for comparison, of ``field="rigid"``.

Usage::

    python examples/benchmark_field.py            # 2000 false-alarm trials, 3 per table cell
    python examples/benchmark_field.py --quick    # smoke run
"""

from __future__ import annotations

import argparse
import logging
import math

import numpy as np
from scipy import stats

import phasepose
from phasepose._geometry import rotation_matrix


def jacobian(s, theta, a=0.0, g=0.0):
    """The local map (um/px) of pixel size ``s``, rotation ``theta`` and stretch ``(a, g)``."""
    return s * rotation_matrix(theta).T @ np.array([[1 + a, g], [g, 1 - a]])


def affine_render(pattern, J, c, shape, *, amp=1000.0, bg=200.0, noise=0.0, rng=None):
    """Gaussian dots (sigma 0.2 period) of ``pattern`` at ``p(x) = c + J x``, sampled at the
    pixel centres (``x`` from the image centre, px), with white Gaussian noise."""
    H, W = shape
    X, Y = np.meshgrid(np.arange(W) - (W - 1) / 2.0, np.arange(H) - (H - 1) / 2.0)
    u = c[0] + J[0, 0] * X + J[0, 1] * Y
    v = c[1] + J[1, 0] * X + J[1, 1] * Y
    P = pattern.period_um
    j0, i0 = np.rint(u / P).astype(np.int64), np.rint(v / P).astype(np.int64)
    # which dots exist, over the index range in view (one call on the small table)
    ilo, jlo = i0.min() - 1, j0.min() - 1
    ii, jj = np.meshgrid(np.arange(ilo, i0.max() + 2), np.arange(jlo, j0.max() + 2), indexing="ij")
    present = pattern.dot_present(ii, jj)
    img = np.full(shape, bg)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            i, j = i0 + di, j0 + dj
            d2 = (u - j * P) ** 2 + (v - i * P) ** 2
            img += amp * present[i - ilo, j - jlo] * np.exp(-d2 / (2 * (0.2 * P) ** 2))
    if noise:
        img = img + np.random.default_rng(rng).normal(0.0, noise, shape)
    return img


def false_alarms(trials: int, seed: int) -> None:
    per = phasepose.PeriodicPattern(period_um=9.0)
    rng = np.random.default_rng(seed)
    affine, above, n_score = 0, 0, 0
    for k in range(trials):
        period = rng.uniform(5.0, 15.0)
        J = jacobian(9.0 / period, rng.uniform(-0.78, 0.78))
        img = affine_render(per, J, rng.uniform(-5, 5, 2), (192, 192), noise=rng.uniform(10.0, 100.0), rng=k)
        m = phasepose.measure(img, per)
        affine += m.field.model == "affine"
        if math.isfinite(m.field.score):
            n_score += 1
            above += m.field.score > stats.chi2.ppf(0.9, 2)
    upper = stats.beta.ppf(0.95, affine + 1, trials - affine)
    print(f"rigid renders: affine chosen {affine} / {trials} (rate {affine / trials:.2g}; 95 % upper bound "
          f"{upper:.2g}; stated <= 1e-3)")
    print(f"  score above chi-square(2)'s 10 % point: {above} / {n_score} ({above / max(n_score, 1):.3f})")


def table(trials: int, periods, seed: int) -> None:
    cod = phasepose.MegarenaPattern(period_um=9.0, code_depth=12)
    cases = [("shear 0.5 %", 0.0, 0.005), ("anisotropy 0.3 %", 0.003, 0.0), ("both", 0.003, 0.005),
             ("clean", 0.0, 0.0)]
    print("| field | px/period | default: centre err median / max px | rotation err max rad | model "
          "| field='rigid': centre err max px |")
    print("|---|---|---|---|---|---|")
    for name, a, g in cases:
        for ppp in periods:
            rng = np.random.default_rng(seed + int(10 * ppp))
            errs, rot, models, rigid, fails = [], [], set(), [], 0
            for k in range(trials):
                th, c, s = rng.uniform(-3.1, 3.1), rng.uniform(5000, 30000, 2), 9.0 / ppp
                img = affine_render(cod, jacobian(s, th, a, g), c, (856, 1024), amp=2500.0, bg=800.0, noise=12.0,
                                    rng=seed + k)
                img = np.clip(np.rint(img), 0, 4095).astype(np.uint16)
                for field, out in (("auto", errs), ("rigid", rigid)):
                    try:
                        m = phasepose.measure(img, cod, field=field)
                    except phasepose.MeasurementError:
                        fails += field == "auto"
                        out.append(math.inf)
                        continue
                    out.append(float(np.max(np.abs(np.array(m.center_um) - c))) / s)
                    if field == "auto":
                        rot.append(abs((m.theta_rad - th + math.pi) % (2 * math.pi) - math.pi))
                        models.add(m.field.model)
            note = f" ({fails} refused)" if fails else ""
            print(f"| {name} | {ppp:g} | {np.median(errs):.1e} / {max(errs):.1e}{note} | "
                  f"{max(rot, default=math.nan):.1e} | {', '.join(sorted(models))} | {max(rigid):.2g} |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="smoke run")
    p.add_argument("--false-alarm-trials", type=int, default=2000)
    p.add_argument("--trials", type=int, default=3, help="renders per table cell")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    # field="rigid" on the strained targets warns that the lattice is not rigid: known here
    logging.getLogger("phasepose").setLevel(logging.ERROR)
    if args.quick:
        args.false_alarm_trials, args.trials = 20, 1
    print("== 1. False alarms of field='auto' on rigid lattices")
    false_alarms(args.false_alarm_trials, args.seed)
    print("== 2. Sheared and tilted coded targets, 856 x 1024 px, 12-bit")
    table(args.trials, [9.0] if args.quick else [6.0, 9.0, 14.0, 20.0], args.seed)


if __name__ == "__main__":
    main()
