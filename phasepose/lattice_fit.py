"""Least-squares fit of a square-lattice image model: phases, rotation, scale, harmonics.

The image model over pixel coordinates ``xi`` (relative to the image centre, pixels) is

    mu(xi) = a0 + sum_m a_m cos(n1_m psi1(xi) + n2_m psi2(xi)),
    psi1 = kappa (cos th xi_x + sin th xi_y) + phi1,
    psi2 = kappa (-sin th xi_x + cos th xi_y) + phi2,

a lattice of symmetric dots (real, signed harmonic amplitudes ``a_m``, so every harmonic's
phase is tied to the fundamentals and carries position information). ``kappa`` is the
carrier wavenumber in rad/px. With uniform weights this is the maximum-likelihood
estimator under white Gaussian noise, and for a cosine lattice (four components) the model
is exact, so the fit has no bias at all.

Each Gauss-Newton iteration costs two passes over the image, both matrix products with
separable plane-wave bases (a plane wave ``exp(i w.xi)`` is the outer product of a row and
a column factor): one to synthesise the model, one to project the residual. The gradient
is exact; the Hessian uses the large-field approximation (components orthogonal), which
only affects the convergence rate, never the fixed point.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

__all__ = ["LatticeFit", "fit_lattice", "component_frequencies"]

log = logging.getLogger(__name__)


@dataclass
class LatticeFit:
    """Result of :func:`fit_lattice`.

    Attributes
    ----------
    phi : ndarray (2,)
        Phases of the two fundamental carriers at the image centre, rad.
    theta : float
        Direction of the first carrier (camera frame), rad.
    kappa : float
        Carrier wavenumber, rad/px (period ``2 pi / kappa`` px).
    a0 : float
        Mean level of the model.
    orders : ndarray (M, 2) of int
        Harmonic orders ``(n1, n2)`` of the components.
    amps : ndarray (M,)
        Signed amplitudes of the components.
    cov : ndarray (4, 4)
        Covariance of ``(phi1, phi2, theta, kappa)`` (residual variance times inverse Hessian).
    sigma_amps : ndarray (M,)
        Standard uncertainty of the amplitudes.
    residual_rms : float
        RMS of the weighted residual.
    n_pixels : float
        Number (sum of weights) of pixels fitted.
    iterations : int
    converged : bool
    """

    phi: np.ndarray
    theta: float
    kappa: float
    a0: float
    orders: np.ndarray
    amps: np.ndarray
    cov: np.ndarray
    sigma_amps: np.ndarray
    residual_rms: float
    n_pixels: float
    iterations: int
    converged: bool


def component_frequencies(orders: np.ndarray, kappa: float, theta: float) -> np.ndarray:
    """Camera-frame angular frequencies ``(w_x, w_y)`` (rad/px) of harmonic orders ``(n1, n2)``."""
    c, s = np.cos(theta), np.sin(theta)
    n1 = orders[:, 0].astype(float)
    n2 = orders[:, 1].astype(float)
    return kappa * np.stack([n1 * c - n2 * s, n1 * s + n2 * c], axis=1)


class _Grid:
    """Pixel coordinates of a crop and the weight moments the Hessian needs."""

    def __init__(self, xi_x: np.ndarray, xi_y: np.ndarray, weights: np.ndarray | None):
        self.xi_x = xi_x.astype(float)
        self.xi_y = xi_y.astype(float)
        self.weights = weights
        if weights is None:
            H, W = xi_y.size, xi_x.size
            sx, sy = self.xi_x.sum(), self.xi_y.sum()
            sxx, syy = (self.xi_x**2).sum(), (self.xi_y**2).sum()
            n = float(H * W)
            m = np.array([[n, H * sx, W * sy],
                          [H * sx, H * sxx, sx * sy],
                          [W * sy, sx * sy, W * syy]])
        else:
            w = weights.astype(float)
            row = w.sum(axis=1)  # per row
            col = w.sum(axis=0)  # per column
            n = row.sum()
            sx = col @ self.xi_x
            sy = row @ self.xi_y
            sxx = col @ self.xi_x**2
            syy = row @ self.xi_y**2
            sxy = self.xi_y @ w @ self.xi_x
            m = np.array([[n, sx, sy], [sx, sxx, sxy], [sy, sxy, syy]])
        self.n = float(n)
        self.moments = m


def _bases(omega: np.ndarray, grid: _Grid):
    """Row and column plane-wave factors for the component frequencies ``omega`` (M, 2)."""
    ex = np.exp(1j * np.outer(grid.xi_x, omega[:, 0]))  # (W, M)
    ey = np.exp(1j * np.outer(grid.xi_y, omega[:, 1]))  # (H, M)
    return ex.real, ex.imag, ey.real, ey.imag


def _synthesise(a0, amps, Phi, bases, grid: _Grid) -> np.ndarray:
    """Model image (float32) ``a0 + sum a_m cos(w_m . xi + Phi_m)``."""
    cx, sx, cy, sy = bases
    # cos(wx x + wy y + Phi) = Re[(e^{i(wy y + Phi)}) e^{i wx x}]
    ey_re = cy * np.cos(Phi) - sy * np.sin(Phi)
    ey_im = sy * np.cos(Phi) + cy * np.sin(Phi)
    left = np.concatenate([ey_re * amps, -ey_im * amps], axis=1).astype(np.float32)  # (H, 2M)
    right = np.concatenate([cx, sx], axis=1).astype(np.float32)  # (W, 2M)
    mu = left @ right.T
    mu += np.float32(a0)
    return mu


def _columns(bases, grid: _Grid) -> np.ndarray:
    """Column factors ``[cos, sin, x cos, x sin, 1]`` (W, 4M+1) for the row projections."""
    cx, sx, _, _ = bases
    xx = grid.xi_x[:, None]
    return np.concatenate([cx, sx, xx * cx, xx * sx, np.ones_like(xx)], axis=1)


def _model_rows(a0, amps, Phi, bases, cols: np.ndarray) -> np.ndarray:
    """Row projections ``mu @ cols`` of the model, from its low-rank form (no pass over pixels)."""
    cx, sx, cy, sy = bases
    ey_re = cy * np.cos(Phi) - sy * np.sin(Phi)
    ey_im = sy * np.cos(Phi) + cy * np.sin(Phi)
    left = np.concatenate([ey_re * amps, -ey_im * amps], axis=1)  # (H, 2M)
    right = np.concatenate([cx, sx], axis=1)  # (W, 2M)
    return left @ (right.T @ cols) + a0 * cols.sum(axis=0)[None, :]


def _reduce_rows(Z: np.ndarray, Phi, bases, grid: _Grid):
    """Sums ``S = sum D e^{i Psi}``, ``Sx = sum D xi_x e^{i Psi}``, ``Sy = sum D xi_y e^{i Psi}``
    and ``sum D`` from the row projections ``Z = D @ cols``."""
    _, _, cy, sy = bases
    M = cy.shape[1]
    z0 = Z[:, :M] + 1j * Z[:, M:2 * M]
    z1 = Z[:, 2 * M:3 * M] + 1j * Z[:, 3 * M:4 * M]
    ey = cy + 1j * sy
    yy = grid.xi_y[:, None]
    ph = np.exp(1j * Phi)
    S = ph * np.sum(ey * z0, axis=0)
    Sy = ph * np.sum(yy * ey * z0, axis=0)
    Sx = ph * np.sum(ey * z1, axis=0)
    return S, Sx, Sy, float(Z[:, 4 * M].sum())


def _project(D: np.ndarray, Phi, bases, grid: _Grid):
    """Projections of an image ``D`` on the components (one matrix product over the pixels)."""
    cols = _columns(bases, grid).astype(np.float32)
    return _reduce_rows((D @ cols).astype(float), Phi, bases, grid)


def _residual_projection(image, weights, a0, amps, Phi, bases, grid: _Grid):
    """Projections of the weighted residual ``w (image - mu)``.

    Unweighted: the image is projected once and the model's projection, known in closed
    form from its low-rank structure, is subtracted in float64. Weighted: the model is
    synthesised and the residual projected.
    """
    cols = _columns(bases, grid)
    if weights is None:
        Z = (image @ cols.astype(np.float32)).astype(float) - _model_rows(a0, amps, Phi, bases, cols)
        return _reduce_rows(Z, Phi, bases, grid)
    D = image - _synthesise(a0, amps, Phi, bases, grid)
    D *= weights
    return _reduce_rows((D @ cols.astype(np.float32)).astype(float), Phi, bases, grid)


def _weighted_residual_projection(image, wimg, a0, amps, Phi, bases, grid: _Grid):
    """Projections of ``W (image - mu)`` for a weight image ``W``."""
    D = image - _synthesise(a0, amps, Phi, bases, grid)
    D *= wimg
    return _reduce_rows((D @ _columns(bases, grid).astype(np.float32)).astype(float), Phi, bases, grid)


def _residual_sum_squares(image, weights, a0, amps, Phi, bases, grid: _Grid) -> float:
    D = image - _synthesise(a0, amps, Phi, bases, grid)
    if weights is not None:
        D *= weights
    flat = D.ravel()
    return float(np.dot(flat, flat))


def _pose_design(orders, omega, kappa):
    """Per component, the 4x3 matrix G with dPsi/d(phi1, phi2, theta, kappa) = G @ (1, xi_x, xi_y)."""
    M = orders.shape[0]
    G = np.zeros((M, 4, 3))
    G[:, 0, 0] = orders[:, 0]
    G[:, 1, 0] = orders[:, 1]
    G[:, 2, 1] = -omega[:, 1]
    G[:, 2, 2] = omega[:, 0]
    G[:, 3, 1] = omega[:, 0] / kappa
    G[:, 3, 2] = omega[:, 1] / kappa
    return G


def _cell_averages(a0, amps, orders, variance, n: int = 48):
    """Averages over one lattice cell of ``W sin sin``, ``W cos cos``, ``W cos`` and ``W``.

    ``W = 1 / (alpha + beta mu)`` for a variance model ``(alpha, beta)``, else 1. Over a
    field of many periods, a pixel sum of a lattice-periodic function times a smooth one is
    the cell average times the smooth sum (large-field approximation): this gives the
    Hessian without a pass over the pixels. Exact for trigonometric polynomials of degree
    below ``n``.
    """
    t = 2 * np.pi * np.arange(n) / n
    p1, p2 = np.meshgrid(t, t, indexing="ij")
    arg = orders[:, 0, None, None] * p1 + orders[:, 1, None, None] * p2  # (M, n, n)
    C, S = np.cos(arg), np.sin(arg)
    if variance is None:
        w = np.ones((n, n))
    else:
        mu = a0 + np.tensordot(amps, C, axes=1)
        w = 1.0 / _variance_of(mu, variance)
    M = len(amps)
    Cf, Sf, wf = C.reshape(M, -1), S.reshape(M, -1), w.ravel()
    k = wf.size
    return (Sf * wf) @ Sf.T / k, (Cf * wf) @ Cf.T / k, Cf @ wf / k, wf.mean()


def _variance_of(mu, variance):
    alpha, beta, floor = variance
    return np.maximum(alpha + beta * mu, floor)


def _hessians(amps, G, moments, cells, n):
    """Pose Hessian (4x4) and amplitude Hessian ((1+M)x(1+M), order a0, a_1..a_M)."""
    ss, cc, c1, w = cells
    # sum W dmu/dp dmu/dq = sum_{m,n} a_m a_n <W sin_m sin_n> G_m Mo G_n^T
    Hp = np.einsum("m,n,mn,mpi,ij,nqj->pq", amps, amps, ss, G, moments, G)
    M = len(amps)
    Ha = np.empty((M + 1, M + 1))
    Ha[0, 0] = w
    Ha[0, 1:] = Ha[1:, 0] = c1
    Ha[1:, 1:] = cc
    return Hp, Ha * n


def estimate_variance_model(image, weights, fit: "LatticeFit", grid_xi):
    """Fit ``var(r) = alpha + beta mu`` to the residual of a fit (photon transfer in one image).

    Returns ``(alpha, beta, floor)`` or None when the noise is consistent with being
    uniform (beta not significant, or the variance varies by less than 20 % over the cell).
    """
    grid = _Grid(grid_xi[0], grid_xi[1], weights)
    omega = component_frequencies(fit.orders, fit.kappa, fit.theta)
    bases = _bases(omega, grid)
    mu = _synthesise(fit.a0, fit.amps, fit.orders @ fit.phi, bases, grid)
    r2 = image - mu
    r2 *= r2
    if weights is not None:
        r2 *= weights
        mu_w = mu * weights
    else:
        mu_w = mu
    n = grid.n
    s_mu = float(mu_w.sum(dtype=np.float64))
    s_mu2 = float(np.vdot(mu_w.ravel(), mu.ravel()))
    s_r2 = float(r2.sum(dtype=np.float64))
    s_mr2 = float(np.vdot(r2.ravel(), mu.ravel()))
    den = n * s_mu2 - s_mu**2
    if den <= 0:
        return None
    beta = (n * s_mr2 - s_mu * s_r2) / den
    alpha = (s_r2 - beta * s_mu) / n
    lo = fit.a0 - np.abs(fit.amps).sum()
    hi = fit.a0 + np.abs(fit.amps).sum()
    v_mean = alpha + beta * fit.a0
    if v_mean <= 0 or beta <= 0:
        return None
    if beta * (hi - lo) < 0.2 * v_mean:
        return None
    floor = 0.05 * v_mean
    return (float(alpha), float(beta), float(floor))


def fit_lattice(
    image: np.ndarray,
    grid_xi: tuple[np.ndarray, np.ndarray],
    weights: np.ndarray | None,
    *,
    kappa: float,
    theta: float,
    phi: np.ndarray | None,
    orders: np.ndarray,
    amps: np.ndarray | None = None,
    a0: float | None = None,
    noise_var: float | None = None,
    variance: tuple[float, float, float] | None = None,
    max_iter: int = 40,
    tol: float = 1e-8,
    noise_tol: float = 0.01,
) -> LatticeFit:
    """Gauss-Newton fit of the lattice model to ``image`` (float32, mean-subtracted preferred).

    Parameters
    ----------
    image : ndarray (H, W) float32
    grid_xi : (xi_x (W,), xi_y (H,))
        Pixel coordinates of the columns and rows relative to the full image's centre.
    weights : ndarray (H, W) float32 of 0/1, or None for all pixels.
    kappa, theta : float
        Starting wavenumber (rad/px) and carrier direction (rad); must be within the basin
        (frequency error times the half-size of the field well below 1 rad).
    phi : (2,) or None
        Starting phases; None estimates them from the fundamentals' projections.
    orders : (M, 2) int
        Harmonic orders to model; the first two must be (1, 0) and (0, 1).
    amps : (M,) or None
        Starting amplitudes; None estimates them by projection.
    a0 : float or None
        Starting mean level; None estimates it.
    noise_var : float or None
        Known residual variance per pixel, for the noise-relative stopping test; None
        measures it when the fit is near the optimum (one extra pass).
    variance : (alpha, beta, floor) or None
        Pixel noise variance model ``max(alpha + beta mu, floor)`` (shot noise: ``beta`` is
        the gain). Given, the fit is weighted by its inverse (maximum likelihood for
        Gaussian noise of that variance; the weights are computed once from the starting
        model) and the covariance is that of the weighted fit. None: uniform weights.
    max_iter : int
    tol : float
        Convergence on the largest step of the phases (rad), of ``theta`` times the
        half-width (rad) and of ``kappa`` relative: 1e-8 rad is 1e-8 px per rad of phase,
        two orders above the float32 rounding floor of the model synthesis (~1e-10).
    noise_tol : float
        Also stop when the step is below this fraction of the phases' standard uncertainty:
        what is left is then negligible beside the noise.

    Returns
    -------
    LatticeFit
    """
    orders = np.asarray(orders, dtype=int)
    grid = _Grid(grid_xi[0], grid_xi[1], weights)
    M = orders.shape[0]
    p = np.array([0.0, 0.0, float(theta), float(kappa)]) if phi is None else np.array(
        [phi[0], phi[1], float(theta), float(kappa)])
    omega = component_frequencies(orders, p[3], p[2])
    bases = _bases(omega, grid)
    if phi is None or amps is None or a0 is None:
        data = image if weights is None else image * weights
        S0, _, _, total = _project(data, np.zeros(M), bases, grid)
        if phi is None:
            # D ~ (a/2) N e^{i(Phi - phi_true)}: phi_true = -arg S at Phi = 0
            p[0] = -np.angle(S0[0])
            p[1] = -np.angle(S0[1])
        if a0 is None:
            a0 = total / grid.n
        if amps is None:
            amps = (S0 * np.exp(1j * (orders @ p[:2]))).real / (0.5 * grid.n)
    Phi = orders @ p[:2]
    a0 = float(a0)
    amps = np.asarray(amps, dtype=float).copy()
    wimg = weights
    if variance is not None:
        # Inverse-variance weights from the starting model, held fixed (IRLS step).
        mu0 = _synthesise(a0, amps, Phi, bases, grid)
        wimg = (1.0 / _variance_of(mu0, variance)).astype(np.float32)
        if weights is not None:
            wimg *= weights
        del mu0
    elif weights is not None:
        image = image * weights  # the residual is w (image - mu) = w image - w mu for 0/1 w

    converged = False
    it = 0
    n_par = 5 + M
    for it in range(1, max_iter + 1):
        if variance is None:
            S, Sx, Sy, Ssum = _residual_projection(image, weights, a0, amps, Phi, bases, grid)
        else:
            S, Sx, Sy, Ssum = _weighted_residual_projection(image, wimg, a0, amps, Phi, bases, grid)
        # Exact gradient terms sum(D * dmu/dbeta).
        g = np.empty(4)
        g[0] = -np.sum(amps * orders[:, 0] * S.imag)
        g[1] = -np.sum(amps * orders[:, 1] * S.imag)
        g[2] = -np.sum(amps * (-omega[:, 1] * Sx + omega[:, 0] * Sy).imag)
        g[3] = -np.sum(amps * (omega[:, 0] * Sx + omega[:, 1] * Sy).imag) / p[3]
        G = _pose_design(orders, omega, p[3])
        cells = _cell_averages(a0, amps, orders, variance)
        Hp, Ha = _hessians(amps, G, grid.moments, cells, grid.n)
        Hinv = np.linalg.inv(Hp)
        dp = Hinv @ g
        da = np.linalg.solve(Ha, np.concatenate([[Ssum], S.real]))
        p += dp
        a0 += da[0]
        amps += da[1:]
        omega = component_frequencies(orders, p[3], p[2])
        bases = _bases(omega, grid)
        Phi = orders @ p[:2]
        step = max(abs(dp[0]), abs(dp[1]), abs(dp[2]) * np.abs(grid.xi_x).max(), abs(dp[3] / p[3]))
        log.debug("iteration %d: step %.3g", it, step)
        if step < tol:
            converged = True
            break
        if it >= 2 and step < 1e-4:
            # Near the optimum: compare with the noise (one extra pass for the residual).
            if variance is not None:
                var = 1.0  # weighted residuals have unit variance under the model
            else:
                if noise_var is None:
                    noise_var = _residual_sum_squares(image, weights, a0, amps, Phi, bases, grid) / max(grid.n - n_par, 1.0)
                var = noise_var
            if step < noise_tol * np.sqrt(var * min(Hinv[0, 0], Hinv[1, 1])):
                converged = True
                break

    if variance is None:
        ss = _residual_sum_squares(image, weights, a0, amps, Phi, bases, grid)
        chi2 = ss
    else:
        D = image - _synthesise(a0, amps, Phi, bases, grid)
        if weights is not None:
            D *= weights
        ss = float(np.vdot(D.ravel(), D.ravel()))
        D *= D
        chi2 = float(np.vdot(D.ravel(), wimg.ravel()))
    dof = max(grid.n - n_par, 1.0)
    scale = chi2 / dof
    G = _pose_design(orders, omega, p[3])
    cells = _cell_averages(a0, amps, orders, variance)
    Hp, Ha = _hessians(amps, G, grid.moments, cells, grid.n)
    cov = scale * np.linalg.inv(Hp)
    sigma_amps = np.sqrt(scale * np.diag(np.linalg.inv(Ha))[1:])
    return LatticeFit(
        phi=p[:2].copy(), theta=float(p[2]), kappa=float(p[3]), a0=float(a0), orders=orders,
        amps=amps, cov=cov, sigma_amps=sigma_amps, residual_rms=float(np.sqrt(ss / grid.n)),
        n_pixels=grid.n, iterations=it, converged=converged,
    )
