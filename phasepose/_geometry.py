"""Plane rotations, the quarter-turn symmetry of a square lattice, and the local pose of an
affine map (its polar decomposition)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["rotation_matrix", "rotation_derivative", "reduce_quarter_turn", "quarter_turn_matrix",
           "turn_phases", "wrap_angle", "LocalPose", "local_pose", "local_pose_derivatives"]

# The quarter turn S = R(pi/2) and its powers S^k, k = 0..3 (no negative zeros).
_QUARTER_TURNS = (((1.0, 0.0), (0.0, 1.0)), ((0.0, -1.0), (1.0, 0.0)),
                  ((-1.0, 0.0), (0.0, -1.0)), ((0.0, 1.0), (-1.0, 0.0)))


def rotation_matrix(theta: float) -> np.ndarray:
    """Rotation ``R(theta) = [[cos, -sin], [sin, cos]]``.

    Parameters
    ----------
    theta : float
        Angle from the camera ``x`` axis towards its ``y`` axis, rad.

    Returns
    -------
    numpy.ndarray, shape (2, 2)
        ``R(theta)``, which maps pattern coordinates to camera coordinates
        (``docs/conventions.md``).

    Examples
    --------
    >>> rotation_matrix(0.0)
    array([[ 1., -0.],
           [ 0.,  1.]])
    """
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def rotation_derivative(theta: float) -> np.ndarray:
    """Derivative of :func:`rotation_matrix` by the angle.

    Parameters
    ----------
    theta : float
        Angle, rad.

    Returns
    -------
    numpy.ndarray, shape (2, 2)
        ``dR/dtheta = [[-sin, -cos], [cos, -sin]]``, 1/rad.
    """
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[-s, -c], [c, -s]])


def reduce_quarter_turn(theta: float) -> tuple[float, int]:
    """Reduce an angle to ``(-pi/4, pi/4]`` by quarter turns.

    A square lattice looks the same after a quarter turn: ``theta`` and
    ``theta - k pi/2`` describe the same lattice, with its axes relabelled.

    Parameters
    ----------
    theta : float
        Angle, rad.

    Returns
    -------
    reduced : float
        ``theta - k pi/2`` in ``(-pi/4, pi/4]``, rad.
    k : int
        The number of quarter turns taken off.

    Examples
    --------
    >>> reduce_quarter_turn(1.0)
    (-0.5707963267948966, 1)
    """
    k = math.floor((theta + math.pi / 4) / (math.pi / 2))
    theta = theta - (math.pi / 2) * k
    if theta <= -math.pi / 4:  # rounding at the lower end of the range
        theta += math.pi / 2
        k -= 1
    return theta, k


def quarter_turn_matrix(k: int) -> np.ndarray:
    """The signed permutation that relabels the lattice axes after ``k`` quarter turns.

    Parameters
    ----------
    k : int
        Quarter turns, any sign.

    Returns
    -------
    numpy.ndarray, shape (2, 2)
        ``R(pi/2)^k``, a new float array of 0 and +-1.

    Examples
    --------
    >>> quarter_turn_matrix(-1)
    array([[ 0.,  1.],
           [-1.,  0.]])
    """
    return np.array(_QUARTER_TURNS[k % 4])


def turn_phases(phi, k: int) -> np.ndarray:
    """The phases of the two fundamentals after the lattice axes are relabelled by ``k``
    quarter turns (:func:`reduce_quarter_turn`).

    Parameters
    ----------
    phi : array_like (2,)
        Phases, rad.
    k : int
        Quarter turns, any sign.

    Returns
    -------
    numpy.ndarray (2,)
        ``R(pi/2)^k phi``, rad, a new array: each quarter turn maps ``(phi1, phi2)`` to
        ``(-phi2, phi1)``, exactly (sign changes and swaps only).
    """
    phi = np.array(phi, dtype=float)
    for _ in range(k % 4):
        phi = np.array([-phi[1], phi[0]])
    return phi


def wrap_angle(theta: float) -> float:
    """An angle wrapped into ``(-pi, pi]``.

    Parameters
    ----------
    theta : float
        Angle, rad.

    Returns
    -------
    float
        The same direction in ``(-pi, pi]``, rad.
    """
    theta = math.atan2(math.sin(theta), math.cos(theta))
    if theta <= -math.pi:
        theta += 2 * math.pi
    return theta


@dataclass(frozen=True)
class LocalPose:
    """The polar decomposition ``J = Q P`` of a local map from pixels to the pattern.

    Attributes
    ----------
    theta : float
        ``Q = R(theta)^T``, rad: the rotation of the pattern in the camera frame.
    scale : float
        ``sqrt(det J)``, the mean scale (um/px for ``J`` in um/px).
    stretch : numpy.ndarray (2, 2)
        ``P = Q^T J``, symmetric positive definite (camera-frame axes).
    anisotropy : float
        ``(P00 - P11) / (P00 + P11)``: the relative difference of the scales along the
        camera's ``x`` and ``y`` axes (a pixel aspect or a tilt about a camera axis).
    shear : float
        ``2 P01 / (P00 + P11)``: the symmetric shear; the images of two perpendicular
        pattern axes are ``2 shear`` rad from perpendicular.
    tilt : float
        ``acos(s2 / s1)`` for the singular values ``s1 >= s2`` of ``P``, rad: the tilt of
        a target plane seen orthographically. Its sign is not known (tilts by ``+tau`` and
        ``-tau`` project alike).
    tilt_direction : float
        Direction of ``s1``'s singular vector in the camera frame, in ``(-pi/2, pi/2]``,
        rad: the direction in which the target is foreshortened (its slope); the tilt's
        axis of rotation is perpendicular to it.
    """

    theta: float
    scale: float
    stretch: np.ndarray
    anisotropy: float
    shear: float
    tilt: float
    tilt_direction: float


def local_pose(J) -> LocalPose:
    """The local pose of an affine map from pixels to the pattern (``docs/conventions.md``).

    Parameters
    ----------
    J : array_like (2, 2)
        ``dp/dx``, pattern coordinates per pixel (um/px), with positive determinant.

    Returns
    -------
    LocalPose
        ``theta = atan2(J01 - J10, J00 + J11)`` (the nearest rotation: a symmetric stretch
        does not turn it), ``scale = sqrt(det J)`` and the stretch.

    Raises
    ------
    ValueError
        ``det J <= 0`` (a mirror image or a degenerate map).

    Examples
    --------
    >>> lp = local_pose(0.5 * rotation_matrix(0.1).T)
    >>> round(lp.theta, 12), round(lp.scale, 12), round(lp.tilt, 12)
    (0.1, 0.5, 0.0)
    """
    J = np.asarray(J, dtype=float)
    det = float(np.linalg.det(J))
    if not det > 0:
        raise ValueError(f"the local map has determinant {det:g} <= 0: not a pose (a mirror image?)")
    theta = math.atan2(J[0, 1] - J[1, 0], J[0, 0] + J[1, 1])
    P = rotation_matrix(theta) @ J  # Q^T J with Q = R(theta)^T
    P = 0.5 * (P + P.T)  # symmetric up to rounding
    tr = P[0, 0] + P[1, 1]
    w, v = np.linalg.eigh(P)  # ascending; P is positive definite
    direction = math.atan2(v[1, 1], v[0, 1])
    if direction <= -math.pi / 2:
        direction += math.pi
    elif direction > math.pi / 2:
        direction -= math.pi
    return LocalPose(theta=theta, scale=math.sqrt(det), stretch=P, anisotropy=float((P[0, 0] - P[1, 1]) / tr),
                     shear=float(2 * P[0, 1] / tr), tilt=math.acos(min(1.0, float(w[0] / w[1]))),
                     tilt_direction=direction)


def local_pose_derivatives(J) -> tuple[np.ndarray, np.ndarray]:
    """Derivatives of the local pose's ``theta`` and ``scale`` by the entries of ``J``.

    Parameters
    ----------
    J : array_like (2, 2)
        As for :func:`local_pose`.

    Returns
    -------
    dtheta : numpy.ndarray (2, 2)
        ``dtheta / dJ_ab``, rad per (um/px).
    dscale : numpy.ndarray (2, 2)
        ``dscale / dJ_ab = scale / 2 (J^-1)_ba``, dimensionless.
    """
    J = np.asarray(J, dtype=float)
    n, d = J[0, 1] - J[1, 0], J[0, 0] + J[1, 1]
    dtheta = np.array([[-n, d], [-d, -n]]) / (n * n + d * d)
    scale = math.sqrt(float(np.linalg.det(J)))
    return dtheta, 0.5 * scale * np.linalg.inv(J).T
