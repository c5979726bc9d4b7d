"""Bright and dark dots: the same target seen in reflection and in transmission.

Oracle: the renderer. ``synth.Camera(pattern_contrast=-c)`` images the target with dark dots
on a bright background, the negative of ``pattern_contrast=c`` (docs/conventions.md,
"Polarity"); the pose of the same view must come out the same, referred to the same dots.
"""

import json
import math

import numpy as np
import pytest
from conftest import pose_looking_at

import phasepose
import synth
from phasepose import DecodingError, MegarenaPattern, PeriodicPattern
from phasepose._megarena import choose_polarity
from phasepose._megarena.cells import read_cells, read_window
from phasepose._megarena.decoding import decode_cells
from phasepose._megarena.polarity import node_fit
from phasepose._pipeline import check_fit, fit_crop, locate_carriers, prepare_image


def render(pattern, c_um, theta, contrast, *, shape=(256, 256), period_px=6.5, rng=0, **camera):
    cam = synth.Camera(shape=shape, pixel_size_um=pattern.period_um / period_px, pattern_contrast=contrast, **camera)
    return synth.render(pattern, pose_looking_at(c_um[0], c_um[1], theta), cam, rng=rng)


def first_crop_fit(img, pattern):
    """The coded path's first stage: the checked crop fit, on which the contrast is decided."""
    prep = prepare_image(img, None, None)
    car = locate_carriers(prep, period_range_px=(3, 60), false_alarm=1e-6, superlattice=3, dot_fraction=0.5)
    crop = fit_crop(prep, car.kappa, car.theta, harmonics=True, weighting="auto")
    check_fit(crop.fit, 5.0)
    return prep, crop


@pytest.mark.parametrize("depth, theta", [(12, 0.3), (10, 2.2), (8, -2.0), (12, -1.1)])
def test_dark_dots_decode_to_the_position_of_the_bright_render(depth, theta):
    pat = MegarenaPattern(period_um=9.0, code_depth=depth)
    rng = np.random.default_rng(depth)
    c = tuple(rng.uniform(0.1, 0.9, 2) * pat.size_um)
    shape = (384, 384) if depth == 12 else (256, 256)
    bright = phasepose.measure(render(pat, c, theta, 0.8, shape=shape, rng=1), pat)
    dark = phasepose.measure(render(pat, c, theta, -0.8, shape=shape, rng=2), pat)
    assert (bright.polarity, dark.polarity) == ("bright", "dark")
    assert dark.absolute and dark.decoding.p_wrong <= 1e-12
    assert (dark.decoding.row_index, dark.decoding.col_index) == (round(c[1] / 9.0), round(c[0] / 9.0))
    # independent noise in the two renders: their difference has the two sigmas in quadrature;
    # 5 of them is a bound that a half-period (4.5 um) or one-period error exceeds a thousandfold
    for a in (0, 1):
        s = math.hypot((bright.sigma_center_u_um, bright.sigma_center_v_um)[a],
                       (dark.sigma_center_u_um, dark.sigma_center_v_um)[a])
        assert abs(dark.center_um[a] - bright.center_um[a]) < 5 * s, (a, dark.center_um, bright.center_um, s)
        assert abs(dark.center_um[a] - c[a]) < 5 * (dark.sigma_center_u_um, dark.sigma_center_v_um)[a] + 1e-4
    assert abs(dark.theta_rad - bright.theta_rad) < 5 * math.hypot(dark.sigma_theta_rad, bright.sigma_theta_rad)


def test_dark_dots_with_the_reference_estimator():
    # estimator="vernier" combines its own phases with the same decoded indices, on the dots
    pat = MegarenaPattern(period_um=9.0, code_depth=10)
    c = (21_000.3, 7_777.7)
    img = render(pat, c, 1.2, -0.8, psf="none")
    m, v = phasepose.measure(img, pat), phasepose.measure(img, pat, estimator="vernier")
    assert v.polarity == "dark" and v.decoding.row_index == m.decoding.row_index
    # the two estimators weigh the field differently: on an undistorted render they agree to
    # a few of their sigmas (~1 nm here); half a period would be 4.5 um
    assert np.hypot(*(np.array(v.center_um) - m.center_um)) < 0.01
    assert np.hypot(*(np.array(v.center_um) - c)) < 0.01


def test_auto_reads_the_contrast_right_on_random_views():
    # 20 random views (depths 8-12, 5-12 px per period, full and low contrast; the first 3
    # blurred by up to 1.5 px), each rendered bright and dark: 40 decisions, all right.
    # (examples/benchmark_polarity.py makes many more.)
    rng = np.random.default_rng(17)
    n = 0
    for k in range(20):
        pat = MegarenaPattern(period_um=9.0, code_depth=int(rng.choice([8, 10, 12])))
        period_px = rng.uniform(5.0, 12.0)
        c = tuple(rng.uniform(0.05, 0.95, 2) * pat.size_um)
        theta = rng.uniform(-math.pi, math.pi)
        blur = rng.uniform(0.5, 1.5)
        # the Gaussian point-spread function is slow to render: most views have only the pixel's
        optics = {"psf_sigma_um": blur * 9.0 / period_px} if k < 3 else {"psf": "none"}
        level = rng.choice([0.8, 0.4])
        for sign, want in ((1, "bright"), (-1, "dark")):
            img = render(pat, c, theta, sign * level, period_px=period_px, rng=k, **optics)
            prep, crop = first_crop_fit(img, pat)
            got, _ = choose_polarity(prep, crop.fit, crop.window, 0.5, "auto")
            assert got == want, (k, sign)
            n += 1
    assert n == 40


