"""The coded target (Megarena): robustness, precision, speed and the real image, in one run.

1. Robustness: random renders anywhere on 8-, 10- and 12-bit targets (rotation over the
   full turn, 5-25 px per period, three light levels, dark dust specks covering 0-5 % of the
   field, part of them optionally passed as ``mask=``, views of 2n to 6n periods). Every
   trial must either decode to the right lattice index (decoded row/col index equal to
   ``round(c / P)`` of the truth and centre error below ``P/2``) or raise ``DecodingError``
   (``PatternNotFoundError`` counted apart). Any wrong absolute position is printed with
   its parameters and a reproduction snippet, and the script exits with status 1.
   Failure rate per condition (depth x field-of-view bin x dust bin x light level) and the
   smallest field of view that decodes reliably (>= 99 %) per depth.
2. Fine precision: noisy trials at a fixed pose on the coded target and on the plain
   lattice (same camera, same pose): empirical variance of the pattern point at the image
   centre and of theta against the Cramer-Rao bound of :func:`phasepose.crlb`
   (amplitudes from a periodic fit of the noise-free expected electrons of the plain
   lattice; for the coded target the pixels of the missing-dot cells are masked).
3. Speed: ``measure`` of a coded target against the periodic ``measure`` of the same
   2048 x 2048 render (medians, same run); cProfile of the coded call if the ratio is > 2.
4. Real image (the sample image of the README, found through ``$PHASEPOSE_SAMPLE_DATA``;
   skipped where absent): both estimators against the reference library's result
   (docs/conventions.md).
5. Calibration of ``p_wrong`` (``--calibration`` runs it alone): every trial's most likely
   position is taken whatever its ``p_wrong`` and compared with the truth, and the wrong
   ones are counted against the sum of the predicted ``p_wrong``, by bins and by deciles
   of the prediction (a reliability table), with the number of wrong positions that the
   default ``max_p_wrong`` accepts (must be 0). Two kinds of trials, reported apart: many
   *simulated cell tables* (the cell reading's output drawn directly: noise, blur into the
   neighbouring cells, a light gradient, dust blobs, unread cells; ``--cal-trials``) and
   fewer *full renders* through the whole pipeline (blur, low light, dust;
   ``--cal-renders``), which check that the simulation behaves as real renders do.
6. Stress table (``--stress`` runs it alone): one condition at a time on readable views
   (3(n + 2) to 3(n + 2) + 3 periods a side; a lone dot at least ``READABLE_SNR`` sigmas of
   the pixel noise above its background where the field is dimmest) of 8-, 10- and
   12-bit targets at 6-25 px per period: a light gradient of 50 % across the field,
   vignetting, a Gaussian blur of sigma 2 px, the 8-bit frame through a JPEG file of
   quality 50, an opaque disc or band over 10 % of the field, dark dots on a bright
   background, dark specks over 3 % of the field (occluder and specks not passed as
   ``mask=``). Light changes (gradient, occluder, specks) multiply the light before the
   sensor's noise. Right / refused / wrong counts per condition, depth and px per period.
7. Minimum view (``--min-view`` runs it alone): renders of every depth at 6-25 px per
   period and views of 3(n + 2) - 3k periods (one coding line less per step), and views
   whose extent along the lattice axes holds fewer coding lines than a code word has bits
   (those must refuse or, where the few bits are unique in the code, decode right): the
   share decoded per view and the smallest view from which every larger one decodes in
   >= 99 %. ``--save FILE`` writes each trial to ``FILE.minview`` as it ends, and
   ``--mv-tables FILE.minview`` prints the tables of such a file (of a run cut short, too).

Image sizes: a view of ``F`` periods at ``p`` px per period is ``F p`` px wide; the side
is capped at ``--max-side`` (1024 px) by drawing ``p`` in ``[5, min(25, max_side / F)]``.
BLAS runs single-threaded and trials run in ``--workers`` processes (2 cores). Each trial is
drawn from ``(seed, index)`` alone, so the figures do not depend on the number of workers.

Usage::

    python examples/benchmark_decoding.py            # every figure (hours on 2 shared cores)
    python examples/benchmark_decoding.py --quick    # smoke run, under a minute
    python examples/benchmark_decoding.py --calibration [--quick]   # section 5 only
    python examples/benchmark_decoding.py --stress [--quick]        # section 6 only
    python examples/benchmark_decoding.py --min-view [--quick]      # section 7 only (10^4 renders)
"""

from __future__ import annotations

import os

# One BLAS thread per process: the renderer's small SVDs thrash with several threads on a
# shared 2-core machine (measured 2x slower); parallelism comes from worker processes.
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import cProfile  # noqa: E402
import io  # noqa: E402
import math  # noqa: E402
import pstats  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402
from multiprocessing import get_context  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import phasepose  # noqa: E402
import synth  # noqa: E402
from phasepose import DecodingError, MegarenaPattern, PatternNotFoundError, PeriodicPattern  # noqa: E402
from phasepose._megarena import DEFAULT_MAX_P_WRONG  # noqa: E402
from phasepose._periodic import fit_periodic  # noqa: E402
from phasepose import crlb  # noqa: E402

P_UM = 9.0  # period of the real targets, um
DEPTHS = (8, 10, 12)
#: light levels: photons of a fully bright pixel (default camera: 15000 ~ 70 % full well)
LIGHT = {"high": 15000.0, "mid": 2000.0, "low": 400.0}
FOV_EDGES = (2.0, 3.0, 4.0, 5.0, 6.0)  # field-of-view bins, in units of n periods
DUST_EDGES = (0.0, 0.001, 0.025, 0.05)  # dust cover bins: none, <= 2.5 %, <= 5 %
RELIABLE = 0.99


def say(*a):
    print(*a, flush=True)


def pose_looking_at(cu_um, cv_um, theta_rad):
    """Pose that puts pattern point (cu, cv) at the image centre: ``t = -R c``."""
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    return (-(c * cu_um - s * cv_um), -(s * cu_um + c * cv_um), float(theta_rad))


def progress(it, total, desc):
    try:
        from tqdm import tqdm

        return tqdm(it, total=total, desc=desc, mininterval=5.0, file=sys.stdout)
    except ImportError:  # pragma: no cover - tqdm is in the venv
        return it


# ----------------------------------------------------------------------------- 1. robustness

def draw_trial(seed, k, args):
    """Parameters of trial ``k`` (a pure function of the seed and the index)."""
    rng = np.random.default_rng([seed, 1, k])
    depth = int(DEPTHS[k % len(DEPTHS)])
    n = depth
    fov = float(rng.uniform(*args.fov_range)) * n  # image side, periods
    p_hi = min(args.period_max, args.max_side / fov)
    ppx = float(rng.uniform(args.period_min, max(args.period_min, p_hi)))
    side = max(16, int(round(fov * ppx)))
    pat = MegarenaPattern(P_UM, depth)
    half_diag_um = side * (P_UM / ppx) / math.sqrt(2) + 3 * P_UM
    cu, cv = rng.uniform(half_diag_um, pat.size_um - half_diag_um, 2)
    theta = float(rng.uniform(-math.pi, math.pi))
    light = list(LIGHT)[int(rng.integers(len(LIGHT)))]
    dust_target = 0.0 if rng.random() < 0.25 else float(rng.uniform(0.0, DUST_EDGES[-1]))
    use_mask = bool(rng.random() < 0.5) and dust_target > 0
    return dict(k=k, depth=depth, fov_periods=fov, period_px=ppx, side=side, cu=float(cu), cv=float(cv),
                theta=theta, light=light, dust_target=dust_target, use_mask=use_mask,
                render_seed=int(rng.integers(2**31)), dust_seed=int(rng.integers(2**31)))


def speck_map(shape, cover, period_px, rng, mask_share=0.5):
    """Transmission of dark specks (random discs, transmission 0-0.5) drawn until ``cover``
    of the field is covered. Returns (transmission, covered fraction, mask of a random
    ``mask_share`` of the discs)."""
    H, W = shape
    trans = np.ones(shape)
    mask = np.zeros(shape, bool)
    if cover <= 0:
        return trans, 0.0, mask
    yy, xx = np.mgrid[:H, :W]
    covered = np.zeros(shape, bool)
    while covered.mean() < cover:
        y0, x0 = rng.uniform(0, H), rng.uniform(0, W)
        r = rng.uniform(0.2, 1.5) * period_px  # specks from a fifth of a dot to three periods wide
        disc = (yy - y0) ** 2 + (xx - x0) ** 2 < r * r
        trans[disc] = np.minimum(trans[disc], rng.uniform(0.0, 0.5))
        covered |= disc
        if rng.random() < mask_share:
            mask |= disc
    return trans, float(covered.mean()), mask


