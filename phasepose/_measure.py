"""``measure(image, pattern)``: one image in, pose with uncertainty out.

It checks the options and hands the image to the path of the pattern's type: the
periodic path (:mod:`phasepose._periodic`) or the coded path (:mod:`phasepose._coded`),
which run the stages of :mod:`phasepose._pipeline`.
"""

from __future__ import annotations

import inspect
import warnings

from ._coded import measure_coded
from ._lens import lens_field, measure_fitted
from ._measurement import Measurement
from ._megarena import DEFAULT_MAX_P_WRONG
from ._patterns import MegarenaPattern, PeriodicPattern
from ._pipeline import DEFAULT_MIN_SNR, check_field, check_weighting
from ._spectrum import DEFAULT_FALSE_ALARM, DEFAULT_PERIOD_RANGE
from ._threads import limited_blas

__all__ = ["measure", "check_options", "measure_options"]

_ESTIMATORS = ("phasepose", "vernier")


@limited_blas
def measure(
    image,
    pattern,
    *,
    roi=None,
    mask=None,
    period_range_px=DEFAULT_PERIOD_RANGE,
    harmonics: bool = True,
    false_alarm: float = DEFAULT_FALSE_ALARM,
    min_snr: float = DEFAULT_MIN_SNR,
    weighting: str = "auto",
    max_p_wrong: float = DEFAULT_MAX_P_WRONG,
    guard_bits: int | None = None,
    max_bit_errors: int | None = None,
    estimator: str = "phasepose",
    field: str = "auto",
    calibration=None,
) -> Measurement:
    """Measure the pose of a lattice pattern in one image.

    The image is fitted, by weighted least squares, with a model of the lattice: its two
    fundamental spatial harmonics and the significant higher ones, whose phases give the
    position to a small fraction of the period, and whose common direction and wavenumber
    give the angle and the pixel size (``docs/method.md``). On a coded Megarena target the
    missing dots are then read, the code decoded to the absolute position of the view, and
    the field refitted with the missing dots masked (``docs/megarena.md``).

    Parameters
    ----------
    image : array_like (H, W)
        Grey image, uint8/uint16/float; pixel ``(row, col)`` covers
        ``[col-1/2, col+1/2] x [row-1/2, row+1/2]``.
    pattern : PeriodicPattern or MegarenaPattern
        What the image shows; its ``period_um`` (micrometres) scales the result.
    roi : (row0, row1, col0, col1), optional
        Only these rows and columns (px) are fitted; the pose still refers to the whole
        image's centre.
    mask : bool array (H, W), optional
        True where pixels must be ignored (dust, defects). Saturated pixels of integer
        images are ignored automatically.
    period_range_px : (min, max)
        Accepted lattice periods, px (default 3 to 60).
    harmonics : bool
        Model the significant harmonics of the dots (default): on square dots they carry a
        large share of the position information.
    false_alarm : float
        Probability that a white-noise image passes the carrier-peak test (default 1e-6).
    min_snr : float
        Minimum amplitude signal-to-noise ratio of each fundamental after the fit (default 8).
    weighting : {"auto", "uniform"}
        ``"auto"``: when the residual variance grows with the signal (shot noise), refit
        with inverse-variance weights (maximum likelihood; the noise model ``alpha + beta
        mu``, in grey levels squared, is estimated from the image itself). ``"uniform"``:
        plain least squares.
    max_p_wrong : float
        Coded targets: largest accepted probability that another position is the true one,
        given the model of the cells' scores (``m.decoding.p_wrong``; default 1e-12, in
        ``(0, 1)``). The default keeps wrong positions out of a lifetime of recordings: a
        camera at 100 frames/s, 8 h a day, 250 days a year for 10 years takes ~7e9
        frames, so even if every one of them sat at the threshold the expected number of
        wrong positions would stay below 0.01; most frames are orders of magnitude below
        it. It costs little: a coding line read on a few clear crossings brings tens of
        nats of evidence.
    guard_bits : int or None
        Coded targets, deprecated (``max_p_wrong`` replaces it): when given, also require
        that any other position disagree with at least this many more readable bits than
        the decoded one (at least 1). Emits a ``FutureWarning``.
    max_bit_errors : int or None
        Coded targets: most readable bits per axis that may disagree with the code at the
        decoded position (default ``max(1, bits // 6)``); more means that the image does
        not show this code (wrong depth, another target).
    estimator : {"phasepose", "vernier"}
        Coded targets: ``"phasepose"`` (default) fits the whole field (the efficient,
        bias-free estimator); ``"vernier"`` reports the fine pose by the reference C++
        library's definition, for comparisons with its results: a Hann-weighted fit of
        the two carriers independently, ``theta`` from the first pattern axis, the pixel
        size from the second. The two agree on undistorted images; on a distorted or
        sheared one they are different averages over the field.
    field : {"auto", "rigid", "affine", "lens"}
        The field model: how pixels map to the pattern (``docs/method.md``, "The field
        model"). ``"rigid"``: one rotation and one pixel size. ``"affine"``: the two lattice
        carriers free (a tilted or sheared target, pixels that are not square); the pose
        is then the local one at the image centre (``theta`` the nearest rotation, the
        pixel size the mean scale) and ``m.field`` holds the anisotropy and shear with
        their uncertainties and the target's tilt. ``"auto"`` (default): rigid unless a
        score test at the rigid fit finds the affine strains significant (false-alarm
        probability 1e-3 on a rigid lattice) and large enough to move the field's corners
        by 0.01 px, or the rigid model does not hold over the field while the affine one
        does; a rigid choice gives the same result, to the bit, as ``"rigid"``.
        ``"lens"``: a radial lens distortion (k1, k2 about a free centre) and the affine
        part are estimated from the displacements of tiles of the field, the image is
        undistorted through them and measured (``docs/method.md``, "Lens distortion"); the
        pose is the local one at the raw image centre and ``m.field.lens`` holds the lens.
        It costs several measurements: calibrate a camera once instead
        (:func:`phasepose.calibrate`) and pass ``calibration``. ``"auto"`` chooses the lens
        where it chose the affine model and 3 x 3 small tiles of the field show a
        significant radial term (z-score above 5) that moves the frame's corners by more
        than 0.005 px.
    calibration : CameraCalibration, optional
        The camera's lens (:func:`phasepose.calibrate`, or
        ``CameraCalibration.load(path)``): the image is undistorted through it and
        measured, the pose reported at the raw image centre. The undistorted image is
        fitted with ``field``'s model: ``"auto"`` (rigid or affine, as without a lens) or
        ``"rigid"``; ``"affine"`` estimates the affine part from tiles of the image.
        ``field="lens"`` with a calibration is refused.

    Returns
    -------
    Measurement
        Pose in the conventions of ``docs/conventions.md`` (lengths in micrometres, angles
        in radians), with standard uncertainties. For a periodic pattern ``theta`` is in
        ``(-pi/4, pi/4]`` and ``(x_um, y_um)`` is the camera position of the dot nearest
        the image centre; for a decoded Megarena target ``theta`` is in ``(-pi, pi]``,
        ``(x_um, y_um)`` the camera position of the target's origin, ``absolute=True``,
        and ``decoding`` holds the details (:class:`DecodingInfo`).

    Raises
    ------
    ValueError
        Wrong shape, dtype, NaN/inf, bad roi or mask; an unknown ``weighting``, ``field`` or
        ``estimator``; ``estimator="vernier"`` for a periodic pattern; ``max_p_wrong``
        outside ``(0, 1)``; ``guard_bits`` below 1; a ``pattern`` of another type.
    PatternNotFoundError
        No significant square lattice in the period range, too few periods in view, a
        saturated or constant image, or a fit that does not converge.
    DecodingError
        Coded target whose absolute position cannot be vouched for: ``p_wrong`` above
        ``max_p_wrong`` (too few bits in view, blur, low contrast), dots of the other
        contrast than the pattern's ``polarity`` or whose contrast cannot be told, a
        wrong code depth. The message names the figure and the most likely cause.

    Warns
    -----
    FutureWarning
        ``guard_bits`` given (deprecated).

    See Also
    --------
    measure_stack : the same for every frame of a stack.

    References
    ----------
    .. [1] A. N. André, P. Sandoz, B. Mauze, M. Jacquot and G. J. Laurent, "Sensing one
       nanometer over ten centimeters: A micro-encoded target for visual in-plane position
       measurement", IEEE/ASME Transactions on Mechatronics 25 (2020),
       https://doi.org/10.1109/TMECH.2020.2965211 (the Megarena target).

    Examples
    --------
    >>> import numpy as np, phasepose
    >>> yy, xx = np.mgrid[:128, :128] - 63.5
    >>> img = (1 + np.cos(2 * np.pi * (xx - 1.25) / 8)) * (1 + np.cos(2 * np.pi * yy / 8))
    >>> m = phasepose.measure(img, phasepose.PeriodicPattern(period_um=8.0, profile="cosine"))
    >>> round(m.x_um, 6), round(m.pixel_size_um, 6)
    (1.25, 1.0)
    """
    options = dict(roi=roi, mask=mask, period_range_px=period_range_px, harmonics=harmonics,
                   false_alarm=false_alarm, min_snr=min_snr, weighting=weighting, field=field)
    guard_bits = check_options(pattern, weighting=weighting, max_p_wrong=max_p_wrong, guard_bits=guard_bits,
                               estimator=estimator, field=field)
    opts = dict(options, max_p_wrong=float(max_p_wrong), guard_bits=guard_bits, max_bit_errors=max_bit_errors,
                estimator=estimator)
    if field == "lens" or calibration is not None:
        if field == "lens" and calibration is not None:
            raise ValueError("field='lens' estimates the lens from the image, which a calibration already gives: "
                             "pass field='auto' with the calibration (or drop the calibration)")
        return lens_field(image, pattern, calibration, options=opts, affine=field == "affine",
                          stage_field="rigid" if field == "rigid" else "auto").measurement
    if estimator == "phasepose":
        return measure_fitted(image, pattern, opts)
    return measure_coded(image, pattern, max_p_wrong=float(max_p_wrong), guard_bits=guard_bits,
                         max_bit_errors=max_bit_errors, estimator=estimator, **options)


