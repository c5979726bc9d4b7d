"""Resampling an image at the source positions of a smooth map, fast and at exact positions.

The kernel (``docs/lens.md``, "Resampling") works in two steps, each a fixed filter or an
interpolation in floating point, so the cost is a few passes over the image:

1. upsampling by two in each axis: the raw samples stay, the samples halfway between are a
   12-tap symmetric FIR designed by least squares to pass 0 to 2.1 rad/px within 1.5e-3;
2. a cubic B-spline on the doubled grid at the exact positions, read as four bilinear
   interpolations (``cv2.remap`` with float maps, which interpolates in floating point)
   at positions and with weights that depend only on the map. Its moments up to the
   third do not depend on the sub-pixel position, so its phase error at a frequency
   ``theta`` (rad per doubled-grid sample) is of order ``theta^5``, and its gain (``(2 +
   cos theta) / 3`` to fourth order) is the same at every position: it flattens the
   higher frequencies, it does not move them. Bilinear interpolation alone has a phase
   error ``-(theta^3 / 6) f (1 - f)(1 - 2 f)`` at the fraction ``f`` between samples,
   which a map whose fractions do not sweep the whole cell (a thin prism, a lens near its
   centre) does not average out: it moves the pose.

What depends only on the map (the fetch positions and weights, the valid pixels, the
distribution of the sub-pixel positions for the noise gain) is made once in
:class:`Resampler` and reused for every frame resampled through it. The kernel is
separable; its weights over the raw pixels along one axis are :func:`kernel_weights`.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = [
    "HALF_TAPS",
    "REACH",
    "Resampler",
    "half_pixel_filter",
    "kernel_weights",
    "spline_weights",
    "upsample2",
]

#: Half the length of the half-pixel filter: it reads the raw pixels ``n - 5 .. n + 6``.
HALF_TAPS = 6
#: The raw pixels below and above the floor ``n`` of a source position that the kernel
#: reads: the spline reads the doubled grid from ``2n - 1`` to ``2n + 3``, the half-pixel
#: filter 5 pixels below and 6 above.
REACH = (HALF_TAPS, HALF_TAPS + 1)
# The band (rad/px) over which the half-pixel filter is fitted: the lattice frequencies the
# fit uses (up to the third harmonic at 9 px per period, 2.1 rad/px). 12 taps hold it to
# 1.5e-3 up to 2.1 rad/px; beyond the band the filter rolls off.
_BAND = 2.2
# Bins per axis of the histogram of sub-pixel positions that the noise gain averages over:
# |H|^2 varies by < 1e-3 across a bin of 1/64 px.
_GAIN_BINS = 64


def half_pixel_filter(half: int = HALF_TAPS, band: float = _BAND) -> np.ndarray:
    """The taps ``h[t]``, ``t = -half + 1 .. half``, of the symmetric FIR whose output at ``n``
    is the band-limited image at ``n + 1/2``.

    Least squares of its frequency response against 1 over ``[0, band]`` rad/px (the
    response is real: the filter is symmetric about ``1/2``).

    Parameters
    ----------
    half : int
        Half the number of taps.
    band : float
        Upper end of the band fitted, rad/px.

    Returns
    -------
    numpy.ndarray (2 half,)
        The taps (their sum, the response at zero frequency, is 1 within 1e-3).
    """
    om = np.linspace(0.0, band, 400)
    k = np.arange(1, half + 1) - 0.5
    A = 2.0 * np.cos(np.outer(om, k))
    c, *_ = np.linalg.lstsq(A, np.ones_like(om), rcond=None)
    return np.concatenate([c[::-1], c])


def spline_weights(f):
    """The cubic B-spline's weights of the samples ``k - 1 .. k + 2`` at ``k + f``.

    Parameters
    ----------
    f : array_like
        Fractions in [0, 1), in samples.

    Returns
    -------
    numpy.ndarray (..., 4)
        Non-negative weights summing to 1.
    """
    f = np.asarray(f, float)
    g = 1.0 - f
    return np.stack([g**3 / 6.0, 2.0 / 3.0 - f**2 + f**3 / 2.0, 2.0 / 3.0 - g**2 + g**3 / 2.0, f**3 / 6.0], axis=-1)


_H = half_pixel_filter()
_H32 = _H.astype(np.float32)
# taps of the kernel's 1-D weights, from the source's floor
_TAPS = np.arange(-REACH[0], REACH[1] + 1)


def upsample2(img: np.ndarray) -> np.ndarray:
    """The image on a grid of half the pixel spacing, ``(2H, 2W)`` float32: the sample at
    ``(2r + a, 2c + b)`` is the image at column ``c + b/2``, row ``r + a/2`` (the raw pixels at
    even positions, the half-pixel filter's outputs between; the borders replicated).

    Parameters
    ----------
    img : numpy.ndarray (H, W) float32

    Returns
    -------
    numpy.ndarray (2H, 2W) float32
    """
    H, W = img.shape
    U = np.empty((H, 2, 2 * W), np.float32)
    a = HALF_TAPS - 1  # the anchor: the half-pixel filter reads n - 5 .. n + 6
    ix = cv2.filter2D(img, -1, _H32[None, :], anchor=(a, 0), borderType=cv2.BORDER_REPLICATE)
    iy = cv2.filter2D(img, -1, _H32[:, None], anchor=(0, a), borderType=cv2.BORDER_REPLICATE)
    ixy = cv2.filter2D(ix, -1, _H32[:, None], anchor=(0, a), borderType=cv2.BORDER_REPLICATE)
    # even rows: a raw row and its half-pixel samples interleaved; odd rows: the same half a
    # pixel down
    for a, pair in ((0, [img, ix]), (1, [iy, ixy])):
        view = U[:, a, :].reshape(H, W, 2)
        out = cv2.merge(pair, dst=view)
        if not np.shares_memory(out, U):  # OpenCV made its own array instead of the strided view
            view[...] = out
    return U.reshape(2 * H, 2 * W)


def kernel_weights(s) -> np.ndarray:
    """The kernel's weights over the raw pixels ``n - 6 .. n + 7`` for source positions
    ``n + s`` along one axis.

    Parameters
    ----------
    s : array_like (N,)
        Sub-pixel positions in [0, 1), px.

    Returns
    -------
    numpy.ndarray (N, 14)
        Weights; each row sums to 1 within 1e-3 (the half-pixel filter's gain at zero
        frequency).
    """
    s = np.asarray(s, float).ravel()
    k = np.floor(2.0 * s).astype(int)  # the doubled-grid sample at or below 2 s: 0 or 1
    ws = spline_weights(2.0 * s - k)
    # a doubled-grid sample 2 m is the pixel m, 2 m + 1 the half-pixel filter's output at m
    # (pixels m - 5 .. m + 6)
    lo = REACH[0]
    P = np.zeros((len(s), len(_TAPS)))
    rows = np.arange(len(s))
    for q in range(4):
        j = k - 1 + q
        even = j % 2 == 0
        P[rows[even], j[even] // 2 + lo] += ws[even, q]
        m = (j[~even] - 1) // 2
        for t in range(2 * HALF_TAPS):
            P[rows[~even], m + t - (HALF_TAPS - 1) + lo] += ws[~even, q] * _H[t]
    return P


def _fetches(m2):
    """The two bilinear reads along one axis that make the cubic B-spline at the doubled-grid
    positions ``m2`` (float64): ``(weight, position)`` of the samples ``k - 1, k`` and of
    ``k + 1, k + 2`` (``k`` the floor), float32. The weights of :func:`spline_weights`,
    written out in float32 (1e-7 of a sample: the positions are float32 anyway)."""
    k = np.floor(m2)
    f = (m2 - k).astype(np.float32)
    g = 1.0 - f
    f2 = f * f
    w1 = (2.0 / 3.0) - f2 + 0.5 * f2 * f
    w3 = f2 * f * (1.0 / 6.0)
    ga = g * g * g * (1.0 / 6.0) + w1  # >= 1/6
    gb = 1.0 - ga
    k32 = k.astype(np.float32)
    return (ga, k32 + (w1 / ga - 1.0)), (gb, k32 + (w3 / gb + 1.0))


class Resampler:
    """Resampling through one map: its source positions, made once, for many images.

    Parameters
    ----------
    mx, my : numpy.ndarray (H, W)
        Source column and row (px, from the top-left pixel's centre) of every output pixel.
    """

    def __init__(self, mx, my):
        mx = np.asarray(mx, float)
        my = np.asarray(my, float)
        if mx.shape != my.shape or mx.ndim != 2:
            raise ValueError(f"the source maps must be two arrays of one 2-D shape (got {mx.shape}, {my.shape})")
        H, W = mx.shape
        self.shape = (H, W)
        self.maps = ((2.0 * mx).astype(np.float32), (2.0 * my).astype(np.float32))
        # the spline's four bilinear reads: their positions on the doubled grid and weights
        fx, fy = _fetches(2.0 * mx), _fetches(2.0 * my)
        self._reads = [(px, py, gx * gy) for gx, px in fx for gy, py in fy]
        # the floors of the positions the interpolation is given (float32), which the kernel
        # reads from n - 6 to n + 7 along each axis
        fx, fy = (np.floor(m * np.float32(0.5)) for m in self.maps)
        self.valid = (fx >= REACH[0]) & (fx <= W - 1 - REACH[1]) & (fy >= REACH[0]) & (fy <= H - 1 - REACH[1])
        self._floor = None  # the floors as maps, made when a mask first needs them
        # the joint distribution of the sub-pixel positions over the valid pixels, from every
        # other row and column (a smooth map: the same to ~1e-3), and the kernel's weights at
        # each bin's mean position along each axis
        sub = (slice(None, None, 2), slice(None, None, 2))
        v = self.valid[sub]
        half = [m[sub] * np.float32(0.5) for m in self.maps]
        sx, sy = ((h - np.floor(h))[v].astype(float) for h in half)
        bx, by = (np.minimum((s * _GAIN_BINS).astype(int), _GAIN_BINS - 1) for s in (sx, sy))
        hist = np.bincount(bx * _GAIN_BINS + by, minlength=_GAIN_BINS**2).reshape(_GAIN_BINS, _GAIN_BINS)
        self._hist = hist / max(hist.sum(), 1)
        self._weights = [kernel_weights(np.bincount(b, weights=s, minlength=_GAIN_BINS)
                                        / np.maximum(np.bincount(b, minlength=_GAIN_BINS), 1))
                         for b, s in ((bx, sx), (by, sy))]
        self._windows: dict = {}

    def resample(self, img32: np.ndarray) -> np.ndarray:
        """The image at the source positions, (H, W) float32."""
        if img32.shape != self.shape:
            raise ValueError(f"the image is {img32.shape}, the resampling maps {self.shape}")
        U = upsample2(np.ascontiguousarray(img32, np.float32))
        out = np.zeros(self.shape, np.float32)
        part = np.empty(self.shape, np.float32)
        for px, py, g in self._reads:
            cv2.remap(U, px, py, cv2.INTER_LINEAR, dst=part, borderMode=cv2.BORDER_REPLICATE)
            cv2.accumulateProduct(part, g, out)
        return out

    def touched(self, mask: np.ndarray) -> np.ndarray:
        """The output pixels whose kernel reads a True pixel of ``mask`` (H, W) bool."""
        # the mask grown by the kernel's reach (anchor: offsets -6 .. +7), read at the floors
        grown = cv2.dilate(mask.astype(np.uint8), np.ones((sum(REACH) + 1,) * 2, np.uint8),
                           anchor=(REACH[0], REACH[0]), borderType=cv2.BORDER_CONSTANT, borderValue=0)
        if self._floor is None:
            self._floor = tuple(np.floor(m * np.float32(0.5)) for m in self.maps)
        return cv2.remap(grown, *self._floor, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE) > 0

    def window(self, roi, max_trim: int = 16):
        """The largest window within ``roi`` (or the image) that shrinks by at most ``max_trim``
        px a side to leave out the invalid pixels near the edges (the kernel's reach outside
        the raw image): an roi costs the fit nothing, a mask makes it weighted. Returns
        ``(roi, still_invalid)``; made once per roi."""
        key = None if roi is None else tuple(int(v) for v in roi)
        hit = self._windows.get(key)
        if hit is None:
            hit = _valid_window(self.valid, key, max_trim)
            self._windows[key] = hit
        return hit

    def for_fit(self, img32, roi, masks=()):
        """The resampled image, the roi to fit and the output pixels to ignore (None: none).

        Parameters
        ----------
        img32 : numpy.ndarray (H, W) float32
            The raw image.
        roi : tuple or None
            ``(r0, r1, c0, c1)`` of the fit, px.
        masks : sequence of numpy.ndarray (H, W) bool or None
            Raw pixels to ignore: an output pixel is ignored when its kernel reads one.
        """
        out = self.resample(img32)
        roi, invalid_left = self.window(roi)
        bad = ~self.valid if invalid_left else None
        for m in masks:
            if m is not None:
                bad = self.touched(m) if bad is None else bad | self.touched(m)
        return out, roi, (bad if bad is not None and bad.any() else None)

    def transfer(self, omega) -> np.ndarray:
        """The mean over the output pixels of the kernel's gain ``|H(w)|`` at each frequency:
        what the fit of a resampled image finds for a component's amplitude, over the raw
        image's.

        Parameters
        ----------
        omega : numpy.ndarray (M, 2)
            Angular frequencies, rad/px.

        Returns
        -------
        numpy.ndarray (M,)
            The factors (1 at zero frequency; 0.9 to 1 over the band of the half-pixel filter).
        """
        hx, hy = self._responses(omega)
        return np.einsum("ab,am,bm->m", self._hist, np.abs(hx), np.abs(hy))

    def _responses(self, omega):
        omega = np.asarray(omega, float)
        wx, wy = self._weights
        return (wx @ np.exp(1j * np.outer(_TAPS, omega[:, 0])), wy @ np.exp(1j * np.outer(_TAPS, omega[:, 1])))

    def noise_gain(self, omega, info) -> float:
        """Variance of the pose from a resampled image over the fit's white-noise variance.

        Resampling at sub-pixel position ``s`` (weights ``w``, :func:`kernel_weights` per axis)
        turns white noise of variance ``sigma^2`` into noise of variance ``sigma^2 sum w^2``
        (what the fit's residual sees, taken as white) whose spectral density at the
        frequency ``w`` of a lattice component is ``sigma^2 |H_s(w)|^2``; the signal passes
        with ``H_s(w)`` too. So the variance of each component's phase is
        ``mean |H|^2 / mean sum w^2`` times what the fit reports, the means over the output
        pixels (here over the histogram of their sub-pixel positions); the pose's, the mean
        of those ratios weighted by each component's share of the position information.

        Parameters
        ----------
        omega : numpy.ndarray (M, 2)
            Angular frequencies of the fitted components, rad/px.
        info : numpy.ndarray (M,)
            Their position information (``a^2 |n|^2``).

        Returns
        -------
        float
            The factor.
        """
        wx, wy = self._weights
        hx, hy = (np.abs(h) ** 2 for h in self._responses(omega))  # (bins, M)
        P = self._hist  # (x bins, y bins)
        power = np.einsum("ab,am,bm->m", P, hx, hy)
        var = float(np.sum(wx**2, axis=1) @ P @ np.sum(wy**2, axis=1))
        ratios = power / var
        info = np.asarray(info, float)
        return float(np.sum(info * ratios) / np.sum(info))


def _valid_window(valid, roi, max_trim: int):
    H, W = valid.shape
    r0, r1, c0, c1 = (0, H, 0, W) if roi is None else roi
    lim = (r0 + max_trim, r1 - max_trim, c0 + max_trim, c1 - max_trim)
    while not valid[r0:r1, c0:c1].all():
        edges = [(~valid[r0, c0:c1]).sum() if r0 < lim[0] else -1, (~valid[r1 - 1, c0:c1]).sum() if r1 > lim[1] else -1,
                 (~valid[r0:r1, c0]).sum() if c0 < lim[2] else -1, (~valid[r0:r1, c1 - 1]).sum() if c1 > lim[3] else -1]
        k = int(np.argmax(edges))
        if edges[k] <= 0:
            break
        if k == 0:
            r0 += 1
        elif k == 1:
            r1 -= 1
        elif k == 2:
            c0 += 1
        else:
            c1 -= 1
    return (r0, r1, c0, c1), not valid[r0:r1, c0:c1].all()

