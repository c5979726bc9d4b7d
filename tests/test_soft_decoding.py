"""The evidence-weighted decoding of the Megarena code: its posterior against brute force,
its robustness to bad crossings, and the renders that a bit-count rule refused."""

import math

import numpy as np
import pytest

import phasepose
import synth
from phasepose import DecodingError, MegarenaPattern
from phasepose._megarena.cells import Cells
from phasepose._megarena.decoding import (
    AxisDecode,
    CellModel,
    Decoded,
    _QUADRANTS,
    decode_cells,
    posterior,
    soft_decode,
)
from conftest import pose_looking_at


def cell_table(pattern, index0, dirs, n_cells, rng, sigma, m0=(-3, 2)):
    """Scores of the cells ``m1, m2`` of a view whose fit axes map to the pattern by
    ``I_a = index0[a] + dirs[a] m_a``: 1 + noise for a dot, noise for none."""
    q = _QUADRANTS[dirs]
    dec = Decoded((AxisDecode(index0[0], 0, 0, 0), AxisDecode(index0[1], 0, 0, 0)), dirs, q,
                  0 if q in (0, 2) else 1)
    m1 = np.arange(m0[0], m0[0] + n_cells[0])
    m2 = np.arange(m0[1], m0[1] + n_cells[1])
    present = pattern.dot_present(*dec.dot_indices(m1, m2))
    score = present + sigma * rng.standard_normal(present.shape)
    return Cells(m1, m2, score, score.copy()), dec


def blob_line(lb, read, beta=0.3, w=3, log_u=math.log(0.25)):
    """Log-likelihood of one line's crossings (in order) given its bit: independent, or with
    prior beta one run of w consecutive crossings uninformative (density 0.25)."""
    w = min(w, len(lb))
    A = sum(lb)
    alts = [A - sum(lb[j:j + w]) + log_u * sum(read[j:j + w]) for j in range(len(lb) - w + 1)]
    mix = (1 - beta) * math.exp(A) + beta * sum(math.exp(a) for a in alts) / len(alts)
    return math.log(mix)


def brute_force_p_wrong(cells, code, model):
    """1 - the largest posterior over every orientation and pair of offsets, by enumeration
    of the predicted state of every cell (no separation of the axes)."""
    l0, l1 = model.loglik(cells.score)
    read = np.isfinite(cells.score).astype(float)
    q = 0.25
    logs = []
    for r1 in range(3):
        for r2 in range(3):
            for d1 in (1, -1):
                for d2 in (1, -1):
                    c1 = ((cells.m1 - r1) * d1) % 3
                    c2 = ((cells.m2 - r2) * d2) % 3
                    lines1 = sorted(cells.m1[c1 == 1], key=lambda m: m * d1)
                    lines2 = sorted(cells.m2[c2 == 1], key=lambda m: m * d2)
                    for k1 in range(code.size - len(lines1) + 1):
                        b1 = dict(zip(lines1, code[k1:k1 + len(lines1)]))
                        for k2 in range(code.size - len(lines2) + 1):
                            b2 = dict(zip(lines2, code[k2:k2 + len(lines2)]))
                            tot = 0.0
                            for y, m2 in enumerate(cells.m2):
                                for x, m1 in enumerate(cells.m1):
                                    a, b = c1[x], c2[y]
                                    if a == 1 and b == 1:
                                        tot += np.logaddexp(math.log(q) + l1[y, x], math.log(1 - q) + l0[y, x])
                                    elif a == 0 and b == 0:
                                        tot += l0[y, x]
                                    elif a != 1 and b != 1:
                                        tot += l1[y, x]
                            # the crossings of each coding line with the other lines, in order
                            for x in np.flatnonzero(c1 == 1):
                                ys = np.flatnonzero(c2 != 1)
                                lb = (l1 if b1[cells.m1[x]] else l0)[ys, x]
                                tot += blob_line(list(lb), list(read[ys, x]))
                            for y in np.flatnonzero(c2 == 1):
                                xs = np.flatnonzero(c1 != 1)
                                lb = (l1 if b2[cells.m2[y]] else l0)[y, xs]
                                tot += blob_line(list(lb), list(read[y, xs]))
                            logs.append(tot)
    logs = np.array(logs)
    top = logs.max()
    return 1.0 - 1.0 / np.exp(logs - top).sum()


