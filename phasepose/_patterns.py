"""Pattern definitions shared by the instrument (``phasepose``) and the simulator (``synth``).

A pattern is a lattice of dots of period ``P = period_um``; dot ``(i, j)`` (row ``i``,
column ``j``) is centred at pattern coordinates ``(u, v) = (j*P, i*P)`` micrometres
(docs/conventions.md). Two kinds exist:

* ``PeriodicPattern``: every dot present (optionally a finite ``n_rows x n_cols``
  extent), square dots or a pure sinusoidal (``"cosine"``) lattice;
* ``MegarenaPattern``: the absolute coded target (dots left out to spell a binary
  code, docs/megarena.md).

Periods are accepted from 0.1 um to 10 mm (``PERIOD_RANGE_UM``): a value outside is
taken for a unit mistake and refused, with the range in the message.

Files: ``save_pattern`` writes phasepose's JSON, ``load_pattern`` reads it and the
Vernier-style JSON (one top-level key naming the class, lengths in its ``"unit"``).
"""

from __future__ import annotations

import json
import math
import os
import warnings
from dataclasses import dataclass, field
from typing import Union

import numpy as np

from ._megarena import POLARITIES, check_depth, check_polarity_option, code_bits, dot_present, line_sequence, n_lines
from ._version import __version__
from ._validate import read_json_file

__all__ = ["PeriodicPattern", "MegarenaPattern", "Pattern", "load_pattern", "save_pattern"]

PROFILES = ("square", "cosine")


# Accepted lattice periods, micrometres. phasepose measures a lattice imaged by a camera
# through optics: visible light cannot resolve a period much below 0.2 um (Abbe limit
# lambda / (2 NA) with lambda = 0.4 um, NA = 1), so 0.1 um leaves a margin for any optical
# set-up. Above 10 mm, seeing the several periods a measurement needs takes a field of view
# of decimetres; such a value is far more likely a length in the wrong unit (metres or
# millimetres written as micrometres) than a real target.
PERIOD_RANGE_UM = (0.1, 10_000.0)


def _range_text() -> str:
    lo, hi = PERIOD_RANGE_UM
    return f"{lo:g} um to {hi / 1000:g} mm ({lo:g} to {hi:g} um)"