def test_the_wrong_contrast_is_never_decoded():
    # Read on the interstices (the other contrast), the cells do not spell the code: the
    # decoding refuses rather than return a position half a period off.
    rng = np.random.default_rng(3)
    for k in range(6):
        pat = MegarenaPattern(period_um=9.0, code_depth=int(rng.choice([8, 10, 12])))
        c = tuple(rng.uniform(0.1, 0.9, 2) * pat.size_um)
        sign = 1 if k % 2 else -1
        img = render(pat, c, rng.uniform(-math.pi, math.pi), 0.8 * sign, shape=(384, 384), rng=k, psf="none")
        prep, crop = first_crop_fit(img, pat)
        wrong = "bright" if sign < 0 else "dark"
        fit = node_fit(crop.fit, wrong)
        cells = read_cells(prep, fit, *read_window(prep.img.shape, 2 * math.pi / fit.kappa, pat.code_depth), 0.5,
                           dark=wrong == "dark")
        with pytest.raises(DecodingError):
            decode_cells(cells, pat.bits, pat.code_depth)


def test_prescribed_dark_dots_and_refusal_of_bright_ones():
    c, theta = (20_123.4, 10_456.7), 0.8
    dark_pat = MegarenaPattern(period_um=9.0, code_depth=10, polarity="dark")
    img = render(dark_pat, c, theta, -0.8)
    m = phasepose.measure(img, dark_pat)
    assert m.polarity == "dark"
    assert abs(m.center_um[0] - c[0]) < 1e-3 and abs(m.center_um[1] - c[1]) < 1e-3
    with pytest.raises(DecodingError, match=r'bright dots on a dark background.*polarity="bright" or "auto"'):
        phasepose.measure(render(dark_pat, c, theta, 0.8), dark_pat)


def test_contrasts_that_cannot_be_told_apart_are_refused():
    # A bright-dot view plus the dark-dot view of the target shifted by half a period along
    # both axes: both readings follow the code equally well, the harmonics cancel.
    pat = MegarenaPattern(period_um=9.0, code_depth=10)
    c, theta = np.array([12_000.0, 8_000.0]), 0.0
    a = render(pat, c, theta, 0.8, rng=None).astype(float)
    b = render(pat, c + 4.5, theta, -0.8, rng=None).astype(float)
    with pytest.raises(DecodingError, match=r"bright.*dark"):
        phasepose.measure(a + b, pat)


@pytest.mark.parametrize("theta", [0.0, 0.6, -2.5])
def test_periodic_dark_dots_refer_to_the_dark_dots(theta):
    # A periodic lattice cannot tell: the pattern says which features are the dots. With
    # "dark" the pose refers to the dark dots; read as bright, to the interstices, half a
    # period away along both axes.
    per = PeriodicPattern(period_um=9.0, polarity="dark")
    c = np.array([1.3, -2.1])  # the dot nearest the image centre is the origin
    img = render(PeriodicPattern(9.0), c, theta, -0.8)
    m = phasepose.measure(img, per)
    assert m.polarity == "dark"
    # expected centre for the reported angle (the periodic angle is reduced to a quarter turn)
    k = round((m.theta_rad - theta) / (math.pi / 2))
    ck, sk = round(math.cos(k * math.pi / 2)), round(math.sin(k * math.pi / 2))
    want = np.array([ck * c[0] + sk * c[1], -sk * c[0] + ck * c[1]])
    # 5 sigma of the shot-noise-limited centre (sigma ~ 1 nm here)
    assert np.all(np.abs(np.array(m.center_um) - want) < 5 * np.array([m.sigma_center_u_um, m.sigma_center_v_um]))
    b = phasepose.measure(img, PeriodicPattern(9.0))
    d = (np.array(b.center_um) - want + 4.5) % 9.0 - 4.5
    np.testing.assert_allclose(np.abs(d), 4.5, atol=1e-3)


