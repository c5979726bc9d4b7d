"""The fine pose's error on noise-free frames, view by view: coded target against plain lattice.

A sequence of neighbouring views (the stage moved by 0.05-0.3 period a step along both
axes, the target turned by 20 urad a step) of the 12-bit Megarena target, 9 um period, is
rendered by ``synth`` without noise (the float expected image: no noise, no rounding) at
6.43, 9, 14 and 20 px per period (views of about 70 periods: 448 to 1400 px a side, the
pixel size ``9 / period`` um) and measured by the default ``phasepose.measure``. The error
is that of the pattern point at the image centre (``center_um``, nm) and of ``theta_rad``
(urad) against the truth. The same views rendered with the camera's noise (synth's default
sensor: shot and read noise, 12-bit) give the reported sigma, the unit of the last columns;
the plain lattice of the same period, views and camera (no missing dots) separates the
missing dots' share of the error from the rest. The reference column measures the same
noise-free coded views with the harmonics under the mask left in the field (the fit's own
components only; ``--no-reference`` skips it). Rows: the turn of the first view, 0 (lattice
rows along the pixel rows, where the rows of missing dots enter and leave the field
together) and 0.3 rad.

Usage::

    python examples/benchmark_view_error.py            # 16 views per row (~5 min on 2 cores)
    python examples/benchmark_view_error.py --quick    # 6.43 and 9 px per period, 6 views
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import time

import numpy as np

import phasepose
import phasepose._coded
import synth

P_UM = 9.0
VIEW_PERIODS = 70  # periods across the view: the 12-bit code needs about 40


def pose_looking_at(cu, cv, theta):
    """The pose that puts pattern point ``(cu, cv)`` (um) at the image centre (``t = -R c``)."""
    c, s = math.cos(theta), math.sin(theta)
    return (-(c * cu - s * cv), -(s * cu + c * cv), theta)


def views(n, theta0, rng):
    """``n`` neighbouring views: pattern points (um) and turns (rad)."""
    c = np.array([2048.0, 1536.0]) * P_UM + rng.uniform(0, P_UM, 2)
    out = []
    for _ in range(n):
        out.append((c.copy(), theta0))
        c = c + rng.uniform(0.05, 0.3, 2) * P_UM * rng.choice([-1, 1], 2)
        theta0 += 20e-6
    return out


def errors(m, c, theta, periodic):
    """Centre error (nm, 2) and angle error (urad); a periodic lattice's modulo the lattice."""
    d = np.asarray(m.center_um) - c
    dth = m.theta_rad - theta
    if periodic:
        d -= P_UM * np.round(d / P_UM)
        dth = (dth + math.pi / 4) % (math.pi / 2) - math.pi / 4
    return np.r_[d * 1e3, dth * 1e6]


@contextlib.contextmanager
def harmonics_left_in_field():
    """The coded fine fit with no fixed harmonics taken out of the masked field (the reference)."""
    remove = phasepose._coded.remove_fixed_harmonics

    def mask_only(image, weights, prep, crop, model, taper=None):
        none = dataclasses.replace(model, fixed_orders=np.zeros((0, 2), int), fixed_amps=np.zeros(0))
        return remove(image, weights, prep, crop, none, taper)

    phasepose._coded.remove_fixed_harmonics = mask_only
    try:
        yield
    finally:
        phasepose._coded.remove_fixed_harmonics = remove


