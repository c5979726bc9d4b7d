"""Image formation: pattern + pose + camera -> image.

:func:`intensity` gives the optical image of the pattern, blurred by the PSF and averaged
over each pixel's aperture (pattern intensity units, 0..1); :func:`expected_electrons`
and :func:`render` add illumination and the sensor (EMVA 1288, :func:`synth.mean_electrons`).

How the optical image is computed (every method's cost depends on the field of view only,
never on the target's size or on where on the target the view is):

* infinite periodic lattices (``PeriodicPattern`` without extent, or a view well inside
  it): a finite sum of plane waves, exact (:mod:`synth._harmonic`); for square dots the
  series is cut where the optics OTF is below 1e-16 (Gaussian) or at the cut-off (Airy);
  when that needs more than ``HARMONIC_MAX_WAVES`` waves (Gaussian PSF sharp compared
  with the period) the line-sum method below is used instead (same accuracy, faster);
* square dots without a PSF: exact pixel-area integration (:mod:`synth._area`);
* Megarena targets and lattices of finite extent (:mod:`synth._lines`): the field is a
  difference of separable products of 1-D line sums in the pattern frame; with a Gaussian
  PSF the 2-D transfer (OTF x pixel aperture) is expanded in a few separable terms
  (rank 4-5, residual < 1e-10) and each filtered line sum is tabulated exactly from its
  analytic spectrum; an Airy PSF is applied by FFT refiltering on a padded grid (error
  ~4e-5 of full scale from the margin); the raised-cosine profile without PSF by
  aperture quadrature.

Measured accuracies (tests/test_render.py): cosine lattice against its closed form
< 1e-13; square dots and Megarena against brute-force sums over dots ~3e-10;
sharp dots against polygon clipping < 1e-12.

Conventions (docs/conventions.md): ``img[row, col]``, pixel ``(row, col)`` covers
``[col - 1/2, col + 1/2] x [row - 1/2, row + 1/2]``, camera origin at the image centre,
pose ``(x_um, y_um, theta_rad)`` puts pattern point ``p`` at ``X = R(theta) p + t``.
"""

from __future__ import annotations

import logging
import math
import warnings

import numpy as np

from phasepose import MegarenaPattern, PeriodicPattern

from ._area import square_dots_intensity
from ._camera import Camera
from ._field import FieldMap, LocalPose
from ._harmonic import harmonic_limit, periodic_intensity, plane_waves
from ._lines import lines_intensity
from ._sensor import as_generator, expose, mean_electrons
from ._warp import warped_intensity

__all__ = ["render", "render_with_expected", "intensity", "expected_electrons", "check_pose", "local_pose",
           "region_intensity"]

log = logging.getLogger(__name__)

#: Square dots with a Gaussian PSF are rendered by plane waves up to this per-axis order
#: and this many waves, else by the line-sum method (both exact to ~1e-10).
HARMONIC_MAX_ORDER = 200
HARMONIC_MAX_WAVES = 600


def check_pose(pose) -> tuple[float, float, float]:
    """``pose`` as three finite floats ``(x_um, y_um, theta_rad)``.

    Parameters
    ----------
    pose : sequence of 3 numbers or object
        ``(x_um, y_um, theta_rad)``, um and rad, or an object with ``x_um``, ``y_um``
        and ``theta_rad`` attributes (e.g. a :class:`phasepose.Measurement`).

    Returns
    -------
    (float, float, float)
        ``(x_um, y_um, theta_rad)``.

    Raises
    ------
    ValueError
        If ``pose`` is not three finite numbers, or ``|x_um|`` or ``|y_um|`` exceeds 1e9 um.

    Examples
    --------
    >>> import synth
    >>> synth.check_pose([1, 2, 0.5])
    (1.0, 2.0, 0.5)
    """
    if all(hasattr(pose, a) for a in ("x_um", "y_um", "theta_rad")):
        pose = (pose.x_um, pose.y_um, pose.theta_rad)
    try:
        vals = tuple(float(v) for v in pose)
    except (TypeError, ValueError):
        raise ValueError(
            f"pose must be three numbers (x_um, y_um, theta_rad) (got {pose!r}); "
            "e.g. pose=(0.0, 0.0, 0.0)"
        ) from None
    if len(vals) != 3:
        raise ValueError(f"pose must have 3 elements (x_um, y_um, theta_rad) (got {len(vals)}: {pose!r})")
    for name, v in zip(("x_um", "y_um", "theta_rad"), vals):
        if not math.isfinite(v):
            raise ValueError(f"pose {name} must be finite (got {v!r}); NaN or inf cannot be rendered")
    if abs(vals[0]) > 1e9 or abs(vals[1]) > 1e9:
        raise ValueError(f"pose x_um, y_um must be within +-1e9 um (got {vals[:2]})")
    return vals