@pytest.mark.parametrize("seed, sigma", [(0, 0.45), (1, 0.55), (2, 0.5)])
def test_posterior_matches_brute_force_enumeration(seed, sigma):
    # A 4-bit target (18 bits): a view of 13 x 14 cells holds 4-5 coding lines per axis, and
    # noisy scores leave several positions plausible, so p_wrong is neither 0 nor 1.
    pat = MegarenaPattern(period_um=9.0, code_depth=4)
    rng = np.random.default_rng(seed)
    cells, _ = cell_table(pat, (7, 20), (1, -1), (13, 14), rng, sigma)
    model = CellModel(mu0=0.0, sigma0=sigma, mu1=1.0, sigma1=sigma, outlier=0.05)
    post = posterior(cells, pat.bits, model)
    want = brute_force_p_wrong(cells, pat.bits, model)
    assert 1e-6 < want < 0.999
    assert post.p_wrong == pytest.approx(want, rel=1e-9, abs=1e-15)


def exact_bounds(cells, model):
    """Per orientation, the largest log-likelihood any offsets could give: every cell whose
    state the orientation fixes, the coding x coding crossings at probability 1/4, and each
    coding line at the likelier of its two bits (the line model of blob_line)."""
    l0, l1 = model.loglik(cells.score)
    lq = np.logaddexp(math.log(0.25) + l1, math.log(0.75) + l0)
    read = np.isfinite(cells.score).astype(float)
    out = {}
    for r1 in range(3):
        for r2 in range(3):
            for d1 in (1, -1):
                for d2 in (1, -1):
                    c1 = ((cells.m1 - r1) * d1) % 3
                    c2 = ((cells.m2 - r2) * d2) % 3
                    C1, C2 = np.meshgrid(c1, c2)
                    tot = lq[(C1 == 1) & (C2 == 1)].sum() + l0[(C1 == 0) & (C2 == 0)].sum()
                    tot += l1[(C1 != 1) & (C2 != 1) & ~((C1 == 0) & (C2 == 0))].sum()
                    for x in np.flatnonzero(c1 == 1):
                        ys = np.flatnonzero(c2 != 1)
                        tot += max(blob_line(list(lv[ys, x]), list(read[ys, x])) for lv in (l0, l1))
                    for y in np.flatnonzero(c2 == 1):
                        xs = np.flatnonzero(c1 != 1)
                        tot += max(blob_line(list(lv[y, xs]), list(read[y, xs])) for lv in (l0, l1))
                    out[r1, r2, d1, d2] = tot
    return out


def _same_posterior(a, b):
    return (a.p_wrong == b.p_wrong and a.orientation == b.orientation and a.p_orientation == b.p_orientation
            and a.p_axis == b.p_axis
            and all(np.array_equal(x.lines, y.lines) and np.array_equal(x.llr, y.llr)
                    and np.array_equal(x.scores, y.scores) and (x.best, x.lse, x.rest) == (y.best, y.lse, y.rest)
                    for x, y in zip(a.axes, b.axes)))


@pytest.mark.parametrize("depth, n_cells, sigma, outlier, seed", [
    (4, (9, 9), 0.6, 0.05, 0),  # several orientations plausible
    (4, (13, 14), 0.5, 0.3, 1),
    (8, (22, 25), 0.35, 0.01, 2),
    (12, (40, 38), 0.25, 0.2, 3),
])
def test_the_rough_bounds_prune_nothing_that_counts(monkeypatch, depth, n_cells, sigma, outlier, seed):
    # The posterior evaluates the line model only for the orientations that a bound from
    # cell sums cannot rule out. That bound must be above each orientation's exact bound
    # (by enumeration, up to the rounding of sums of ~1e4 nats), and the result must be the
    # one of evaluating all 36, to the bit, on cells with unread ones and dirty spots.
    from phasepose._megarena import decoding

    pat = MegarenaPattern(period_um=9.0, code_depth=depth)
    rng = np.random.default_rng(seed)
    cells, _ = cell_table(pat, (3 * 5 + 1, 3 * 9 + 2), (-1, 1), n_cells, rng, sigma)
    score = cells.score
    score[rng.random(score.shape) < 0.05] = np.nan  # unread cells
    dirty = rng.random(score.shape) < 0.05
    score[dirty] = rng.uniform(-1.0, 2.0, int(dirty.sum()))
    model = CellModel(mu0=0.0, sigma0=sigma, mu1=1.0, sigma1=sigma, outlier=outlier)
    rough = decoding._rough_bounds
    seen = []

    def spy(*args):
        seen.append(rough(*args))
        return seen[-1]

    monkeypatch.setattr(decoding, "_rough_bounds", spy)
    pruned = posterior(cells, pat.bits, model)
    exact = exact_bounds(cells, model)
    assert all(seen[0][h] >= exact[h] - 1e-6 for h in exact)
    monkeypatch.setattr(decoding, "_rough_bounds", lambda *args: dict.fromkeys(seen[0], math.inf))
    full = posterior(cells, pat.bits, model)
    assert _same_posterior(pruned, full)