def run_row(period_px, theta0, n_views, seed, reference=True):
    shape = (round(VIEW_PERIODS * period_px),) * 2
    cam = synth.Camera(shape=shape, pixel_size_um=P_UM / period_px)
    coded, plain = phasepose.MegarenaPattern(P_UM, 12), phasepose.PeriodicPattern(P_UM)
    rng = np.random.default_rng(seed)
    out = {"coded": [], "plain": [], "noisy": [], "sigma": [], "reference": []}
    for c, th in views(n_views, theta0, rng):
        pose = pose_looking_at(*c, th)
        for key, pat in (("coded", coded), ("plain", plain)):
            img = synth.render_with_expected(pat, pose, cam, noise=False)[1]
            out[key].append(errors(phasepose.measure(img, pat), c, th, key == "plain"))
            if key == "coded" and reference:
                with harmonics_left_in_field():
                    out["reference"].append(errors(phasepose.measure(img, pat), c, th, False))
        m = phasepose.measure(synth.render(coded, pose, cam, rng=rng), coded)
        out["noisy"].append(errors(m, c, th, False))
        out["sigma"].append([m.sigma_center_u_um * 1e3, m.sigma_center_v_um * 1e3, m.sigma_theta_rad * 1e6])
    return {k: np.array(v) for k, v in out.items()}


def reference_cell(ref, sig) -> str:
    """The reference's largest centre error (nm) and it over the centre's sigma, or '-'."""
    if len(ref) == 0:
        return "-"
    worst = float(np.max(np.abs(ref[:, :2])))
    return f"{worst:.4f} ({float(np.max(np.abs(ref[:, :2]) / sig[:2])):.2f})"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="6.43 and 9 px per period, 6 views")
    p.add_argument("--periods", type=float, nargs="+", default=[6.43, 9.0, 14.0, 20.0], help="px per period")
    p.add_argument("--thetas", type=float, nargs="+", default=[0.0, 0.3], help="turn of the first view, rad")
    p.add_argument("--views", type=int, default=16)
    p.add_argument("--seed", type=int, default=2026)
    p.add_argument("--no-reference", dest="reference", action="store_false",
                   help="skip the reference (harmonics under the mask left in the field)")
    a = p.parse_args(argv)
    if a.quick:
        a.periods, a.views = [6.43, 9.0], 6
    print(f"phasepose {phasepose.__version__}; {a.views} views per row, seed {a.seed}")
    print("noise-free error of the coded target (sd / max |.|) and of the plain lattice (max |.|); "
          "sigma: mean reported by the noisy frames")
    head = ("| px/period | turn, rad | coded centre, nm (sd / max) | coded theta, urad (sd / max) | "
            "plain centre / theta, max | sigma centre, nm / theta, urad | coded max / sigma, centre / theta "
            "| noisy error / sigma, rms | reference: coded centre max, nm (/ sigma) |")
    print(head)
    print("|" + "---|" * 9)
    worst = 0.0
    for period in a.periods:
        for theta0 in a.thetas:
            t0 = time.perf_counter()
            r = run_row(period, theta0, a.views, a.seed, a.reference)
            e, pl, sig = r["coded"], r["plain"], r["sigma"].mean(axis=0)
            ec = e[:, :2].ravel()
            ratio_c = np.max(np.abs(e[:, :2]) / sig[:2])
            ratio_t = np.max(np.abs(e[:, 2])) / sig[2]
            worst = max(worst, ratio_c, ratio_t)
            z = r["noisy"] / r["sigma"]
            print(f"| {period:g} | {theta0:g} | {ec.std():.4f} / {np.max(np.abs(ec)):.4f} | "
                  f"{e[:, 2].std():.4f} / {np.max(np.abs(e[:, 2])):.4f} | "
                  f"{np.max(np.abs(pl[:, :2])):.4f} / {np.max(np.abs(pl[:, 2])):.4f} | "
                  f"{np.mean(sig[:2]):.3f} / {sig[2]:.3f} | {ratio_c:.3f} / {ratio_t:.3f} | "
                  f"{math.sqrt(np.mean(z[:, :2] ** 2)):.2f} / {math.sqrt(np.mean(z[:, 2] ** 2)):.2f} | "
                  f"{reference_cell(r['reference'], sig)} |"
                  f"  ({time.perf_counter() - t0:.0f} s)", flush=True)
    print(f"largest noise-free error of the coded target: {worst:.3f} of its sigma")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
