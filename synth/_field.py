"""The non-rigid field: lens distortion, target tilt, non-square pixels, and its truth.

The map from an observed pixel to the pattern (docs/conventions.md, "The field model"),
pixel coordinates ``x`` in px relative to the image centre:

1. lens (a :class:`Distortion` of the camera): observed ``x_d`` to ideal ``x_u``,
   ``x_u = c + (x_d - c) (1 + k1 rho^2 + k2 rho^4) + r_n rho^2 (s1, s2)``,
   ``rho = |x_d - c| / r_n`` (radial terms and a thin prism);
2. pixel pitch: camera point ``X = s diag(1/sqrt(a), sqrt(a)) x_u`` (um), ``s`` the
   camera's ``pixel_size_um`` (the geometric mean of the two pitches) and ``a`` its
   ``pixel_aspect`` (row pitch over column pitch);
3. tilt (orthographic): the target plane is turned by the rotation vector
   ``(tilt_x, tilt_y, 0)`` (rad, about the camera's x and y axes, right-handed with
   ``z = x cross y`` pointing away from the camera), the smallest rotation that gives the
   plane its normal; its projection ``T`` onto the image plane is symmetric, ``T = k k^T +
   cos(tau) m m^T`` with ``tau = |tilt|``, ``k`` the unit tilt axis and ``m`` perpendicular
   to it, so a point ``Y`` of the plane is seen at ``X = T Y``;
4. pose: pattern point ``p`` lies at ``Y = R(theta) p + t`` in the plane.

So ``p(x_d) = R^T (T^-1 s A x_u(x_d) - t)``, and with no lens, no tilt and square pixels
it is the rigid pose of docs/conventions.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Distortion", "FieldMap", "LocalPose", "check_tilt", "tilt_projection"]

#: Largest |k1|, |k2| accepted (a lens that moves points by more than the frame is a typo).
K_MAX = 10.0
#: Largest tilt accepted, rad: beyond it the foreshortening (cos tau < 0.17) is no microscope.
TILT_MAX = math.radians(80.0)


def _finite(name, value, lo=-math.inf, hi=math.inf, unit=""):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number (got {value!r})") from None
    if not (math.isfinite(v) and lo <= v <= hi):
        rng = f" in [{lo}, {hi}]{(' ' + unit) if unit else ''}" if math.isfinite(lo) or math.isfinite(hi) else ""
        raise ValueError(f"{name} must be a finite number{rng} (got {value!r})")
    return v


def _pair(name, value, unit):
    try:
        a, b = value
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be two numbers ({unit}) (got {value!r})") from None
    return (_finite(f"{name}[0]", a, unit=unit), _finite(f"{name}[1]", b, unit=unit))


@dataclass(frozen=True)
class Distortion:
    """Lens distortion about a centre: the map from observed to ideal pixels.

    ``x_u = c + (x_d - c) (1 + k1 rho^2 + k2 rho^4) + radius_px rho^2 (s1, s2)``,
    ``rho = |x_d - c| / radius_px``, with ``x_d`` the observed and ``x_u`` the ideal
    (undistorted) pixel position, both in px relative to the image centre
    (docs/conventions.md, "The field model"; the same map as ``phasepose.CameraCalibration``).
    ``k1 > 0`` is barrel distortion: observed points lie closer to the centre than ideal
    ones; a centred lens moves an ideal point at the frame's corner by about
    ``k1 * radius_px`` px. ``(s1, s2)`` is a thin prism (a tilted lens element or sensor):
    a point at ``rho = 1`` moves by ``radius_px (s1, s2)`` px, along one direction
    everywhere.

    Parameters
    ----------
    k1 : float
        Coefficient of ``rho^2``, dimensionless, ``|k1| <= 10``.
    k2 : float
        Coefficient of ``rho^4``, dimensionless, ``|k2| <= 10``.
    center_px : (float, float)
        Distortion centre ``(cx, cy)``, px relative to the image centre.
    radius_px : float, optional
        Normalising radius ``r_n``, px (``> 0``). ``None``: the frame's half-diagonal
        ``0.5 * hypot(W, H)``, resolved (and stored) when a :class:`synth.Camera` of a known
        shape is built with this distortion, so that it never changes silently.
    s1, s2 : float
        Thin-prism coefficients, dimensionless, ``|s| < 0.06``.

    Raises
    ------
    ValueError
        A coefficient that is not finite or out of range, a bad centre or radius.

    Examples
    --------
    >>> import numpy as np, synth
    >>> lens = synth.Distortion(k1=0.003, radius_px=667.0)
    >>> np.round(lens.undistort([667.0, 0.0]), 6)
    array([669.001,   0.   ])
    """

    k1: float = 0.0
    k2: float = 0.0
    center_px: tuple = (0.0, 0.0)
    radius_px: float | None = None
    s1: float = 0.0
    s2: float = 0.0

    def __post_init__(self):
        set_ = lambda name, v: object.__setattr__(self, name, v)
        set_("k1", _finite("distortion k1", self.k1, -K_MAX, K_MAX))
        set_("k2", _finite("distortion k2", self.k2, -K_MAX, K_MAX))
        set_("s1", _finite("distortion s1", self.s1, -0.06, 0.06))
        set_("s2", _finite("distortion s2", self.s2, -0.06, 0.06))
        if math.hypot(self.s1, self.s2) >= 0.06:
            raise ValueError(f"distortion prism (s1, s2) = ({self.s1}, {self.s2}) must have |s| < 0.06")
        set_("center_px", _pair("distortion center_px", self.center_px, "px"))
        if self.radius_px is not None:
            r = _finite("distortion radius_px", self.radius_px, unit="px")
            if r <= 0:
                raise ValueError(f"distortion radius_px must be > 0 px (got {self.radius_px!r}); "
                                 "None means the frame's half-diagonal")
            set_("radius_px", r)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def barrel(cls, corner_shift_px: float, shape, center_px=(0.0, 0.0), k2: float = 0.0) -> Distortion:
        """Barrel distortion that moves a point at ``r_n`` from the centre by a given shift.

        ``k1 = corner_shift_px / r_n`` with ``r_n`` the half-diagonal of ``shape``: a centred
        lens then moves the frame's corners by ``corner_shift_px`` (with ``k2 = 0``); an
        off-centre one moves the far corners more.

        Parameters
        ----------
        corner_shift_px : float
            Shift at distance ``r_n`` from the distortion centre, px (negative:
            pincushion).
        shape : (int, int)
            Frame shape ``(H, W)``, px.
        center_px : (float, float)
            Distortion centre, px relative to the image centre.
        k2 : float
            Coefficient of ``rho^4``, dimensionless.

        Returns
        -------
        Distortion
            With ``radius_px`` set to the half-diagonal of ``shape``.

        Examples
        --------
        >>> import synth
        >>> round(synth.Distortion.barrel(2.0, (856, 1024)).k1, 6)
        0.002997
        """
        h, w = (int(v) for v in shape)
        r_n = 0.5 * math.hypot(w, h)
        shift = _finite("corner_shift_px", corner_shift_px, unit="px")
        return cls(k1=shift / r_n, k2=k2, center_px=center_px, radius_px=r_n)

    @classmethod
    def from_dict(cls, d: dict) -> Distortion:
        """The distortion written by :meth:`to_dict`.

        Parameters
        ----------
        d : dict
            ``k1``, ``k2``, ``s1``, ``s2`` (dimensionless), ``center_px`` (px, two numbers)
            and ``radius_px`` (px or ``None``); missing keys take the defaults.

        Returns
        -------
        Distortion

        Raises
        ------
        ValueError
            Unknown keys or invalid values.
        """
        if not isinstance(d, dict):
            raise ValueError(f"a distortion must be a dict with k1, k2, center_px, radius_px (got {d!r})")  # noqa: TRY004
        unknown = sorted(set(d) - {"k1", "k2", "center_px", "radius_px", "s1", "s2"})
        if unknown:
            raise ValueError(f"unknown distortion key(s) {unknown}; known: k1, k2, center_px, radius_px, s1, s2")
        return cls(**d)

    def to_dict(self) -> dict:
        """The parameters as plain Python values (JSON-ready).

        Returns
        -------
        dict
            ``k1``, ``k2``, ``center_px`` (a list, px), ``radius_px`` (px or ``None``), and
            ``s1``, ``s2`` where the prism is not nil.
        """
        d = {"k1": self.k1, "k2": self.k2, "center_px": list(self.center_px), "radius_px": self.radius_px}
        if self.s1 or self.s2:
            d.update(s1=self.s1, s2=self.s2)
        return d

    # ------------------------------------------------------------------ the map
    def resolved(self, shape) -> Distortion:
        """This distortion with ``radius_px`` fixed (the half-diagonal of ``shape`` if unset).

        Parameters
        ----------
        shape : (int, int)
            Frame shape ``(H, W)``, px.

        Returns
        -------
        Distortion
        """
        if self.radius_px is not None:
            return self
        h, w = shape
        return Distortion(self.k1, self.k2, self.center_px, 0.5 * math.hypot(w, h), self.s1, self.s2)

    def _radius(self):
        if self.radius_px is None:
            raise ValueError("distortion radius_px is not set: give radius_px, or resolve it with "
                             "distortion.resolved(shape) (a synth.Camera does so)")
        return self.radius_px

    def undistort(self, x_d) -> np.ndarray:
        """Ideal pixel positions of observed ones.

        Parameters
        ----------
        x_d : array_like, shape (..., 2)
            Observed positions ``(x, y)``, px relative to the image centre.

        Returns
        -------
        numpy.ndarray, shape (..., 2)
            Ideal positions ``x_u``, px relative to the image centre.

        Raises
        ------
        ValueError
            If ``radius_px`` is not set, or ``x_d`` does not end in an axis of 2.
        """
        x = np.asarray(x_d, dtype=float)
        if x.shape[-1:] != (2,):
            raise ValueError(f"x_d must have shape (..., 2) px (got {x.shape})")
        d = x - np.asarray(self.center_px)
        r2 = (d[..., 0] ** 2 + d[..., 1] ** 2) / self._radius() ** 2
        f = 1.0 + r2 * (self.k1 + self.k2 * r2)
        out = np.asarray(self.center_px) + d * f[..., None]
        if self.s1 or self.s2:
            out = out + self._radius() * r2[..., None] * np.array([self.s1, self.s2])
        return out

    def jacobian(self, x_d) -> np.ndarray:
        """``d x_u / d x_d`` at observed positions (closed form).

        Parameters
        ----------
        x_d : array_like, shape (..., 2)
            Observed positions, px relative to the image centre.

        Returns
        -------
        numpy.ndarray, shape (..., 2, 2)
            ``J[..., i, j] = d x_u[i] / d x_d[j]``, dimensionless.
        """
        x = np.asarray(x_d, dtype=float)
        d = x - np.asarray(self.center_px)
        rn2 = self._radius() ** 2
        r2 = (d[..., 0] ** 2 + d[..., 1] ** 2) / rn2
        f = 1.0 + r2 * (self.k1 + self.k2 * r2)
        df = (self.k1 + 2.0 * self.k2 * r2) * (2.0 / rn2)  # d f / d (|d|^2) * 2
        out = df[..., None, None] * d[..., :, None] * d[..., None, :]
        out[..., 0, 0] += f
        out[..., 1, 1] += f
        if self.s1 or self.s2:  # d (r_n rho^2 s) / d x_d = 2 s d^T / r_n
            out += (2.0 / self._radius()) * np.array([self.s1, self.s2])[:, None] * d[..., None, :]
        return out

    def check_frame(self, shape) -> None:
        """Raise if the map folds over (is not one-to-one) anywhere over the frame.

        The radial map ``r -> r (1 + k1 rho^2 + k2 rho^4)`` must increase out to the frame
        corner farthest from the centre (``1 + 3 k1 rho^2 + 5 k2 rho^4 > 0``).

        Parameters
        ----------
        shape : (int, int)
            Frame shape ``(H, W)``, px.

        Raises
        ------
        ValueError
            If the map folds over within the frame.
        """
        h, w = shape
        cx, cy = self.center_px
        r_far = max(math.hypot(sx * (w / 2.0) - cx, sy * (h / 2.0) - cy) for sx in (-1, 1) for sy in (-1, 1))
        rho2 = np.linspace(0.0, (r_far / self._radius()) ** 2, 2001)
        # the prism's derivative, 2 |s| rho, can only take from the radial slope
        slope = 1.0 + 3.0 * self.k1 * rho2 + 5.0 * self.k2 * rho2**2 - 2.0 * math.hypot(self.s1, self.s2) * np.sqrt(rho2)
        if slope.min() <= 0.05:
            raise ValueError(f"distortion k1={self.k1}, k2={self.k2} (radius_px={self.radius_px}) folds the image "
                             f"over within the frame {tuple(shape)} (1 + 3 k1 rho^2 + 5 k2 rho^4 reaches "
                             f"{slope.min():.3g} <= 0.05); use smaller coefficients")


def check_tilt(tilt) -> tuple[float, float]:
    """``tilt`` as two finite floats ``(tilt_x_rad, tilt_y_rad)``, or ``(0, 0)`` for ``None``.

    Parameters
    ----------
    tilt : (float, float) or None
        Rotation vector of the target plane about the camera's x and y axes, rad; its
        length (the tilt angle) at most 80 degrees.

    Returns
    -------
    (float, float)
        ``(tilt_x_rad, tilt_y_rad)``.

    Raises
    ------
    ValueError
        Not two finite numbers, or a tilt beyond 80 degrees.

    Examples
    --------
    >>> check_tilt((0.01, 0))
    (0.01, 0.0)
    """
    if tilt is None:
        return (0.0, 0.0)
    tx, ty = _pair("tilt", tilt, "rad")
    if math.hypot(tx, ty) > TILT_MAX:
        raise ValueError(f"tilt must be at most {TILT_MAX:.4f} rad (80 deg) in total (got {tilt!r} rad)")
    return (tx, ty)


def tilt_projection(tilt) -> np.ndarray:
    """Orthographic projection ``T`` (2x2, symmetric) of a target plane tilted by ``tilt``.

    Parameters
    ----------
    tilt : (float, float) or None
        ``(tilt_x_rad, tilt_y_rad)``, the rotation vector of the plane (:func:`check_tilt`).

    Returns
    -------
    numpy.ndarray, shape (2, 2)
        ``T = k k^T + cos(tau) m m^T``: a plane point ``Y`` (um) is seen at ``X = T Y``;
        the identity for no tilt. ``T`` is the same for ``tilt`` and ``-tilt``.
    """
    tx, ty = check_tilt(tilt)
    tau = math.hypot(tx, ty)
    if tau == 0.0:
        return np.eye(2)
    k = np.array([tx, ty]) / tau
    m = np.array([-k[1], k[0]])
    return np.outer(k, k) + math.cos(tau) * np.outer(m, m)


def _rot(theta):
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


class FieldMap:
    """The map from observed pixels (px, relative to the image centre) to the pattern (um).

    ``p(x_d) = M x_u(x_d) - R^T t`` with ``M = R^T T^-1 s A`` (module docstring).
    """

    def __init__(self, pose, camera, tilt=None):
        x_um, y_um, theta = pose
        self.theta = float(theta)
        self.pixel_size_um = camera.pixel_size_um
        tilt = check_tilt(tilt)
        a = camera.pixel_aspect
        pitch = camera.pixel_size_um * np.diag([1.0 / math.sqrt(a), math.sqrt(a)])
        rt = _rot(theta).T
        self.M = rt @ np.linalg.inv(tilt_projection(tilt)) @ pitch
        self.offset = -(rt @ np.array([x_um, y_um]))
        lens = camera.distortion
        # A lens with no coefficients is the identity, whatever its centre.
        self.lens = None if lens is None or (lens.k1 == 0.0 and lens.k2 == 0.0 and lens.s1 == 0.0 and lens.s2 == 0.0) \
            else lens
        self.rigid = self.lens is None and tilt == (0.0, 0.0) and a == 1.0

    def ideal(self, xd, yd):
        """Ideal pixel coordinates of observed ones (arrays broadcast), px."""
        if self.lens is None:
            return np.asarray(xd, dtype=float), np.asarray(yd, dtype=float)
        x = np.stack(np.broadcast_arrays(np.asarray(xd, float), np.asarray(yd, float)), axis=-1)
        xu = self.lens.undistort(x)
        return xu[..., 0], xu[..., 1]

    def pattern_um(self, xd, yd, offset=None):
        """Pattern coordinates ``(u, v)`` (um) of observed pixel coordinates (px).

        ``offset`` replaces the constant ``-R^T t`` (e.g. reduced modulo the period).
        """
        xu, yu = self.ideal(xd, yd)
        o = self.offset if offset is None else offset
        m = self.M
        return m[0, 0] * xu + m[0, 1] * yu + o[0], m[1, 0] * xu + m[1, 1] * yu + o[1]

    def jacobian(self, xd, yd) -> np.ndarray:
        """``dp / dx_d`` (um/px), shape ``broadcast(xd, yd).shape + (2, 2)``."""
        if self.lens is None:
            shape = np.broadcast(np.asarray(xd), np.asarray(yd)).shape
            return np.broadcast_to(self.M, shape + (2, 2)).copy()
        x = np.stack(np.broadcast_arrays(np.asarray(xd, float), np.asarray(yd, float)), axis=-1)
        return self.M @ self.lens.jacobian(x)


@dataclass(frozen=True, eq=False)
class LocalPose:
    """The pose of a pattern as seen at the image centre through a non-rigid field.

    Attributes
    ----------
    center_um : (float, float)
        Pattern point seen at the image centre (observed pixel ``x_d = 0``), um.
    theta_rad : float
        Rotation of the local map there: ``J = Q P`` (polar decomposition) with
        ``Q = R(theta)^T``, i.e. ``atan2(J01 - J10, J00 + J11)``, rad.
    pixel_size_um : float
        Mean local scale ``sqrt(det J)``, um per px.
    jacobian : numpy.ndarray, shape (2, 2)
        ``J = dp / dx_d`` at the image centre, um/px, lens included (read-only).
    """

    center_um: tuple
    theta_rad: float
    pixel_size_um: float
    jacobian: np.ndarray

    def __post_init__(self):
        j = np.array(self.jacobian, dtype=float)
        j.setflags(write=False)
        object.__setattr__(self, "jacobian", j)

    @property
    def stretch(self) -> np.ndarray:
        """``P = Q^T J`` (2x2, symmetric positive definite), um/px."""
        c, s = math.cos(self.theta_rad), math.sin(self.theta_rad)
        q = np.array([[c, s], [-s, c]])  # R(theta)^T
        return q.T @ self.jacobian

    @property
    def tilt_rad(self) -> float:
        """Tilt angle ``acos(s2 / s1)`` from the singular values ``s1 >= s2`` of ``J``, rad.

        The sign of a tilt cannot be seen in an orthographic image (``+tau`` and ``-tau``
        project alike). With square pixels and no lens this is the target's tilt; the
        tilt axis is the direction of the *smaller* singular value of the stretch ``P``
        in the image (a tilted plane is foreshortened across its axis, so one pixel covers
        more of the pattern there).
        """
        sv = np.linalg.svd(self.jacobian, compute_uv=False)
        return float(math.acos(min(1.0, sv[1] / sv[0])))