@pytest.mark.parametrize("dirs", [(1, 1), (-1, 1), (-1, -1), (1, -1)])
def test_clean_cells_decode_to_their_position_with_a_tiny_p_wrong(dirs):
    pat = MegarenaPattern(period_um=9.0, code_depth=12)
    rng = np.random.default_rng(3)
    cells, truth = cell_table(pat, (3 * 1201 + 1, 3 * 777 + 2), dirs, (45, 45), rng, 0.1)
    dec = decode_cells(cells, pat.bits, 12)
    assert dec.dot_indices(cells.m1, cells.m2)[0].ravel().tolist() == truth.dot_indices(cells.m1, cells.m2)[0].ravel().tolist()
    assert dec.dot_indices(cells.m1, cells.m2)[1].ravel().tolist() == truth.dot_indices(cells.m1, cells.m2)[1].ravel().tolist()
    assert dec.quadrant == truth.quadrant
    assert dec.p_wrong < 1e-30


def test_one_bad_crossing_per_line_does_not_flip_it():
    # Each coding line loses one crossing to a dirty spot that reads the opposite state
    # (a dark speck on a dot, a bright one on a gap): every line keeps its bit.
    pat = MegarenaPattern(period_um=9.0, code_depth=12)
    rng = np.random.default_rng(4)
    cells, truth = cell_table(pat, (3 * 300 + 1, 3 * 2000 + 1), (1, 1), (40, 40), rng, 0.08)
    clean, _ = soft_decode(cells, pat.bits)
    dirty = cells.score.copy()
    c1 = ((cells.m1 - clean.orientation[0]) * clean.orientation[2]) % 3
    c2 = ((cells.m2 - clean.orientation[1]) * clean.orientation[3]) % 3
    for x in np.flatnonzero(c1 == 1):
        y = rng.choice(np.flatnonzero(c2 != 1))
        dirty[y, x] = 1.0 - round(dirty[y, x])
    for y in np.flatnonzero(c2 == 1):
        x = rng.choice(np.flatnonzero(c1 != 1))
        dirty[y, x] = 1.0 - round(dirty[y, x])
    post, _ = soft_decode(Cells(cells.m1, cells.m2, dirty, dirty.copy()), pat.bits)
    assert post.orientation == clean.orientation
    for a in (0, 1):
        assert np.array_equal(np.sign(post.axes[a].llr), np.sign(clean.axes[a].llr))
        assert post.axes[a].best == clean.axes[a].best
    assert post.p_wrong < 1e-12


def test_the_score_model_estimates_the_spread_of_the_scores():
    # On cells of known noise, the levels and spreads found from the super-cell's known
    # cells are those the cells were drawn with.
    pat = MegarenaPattern(period_um=9.0, code_depth=10)
    rng = np.random.default_rng(6)
    cells, _ = cell_table(pat, (3 * 100 + 1, 3 * 200 + 1), (1, 1), (60, 60), rng, 0.15)
    post, renorm = soft_decode(cells, pat.bits)
    m = post.model
    assert abs(m.mu0) < 0.05 and abs(m.mu1 - 1) < 0.1
    assert m.sigma0 == pytest.approx(0.15, rel=0.25) and m.sigma1 == pytest.approx(0.15, rel=0.25)


