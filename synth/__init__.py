"""synth: the simulated world of phasepose.

A physically faithful renderer of dot-lattice patterns under a microscope camera
(:class:`Camera`, :func:`render`, :func:`render_with_expected`), fabrication layouts
(:mod:`synth.layout`), the planar parallel continuum robot (:mod:`synth.pcr`) and
end-to-end scenarios (:mod:`synth.chain`). ``synth`` may import ``phasepose`` (patterns
are shared); the reverse never happens.

Image formation, stage by stage (each one is public, so that many frames can share the
costly optics)::

    intensity(pattern, pose, camera)          optical image, 0..1, averaged over each pixel
    mean_electrons(intensity, camera)         EMVA 1288 mean signal, e-
    expose(intensity, camera, rng)            one noisy frame (DN) and its expected e-
    render(pattern, pose, camera, rng=seed)   all of the above: one frame (DN)
    Scene(targets, camera).render(drift)      several targets in one frame, one exposure

Units and frames follow docs/conventions.md: lengths in um, angles in rad, the pose
``(x_um, y_um, theta_rad)`` puts pattern point ``p`` at camera point ``R(theta) p + t``.
Real optics (docs/conventions.md, "The field model"): a lens distortion
(``Camera(distortion=Distortion(k1=...))``), non-square pixels (``pixel_aspect``) and a
tilted target (``render(..., tilt=(tx, ty))``); :func:`local_pose` gives the true pose
seen at the image centre through them.

Examples
--------
>>> import phasepose, synth
>>> cam = synth.Camera(shape=(64, 64), pixel_size_um=0.6)
>>> img = synth.render(phasepose.PeriodicPattern(period_um=9.0), (0.0, 0.0, 0.1), cam, rng=0)
>>> img.shape
(64, 64)
"""

from importlib import import_module

from phasepose import __version__

from ._camera import Camera
from ._field import Distortion, LocalPose, check_tilt, tilt_projection
from ._optics import transfer
from ._render import check_pose, expected_electrons, intensity, local_pose, render, render_with_expected
from ._scene import Scene, apply_drift, random_walk_drift
from ._sensor import expose, fixed_pattern_maps, mean_electrons

__all__ = [
    "__version__",
    "Camera",
    "Distortion",
    "render",
    "render_with_expected",
    "intensity",
    "expected_electrons",
    "check_pose",
    "local_pose",
    "LocalPose",
    "check_tilt",
    "tilt_projection",
    "mean_electrons",
    "expose",
    "fixed_pattern_maps",
    "transfer",
    "Scene",
    "apply_drift",
    "random_walk_drift",
    "pcr",
    "layout",
    "chain",
]

_SUBPACKAGES = {"pcr", "layout", "chain"}


def __getattr__(name):
    # Subpackages load on first use, so ``import synth`` stays light.
    if name in _SUBPACKAGES:
        return import_module(f".{name}", __name__)
    raise AttributeError(f"module 'synth' has no attribute {name!r}")
