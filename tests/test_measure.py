"""measure() on periodic patterns: conventions, noise-free exactness, failures, calibration.

The oracle for the estimator is an analytic lattice image written here, independent of the
renderer: a cosine lattice sampled at pixel centres is exactly the fitted model (pixel
integration and a symmetric PSF only rescale its harmonics), so the noise-free error
must be at the float32 rounding level (~1e-8 px), far below the 1e-5 px requirement.
"""

import math

import numpy as np
import pytest
from conftest import sample_data_dir
from hypothesis import example, given, settings
from hypothesis import strategies as st

import phasepose
from phasepose import PatternNotFoundError, PeriodicPattern
from phasepose._aliasing import commensurate
from phasepose._lattice.model import carrier_matrix

P_UM = 9.0


def cosine_lattice(shape, period_px, theta, t_px, *, contrast=100.0, background=50.0, harmonics=False):
    """Lattice image with bright dot centres at camera points R(theta) (j, i) P + t (pixels).

    ``harmonics=True`` adds a third harmonic (a sharper, square-like dot profile).
    """
    H, W = shape
    yy, xx = np.mgrid[:H, :W].astype(float)
    xx -= (W - 1) / 2
    yy -= (H - 1) / 2
    c, s = math.cos(theta), math.sin(theta)
    dx, dy = xx - t_px[0], yy - t_px[1]
    u = 2 * np.pi * (c * dx + s * dy) / period_px
    v = 2 * np.pi * (-s * dx + c * dy) / period_px
    prof_u = 1 + np.cos(u)
    prof_v = 1 + np.cos(v)
    if harmonics:
        prof_u = prof_u - 0.3 * np.cos(3 * u)
        prof_v = prof_v - 0.3 * np.cos(3 * v)
    return background + contrast * prof_u * prof_v / 4


def lattice_error_px(m, period_px, theta, t_px, pixel_um):
    """Position error modulo the lattice (pattern frame, pixels) and angle error modulo 90 deg."""
    R = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    d = np.array([m.x_um / pixel_um - t_px[0], m.y_um / pixel_um - t_px[1]])
    dp = R.T @ d
    dp -= period_px * np.round(dp / period_px)
    dth = (m.theta_rad - theta + math.pi / 4) % (math.pi / 2) - math.pi / 4
    return float(np.hypot(*dp)), abs(dth)


def test_pose_convention_shift_and_rotation():
    # A dot at camera pixel offset (+2, -1) from the centre, pattern rotated by +0.1 rad
    # (x towards y): the reported t is that dot (the one nearest the centre).
    period = 10.0
    img = cosine_lattice((200, 240), period, 0.1, (2.0, -1.0))
    m = phasepose.measure(img, PeriodicPattern(period_um=period, profile="cosine"))
    assert m.pixel_size_um == pytest.approx(1.0, abs=1e-9)
    assert m.theta_rad == pytest.approx(0.1, abs=1e-9)
    assert m.x_um == pytest.approx(2.0, abs=1e-6)
    assert m.y_um == pytest.approx(-1.0, abs=1e-6)
    assert not m.absolute


def test_periodic_reduction_nearest_dot_and_theta_range():
    # theta = 1.0 rad lies outside (-pi/4, pi/4]: reported as 1.0 - pi/2; t is the dot
    # nearest the centre, |t| <= P / sqrt(2).
    period = 8.0
    img = cosine_lattice((256, 256), period, 1.0, (30.3, -17.9))
    m = phasepose.measure(img, PeriodicPattern(period_um=period, profile="cosine"))
    assert -math.pi / 4 < m.theta_rad <= math.pi / 4
    assert m.theta_rad == pytest.approx(1.0 - math.pi / 2, abs=1e-9)
    assert math.hypot(m.x_um, m.y_um) <= period / math.sqrt(2) + 1e-9
    err, dth = lattice_error_px(m, period, 1.0, (30.3, -17.9), 1.0)
    assert err < 1e-5 and dth < 1e-7


def test_pixel_size_scales_with_period_um():
    img = cosine_lattice((128, 128), 6.0, 0.2, (0.5, 0.25))
    m = phasepose.measure(img, PeriodicPattern(period_um=9.0, profile="cosine"))
    assert m.pixel_size_um == pytest.approx(9.0 / 6.0, rel=1e-9)
    assert m.period_px == pytest.approx(6.0, rel=1e-9)
    assert m.x_um == pytest.approx(0.5 * 1.5, abs=1e-6)


