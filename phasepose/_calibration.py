"""The camera's lens: radial distortion about a centre, a thin prism, and its JSON file.

The map from an observed (distorted) pixel position ``x_d`` to the ideal one ``x_u``,
both px from the image centre (``docs/conventions.md``)::

    x_u = c + (x_d - c) (1 + k1 rho^2 + k2 rho^4) + r_n rho^2 (s1, s2),    rho = |x_d - c| / r_n

(``docs/method.md``, "Lens distortion"; ``docs/lens.md``). The radial part keeps the
direction from the centre; the thin-prism part ``(s1, s2)`` (a lens element or the sensor
tilted against the optical axis; Weng, Cohen and Herniou, IEEE PAMI 14(10), 1992) moves
every point along one direction by an amount growing with ``rho^2``, the one quadratic field
of a lens that a shift of the centre (which is what a decentring term is, to first order)
does not make. The functions here are the map, its inverse and its Jacobian;
:class:`CameraCalibration` holds the six numbers with their covariance.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "CALIBRATION_FORMAT",
    "CALIBRATION_VERSION",
    "CameraCalibration",
    "half_diagonal",
    "radial_distort",
    "radial_jacobian",
    "radial_undistort",
]

#: The ``format`` key of a calibration file.
CALIBRATION_FORMAT = "phasepose.CameraCalibration"
#: The version of the calibration file format written.
CALIBRATION_VERSION = 2
# Names of the lens parameters, in the order of the covariance matrix (version 1 files have
# the first four: no prism).
_PARAMS = ("k1", "k2", "center_x_px", "center_y_px", "s1", "s2")


def half_diagonal(shape) -> float:
    """Half the diagonal of an ``(H, W)`` frame, px (the default normalising radius)."""
    H, W = shape
    return 0.5 * math.hypot(W, H)


def radial_undistort(x_d, k1: float, k2: float, center, radius: float, prism=(0.0, 0.0)) -> np.ndarray:
    """``x_u`` of observed positions ``x_d`` (..., 2), px (module docstring); ``prism`` ``(s1, s2)``."""
    x_d = np.asarray(x_d, dtype=float)
    c = np.asarray(center, dtype=float)
    d = x_d - c
    r2 = np.sum(d * d, axis=-1, keepdims=True) / radius**2
    out = c + d * (1.0 + k1 * r2 + k2 * r2 * r2)
    if prism[0] or prism[1]:
        out = out + radius * r2 * np.asarray(prism, dtype=float)
    return out


def radial_distort(x_u, k1: float, k2: float, center, radius: float, prism=(0.0, 0.0), *, tol: float = 1e-12,
                   max_iter: int = 50) -> np.ndarray:
    """``x_d`` of ideal positions ``x_u`` (..., 2), px: the inverse of :func:`radial_undistort`.

    Without a prism the radius ``r_d`` solves ``r_d (1 + k1 rho^2 + k2 rho^4) = r_u``
    (Newton's method on the radius alone: the radial map keeps the direction from the
    centre). With one, Newton's method on the whole map from the radial map's inverse
    (the prism's derivative is ``2 |s| rho``, a few 1e-3 for any real lens: the start is
    within the prism's displacement, and each step squares the error).

    Raises
    ------
    ValueError
        The map is not invertible there (its radial derivative vanishes within the radius
        of a point: a distortion too strong for the field).
    """
    x_u = np.asarray(x_u, dtype=float)
    if prism[0] or prism[1]:
        s = np.asarray(prism, dtype=float)
        if 2.0 * math.hypot(*s) * 4.0 >= 0.5:  # the contraction over rho <= 4
            raise ValueError(f"the thin-prism distortion {tuple(prism)} is too large to invert (|s| < 0.06)")
        c = np.asarray(center, dtype=float)
        x = radial_distort(x_u, k1, k2, center, radius, tol=tol, max_iter=max_iter)
        dx, dy = x[..., 0] - c[0], x[..., 1] - c[1]  # the components apart: a 2 x 2 Newton step in closed form
        ux, uy = x_u[..., 0] - c[0], x_u[..., 1] - c[1]
        for _ in range(max_iter):
            r2 = (dx * dx + dy * dy) / radius**2
            f = 1.0 + r2 * (k1 + k2 * r2)
            g = (k1 + 2.0 * k2 * r2) * (2.0 / radius**2)  # d f / d |d|^2 times 2
            h = 2.0 / radius
            fx = dx * f + radius * s[0] * r2 - ux
            fy = dy * f + radius * s[1] * r2 - uy
            j00 = f + g * dx * dx + h * s[0] * dx
            j01 = g * dx * dy + h * s[0] * dy
            j10 = g * dx * dy + h * s[1] * dx
            j11 = f + g * dy * dy + h * s[1] * dy
            det = j00 * j11 - j01 * j10
            if np.any(det <= 0.01):
                raise ValueError("the lens distortion is not invertible over the field (k1, k2 or the prism "
                                 "too large for the image size)")
            sx, sy = (j11 * fx - j01 * fy) / det, (j00 * fy - j10 * fx) / det
            dx, dy = dx - sx, dy - sy
            if max(np.max(np.abs(sx), initial=0.0), np.max(np.abs(sy), initial=0.0)) < 1e-10:
                break
        return np.stack([dx + c[0], dy + c[1]], axis=-1)
    c = np.asarray(center, dtype=float)
    d = x_u - c
    ru = np.sqrt(np.sum(d * d, axis=-1)) / radius
    r = ru.copy()
    for _ in range(max_iter):
        r2 = r * r
        f = r * (1.0 + k1 * r2 + k2 * r2 * r2) - ru
        df = 1.0 + 3.0 * k1 * r2 + 5.0 * k2 * r2 * r2
        if np.any(df <= 0.1):
            raise ValueError("the lens distortion is not invertible over the field (k1, k2 too large "
                             "for the image size)")
        step = f / df
        r = r - step
        if np.max(np.abs(step), initial=0.0) < tol:
            break
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(ru > 0, r / np.where(ru > 0, ru, 1.0), 1.0)
    return c + d * scale[..., None]


def radial_jacobian(x_d, k1: float, k2: float, center, radius: float, prism=(0.0, 0.0)) -> np.ndarray:
    """``d x_u / d x_d`` at observed positions ``x_d`` (..., 2): (..., 2, 2), symmetric without a prism."""
    x_d = np.asarray(x_d, dtype=float)
    d = x_d - np.asarray(center, dtype=float)
    r2 = np.sum(d * d, axis=-1) / radius**2
    f = 1.0 + k1 * r2 + k2 * r2 * r2
    df = (k1 + 2.0 * k2 * r2) * 2.0 / radius**2  # d f / d |d|^2 times 2
    J = f[..., None, None] * np.eye(2) + df[..., None, None] * d[..., :, None] * d[..., None, :]
    if prism[0] or prism[1]:
        J = J + (2.0 / radius) * np.asarray(prism, dtype=float)[:, None] * d[..., None, :]
    return J


def _finite(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number (got {value!r})") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite (got {value!r})")
    return v


@dataclass(frozen=True)
class CameraCalibration:
    """The lens of a camera: radial distortion about a centre and a thin prism (``docs/lens.md``).

    The map from an observed pixel position ``x_d`` to the ideal one ``x_u`` (both px from
    the image centre, ``docs/conventions.md``)::

        x_u = c + (x_d - c) (1 + k1 rho^2 + k2 rho^4) + radius_px rho^2 (s1, s2),
        rho = |x_d - c| / radius_px

    ``k1 > 0`` is barrel distortion: a centred lens moves an ideal point near the corner
    of the frame by about ``k1 * radius_px`` px towards the centre. The thin prism moves a
    point at ``rho = 1`` by ``radius_px (s1, s2)`` px, along the same direction everywhere.

    Parameters
    ----------
    k1, k2 : float
        Radial distortion coefficients, dimensionless.
    center_px : (float, float)
        Distortion centre ``c = (cx, cy)``, px from the image centre.
    radius_px : float, optional
        Normalising radius ``r_n``, px; default the half-diagonal of ``shape_px``
        (one of the two is needed).
    shape_px : (int, int), optional
        ``(H, W)`` of the frames the calibration is for, px; when given, images of another
        shape are refused (the image centre, and so the distortion centre, would move).
    covariance : array_like (6, 6) or (4, 4), optional
        Covariance of ``(k1, k2, cx, cy, s1, s2)`` (dimensionless^2, px^2); a 4 x 4 one is
        that of ``(k1, k2, cx, cy)``, the prism taken as exact.
    frames : int
        Number of frames the calibration was estimated from (0: given by hand).
    s1, s2 : float
        Thin-prism coefficients, dimensionless (``|s| < 0.06``).

    Raises
    ------
    ValueError
        A value that is not a finite number, a non-positive radius, neither ``radius_px``
        nor ``shape_px``, a covariance of the wrong shape, a prism of ``|s| >= 0.06``.

    See Also
    --------
    calibrate : the calibration from images of a target.

    Examples
    --------
    >>> cal = CameraCalibration(k1=0.003, shape_px=(856, 1024))
    >>> round(cal.radius_px, 3)
    667.329
    >>> x_u = cal.undistort([[500.0, 400.0]])
    >>> bool(np.allclose(cal.distort(x_u), [[500.0, 400.0]]))
    True
    """

    k1: float = 0.0
    k2: float = 0.0
    center_px: tuple[float, float] = (0.0, 0.0)
    radius_px: float | None = None
    shape_px: tuple[int, int] | None = None
    covariance: np.ndarray | None = field(default=None, compare=False)
    frames: int = 0
    s1: float = 0.0
    s2: float = 0.0

    def __post_init__(self):
        set_ = object.__setattr__
        set_(self, "k1", _finite("k1", self.k1))
        set_(self, "k2", _finite("k2", self.k2))
        set_(self, "s1", _finite("s1", self.s1))
        set_(self, "s2", _finite("s2", self.s2))
        if math.hypot(self.s1, self.s2) >= 0.06:
            raise ValueError(f"the thin prism (s1, s2) = ({self.s1}, {self.s2}) is too large (|s| < 0.06: a real "
                             "lens has a few 1e-3)")
        c = tuple(self.center_px) if np.ndim(self.center_px) == 1 else ()
        if len(c) != 2:
            raise ValueError(f"center_px must be a pair (cx, cy) of px (got {self.center_px!r})")
        set_(self, "center_px", (_finite("center_px[0]", c[0]), _finite("center_px[1]", c[1])))
        if self.shape_px is not None:
            s = tuple(self.shape_px) if np.ndim(self.shape_px) == 1 else ()
            if len(s) != 2 or any(int(v) != v or v < 1 for v in s):
                raise ValueError(f"shape_px must be a pair (H, W) of positive integers (got {self.shape_px!r})")
            set_(self, "shape_px", (int(s[0]), int(s[1])))
        if self.radius_px is None:
            if self.shape_px is None:
                raise ValueError("give radius_px (the normalising radius, px) or shape_px (the frame's (H, W), "
                                 "whose half-diagonal is the default radius)")
            set_(self, "radius_px", half_diagonal(self.shape_px))
        r = _finite("radius_px", self.radius_px)
        if r <= 0:
            raise ValueError(f"radius_px must be positive (got {r})")
        set_(self, "radius_px", r)
        if self.covariance is not None:
            cov = np.array(self.covariance, dtype=float)
            if cov.shape not in ((4, 4), (6, 6)) or not np.all(np.isfinite(cov)):
                raise ValueError("covariance must be a finite 6 x 6 matrix of (k1, k2, cx, cy, s1, s2) or 4 x 4 of "
                                 "(k1, k2, cx, cy)")
            if cov.shape == (4, 4):
                cov = np.pad(cov, ((0, 2), (0, 2)))
            cov.setflags(write=False)
            set_(self, "covariance", cov)
        set_(self, "frames", int(self.frames))

    def _sigma(self, i: int) -> float:
        return math.nan if self.covariance is None else float(math.sqrt(max(self.covariance[i, i], 0.0)))

    @property
    def sigma_k1(self) -> float:
        """Standard uncertainty of ``k1`` (NaN without a covariance), dimensionless."""
        return self._sigma(0)

    @property
    def sigma_k2(self) -> float:
        """Standard uncertainty of ``k2`` (NaN without a covariance), dimensionless."""
        return self._sigma(1)

    @property
    def sigma_center_px(self) -> tuple[float, float]:
        """Standard uncertainties of ``(cx, cy)`` (NaN without a covariance), px."""
        return (self._sigma(2), self._sigma(3))

    @property
    def prism(self) -> tuple[float, float]:
        """The thin-prism coefficients ``(s1, s2)``, dimensionless."""
        return (self.s1, self.s2)

    @property
    def sigma_prism(self) -> tuple[float, float]:
        """Standard uncertainties of ``(s1, s2)`` (NaN without a covariance), dimensionless."""
        return (self._sigma(4), self._sigma(5))

    def undistort(self, x_d) -> np.ndarray:
        """Ideal positions of observed ones.

        Parameters
        ----------
        x_d : array_like (..., 2)
            Observed (distorted) pixel positions ``(x, y)``, px from the image centre.

        Returns
        -------
        numpy.ndarray (..., 2)
            Ideal positions ``x_u``, px from the image centre.
        """
        return radial_undistort(x_d, self.k1, self.k2, self.center_px, self.radius_px, self.prism)

    def distort(self, x_u) -> np.ndarray:
        """Observed positions of ideal ones (the inverse of :meth:`undistort`).

        Parameters
        ----------
        x_u : array_like (..., 2)
            Ideal pixel positions, px from the image centre.

        Returns
        -------
        numpy.ndarray (..., 2)
            Observed positions ``x_d``, px from the image centre.

        Raises
        ------
        ValueError
            The distortion is not invertible there.
        """
        return radial_distort(x_u, self.k1, self.k2, self.center_px, self.radius_px, self.prism)

    def jacobian(self, x_d) -> np.ndarray:
        """``d x_u / d x_d`` at observed positions.

        Parameters
        ----------
        x_d : array_like (..., 2)
            Observed pixel positions, px from the image centre.

        Returns
        -------
        numpy.ndarray (..., 2, 2)
            The Jacobian (symmetric without a prism), dimensionless.
        """
        return radial_jacobian(x_d, self.k1, self.k2, self.center_px, self.radius_px, self.prism)

    def check_shape(self, shape) -> None:
        """Check that an image of ``shape`` can use this calibration.

        Parameters
        ----------
        shape : (int, int)
            ``(H, W)`` of the image, px.

        Raises
        ------
        ValueError
            ``shape_px`` is set and differs from ``shape``.
        """
        if self.shape_px is not None and tuple(shape) != self.shape_px:
            raise ValueError(f"the calibration is for {self.shape_px[0]} x {self.shape_px[1]} px frames, the image "
                             f"is {shape[0]} x {shape[1]} px; calibrate with frames of this size (a crop moves "
                             "the image centre, to which the distortion centre refers)")

    def to_dict(self) -> dict:
        """The calibration as a JSON-ready dict (the file format of :meth:`save`).

        Returns
        -------
        dict
            ``format``, ``version``, the parameters (px and dimensionless) and the
            covariance (a list of rows, or None).
        """
        return {
            "format": CALIBRATION_FORMAT,
            "version": CALIBRATION_VERSION,
            "model": "radial and thin prism: x_u = c + (x_d - c) * (1 + k1 rho^2 + k2 rho^4) + radius_px rho^2 "
                     "(s1, s2), rho = |x_d - c| / radius_px; px from the image centre",
            "k1": self.k1,
            "k2": self.k2,
            "s1": self.s1,
            "s2": self.s2,
            "center_px": list(self.center_px),
            "radius_px": self.radius_px,
            "shape_px": None if self.shape_px is None else list(self.shape_px),
            "covariance_params": list(_PARAMS),
            "covariance": None if self.covariance is None else self.covariance.tolist(),
            "frames": self.frames,
        }

    @classmethod
    def from_dict(cls, data, source: str = "calibration") -> CameraCalibration:
        """The calibration of a dict written by :meth:`to_dict`.

        Parameters
        ----------
        data : dict
        source : str
            Where the dict came from, for the messages.

        Returns
        -------
        CameraCalibration

        Raises
        ------
        ValueError
            Not a calibration, a newer format version, a missing or malformed value.
        """
        if not isinstance(data, dict) or data.get("format") != CALIBRATION_FORMAT:
            raise ValueError(f"{source}: not a phasepose camera calibration (no \"format\": "
                             f"\"{CALIBRATION_FORMAT}\"); write one with phasepose.calibrate or "
                             "`phasepose calibrate`")
        version = data.get("version")
        if not isinstance(version, int) or version < 1:
            raise ValueError(f"{source}: malformed format version {version!r}")
        if version > CALIBRATION_VERSION:
            raise ValueError(f"{source}: calibration format version {version} is newer than this phasepose reads "
                             f"({CALIBRATION_VERSION}); upgrade phasepose")
        missing = [k for k in ("k1", "k2", "center_px", "radius_px") if k not in data]
        if missing:
            raise ValueError(f"{source}: missing {', '.join(missing)}")
        try:
            # version 1: no prism, a 4 x 4 covariance
            return cls(k1=data["k1"], k2=data["k2"], center_px=data["center_px"], radius_px=data["radius_px"],
                       shape_px=data.get("shape_px"), covariance=data.get("covariance"),
                       frames=data.get("frames", 0), s1=data.get("s1", 0.0), s2=data.get("s2", 0.0))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{source}: {exc}") from None

    def save(self, path) -> None:
        """Write the calibration to a JSON file.

        Parameters
        ----------
        path : str or os.PathLike
        """
        with open(path, "w", encoding="utf-8") as f:
            json.dump(self.to_dict(), f, indent=2)
            f.write("\n")

    @classmethod
    def load(cls, path) -> CameraCalibration:
        """Read a calibration written by :meth:`save`.

        Parameters
        ----------
        path : str or os.PathLike

        Returns
        -------
        CameraCalibration

        Raises
        ------
        FileNotFoundError
            No such file.
        ValueError
            Not valid JSON, or not a valid calibration (the message names the problem).
        """
        name = os.fspath(path)
        with open(path, encoding="utf-8") as f:
            try:
                data = json.load(f)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{name}: not valid JSON ({exc})") from None
        return cls.from_dict(data, source=name)