def _check(pattern, camera):
    if not isinstance(pattern, (PeriodicPattern, MegarenaPattern)):
        raise ValueError(
            "pattern must be a phasepose.PeriodicPattern or phasepose.MegarenaPattern "
            f"(got {type(pattern).__name__}); build one or read it with phasepose.load_pattern(path)"
        )
    if not isinstance(camera, Camera):
        raise ValueError(f"camera must be a synth.Camera (got {type(camera).__name__}); e.g. synth.Camera()")


def _view_inside_extent(pattern, pose, camera, margin_um) -> bool:
    """Whether the view plus ``margin_um`` lies inside a finite lattice's dot extent."""
    if pattern.n_rows is None and pattern.n_cols is None:
        return True
    x, y, th = pose
    h, w = camera.shape
    hx = (w / 2.0) * camera.pixel_size_um + margin_um
    hy = (h / 2.0) * camera.pixel_size_um + margin_um
    corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]]) - [x, y]
    c, s = math.cos(th), math.sin(th)
    u = c * corners[:, 0] + s * corners[:, 1]
    v = -s * corners[:, 0] + c * corners[:, 1]
    p = pattern.period_um
    ok = True
    # The lattice holds dots 0..n-1; its field stays periodic up to half a period beyond.
    if pattern.n_cols is not None:
        ok &= u.min() >= 0.5 * p and u.max() <= (pattern.n_cols - 1.5) * p
    if pattern.n_rows is not None:
        ok &= v.min() >= 0.5 * p and v.max() <= (pattern.n_rows - 1.5) * p
    return bool(ok)


def _psf_margin_um(camera) -> float:
    if camera.psf == "gaussian":
        return 10.0 * camera.psf_sigma_um
    if camera.psf == "airy":
        return 40.0 * camera.wavelength_um / camera.numerical_aperture
    return 0.0


