"""Calibrate a camera's lens once from images of a target, then measure through it.

:func:`calibrate` runs the lens estimate of :mod:`phasepose._lens` on each frame, then
fits one lens (k1, k2, centre) to the tiles of every frame together, each frame with its
own pose and affine part (``docs/method.md``, "Lens calibration"). :func:`phasepose.measure`
measures an image through a lens with ``field="lens"`` (estimated from the image itself)
or ``calibration=`` (calibrated).
"""

from __future__ import annotations

import logging
import math
import time

from ._calibration import CameraCalibration, half_diagonal
from ._errors import MeasurementError
from ._lens import lens_field, pooled_lens_fit
from ._measure import check_options, measure_options
from ._readers import FrameReadError, open_frames

__all__ = ["calibrate", "lens_options"]

logger = logging.getLogger(__name__)


def lens_options(pattern, options: dict) -> dict:
    """Every option of :func:`phasepose.measure`, ``options`` over its defaults, checked.

    Raises
    ------
    TypeError
        An option :func:`phasepose.measure` does not take.
    ValueError
        A bad option value (:func:`phasepose.measure`).
    """
    for name in ("calibration", "field"):  # the lens path sets both itself
        if name in options:
            raise TypeError(f"unknown option {name!r} here: the lens path chooses the field model and takes the "
                            "calibration as its own argument")
    opts = measure_options(options)
    del opts["calibration"]
    opts["guard_bits"] = check_options(pattern, weighting=opts["weighting"], max_p_wrong=opts["max_p_wrong"],
                                       guard_bits=opts["guard_bits"], estimator=opts["estimator"])
    return opts


def _progress(progress, total: int):
    """``update()`` after each frame: a tqdm bar (``progress=True``, when installed), a callable
    ``progress(done, total)``, or nothing."""
    if callable(progress):
        done = [0]

        def update():
            done[0] += 1
            progress(done[0], total)

        return update, lambda: None
    if progress:
        try:
            from tqdm.auto import tqdm
        except ImportError:
            logger.info("tqdm is not installed (pip install tqdm); no progress bar")
        else:
            bar = tqdm(total=total, unit="frame", desc="calibrate", dynamic_ncols=True)
            return (lambda: bar.update(1)), bar.close
    return (lambda: None), (lambda: None)


def calibrate(frames, pattern, *, progress=False, **measure_options) -> CameraCalibration:
    """Estimate a camera's lens distortion from images of a target.

    Each frame is measured through its own lens estimate (tiles of the field, as
    :func:`phasepose.measure` with ``field="lens"``); then one lens, ``k1``, ``k2`` and the
    distortion centre, is fitted to the tiles of all the frames together, each frame with
    its own pose and affine part (a target tilted differently in each view does no harm).
    Frames at different positions of the target average out the tiles' errors; the centre
    is best determined with a strong distortion and a field that reaches the corners.

    The pixel aspect is not estimated: each frame's affine part takes it up, together with
    the target's tilt, which it cannot be told from.

    Parameters
    ----------
    frames : array_like (H, W) or (N, H, W), sequence of arrays, FrameSource, or path(s)
        The images (:func:`phasepose.open_frames`), all of one shape.
    pattern : PeriodicPattern or MegarenaPattern
        The target.
    progress : bool or callable
        True: a progress bar (tqdm, when installed). A callable is called as
        ``progress(done, total)`` after each frame.
    **measure_options
        The options of :func:`phasepose.measure` (``estimator="phasepose"`` only).

    Returns
    -------
    CameraCalibration
        ``k1``, ``k2``, ``center_px`` with their covariance (scaled up by the fit's reduced
        chi-square when above one), ``radius_px`` the frames' half-diagonal, ``shape_px``
        the frames' shape, ``frames`` the number of frames used.

    Raises
    ------
    ValueError
        No frame, frames of different shapes, bad options.
    PatternNotFoundError, DecodingError
        No frame could be measured (the first frame's error is raised); frames that cannot
        be read or measured are otherwise left out with a warning.

    Examples
    --------
    >>> import numpy as np, phasepose
    >>> yy, xx = np.mgrid[:256, :256] - 127.5
    >>> img = (1 + np.cos(2 * np.pi * xx / 8)) * (1 + np.cos(2 * np.pi * yy / 8))
    >>> cal = phasepose.calibrate(img, phasepose.PeriodicPattern(period_um=8.0, profile="cosine"))
    >>> abs(cal.k1) < 1e-6, cal.shape_px
    (True, (256, 256))
    """
    opts = lens_options(pattern, measure_options)
    if hasattr(frames, "ndim") and frames.ndim == 2:
        frames = frames[None]
    src = open_frames(frames)
    n = len(src)
    if n == 0:
        raise ValueError("no frame to calibrate from")
    update, close = _progress(progress, n)
    points, shape, first_error = [], None, None
    t0 = time.monotonic()
    try:
        for i in range(n):
            try:
                img = src[i]
            except FrameReadError as exc:
                logger.warning("frame %d not used for the calibration: %s", i, exc)
                update()
                continue
            if shape is None:
                shape = tuple(img.shape)
            elif tuple(img.shape) != shape:
                raise ValueError(f"frame {i} is {img.shape[0]} x {img.shape[1]} px, the first "
                                 f"{shape[0]} x {shape[1]} px: a calibration is for one frame size")
            try:
                res = lens_field(img, pattern, options=opts)
            except MeasurementError as exc:
                logger.warning("frame %d not used for the calibration: %s", i, exc)
                first_error = first_error or exc
            else:
                points.append(res.tile_points)
            update()
    finally:
        close()
    if not points:
        if first_error is None:
            raise ValueError("no frame of the input could be read")
        raise first_error
    radius = half_diagonal(shape)
    lens, cov = pooled_lens_fit(points, radius)
    logger.info("calibrated from %d of %d frames in %.1f s: k1 = %.3g +- %.2g", len(points), n,
                time.monotonic() - t0, lens[0], math.sqrt(cov[0, 0]))
    return CameraCalibration(k1=float(lens[0]), k2=float(lens[1]), center_px=(float(lens[2]), float(lens[3])),
                             radius_px=radius, shape_px=shape, covariance=cov, frames=len(points),
                             s1=float(lens[4]), s2=float(lens[5]))
