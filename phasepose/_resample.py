"""Resampling an image at the source positions of a smooth map, fast and at exact positions.

The kernel (``docs/lens.md``, "Resampling"): the image is first upsampled by two in each
axis with a fixed band-limited filter (the samples halfway between pixels are a 12-tap
symmetric FIR of the image, designed by least squares to pass 0 to 2.1 rad/px, two thirds
of Nyquist, within 1.5e-3), then read by bilinear interpolation at the exact positions (``cv2.remap`` with
float maps, which interpolates in floating point, not through a 1/32 px table). On the
doubled grid a lattice's frequencies are halved, where linear interpolation is accurate.
Both steps are fixed filters plus one interpolation, so the cost is a few passes over the
image; what depends only on the map (the maps, the valid pixels, the distribution of the
sub-pixel positions for the noise gain) is made once in :class:`Resampler` and reused for
every frame resampled through it.

The kernel is separable: along each axis the output at source position ``n + s`` is
``(1 - f) A + f B`` of two samples of the doubled grid, ``f = 2s`` or ``2s - 1``; its weights
over the raw pixels are :func:`kernel_weights`.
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
    "upsample2",
]

#: Half the length of the half-pixel filter: it reads the raw pixels ``n - 5 .. n + 6``.
HALF_TAPS = 6
#: The raw pixels below and above the floor of a source position that the kernel reads.
REACH = (HALF_TAPS - 1, HALF_TAPS)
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
    ix = cv2.filter2D(img, -1, _H32[None, :], anchor=(REACH[0], 0), borderType=cv2.BORDER_REPLICATE)
    iy = cv2.filter2D(img, -1, _H32[:, None], anchor=(0, REACH[0]), borderType=cv2.BORDER_REPLICATE)
    ixy = cv2.filter2D(ix, -1, _H32[:, None], anchor=(0, REACH[0]), borderType=cv2.BORDER_REPLICATE)
    # even rows: a raw row and its half-pixel samples interleaved; odd rows: the same half a
    # pixel down
    for a, pair in ((0, [img, ix]), (1, [iy, ixy])):
        view = U[:, a, :].reshape(H, W, 2)
        out = cv2.merge(pair, dst=view)
        if not np.shares_memory(out, U):  # OpenCV made its own array instead of the strided view
            view[...] = out
    return U.reshape(2 * H, 2 * W)


def kernel_weights(s) -> np.ndarray:
    """The kernel's weights over the raw pixels ``n - 5 .. n + 6`` for source positions
    ``n + s`` along one axis.

    Parameters
    ----------
    s : array_like (N,)
        Sub-pixel positions in [0, 1), px.

    Returns
    -------
    numpy.ndarray (N, 12)
        Weights; each row sums to the half-pixel filter's DC gain (1 within 1e-3) or 1.
    """
    s = np.asarray(s, float).ravel()
    lo = s < 0.5
    f = np.where(lo, 2.0 * s, 2.0 * s - 1.0)
    w = np.where(lo, f, 1.0 - f)[:, None] * _H[None, :]
    i0 = REACH[0]  # the column of the raw pixel n
    w[:, i0] += np.where(lo, 1.0 - f, 0.0)
    w[:, i0 + 1] += np.where(lo, 0.0, f)
    return w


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
        # (rounded to float32, then doubled: the same numbers as doubled, then rounded)
        self.maps = tuple(np.multiply(m.astype(np.float32), np.float32(2.0)) for m in (mx, my))
        # the kernel reads the raw pixels n - 5 to n + 6 along each axis, n the floor of the
        # position the interpolation is given (float32, half the doubled map's: exact), so
        # n >= 5 and n <= W - 7 are the doubled position >= 10 and < 2 (W - 6)
        mx2, my2 = self.maps
        self.valid = ((mx2 >= 2 * REACH[0]) & (mx2 < 2 * (W - REACH[1])) & (my2 >= 2 * REACH[0])
                      & (my2 < 2 * (H - REACH[1])))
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
        return cv2.remap(upsample2(np.ascontiguousarray(img32, np.float32)), *self.maps, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)

    def touched(self, mask: np.ndarray) -> np.ndarray:
        """The output pixels whose kernel reads a True pixel of ``mask`` (H, W) bool."""
        # the mask grown by the kernel's reach (anchor: offsets -5 .. +6), read at the floors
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