@pytest.mark.parametrize("size", [256, 1024])
def test_noise_free_bias_sweep(size):
    # Sub-pixel shifts covering one period, rotations in (-pi/4, pi/4], periods 4-20 px:
    # the noise-free bias must stay within 1e-5 px and 1e-7 rad.
    rng = np.random.default_rng(size)
    n = 24 if size == 256 else 5
    worst_p, worst_a = 0.0, 0.0
    for k in range(n):
        period = 4.0 + 16.0 * k / max(n - 1, 1)
        theta = -math.pi / 4 + (math.pi / 2) * (k + 0.5) / n
        frac = (k + 0.5) / n  # fraction of a period
        t = (frac * period, rng.uniform(-0.5, 0.5) * period)
        img = cosine_lattice((size, size), period, theta, t)
        m = phasepose.measure(img, PeriodicPattern(period_um=period, profile="cosine"))
        e, a = lattice_error_px(m, period, theta, t, 1.0)
        worst_p, worst_a = max(worst_p, e), max(worst_a, a)
    assert worst_p <= 1e-5
    assert worst_a <= 1e-7


@settings(max_examples=25, deadline=None)
# found by hypothesis: the cheap iterations stalled at the float32 rounding of the projection
@example(period=4.0, theta=0.0, tx=-4.2764396566702345, ty=0.0, h=133, w=182)
# found by hypothesis: harmonics aliased to 0.74 bin of the fundamentals made the fit diverge
@example(period=4.03125, theta=0.0, tx=0.0, ty=0.0, h=96, w=96)
# found by hypothesis: refused, as commensurate periods may be (docs/method.md)
@example(period=4.0, theta=0.0, tx=1.75, ty=0.0, h=150, w=138)
@given(
    period=st.floats(4.0, 20.0),
    theta=st.floats(-math.pi, math.pi),
    tx=st.floats(-50, 50),
    ty=st.floats(-50, 50),
    h=st.integers(96, 200),
    w=st.integers(96, 200),
)
def test_property_random_poses_noise_free(period, theta, tx, ty, h, w):
    if min(h, w) < 8 * period:  # the documented minimum: about 8 periods per side
        h = w = int(8 * period) + 1
    img = cosine_lattice((h, w), period, theta, (tx, ty))
    try:
        m = phasepose.measure(img, PeriodicPattern(period_um=period, profile="cosine"))
    except PatternNotFoundError as err:
        # A period commensurate with the pixel grid along its axes (4 px at theta 0) aliases
        # harmonics onto the carriers; where the bound of their bias exceeds 0.01 period the
        # position cannot be vouched for, and the refusal says so (docs/method.md,
        # "Commensurate periods"). Only there: any other refusal fails.
        carriers = carrier_matrix(2 * math.pi / period, theta)
        assert "commensurate" in str(err) and commensurate(carriers, (h, w)), err
        return
    e, a = lattice_error_px(m, period, theta, (tx, ty), 1.0)
    assert e <= 1e-5
    assert a <= 1e-7


def test_harmonic_dots_noise_free():
    # Sharper dots (a third harmonic): the harmonics are modelled, so still exact.
    img = cosine_lattice((256, 256), 9.3, 0.3, (1.7, -2.2), harmonics=True)
    m = phasepose.measure(img, PeriodicPattern(period_um=9.3))
    e, a = lattice_error_px(m, 9.3, 0.3, (1.7, -2.2), 1.0)
    assert e <= 1e-5 and a <= 1e-7


def test_float32_float64_and_integer_inputs_agree():
    img = cosine_lattice((192, 160), 7.1, -0.2, (0.3, 0.9))
    pat = PeriodicPattern(period_um=7.1, profile="cosine")
    m64 = phasepose.measure(img, pat)
    m32 = phasepose.measure(img.astype(np.float32), pat)
    assert abs(m64.x_um - m32.x_um) < 1e-6 and abs(m64.y_um - m32.y_um) < 1e-6
    assert abs(m64.theta_rad - m32.theta_rad) < 1e-8
    m16 = phasepose.measure(np.round(img * 100).astype(np.uint16), pat)
    # quantisation to 1/100 of a grey level: a noise of 0.003 over 100 contrast
    assert abs(m16.x_um - m64.x_um) < 1e-4


def test_roi_and_mask_keep_the_full_image_frame():
    period = 8.0
    t = (1.2, -0.4)
    img = cosine_lattice((256, 300), period, 0.15, t)
    pat = PeriodicPattern(period_um=period, profile="cosine")
    m_roi = phasepose.measure(img, pat, roi=(40, 200, 60, 260))
    e, _ = lattice_error_px(m_roi, period, 0.15, t, 1.0)
    assert e < 1e-5
    mask = np.zeros(img.shape, bool)
    mask[100:140, 50:250] = True  # e.g. a scratch
    img_bad = img.copy()
    img_bad[mask] = 1e4
    m_mask = phasepose.measure(img_bad, pat, mask=mask)
    e, _ = lattice_error_px(m_mask, period, 0.15, t, 1.0)
    assert e < 1e-5


