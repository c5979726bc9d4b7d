"""Gradient and Hessian of the lattice fit, and the covariance of its parameters.

The pose parameters are ``p = (phi1, phi2, theta, kappa)`` (rad, rad, rad, rad/px) for a
rigid lattice, ``p = (phi1, phi2, k1x, k1y, k2x, k2y)`` (rad, rad, then rad/px: the two
carrier vectors) for an affine one; the linear ones are the mean level ``a0`` and the
amplitudes ``a_1 .. a_M`` (grey levels). Either way each component's phase is
``Psi_m = omega_m . xi + n_m . phi`` with ``omega_m = n_m K``, and its derivatives are a
design on ``(1, xi_x, xi_y)`` (:func:`pose_design`, :func:`affine_design`), so the same
component sums give the gradient of both. The score test of the affine model at the rigid
optimum (:func:`affine_score`) comes from those sums too. The
gradient is exact, from the residual's component sums (:mod:`phasepose._lattice.passes`).
The Hessian uses the large-field approximation: over a field of many periods, a pixel sum
of a lattice-periodic function times a smooth one is the cell average times the smooth sum,
so it needs no pass over the pixels; the components are then orthogonal unless weights or
a mask that follow the pattern couple them. The approximation only affects the convergence
rate, never the fixed point.
"""

from __future__ import annotations

import math

import numpy as np

from .model import CELL_BINS, Grid, cell_trig, phase_bins
from .noise import variance_of

__all__ = ["pose_design", "affine_design", "rigid_tangent", "pose_gradient", "phase_occupancy", "cell_averages",
           "hessians", "covariance", "affine_score"]


def pose_design(orders, omega, kappa):
    """The phase derivatives of every component, as a design on ``(1, xi_x, xi_y)``.

    Parameters
    ----------
    orders : ndarray (M, 2) of int
        Harmonic orders.
    omega : ndarray (M, 2)
        Their camera-frame frequencies, rad/px.
    kappa : float
        Carrier wavenumber, rad/px.

    Returns
    -------
    ndarray (M, 4, 3)
        ``G`` with ``dPsi_m/d(phi1, phi2, theta, kappa) = G_m @ (1, xi_x, xi_y)``.
    """
    M = orders.shape[0]
    G = np.zeros((M, 4, 3))
    G[:, 0, 0] = orders[:, 0]
    G[:, 1, 0] = orders[:, 1]
    G[:, 2, 1] = -omega[:, 1]
    G[:, 2, 2] = omega[:, 0]
    G[:, 3, 1] = omega[:, 0] / kappa
    G[:, 3, 2] = omega[:, 1] / kappa
    return G


def affine_design(orders):
    """The phase derivatives of every component for the affine parameters.

    Parameters
    ----------
    orders : ndarray (M, 2) of int
        Harmonic orders.

    Returns
    -------
    ndarray (M, 6, 3)
        ``G`` with ``dPsi_m/d(phi1, phi2, k1x, k1y, k2x, k2y) = G_m @ (1, xi_x, xi_y)``:
        ``Psi_m = n1 (k1 . xi + phi1) + n2 (k2 . xi + phi2)``.
    """
    M = orders.shape[0]
    n1, n2 = orders[:, 0], orders[:, 1]
    G = np.zeros((M, 6, 3))
    G[:, 0, 0] = n1
    G[:, 1, 0] = n2
    G[:, 2, 1] = n1
    G[:, 3, 2] = n1
    G[:, 4, 1] = n2
    G[:, 5, 2] = n2
    return G


def rigid_tangent(kappa: float, theta: float) -> np.ndarray:
    """Derivatives of the affine parameters by the rigid ones, and the two affine strains.

    Parameters
    ----------
    kappa, theta : float
        The rigid lattice: wavenumber (rad/px) and direction of the first carrier (rad).

    Returns
    -------
    ndarray (6, 6)
        Columns: ``d(phi1, phi2, k1x, k1y, k2x, k2y)`` by ``phi1``, ``phi2``, ``theta``,
        ``kappa``, then the changes ``dK = E K`` of the carriers for the strains ``E =
        diag(1, -1)`` (anisotropic scale) and ``E = [[0, 1], [1, 0]]`` (symmetric shear) in
        the lattice's own axes. Together a basis of the affine parameters.
    """
    c, s = math.cos(theta), math.sin(theta)
    K = kappa * np.array([[c, s], [-s, c]])
    B = np.zeros((6, 6))
    B[0, 0] = B[1, 1] = 1.0
    B[2:, 2] = (kappa * np.array([[-s, c], [-c, -s]])).ravel()
    B[2:, 3] = np.array([[c, s], [-s, c]]).ravel()
    B[2:, 4] = (np.diag([1.0, -1.0]) @ K).ravel()
    B[2:, 5] = (np.array([[0.0, 1.0], [1.0, 0.0]]) @ K).ravel()
    return B