def intensity(pattern, pose, camera, *, tilt=None) -> np.ndarray:
    """Optical image: the pattern intensity (0..1) blurred and averaged over each pixel.

    Parameters
    ----------
    pattern : phasepose.PeriodicPattern or phasepose.MegarenaPattern
        The target (lengths in um).
    pose : (x_um, y_um, theta_rad)
        Pattern point ``p`` appears at camera point ``R(theta) p + (x_um, y_um)``, um and rad.
    camera : Camera
        Optics (PSF), pixel grid, lens distortion and pixel aspect; the sensor fields are
        not used.
    tilt : (float, float), optional
        Tilt of the target plane ``(tilt_x_rad, tilt_y_rad)``: the rotation vector of the
        plane about the camera's x and y axes, rad (orthographic projection,
        docs/conventions.md, "The field model"). Default: no tilt.

    Returns
    -------
    numpy.ndarray of float64, shape ``camera.shape``
        The pixel mean of the PSF-blurred pattern intensity over the pixel's aperture
        (dimensionless, 0..1).

    Raises
    ------
    ValueError
        If the pattern, pose or camera is not valid.

    Examples
    --------
    >>> import phasepose, synth
    >>> cam = synth.Camera(shape=(32, 48), pixel_size_um=1.0)
    >>> img = synth.intensity(phasepose.PeriodicPattern(5.0, profile="cosine"), (0, 0, 0.1), cam)
    >>> img.shape, bool(0 <= img.min() <= img.max() <= 1)
    ((32, 48), True)
    """
    _check(pattern, camera)
    pose = check_pose(pose)
    field = FieldMap(pose, camera, tilt)
    if not field.rigid:
        return warped_intensity(pattern, field, camera, psf_margin_um=_psf_margin_um(camera))
    sharp_square = pattern.profile == "square" and (
        camera.psf == "none" or (camera.psf == "gaussian" and camera.psf_sigma_um == 0)
    )
    if sharp_square:
        return square_dots_intensity(pattern, pose, camera)
    if isinstance(pattern, PeriodicPattern) and _view_inside_extent(pattern, pose, camera, _psf_margin_um(camera)):
        m_max = harmonic_limit(pattern, camera)
        # Plane waves cost ~ (number of waves) per pixel, the line-sum method ~ its rank
        # (4-6 for a Gaussian PSF): beyond a few hundred waves (PSF sharp compared with the
        # period) the latter is faster. The Airy PSF is band-limited: few waves, exact.
        # The Airy path for coded targets is approximate (margin), so periodic lattices
        # keep the exact series up to four times more waves.
        max_waves = HARMONIC_MAX_WAVES if camera.psf == "gaussian" else 4 * HARMONIC_MAX_WAVES
        if m_max <= HARMONIC_MAX_ORDER:
            waves = plane_waves(pattern, pose, camera, m_max)
            if waves[0].size <= max_waves:
                return periodic_intensity(pattern, pose, camera, waves=waves)
    return lines_intensity(pattern, pose, camera)


def region_intensity(pattern, pose, camera, region, *, tilt=None) -> np.ndarray:
    """Optical image of one target over a region ``(row0, row1, col0, col1)`` of the frame.

    The same pixels as ``intensity(pattern, pose, camera, tilt=tilt)[row0:row1,
    col0:col1]``: a rigid field renders the region as a camera of its own whose centre
    is the region's centre (pose shifted accordingly); a non-rigid one (lens, tilt,
    pixel aspect, all defined on the whole frame) samples the frame's field there.
    """
    _check(pattern, camera)
    pose = check_pose(pose)
    r0, r1, c0, c1 = region
    field = FieldMap(pose, camera, tilt)
    if not field.rigid:
        return warped_intensity(pattern, field, camera, grid=(1.0, (r1 - r0, c1 - c0), (float(c0), float(r0))),
                                psf_margin_um=_psf_margin_um(camera))
    h, w = camera.shape
    x, y, th = pose
    # Camera coordinates of the region's centre: the origin of the region's own frame.
    ox = ((c0 + c1 - 1) / 2.0 - (w - 1) / 2.0) * camera.pixel_size_um
    oy = ((r0 + r1 - 1) / 2.0 - (h - 1) / 2.0) * camera.pixel_size_um
    return intensity(pattern, (x - ox, y - oy, th), camera.replace(shape=(r1 - r0, c1 - c0)))


