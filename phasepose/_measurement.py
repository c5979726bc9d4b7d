"""The result of measuring one image: pose, uncertainty and quality figures."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ._calibration import CameraCalibration

__all__ = ["Measurement", "DecodingInfo", "FieldModel", "center_point", "FIELD_KEYS"]


def center_point(x_um: float, y_um: float, theta_rad: float) -> tuple[float, float]:
    """The pattern point seen at the image centre, ``c = -R(theta)^T t``.

    Parameters
    ----------
    x_um, y_um : float
        The pose's translation ``t``, micrometres.
    theta_rad : float
        The pose's rotation, radians.

    Returns
    -------
    (float, float)
        ``(u, v)`` in the pattern frame, micrometres (the same numbers as
        :attr:`phasepose.Measurement.center_um`).
    """
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    return (-(c * x_um + s * y_um), -(-s * x_um + c * y_um))


@dataclass(frozen=True)
class DecodingInfo:
    """How the absolute code of a coded target was read (see ``docs/megarena.md``).

    Attributes
    ----------
    row_index, col_index : int
        Lattice indices ``(i, j)`` of the dot nearest the image centre.
    bits_visible : tuple[int, int]
        Coding lines read along the row and column axes.
    bit_errors : tuple[int, int]
        Visible bits that disagree with the code at the decoded offset, per axis.
    margin : tuple[int, int]
        Per axis, mismatches of the second-best offset minus those of the best one.
    quadrant : int
        Number of quarter turns (0..3) resolved from the 3x3 super-cell.
    p_wrong : float
        Probability, given the model of the cells' scores, that another position (another
        offset of the code or another orientation) is the true one; the decoding was
        accepted because it is at most ``max_p_wrong`` (``docs/megarena.md``). It reads 0
        when it is below the smallest double (about 1e-308); NaN when not computed.
    """

    row_index: int
    col_index: int
    bits_visible: tuple[int, int]
    bit_errors: tuple[int, int]
    margin: tuple[int, int]
    quadrant: int
    p_wrong: float = math.nan


@dataclass(frozen=True)
class FieldModel:
    """The local map from pixels to the pattern at the image centre, beside the pose.

    The map is ``J = dp/dx`` (``docs/conventions.md``): the pose's ``theta_rad`` and
    ``pixel_size_um`` are its nearest rotation and mean scale (polar decomposition ``J = Q
    P``, ``Q = R(theta)^T``, ``pixel_size = sqrt(det J)``); the stretch ``P`` is the rest.

    Attributes
    ----------
    model : str
        The field model fitted: ``"rigid"`` (``P`` is the pixel size times the identity),
        ``"affine"`` (the two lattice carriers free) or ``"lens"`` (the image undistorted
        through a lens and an affine map, then measured: ``docs/method.md``, "Lens
        distortion"; ``J`` is then the full map at the raw image centre).
    jacobian_um_per_px : ((float, float), (float, float))
        ``J``, rows of pattern ``(u, v)``, columns camera ``(x, y)``, um/px.
    sigma_jacobian_um_per_px : ((float, float), (float, float))
        Standard uncertainties of its entries, um/px.
    anisotropy : float
        ``(P00 - P11) / (P00 + P11)``, dimensionless: the relative difference of the
        scales along the camera's ``x`` and ``y`` (0 for a rigid model).
    shear : float
        ``2 P01 / (P00 + P11)``, dimensionless: the symmetric shear (two perpendicular
        pattern axes appear ``2 shear`` rad from perpendicular; 0 for a rigid model).
    sigma_anisotropy, sigma_shear : float
        Their standard uncertainties (NaN for a rigid model, which does not estimate them).
    tilt_rad : float
        Orthographic tilt of the target plane, ``acos(s2 / s1)`` for the singular values
        ``s1 >= s2`` of ``P``, rad. Its sign is ambiguous: planes tilted by ``+tilt`` and
        ``-tilt`` project alike. A pixel aspect other than 1 looks the same.
    tilt_direction_rad : float
        Direction in the camera frame (from ``x`` towards ``y``) of the larger singular
        value's vector, in ``(-pi/2, pi/2]``, rad: the direction in which the target is
        foreshortened; the tilt's axis is perpendicular to it.
    score : float
        The score statistic of the affine model at the rigid fit (chi-square with 2 degrees
        of freedom for a rigid lattice; NaN where the rigid fit was not made or has no
        noise level).
    score_threshold : float
        The threshold above which ``field="auto"`` fits the affine model.
    lens : CameraCalibration or None
        The lens the image was measured through (``model="lens"``: estimated from the
        image, or the calibration given), with its covariance; None without one.
    """

    model: str
    jacobian_um_per_px: tuple[tuple[float, float], tuple[float, float]]
    sigma_jacobian_um_per_px: tuple[tuple[float, float], tuple[float, float]]
    anisotropy: float = 0.0
    shear: float = 0.0
    sigma_anisotropy: float = math.nan
    sigma_shear: float = math.nan
    tilt_rad: float = 0.0
    tilt_direction_rad: float = 0.0
    score: float = math.nan
    score_threshold: float = math.nan
    lens: CameraCalibration | None = None

    @property
    def lens_k1(self) -> float:
        """The lens's ``k1`` (dimensionless), NaN without a lens."""
        return math.nan if self.lens is None else self.lens.k1

    @property
    def lens_k2(self) -> float:
        """The lens's ``k2`` (dimensionless), NaN without a lens."""
        return math.nan if self.lens is None else self.lens.k2

    @property
    def lens_center_x_px(self) -> float:
        """The lens's distortion centre, px right of the image centre; NaN without a lens."""
        return math.nan if self.lens is None else float(self.lens.center_px[0])

    @property
    def lens_center_y_px(self) -> float:
        """The lens's distortion centre, px below the image centre; NaN without a lens."""
        return math.nan if self.lens is None else float(self.lens.center_px[1])

    @property
    def lens_s1(self) -> float:
        """The lens's thin prism ``s1`` (dimensionless, along x), NaN without a lens."""
        return math.nan if self.lens is None else self.lens.s1

    @property
    def lens_s2(self) -> float:
        """The lens's thin prism ``s2`` (dimensionless, along y), NaN without a lens."""
        return math.nan if self.lens is None else self.lens.s2


#: The keys of :meth:`Measurement.to_dict` that come from its :class:`FieldModel` (name in
#: the dict -> attribute).
FIELD_KEYS = {"field_model": "model", "field_anisotropy": "anisotropy",
              "field_sigma_anisotropy": "sigma_anisotropy", "field_shear": "shear",
              "field_sigma_shear": "sigma_shear", "field_tilt_rad": "tilt_rad",
              "field_tilt_direction_rad": "tilt_direction_rad", "field_score": "score",
              "field_lens_k1": "lens_k1", "field_lens_k2": "lens_k2", "field_lens_center_x_px": "lens_center_x_px",
              "field_lens_center_y_px": "lens_center_y_px", "field_lens_s1": "lens_s1", "field_lens_s2": "lens_s2"}


@dataclass(frozen=True, repr=False)
class Measurement:
    """Pose of a pattern in one image (``docs/conventions.md``), with 1-sigma uncertainties.

    Attributes
    ----------
    x_um, y_um : float
        Camera-frame position ``t`` of the pattern origin (periodic pattern: of the dot
        nearest the image centre), micrometres.
    theta_rad : float
        Rotation of the pattern in the camera frame, radians; ``(-pi/4, pi/4]`` for a
        periodic pattern, ``(-pi, pi]`` for a decoded one.
    pixel_size_um : float
        Object-space pixel size measured from the lattice period, micrometres.
    sigma_x_um, sigma_y_um, sigma_theta_rad, sigma_pixel_size_um : float
        Standard uncertainties (1 sigma) of this frame, from the fit residual.
    absolute : bool
        True when the absolute code was decoded.
    period_px : float
        Mean lattice period measured in pixels.
    snr : float
        Carrier signal-to-noise ratio (amplitude over noise per carrier, weakest carrier).
    residual : float
        RMS of the lattice-fit residual, in the image's grey levels.
    n_periods : float
        Lattice periods inside the fitted region (geometric mean of both axes).
    decoding : DecodingInfo or None
        Details of the decoding for a coded target.
    sigma_center_u_um, sigma_center_v_um : float
        Standard uncertainty of :attr:`center_um`, the pattern point at the image centre
        (for a coded target far better known than the origin ``t``, whose uncertainty
        includes ``|c| sigma_theta``).
    polarity : {"bright", "dark"}
        The dots the pose refers to: brighter than the background or darker
        (``docs/conventions.md``, "Polarity"); the pattern's, or on a coded target with
        ``polarity="auto"`` the one read from the code.
    field : FieldModel or None
        The field model and the affine part of the local map; None where not known (a
        measurement made or read without it).
    """

    x_um: float
    y_um: float
    theta_rad: float
    pixel_size_um: float
    sigma_x_um: float
    sigma_y_um: float
    sigma_theta_rad: float
    sigma_pixel_size_um: float
    absolute: bool
    period_px: float = math.nan
    snr: float = math.nan
    residual: float = math.nan
    n_periods: float = math.nan
    decoding: DecodingInfo | None = None
    sigma_center_u_um: float = math.nan
    sigma_center_v_um: float = math.nan
    polarity: str = "bright"
    field: FieldModel | None = None

    @property
    def center_um(self) -> tuple[float, float]:
        """Pattern point seen at the image centre, ``c = -R(theta)^T t``, micrometres."""
        return center_point(self.x_um, self.y_um, self.theta_rad)

    def to_dict(self) -> dict:
        """Flat dictionary of the fields and the centre point, the same keys for every pattern.

        Returns
        -------
        dict
            The fields by name (units as in the attribute names: ``_um`` micrometres,
            ``_rad`` radians, ``period_px`` pixels) with ``center_u_um`` and ``center_v_um``
            (:attr:`center_um`, micrometres) before their sigmas, then the decoding details
            with a ``decoding_`` prefix (``decoding_row_index``, ..., pairs as ``(row, col)``
            tuples). Without a decoding (a periodic pattern) those keys are present with the
            value None. Then the field model's figures (:data:`FIELD_KEYS`: ``field_model``,
            ``field_anisotropy`` ...), None when :attr:`field` is None.

        Examples
        --------
        >>> m = Measurement(x_um=-3.0, y_um=4.0, theta_rad=0.0, pixel_size_um=0.6, sigma_x_um=1e-3,
        ...                 sigma_y_um=1e-3, sigma_theta_rad=1e-6, sigma_pixel_size_um=1e-6, absolute=False)
        >>> d = m.to_dict()
        >>> d["center_u_um"], d["center_v_um"], d["decoding_row_index"]
        (3.0, -4.0, None)
        """
        fieldwise = asdict(replace(self, field=None))
        dec = fieldwise.pop("decoding")
        fieldwise.pop("field")
        d = {}
        for k, v in fieldwise.items():
            if k == "sigma_center_u_um":  # the centre point beside its uncertainty
                d["center_u_um"], d["center_v_um"] = self.center_um
            d[k] = v
        for f in fields(DecodingInfo):
            d[f"decoding_{f.name}"] = None if dec is None else dec[f.name]
        fm = self.field
        for k, name in FIELD_KEYS.items():
            d[k] = None if fm is None else getattr(fm, name)
        return d

    def __repr__(self) -> str:
        # Digits to the resolution of the method: 0.1 nm for positions, 1 nrad for angles.
        cu, cv = self.center_um
        lines = [
            f"Measurement(x={self.x_um:.4f} um, y={self.y_um:.4f} um, theta={self.theta_rad:.6f} rad, "
            f"absolute={self.absolute}, polarity={self.polarity},",
            f"  sigma: x {self.sigma_x_um * 1e3:.2f} nm, y {self.sigma_y_um * 1e3:.2f} nm, "
            f"theta {self.sigma_theta_rad * 1e6:.3f} urad; center=({cu:.4f}, {cv:.4f}) um "
            f"+- ({self.sigma_center_u_um * 1e3:.2f}, {self.sigma_center_v_um * 1e3:.2f}) nm,",
            f"  pixel_size={self.pixel_size_um:.6f} um, period={self.period_px:.3f} px, snr={self.snr:.1f}, "
            f"residual={self.residual:.4g}, n_periods={self.n_periods:.1f}"
            + (")" if self.decoding is None else ","),
        ]
        if self.decoding is not None:
            dec = self.decoding
            lines.append(f"  decoding: i={dec.row_index}, j={dec.col_index}, bits {dec.bits_visible}, "
                         f"errors {dec.bit_errors}, margin {dec.margin}, quadrant {dec.quadrant}, "
                         f"p_wrong {dec.p_wrong:.2g})")
        return "\n".join(lines)