def check_options(pattern, *, weighting: str, max_p_wrong: float = DEFAULT_MAX_P_WRONG, guard_bits=None,
                  estimator: str, field: str = "auto") -> int | None:
    """Check the pattern and the options of :func:`measure` that do not depend on the image.

    Parameters
    ----------
    pattern, weighting, max_p_wrong, guard_bits, estimator, field
        As for :func:`measure`.

    Returns
    -------
    int or None
        ``guard_bits`` as an int, or None when not given (a FutureWarning when given).

    Raises
    ------
    ValueError
        As for :func:`measure`: an unknown ``weighting``, ``field`` or ``estimator``,
        ``estimator="vernier"`` for a periodic pattern, ``max_p_wrong`` outside ``(0, 1)``,
        ``guard_bits`` below 1, a ``pattern`` of another type.
    """
    # the lattice fit's field models, and the lens, which is measured around the fit
    if field != "lens":
        check_field(field)
    if isinstance(pattern, MegarenaPattern):
        check_weighting(weighting)
        if estimator not in _ESTIMATORS:
            raise ValueError(f"estimator must be 'phasepose' or 'vernier' (got {estimator!r})")
        if not 0.0 < float(max_p_wrong) < 1.0:
            raise ValueError(f"max_p_wrong must be in (0, 1) (got {max_p_wrong})")
        if guard_bits is None:
            return None
        if int(guard_bits) < 1:
            raise ValueError(f"guard_bits must be >= 1 (got {guard_bits})")
        warnings.warn("guard_bits is deprecated: the decoding is accepted on its probability of being wrong "
                      "(max_p_wrong); guard_bits adds the former bit-count rule and will be removed",
                      FutureWarning, stacklevel=4)
        return int(guard_bits)
    if estimator != "phasepose":
        raise ValueError(
            f"estimator={estimator!r} is for coded targets (MegarenaPattern); a PeriodicPattern is measured "
            "by the default estimator='phasepose'"
        )
    if not isinstance(pattern, PeriodicPattern):
        raise ValueError(
            f"pattern must be a phasepose.PeriodicPattern or MegarenaPattern (got {type(pattern).__name__}); "
            "load one with phasepose.load_pattern(path)"
        )
    check_weighting(weighting)


def measure_options(options: dict) -> dict:
    """Every option of :func:`measure`, ``options`` over its defaults.

    The one list of the options and their defaults is :func:`measure`'s signature, so that
    the paths that take the same options (the tracked path) cannot drift from it.

    Parameters
    ----------
    options : dict
        Keyword options of :func:`measure`.

    Returns
    -------
    dict
        Every keyword option of :func:`measure`, by name.

    Raises
    ------
    TypeError
        An option :func:`measure` does not take.
    """
    unknown = sorted(set(options) - set(_DEFAULTS))
    if unknown:
        raise TypeError(f"unknown option(s) {unknown}; measure takes {sorted(_DEFAULTS)}")
    return {**_DEFAULTS, **options}


_DEFAULTS = {name: p.default for name, p in inspect.signature(measure).parameters.items()
             if p.kind is p.KEYWORD_ONLY}