def expected_electrons(pattern, pose, camera, *, fixed_pattern: bool = True, tilt=None) -> np.ndarray:
    """Mean electrons per pixel of a frame, before saturation and digitisation.

    ``eta * photons * PRNU + dark electrons + DSNU`` (EMVA 1288 linear model, see
    :func:`mean_electrons`) of the optical image :func:`intensity`.

    Parameters
    ----------
    pattern : phasepose.PeriodicPattern or phasepose.MegarenaPattern
        The target (lengths in um).
    pose : (x_um, y_um, theta_rad)
        The pattern's pose in the camera, um and rad.
    camera : Camera
        Optics, pixel grid and sensor.
    fixed_pattern : bool
        Include the camera's PRNU and DSNU maps (``False``: an ideal uniform sensor).
    tilt : (float, float), optional
        Tilt of the target plane, rad, as for :func:`intensity`.

    Returns
    -------
    numpy.ndarray of float64, shape ``camera.shape``
        Electrons (e-).

    Raises
    ------
    ValueError
        If the pattern, pose or camera is not valid.

    References
    ----------
    EMVA Standard 1288, "Standard for Characterization of Image Sensors and Cameras",
    European Machine Vision Association (linear camera model).
    """
    return mean_electrons(intensity(pattern, pose, camera, tilt=tilt), camera, fixed_pattern=fixed_pattern)


def render(pattern, pose, camera=None, *, rng=None, noise: bool = True, return_expected: bool = False, tilt=None):
    """Render one camera frame of ``pattern`` at ``pose``.

    Parameters
    ----------
    pattern : phasepose.PeriodicPattern or phasepose.MegarenaPattern
        The target (lengths in um).
    pose : (x_um, y_um, theta_rad)
        Pattern point ``p`` appears at camera point ``R(theta) p + (x_um, y_um)``, um and
        rad (docs/conventions.md); any position on the target renders equally fast. An
        object with ``x_um``, ``y_um`` and ``theta_rad`` attributes is accepted too.
    camera : Camera, optional
        Optics, pixel grid and sensor; default ``Camera()``.
    rng : int or numpy.random.Generator, optional
        Seed or generator of the per-frame noise (shot, dark, read). The fixed-pattern
        noise comes from ``camera.seed`` and is the same in every frame.
    noise : bool
        ``False``: the noise-free image of an ideal uniform sensor (no temporal and no
        fixed-pattern noise), still saturated, offset and rounded to integers.
    return_expected : bool
        Deprecated: use :func:`render_with_expected`, which returns ``(image,
        expected)``. ``True`` still returns that pair, with a ``FutureWarning``.
    tilt : (float, float), optional
        Tilt of the target plane ``(tilt_x_rad, tilt_y_rad)``, rad, as for
        :func:`intensity`. The true local pose of a tilted or distorted view is
        :func:`local_pose`.

    Returns
    -------
    image : numpy.ndarray of ``camera.dtype`` (uint8 or uint16), shape ``camera.shape``
        Digital numbers (DN), ``image[row, col]``.

    Raises
    ------
    ValueError
        If the pattern, pose, camera, ``rng`` or ``noise`` is not valid (the message
        names the argument and an accepted value).

    See Also
    --------
    render_with_expected : the image and the float64 expected electrons per pixel.
    intensity : the optical image alone (no sensor).

    Examples
    --------
    >>> import phasepose, synth
    >>> cam = synth.Camera(shape=(64, 64))
    >>> img = synth.render(phasepose.PeriodicPattern(9.0), (1.0, -2.0, 0.05), cam, rng=0)
    >>> img.dtype, img.shape
    (dtype('uint16'), (64, 64))
    """
    if return_expected:
        warnings.warn("render(..., return_expected=True) is deprecated and will be removed: call "
                      "synth.render_with_expected(pattern, pose, camera, rng=..., noise=...), which returns "
                      "(image, expected)", FutureWarning, stacklevel=2)
        return render_with_expected(pattern, pose, camera, rng=rng, noise=noise, tilt=tilt)
    return render_with_expected(pattern, pose, camera, rng=rng, noise=noise, tilt=tilt)[0]