def test_the_evidence_falls_with_the_light():
    # The spread of the scores is estimated from the image: with less light (more pixel
    # noise per cell) the same view carries less evidence, and p_wrong grows.
    pat = MegarenaPattern(period_um=9.0, code_depth=12)
    p = []
    for photons in (15000.0, 80.0):
        cam = synth.Camera(shape=(270, 270), pixel_size_um=9.0 / 6.0, illumination_photons=photons)
        img = synth.render(pat, pose_looking_at(40_000.0, 30_000.0, 0.4), cam, rng=2)
        p.append(phasepose.measure(img, pat).decoding.p_wrong)
    assert 0.0 < p[0] < p[1] <= 1e-12


def render_view(pattern, c_um, theta, *, shape, period_px, rng=0, **camera):
    cam = synth.Camera(shape=shape, pixel_size_um=pattern.period_um / period_px, **camera)
    return synth.render(pattern, pose_looking_at(c_um[0], c_um[1], theta), cam, rng=rng)


@pytest.mark.parametrize("shape, period_px", [((256, 256), 6.0), ((512, 512), 14.0), ((856, 1024), 20.0)])
def test_small_views_with_enough_bits_decode(shape, period_px):
    # 42.7, 36.6 and 42.8 x 51 periods of a 12-bit target: 14 or fewer bits per axis, which
    # a rule of three spare bits refused.
    pat = MegarenaPattern(period_um=9.0, code_depth=12)
    c, theta = (61_234.5, 47_890.1), -1.1
    m = phasepose.measure(render_view(pat, c, theta, shape=shape, period_px=period_px, rng=5), pat)
    assert (m.decoding.row_index, m.decoding.col_index) == (round(c[1] / 9.0), round(c[0] / 9.0))
    assert np.hypot(*(np.array(m.center_um) - c)) < 0.05
    assert m.decoding.p_wrong <= 1e-12


def uneven_dusty_view(seed, c, theta):
    """A 12-bit camera image at 20 px/period: vignetting, light falling off by 45 % across
    the field, and 40 dark and bright blobs of debris up to four periods wide."""
    pat = MegarenaPattern(9.0, 12)
    cam = synth.Camera(shape=(1024, 1024), pixel_size_um=9.0 / 20.0, vignetting=0.4, illumination_photons=8000.0)
    img = synth.render(pat, pose_looking_at(*c, theta), cam, rng=seed).astype(float)
    H, W = img.shape
    yy, xx = np.mgrid[:H, :W]
    img = cam.offset_dn + (img - cam.offset_dn) * (0.55 + 0.45 * (xx + 0.6 * yy) / (1.6 * W))
    rng = np.random.default_rng(seed + 1000)
    for _ in range(40):
        y0, x0, r = rng.uniform(0, H), rng.uniform(0, W), rng.uniform(4, 40)
        blob = np.exp(-((yy - y0) ** 2 + (xx - x0) ** 2) / (2 * r * r))
        img = img * (1 - 0.8 * blob) if rng.random() < 0.7 else img + 1500 * blob
    return np.clip(np.rint(img), 0, cam.max_dn).astype(np.uint16), pat


def test_rotated_view_with_uneven_light_and_debris_decodes():
    # Like the real 12-bit image at ~20 px/period rotated by -2.86 rad: 19-20 readable bits
    # per axis whose nearest other window differs in only 2, which a three-bit guard refused.
    c, theta = (34_827.7, 26_760.1), -2.86
    img, pat = uneven_dusty_view(0, c, theta)
    m = phasepose.measure(img, pat)
    assert (m.decoding.row_index, m.decoding.col_index) == (2973, 3870)
    assert np.hypot(*(np.array(m.center_um) - c)) < 0.05
    assert m.decoding.p_wrong <= 1e-12


def test_max_p_wrong_is_the_decision_and_is_checked():
    pat = MegarenaPattern(period_um=9.0, code_depth=12)
    img = render_view(pat, (20_000.0, 30_000.0), 0.3, shape=(300, 300), period_px=6.0, rng=1)
    m = phasepose.measure(img, pat)
    with pytest.raises(DecodingError, match="p_wrong"):
        phasepose.measure(img, pat, max_p_wrong=m.decoding.p_wrong / 10)
    for bad in (0.0, 1.0, -1e-3):
        with pytest.raises(ValueError, match="max_p_wrong"):
            phasepose.measure(img, pat, max_p_wrong=bad)
