"""Carrier search: find the two fundamental spatial frequencies of a square lattice.

A Hann-windowed real FFT of (a central crop of) the image gives the power spectrum; the
strongest peak in the allowed band of periods, its 90-degree partner, and a check that no
lower-order lattice explains them give the carriers to a fraction of a bin, the starting
point of the least-squares fit (:func:`phasepose._pipeline.fit_crop`).

Significance: the power of a white-noise spectrum bin is exponentially distributed, and the
search takes the largest of the ``N`` bins of the band. The mean is estimated locally, as
the median over the ring of frequencies around the peak divided by ``ln 2``, so that a
broadband, non-periodic image (whose low frequencies are strong in every direction) is not
taken for a lattice. The threshold (:func:`peak_threshold`) is the power ratio that the
largest of the ``N`` bins exceeds with probability ``p``, the estimated mean's own scatter
included.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.fft as sfft
from scipy.optimize import brentq
from scipy.special import gammaln

from ._errors import PatternNotFoundError
from ._geometry import reduce_quarter_turn

__all__ = [
    "DEFAULT_FALSE_ALARM",
    "DEFAULT_PERIOD_RANGE",
    "FEW_PERIODS",
    "FFT_WORKERS",
    "FIRST_CROP_PERIOD_PX",
    "WIDE_SEARCH_PERIODS",
    "WIDE_SEARCH_SHARE",
    "CarrierEstimate",
    "find_carriers",
    "hann_window",
    "peak_threshold",
    "set_fft_workers",
]

#: Threads of the carrier-search FFT (-1: all cores). One: the crops searched (at most
#: 512 px) are too small for a second thread to repay its start-up.
FFT_WORKERS = 1


def set_fft_workers(n: int) -> None:
    """Set :data:`FFT_WORKERS`, the threads of the carrier-search FFT.

    Parameters
    ----------
    n : int
        A positive thread count, or -1 for all cores (as ``scipy.fft`` takes it).
    """
    global FFT_WORKERS
    if int(n) != -1 and int(n) < 1:
        raise ValueError(f"the FFT thread count must be positive or -1 (got {n})")
    FFT_WORKERS = int(n)

#: Default probability that pure white noise passes the peak test.
DEFAULT_FALSE_ALARM = 1e-6
#: Default accepted lattice periods, px.
DEFAULT_PERIOD_RANGE = (3.0, 60.0)
#: The first search's crop holds ``min_periods`` periods of the periods up to this, px (or of
#: the longest period searched, if shorter): a small FFT for the usual lattices.
FIRST_CROP_PERIOD_PX = 50.0
#: Periods of the longest period searched that the second search's crop holds
#: (:func:`find_carriers`): there even a coded target's peak stands far out of the ring.
WIDE_SEARCH_PERIODS = 16.0
#: A lattice found with fewer periods than this in the first search's crop is searched
#: again on the wider crop, for a finer frequency estimate.
FEW_PERIODS = 8.0
#: Share of ``false_alarm`` given to the second search's peak test.
WIDE_SEARCH_SHARE = 1e-3
# The second search runs only where its crop is at least this much larger than the first's.
_WIDER = 1.25
# Smallest power of a partner or sub-harmonic peak relative to the strongest one.
_RELATIVE_POWER = 1e-2


@dataclass(frozen=True)
class CarrierEstimate:
    """Coarse lattice carriers.

    Attributes
    ----------
    kappa : float
        Wavenumber of the fundamentals, rad/px.
    theta : float
        Direction of the first carrier in (-pi/4, pi/4], rad.
    peak_snr : float
        Power of the weaker fundamental over the local mean noise power.
    threshold : float
        The power ratio the peaks had to exceed.
    """

    kappa: float
    theta: float
    peak_snr: float
    threshold: float


@lru_cache(maxsize=16)
def hann_window(n: int) -> np.ndarray:
    """Hann window over ``n`` samples, zero half a sample outside both ends.

    Parameters
    ----------
    n : int
        Samples.

    Returns
    -------
    numpy.ndarray of float64, shape (n,)
        Read-only (cached).
    """
    w = 0.5 - 0.5 * np.cos(2 * np.pi * (np.arange(n) + 0.5) / n)
    w.setflags(write=False)
    return w


def _hann(n: int) -> np.ndarray:
    return hann_window(n).astype(np.float32)


@lru_cache(maxsize=16)
def _frequency_grid(ch: int, cw: int):
    """Radial frequency (cycles/px) of the rfft2 bins, and the bins sorted by it."""
    fy = sfft.fftfreq(ch)[:, None]
    fx = sfft.rfftfreq(cw)[None, :]
    fr = np.hypot(fx, fy)
    order = np.argsort(fr, axis=None, kind="stable")
    return fy, fx, fr, order, fr.ravel()[order]


@lru_cache(maxsize=16)
def _bands(ch: int, cw: int, pmin: float, pmax: float, pmax_view: float):
    """The rfft2 bins of the allowed periods, and those of a lattice too coarse for the view
    (below the view's limit but above the user's; None when there are none)."""
    fr = _frequency_grid(ch, cw)[2]
    band = (fr >= 1.0 / pmax) & (fr <= 1.0 / pmin) & (fr >= 1.0 / max(pmax_view, 1e-9))
    coarse = (fr >= 1.0 / pmax) & (fr < 1.0 / pmax_view) if pmax > pmax_view else None
    band.setflags(write=False)
    if coarse is not None:
        coarse.setflags(write=False)
    return band, coarse


def _refine_peak(power: np.ndarray, r: int, c: int) -> tuple[float, float]:
    """Sub-bin peak position by parabolic interpolation of log power (Hann window)."""
    H, Wr = power.shape

    def parab(a, b, cc):
        la, lb, lc = np.log(a + 1e-30), np.log(b + 1e-30), np.log(cc + 1e-30)
        den = la - 2 * lb + lc
        return 0.0 if den >= 0 else 0.5 * (la - lc) / den

    dr = parab(power[(r - 1) % H, c], power[r, c], power[(r + 1) % H, c])
    if 0 < c < Wr - 1:
        dc = parab(power[r, c - 1], power[r, c], power[r, c + 1])
    else:
        dc = 0.0
    return r + float(np.clip(dr, -0.5, 0.5)), c + float(np.clip(dc, -0.5, 0.5))


# The Hann window correlates neighbouring bins, so the median of the ``n`` bins of a ring
# scatters like that of ``n / _HANN_BINS`` independent ones: over 600 white-noise crops of
# 128 and 256 px, var(median / ln 2) / mean^2 is 5.1-5.4 / n for rings of 960 and 8557 bins,
# where independent bins give 1 / (n ln^2 2) = 2.08 / n.
_HANN_BINS = 2.6


@lru_cache(maxsize=256)
def peak_threshold(n_search: int, n_noise: int, false_alarm: float) -> float:
    """The power ratio that the strongest of ``n_search`` white-noise bins exceeds with
    probability ``false_alarm``.

    The ratio is a bin's power over the noise level estimated as the median of the
    ``n_noise`` bins of a ring divided by ``ln 2``. For one bin ``X ~ Exp(mu)`` and the
    median ``M`` of ``m`` independent bins (their ``k = m / 2``-th smallest: by Renyi's
    representation, a sum of independent exponentials of means ``mu / m ... mu / (m - k + 1)``),

        P(X > t M / ln 2) = E exp(-s M / mu) = prod_{j<k} (m - j) / (m - j + s),  s = t / ln 2,

    a ratio of gamma functions; ``m`` is ``n_noise / 2.6``, the Hann window's correlation
    of neighbouring bins counted (:data:`_HANN_BINS`). As ``m`` grows it tends to ``exp(-t)``,
    the rate for a known noise level. The threshold sets ``n_search`` times that (the union
    bound over the bins searched) to ``false_alarm``: the rate is at most ``false_alarm``,
    and close to it, since so high a threshold is rarely exceeded by two neighbours at once.

    Parameters
    ----------
    n_search : int
        Bins over which the strongest is taken.
    n_noise : int
        Bins whose median gives the noise level.
    false_alarm : float
        Probability in (0, 1).

    Returns
    -------
    float
        The threshold on the power ratio (dimensionless).

    Examples
    --------
    >>> round(peak_threshold(10000, 10**7, 0.05), 2)  # a known noise level: ln(10000 / 0.05)
    12.21
    >>> peak_threshold(10000, 200, 0.05) > peak_threshold(10000, 2000, 0.05)  # fewer noise bins
    True
    """
    if not 0.0 < false_alarm < 1.0:
        raise ValueError(f"false_alarm must be in (0, 1) (got {false_alarm})")
    n = max(int(n_search), 1)
    m = max(float(n_noise), 1.0) / _HANN_BINS
    k = 0.5 * m
    base = gammaln(m + 1.0) - gammaln(m - k + 1.0)

    def excess(t: float) -> float:  # log of (n_search P(X > t M / ln 2) / false_alarm)
        s = t / math.log(2.0)
        return math.log(n) + base - gammaln(m + 1.0 + s) + gammaln(m - k + 1.0 + s) - math.log(false_alarm)

    if excess(0.0) <= 0.0:
        return 0.0
    hi = 2.0 * math.log(n / false_alarm)
    while excess(hi) > 0.0:
        hi *= 2.0
    return float(brentq(excess, 0.0, hi, xtol=1e-12, rtol=1e-12))


def find_carriers(
    image: np.ndarray,
    weights: np.ndarray | None,
    *,
    period_range_px: tuple[float, float] = DEFAULT_PERIOD_RANGE,
    min_periods: float = 6.0,
    max_crop: int = 512,
    wide_crop: int = 1024,
    false_alarm: float = DEFAULT_FALSE_ALARM,
    superlattice: int = 1,
    dot_fraction: float = 0.5,
) -> CarrierEstimate:
    """Locate the lattice's fundamental carriers.

    The search runs on a central crop holding ``min_periods`` periods of the periods up to
    :data:`FIRST_CROP_PERIOD_PX` (at most ``max_crop`` px a side). A lattice of long period
    has few periods there: its peak is then hardly sharper than the lattice's own broadband
    structure (the Hann window's main lobes and, on a coded target, the super-cell and
    missing-line spectra fill the ring of frequencies the noise level is taken from).
    So where that search finds no significant square lattice, or one with fewer than
    :data:`FEW_PERIODS` periods in the crop (a coarse frequency estimate for the fit), and
    the image is larger, the search is made again on a crop of :data:`WIDE_SEARCH_PERIODS`
    periods of the longest period searched (at most ``wide_crop`` px a side).

    Parameters
    ----------
    image : ndarray (H, W) float32
        The image (any offset).
    weights : ndarray or None
        0/1 weights; ignored pixels are set to the mean before the FFT.
    period_range_px : (min, max)
        Accepted lattice periods in pixels.
    min_periods : float
        Periods that must fit across the shorter side of the image.
    max_crop : int
        Largest side of the first search's central crop, px (the fit then refines on the
        whole image).
    wide_crop : int
        Largest side of the second search's crop, px.
    false_alarm : float
        Probability that white noise alone passes the peak test: the first search's test
        has ``(1 - WIDE_SEARCH_SHARE) false_alarm`` of it, the second's (which only runs
        where the first finds nothing) the rest.
    superlattice : int
        Period ratio of a known super-lattice (3 for the Megarena code's 3x3 super-cell):
        when the strongest peak is one of its harmonics ``k * m / superlattice``, the lattice
        fundamental ``k`` (which must then be strong too) is taken instead.
    dot_fraction : float
        Dot side over period (square dots), to tell a super-cell harmonic from the dots'
        own harmonic at ``superlattice`` times the peak frequency.

    Returns
    -------
    CarrierEstimate

    Raises
    ------
    PatternNotFoundError
        Constant image, no significant peak, no 90-degree partner, a lattice outside the
        period range, or too few periods in view.
    """
    H, W = image.shape
    pmin, pmax = period_range_px
    pmax_view = min(H, W) / min_periods
    # Crop big enough for min_periods of the largest period, at least 256 px (frequency
    # resolution for the fit's basin) and at most max_crop.
    need = min(max(256, int(math.ceil(min_periods * min(pmax, FIRST_CROP_PERIOD_PX, pmax_view)))), max_crop)
    wide = min(max(need, int(math.ceil(WIDE_SEARCH_PERIODS * min(pmax, pmax_view)))), wide_crop)
    can_widen = min(min(H, W), wide) >= _WIDER * min(min(H, W), need)
    first_alarm = false_alarm * (1.0 - WIDE_SEARCH_SHARE) if can_widen else false_alarm
    found = None
    try:
        found = _search(image, weights, need, period_range_px, min_periods, first_alarm, superlattice, dot_fraction)
        if not can_widen or found.periods_in_crop >= FEW_PERIODS:
            return found.estimate
    except _NoLattice as failed:
        if not can_widen:
            raise PatternNotFoundError(str(failed)) from None
    try:
        return _search(image, weights, wide, period_range_px, min_periods, false_alarm * WIDE_SEARCH_SHARE,
                       superlattice, dot_fraction).estimate
    except _NoLattice as failed:
        if found is not None:  # the first search's lattice, with fewer periods
            return found.estimate
        raise PatternNotFoundError(str(failed)) from None


class _NoLattice(PatternNotFoundError):
    """No significant square lattice in a search's crop (a larger crop may still find one)."""


@dataclass(frozen=True)
class _Found:
    """A search's carriers, and the periods of them that its crop holds."""

    estimate: CarrierEstimate
    periods_in_crop: float


def _search(image, weights, need: int, period_range_px, min_periods: float, false_alarm: float, superlattice: int,
            dot_fraction: float) -> _Found:
    """The carrier search on a central crop of about ``need`` px a side (:func:`find_carriers`)."""
    H, W = image.shape
    pmin, pmax = period_range_px
    pmax_view = min(H, W) / min_periods
    ch = min(H, need)
    cw = min(W, need)
    ch = sfft.next_fast_len(ch, real=True) if sfft.next_fast_len(ch, real=True) <= H else ch
    cw = sfft.next_fast_len(cw, real=True) if sfft.next_fast_len(cw, real=True) <= W else cw
    r0, c0 = (H - ch) // 2, (W - cw) // 2
    crop = np.array(image[r0:r0 + ch, c0:c0 + cw], dtype=np.float32)
    if weights is not None:
        wc = weights[r0:r0 + ch, c0:c0 + cw]
        n_ok = float(wc.sum())
        if n_ok < 0.25 * wc.size:
            raise PatternNotFoundError("too few unmasked pixels in the centre of the image to find the lattice")
        mean = float((crop * wc).sum(dtype=np.float64)) / n_ok
        crop = np.where(wc > 0, crop - mean, 0.0).astype(np.float32)
    else:
        crop -= np.float32(crop.mean(dtype=np.float64))
    if not np.any(crop):
        raise PatternNotFoundError("the image is constant: no lattice to measure")
    crop *= _hann(ch)[:, None]
    crop *= _hann(cw)[None, :]
    spec = sfft.rfft2(crop, workers=FFT_WORKERS)
    power = (spec.real**2 + spec.imag**2).astype(np.float64)
    fy, fx, fr, order, fr_sorted = _frequency_grid(ch, cw)
    power_flat = power.ravel()
    f_lo = max(1.0 / pmax, 1.0 / max(pmax_view, 1e-9))
    f_hi = 1.0 / pmin
    band, coarse = _bands(ch, cw, float(pmin), float(pmax), float(pmax_view))
    if not band.any():
        raise PatternNotFoundError(
            f"image {H}x{W} is too small for periods {pmin}-{pmax} px (need {min_periods} periods per side)"
        )
    pw = np.where(band, power, 0.0)
    r, c = np.unravel_index(int(np.argmax(pw)), pw.shape)

    def ring_range(f0: float) -> tuple[int, int]:
        lo = np.searchsorted(fr_sorted, max(0.8 * f0, f_lo), side="left")
        hi = np.searchsorted(fr_sorted, min(1.25 * f0, f_hi), side="right")
        return int(lo), int(hi)

    noise_at = {}  # the rings' noise levels and bin counts, by frequency: the partner's ring is often the peak's

    def local_noise(f0: float) -> tuple[float, int]:
        # median of an exponential distribution is ln 2 times its mean
        if f0 in noise_at:
            return noise_at[f0]
        lo, hi = ring_range(f0)
        if hi - lo < 16:
            lo, hi = ring_range(1.0 / pmax)[0], ring_range(1.0 / pmin)[1]
        noise_at[f0] = float(np.median(power_flat[order[lo:hi]])) / math.log(2.0), hi - lo
        return noise_at[f0]

    def lattice_from(rr: float, cc: float):
        fyy = fy[int(round(rr)) % ch, 0] + (rr - round(rr)) / ch
        fxx = cc / cw
        return fxx, fyy

    rr, cc = first = _refine_peak(power, r, c)  # usually found again below, as a fundamental
    f1x, f1y = lattice_from(rr, cc)
    f0 = math.hypot(f1x, f1y)
    noise, n_ring = local_noise(f0)
    # the strongest of the band's bins must stand out of the noise of its ring
    thr1 = peak_threshold(int(np.count_nonzero(band)), n_ring, false_alarm)
    snr1 = power[r, c] / noise
    def power_at(fxx: float, fyy: float) -> tuple[float, int, int]:
        # rfft half plane: use the conjugate for negative x frequencies
        if fxx < 0:
            fxx, fyy = -fxx, -fyy
        cc_ = int(round(fxx * cw))
        rr_ = int(round(fyy * ch)) % ch
        best, br, bc = 0.0, rr_, cc_
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                r_, c_ = (rr_ + dr) % ch, cc_ + dc
                if 0 <= c_ < power.shape[1] and power[r_, c_] > best:
                    best, br, bc = power[r_, c_], r_, c_
        return best, br, bc

    def pair_power(rr: int, cc: int) -> float:
        # the weaker of a bin's power and its 90-degree partner's: a square lattice has both
        fxx, fyy = lattice_from(rr, cc)
        return min(float(power[rr, cc]), power_at(-fyy, fxx)[0])

    if coarse is not None and coarse.any():
        pc = np.where(coarse, power, 0.0)
        rc, cc2 = np.unravel_index(int(np.argmax(pc)), pc.shape)
        # A lattice too coarse for the view outweighs its own harmonics in the band, in both
        # of its fundamentals. On a coded target a single coarse bin can outweigh the
        # band's strongest (the code's line structure, under heavy blur) without a partner
        # at 90 degrees: that is no lattice, and the band's lattice is searched as usual.
        if (pc[rc, cc2] / local_noise(fr[rc, cc2])[0] > thr1 and pc[rc, cc2] > power[r, c]
                and pair_power(rc, cc2) > pair_power(r, c)):
            period = 1.0 / fr[rc, cc2]
            raise PatternNotFoundError(
                f"a lattice of period ~{period:.1f} px has fewer than {min_periods} periods across "
                f"the {min(H, W)}-px side; use a larger field of view"
            )
    if snr1 < thr1:
        # The periods searched: the user's range, cut where fewer than min_periods fit in view.
        p_hi = min(pmax, pmax_view)
        # the refined peak may lie up to half a bin outside them: then name the bin's own period
        p_peak = 1 / f0 if pmin <= 1 / f0 <= p_hi else 1 / fr[r, c]
        cut = (f"; longer periods fit fewer than {min_periods:g} times across the {min(H, W)}-px side"
               if pmax > pmax_view else "")
        raise _NoLattice(
            f"no significant lattice peak at periods {pmin:.4g}-{p_hi:.4g} px (the strongest, at {p_peak:.2f} px, "
            f"has power ratio {snr1:.1f}, threshold {thr1:.1f}){cut}; check focus, contrast and "
            f"period_range_px={tuple(period_range_px)}"
        )

    thr2 = math.log(9 / false_alarm)
    # The strongest peak is a fundamental: for square (or round) dots the harmonic
    # coefficients obey |c(1,1)/c(1,0)| = |c(1,0)/c(0,0)| <= 1 and |c(2,0)| <= |c(1,0)|, and
    # optics only attenuate higher frequencies more. (Coded targets put broadband power at
    # sub-harmonic frequencies, so a search for "finer" lattices there is unsafe.)
    fx1, fy1 = f1x, f1y
    if superlattice > 1:
        # Try the super-cell harmonics m/s of the true fundamental: m = 1 .. s-1. The finest
        # candidate that holds a strong 90-degree pair (10 % of the peak power) wins.
        # If the peak is itself the dot fundamental, the power at s times its frequency is
        # the dots' harmonic s: (sinc(s pi d/P) / sinc(pi d/P))^2 of it (1/9 for s = 3 and
        # d = P/2, less after the optics), so the candidate must beat twice that (and 0.3).
        pk = power[r, c]

        def sinc(x):
            return 1.0 if x == 0 else math.sin(x) / x

        for m in range(1, superlattice):
            scale = superlattice / m
            cx, cy = f1x * scale, f1y * scale
            if math.hypot(cx, cy) > 1.0 / pmin:
                continue
            need = 0.1
            if m == 1:
                own = (sinc(scale * math.pi * dot_fraction) / sinc(math.pi * dot_fraction)) ** 2
                need = max(0.3, 2.0 * own)
            pa, _, _ = power_at(cx, cy)
            pb, _, _ = power_at(-cy, cx)
            if pa > need * pk and pb > need * pk:
                fx1, fy1 = cx, cy
                break
    pw1, r1, c1 = power_at(fx1, fy1)
    pw2, r2, c2 = power_at(-fy1, fx1)
    noise = local_noise(math.hypot(fx1, fy1))[0]
    snr2 = pw2 / noise
    if snr2 < thr2 or pw2 < _RELATIVE_POWER * pw1:
        raise _NoLattice(
            f"a peak at period {1 / math.hypot(fx1, fy1):.2f} px has no 90-degree partner (power ratio "
            f"{snr2:.1f} < {thr2:.1f}): the image is not a square lattice"
        )
    # Refine both fundamentals and average them into one rotation and scale.
    a_r, a_c = first if (r1, c1) == (r, c) else _refine_peak(power, r1, c1)
    b_r, b_c = _refine_peak(power, r2, c2)
    ax, ay = lattice_from(a_r, a_c)
    bx, by = lattice_from(b_r, b_c)
    # Orient both as k1 and k2 = R90 k1 (choose signs), then average.
    k1 = np.array([ax, ay])
    if np.dot(k1, [fx1, fy1]) < 0:
        k1 = -k1
    k2 = np.array([bx, by])
    if np.dot(k2, [-fy1, fx1]) < 0:
        k2 = -k2
    # k2 rotated back by -90 degrees should equal k1
    k = 0.5 * (k1 + np.array([k2[1], -k2[0]]))
    theta = math.atan2(k[1], k[0])
    theta, _ = reduce_quarter_turn(theta)  # the lattice's 90-degree symmetry
    kappa = 2 * math.pi * float(np.hypot(*k))
    period = 2 * math.pi / kappa
    # Found from bins inside the band, the refined peaks may lie up to half a bin outside it
    # (a lattice at the range's very end): a relative frequency error of 0.5 period / side.
    slack = 0.5 * period / min(ch, cw)
    if not (pmin * (1.0 - slack) <= period <= pmax * (1.0 + slack)):
        raise _NoLattice(f"lattice period {period:.2f} px is outside period_range_px={tuple(period_range_px)}")
    return _Found(CarrierEstimate(kappa=kappa, theta=theta, peak_snr=float(min(snr1, snr2)), threshold=thr1),
                  min(ch, cw) / period)
