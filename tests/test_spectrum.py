"""The carrier search's peak test: its threshold against closed forms and Monte Carlo, and
the rate at which white noise passes it against the stated false-alarm probability."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import binom

import phasepose._spectrum as spectrum
from phasepose import PatternNotFoundError
from phasepose._spectrum import find_carriers, peak_threshold

HANN_BINS = 2.6  # the noise bins per independent one that peak_threshold assumes


def test_threshold_closed_forms():
    # a known noise level (the median of very many bins): P(X > t) = exp(-t) per bin
    for n, p in ((1, 0.05), (10000, 0.05), (45000, 1e-6)):
        assert peak_threshold(n, 10**8, p) == pytest.approx(math.log(n / p), abs=1e-3)
    # the median of two independent bins is the smaller one (k = 1): P = 2 / (2 + t / ln 2)
    p = 0.05
    assert peak_threshold(1, 2 * HANN_BINS, p) == pytest.approx(math.log(2) * (2 / p - 2), rel=1e-9)
    # the union bound: n bins at p / n each
    assert peak_threshold(500, 300, 0.05) == pytest.approx(peak_threshold(1, 300, 1e-4), rel=1e-12)
    # fewer noise bins, a noisier level: a higher threshold
    assert peak_threshold(1000, 50, 0.01) > peak_threshold(1000, 500, 0.01) > math.log(1000 / 0.01)
    with pytest.raises(ValueError, match="false_alarm"):
        peak_threshold(10, 100, 0.0)


def test_threshold_against_monte_carlo_of_independent_bins():
    # One exponential bin against the k-th smallest of m = 40 others (k = 20, the order
    # statistic the formula takes for the median): 40000 draws at p = 0.05 expect 2000
    # exceedances, standard deviation 44; the 99.9 % binomial interval is 1858-2145.
    rng = np.random.default_rng(4)
    m, trials, p = 40, 40000, 0.05
    t = peak_threshold(1, m * HANN_BINS, p)
    noise = np.partition(rng.exponential(size=(trials, m)), m // 2 - 1, axis=1)[:, m // 2 - 1] / math.log(2)
    count = int(np.count_nonzero(rng.exponential(size=trials) > t * noise))
    lo, hi = binom.interval(0.999, trials, p)
    assert lo <= count <= hi, (count, lo, hi)


def _peak_test_passes(monkeypatch, image, false_alarm):
    """Whether any of the carrier search's peak tests passes on ``image``."""
    passed = []
    search = spectrum._search

    def spy(*args, **kwargs):
        try:
            out = search(*args, **kwargs)
        except PatternNotFoundError as err:
            passed.append("no significant lattice peak" not in str(err))
            raise
        passed.append(True)
        return out

    monkeypatch.setattr(spectrum, "_search", spy)
    try:
        find_carriers(image, None, false_alarm=false_alarm)
    except PatternNotFoundError:
        pass
    return any(passed)


def test_white_noise_passes_the_peak_test_at_the_stated_rate(monkeypatch):
    # 200 white-noise images per size at false_alarm = 0.05 expect 10 passes (the union
    # bound over the bins makes the rate at most that, and close to it: 0.047 over 3000
    # images of 256 px; these seeds give 6, 6, 6 and 8). The 99.9 % binomial interval of 200
    # trials at 0.05 is 2-21, that of the 800 together 21-62. The 128-384 px images are
    # searched once, the 640 px ones twice (a 300 px crop, then the whole image), the two
    # tests sharing the probability. A threshold that counted the bins of the peak's ring
    # instead of the band's let 27, 28, 31 and 45 of these images pass.
    p, trials = 0.05, 200
    total = 0
    for size in (128, 256, 384, 640):
        rng = np.random.default_rng(size)
        count = sum(_peak_test_passes(monkeypatch, rng.normal(0, 1, (size, size)).astype(np.float32), p)
                    for _ in range(trials))
        lo, hi = binom.interval(0.999, trials, p)
        assert lo <= count <= hi, (size, count, lo, hi)
        total += count
    lo, hi = binom.interval(0.999, 4 * trials, p)
    assert lo <= total <= hi, (total, lo, hi)