def add_dust(img, cover, period_px, rng, mask_share=0.5):
    """Dark specks (:func:`speck_map`) multiplied into the image until ``cover`` of the field
    is covered. Returns (image, covered fraction, mask of a random ``mask_share`` of the
    discs)."""
    if cover <= 0:
        return img, 0.0, np.zeros(img.shape, bool)
    trans, covered, mask = speck_map(img.shape, cover, period_px, rng, mask_share)
    return np.rint(img.astype(float) * trans).astype(img.dtype), covered, mask


def measure_outcome(img, pat, spec, mask=None):
    """Measure one trial's image and classify it against the truth in ``spec`` (``cu``,
    ``cv``, ``theta``): ``ok`` (the right lattice index, centre error below ``P/2``),
    ``WRONG``, ``decoding_error``, ``not_found`` or ``other_error`` (a bug of its own)."""
    out = {}
    try:
        m = phasepose.measure(img, pat, mask=mask)
    except DecodingError as e:
        out.update(outcome="decoding_error", message=str(e)[:160])
    except PatternNotFoundError as e:
        out.update(outcome="not_found", message=str(e)[:160])
    except Exception as e:  # anything else is a bug of its own: report it
        out.update(outcome="other_error", message=f"{type(e).__name__}: {e}"[:300])
    else:
        dc = np.array(m.center_um) - (spec["cu"], spec["cv"])
        err = float(np.hypot(*dc))
        dth = (m.theta_rad - spec["theta"] + math.pi) % (2 * math.pi) - math.pi
        want = (round(spec["cv"] / P_UM), round(spec["cu"] / P_UM))
        got = (m.decoding.row_index, m.decoding.col_index)
        # a truth within 1 % of a period of a half-integer index may round either way
        tie = any(abs(abs(v / P_UM - round(v / P_UM)) - 0.5) < 0.01 for v in (spec["cu"], spec["cv"]))
        index_ok = got == want or (tie and err < 0.01 * P_UM)
        ok = index_ok and err < P_UM / 2 and abs(dth) < 0.1 and -math.pi < m.theta_rad <= math.pi
        out.update(outcome="ok" if ok else "WRONG", err_um=err, dtheta_rad=float(dth), got=got, want=want,
                   bit_errors=m.decoding.bit_errors, margin=m.decoding.margin,
                   p_wrong=m.decoding.p_wrong)
    return out


def run_trial(spec):
    """Render, dust, measure and classify one trial."""
    t0 = time.perf_counter()
    pat = MegarenaPattern(P_UM, spec["depth"])
    blur = spec.get("blur_px")
    optics = {} if blur is None else {"psf": "none"} if blur == 0 else {"psf_sigma_um": blur * P_UM / spec["period_px"]}
    cam = synth.Camera(shape=(spec["side"], spec["side"]), pixel_size_um=P_UM / spec["period_px"],
                       illumination_photons=LIGHT[spec["light"]], **optics)
    img = synth.render(pat, pose_looking_at(spec["cu"], spec["cv"], spec["theta"]), cam, rng=spec["render_seed"])
    img, cover, mask = add_dust(img, spec["dust_target"], spec["period_px"], np.random.default_rng(spec["dust_seed"]))
    t1 = time.perf_counter()
    out = dict(spec, cover=cover, masked=float(mask.mean()) if spec["use_mask"] else 0.0)
    out.update(measure_outcome(img, pat, spec, mask=mask if spec["use_mask"] else None))
    out.update(t_render=t1 - t0, t_measure=time.perf_counter() - t1)
    return out


def fov_bin(r):
    x = r["fov_periods"] / r["depth"]
    for a, b in zip(FOV_EDGES[:-1], FOV_EDGES[1:]):
        if x < b:
            return f"{a:.0f}-{b:.0f}n"
    return f"{FOV_EDGES[-2]:.0f}-{FOV_EDGES[-1]:.0f}n"


def dust_bin(r):
    c = r["cover"]
    if c <= DUST_EDGES[1]:
        return "0%"
    return "0-2.5%" if c <= DUST_EDGES[2] else "2.5-5%"


def reproduction(r):
    return (
        "import math, numpy as np, phasepose, synth\n"
        f"pat = phasepose.MegarenaPattern({P_UM}, {r['depth']})\n"
        f"cam = synth.Camera(shape=({r['side']}, {r['side']}), pixel_size_um={P_UM}/{r['period_px']!r}, "
        f"illumination_photons={LIGHT[r['light']]!r})\n"
        f"cu, cv, th = {r['cu']!r}, {r['cv']!r}, {r['theta']!r}\n"
        "pose = (-(math.cos(th)*cu - math.sin(th)*cv), -(math.sin(th)*cu + math.cos(th)*cv), th)\n"
        f"img = synth.render(pat, pose, cam, rng={r['render_seed']})\n"
        f"# then dust: examples/benchmark_decoding.add_dust(img, {r['dust_target']!r}, {r['period_px']!r}, "
        f"np.random.default_rng({r['dust_seed']})), mask passed: {r['use_mask']}\n"
        "m = phasepose.measure(img, pat)  # (with the dusted image / mask as above)\n"
    )


def wrong_trials(res, label):
    """The wrong trials and those with an unexpected exception, printed with a reproduction."""
    bad = [r for r in res if r["outcome"] in ("WRONG", "other_error")]
    for r in bad:
        say(f"\n!!! {r['outcome']} {label} {r['k']}: {r}")
        say(reproduction(r))
    return bad


