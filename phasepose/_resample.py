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

    def half(src, axis, dst=None):  # the half-pixel filter's outputs (it reads n - 5 .. n + 6)
        taps, anchor = (_H32[None, :], (HALF_TAPS - 1, 0)) if axis else (_H32[:, None], (0, HALF_TAPS - 1))
        return cv2.filter2D(src, -1, taps, dst=dst, anchor=anchor, borderType=cv2.BORDER_REPLICATE)

    def interleave(a, pair):  # the row pairs a (0: even rows, 1: odd) of U, two images interleaved
        view = U[:, a, :].reshape(H, W, 2)
        out = cv2.merge(pair, dst=view)
        if not np.shares_memory(out, U):  # OpenCV made its own array instead of the strided view
            view[...] = out

    # even rows: a raw row and its half-pixel samples interleaved; odd rows: the same half a
    # pixel down (two image-sized buffers: ix's is free for iy once merged)
    ix = half(img, 1)
    ixy = half(ix, 0)
    interleave(0, [img, ix])
    interleave(1, [half(img, 0, dst=ix), ixy])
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


# Pixels per block of the per-pixel part of :class:`Resampler`'s construction: its scratch
# (~1.5 MB) is made once and reused, so building a resampler touches little memory beyond
# the arrays it keeps (image-sized temporaries would be fresh pages from the allocator for
# every map, and the lens path makes a map per iteration).
_BLOCK = 1 << 14
# float32 constants of the spline's weights: the values numpy's float32 arithmetic makes of
# the Python floats
_F32 = np.float32
_TWO_THIRDS, _SIXTH, _HALF = _F32(2.0 / 3.0), _F32(1.0 / 6.0), _F32(0.5)


def _fetches(m2, k, scratch, pa, pb):
    """The two bilinear reads along one axis that make the cubic B-spline at the doubled-grid
    positions ``m2`` (n,) float64: the positions ``pa``, ``pb`` (written, (n,) float32) of the
    samples ``k - 1, k`` and of ``k + 1, k + 2`` (``k`` the floor) and their weights ``(ga,
    gb)`` (returned: views of ``scratch``, (9, n) float32; ``k``: (n,) float64 scratch). The
    weights of :func:`spline_weights`, written out in float32 (1e-7 of a sample: the
    positions are float32 anyway), in place, operation for operation as in the comments."""
    k32, f, g, f2, w1, w3, t, ga, gb = scratch
    np.floor(m2, out=k)
    np.subtract(m2, k, out=f, casting="same_kind")  # f = float32(m2 - k)
    np.subtract(1.0, f, out=g)  # g = 1 - f
    np.multiply(f, f, out=f2)
    np.subtract(_TWO_THIRDS, f2, out=w1)  # w1 = (2/3 - f2) + (0.5 f2) f
    np.multiply(f2, _HALF, out=t)
    t *= f
    w1 += t
    np.multiply(f2, f, out=w3)  # w3 = (f2 f) / 6
    w3 *= _SIXTH
    np.multiply(g, g, out=ga)  # ga = ((g g) g) / 6 + w1, >= 1/6
    ga *= g
    ga *= _SIXTH
    ga += w1
    np.subtract(1.0, ga, out=gb)  # gb = 1 - ga
    np.copyto(k32, k, casting="same_kind")  # k32 = float32(k)
    np.divide(w1, ga, out=pa)  # pa = k32 + (w1 / ga - 1)
    pa -= 1.0
    pa += k32
    np.divide(w3, gb, out=pb)  # pb = k32 + (w3 / gb + 1)
    pb += 1.0
    pb += k32
    return ga, gb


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
        # per pixel, a block at a time: the positions on the doubled grid (float32); the
        # spline's four bilinear reads, their positions on the doubled grid and weights; the
        # valid pixels, those where the floor of the position the interpolation is given
        # (float32) leaves the kernel's reach, n - 6 to n + 7 along each axis, in the image
        self.maps = (np.empty((H, W), _F32), np.empty((H, W), _F32))
        pos = [[np.empty((H, W), _F32) for _ in range(2)] for _ in range(2)]  # axis, read
        gains = [np.empty((H, W), _F32) for _ in range(4)]
        self.valid = np.empty((H, W), bool)
        src = (mx.reshape(-1), my.reshape(-1))
        maps = [m.reshape(-1) for m in self.maps]
        pos_flat = [[p.reshape(-1) for p in axis] for axis in pos]
        gains_flat = [g.reshape(-1) for g in gains]
        valid = self.valid.reshape(-1)
        n = max(min(_BLOCK, H * W), 1)
        m2, k, h, inside = np.empty(n), np.empty(n), np.empty(n, _F32), np.empty(n, bool)
        scratch = np.empty((2, 9, n), _F32)
        for i0 in range(0, H * W, n):
            b = slice(i0, min(i0 + n, H * W))
            m = b.stop - b.start
            reads = []
            for a, size in ((0, W), (1, H)):
                np.multiply(src[a][b], 2.0, out=m2[:m])
                np.copyto(maps[a][b], m2[:m], casting="same_kind")
                reads.append(_fetches(m2[:m], k[:m], scratch[a, :, :m], *(p[b] for p in pos_flat[a])))
                fl = np.floor(np.multiply(maps[a][b], _HALF, out=h[:m]), out=h[:m])
                ok = np.greater_equal(fl, REACH[0], out=inside[:m])
                ok &= fl <= size - 1 - REACH[1]
                if a:
                    valid[b] &= ok
                else:
                    valid[b] = ok
            for j, (gx, gy) in enumerate((gx, gy) for gx in reads[0] for gy in reads[1]):
                np.multiply(gx, gy, out=gains_flat[j][b])
        self._reads = [(pos[0][i], pos[1][j], gains[2 * i + j]) for i in range(2) for j in range(2)]
        self._floor = None  # the floors as maps, made when a mask first needs them
        # the joint distribution of the sub-pixel positions over the valid pixels, from every
        # other row and column (a smooth map: the same to ~1e-3), and the kernel's weights at
        # each bin's mean position along each axis
        sub = (slice(None, None, 2), slice(None, None, 2))
        v = self.valid[sub]
        # (float32 fractions: their bins, scaled by a power of two, are exact, and bincount
        # sums its weights in float64)
        sx, sy = (_fraction(m[sub] * _HALF)[v] for m in self.maps)
        bx, by = (_bins(s) for s in (sx, sy))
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
            self._floor = tuple(np.floor(h, out=h) for h in (m * _HALF for m in self.maps))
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


def _fraction(h):
    """``h - floor(h)``, in place."""
    return np.subtract(h, np.floor(h), out=h)


def _bins(s):
    """The gain histogram's bins of the sub-pixel positions ``s`` (float32, [0, 1])."""
    b = (s * _F32(_GAIN_BINS)).astype(np.intp)
    return np.minimum(b, _GAIN_BINS - 1, out=b)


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