def test_polarity_in_pattern_files_and_dicts(tmp_path):
    for pat in (MegarenaPattern(9.0, 12, polarity="dark"), PeriodicPattern(9.0, polarity="dark"),
                MegarenaPattern(9.0, 12)):
        path = tmp_path / "p.json"
        phasepose.save_pattern(pat, path)
        assert json.loads(path.read_text())[type(pat).__name__]["polarity"] == pat.polarity
        assert phasepose.load_pattern(path) == pat
        assert type(pat)(**pat.to_dict()) == pat
    # files without the field: a coded target reads its contrast, a lattice has bright dots
    old = tmp_path / "old.json"
    old.write_text('{"MegarenaPattern": {"unit": "um", "period": 9.0, "codeDepth": 12}}')
    assert phasepose.load_pattern(old).polarity == "auto"
    old.write_text('{"PeriodicPattern": {"unit": "um", "period": 9.0}}')
    assert phasepose.load_pattern(old).polarity == "bright"
    old.write_text('{"MegarenaPattern": {"unit": "um", "period": 9.0, "codeDepth": 12, "polarity": "grey"}}')
    with pytest.raises(ValueError, match="polarity must be one of 'auto', 'bright', 'dark'"):
        phasepose.load_pattern(old)
    with pytest.raises(ValueError, match="polarity must be one of 'bright', 'dark'"):
        PeriodicPattern(9.0, polarity="auto")


def test_measurement_records_the_polarity(tmp_path):
    pat = MegarenaPattern(period_um=9.0, code_depth=8)
    frames = np.stack([render(pat, (3_000.0 + 0.2 * k, 2_000.0), 0.4, -0.8, rng=k) for k in range(3)])
    m = phasepose.measure(frames[0], pat)
    assert m.to_dict()["polarity"] == "dark" and "polarity=dark" in repr(m)
    out = tmp_path / "poses.csv"
    res = phasepose.measure_stack(frames, pat, output=out, progress=False)
    table = phasepose.read_poses(out)
    assert list(table["polarity"]) == ["dark"] * 3
    # the later frames are tracked from the first, on the dark dots, to the single-frame result
    assert list(res.table["tracked"]) == [False, True, True]
    for k in range(3):
        mk = phasepose.measure(frames[k], pat)
        assert abs(table["center_u_um"][k] - mk.center_um[0]) < 0.1 * mk.sigma_center_u_um


def test_rival_share_is_the_logistic_of_the_evidence_difference():
    # Closed form: with equal priors the rival holds B' / (B + B') = 1 / (1 + exp(E - E')),
    # stable for differences far beyond the range of exp.
    from phasepose._megarena.decoding import rival_share

    assert rival_share(10.0, None) == 0.0
    assert rival_share(5.0, 5.0) == 0.5
    for d in (-30.0, -1.0, 2.0, 40.0):
        assert rival_share(100.0, 100.0 + d) == pytest.approx(1.0 / (1.0 + math.exp(-d)), rel=1e-12)
    assert rival_share(0.0, -2000.0) == 0.0
    assert rival_share(0.0, 2000.0) == 1.0


def test_the_code_tells_the_contrast_where_the_super_cell_cannot():
    # A 2 px blur at 6 px per period: the super-cell misfits of the two readings are too
    # close for the super-cell alone (choose_polarity refuses), but the code explains the
    # dots' cells hundreds of nats better than no structure, and the interstices' cells (a
    # mix of four dots each) far less well: a rival share below exp(-300). With the dots'
    # reading as its own rival (the worst case, equal evidence), the posterior must refuse.
    from phasepose._coded import related_carriers
    from phasepose._megarena import code_evidence, soft_decode

    pat = MegarenaPattern(period_um=9.0, code_depth=12)
    for sign, want in ((1, "bright"), (-1, "dark")):
        img = render(pat, (45_678.9, 23_456.7), 0.4, 0.8 * sign, shape=(270, 270), period_px=6.0, rng=0,
                     psf_sigma_um=3.0)
        prep = prepare_image(img, None, None)
        found = locate_carriers(prep, period_range_px=(3, 60), false_alarm=1e-6, superlattice=3, dot_fraction=0.5)
        dots = related_carriers(prep, found, 1 / 3, 0.0, (3, 60), 1e-6, 0.5)
        crop = fit_crop(prep, dots.kappa, dots.theta, harmonics=True, weighting="auto")
        check_fit(crop.fit, 5.0)
        with pytest.raises(DecodingError, match="cannot tell bright dots from dark ones"):
            choose_polarity(prep, crop.fit, crop.window, 0.5, "auto")
        evidence = {}
        for p in ("bright", "dark"):
            fit = node_fit(crop.fit, p)
            cells = read_cells(prep, fit, *read_window(prep.img.shape, 6.0, 12), 0.5, dark=p == "dark")
            post, renormalised = soft_decode(cells, pat.bits, guard=False)
            evidence[p] = code_evidence(post, renormalised)
            if p == want:
                right = cells
        other = "dark" if want == "bright" else "bright"
        assert evidence[want] > 300 and evidence[want] - evidence[other] > 300, evidence
        assert decode_cells(right, pat.bits, 12, rival_log_evidence=evidence[other]).p_wrong <= 1e-12
        with pytest.raises(DecodingError, match="other contrast"):
            decode_cells(right, pat.bits, 12, rival_log_evidence=evidence[want])
