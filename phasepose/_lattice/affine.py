"""Window-weighted least-squares fit of two independent carriers (an affine lattice).

The model over pixel coordinates ``xi`` (relative to the image centre, pixels) is

    mu(xi) = a0 + sum_a A_a cos(k_a . xi + phi_a),   a = 1, 2,

with the two carrier vectors ``k_a`` (rad/px) free: unlike :mod:`phasepose._lattice.fit`,
the lattice may be sheared and its axes scaled differently. Only the fundamentals are
modelled, and the fit is weighted by a separable window (Hann by default) that makes the
result a centre-weighted average over the field. That is the estimator behind the
reference library's figures (its ``alpha`` is the first pattern axis' carrier angle, its
pixel size the second axis' period), so this fit serves comparisons with it
(``docs/conventions.md``, "Comparing with the Vernier library"). It is not efficient: the
window and the unmodelled harmonics cost precision beside :func:`phasepose.measure`'s
default estimator.

The window is separable, so every projection is two matrix products with the row and
column factors of the plane waves, as in the lattice fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model import Grid
from .passes import residual_rows
from .._spectrum import hann_window

__all__ = ["AffineCarrierFit", "fit_affine_carriers"]


@dataclass
class AffineCarrierFit:
    """Result of :func:`fit_affine_carriers`.

    Attributes
    ----------
    phi : ndarray (2,)
        Phases of the carriers at the image centre, rad.
    k : ndarray (2, 2)
        Carrier vectors (rows; camera-frame ``(k_x, k_y)``), rad/px.
    amps : ndarray (2,)
        Carrier amplitudes (grey levels).
    a0 : float
        Mean level.
    cov : ndarray (6, 6)
        Covariance of ``(phi_1, phi_2, k_1x, k_1y, k_2x, k_2y)`` (sandwich form for the
        window weights, white noise of variance ``noise_var``).
    iterations : int
    converged : bool
    """

    phi: np.ndarray
    k: np.ndarray
    amps: np.ndarray
    a0: float
    cov: np.ndarray
    iterations: int
    converged: bool


def fit_affine_carriers(
    image: np.ndarray,
    xi: tuple[np.ndarray, np.ndarray],
    *,
    k: np.ndarray,
    phi: np.ndarray,
    noise_var: float,
    mask: np.ndarray | None = None,
    window: tuple[np.ndarray, np.ndarray] | None = None,
    max_iter: int = 50,
    tol: float = 1e-7,
) -> AffineCarrierFit:
    """Gauss-Newton fit of the two-carrier model, weighted by a separable window.

    Parameters
    ----------
    image : ndarray (H, W) float32
        Mean-subtracted image.
    xi : (xi_x (W,), xi_y (H,))
        Pixel coordinates of the columns and rows relative to the image centre.
    k : ndarray (2, 2)
        Starting carrier vectors (rows), rad/px, e.g. from the lattice fit; the start must
        be within the basin (frequency error times the half-size well below 1 rad).
    phi : ndarray (2,)
        Starting phases at the centre, rad.
    noise_var : float
        Pixel noise variance (grey levels^2) for the covariance, e.g. the lattice fit's
        ``noise_rms ** 2``.
    mask : ndarray (H, W) of 0/1 (float32 or uint8), or None
        Pixels to leave out (0), e.g. the cells of a coded target's missing dots: their
        pattern follows the code and would bias the carriers.
    window : (wx (W,), wy (H,)) or None
        Separable weights; None: a Hann window over the whole image.
    max_iter, tol : int, float
        Iterations stop when the largest step of the phases and of ``k`` times the
        half-size is below ``tol`` rad (1e-7 rad: 2e-8 of a period, above the float32
        rounding of the synthesised model).

    Returns
    -------
    AffineCarrierFit
    """
    H, W = image.shape
    x = np.asarray(xi[0], dtype=float)
    y = np.asarray(xi[1], dtype=float)
    wx, wy = (hann_window(W), hann_window(H)) if window is None else (np.asarray(window[0], float),
                                                                        np.asarray(window[1], float))
    k = np.array(k, dtype=float).reshape(2, 2)
    phi = np.array(phi, dtype=float).reshape(2)
    # sum w (1, x, y)^T (1, x, y) for w = mask * window, and for mask * window^2 (sandwich)
    grid = Grid(x, y, mask, (wx, wy))
    mom, mom2 = grid.moments, grid.moments2
    half = max(np.abs(x).max(), np.abs(y).max())
    img = np.asarray(image, dtype=np.float32)
    if mask is not None:
        img = img * mask
    wsum = float(mom[0, 0])
    # starting amplitudes and level by projection
    amps = np.zeros(2)
    a0 = float(wy @ (img @ wx.astype(np.float32)).astype(float)) / wsum
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        ex = np.exp(1j * np.outer(x, k[:, 0]))  # (W, 2)
        ey = np.exp(1j * (np.outer(y, k[:, 1]) + phi[None, :]))  # (H, 2)
        # model: a0 + sum_a A_a Re(ey_a ex_a) = left @ right_t (rank 5)
        left = np.concatenate([ey.real * amps, -ey.imag * amps, np.full((H, 1), a0)], axis=1).astype(np.float32)
        right_t = np.concatenate([ex.real.T, ex.imag.T, np.ones((1, W))], axis=0).astype(np.float32)
        # projections of w D on e^{-i psi}, x e^{-i psi} (columns) and the mean (ones), with the
        # residual D synthesised block by block of rows (the lattice fit's pass)
        cols = np.concatenate([ex.conj(), x[:, None] * ex.conj()], axis=1) * wx[:, None]  # (W, 4) complex
        cols_r = np.concatenate([cols.real, cols.imag, wx[:, None]], axis=1).astype(np.float32)  # (W, 9)
        Z, _ = residual_rows(img, mask, left, right_t, cols_r, None, 0.0)
        Z = Z.astype(float)  # (H, 9)
        z = Z[:, :4] + 1j * Z[:, 4:8]  # sum_x w_x D e^{-i k_x x} (and times x), per row
        eyc = ey.conj() * wy[:, None]
        S = np.sum(eyc * z[:, :2], axis=0)  # sum w D e^{-i psi_a}
        Sx = np.sum(eyc * z[:, 2:], axis=0)
        Sy = np.sum(eyc * y[:, None] * z[:, :2], axis=0)
        s0 = float(wy @ Z[:, 8])
        # sum w D dmu/dp: dmu/dphi_a = -A_a sin psi_a, and sin psi = -Im e^{-i psi}
        g = np.concatenate([amps * S.imag, amps * Sx.imag, amps * Sy.imag])  # (phi_a, kx_a, ky_a)
        # amplitudes and level: dmu/dA_a = cos psi_a = Re e^{-i psi_a}
        if it == 1:
            amps = S.real / (0.5 * wsum)
            a0 += s0 / wsum
            continue
        # large-field Hessian: carriers orthogonal, <sin^2> = 1/2 over the window
        dp = np.zeros(6)
        for a in range(2):
            Hc = 0.5 * amps[a] ** 2 * mom
            ga = np.array([g[a], g[2 + a], g[4 + a]])
            dp[[a, 2 + a, 4 + a]] = np.linalg.solve(Hc, ga)
        phi += dp[:2]
        k[:, 0] += dp[2:4]
        k[:, 1] += dp[4:6]
        amps = amps + S.real / (0.5 * wsum)
        a0 += s0 / wsum
        step = max(np.abs(dp[:2]).max(), np.abs(dp[2:]).max() * half)
        if step < tol:
            converged = True
            break
    # covariance: H^-1 B H^-1 per carrier, B = noise_var * sum w^2 dmu dmu^T
    cov = np.zeros((6, 6))
    for a in range(2):
        idx = [a, 2 + a, 4 + a]
        Hi = np.linalg.inv(0.5 * amps[a] ** 2 * mom)
        B = noise_var * 0.5 * amps[a] ** 2 * mom2
        cov[np.ix_(idx, idx)] = Hi @ B @ Hi
    # reorder (phi1, phi2, kx1, kx2, ky1, ky2) -> (phi1, phi2, k1x, k1y, k2x, k2y)
    order = [0, 1, 2, 4, 3, 5]
    cov = cov[np.ix_(order, order)]
    return AffineCarrierFit(phi=phi, k=k, amps=amps, a0=a0, cov=cov, iterations=it, converged=converged)