def test_uint8_saturated_pixels_are_ignored_but_mostly_saturated_refused():
    img = cosine_lattice((200, 200), 9.0, 0.1, (0.0, 0.0), contrast=200, background=20)
    pat = PeriodicPattern(period_um=9.0, profile="cosine")
    clipped = np.clip(np.round(img + 60), 0, 255).astype(np.uint8)  # dot tops clip at 255
    assert (clipped == 255).mean() > 0.001
    m = phasepose.measure(clipped, pat)
    e, _ = lattice_error_px(m, 9.0, 0.1, (0.0, 0.0), 1.0)
    assert e < 1e-3  # quantisation noise: sigma_x ~ 3e-5 px here
    burnt = np.clip(np.round(img * 4), 0, 255).astype(np.uint8)
    with pytest.raises(PatternNotFoundError, match="saturated"):
        phasepose.measure(burnt, pat)


# ---- failures: never a silent wrong pose -------------------------------------------------

PAT = PeriodicPattern(period_um=9.0)


@pytest.mark.parametrize("value, dtype", [(7, np.uint8), (0, np.uint16), (-3, np.int16), (1000, np.int32),
                                          (2.5, np.float32), (0.0, np.float64)])
def test_constant_image(value, dtype):
    with pytest.raises(PatternNotFoundError, match="constant"):
        phasepose.measure(np.full((128, 128), value, dtype), PAT)


def test_nearly_constant_unsigned_image_is_not_called_constant():
    # one pixel below the rest: not constant (the sum test must not round it away)
    img = np.full((128, 128), 200, np.uint16)
    img[5, 7] = 199
    with pytest.raises(PatternNotFoundError) as err:
        phasepose.measure(img, PAT)
    assert "constant" not in str(err.value)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.int32])
def test_integer_sum_is_exact(dtype):
    # the fast sum of the prepared image's mean must equal the exact integer sum, on whole
    # images and on roi views (rows with a stride), up to the dtype's extremes
    import sys

    prep = sys.modules["phasepose._pipeline"]
    info = np.iinfo(dtype)
    rng = np.random.default_rng(3)
    img = rng.integers(info.min, int(info.max) + 1, size=(301, 517), dtype=dtype)
    img[0, :] = info.max
    for region in (img, img[3:290, 11:500], img[::2, 5:]):
        lo, hi = region.min(), region.max()
        assert prep._integer_sum(region, lo, hi) == int(region.sum(dtype=np.int64))


def test_pure_noise_false_alarm_rate():
    # 200 white-noise images at the default false-alarm probability 1e-6: none may pass.
    rng = np.random.default_rng(1)
    passed = 0
    for _ in range(200):
        try:
            phasepose.measure(rng.normal(100, 10, (128, 128)), PAT)
            passed += 1
        except PatternNotFoundError:
            pass
    assert passed == 0


def test_non_periodic_images():
    rng = np.random.default_rng(2)
    # smooth random texture (strong low frequencies, no lattice)
    from scipy.ndimage import gaussian_filter

    blobs = gaussian_filter(rng.normal(size=(256, 256)), 3.0) * 1000 + 100
    with pytest.raises(PatternNotFoundError):
        phasepose.measure(blobs, PAT)
    # a one-directional grating: a carrier with no 90-degree partner
    xx = np.arange(256)[None, :] * np.ones((256, 1))
    grating = 100 + 50 * np.cos(2 * np.pi * xx / 8.0)
    with pytest.raises(PatternNotFoundError, match="partner"):
        phasepose.measure(grating, PAT)


def test_lattice_outside_period_range():
    img = cosine_lattice((256, 256), 10.0, 0.0, (0, 0))
    with pytest.raises(PatternNotFoundError):
        phasepose.measure(img, PAT, period_range_px=(3.0, 6.0))