def robustness(args, pool):
    say(f"\n== 1. Robustness: {args.trials} renders, depths {DEPTHS}, views {args.fov_range[0]:g}n-{args.fov_range[1]:g}n periods, "
        f"{args.period_min:g}-{args.period_max:g} px/period (side <= {args.max_side} px)")
    specs = [draw_trial(args.seed, k, args) for k in range(args.trials)]
    t0 = time.perf_counter()
    it = pool.imap_unordered(run_trial, specs, chunksize=2) if pool else map(run_trial, specs)
    res = list(progress(it, len(specs), "renders"))
    res.sort(key=lambda r: r["k"])
    wall = time.perf_counter() - t0
    say(f"wall time {wall:.0f} s; per trial: render {np.mean([r['t_render'] for r in res]):.2f} s, "
        f"measure {np.mean([r['t_measure'] for r in res]):.2f} s (mean); image sides "
        f"{min(r['side'] for r in res)}-{max(r['side'] for r in res)} px; dust cover "
        f"{min(r['cover'] for r in res) * 100:.1f}-{max(r['cover'] for r in res) * 100:.1f} %; "
        f"{sum(r['use_mask'] for r in res)} trials passed part of the dust as mask=")
    counts = defaultdict(int)
    for r in res:
        counts[r["outcome"]] += 1
    say("outcomes: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    oks = [r for r in res if r["outcome"] == "ok"]
    if oks:
        e = np.array([r["err_um"] for r in oks])
        dth = np.abs([r["dtheta_rad"] for r in oks])
        say(f"decoded trials: centre error median {np.median(e) * 1e3:.2f} nm, max {e.max() * 1e3:.1f} nm "
            f"(P/2 = {P_UM / 2 * 1e3:.0f} nm); |theta error| max {dth.max():.2e} rad")
        worst = max(oks, key=lambda r: r["err_um"])
        say(f"  largest centre error: trial {worst['k']} (depth {worst['depth']}, dust {worst['cover'] * 100:.1f} %, "
            f"{worst['light']} light, {worst['period_px']:.1f} px/period)")

    say("\nrefusals by reason (first words of the message) per depth:")
    reasons = defaultdict(int)
    for r in res:
        if r["outcome"] in ("decoding_error", "not_found"):
            msg = r["message"]
            key = ("p_wrong above max_p_wrong" if "max_p_wrong" in msg else "too many bit errors" if "do not follow" in msg
                   else "vouched for" if "vouched" in msg else "too few readable bits" if "readable bits along" in msg
                   else "super-cell not seen" if "super-cell" in msg else "orientation ambiguous" if "ambiguous" in msg
                   else msg[:60])
            reasons[(r["depth"], key)] += 1
    for (d, key), v in sorted(reasons.items()):
        say(f"  {d:>2}-bit: {v:>4}  {key}")
    say("\nfailure rate per condition (decoding_error + not_found) / trials  [not_found in brackets]")
    say(f"{'depth':>5} {'fov':>6} {'dust':>7} {'light':>5} {'trials':>6} {'fail %':>7} {'[nf]':>5}")
    groups = defaultdict(list)
    for r in res:
        groups[(r["depth"], fov_bin(r), dust_bin(r), r["light"])].append(r)
    order_l = {k: i for i, k in enumerate(LIGHT)}
    order_d = {"0%": 0, "0-2.5%": 1, "2.5-5%": 2}
    for key in sorted(groups, key=lambda g: (g[0], g[1], order_d[g[2]], order_l[g[3]])):
        rs = groups[key]
        nf = sum(r["outcome"] == "not_found" for r in rs)
        fail = sum(r["outcome"] in ("decoding_error", "not_found") for r in rs)
        say(f"{key[0]:>5} {key[1]:>6} {key[2]:>7} {key[3]:>5} {len(rs):>6} {100 * fail / len(rs):>7.1f} {nf:>5}")

    say("\nsuccess rate per depth and field of view (all dust and light levels; and clean: no dust, high light)")
    fine_edges = np.arange(2.0, 6.01, 0.5)
    for depth in DEPTHS:
        rd = [r for r in res if r["depth"] == depth]
        line, line_clean = [], []
        rel, rel_clean = None, None
        for a, b in zip(fine_edges[:-1], fine_edges[1:]):
            sel = [r for r in rd if a <= r["fov_periods"] / depth < b + (1e-9 if b == fine_edges[-1] else 0)]
            selc = [r for r in sel if r["cover"] <= DUST_EDGES[1] and r["light"] == "high"]
            s = sum(r["outcome"] == "ok" for r in sel) / len(sel) if sel else math.nan
            sc = sum(r["outcome"] == "ok" for r in selc) / len(selc) if selc else math.nan
            line.append(f"{a:.1f}n:{100 * s:.0f}%/{len(sel)}")
            line_clean.append(f"{a:.1f}n:{100 * sc:.0f}%/{len(selc)}")
        # smallest field of view from which every larger trial of this depth succeeds >= 99 %
        for f0 in sorted({r["fov_periods"] for r in rd}):
            above = [r for r in rd if r["fov_periods"] >= f0]
            if above and sum(r["outcome"] == "ok" for r in above) / len(above) >= RELIABLE and rel is None:
                rel = (f0, len(above))
            abovec = [r for r in above if r["cover"] <= DUST_EDGES[1] and r["light"] == "high"]
            if abovec and rel_clean is None and sum(r["outcome"] == "ok" for r in abovec) / len(abovec) >= RELIABLE:
                rel_clean = (f0, len(abovec))
        say(f"  {depth:>2}-bit all  : " + "  ".join(line))
        say(f"  {depth:>2}-bit clean: " + "  ".join(line_clean))

        def fmt(x):
            return "never" if x is None else f"{x[0]:.1f} periods = {x[0] / depth:.2f} n ({x[1]} trials at or above)"

        say(f"  {depth:>2}-bit: min field of view with >= {RELIABLE:.0%} success over all larger views: "
            f"all conditions {fmt(rel)}; clean {fmt(rel_clean)}")
        small = [r for r in rd if r["fov_periods"] < 2.5 * depth]
        if small:
            say(f"  {depth:>2}-bit: views below 2.5n periods: {sum(r['outcome'] == 'ok' for r in small)} of "
                f"{len(small)} decoded (the rest refused)")

    bad = wrong_trials(res, "trial")
    if not bad:
        say("\nZERO wrong absolute positions and no unexpected exceptions in "
            f"{len(res)} trials ({counts['ok']} decoded, {counts['decoding_error']} DecodingError, "
            f"{counts['not_found']} PatternNotFoundError)")
    return res, bad


# ----------------------------------------------------------------------------- 2. precision

def missing_dot_mask(pat, pose, cam):
    """True on pixels whose nearest lattice cell holds a missing dot (the truth)."""
    H, W = cam.shape
    x = cam.pixel_x_um()[None, :] - pose[0]
    y = cam.pixel_y_um()[:, None] - pose[1]
    c, s = math.cos(pose[2]), math.sin(pose[2])
    u = c * x + s * y  # p = R^T (X - t)
    v = -s * x + c * y
    return ~pat.dot_present(np.rint(v / pat.period_um).astype(np.int64), np.rint(u / pat.period_um).astype(np.int64))


def crlb_centre(cam, pose, mask):
    """CRLB of the pattern point at the centre (per fit axis, um) and theta (rad), electrons."""
    per = PeriodicPattern(P_UM)
    mean = synth.expected_electrons(per, pose, cam, fixed_pattern=False)
    fit, _, _ = fit_periodic(mean)
    amps = {tuple(int(v) for v in o): float(a) for o, a in zip(fit.orders, fit.amps)}
    # the fit's a0 is the level left after the image mean is taken out: add that mean back
    k_dn = cam.gain_dn_per_e
    read = math.sqrt(cam.read_noise_e**2 + 1.0 / (12.0 * k_dn**2))  # read noise + ADC quantisation, e-
    b = crlb(cam.shape, period_px=2 * math.pi / fit.kappa, theta_rad=fit.theta, amplitudes=amps,
             background=float(mean.mean()) + fit.a0, read_noise=read, gain=1.0, period_um=P_UM,
             phases_rad=tuple(fit.phi), mask=mask)
    # undo the map (phi, theta, kappa) -> (x, y, theta, pixel) of crlb to get the phases'
    k = P_UM / (2 * math.pi)
    cth, sth = math.cos(fit.theta), math.sin(fit.theta)
    R = np.array([[cth, -sth], [sth, cth]])
    dR = np.array([[-sth, -cth], [cth, -sth]])
    J = np.zeros((4, 4))
    J[:2, :2] = -R * k
    J[:2, 2] = -dR @ (np.asarray(fit.phi) * k)
    J[2, 2] = 1.0
    J[3, 3] = k
    Ji = np.linalg.inv(J)
    cov_p = Ji @ b.cov @ Ji.T
    var_c = k**2 * np.diag(cov_p)[:2]  # pattern point at the centre along the two lattice axes
    return var_c, float(b.cov[2, 2]), len(fit.amps)


def precision_config(cfg, trials, seed):
    depth, side, ppx, theta, photons = cfg
    pat = MegarenaPattern(P_UM, depth)
    per = PeriodicPattern(P_UM)
    cam = synth.Camera(shape=(side, side), pixel_size_um=P_UM / ppx, illumination_photons=photons,
                       prnu=0.0, dsnu_e=0.0)  # no fixed-pattern noise: the bound's noise model is exact
    c = (0.37 * pat.size_um + 0.123, 0.61 * pat.size_um + 0.456)
    pose = pose_looking_at(*c, theta)
    mask = missing_dot_mask(pat, pose, cam)
    out = {}
    for name, p, msk in (("coded", pat, mask), ("plain", per, None)):
        inten = synth.intensity(p, pose, cam)  # one optical image; frames differ by sensor noise only
        rng = np.random.default_rng([seed, 2, depth, side])
        cs, ths = [], []
        fails = 0
        for _ in range(trials):
            img, _ = synth.expose(inten, cam, rng)
            try:
                m = phasepose.measure(img, p)
            except phasepose.MeasurementError:
                fails += 1
                continue
            if name == "coded":
                cc = np.array(m.center_um) - c
                dth = m.theta_rad - theta
            else:  # pattern point at the centre modulo the lattice and its quarter turns
                q = round((theta - m.theta_rad) / (math.pi / 2))
                th_full = m.theta_rad + q * math.pi / 2
                Rf = np.array([[math.cos(th_full), -math.sin(th_full)], [math.sin(th_full), math.cos(th_full)]])
                cc = -Rf.T @ np.array([m.x_um, m.y_um]) - c
                cc -= P_UM * np.round(cc / P_UM)
                dth = th_full - theta
            cs.append(cc)
            ths.append((dth + math.pi) % (2 * math.pi) - math.pi)
        cs, ths = np.array(cs).reshape(-1, 2), np.array(ths)
        if len(ths) < 3:
            raise RuntimeError(f"{name} pattern, configuration {cfg}: only {len(ths)} of {trials} frames measured")
        var_c, var_th, n_harm = crlb_centre(cam, pose, msk)
        emp_c = np.var(cs, axis=0, ddof=1)
        out[name] = dict(n=len(ths), fails=fails, std_c_nm=np.sqrt(emp_c) * 1e3, std_th_urad=float(np.std(ths, ddof=1) * 1e6),
                         bias_nm=np.mean(cs, axis=0) * 1e3, ratio_c=float(emp_c.sum() / var_c.sum()),
                         ratio_th=float(np.var(ths, ddof=1) / var_th), crlb_c_nm=np.sqrt(var_c) * 1e3,
                         crlb_th_urad=math.sqrt(var_th) * 1e6, masked=float(mask.mean()) if msk is not None else 0.0,
                         n_harm=n_harm)
    return cfg, out


def precision(args, pool):
    # (depth, side px, px/period, theta rad, photons): views of 5.3n-6.8n periods, which decode
    cfgs = [(8, 256, 6.0, 0.3, 15000.0), (12, 448, 5.5, 0.3, 15000.0), (12, 512, 8.0, -2.2, 15000.0),
            (10, 384, 6.5, 1.9, 2000.0)]
    if args.quick:
        cfgs = cfgs[:1]
    say(f"\n== 2. Fine precision: {args.prec_trials} noisy frames per configuration and pattern "
        "(fixed pose, Poisson + read noise + 12-bit ADC, no fixed-pattern noise)")
    say("ratio = empirical variance / CRLB (position: sum of the two axes' variances of the pattern point at "
        "the image centre; CRLB of the coded target with the missing-dot cells masked)")
    jobs = [(c, args.prec_trials, args.seed) for c in cfgs]
    it = pool.starmap(precision_config, jobs) if pool else [precision_config(*j) for j in jobs]
    for cfg, out in it:
        depth, side, ppx, theta, photons = cfg
        say(f"\n{depth}-bit, {side}x{side} px, {ppx:g} px/period, theta {theta:g} rad, {photons:g} photons:")
        for name in ("coded", "plain"):
            o = out[name]
            say(f"  {name:5}: n={o['n']} (fail {o['fails']}), masked {o['masked'] * 100:.1f} % of pixels, "
                f"{o['n_harm']} harmonics in the bound; std centre (u, v) = ({o['std_c_nm'][0]:.3f}, "
                f"{o['std_c_nm'][1]:.3f}) nm [CRLB per fit axis ({o['crlb_c_nm'][0]:.3f}, {o['crlb_c_nm'][1]:.3f})], "
                f"mean error ({o['bias_nm'][0]:.3f}, {o['bias_nm'][1]:.3f}) nm; std theta {o['std_th_urad']:.3f} urad "
                f"[CRLB {o['crlb_th_urad']:.3f}]; variance/CRLB: position {o['ratio_c']:.3f}, theta {o['ratio_th']:.3f}")
        cr, pl = out["coded"], out["plain"]
        say(f"  coded vs plain std ratio: position {math.sqrt(cr['std_c_nm'] @ cr['std_c_nm'] / (pl['std_c_nm'] @ pl['std_c_nm'])):.3f}, "
            f"theta {cr['std_th_urad'] / pl['std_th_urad']:.3f}")


# ----------------------------------------------------------------------------- 3. speed

def minor_faults() -> float:
    """The process's minor page faults so far (NaN where the platform does not count them)."""
    try:
        import resource
    except ImportError:
        return math.nan
    return float(resource.getrusage(resource.RUSAGE_SELF).ru_minflt)


def speed(args):
    side = args.speed_side
    say(f"\n== 3. Speed: measure on the same {side}x{side} render, coded vs periodic, median of {args.reps} "
        "(after one warm-up each, interleaved; single-threaded BLAS)")
    pat = MegarenaPattern(P_UM, 12)
    cam = synth.Camera(shape=(side, side), pixel_size_um=P_UM / 8.0)  # 256 periods across at 2048 px
    t0 = time.perf_counter()
    img = synth.render(pat, pose_looking_at(0.42 * pat.size_um, 0.58 * pat.size_um, 0.9), cam, rng=args.seed)
    say(f"render {time.perf_counter() - t0:.1f} s, dtype {img.dtype}")
    per = PeriodicPattern(P_UM)
    phasepose.measure(img, pat)
    phasepose.measure(img, per)
    tc, tp = [], []
    for _ in range(args.reps):
        t = time.perf_counter()
        m = phasepose.measure(img, pat)
        tc.append(time.perf_counter() - t)
        t = time.perf_counter()
        phasepose.measure(img, per)
        tp.append(time.perf_counter() - t)
    mc, mp = float(np.median(tc)), float(np.median(tp))
    say(f"coded {mc * 1e3:.0f} ms (min {min(tc) * 1e3:.0f}), periodic {mp * 1e3:.0f} ms (min {min(tp) * 1e3:.0f}); "
        f"ratio {mc / mp:.2f} (target <= 2); decoded index ({m.decoding.row_index}, {m.decoding.col_index})")
    # back to back, as in a stack: what a frame leaves to the allocator shows in the next one's page faults
    tb, faults = [], minor_faults()
    for _ in range(args.reps):
        t = time.perf_counter()
        phasepose.measure(img, pat)
        tb.append(time.perf_counter() - t)
    faults = (minor_faults() - faults) / args.reps
    say(f"coded back to back: {float(np.median(tb)) * 1e3:.0f} ms, {faults:.0f} minor page faults a frame")
    if mc / mp > 2 or args.profile:
        for name, p in (("coded", pat), ("periodic", per)):
            pr = cProfile.Profile()
            pr.enable()
            phasepose.measure(img, p)
            pr.disable()
            s = io.StringIO()
            pstats.Stats(pr, stream=s).sort_stats("cumulative").print_stats(r"phasepose|cv2|scipy|numpy", 22)
            say(f"\ncProfile of measure ({name}), cumulative:")
            say("\n".join(ln for ln in s.getvalue().splitlines() if ln.strip())[:6000])
    return mc / mp


# ----------------------------------------------------------------------------- 4. real image

REAL_IMAGE = Path(os.environ.get("PHASEPOSE_SAMPLE_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
                  ) / "megarena-12bit-9um.jpg"
# The reference library's result on that image (docs/conventions.md), in phasepose's conventions.
REAL_REF = dict(c_um=(34827.522, 26759.970), theta_rad=2.998949, pixel_um=0.611845, lines=(3870, 2973))


def real_image():
    say(f"\n== 4. Real image {REAL_IMAGE.name} against the reference library's result "
        "(tolerances 0.2 um, 2e-4 rad, 1e-4)")
    if not REAL_IMAGE.exists():
        say(f"  skipped: {REAL_IMAGE} is not present")
        return
    import cv2

    img = cv2.imread(str(REAL_IMAGE), cv2.IMREAD_UNCHANGED)
    pat = MegarenaPattern(P_UM, 12)
    for est in ("phasepose", "vernier"):
        m = phasepose.measure(img, pat, estimator=est)
        dc = np.array(m.center_um) - REAL_REF["c_um"]
        dth = (m.theta_rad - REAL_REF["theta_rad"] + math.pi) % (2 * math.pi) - math.pi
        say(f"  estimator={est!r}: lines ({m.decoding.col_index}, {m.decoding.row_index}) "
            f"[reference {REAL_REF['lines']}], bit errors {m.decoding.bit_errors}; centre off by "
            f"({dc[0]:+.3f}, {dc[1]:+.3f}) um (|dc| {np.hypot(*dc):.3f}), theta {dth:+.2e} rad, pixel size "
            f"{m.pixel_size_um / REAL_REF['pixel_um'] - 1:+.2e} relative")


# ----------------------------------------------------------------------------- 5. calibration

# Bins of predicted p_wrong for the reliability table (upper edges).
P_BINS = (1e-12, 1e-9, 1e-6, 1e-4, 1e-3, 1e-2, 0.1, 0.3, 0.6, 1.0 + 1e-12)


def draw_cells(seed, k):
    """A table of cells of a known view, read with noise and corruptions (trial ``k``).

    Cell-level simulation of :func:`phasepose._megarena.cells.read_cells`: the contrast of a
    cell is 1 for a dot and 0 for none, blurred into its four neighbours (``blur``), under
    light falling off across the view, plus Gaussian noise; dust blobs (dark: the contrast
    scaled down; bright: raised) and unread cells (NaN, as masked pixels give). Views span
    2.3n to 4n cells per axis, so many carry too few bits and p_wrong spreads over (0, 1).
    """
    from phasepose._megarena.cells import Cells
    from phasepose._megarena.decoding import _QUADRANTS, AxisDecode, Decoded

    rng = np.random.default_rng([seed, 5, k])
    depth = int(DEPTHS[k % len(DEPTHS)])
    pat = MegarenaPattern(P_UM, depth)
    n_cells = [int(rng.uniform(2.3, 4.0) * depth) for _ in range(2)]
    dirs = (int(rng.choice((1, -1))), int(rng.choice((1, -1))))
    m0 = [int(rng.integers(-40, 40)) for _ in range(2)]
    N = 3 * pat.bits.size
    index0 = []
    for a in range(2):
        lo_m, hi_m = m0[a], m0[a] + n_cells[a] - 1
        start = int(rng.integers(0, N - n_cells[a]))  # lowest pattern index in view
        index0.append(start - lo_m if dirs[a] == 1 else start + hi_m)
    q = _QUADRANTS[dirs]
    truth = Decoded((AxisDecode(index0[0], 0, 0, 0), AxisDecode(index0[1], 0, 0, 0)), dirs, q, 0 if q in (0, 2) else 1)
    m1 = np.arange(m0[0], m0[0] + n_cells[0])
    m2 = np.arange(m0[1], m0[1] + n_cells[1])
    dot = pat.dot_present(*truth.dot_indices(m1, m2)).astype(float)
    blur = float(rng.uniform(0.0, 0.35))
    pad = np.pad(dot, 1)
    neigh = 0.25 * (pad[:-2, 1:-1] + pad[2:, 1:-1] + pad[1:-1, :-2] + pad[1:-1, 2:])
    c = (1 - blur) * dot + blur * neigh
    sigma = float(np.exp(rng.uniform(math.log(0.03), math.log(0.6))))
    gradient = float(rng.uniform(0.0, 0.5))
    yy, xx = np.mgrid[:n_cells[1], :n_cells[0]]
    c = c * (1 - gradient * xx / n_cells[0]) + sigma * rng.standard_normal(c.shape)
    cover = float(rng.uniform(0.0, 0.1)) if rng.random() < 0.7 else 0.0
    hit = np.zeros(c.shape, bool)
    while hit.mean() < cover:
        y0, x0, r = rng.uniform(0, n_cells[1]), rng.uniform(0, n_cells[0]), rng.uniform(0.5, 2.5)
        disc = (yy - y0) ** 2 + (xx - x0) ** 2 < r * r
        c[disc] = c[disc] * rng.uniform(0.0, 0.3) if rng.random() < 0.6 else c[disc] + rng.uniform(0.5, 1.5)
        hit |= disc
    unread = float(rng.uniform(0.0, 0.2)) if rng.random() < 0.5 else 0.0
    c[rng.random(c.shape) < unread] = np.nan
    cells = Cells(m1, m2, c.copy(), c)
    return dict(k=k, depth=depth, n_cells=n_cells, sigma=sigma, blur=blur, cover=float(hit.mean()), unread=unread,
                truth=(tuple(index0), dirs)), cells, pat


def run_cells_trial(args):
    """Posterior of one simulated cell table: predicted p_wrong and whether the most likely
    position is the true one (whatever p_wrong says)."""
    seed, k = args
    from phasepose._megarena import soft_decode

    spec, cells, pat = draw_cells(seed, k)
    try:
        post, _ = soft_decode(cells, pat.bits)
    except DecodingError as e:
        return dict(spec, outcome="refused", message=str(e)[:80])
    r1, r2, d1, d2 = post.orientation
    got = ((post.axes[0].index0(d1), post.axes[1].index0(d2)), (d1, d2))
    return dict(spec, outcome="ok" if got == spec["truth"] else "wrong", p_wrong=post.p_wrong,
                separation=post.model.separation)


def run_render_trial(args):
    """One corrupted render measured with the decision thresholds lifted: the most likely
    position, its p_wrong, and whether it is the true one."""
    seed, k = args
    rng = np.random.default_rng([seed, 6, k])
    depth = int(DEPTHS[k % len(DEPTHS)])
    pat = MegarenaPattern(P_UM, depth)
    fov = float(rng.uniform(2.3, 4.0)) * depth
    ppx = float(rng.uniform(5.0, max(5.0, min(12.0, 512 / fov))))
    side = int(round(fov * ppx))
    half = side * P_UM / ppx + 3 * P_UM
    cu, cv = rng.uniform(half, pat.size_um - half, 2)
    theta = float(rng.uniform(-math.pi, math.pi))
    blur_px = float(rng.uniform(0.0, 2.0))
    light = float(np.exp(rng.uniform(math.log(100.0), math.log(15000.0))))
    cam = synth.Camera(shape=(side, side), pixel_size_um=P_UM / ppx, illumination_photons=light,
                       psf_sigma_um=max(blur_px, 0.3) * P_UM / ppx)
    img = synth.render(pat, pose_looking_at(cu, cv, theta), cam, rng=int(rng.integers(2**31)))
    img, cover, _ = add_dust(img, float(rng.uniform(0, 0.08)) if rng.random() < 0.7 else 0.0, ppx,
                             np.random.default_rng(int(rng.integers(2**31))))
    out = dict(k=k, depth=depth, fov_periods=fov, period_px=ppx, blur_px=blur_px, light=light, cover=cover)
    try:
        m = phasepose.measure(img, pat, max_p_wrong=1 - 1e-15, max_bit_errors=10**6)
    except (DecodingError, PatternNotFoundError) as e:
        return dict(out, outcome="refused", message=str(e)[:80])
    want = (round(cv / P_UM), round(cu / P_UM))
    got = (m.decoding.row_index, m.decoding.col_index)
    dth = abs((m.theta_rad - theta + math.pi) % (2 * math.pi) - math.pi)
    ok = got == want and dth < 0.1
    return dict(out, outcome="ok" if ok else "wrong", p_wrong=m.decoding.p_wrong)


def reliability(res, label):
    """Print the reliability tables of trials with a posterior; returns the wrong decodings
    that ``max_p_wrong`` accepts."""
    rs = [r for r in res if r["outcome"] in ("ok", "wrong")]
    n_ref = len(res) - len(rs)
    p = np.array([r["p_wrong"] for r in rs])
    wrong = np.array([r["outcome"] == "wrong" for r in rs])
    say(f"{label}: {len(res)} trials, {len(rs)} with a most likely position ({n_ref} refused before: no "
        "super-cell)")
    say(f"  by predicted p_wrong    {'trials':>7} {'predicted wrong':>16} {'observed wrong':>15} {'P(X >= obs)':>12}")
    lo = 0.0
    for hi in P_BINS:
        sel = (p >= lo) & (p < hi)
        if sel.any():
            lam, obs = float(p[sel].sum()), int(wrong[sel].sum())
            tail = poisson_tail(obs, lam)
            say(f"  [{lo:7.0e}, {min(hi, 1):5.0e})  {int(sel.sum()):>7} {lam:>16.3g} {obs:>15d} {tail:>12.3g}")
        lo = hi
    order = np.argsort(p, kind="stable")
    say("  by decile of predicted p_wrong (equal counts)")
    for d, part in enumerate(np.array_split(order, 10)):
        if part.size:
            say(f"    decile {d + 1:>2}: p_wrong {p[part].min():.1e} .. {p[part].max():.1e}, {part.size} trials, "
                f"predicted {p[part].sum():.3g}, observed {int(wrong[part].sum())}")
    acc = p <= DEFAULT_MAX_P_WRONG
    say(f"  total: predicted {p.sum():.3g} wrong, observed {int(wrong.sum())}; accepted at max_p_wrong = "
        f"{DEFAULT_MAX_P_WRONG:g} (the default): "
        f"{int(acc.sum())} trials, {int((acc & wrong).sum())} wrong")
    return [r for r, a, w in zip(rs, acc, wrong) if a and w]


def poisson_tail(obs, lam):
    """P(X >= obs) for X ~ Poisson(lam): how surprising the observed count is if p_wrong is right."""
    if obs <= 0:
        return 1.0
    term, cdf = math.exp(-lam), 0.0
    for i in range(obs):
        cdf += term
        term *= lam / (i + 1)
    return max(0.0, 1.0 - cdf)


def calibration(args, pool):
    say(f"\n== 5. Calibration of p_wrong: {args.cal_trials} simulated cell tables (cell level) and "
        f"{args.cal_renders} corrupted renders (full pipeline)")
    say("Every trial's most likely position is taken, whatever its p_wrong, and compared with the truth: "
        "the observed wrong count must not exceed the sum of the predicted p_wrong (beyond Poisson scatter).")
    t0 = time.perf_counter()
    jobs = [(args.seed, k) for k in range(args.cal_trials)]
    it = pool.imap_unordered(run_cells_trial, jobs, chunksize=32) if pool else map(run_cells_trial, jobs)
    cres = list(progress(it, len(jobs), "cell tables"))
    say(f"cell level: {time.perf_counter() - t0:.0f} s")
    bad = reliability(cres, "CELL-LEVEL SIMULATION (noise, blur into neighbours, light gradient, dust, unread cells)")
    t0 = time.perf_counter()
    jobs = [(args.seed, k) for k in range(args.cal_renders)]
    it = pool.imap_unordered(run_render_trial, jobs, chunksize=2) if pool else map(run_render_trial, jobs)
    rres = list(progress(it, len(jobs), "renders"))
    say(f"renders: {time.perf_counter() - t0:.0f} s")
    bad += reliability(rres, "FULL RENDERS (synth.render: blur 0-2 px, 100-15000 photons, dust 0-8 %)")
    for res, name in ((cres, "cell level"), (rres, "renders")):
        p = np.array([r["p_wrong"] for r in res if "p_wrong" in r])
        if p.size:
            share = [float(np.mean(p < t)) for t in (1e-12, 1e-6, 1e-2, 0.5)]
            say(f"  {name}: share of trials with p_wrong below 1e-12 / 1e-6 / 1e-2 / 0.5: "
                + " / ".join(f"{x:.2f}" for x in share))
    for r in bad:
        say(f"!!! accepted and WRONG: {r}")
    return bad


# ----------------------------------------------------------------------------- 6. stress table

#: Conditions of the stress table; each is applied alone to an otherwise default camera.
STRESS = ("none", "gradient", "vignetting", "blur", "jpeg", "occlusion", "dark dots", "dust")
STRESS_PERIODS = (6.0, 10.0, 15.0, 20.0, 25.0)  # px per period
#: A view is readable when it spans at least 3(n + 2) periods per axis (n + 2 coding lines:
#: the n bits of a code word and a spare line at each edge, whatever the view's phase) and
#: a lone dot's noise-free contrast at its centre, where the field is dimmest (occluder and
#: specks aside), is at least this many sigmas of the pixel noise there.
READABLE_SNR = 5.0
GRADIENT = 0.5  # light falls by half from one edge of the field to the other
VIGNETTING = 0.5  # corners at half the light (synth.Camera(vignetting=...))
BLUR_PX = 2.0  # Gaussian point-spread function, sigma in px
JPEG_QUALITY = 50
OCCLUSION = 0.10  # share of the field under an opaque blob or band
DUST_COVER = 0.03  # share of the field under dark specks


def gradient_map(shape, drop, direction_rad):
    """Relative light falling linearly by ``drop`` across the field along ``direction_rad``."""
    H, W = shape
    yy, xx = np.mgrid[:H, :W]
    t = math.cos(direction_rad) * xx + math.sin(direction_rad) * yy
    return 1.0 - drop * (t - t.min()) / (t.max() - t.min())


def occluder_map(shape, share, rng):
    """Transmission 0 on an opaque disc or band (even odds) covering ``share`` of the field."""
    H, W = shape
    yy, xx = np.mgrid[:H, :W].astype(float)
    if rng.random() < 0.5:  # a disc at a random place inside the field
        r = math.sqrt(share * H * W / math.pi)
        y0, x0 = rng.uniform(r, H - r), rng.uniform(r, W - r)
        d = (yy - y0) ** 2 + (xx - x0) ** 2
    else:  # a band at a random angle through a random point
        a = rng.uniform(0, math.pi)
        y0, x0 = rng.uniform(0.2 * H, 0.8 * H), rng.uniform(0.2 * W, 0.8 * W)
        d = np.abs(-math.sin(a) * (xx - x0) + math.cos(a) * (yy - y0))
    return (d > np.quantile(d, share)).astype(float)


def expose_lit(inten, cam, light, rng):
    """The camera's frame of the optical image ``inten`` with the light at each pixel scaled
    by ``light`` (a gradient, an occluder, specks on the target: before the shot noise),
    through synth's sensor model (fixed-pattern maps, Poisson, full well, read noise, ADC)."""
    gain, offset = synth.fixed_pattern_maps(cam)
    signal = synth.mean_electrons(inten, cam, fixed_pattern=False) - cam.dark_electrons
    lam = np.maximum(signal * light * gain + cam.dark_electrons, 0.0)
    e = np.minimum(rng.poisson(lam).astype(float), cam.full_well_e)
    e += cam.read_noise_e * rng.standard_normal(e.shape) + offset
    dn = np.rint(cam.gain_dn_per_e * e + cam.offset_dn)
    return np.clip(dn, 0, cam.max_dn).astype(cam.dtype)


def dot_snr(pat, cam, light):
    """A lone dot's noise-free contrast at its centre over the pixel noise there (read and
    shot noise), at the worst pixel of the field; pixels under less than half the light
    (occluder, specks) are left out."""
    e0, e1 = (synth.mean_electrons(np.full(cam.shape, v), cam, fixed_pattern=False) - cam.dark_electrons
              for v in (0.0, 1.0))  # background and dot levels, vignetting included
    e0, e1 = e0 * light, e1 * light
    sig = math.hypot(cam.psf_sigma_px, math.sqrt(1.0 / 12.0))  # optics and the pixel's box
    peak = math.erf(pat.dot_size_um / cam.pixel_size_um / (2 * math.sqrt(2) * sig)) ** 2  # blurred square dot
    snr = np.abs(e1 - e0) * peak / np.sqrt(cam.read_noise_e**2 + np.maximum(e0, e1))
    return float(snr[light > 0.5 * light.max()].min())


def draw_stress(seed, cond, k):
    """Trial ``k`` of stress condition ``cond``: a readable view (3(n + 2) to 3(n + 2) + 3
    periods a side) anywhere on the target, at any rotation."""
    rng = np.random.default_rng([seed, 7, STRESS.index(cond), k])
    depth = int(DEPTHS[k % len(DEPTHS)])
    ppx = STRESS_PERIODS[(k // len(DEPTHS)) % len(STRESS_PERIODS)]
    fov = float(rng.uniform(3 * (depth + 2), 3 * (depth + 2) + 3))
    side = math.ceil(fov * ppx)
    pat = MegarenaPattern(P_UM, depth)
    half_diag_um = side * (P_UM / ppx) / math.sqrt(2) + 3 * P_UM
    cu, cv = rng.uniform(half_diag_um, pat.size_um - half_diag_um, 2)
    return {"k": k, "condition": cond, "depth": depth, "period_px": ppx, "fov_periods": side / ppx, "side": side,
            "cu": float(cu), "cv": float(cv), "theta": float(rng.uniform(-math.pi, math.pi)),
            "render_seed": int(rng.integers(2**31))}


def stress_camera(spec):
    cond, px = spec["condition"], P_UM / spec["period_px"]
    kw = {"vignetting": {"vignetting": VIGNETTING}, "blur": {"psf_sigma_um": BLUR_PX * px},
          "jpeg": {"bit_depth": 8}, "dark dots": {"pattern_contrast": -0.8}}.get(cond, {})
    return synth.Camera(shape=(spec["side"], spec["side"]), pixel_size_um=px, **kw)


def run_stress_trial(spec):
    """Render one view under its stress condition, measure it with the default pattern
    (``MegarenaPattern(period, depth)``, nothing passed as ``mask=``) and classify it."""
    pat = MegarenaPattern(P_UM, spec["depth"])
    cam = stress_camera(spec)
    rng = np.random.default_rng(spec["render_seed"])
    cond = spec["condition"]
    light = np.ones(cam.shape)
    if cond == "gradient":
        light = gradient_map(cam.shape, GRADIENT, rng.uniform(-math.pi, math.pi))
    elif cond == "occlusion":
        light = occluder_map(cam.shape, OCCLUSION, rng)
    elif cond == "dust":
        light = speck_map(cam.shape, DUST_COVER, spec["period_px"], rng)[0]
    inten = synth.intensity(pat, pose_looking_at(spec["cu"], spec["cv"], spec["theta"]), cam)
    img = expose_lit(inten, cam, light, rng)
    if cond == "jpeg":  # the camera's 8-bit frame through a JPEG file
        import cv2

        _, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    snr = dot_snr(pat, cam, light)
    out = dict(spec, snr=snr, readable=bool(spec["fov_periods"] >= 3 * (spec["depth"] + 2) and snr >= READABLE_SNR))
    out.update(measure_outcome(img, pat, spec))
    return out


def count_line(rs):
    """(right, refused, wrong) counts of trials."""
    right = sum(r["outcome"] == "ok" for r in rs)
    wrong = sum(r["outcome"] in ("WRONG", "other_error") for r in rs)
    return right, len(rs) - right - wrong, wrong


def triple(rs):
    return "/".join(str(v) for v in count_line(rs))


def stress(args, pool):
    say(f"\n== 6. Stress table: {args.stress_trials} readable views per condition ({DEPTHS} bits x "
        f"{'/'.join(f'{p:g}' for p in STRESS_PERIODS)} px/period, views of 3(n+2) to 3(n+2)+3 periods, any rotation, "
        "default camera otherwise); right / refused / wrong")
    say(f"conditions: gradient {GRADIENT:.0%} across the field (random direction, before the noise); vignetting "
        f"{VIGNETTING:g} (synth.Camera); Gaussian blur sigma {BLUR_PX:g} px; JPEG quality {JPEG_QUALITY} of the "
        f"8-bit frame; an opaque disc or band over {OCCLUSION:.0%} of the field (not masked); dark dots "
        f"(pattern_contrast -0.8, default pattern); dark specks over {DUST_COVER:.0%} of the field (not masked)")
    say(f"readable: >= 3(n+2) periods per axis and a lone dot's contrast >= {READABLE_SNR:g} sigma of the pixel "
        "noise at the dimmest point of the field")
    specs = [draw_stress(args.seed, c, k) for c in args.stress_conditions for k in range(args.stress_trials)]
    t0 = time.perf_counter()
    it = pool.imap_unordered(run_stress_trial, specs, chunksize=2) if pool else map(run_stress_trial, specs)
    res = list(progress(it, len(specs), "stress"))
    say(f"wall time {time.perf_counter() - t0:.0f} s for {len(res)} renders")
    head = "".join(f" {f'{d}-bit':>15}" for d in DEPTHS) + "".join(f" {f'{p:g} px':>12}" for p in STRESS_PERIODS)
    say(f"\n{'condition':<11} {'right/refused/wrong':>20} {'right %':>8}{head}   (readable views)")
    bad, failed = [], []
    for cond in args.stress_conditions:
        rs = [r for r in res if r["condition"] == cond]
        rr = [r for r in rs if r["readable"]]
        right, refused, wrong = count_line(rr)
        cols = "".join(f" {triple([r for r in rr if r['depth'] == d]):>15}" for d in DEPTHS)
        cols += "".join(f" {triple([r for r in rr if r['period_px'] == p]):>12}" for p in STRESS_PERIODS)
        share = right / len(rr) if rr else math.nan
        say(f"{cond:<11} {f'{right}/{refused}/{wrong}':>20} {100 * share:>8.1f}{cols}")
        unread = [r for r in rs if not r["readable"]]
        if unread:
            say(f"{'':<11} not readable: {triple(unread)} (dot contrast "
                f"{min(r['snr'] for r in unread):.1f}-{max(r['snr'] for r in unread):.1f} sigma)")
        bad += [r for r in rs if r["outcome"] in ("WRONG", "other_error")]
        if not share >= 0.95:
            failed.append(cond)
    say("\nrefusals of readable views by reason (first words of the message):")
    reasons = defaultdict(int)
    for r in res:
        if r["readable"] and r["outcome"] in ("decoding_error", "not_found"):
            reasons[(r["condition"], r["message"][:70])] += 1
    for (cond, msg), v in sorted(reasons.items(), key=lambda kv: (kv[0][0], -kv[1])):
        say(f"  {cond:<11} {v:>4}  {msg}")
    snrs = np.array([r["snr"] for r in res])
    say(f"lone-dot contrast over the field's worst pixel noise: {snrs.min():.1f}-{snrs.max():.1f} sigma")
    for r in bad:
        say(f"\n!!! {r['outcome']} stress trial: {r}")
    say(f"\nstress: {'0 wrong' if not bad else f'{len(bad)} WRONG'}; conditions below 95 % right where readable: "
        f"{', '.join(failed) if failed else 'none'}")
    return res, bad


# ----------------------------------------------------------------------------- 7. minimum view

MINVIEW_PERIODS = (6.0, 10.0, 15.0, 20.0, 25.0)  # px per period
MINVIEW_STEPS = 4  # views 3(n+2) - 3 k periods (one coding line less each), k = 0 .. MINVIEW_STEPS - 1
#: Optics blur, sigma in px; 0: sharp square dots integrated over each pixel, which renders
#: several times faster than a Gaussian point-spread function (the stress table has blur).
MINVIEW_BLUR_PX = 0.0


def minview_ladder(depth):
    return [3.0 * (depth + 2) - 3.0 * k for k in range(MINVIEW_STEPS)][::-1]


def draw_minview(seed, depth, ppx, fov, k, few_bits=False):
    """A default-camera view of ``fov`` periods a side (trial ``k``). ``few_bits``: the view
    is drawn so that its extent along both lattice axes stays below 3(n - 1) periods, which
    at most n - 1 coding lines per axis cross: fewer bits than a code word."""
    rng = np.random.default_rng([seed, 8, depth, round(ppx * 10), round(fov * 10), k, few_bits])
    theta = float(rng.uniform(-math.pi, math.pi))
    if few_bits:  # extent along each lattice axis fov (|cos| + |sin|), drawn in [2n, 3(n - 1))
        ext = float(rng.uniform(2 * depth, 3 * (depth - 1)))
        fov = ext / (abs(math.cos(theta)) + abs(math.sin(theta)))
    side = round(fov * ppx)
    pat = MegarenaPattern(P_UM, depth)
    half_diag_um = side * (P_UM / ppx) / math.sqrt(2) + 3 * P_UM
    cu, cv = rng.uniform(half_diag_um, pat.size_um - half_diag_um, 2)
    return {"seed": seed, "k": k, "depth": depth, "period_px": ppx, "fov_periods": side / ppx, "fov_step": fov, "few_bits": few_bits,
            "side": side, "cu": float(cu), "cv": float(cv), "theta": theta, "light": "high", "blur_px": MINVIEW_BLUR_PX,
            "dust_target": 0.0, "use_mask": False, "render_seed": int(rng.integers(2**31)), "dust_seed": 0}


def min_view(args, pool):
    n_few = args.mv_few  # per depth
    say(f"\n== 7. Minimum view: {args.mv_trials} renders per depth x px/period x view "
        f"({'/'.join(f'{p:g}' for p in MINVIEW_PERIODS)} px/period; views 3(n+2) - 3k periods, k = 0..{MINVIEW_STEPS - 1}), "
        f"plus {n_few} per depth with fewer bits than a code word; default camera, "
        + (f"{MINVIEW_BLUR_PX:g} px of blur" if MINVIEW_BLUR_PX else "sharp optics (pixel aperture alone)")
        + ", full rotation, anywhere on the target")
    specs = [draw_minview(args.seed, d, p, f, k) for d in DEPTHS for p in MINVIEW_PERIODS for f in minview_ladder(d)
             for k in range(args.mv_trials)]
    specs += [draw_minview(args.seed, d, MINVIEW_PERIODS[k % len(MINVIEW_PERIODS)], 0.0, k, few_bits=True)
              for d in DEPTHS for k in range(n_few)]
    # a fixed shuffle: a run cut short has sampled every condition alike
    specs = [specs[i] for i in np.random.default_rng([args.seed, 9]).permutation(len(specs))]
    res = []
    if args.resume and args.save and os.path.exists(args.save + ".minview"):
        # trials are pure functions of their keys: those of an earlier run of the same seed are kept
        import json

        with open(args.save + ".minview") as fh:
            done = {minview_key(r): r for r in map(json.loads, filter(str.strip, fh))}
        res = [done[minview_key(r)] for r in specs if minview_key(r) in done]
        specs = [r for r in specs if minview_key(r) not in done]
        say(f"{len(res)} trials taken from {args.save}.minview, {len(specs)} to run")
    t0 = time.perf_counter()
    it = pool.imap_unordered(run_trial, specs, chunksize=4) if pool else map(run_trial, specs)
    sink = open(args.save + ".minview", "a" if args.resume else "w") if args.save else None  # noqa: SIM115
    try:
        for r in progress(it, len(specs), "min view"):
            res.append(r)
            if sink:
                sink.write(trial_json(r) + "\n")
                sink.flush()
    finally:
        if sink:
            sink.close()
    say(f"wall time {time.perf_counter() - t0:.0f} s ({args.workers} workers) for {len(res)} renders")
    return res, min_view_tables(res)


def minview_key(r):
    return (r["seed"], r["depth"], r["period_px"], r["fov_step"], r["k"], r["few_bits"])


def min_view_tables(res):
    """Print the minimum-view tables of trials (also of a saved, partial run); returns the wrong ones."""
    counts = defaultdict(int)
    for r in res:
        counts[r["outcome"]] += 1
    say(f"{len(res)} renders; outcomes: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    say(f"\nshare decoded (right) per view, periods a side [trials]; the minimum view is the smallest from which "
        f"this and every larger view decode in >= {RELIABLE:.0%}")
    mins = {}
    for d in DEPTHS:
        ladder = minview_ladder(d)
        say(f"\n{d}-bit, 3(n+2) = {3 * (d + 2)} periods")
        say(f"{'px/period':>9} " + " ".join(f"{f:>12.1f}" for f in ladder) + f"  {'minimum':>8}")
        for p in (*MINVIEW_PERIODS, None):
            shares, cells = [], []
            for f in ladder:
                sel = [r for r in res if r["depth"] == d and not r["few_bits"] and r["fov_step"] == f
                       and (p is None or r["period_px"] == p)]
                ok = sum(r["outcome"] == "ok" for r in sel)
                shares.append(ok / len(sel) if sel else math.nan)
                cells.append(f"{100 * shares[-1]:.1f}% [{len(sel)}]")
            mv = None
            for i in range(len(ladder) - 1, -1, -1):
                if not shares[i] >= RELIABLE:
                    break
                mv = ladder[i]
            mins[(d, p)] = mv
            name = "all" if p is None else f"{p:g}"
            say(f"{name:>9} " + " ".join(f"{c:>12}" for c in cells) + f"  {'> ' + str(ladder[-1]) if mv is None else mv:>8}")
        few = [r for r in res if r["depth"] == d and r["few_bits"]]
        right, refused, wrong = count_line(few)
        say(f"fewer bits than a code word (extent along the lattice axes {2 * d}-{3 * (d - 1)} periods): "
            f"{len(few)} renders, right {right}, refused {refused}, wrong {wrong}")
    bad = wrong_trials(res, "min-view trial")
    say("\nminimum view (periods a side) per depth, all px/period pooled: "
        + ", ".join(f"{d}-bit {mins[(d, None)]} (3(n+2) = {3 * (d + 2)})" for d in DEPTHS)
        + f"; {len(bad)} wrong in {len(res)} renders")
    return bad


# ----------------------------------------------------------------------------- main

def trial_json(r):
    import json

    return json.dumps(r, default=lambda v: v.tolist() if hasattr(v, "tolist") else str(v))


def save_trials(res, path):
    """One JSON line per trial."""
    with open(path, "w") as fh:
        fh.writelines(trial_json(r) + "\n" for r in res)
    say(f"per-trial results written to {path}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: few, small trials (< 1 min)")
    ap.add_argument("--trials", type=int, default=2001, help="robustness renders (default 2001: 667 per depth)")
    ap.add_argument("--max-side", type=int, default=1024, help="largest image side, px")
    ap.add_argument("--period-min", type=float, default=5.0)
    ap.add_argument("--period-max", type=float, default=25.0)
    ap.add_argument("--prec-trials", type=int, default=120)
    ap.add_argument("--speed-side", type=int, default=2048)
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--fov-range", type=float, nargs=2, default=(2.0, 6.0), metavar=("LO", "HI"),
                    help="image side in units of n periods (default 2 6)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--profile", action="store_true", help="profile the speed test even when the ratio is met")
    ap.add_argument("--save", default="", help="write one JSON line per robustness trial to this file, and per "
                    "minimum-view trial to FILE.minview as they end (keep them outside the repository)")
    ap.add_argument("--cal-trials", type=int, default=20000, help="calibration: simulated cell tables (default 20000)")
    ap.add_argument("--cal-renders", type=int, default=300, help="calibration: corrupted renders (default 300)")
    ap.add_argument("--calibration", action="store_true", help="run only the calibration of p_wrong (section 5)")
    ap.add_argument("--stress", action="store_true", help="run only the stress table (section 6)")
    ap.add_argument("--stress-trials", type=int, default=75,
                    help="stress table: views per condition (default 75: 5 per depth and px/period)")
    ap.add_argument("--stress-conditions", default=",".join(STRESS),
                    help=f"stress table: comma-separated conditions (default all: {','.join(STRESS)})")
    ap.add_argument("--min-view", action="store_true", help="run only the minimum-view trials (section 7)")
    ap.add_argument("--mv-trials", type=int, default=60,
                    help="minimum view: renders per depth, px/period and view (default 60: 3600 renders)")
    ap.add_argument("--mv-few", type=int, default=2135,
                    help="minimum view: renders per depth with fewer bits than a code word (default 2135: 6405)")
    ap.add_argument("--resume", action="store_true",
                    help="minimum view: keep the trials already in the --save file (same seed) and run the others")
    ap.add_argument("--mv-tables", default="", metavar="FILE",
                    help="print the minimum-view tables of the trials saved in FILE (--save ... --min-view) and exit")
    ap.add_argument("--skip", default="", help="comma-separated sections to skip: robustness,precision,speed,real,"
                    "calibration,stress,minview")
    args = ap.parse_args(argv)
    if args.quick:
        args.trials, args.max_side, args.prec_trials = min(args.trials, 12), min(args.max_side, 320), min(args.prec_trials, 8)
        args.speed_side, args.reps = min(args.speed_side, 512), min(args.reps, 3)
        args.cal_trials, args.cal_renders = min(args.cal_trials, 1000), min(args.cal_renders, 8)
        args.stress_trials, args.mv_trials, args.mv_few = min(args.stress_trials, 6), min(args.mv_trials, 1), min(args.mv_few, 5)
    if args.mv_tables:
        import json

        with open(args.mv_tables) as fh:
            return 1 if min_view_tables([json.loads(line) for line in fh if line.strip()]) else 0
    args.stress_conditions = [c.strip() for c in args.stress_conditions.split(",") if c.strip()]
    unknown = [c for c in args.stress_conditions if c not in STRESS]
    if unknown:
        ap.error(f"unknown stress conditions {unknown}; known: {', '.join(STRESS)}")
    sections = {"robustness", "precision", "speed", "real", "calibration", "stress", "minview"}
    skip = {s for s in args.skip.split(",") if s}
    only = {name for flag, name in ((args.calibration, "calibration"), (args.stress, "stress"),
                                    (args.min_view, "minview")) if flag}
    if only:
        skip |= sections - only
    say(f"phasepose {phasepose.__version__}, numpy {np.__version__}, seed {args.seed}, workers {args.workers}")
    bad = []
    pool = get_context("fork").Pool(args.workers) if args.workers > 1 else None
    try:
        if "robustness" not in skip:
            res, bad = robustness(args, pool)
            if args.save:
                save_trials(res, args.save)
        if "precision" not in skip:
            precision(args, pool)
        if "calibration" not in skip:
            bad += calibration(args, pool)
        if "stress" not in skip:
            bad += stress(args, pool)[1]
        if "minview" not in skip:
            bad += min_view(args, pool)[1]
    finally:
        if pool:
            pool.close()
            pool.join()
    if "speed" not in skip:
        speed(args)
    if "real" not in skip:
        real_image()
    if bad:
        say(f"\nCRITICAL: {len(bad)} wrong or unexpected results (see above)")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