def pose_gradient(amps, G, S, Sx, Sy) -> np.ndarray:
    """Exact ``sum D dmu/dp`` for the pose from the component sums of the residual ``D``.

    Parameters
    ----------
    amps : ndarray (M,)
        Amplitudes (grey levels).
    G : ndarray (M, P, 3)
        The pose design (:func:`pose_design` or :func:`affine_design`).
    S, Sx, Sy : ndarray (M,) complex
        Component sums of the residual
        (:func:`phasepose._lattice.passes.reduce_rows`).

    Returns
    -------
    ndarray (P,)
        ``-sum_m a_m G_m Im(S, Sx, Sy)_m``, for the pose parameters of ``G``.
    """
    M = len(amps)
    im = np.empty((M, 3))
    im[:, 0], im[:, 1], im[:, 2] = S.imag, Sx.imag, Sy.imag
    im *= -amps[:, None]
    return G.transpose(1, 0, 2).reshape(G.shape[1], 3 * M) @ im.ravel()


def phase_occupancy(grid: Grid, kappa, theta, phi, n: int = CELL_BINS, carriers=None) -> np.ndarray | None:
    """Fraction of unmasked pixels per lattice-phase bin, normalised to mean 1.

    A mask that follows the pattern (saturated dot tops) changes the cell averages of the
    Hessian; this histogram, taken on about 100k pixels (some 100 per bin), carries that
    into them.

    Parameters
    ----------
    grid : Grid
        The pixel grid and its mask.
    kappa, theta : float
        Wavenumber (rad/px) and carrier direction (rad).
    phi : sequence of 2 floats
        Carrier phases at the image centre, rad.
    n : int
        Bins per phase, a power of two.
    carriers : ndarray (2, 2) or None
        The carrier vectors (rows, rad/px) of an affine lattice, which replace ``kappa``
        and ``theta``.

    Returns
    -------
    ndarray (n, n) or None
        None when there is no mask.
    """
    w = grid.weights
    if w is None:
        return None
    H, W = w.shape
    step = max(1, int(math.ceil(math.sqrt(H * W / 100_000))))
    p = (phi[0], phi[1], theta, kappa) if carriers is None else (phi[0], phi[1], *np.ravel(carriers))
    idx = phase_bins(grid.xi_x[::step], grid.xi_y[::step], p, n)
    allc = np.bincount(idx, minlength=n * n).astype(float)
    kept = np.bincount(idx, weights=w[::step, ::step].ravel().astype(float), minlength=n * n)
    frac = np.divide(kept, allc, out=np.zeros_like(kept), where=allc > 0)
    # empty bins (few periods): fall back on the mean fraction
    mean = kept.sum() / max(allc.sum(), 1.0)
    frac[allc == 0] = mean
    if mean <= 0:
        return None
    return (frac / mean).reshape(n, n)


def cell_averages(a0, amps, orders, variance, occupancy=None, n: int = CELL_BINS):
    """Averages over one lattice cell of ``W sin sin``, ``W cos cos``, ``W cos`` and ``W``.

    ``W = 1 / (alpha + beta mu)`` for a variance model, else 1; exact for trigonometric
    polynomials of degree below ``n``.

    Parameters
    ----------
    a0 : float
        Mean level (grey levels).
    amps : ndarray (M,)
        Amplitudes (grey levels).
    orders : ndarray (M, 2) of int
        Harmonic orders.
    variance : (alpha, beta, floor) or None
        Variance model (:func:`phasepose._lattice.noise.variance_model_from`); None: W = 1.
    occupancy : ndarray (n, n) or None
        Share of unmasked pixels per phase bin, mean 1 (:func:`phase_occupancy`).
    n : int
        Samples per phase axis.

    Returns
    -------
    ss, cc : ndarray (M, M)
        ``<W sin_m sin_n>``, ``<W cos_m cos_n>``.
    c1 : ndarray (M,)
        ``<W cos_m>``.
    w : float
        ``<W>``.
    """
    M = len(amps)
    if variance is None and occupancy is None:
        # W = 1: distinct orders are orthogonal over the cell
        return 0.5 * np.eye(M), 0.5 * np.eye(M), np.zeros(M), 1.0
    Cf, Sf = cell_trig(np.asarray(orders, dtype=np.int64).tobytes(), n)
    if variance is None:
        wf = np.ones(n * n)
    else:
        wf = 1.0 / variance_of(a0 + amps @ Cf, variance)
    if occupancy is not None:
        wf = wf * occupancy.ravel()
    k = wf.size
    return (Sf * wf) @ Sf.T / k, (Cf * wf) @ Cf.T / k, Cf @ wf / k, wf.mean()