def _positive_finite(name: str, value) -> float:
    """``value`` as a float; refused unless a positive finite number (micrometres)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number in micrometres (got {value!r})") from None
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a positive finite number in micrometres (got {value!r})")
    return v


def _period(value) -> float:
    """A lattice period in micrometres, refused outside ``PERIOD_RANGE_UM``."""
    p = _positive_finite("period_um", value)
    lo, hi = PERIOD_RANGE_UM
    if not lo <= p <= hi:
        raise ValueError(
            f"period_um = {p:g} um is outside the accepted range {_range_text()}; give the period in "
            "micrometres"
        )
    return p


def _dot_size(period_um: float, dot_size_um) -> float:
    if dot_size_um is None:
        return period_um / 2.0
    d = _positive_finite("dot_size_um", dot_size_um)
    if d >= period_um:
        raise ValueError(
            f"dot_size_um must be smaller than period_um (got {d} >= {period_um}); "
            "dots would touch or overlap"
        )
    return d


def _roi(value) -> tuple[float, float, float, float] | None:
    if value is None:
        return None
    try:
        roi = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"region_of_interest must be 4 numbers (u0, v0, width, height) in um (got {value!r})") from None
    if len(roi) != 4 or not all(math.isfinite(v) for v in roi) or roi[2] <= 0 or roi[3] <= 0:
        raise ValueError(
            "region_of_interest must be (u0_um, v0_um, width_um, height_um) with positive "
            f"width and height (got {value!r})"
        )
    return roi  # type: ignore[return-value]


@dataclass(frozen=True)
class PeriodicPattern:
    """A plain dot lattice without code: the pose is known modulo one period.

    Parameters
    ----------
    period_um : float
        Lattice period ``P`` in micrometres, from 0.1 um to 10 mm (``PERIOD_RANGE_UM``).
    dot_size_um : float, optional
        Side of the square dots in micrometres, smaller than ``P``; default ``P/2``.
        Ignored for ``"cosine"``.
    profile : {"square", "cosine"}
        ``"square"``: bright square dots of side ``dot_size_um`` on a dark background.
        ``"cosine"``: the pure sinusoidal lattice
        ``I(u, v) = (1 + cos(2 pi u/P)) (1 + cos(2 pi v/P)) / 4`` (range 0..1), whose image
        is known in closed form: the renderer's analytic oracle.
    n_rows, n_cols : int, optional
        Finite extent in dots (dots ``0..n_rows-1`` by ``0..n_cols-1``); default unbounded.
    description : str, optional
        Free text kept in pattern files.
    polarity : {"bright", "dark"}
        How the dots appear in the image: ``"bright"`` (default), brighter than the
        background; ``"dark"``, darker (the same target seen in transmission instead of
        reflection, say). A lattice alone cannot tell which features are its dots: with
        ``"dark"`` the pose refers to the dark features, half a period along both axes from
        the bright ones (docs/conventions.md, "Polarity").

    Raises
    ------
    ValueError
        A period outside the accepted range, a dot not smaller than the period, an
        unknown profile or polarity, or an extent that is not a positive integer; the
        message says which.

    See Also
    --------
    MegarenaPattern : the absolute coded target.
    load_pattern, save_pattern : pattern files.

    Examples
    --------
    >>> PeriodicPattern(period_um=9.0).dot_size_um
    4.5
    """

    period_um: float
    dot_size_um: float | None = None
    profile: str = "square"
    n_rows: int | None = None
    n_cols: int | None = None
    description: str = ""
    polarity: str = "bright"

    def __post_init__(self):
        p = _period(self.period_um)
        object.__setattr__(self, "period_um", p)
        object.__setattr__(self, "dot_size_um", _dot_size(p, self.dot_size_um))
        if self.profile not in PROFILES:
            raise ValueError(f"profile must be one of {PROFILES} (got {self.profile!r})")
        check_polarity_option(self.polarity, POLARITIES)
        for name in ("n_rows", "n_cols"):
            v = getattr(self, name)
            if v is not None:
                if isinstance(v, bool) or int(v) != v or int(v) < 1:
                    raise ValueError(f"{name} must be a positive integer or None (got {v!r})")
                object.__setattr__(self, name, int(v))

    @property
    def kind(self) -> str:
        """The kind of pattern, ``"periodic"``."""
        return "periodic"

    @property
    def absolute(self) -> bool:
        """Whether the pose is absolute: False, the pose is defined modulo the lattice."""
        return False

    def dot_present(self, i, j) -> np.ndarray:
        """Whether dot ``(i, j)`` exists: every dot inside the extent.

        Parameters
        ----------
        i, j : int or array_like of int
            Dot row and column indices; broadcast against each other.

        Returns
        -------
        ndarray of bool
            True where the dot exists, of the broadcast shape of ``i`` and ``j``.
        """
        i = np.asarray(i)
        j = np.asarray(j)
        out = np.ones(np.broadcast(i, j).shape, dtype=bool)
        if self.n_rows is not None:
            out &= (i >= 0) & (i < self.n_rows)
        if self.n_cols is not None:
            out &= (j >= 0) & (j < self.n_cols)
        return out

    def to_dict(self) -> dict:
        """The pattern's fields as a dict of keyword arguments.

        Returns
        -------
        dict
            ``period_um``, ``dot_size_um`` (micrometres), ``profile`` and ``polarity``, plus
            ``n_rows``, ``n_cols`` and ``description`` when set: ``PeriodicPattern(**d)``
            rebuilds it.
        """
        d = {"period_um": self.period_um, "dot_size_um": self.dot_size_um, "profile": self.profile,
             "polarity": self.polarity}
        if self.n_rows is not None:
            d["n_rows"] = self.n_rows
        if self.n_cols is not None:
            d["n_cols"] = self.n_cols
        if self.description:
            d["description"] = self.description
        return d


@dataclass(frozen=True)
class MegarenaPattern:
    """The Megarena absolute coded target (docs/megarena.md): the pose is absolute.

    Dots are left out of a square lattice to spell a binary code along both axes, so that
    a view of a few tens of periods tells where on the target it is.

    Parameters
    ----------
    period_um : float
        Lattice period ``P`` in micrometres, from 0.1 um to 10 mm (``PERIOD_RANGE_UM``);
        real targets: 9 um.
    code_depth : int
        Code depth ``n`` in 4..12; the target has ``3K`` lines per axis, ``K = 2**n + n - 2``.
    dot_size_um : float, optional
        Side of the square dots in micrometres, smaller than ``P``; default ``P/2``.
    region_of_interest : (u0, v0, width, height), optional
        Part of the target that fabrication files cover, in layout coordinates (pattern
        coordinates plus ``P/4`` on both axes, the frame of fabrication files), um; default
        the whole target.
    description : str, optional
        Free text kept in pattern files.
    polarity : {"auto", "bright", "dark"}
        How the dots appear in the image: ``"auto"`` (default) reads it from the code's
        own structure (bright dots on a dark background, as in reflection, or dark dots on
        a bright one, as in transmission; docs/megarena.md, "Dark dots"); ``"bright"`` and
        ``"dark"`` prescribe it, and an image that plainly shows the other contrast is
        refused.

    Raises
    ------
    ValueError
        A period outside the accepted range, a code depth outside 4..12, a dot not smaller
        than the period, a malformed region or an unknown polarity; the message says which.

    See Also
    --------
    PeriodicPattern : a lattice without code.

    References
    ----------
    A. N. Andre, P. Sandoz, B. Mauze, M. Jacquot and G. J. Laurent, "Sensing one nanometer
    over ten centimeters: a micro-encoded target for visual in-plane position measurement",
    IEEE/ASME Transactions on Mechatronics, 2020.

    Examples
    --------
    >>> pat = MegarenaPattern(period_um=9.0, code_depth=12)
    >>> pat.n_lines, round(pat.size_um / 1000, 1)
    (12318, 110.9)
    """

    period_um: float
    code_depth: int
    dot_size_um: float | None = None
    region_of_interest: tuple[float, float, float, float] | None = None
    description: str = ""
    polarity: str = "auto"
    profile: str = field(default="square", init=False)

    def __post_init__(self):
        p = _period(self.period_um)
        object.__setattr__(self, "period_um", p)
        object.__setattr__(self, "code_depth", check_depth(self.code_depth))
        object.__setattr__(self, "dot_size_um", _dot_size(p, self.dot_size_um))
        object.__setattr__(self, "region_of_interest", _roi(self.region_of_interest))
        check_polarity_option(self.polarity, ("auto",) + POLARITIES)

    @property
    def kind(self) -> str:
        """The kind of pattern, ``"megarena"``."""
        return "megarena"

    @property
    def absolute(self) -> bool:
        """Whether the pose is absolute: True, decoding gives the absolute pose."""
        return True

    @property
    def bits(self) -> np.ndarray:
        """Coding bits ``B``: read-only int array of length ``K``."""
        return code_bits(self.code_depth)

    @property
    def line_sequence(self) -> np.ndarray:
        """Line sequence ``S``: read-only int array of length ``3K``."""
        return line_sequence(self.code_depth)

    @property
    def n_lines(self) -> int:
        """Number of lattice lines per axis, ``3K``."""
        return n_lines(self.code_depth)

    @property
    def size_um(self) -> float:
        """Side of the full target, ``3K * P`` micrometres."""
        return self.n_lines * self.period_um

    def dot_present(self, i, j) -> np.ndarray:
        """Whether dot ``(i, j)`` exists (a dot is left out where the code says so).

        Computed from the code for the requested dots only: the whole target is never built.

        Parameters
        ----------
        i, j : int or array_like of int
            Dot row and column indices; broadcast against each other.

        Returns
        -------
        ndarray of bool
            True where the dot exists (False outside the target), of the broadcast shape.
        """
        return dot_present(self.code_depth, i, j)

    def to_dict(self) -> dict:
        """The pattern's fields as a dict of keyword arguments.

        Returns
        -------
        dict
            ``period_um``, ``code_depth``, ``dot_size_um`` (micrometres) and ``polarity``,
            plus ``region_of_interest`` and ``description`` when set:
            ``MegarenaPattern(**d)`` rebuilds it.
        """
        d = {"period_um": self.period_um, "code_depth": self.code_depth, "dot_size_um": self.dot_size_um,
             "polarity": self.polarity}
        if self.region_of_interest is not None:
            d["region_of_interest"] = list(self.region_of_interest)
        if self.description:
            d["description"] = self.description
        return d


Pattern = Union[PeriodicPattern, MegarenaPattern]

_KINDS = {"PeriodicPattern": PeriodicPattern, "MegarenaPattern": MegarenaPattern}

# Vernier-style keys -> our keyword names, per kind.
_VERNIER_KEYS = {
    "PeriodicPattern": {"period": "period_um", "dotSize": "dot_size_um", "nRows": "n_rows",
                        "nCols": "n_cols", "description": "description"},
    "MegarenaPattern": {"period": "period_um", "codeDepth": "code_depth", "dotSize": "dot_size_um",
                        "regionOfInterest": "region_of_interest", "description": "description"},
}
_OWN_EXTRA = {"PeriodicPattern": {"profile", "polarity"}, "MegarenaPattern": {"polarity"}}
_UNITS_UM = {"µm", "um", "micrometer", "micrometre", "micrometers", "micrometres", "micron", "microns"}
_UNITS_SCALE = {"nm": 1e-3, "nanometer": 1e-3, "mm": 1e3, "millimeter": 1e3, "m": 1e6, "meter": 1e6}


def save_pattern(pattern: Pattern, path) -> None:
    """Write ``pattern`` as JSON readable by `load_pattern` (and by Vernier-style readers).

    The file holds one top-level key, the class name, with the Vernier-style keys
    (``period``, ``codeDepth``, ``dotSize``, ``unit``, ...) plus phasepose's own fields
    (``profile``, ``polarity``); lengths are written in micrometres with
    ``"unit": "micrometer"``.

    Parameters
    ----------
    pattern : PeriodicPattern or MegarenaPattern
        The pattern to write.
    path : str or path-like
        The file to write (replaced if it exists).

    Raises
    ------
    ValueError
        ``pattern`` is not one of the pattern classes.

    Examples
    --------
    >>> import os, tempfile
    >>> path = os.path.join(tempfile.mkdtemp(), "target.json")
    >>> save_pattern(MegarenaPattern(period_um=9.0, code_depth=12), path)
    >>> load_pattern(path) == MegarenaPattern(period_um=9.0, code_depth=12)
    True
    """
    kind = type(pattern).__name__
    if kind not in _KINDS:
        raise ValueError(f"cannot save a {kind}; supported: {sorted(_KINDS)}")
    body: dict = {"unit": "micrometer", "period": pattern.period_um, "dotSize": pattern.dot_size_um}
    if isinstance(pattern, MegarenaPattern):
        body["codeDepth"] = pattern.code_depth
        if pattern.region_of_interest is not None:
            body["regionOfInterest"] = list(pattern.region_of_interest)
    else:
        body["profile"] = pattern.profile
        if pattern.n_rows is not None:
            body["nRows"] = pattern.n_rows
        if pattern.n_cols is not None:
            body["nCols"] = pattern.n_cols
    if pattern.description:
        body["description"] = pattern.description
    body["polarity"] = pattern.polarity
    body["phaseposeVersion"] = __version__
    with open(os.fspath(path), "w", encoding="utf-8") as f:
        json.dump({kind: body}, f, indent=2, ensure_ascii=False)
        f.write("\n")


def pattern_from_dict(data: dict, source: str = "pattern") -> Pattern:
    """Build a pattern from the parsed JSON of a pattern file (one top-level kind key).

    Lengths are read in the file's ``unit``; a file without one is read in micrometres
    with a ``UserWarning`` that names ``source`` (see :func:`load_pattern`).
    """
    if not isinstance(data, dict) or len(data) != 1:
        raise ValueError(
            "a pattern file holds exactly one top-level key naming the pattern kind, one of "
            f"{sorted(_KINDS)} (got keys {list(data) if isinstance(data, dict) else type(data).__name__})"
        )
    (kind, body), = data.items()
    if kind not in _KINDS:
        raise ValueError(f"unsupported pattern kind {kind!r}; supported kinds: {sorted(_KINDS)}")
    if not isinstance(body, dict):
        raise ValueError(f"the value of {kind!r} must be an object of fields")
    mapping = _VERNIER_KEYS[kind]
    unit = None
    scale = 1.0
    kwargs = {}
    unknown = []
    for key, value in body.items():
        if key == "unit":
            unit = str(value).strip()
            if unit in _UNITS_UM:
                scale = 1.0
            elif unit in _UNITS_SCALE:
                scale = _UNITS_SCALE[unit]
            else:
                raise ValueError(
                    f"unsupported unit {value!r} in {kind}; use one of 'micrometer' ('µm', 'um'), "
                    "'nm', 'mm' or 'm'"
                )
        elif key == "phaseposeVersion":
            continue
        elif key in mapping:
            kwargs[mapping[key]] = value
        elif key in _OWN_EXTRA[kind]:
            kwargs[key] = value
        else:
            unknown.append(key)
    if unknown:
        supported = sorted(set(mapping) | _OWN_EXTRA[kind] | {"unit"})
        raise ValueError(f"unsupported field(s) {unknown} for {kind}; supported fields: {supported}")
    if "period_um" not in kwargs:
        raise ValueError(f"{kind} needs a 'period' field (in the file's unit, micrometres by default)")
    period = _file_period(kwargs["period_um"], unit, scale)
    kwargs["period_um"] = period
    if kwargs.get("dot_size_um") is not None:
        kwargs["dot_size_um"] = float(kwargs["dot_size_um"]) * scale
    if kwargs.get("region_of_interest") is not None:
        kwargs["region_of_interest"] = [float(v) * scale for v in kwargs["region_of_interest"]]
    if kind == "MegarenaPattern" and "code_depth" not in kwargs:
        raise ValueError("MegarenaPattern needs a 'codeDepth' field (4..12)")
    pattern = _KINDS[kind](**kwargs)
    if unit is None:
        # Warned only once the file is known to be valid, so that an error is never hidden
        # behind the warning (as when warnings are turned into errors).
        warnings.warn(
            f"{source}: {kind} has no 'unit' field; its lengths are read as micrometres (period {period:g} um). "
            'Write "unit": "micrometer" (or "nm", "mm", "m") in the file to say so and silence this warning.',
            UserWarning, stacklevel=3,
        )
    return pattern


def _file_period(value, unit, scale) -> float:
    """The 'period' field of a pattern file in micrometres; refused outside ``PERIOD_RANGE_UM``."""
    if isinstance(value, bool):
        value = None
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"'period' must be a positive number (got {value!r})")
    p = v * scale
    lo, hi = PERIOD_RANGE_UM
    if not lo <= p <= hi:
        given = f"{value!r} {unit}" if unit is not None else f"{value!r} (no 'unit' field: micrometres)"
        raise ValueError(
            f"'period' {given} is {p:g} um, outside the accepted range {_range_text()}; "
            "check the period and the file's 'unit' field"
        )
    return p


def load_pattern(path) -> Pattern:
    """Read a pattern from phasepose's JSON or the Vernier-style JSON.

    The file holds one top-level key naming the class, ``"PeriodicPattern"`` or
    ``"MegarenaPattern"``, whose fields are ``period``, ``dotSize``, ``codeDepth``,
    ``regionOfInterest``, ``nRows``, ``nCols``, ``description`` (Vernier's names),
    ``profile`` and ``polarity`` (a file without it: ``"bright"`` for a periodic pattern,
    ``"auto"`` for a coded one); lengths are in the file's ``unit``: ``"micrometer"`` (also ``"µm"``,
    ``"um"``, ``"micron"``), ``"nm"``, ``"mm"`` or ``"m"``. Examples of accepted files::

        {"MegarenaPattern": {"unit": "µm", "period": 9.0, "codeDepth": 12}}
        {"PeriodicPattern": {"unit": "micrometer", "period": 15.0, "nRows": 37, "nCols": 31}}

    A file without ``unit`` is read in micrometres, with a ``UserWarning`` that says so;
    writing the unit in the file silences it.

    Parameters
    ----------
    path : str or path-like
        The pattern file (JSON, UTF-8).

    Returns
    -------
    PeriodicPattern or MegarenaPattern
        The pattern, lengths in micrometres.

    Raises
    ------
    FileNotFoundError
        The file does not exist.
    ValueError
        Not JSON, an unknown kind, an unknown field or unit, a period outside 0.1 um to
        10 mm once converted (most often a wrong ``unit``), or another invalid value; the
        message names the file and the field.

    Warns
    -----
    UserWarning
        The file has no ``unit`` field (its lengths are taken as micrometres).
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"pattern file not found: {path}")
    data = read_json_file(path, "pattern file")
    try:
        return pattern_from_dict(data, path)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
