"""The whole-field fit's start from a 2 x 2 binned copy of the image.

The cheap Gauss-Newton passes that take the central crop's fit to the whole field's
optimum are matrix products with the whole image. On a copy binned 2 x 2 they cost a
quarter of that, and half the per-row and per-column work. The binned copy is the same
lattice with the same pose: for a plane wave ``exp(i w . xi)``, the mean over the four
pixel centres of a block is the wave at the block's centre times
``cos(w_x / 2) cos(w_y / 2)``, which only scales each harmonic's amplitude. Components
whose binned frequencies alias onto one another, onto zero or onto the binned Nyquist
frequency could not be told apart there; with any of them among the components, the
field is not binned.

The binned optimum is not the whole field's: binning spends some of the information at
the lattice's frequencies, a share ``1 - r`` with ``r`` the position information kept
(``sum a^2 |w|^2 h^2 / sum a^2 |w|^2``, ``h`` the factors above). The two optima then
differ by about ``sqrt(1/r - 1)`` standard deviations. So the field is binned only where
``r >= 0.75`` (square dots: periods of ~13 px and more), where that is about half a
standard deviation; the full-resolution fit that follows starts with its final
(synthesising) pass, which would have come next anyway: there the inverse-variance
weights join, and the step is accepted as a one-step estimate or iterated
(:func:`phasepose._lattice.fit.fit_lattice`).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .fit import LatticeFit, fit_lattice
from .model import alias_separations, component_frequencies, edge_taper, phase_identifiable, wrap_frequencies

__all__ = ["binned_start", "aliases_apart"]

# Amplitudes are carried back to full resolution only where the binning kept at least this
# share of them (elsewhere the crop's value is kept: a small factor would inflate its noise).
_MIN_TRANSFER = 0.25
# Least share of the position information that the binned copy must keep (see above:
# square dots keep 0.80 at 14.7 px per period, 0.68 at 10 px, 0.54 at 6 px, 0.94 at 30 px).
_MIN_RETAINED = 0.75


def aliases_apart(omega: np.ndarray, n_side: int) -> bool:
    """Whether the components stay distinct on the 2 x 2 binned grid.

    Each binned frequency ``2 omega`` (wrapped) must be a bin of that grid or more away from
    zero, from the binned Nyquist frequency (where a phase is not identifiable), from every
    other component's and from every other component's conjugate.

    Parameters
    ----------
    omega : ndarray (M, 2)
        Camera-frame frequencies of the components at full resolution, rad/px.
    n_side : int
        Binned pixels along the binned grid's shorter side.

    Returns
    -------
    bool
    """
    wb = wrap_frequencies(2.0 * np.asarray(omega, dtype=float))
    min_sep = 2 * math.pi / n_side
    if not np.all(phase_identifiable(wb, min_sep)):
        return False
    apart = alias_separations(wb)
    np.fill_diagonal(apart, np.inf)  # (a component's distance to its own conjugate is the Nyquist test's)
    return bool(np.min(apart) >= min_sep)


def _transfer(omega: np.ndarray) -> np.ndarray:
    """Amplitude factor in the 2 x 2 block mean of each component of frequency ``omega``
    (M, 2), rad/px."""
    return np.cos(0.5 * omega[:, 0]) * np.cos(0.5 * omega[:, 1])


def _bin2(a: np.ndarray) -> np.ndarray:
    """Mean of each 2 x 2 block (a trailing odd row or column is left out)."""
    H, W = a.shape
    return cv2.resize(a[: 2 * (H // 2), : 2 * (W // 2)], (W // 2, H // 2), interpolation=cv2.INTER_AREA)


def _whole_blocks(weights: np.ndarray) -> np.ndarray:
    """1 (float32) where all four pixels of a 2 x 2 block have weight 1 (0/1 weights of any
    dtype; a trailing odd row or column is left out, as by :func:`_bin2`)."""
    H, W = weights.shape
    w = weights[: 2 * (H // 2), : 2 * (W // 2)]
    corners = (w[0::2, 0::2], w[0::2, 1::2], w[1::2, 0::2], w[1::2, 1::2])
    return (np.minimum.reduce(corners) > 0).astype(np.float32)


def binned_start(image: np.ndarray, weights: np.ndarray | None, xi, *, orders, amps, a0: float, kappa: float,
                 theta: float, phi, noise_var: float, taper_px: float | None,
                 contraction: float | None, carriers=None) -> tuple[LatticeFit, np.ndarray] | None:
    """Fit the binned copy of a prepared image; the start of the whole-field fit.

    Parameters
    ----------
    image : ndarray (H, W) float32
        Mean-subtracted, zero where ``weights`` are.
    weights : ndarray (H, W) of 0/1 (float32 or uint8), or None
        A block counts only when all four of its pixels do.
    xi : (xi_x (W,), xi_y (H,))
        Pixel coordinates relative to the image centre (px).
    orders, amps, a0, kappa, theta, phi
        The components and the starting parameters, e.g. the crop's fit: orders (M, 2),
        amplitudes and mean level (grey levels), wavenumber (rad/px), carrier direction and
        phases (rad).
    noise_var : float
        Noise variance per pixel at full resolution (grey levels^2).
    taper_px : float or None
        Edge taper of the full field in pixels (None: none).
    contraction : float or None
        The crop fit's Gauss-Newton contraction (:func:`fit_lattice`).
    carriers : ndarray (2, 2) or None
        The carrier vectors (rows, rad/px) of an affine start: the binned fit is then
        affine too (:func:`fit_lattice`'s ``field``).

    Returns
    -------
    (LatticeFit, amps) or None
        The binned fit (its pose is the start) and the amplitudes carried back to full
        resolution; None when the field is not binned (aliased components, too little of
        the position information kept, fewer than 32 binned pixels per side) or the binned
        fit did not converge.
    """
    H, W = image.shape
    Hb, Wb = H // 2, W // 2
    orders = np.asarray(orders)
    if min(Hb, Wb) < 32:
        return None
    omega = component_frequencies(orders, kappa, theta) if carriers is None else orders @ np.asarray(carriers)
    h = _transfer(omega)
    info = np.asarray(amps) ** 2 * np.sum(omega**2, axis=1)  # position information ~ a^2 |w|^2
    if float(info @ h**2) < _MIN_RETAINED * float(info.sum()) or not aliases_apart(omega, min(Hb, Wb)):
        return None
    binned = _bin2(image)
    wb = None
    if weights is not None:
        # whole blocks only: a partly masked block is not a block mean of the model
        wb = _whole_blocks(weights)
        binned *= wb
    xi_b = tuple(0.5 * (x[0:2 * n:2] + x[1:2 * n:2]) for x, n in zip(xi, (Wb, Hb)))
    taper = None if taper_px is None else (edge_taper(Wb, 0.5 * taper_px), edge_taper(Hb, 0.5 * taper_px))
    fit = fit_lattice(binned, xi_b, wb, kappa=kappa, theta=theta, phi=phi, orders=orders,
                      amps=np.asarray(amps) * h, a0=a0,
                      noise_var=0.25 * noise_var,  # the mean of four pixels of independent noise
                      weighting="uniform", estimate_variance=False, taper=taper, contraction=contraction, finish=False, sample_noise=False,
                      field="rigid" if carriers is None else "affine", carriers=carriers)
    if not fit.converged:
        return None
    h = _transfer(fit.orders @ fit.carrier_matrix() if carriers is not None
                  else component_frequencies(orders, fit.kappa, fit.theta))
    ok = np.abs(h) >= _MIN_TRANSFER
    back = np.where(ok, fit.amps / np.where(ok, h, 1.0), amps)
    return fit, back