def hessians(amps, G, moments, cells):
    """The Gauss-Newton Hessians of the pose and of the linear parameters.

    Parameters
    ----------
    amps : ndarray (M,)
        Amplitudes (grey levels).
    G : ndarray (M, P, 3)
        The pose design (:func:`pose_design` or :func:`affine_design`).
    moments : ndarray (3, 3)
        Weight moments of the grid (:attr:`Grid.moments` or :attr:`Grid.moments2`).
    cells : tuple
        Cell averages (:func:`cell_averages`).

    Returns
    -------
    Hp : ndarray (P, P)
        For the pose parameters of ``G``.
    Ha : ndarray (1+M, 1+M)
        For ``(a0, a_1 .. a_M)``.
    """
    ss, cc, c1, w = cells
    # sum W dmu/dp dmu/dq = sum_{m,n} a_m a_n <W sin_m sin_n> G_m Mo G_n^T, as two products
    M, P = G.shape[0], G.shape[1]
    A = amps[:, None] * ss * amps[None, :]  # (M, M)
    GM = G @ moments  # (M, P, 3)
    AG = (A @ G.reshape(M, 3 * P)).reshape(M, P, 3)  # sum_n A_mn G_n
    Hp = GM.transpose(1, 0, 2).reshape(P, 3 * M) @ AG.transpose(1, 0, 2).reshape(P, 3 * M).T
    n = moments[0, 0]  # sum of the spatial weights
    Ha = np.empty((M + 1, M + 1))
    Ha[0, 0] = w
    Ha[0, 1:] = Ha[1:, 0] = c1
    Ha[1:, 1:] = cc
    return Hp, Ha * n


def covariance(amps, G, grid: Grid, cells, scale: float):
    """Covariance of the pose and standard uncertainties of the amplitudes.

    ``scale`` times the inverse Hessian; with a taper (weights that are not inverse
    variances) the sandwich form ``H^-1 H2 H^-1``, ``H2`` with the squared taper.

    Parameters
    ----------
    amps : ndarray (M,)
        Amplitudes (grey levels).
    G : ndarray (M, P, 3)
        The pose design (:func:`pose_design` or :func:`affine_design`).
    grid : Grid
        The pixel grid (its weight moments and taper).
    cells : tuple
        Cell averages (:func:`cell_averages`).
    scale : float
        Residual variance per pixel (grey levels^2) or, for a fit weighted by the inverse of
        a variance model, the chi-square per degree of freedom.

    Returns
    -------
    cov : ndarray (P, P)
        Of the pose parameters of ``G``: rad^2, and rad/px for ``kappa`` or the carriers.
    sigma_amps : ndarray (M,)
        Grey levels.
    """
    Hp, Ha = hessians(amps, G, grid.moments, cells)
    Hpi, Hai = np.linalg.inv(Hp), np.linalg.inv(Ha)
    if grid.taper is None:
        return scale * Hpi, np.sqrt(scale * np.diag(Hai)[1:])
    Hp2, Ha2 = hessians(amps, G, grid.moments2, cells)
    return scale * Hpi @ Hp2 @ Hpi, np.sqrt(scale * np.diag(Hai @ Ha2 @ Hai)[1:])


def affine_score(amps, orders, kappa: float, theta: float, sums, grid: Grid, cells, scale: float):
    """Rao's score test of the affine lattice at the rigid fit: the statistic and the strain.

    The gradient of the objective along the two strains that the rigid model leaves out
    (anisotropic scale and symmetric shear, :func:`rigid_tangent`) is the residual's
    projection on their phase derivatives, which the rigid fit's own component sums give.
    With the rigid parameters' share projected out (the efficient score ``u``) and its
    covariance ``V`` from the Fisher information (the sandwich form with a taper), ``u^T
    V^-1 u`` is chi-square with 2 degrees of freedom where the lattice is rigid and the
    noise is as its model says.

    Parameters
    ----------
    amps : ndarray (M,)
        Amplitudes of the pass the sums come from (grey levels).
    orders : ndarray (M, 2) of int
        Harmonic orders.
    kappa, theta : float
        The rigid parameters of that pass, rad/px and rad.
    sums : tuple
        ``(S, Sx, Sy)`` of the residual at those parameters
        (:func:`phasepose._lattice.passes.reduce_rows`), weighted as the fit was.
    grid : Grid
        The pixel grid.
    cells : tuple
        Cell averages of the pass (:func:`cell_averages`).
    scale : float
        Residual variance per pixel or chi-square per degree of freedom (as for
        :func:`covariance`).

    Returns
    -------
    stat : float
        The score statistic (NaN when the noise is not known).
    strain : ndarray (2,)
        One-step estimate of the (anisotropic scale, shear) strains, dimensionless.
    """
    if not (scale > 0 and math.isfinite(scale)):
        return math.nan, np.full(2, math.nan)
    S, Sx, Sy = sums
    G = affine_design(np.asarray(orders))
    B = rigid_tangent(kappa, theta)
    g = B.T @ pose_gradient(amps, G, S, Sx, Sy)
    H = B.T @ hessians(amps, G, grid.moments, cells)[0] @ B
    H2 = H if grid.taper is None else B.T @ hessians(amps, G, grid.moments2, cells)[0] @ B
    # efficient score of the strains: u = g_e - H_en H_nn^-1 g_n, V = scale L H2 L^T
    L = np.hstack([-np.linalg.solve(H[:4, :4], H[:4, 4:]).T, np.eye(2)])
    u = L @ g
    V = scale * (L @ H2 @ L.T)
    stat = float(u @ np.linalg.solve(V, u))
    # the Newton step in the strains alone (the rigid parameters re-optimised)
    strain = np.linalg.solve(L @ H @ L.T, u)
    return stat, strain