@pytest.mark.parametrize("shape, period_range, searched", [
    ((256, 256), (20.0, 21.0), (20.0, 21.0)),
    ((512, 512), (40.0, 50.0), (40.0, 50.0)),
    ((256, 256), (40.0, 50.0), (40.0, 256 / 6)),  # longer periods fit fewer than 6 times
])
def test_no_peak_message_names_the_strongest_peak_within_the_searched_periods(shape, period_range, searched):
    # White noise in a narrow band of periods: the strongest bin often lies at the band's
    # edge, where its sub-bin refinement leaves the band. The message must name a period
    # inside the periods searched, and those periods.
    checked = 0
    for seed in range(12):
        with pytest.raises(PatternNotFoundError) as err:
            phasepose.measure(np.random.default_rng(seed).normal(100, 5, shape), PAT, period_range_px=period_range)
        msg = str(err.value)
        if msg.startswith("a lattice of period"):
            continue  # noise beyond the view's limit that looks like a coarse lattice: another message
        checked += 1
        assert f"no significant lattice peak at periods {searched[0]:.4g}-{searched[1]:.4g} px" in msg
        strongest = float(msg.split("the strongest, at ")[1].split(" px")[0])
        assert searched[0] - 0.005 <= strongest <= searched[1] + 0.005, msg  # to the 2 decimals printed
    assert checked >= 8


def test_too_few_periods_in_view():
    img = cosine_lattice((64, 64), 20.0, 0.1, (0, 0))  # 3.2 periods across
    with pytest.raises(PatternNotFoundError, match="periods"):
        phasepose.measure(img, PAT)


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((3, 64, 64)), "2-D"),
        (np.zeros((64, 64, 3)), "colour"),
        (np.zeros(64), "2-D"),
        (np.zeros((8, 8)), "too small"),
        (np.full((64, 64), np.nan), "NaN"),
        (np.array([["a"] * 64] * 64), "numeric"),
    ],
)
def test_bad_images_raise_value_error(bad, match):
    with pytest.raises(ValueError, match=match):
        phasepose.measure(bad, PAT)


def test_bad_options_raise_value_error():
    img = cosine_lattice((64, 64), 8.0, 0.0, (0, 0))
    with pytest.raises(ValueError, match="roi"):
        phasepose.measure(img, PAT, roi=(0, 100, 0, 10))
    with pytest.raises(ValueError, match="mask"):
        phasepose.measure(img, PAT, mask=np.zeros((10, 10), bool))
    with pytest.raises(ValueError, match="pattern"):
        phasepose.measure(img, "pattern.json")
    with pytest.raises(ValueError, match="weighting"):
        phasepose.measure(img, PAT, weighting="best")


def test_detection_and_miss_rates_at_low_contrast():
    # Amplitude SNR of a carrier ~ a sqrt(N/2) / sigma. With min_snr = 8 (default), a
    # lattice at expected SNR 20 is always found, one at SNR 2 never is (the FFT test
    # may pass it, the amplitude test must not).
    rng = np.random.default_rng(3)
    n_pix = 128 * 128
    sigma = 10.0

    def trials(snr, n=40):
        found = 0
        a = snr * sigma / math.sqrt(n_pix / 2)  # carrier amplitude for that SNR
        for k in range(n):
            img = cosine_lattice((128, 128), 7.3, 0.2, (k * 0.1, 0.0), contrast=4 * a, background=100.0)
            img = img + rng.normal(0, sigma, img.shape)
            try:
                phasepose.measure(img, PeriodicPattern(period_um=7.3, profile="cosine"))
                found += 1
            except PatternNotFoundError:
                pass
        return found

    assert trials(20.0) == 40
    assert trials(2.0) == 0


@pytest.mark.slow
def test_reported_uncertainty_matches_scatter_white_noise():
    # 400 trials: the empirical std is known to ~3.5 %, so +-20 % is a >5-sigma margin.
    rng = np.random.default_rng(4)
    period, theta, t = 7.37, 0.137, (1.1, -0.7)
    base = cosine_lattice((96, 96), period, theta, t, contrast=80.0, background=60.0)
    pat = PeriodicPattern(period_um=period, profile="cosine")
    res, sig = [], []
    for _ in range(400):
        m = phasepose.measure(base + rng.normal(0, 8.0, base.shape), pat)
        res.append([m.x_um, m.y_um, m.theta_rad])
        sig.append([m.sigma_x_um, m.sigma_y_um, m.sigma_theta_rad])
    ratio = np.mean(sig, axis=0) / np.std(res, axis=0, ddof=1)
    assert np.all(np.abs(ratio - 1) < 0.2), ratio


def test_blas_thread_setting_does_not_change_the_result(monkeypatch):
    # measure() limits the BLAS threads (phasepose._threads); the result must not depend on it
    import phasepose._threads as threads

    yy, xx = np.mgrid[:160, :176] - np.array([79.5, 87.5])[:, None, None]
    img = (1 + np.cos(2 * np.pi * (xx - 1.3) / 9.0)) * (1 + np.cos(2 * np.pi * (yy + 0.4) / 9.0))
    pat = phasepose.PeriodicPattern(period_um=9.0, profile="cosine")
    a = phasepose.measure(img, pat)
    monkeypatch.setattr(threads, "BLAS_THREADS", None)
    b = phasepose.measure(img, pat)
    monkeypatch.setattr(threads, "BLAS_THREADS", 2)
    c = phasepose.measure(img, pat)
    for m in (b, c):
        # float32 products summed in another order: ~1e-7 px at most (conventions: 1e-6 px)
        assert abs(m.x_um - a.x_um) < 1e-6 and abs(m.y_um - a.y_um) < 1e-6