def render_with_expected(pattern, pose, camera=None, *, rng=None, noise: bool = True, tilt=None):
    """Render one camera frame and return it with the expected electrons of its model.

    Parameters
    ----------
    pattern : phasepose.PeriodicPattern or phasepose.MegarenaPattern
        The target (lengths in um).
    pose : (x_um, y_um, theta_rad)
        The pattern's pose in the camera, um and rad, as for :func:`render`.
    camera : Camera, optional
        Default ``Camera()``.
    rng : int or numpy.random.Generator, optional
        Seed or generator of the per-frame noise.
    noise : bool
        ``False``: noise-free image of an ideal uniform sensor, as for :func:`render`.
    tilt : (float, float), optional
        Tilt of the target plane, rad, as for :func:`intensity`.

    Returns
    -------
    image : numpy.ndarray of ``camera.dtype``, shape ``camera.shape``
        The frame in DN, identical to ``render(pattern, pose, camera, rng=rng, noise=noise)``.
    expected : numpy.ndarray of float64, shape ``camera.shape``
        Mean electrons per pixel of the model that drew the frame, before saturation and
        digitisation (fixed-pattern maps included when ``noise=True``), e-.

    Raises
    ------
    ValueError
        If an argument is not valid, as for :func:`render`.

    See Also
    --------
    local_pose : the true pose at the image centre (pattern point, local rotation and
        scale, Jacobian) of the same ``pose``, ``camera`` and ``tilt``.

    Examples
    --------
    >>> import phasepose, synth
    >>> cam = synth.Camera(shape=(32, 32))
    >>> img, expected = synth.render_with_expected(phasepose.PeriodicPattern(9.0), (0, 0, 0), cam, rng=1)
    >>> expected.dtype, expected.shape == img.shape
    (dtype('float64'), True)
    """
    if camera is None:
        camera = Camera()
    if not isinstance(noise, (bool, np.bool_)):
        raise ValueError(f"noise must be True or False (got {noise!r})")
    if noise:
        gen = as_generator(rng)  # validate before the (costly) optics
    else:
        gen = None
    return expose(intensity(pattern, pose, camera, tilt=tilt), camera, gen, noise=noise)


def local_pose(pose, camera, *, tilt=None) -> LocalPose:
    """The true local pose at the image centre of a render through a non-rigid field.

    Computed from the field's closed form (lens Jacobian at the image centre, tilt
    projection, pixel pitch, pose), independently of any measurement. For a rigid field
    (no distortion, no tilt, square pixels) it is the pose itself: ``center_um =
    -R(theta)^T t`` (docs/conventions.md, "The centre point"), ``theta_rad`` the pose's
    angle, ``pixel_size_um`` the camera's.

    Parameters
    ----------
    pose : (x_um, y_um, theta_rad)
        The pose given to :func:`synth.render`, um and rad.
    camera : Camera
        Its ``pixel_size_um``, ``pixel_aspect`` and ``distortion``.
    tilt : (float, float), optional
        The target tilt given to :func:`synth.render`, rad.

    Returns
    -------
    LocalPose
        ``center_um``, ``theta_rad``, ``pixel_size_um`` and the Jacobian ``dp/dx_d``.

    Examples
    --------
    >>> import synth
    >>> cam = synth.Camera(shape=(64, 64), pixel_size_um=0.5)
    >>> lp = synth.local_pose((1.0, 2.0, 0.0), cam)
    >>> lp.center_um, lp.theta_rad, lp.pixel_size_um
    ((-1.0, -2.0), 0.0, 0.5)
    """
    field = FieldMap(check_pose(pose), camera, tilt)
    u, v = field.pattern_um(0.0, 0.0)
    j = field.jacobian(0.0, 0.0)
    if field.rigid:  # exactly the pose's angle and the camera's pixel (no rounding of atan2, sqrt)
        theta = math.remainder(field.theta, 2 * math.pi)  # in [-pi, pi], as atan2 gives (-pi, pi]
        theta = math.pi if theta == -math.pi else theta
        size = camera.pixel_size_um
    else:
        theta = math.atan2(j[0, 1] - j[1, 0], j[0, 0] + j[1, 1])
        size = math.sqrt(np.linalg.det(j))
    return LocalPose((float(u), float(v)), float(theta), float(size), j)
