"""Several targets in one camera frame, moved together by a common camera drift.

A :class:`Scene` places each target's pattern at its own pose inside its own region of
the frame, then exposes the whole frame once (:func:`synth.expose`): shot, read and
fixed-pattern noise are drawn once for the frame, as a real camera does. A drift
``(dx_um, dy_um, dtheta_rad)`` is a rigid motion of everything in view relative to the
camera (the microscope's own drift or vibration): every target's pose ``(t, theta)``
becomes ``(R(dtheta) t + d, theta + dtheta)``, a rotation about the image centre followed
by a shift, so the pose of one target in another's frame does not change.

Poses are in the camera frame of the whole image (docs/conventions.md), as
``phasepose.measure(image, pattern, roi=region)`` reports them: a region only says which
pixels show the target. With a ``tilt``, all targets lie on one tilted plane (a tilted
stage) and the poses and the drift are motions within that plane; the camera's lens
distortion and pixel aspect act on the whole frame (docs/conventions.md, "The field
model"). :meth:`Scene.local_poses` gives the true local poses at the image centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._camera import Camera
from ._field import check_tilt
from ._render import check_pose, local_pose, region_intensity
from ._sensor import as_generator, expose

__all__ = ["Scene", "apply_drift", "random_walk_drift"]


def apply_drift(pose, drift) -> tuple[float, float, float]:
    """A pose moved by a rigid drift of the view: ``(R(dtheta) t + d, theta + dtheta)``.

    Parameters
    ----------
    pose : (x_um, y_um, theta_rad)
        A target's pose in the camera frame, um and rad.
    drift : (dx_um, dy_um, dtheta_rad)
        The rigid motion of the view relative to the camera: a rotation by ``dtheta_rad``
        about the image centre, then a shift by ``(dx_um, dy_um)``.

    Returns
    -------
    (float, float, float)
        The moved pose, um and rad.

    Examples
    --------
    >>> [round(v, 9) for v in apply_drift((10.0, 0.0, 0.0), (1.0, 2.0, 0.5 * math.pi))]
    [1.0, 12.0, 1.570796327]
    """
    x, y, th = check_pose(pose)
    dx, dy, dth = check_pose(drift)
    c, s = math.cos(dth), math.sin(dth)
    return (c * x - s * y + dx, s * x + c * y + dy, th + dth)


def random_walk_drift(n: int, *, step_um: float, step_rad: float = 0.0, rng=None) -> np.ndarray:
    """A camera drift that wanders: a Gaussian random walk in x, y and theta.

    Parameters
    ----------
    n : int
        Frames (>= 1); the first frame has no drift.
    step_um : float
        Standard deviation of each frame-to-frame step of x and of y, um.
    step_rad : float
        Standard deviation of each frame-to-frame step of theta, rad.
    rng : int or numpy.random.Generator, optional
        Seed or generator of the steps.

    Returns
    -------
    numpy.ndarray, shape (n, 3)
        ``(dx_um, dy_um, dtheta_rad)`` of each frame, for :meth:`Scene.render_stack`.

    Raises
    ------
    ValueError
        ``n`` below 1, a negative step, or a bad ``rng``.

    Examples
    --------
    >>> random_walk_drift(4, step_um=0.1, rng=0).shape
    (4, 3)
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be an integer >= 1 frames (got {n!r})")
    if not (math.isfinite(step_um) and step_um >= 0 and math.isfinite(step_rad) and step_rad >= 0):
        raise ValueError(f"step_um and step_rad must be finite and >= 0 (got {step_um!r}, {step_rad!r})")
    g = as_generator(rng)
    steps = g.standard_normal((int(n), 3)) * np.array([step_um, step_um, step_rad])
    steps[0] = 0.0
    return np.cumsum(steps, axis=0)