def test_pass_threads_do_not_change_the_result(monkeypatch):
    # the passes over the pixels are shared by rows between threads (phasepose._threads);
    # each row is computed as in one thread, so the fits must agree to float32 rounding
    import phasepose._threads as threads

    rng = np.random.default_rng(11)
    yy, xx = np.mgrid[:720, :800] - np.array([359.5, 399.5])[:, None, None]
    c, s = np.cos(0.21), np.sin(0.21)
    u, v = c * xx + s * yy - 2.3, -s * xx + c * yy + 1.1
    img = 100 * (1 + 0.8 * np.cos(2 * np.pi * u / 11.0)) * (1 + 0.8 * np.cos(2 * np.pi * v / 11.0))
    img = rng.poisson(img).astype(np.uint16)
    pat = phasepose.PeriodicPattern(period_um=11.0, profile="cosine")
    monkeypatch.setattr(threads, "PASS_THREADS", 1)
    a = phasepose.measure(img, pat)
    monkeypatch.setattr(threads, "PASS_THREADS", 3)
    b = phasepose.measure(img, pat)
    assert 720 * 800 // threads._MIN_PIXELS_PER_THREAD >= 2  # the field pass is shared
    for name in ("x_um", "y_um", "theta_rad", "pixel_size_um", "sigma_x_um"):
        assert abs(getattr(a, name) - getattr(b, name)) <= 1e-9 * max(1.0, abs(getattr(a, name))), name


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="needs os.fork")
def test_pass_threads_work_in_a_forked_child():
    # a child forked after the pass threads ran has none of them: it must make its own pool
    # (an inherited pool would wait forever for threads that do not exist)
    import multiprocessing as mp

    import phasepose._threads as threads

    out = []
    threads.split_rows(lambda r0, r1: out.append((r0, r1)), 4096, 1024)
    assert len(out) == min(threads.PASS_THREADS, 4096 * 1024 // threads._MIN_PIXELS_PER_THREAD)
    ctx = mp.get_context("fork")
    with ctx.Pool(1) as pool:
        res = pool.apply_async(_split_rows_parts, (4096, 1024))
        assert res.get(timeout=30) == len(out)


def _split_rows_parts(n_rows, row_size):
    import phasepose._threads as threads

    parts = []
    lock = __import__("threading").Lock()

    def work(r0, r1):
        with lock:
            parts.append((r0, r1))

    threads.split_rows(work, n_rows, row_size)
    return len(parts)


DATA = sample_data_dir()  # $PHASEPOSE_SAMPLE_DATA or ../shared/data


@pytest.mark.skipif(not (DATA / "megarena-12bit-9um.jpg").exists(), reason="the real sample image is absent (set PHASEPOSE_SAMPLE_DATA: see the README)")
@pytest.mark.parametrize("window", [(0, 0, 600, 700), (256, 0, 600, 700), (356, 524, 500, 500)])
def test_one_step_is_not_trusted_where_the_fit_contracts_slowly(window, monkeypatch):
    # Windows of the real image, whose distortion leaves a structured residual:
    # the iterations contract by ~0.4 per step, and the weighted one-step estimate that a
    # first step under 3 sigma used to be accepted as left 0.5-1.1 sigma of error there.
    # The estimate must agree with the fit iterated to convergence without the shortcut.
    cv2 = pytest.importorskip("cv2")
    import sys

    lattice_fit = sys.modules["phasepose._lattice.fit"]
    fit_periodic = sys.modules["phasepose._periodic"].fit_periodic
    r0, c0, h, w = window
    img = cv2.imread(str(DATA / "megarena-12bit-9um.jpg"), cv2.IMREAD_GRAYSCALE)[r0:r0 + h, c0:c0 + w]
    fit = fit_periodic(img)[0]
    monkeypatch.setattr(lattice_fit, "_ONE_STEP_LEFT", -1.0)  # never the shortcut
    ref = fit_periodic(img)[0]
    sigma = np.sqrt(np.diag(ref.cov))
    assert np.all(np.abs(fit.phi - ref.phi) < 0.1 * sigma[:2])
    assert abs(fit.theta - ref.theta) < 0.1 * sigma[2]
