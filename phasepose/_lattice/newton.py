"""Newton's residual-curvature terms for the lattice fit (:mod:`phasepose._lattice.fit`).

Gauss-Newton approximates the Hessian of ``F = 1/2 sum w r^2`` (``r = image - mu``) by
``J^T W J``; the exact Hessian adds ``-sum w r d2mu/dp dq``. Where the model fits to the
noise, that term is of the order of the noise and Gauss-Newton converges in one or two
steps. Where it does not (a real lens's distortion makes the local period vary by a few
per cent over the field; dots that are not symmetric give harmonics whose phases are not
tied to the fundamentals'), the residual is large and structured, the term is not small,
and Gauss-Newton contracts only linearly (by a ratio of several tenths per step on a real
lens's image; on asymmetric dots its steps alternate between the pose and the amplitudes),
while Newton converges quadratically once near the optimum.

Every term comes from sums ``S_ab = sum w r x^a y^b e^{i Psi_m}`` (a + b <= 2) of the
residual's projections, which the passes over the pixels already make (and, for ``x^2``,
two more columns per component).

With ``Psi_m = omega_m . xi + n_m . phi`` and ``dPsi_m/dp = G_m (1, x, y)`` (the pose
design of :func:`phasepose._lattice.hessian.pose_design`):

- pose-pose: ``sum_m a_m [ G_m Re(S2_m) G_m^T + sum w r sin(Psi_m) d2Psi_m/dp dq ]``,
  with ``S2_m`` the 3 x 3 moments ``[[S, Sx, Sy], [Sx, Sxx, Sxy], [Sy, Sxy, Syy]]``, and
  ``d2Psi/dtheta2 = -omega . xi``, ``d2Psi/dtheta dkappa = (R90 omega) . xi / kappa``;
  (the affine parameters, on which the phases depend linearly, have no such terms);
- pose-amplitude ``a_m``: ``sum w r sin(Psi_m) dPsi_m/dp``;
- amplitude-amplitude and anything with ``a0``: none (the model is linear in them).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

__all__ = ["residual_curvature", "newton_step"]


def residual_curvature(amps, orders, omega, kappa: float, G, S, Sx, Sy, Sxx, Sxy, Syy):
    """The residual-curvature terms ``-sum w r d2mu`` of the Hessian of ``F``.

    Parameters
    ----------
    amps : ndarray (M,)
        Amplitudes (grey levels).
    orders : ndarray (M, 2) of int
        Harmonic orders.
    omega : ndarray (M, 2)
        Camera-frame frequencies of the components, rad/px.
    kappa : float
        Carrier wavenumber, rad/px.
    G : ndarray (M, P, 3)
        The pose design: rigid, ``P = 4`` (:func:`phasepose._lattice.hessian.pose_design`),
        or affine, ``P = 6`` (:func:`phasepose._lattice.hessian.affine_design`).
    S, Sx, Sy, Sxx, Sxy, Syy : ndarray (M,) complex
        ``sum w r m e^{i Psi_m}`` for the moments ``m = 1, x, y, x^2, x y, y^2`` (grey
        levels times px^0 .. px^2).

    Returns
    -------
    R : (P, P)
        Pose-pose terms, for the pose parameters of ``G``.
    C : (P, M)
        Pose-amplitude terms (the Hessian block of the pose against ``a_1 .. a_M``).
    """
    wx, wy = omega[:, 0], omega[:, 1]
    moments = np.array([[S, Sx, Sy], [Sx, Sxx, Sxy], [Sy, Sxy, Syy]]).real  # (3, 3, M)
    R = np.einsum("m,mpa,abm,mqb->pq", amps, G, moments, G)
    if G.shape[1] == 6:  # affine: the phases are linear in the parameters
        C = np.einsum("mpa,am->pm", G, np.array([S, Sx, Sy]).imag)
        return R, C
    R[2, 2] += float(np.sum(amps * (-wx * Sx - wy * Sy).imag))
    cross = float(np.sum(amps * (-wy * Sx + wx * Sy).imag)) / kappa
    R[2, 3] += cross
    R[3, 2] += cross
    C = np.empty((4, len(amps)))
    C[0] = orders[:, 0] * S.imag
    C[1] = orders[:, 1] * S.imag
    C[2] = (-wy * Sx + wx * Sy).imag
    C[3] = (wx * Sx + wy * Sy).imag / kappa
    return R, C


def newton_step(Hp, Ha, R, C, g, ga):
    """The joint Newton step of pose and amplitudes.

    Parameters
    ----------
    Hp : ndarray (P, P)
        Gauss-Newton Hessian of the pose parameters.
    Ha : ndarray (1+M, 1+M)
        Gauss-Newton Hessian of ``(a0, a_1 .. a_M)``.
    R, C : ndarray (P, P), (P, M)
        The residual-curvature terms (:func:`residual_curvature`).
    g, ga : ndarray (P,), (1+M,)
        Negative gradients of ``F`` for the pose and the linear parameters.

    Returns
    -------
    (dp, da) or None
        The steps of the pose (rad, rad, rad, rad/px; or rad, rad and rad/px for affine
        parameters) and of ``(a0, a_1 .. a_M)`` (grey levels); None where the Hessian is
        not positive definite (far from the optimum, where only Gauss-Newton is safe).
    """
    P = Hp.shape[0]
    n = P + Ha.shape[0]
    H = np.zeros((n, n))
    H[:P, :P] = Hp + R
    H[P:, P:] = Ha
    H[:P, P + 1:] = C
    H[P + 1:, :P] = C.T
    # Equilibrate before the test: the blocks' scales differ by many orders of magnitude.
    d = 1.0 / np.sqrt(np.abs(np.diag(H)))
    Hs = H * d[:, None] * d[None, :]
    try:
        factor = scipy.linalg.cho_factor(Hs)
    except np.linalg.LinAlgError:
        return None
    x = scipy.linalg.cho_solve(factor, np.concatenate([g, ga]) * d) * d
    return x[:P], x[P:]