def _region(region, shape, k):
    try:
        r0, r1, c0, c1 = (int(v) for v in region)
    except (TypeError, ValueError):
        raise ValueError(f"target {k}: region must be (row0, row1, col0, col1) in pixels (got {region!r})") from None
    h, w = shape
    if not (0 <= r0 < r1 <= h and 0 <= c0 < c1 <= w):
        raise ValueError(f"target {k}: region {(r0, r1, c0, c1)} is outside the frame of shape {tuple(shape)}; "
                         f"need 0 <= row0 < row1 <= {h} and 0 <= col0 < col1 <= {w}")
    return r0, r1, c0, c1


@dataclass(frozen=True)
class Scene:
    """Several targets in one camera frame, each in its own region, exposed together.

    Parameters
    ----------
    targets : sequence of (pattern, pose, region)
        For each target: its ``phasepose.PeriodicPattern`` or ``MegarenaPattern``, its pose
        ``(x_um, y_um, theta_rad)`` in the camera frame of the whole image (um, rad; the
        pose before any drift) and the region ``(row0, row1, col0, col1)`` of the frame
        where it is seen (pixels; regions must not overlap).
    camera : Camera
        Optics, pixel grid (the whole frame) and sensor.
    background : float
        Pattern intensity (0..1) of the pixels outside every region (0: the dark
        background between bright dots).
    tilt : (float, float), optional
        Tilt of the plane that holds every target, ``(tilt_x_rad, tilt_y_rad)``, rad
        (:func:`synth.render`); default none.

    Raises
    ------
    ValueError
        A bad pattern, pose, region (outside the frame, overlapping another) or camera.

    Examples
    --------
    >>> import phasepose, synth
    >>> lattice = phasepose.PeriodicPattern(period_um=9.0)
    >>> cam = synth.Camera(shape=(64, 128), pixel_size_um=0.6)
    >>> scene = synth.Scene([(lattice, (0, 0, 0.0), (0, 64, 0, 64)),
    ...                      (lattice, (1.0, 0, 0.1), (0, 64, 64, 128))], cam)
    >>> scene.render(rng=0).shape
    (64, 128)
    """

    targets: tuple
    camera: Camera
    background: float = 0.0
    tilt: tuple | None = None

    def __post_init__(self):
        if not isinstance(self.camera, Camera):
            raise ValueError(f"camera must be a synth.Camera (got {type(self.camera).__name__})")
        if not (math.isfinite(self.background) and 0.0 <= self.background <= 1.0):
            raise ValueError(f"background must be a pattern intensity in [0, 1] (got {self.background!r})")
        items = []
        used = np.zeros(self.camera.shape, dtype=bool)
        for k, entry in enumerate(self.targets):
            try:
                pattern, pose, region = entry
            except (TypeError, ValueError):
                raise ValueError(f"target {k}: expected (pattern, pose, region) (got {entry!r})") from None
            r0, r1, c0, c1 = _region(region, self.camera.shape, k)
            if used[r0:r1, c0:c1].any():
                raise ValueError(f"target {k}: region {(r0, r1, c0, c1)} overlaps another target's region")
            used[r0:r1, c0:c1] = True
            items.append((pattern, check_pose(pose), (r0, r1, c0, c1)))
        if not items:
            raise ValueError("a scene needs at least one target (pattern, pose, region)")
        object.__setattr__(self, "targets", tuple(items))
        object.__setattr__(self, "tilt", None if self.tilt is None else check_tilt(self.tilt))

    def poses(self, drift=(0.0, 0.0, 0.0)) -> list:
        """Every target's pose once the view has drifted by ``drift``.

        Parameters
        ----------
        drift : (dx_um, dy_um, dtheta_rad)
            The common rigid motion (:func:`apply_drift`), um and rad.

        Returns
        -------
        list of (float, float, float)
            One pose per target, in the camera frame of the whole image, um and rad.
        """
        return [apply_drift(pose, drift) for _, pose, _ in self.targets]

    def local_poses(self, drift=(0.0, 0.0, 0.0)) -> list:
        """Every target's true local pose at the image centre (:func:`synth.local_pose`).

        Parameters
        ----------
        drift : (dx_um, dy_um, dtheta_rad)
            The common rigid motion, um and rad.

        Returns
        -------
        list of LocalPose
            One per target: the pattern point seen at the image centre, the local
            rotation and scale and the Jacobian, through the camera's lens and the tilt.
        """
        return [local_pose(p, self.camera, tilt=self.tilt) for p in self.poses(drift)]

    def intensity(self, drift=(0.0, 0.0, 0.0)) -> np.ndarray:
        """The optical image of the whole frame (0..1): each target rendered in its region.

        Each region holds the same pixels as the region of a whole-frame render of that
        target alone (:func:`synth.intensity`, with the scene's tilt).

        Parameters
        ----------
        drift : (dx_um, dy_um, dtheta_rad)
            The common rigid motion, um and rad.

        Returns
        -------
        numpy.ndarray of float64, shape ``camera.shape``
            Pixel-averaged pattern intensity, dimensionless.
        """
        cam = self.camera
        out = np.full(cam.shape, float(self.background))
        for (pattern, _, (r0, r1, c0, c1)), pose in zip(self.targets, self.poses(drift)):
            out[r0:r1, c0:c1] = region_intensity(pattern, pose, cam, (r0, r1, c0, c1), tilt=self.tilt)
        return out

    def render_with_expected(self, drift=(0.0, 0.0, 0.0), *, rng=None, noise: bool = True):
        """One frame of the scene and the expected electrons of its model.

        Parameters
        ----------
        drift : (dx_um, dy_um, dtheta_rad)
            The common rigid motion, um and rad.
        rng : int or numpy.random.Generator, optional
            Seed or generator of the frame's temporal noise.
        noise : bool
            ``False``: the noise-free frame of an ideal uniform sensor.

        Returns
        -------
        image : numpy.ndarray of ``camera.dtype``
            The frame, DN.
        expected : numpy.ndarray of float64
            Mean electrons per pixel, e- (as :func:`synth.expose`).
        """
        gen = as_generator(rng) if noise else None
        return expose(self.intensity(drift), self.camera, gen, noise=noise)

    def render(self, drift=(0.0, 0.0, 0.0), *, rng=None, noise: bool = True) -> np.ndarray:
        """One frame of the scene: every target in its region, one sensor exposure.

        Parameters
        ----------
        drift : (dx_um, dy_um, dtheta_rad)
            The common rigid motion, um and rad.
        rng : int or numpy.random.Generator, optional
            Seed or generator of the frame's temporal noise.
        noise : bool
            ``False``: the noise-free frame of an ideal uniform sensor.

        Returns
        -------
        numpy.ndarray of ``camera.dtype``, shape ``camera.shape``
            The frame, DN.
        """
        return self.render_with_expected(drift, rng=rng, noise=noise)[0]

    def render_stack(self, drifts, *, rng=None, noise: bool = True):
        """Frames of the scene under a drift that changes from frame to frame.

        Parameters
        ----------
        drifts : array_like, shape (n, 3)
            The drift ``(dx_um, dy_um, dtheta_rad)`` of each frame (e.g.
            :func:`random_walk_drift`), um and rad.
        rng : int or numpy.random.Generator, optional
            Seed or generator of all frames' temporal noise (drawn frame after frame).
        noise : bool
            ``False``: noise-free frames of an ideal uniform sensor.

        Returns
        -------
        frames : numpy.ndarray, shape (n, H, W), ``camera.dtype``
            The frames, DN.
        poses : numpy.ndarray, shape (n, n_targets, 3)
            The true pose of every target in every frame, um and rad.

        Raises
        ------
        ValueError
            ``drifts`` is not of shape (n, 3).
        """
        d = np.asarray(drifts, dtype=np.float64)
        if d.ndim != 2 or d.shape[1] != 3:
            raise ValueError(f"drifts must have shape (n, 3): (dx_um, dy_um, dtheta_rad) per frame (got {d.shape})")
        gen = as_generator(rng) if noise else None
        frames = np.empty((d.shape[0],) + tuple(self.camera.shape), dtype=self.camera.dtype)
        poses = np.empty((d.shape[0], len(self.targets), 3))
        for k, dk in enumerate(d):
            frames[k] = self.render(dk, rng=gen, noise=noise)
            poses[k] = self.poses(dk)
        return frames, poses
