"""The camera model: optics, pixel aperture, illumination and sensor (EMVA 1288).

A :class:`Camera` is a frozen description; the image formation itself lives in
:func:`synth.render` (geometry and optics), :func:`synth.transfer` (transfer functions) and
:func:`synth.expose` (photons to digital numbers). All lengths are in object space
(micrometres at the target), as in docs/conventions.md.

Signal chain, per pixel ``p`` (EMVA 1288 linear model, Release 3.1/4.0):

1. optics: the pattern intensity ``I`` (0..1, :mod:`phasepose.patterns`) is blurred by the
   point-spread function and averaged over the pixel's light-sensitive aperture (a centred
   square of side ``sqrt(fill_factor)`` pixels) giving ``<I>_p``;
2. illumination: mean photons ``mu_p = illumination_photons * V(p) * (b + c <I>_p)``,
   ``c = pattern_contrast``, ``b = 1 - max(c, 0)`` (so ``c = 1``: black background, bright
   dots at ``illumination_photons``; ``c < 0``: dark dots on a bright background), ``V``
   the optional vignetting fall-off;
3. sensor: photo-electrons ``eta * mu_p * PRNU(p)`` plus dark electrons
   ``dark_current_e_per_s * exposure_s``, both Poisson; saturation at ``full_well_e``;
   read noise (Gaussian, ``read_noise_e``) and the dark-signal non-uniformity ``DSNU(p)``;
   digitisation ``round(K * e + offset_dn)`` clipped to ``0 .. 2**bit_depth - 1``.

The fixed-pattern maps ``PRNU`` and ``DSNU`` are derived from ``seed`` alone (with the
shape), so they are the same in every frame of one camera; per-frame noise takes its own
``rng`` at render time.

References
----------
EMVA Standard 1288, "Standard for Characterization of Image Sensors and Cameras",
Release 3.1 (2016) and 4.0 (2021), European Machine Vision Association.
J. W. Goodman, *Introduction to Fourier Optics*, 3rd ed. (2005), ch. 6 (incoherent OTF of
a circular pupil).
B. Zhang, J. Zerubia, J.-C. Olivo-Marin, "Gaussian approximations of fluorescence
microscope point-spread function models", Appl. Opt. 46 (2007) 1819,
https://doi.org/10.1364/AO.46.001819 (sigma ~ 0.21 lambda / NA).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from ._field import Distortion

__all__ = ["Camera", "PSF_KINDS"]

#: Point-spread function models.
PSF_KINDS = ("gaussian", "airy", "none")

#: Gaussian approximation of the in-focus Airy disc: sigma = AIRY_SIGMA_FACTOR * lambda / NA
#: (Zhang et al. 2007, paraxial wide-field model).
AIRY_SIGMA_FACTOR = 0.21


def _number(name, value, lo, hi, *, lo_open=False, hi_open=False, unit="", fix=""):
    """Validate a finite float in a range; the message names parameter, range and fix."""
    lo_b = "(" if lo_open else "["
    hi_b = ")" if hi_open else "]"
    rng = f"{lo_b}{lo}, {hi}{hi_b}{(' ' + unit) if unit else ''}"
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number in {rng} (got {value!r}){fix}") from None
    bad = (
        not math.isfinite(v)
        or (v <= lo if lo_open else v < lo)
        or (v >= hi if hi_open else v > hi)
    )
    if bad:
        raise ValueError(f"{name} must be in {rng} (got {value!r}){fix}")
    return v


def _integer(name, value, lo, hi, fix=""):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        try:
            ok = float(value) == int(value)
        except (TypeError, ValueError, OverflowError):
            ok = False
        if not ok:
            raise ValueError(f"{name} must be an integer in [{lo}, {hi}] (got {value!r}){fix}")
    v = int(value)
    if not lo <= v <= hi:
        raise ValueError(f"{name} must be an integer in [{lo}, {hi}] (got {value!r}){fix}")
    return v


@dataclass(frozen=True)
class Camera:
    """A microscope camera: optics, pixel aperture, illumination and an EMVA 1288 sensor.

    The defaults describe the measurement system of the robot paper (Mitutoyo 10x M Plan
    Apo objective, NA 0.28, on an IDS UI-3880CP camera with a Sony IMX178 sensor of 2.4 um
    pixels, 150 ms exposure), cropped to 512 x 512 pixels; use :meth:`paper` for the full
    sensor and :meth:`scmos` for a scientific CMOS camera. Sensor figures are
    representative of published EMVA 1288 data of such sensors, not a calibration: replace
    them by your camera's data sheet.

    Parameters
    ----------
    shape : (int, int)
        Image shape ``(H, W)`` in pixels, each in ``1 .. 32768``.
    pixel_size_um : float
        Pixel pitch in object space (sensor pitch / magnification), um. Default
        ``2.4 / 10 = 0.24``.
    psf : {"gaussian", "airy", "none"}
        Optics model. ``"gaussian"``: isotropic Gaussian of standard deviation
        ``psf_sigma_um``; ``"airy"``: diffraction-limited incoherent imaging through a
        circular pupil (OTF from ``numerical_aperture`` and ``wavelength_um``);
        ``"none"``: perfect optics (only the pixel aperture filters).
    psf_sigma_um : float, optional
        Gaussian PSF standard deviation in object space, um, ``>= 0``. Default
        ``0.21 * wavelength_um / numerical_aperture`` (Zhang et al. 2007), 0.41 um for the
        defaults.
    numerical_aperture : float
        Object-side NA in ``(0, 1.6]``; default 0.28 (Mitutoyo M Plan Apo 10x).
    wavelength_um : float
        Illumination wavelength in ``[0.2, 2.0]`` um; default 0.55 (green).
    fill_factor : float
        Fraction of the pixel area that collects light, ``(0, 1]``; the aperture is a
        centred square of side ``sqrt(fill_factor)`` pixels. Default 1 (micro-lenses).
    illumination_photons : float
        Mean photons collected by a pixel from a fully bright region (``b + c I = 1``)
        during one exposure, ``>= 0``. Default 15000 (about 70 % of full well).
    pattern_contrast : float
        ``c`` in ``[-1, 1]``: photons ``~ b + c I`` with ``b = 1 - max(c, 0)``; default 0.8
        (background at 20 % of the bright level). Negative: inverted (dark dots).
    vignetting : float
        Relative fall-off at the image corners in ``[0, 1)``:
        ``V = 1 - vignetting * (r / r_corner)**2`` (the leading term of the cos^4 law);
        default 0.
    quantum_efficiency : float
        ``eta`` in ``(0, 1]``; default 0.7 (CMOS, green).
    full_well_e : float
        Saturation capacity in electrons, ``> 0``; default 15000.
    gain_dn_per_e : float, optional
        System gain ``K`` in DN per electron, ``> 0``. Default: full well maps to the
        top of the ADC range, ``(2**bit_depth - 1 - offset_dn) / full_well_e``.
    offset_dn : float
        Black level in DN, ``[0, 2**bit_depth - 1)``; default 32.
    bit_depth : int
        ADC resolution in ``8 .. 16`` bits; default 12. Images are ``uint8`` for 8 bits,
        ``uint16`` above.
    read_noise_e : float
        Temporal dark noise (read noise) in electrons rms, ``>= 0``; default 2.5.
    dark_current_e_per_s : float
        Mean dark current in electrons per second, ``>= 0``; default 2.
    exposure_s : float
        Exposure time in seconds, ``(0, 3600]``; default 0.15 (the paper's 150 ms).
    prnu : float
        Photo-response non-uniformity, relative spatial standard deviation of the pixel
        gain, ``[0, 0.2]``; default 0.005.
    dsnu_e : float
        Dark-signal non-uniformity, spatial standard deviation of the pixel offset in
        electrons, ``>= 0``; default 1.
    seed : int
        Seed of the fixed-pattern maps (PRNU, DSNU), ``>= 0``; the same seed gives the
        same maps in every frame.
    distortion : Distortion or dict, optional
        Radial lens distortion (:class:`synth.Distortion`; a dict as written by its
        ``to_dict``). Its ``radius_px`` is resolved here to the frame's half-diagonal when
        unset and then kept (also by :meth:`replace` with another shape). Default ``None``:
        no distortion.
    pixel_aspect : float
        Row pitch over column pitch of the pixels, in ``[0.5, 2]``; ``pixel_size_um`` is
        their geometric mean (column pitch ``pixel_size_um / sqrt(a)``, row pitch
        ``pixel_size_um * sqrt(a)``). The PSF stays round in object space. Default 1
        (square pixels).

    Raises
    ------
    ValueError
        If a field is out of its range (the message names it and the range).

    References
    ----------
    EMVA Standard 1288, "Standard for Characterization of Image Sensors and Cameras",
    Release 3.1 (2016) and 4.0 (2021), European Machine Vision Association (the sensor
    model). "Nanometer Precision with a Planar Parallel Continuum Robot", IEEE Robotics
    and Automation Letters (2020), Sec. VI-A (the default camera and objective).

    Examples
    --------
    >>> from synth import Camera
    >>> cam = Camera(shape=(256, 256), pixel_size_um=0.5, psf="gaussian", psf_sigma_um=0.5)
    >>> cam.psf_sigma_px, cam.dtype
    (1.0, dtype('uint16'))
    """

    shape: tuple[int, int] = (512, 512)
    pixel_size_um: float = 0.24
    psf: str = "gaussian"
    psf_sigma_um: float | None = None
    numerical_aperture: float = 0.28
    wavelength_um: float = 0.55
    fill_factor: float = 1.0
    illumination_photons: float = 15000.0
    pattern_contrast: float = 0.8
    vignetting: float = 0.0
    quantum_efficiency: float = 0.7
    full_well_e: float = 15000.0
    gain_dn_per_e: float | None = None
    offset_dn: float = 32.0
    bit_depth: int = 12
    read_noise_e: float = 2.5
    dark_current_e_per_s: float = 2.0
    exposure_s: float = 0.15
    prnu: float = 0.005
    dsnu_e: float = 1.0
    seed: int = 0
    distortion: Distortion | None = None
    pixel_aspect: float = 1.0

    def __post_init__(self):
        set_ = lambda name, v: object.__setattr__(self, name, v)  # noqa: E731 (frozen)
        try:
            h, w = self.shape
        except (TypeError, ValueError):
            raise ValueError(f"shape must be (H, W), two integers in [1, 32768] (got {self.shape!r})") from None
        set_("shape", (_integer("shape[0] (H)", h, 1, 32768), _integer("shape[1] (W)", w, 1, 32768)))
        set_("pixel_size_um", _number("pixel_size_um", self.pixel_size_um, 0, 1e4, lo_open=True, unit="um"))
        if self.psf not in PSF_KINDS:
            raise ValueError(f"psf must be one of {PSF_KINDS} (got {self.psf!r})")
        set_("numerical_aperture", _number("numerical_aperture", self.numerical_aperture, 0, 1.6, lo_open=True))
        set_("wavelength_um", _number("wavelength_um", self.wavelength_um, 0.2, 2.0, unit="um"))
        if self.psf_sigma_um is None:
            set_("psf_sigma_um", AIRY_SIGMA_FACTOR * self.wavelength_um / self.numerical_aperture)
        else:
            set_("psf_sigma_um", _number("psf_sigma_um", self.psf_sigma_um, 0, 1e4, unit="um",
                                         fix="; the Gaussian PSF width cannot be negative"))
        set_("fill_factor", _number("fill_factor", self.fill_factor, 0, 1, lo_open=True))
        set_("illumination_photons", _number("illumination_photons", self.illumination_photons, 0, 1e12))
        set_("pattern_contrast", _number("pattern_contrast", self.pattern_contrast, -1, 1))
        set_("vignetting", _number("vignetting", self.vignetting, 0, 1, hi_open=True))
        set_("quantum_efficiency", _number("quantum_efficiency", self.quantum_efficiency, 0, 1, lo_open=True))
        set_("full_well_e", _number("full_well_e", self.full_well_e, 0, 1e9, lo_open=True, unit="e-"))
        bits = _integer("bit_depth", self.bit_depth, 8, 16)
        set_("bit_depth", bits)
        max_dn = 2**bits - 1
        set_("offset_dn", _number("offset_dn", self.offset_dn, 0, max_dn, hi_open=True, unit="DN"))
        if self.gain_dn_per_e is None:
            set_("gain_dn_per_e", (max_dn - self.offset_dn) / self.full_well_e)
        else:
            set_("gain_dn_per_e", _number("gain_dn_per_e", self.gain_dn_per_e, 0, 1e6, lo_open=True, unit="DN/e-"))
        set_("read_noise_e", _number("read_noise_e", self.read_noise_e, 0, 1e6, unit="e-"))
        set_("dark_current_e_per_s", _number("dark_current_e_per_s", self.dark_current_e_per_s, 0, 1e9, unit="e-/s"))
        set_("exposure_s", _number("exposure_s", self.exposure_s, 0, 3600, lo_open=True, unit="s"))
        set_("prnu", _number("prnu", self.prnu, 0, 0.2))
        set_("dsnu_e", _number("dsnu_e", self.dsnu_e, 0, 1e6, unit="e-"))
        set_("seed", _integer("seed", self.seed, 0, 2**63 - 1))
        set_("pixel_aspect", _number("pixel_aspect", self.pixel_aspect, 0.5, 2.0,
                                     fix="; the row pitch over the column pitch of the pixels"))
        if self.distortion is not None:
            lens = self.distortion
            if isinstance(lens, dict):
                lens = Distortion.from_dict(lens)
            if not isinstance(lens, Distortion):
                raise ValueError(f"distortion must be a synth.Distortion, its dict or None (got {lens!r})")
            lens = lens.resolved(self.shape)
            lens.check_frame(self.shape)
            set_("distortion", lens)

    # ----------------------------------------------------------------- derived values
    @property
    def height(self) -> int:
        """``H``, image rows."""
        return self.shape[0]

    @property
    def width(self) -> int:
        """``W``, image columns."""
        return self.shape[1]

    @property
    def psf_sigma_px(self) -> float:
        """Gaussian PSF standard deviation in pixels (0 unless ``psf == "gaussian"``)."""
        return self.psf_sigma_um / self.pixel_size_um if self.psf == "gaussian" else 0.0

    @property
    def cutoff_frequency_per_um(self) -> float:
        """Incoherent cut-off ``2 NA / lambda`` in cycles per um (the ``"airy"`` OTF)."""
        return 2.0 * self.numerical_aperture / self.wavelength_um

    @property
    def aperture_px(self) -> float:
        """Side of the square light-sensitive aperture in pixels, ``sqrt(fill_factor)``."""
        return math.sqrt(self.fill_factor)

    @property
    def max_dn(self) -> int:
        """Largest digital number, ``2**bit_depth - 1``."""
        return 2**self.bit_depth - 1

    @property
    def dtype(self) -> np.dtype:
        """Image dtype: ``uint8`` for 8 bits, else ``uint16``."""
        return np.dtype(np.uint8 if self.bit_depth <= 8 else np.uint16)

    @property
    def dark_electrons(self) -> float:
        """Mean dark electrons per exposure, ``dark_current_e_per_s * exposure_s``."""
        return self.dark_current_e_per_s * self.exposure_s

    def pixel_x_um(self) -> np.ndarray:
        """Camera-frame ``x`` of the pixel centres of one row.

        Returns
        -------
        numpy.ndarray, shape (W,)
            ``(col - (W - 1) / 2) * pixel_size_um``, um.
        """
        return (np.arange(self.width) - (self.width - 1) / 2.0) * self.pixel_size_um

    def pixel_y_um(self) -> np.ndarray:
        """Camera-frame ``y`` of the pixel centres of one column.

        Returns
        -------
        numpy.ndarray, shape (H,)
            ``(row - (H - 1) / 2) * pixel_size_um``, um.
        """
        return (np.arange(self.height) - (self.height - 1) / 2.0) * self.pixel_size_um

    def replace(self, **changes) -> "Camera":
        """A copy with some fields changed (validated again).

        Derived defaults (``psf_sigma_um``, ``gain_dn_per_e``) stay at their resolved
        values unless they are passed again (``None`` re-derives them).

        Parameters
        ----------
        **changes
            Fields of :class:`Camera` and their new values (units as in the class).

        Returns
        -------
        Camera

        Raises
        ------
        ValueError
            If a new value is out of its range.

        Examples
        --------
        >>> import synth
        >>> synth.Camera(shape=(64, 64)).replace(pixel_size_um=0.5).pixel_size_um
        0.5
        """
        return replace(self, **changes)

    def to_dict(self) -> dict:
        """All fields as plain Python values (for provenance records).

        Returns
        -------
        dict
            Field name to value (``shape`` as a list, ``distortion`` as its dict or
            ``None``), units as in the class; JSON-ready (``Camera(**d)`` rebuilds it).
        """
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["shape"] = list(self.shape)
        d["distortion"] = None if self.distortion is None else self.distortion.to_dict()
        return d

    # ----------------------------------------------------------------- presets
    @classmethod
    def paper(cls, **changes) -> "Camera":
        """The robot paper's measurement camera, full sensor (3088 x 2076 pixels).

        IDS UI-3880CP (Sony IMX178, 2.4 um pixels, 12-bit output) behind a Mitutoyo 10x
        objective (NA 0.28), 150 ms exposure (robot paper, Sec. VI-A); object-space pixel 0.24 um.
        The real camera is a colour (Bayer) model; this is its monochrome equivalent.

        Parameters
        ----------
        **changes
            Fields to set differently (e.g. ``shape=(512, 512)`` for a crop).

        Returns
        -------
        Camera
        """
        base = dict(shape=(2076, 3088))
        base.update(changes)
        return cls(**base)

    @classmethod
    def scmos(cls, magnification: float = 10.0, **changes) -> "Camera":
        """A scientific CMOS camera (2048 x 2048, 6.5 um pixels, 16-bit) on a microscope.

        Figures typical of front-illuminated sCMOS data sheets (ORCA-Flash4.0 class):
        QE 0.72 at 550 nm, full well 30000 e-, read noise 1.6 e- rms, dark current
        0.06 e-/s (cooled), PRNU 0.3 %, DSNU 0.3 e-, offset 100 DN, gain from the full
        well.

        Parameters
        ----------
        magnification : float
            Optical magnification (> 0): ``pixel_size_um = 6.5 / magnification``.
        **changes
            Other fields to set differently.

        Returns
        -------
        Camera
        """
        mag = _number("magnification", magnification, 0, 1e4, lo_open=True)
        base = dict(
            shape=(2048, 2048), pixel_size_um=6.5 / mag, quantum_efficiency=0.72,
            full_well_e=30000.0, bit_depth=16, offset_dn=100.0, read_noise_e=1.6,
            dark_current_e_per_s=0.06, prnu=0.003, dsnu_e=0.3, illumination_photons=30000.0,
        )
        base.update(changes)
        return cls(**base)

    @classmethod
    def ideal(cls, shape=(64, 64), pixel_size_um: float = 1.0, **changes) -> "Camera":
        """A fast camera with an ideal sensor, for tests and examples.

        Perfect optics (``psf="none"``), full fill factor, 16 bits, unit gain, no read
        noise, dark current or fixed-pattern noise. Shot noise remains when rendering with
        ``noise=True``.

        Parameters
        ----------
        shape : (int, int)
            Image shape ``(H, W)``, pixels.
        pixel_size_um : float
            Object-space pixel size, um.
        **changes
            Other fields to set differently.

        Returns
        -------
        Camera
        """
        base = dict(
            shape=shape, pixel_size_um=pixel_size_um, psf="none", fill_factor=1.0, bit_depth=16,
            offset_dn=0.0, read_noise_e=0.0, dark_current_e_per_s=0.0, prnu=0.0, dsnu_e=0.0,
            full_well_e=60000.0, illumination_photons=50000.0, pattern_contrast=1.0,
            quantum_efficiency=1.0, gain_dn_per_e=1.0,
        )
        base.update(changes)
        return cls(**base)
