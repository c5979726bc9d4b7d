"""Pose tables on disk: a CSV streamed one row per frame and its JSON sidecar.

The CSV has one row per frame with the fixed columns :data:`COLUMNS` (units in the names,
``docs/conventions.md``); a run of several targets (:class:`phasepose.Target`) has one row per
frame and target, with a ``target`` column after ``frame`` (:func:`table_columns`). Rows are appended and flushed one at a time while a stack is
measured, so an interruption loses nothing already measured; a resumed run reads the frame
indices already present and measures the others. When the run ends, the table is rewritten
in frame order (atomically, through a temporary file) with the unwrapped columns filled.
Files are created with the mode the umask gives (``0666 & ~umask``).

The sidecar ``<name>.csv.json`` beside ``<name>.csv`` records the provenance: package version,
pattern, options, inputs, the start and end time of each run, and the counts by status.

A *table* here is a mapping from column name to a 1-D numpy array (a ``pandas.DataFrame``
works the same where only reading is needed).
"""

from __future__ import annotations

import csv
import datetime as _dt
import io
import json
import logging
import math
import os
import tempfile

import numpy as np

from ._measurement import center_point

__all__ = [
    "COLUMNS",
    "COLUMN_DOCS",
    "TARGET_COLUMN",
    "TARGET_COLUMN_DOC",
    "table_columns",
    "ADDED_COLUMNS",
    "UNWRAPPED_COLUMNS",
    "STATUS_OK",
    "PoseWriter",
    "read_poses",
    "write_poses",
    "sidecar_path",
    "legacy_sidecar_path",
    "parquet_path",
    "output_paths",
    "read_sidecar",
    "write_sidecar",
    "row_from_measurement",
    "table_from_rows",
    "to_pandas",
    "write_parquet",
    "require_parquet",
    "now_iso",
]

logger = logging.getLogger(__name__)

STATUS_OK = "ok"

_INT = ("frame", "page", "decoding_row_index", "decoding_col_index", "decoding_bits_visible_row",
        "decoding_bits_visible_col", "decoding_bit_errors_row", "decoding_bit_errors_col",
        "decoding_margin_row", "decoding_margin_col", "decoding_quadrant")
_BOOL = ("absolute", "tracked")
_STR = ("target", "source", "status", "message", "polarity", "field_model")

#: Column name -> meaning and unit, in file order.
COLUMN_DOCS = {
    "frame": "frame index in the input stack (0-based)",
    "source": "file the frame was read from",
    "page": "page or frame number inside that file (0 for single images)",
    "status": "'ok', or why the frame has no pose: read_error, shape_mismatch, "
              "pattern_not_found, decoding_failed, measurement_error, error",
    "message": "the reason when status is not 'ok'",
    "x_um": "pattern position x in the camera frame as measured on this frame, um "
            "(periodic pattern: the dot nearest the image centre)",
    "y_um": "pattern position y in the camera frame as measured on this frame, um",
    "theta_rad": "pattern rotation as measured on this frame, rad "
                 "(periodic: (-pi/4, pi/4]; coded: (-pi, pi])",
    "sigma_x_um": "1-sigma uncertainty of x_um, um",
    "sigma_y_um": "1-sigma uncertainty of y_um, um",
    "sigma_theta_rad": "1-sigma uncertainty of theta_rad, rad",
    "pixel_size_um": "object-space pixel size measured from the lattice, um",
    "sigma_pixel_size_um": "1-sigma uncertainty of pixel_size_um, um",
    "absolute": "true when the absolute code was decoded",
    "polarity": "'bright' or 'dark': the dots the pose refers to (brighter or darker than the background)",
    "period_px": "lattice period in pixels",
    "snr": "carrier signal-to-noise ratio (weakest carrier)",
    "residual": "RMS of the lattice-fit residual, image grey levels",
    "n_periods": "lattice periods inside the fitted region",
    "center_u_um": "pattern point seen at the image centre, u (pattern frame), um: c = -R(theta)^T t; "
                   "on a coded target known to the nanometre where x_um carries |c| sigma_theta",
    "center_v_um": "pattern point seen at the image centre, v (pattern frame), um",
    "sigma_center_u_um": "1-sigma uncertainty of the pattern point at the image centre, u, um",
    "sigma_center_v_um": "1-sigma uncertainty of the pattern point at the image centre, v, um",
    "decoding_row_index": "coded target: row index i of the dot nearest the image centre",
    "decoding_col_index": "coded target: column index j of that dot",
    "decoding_bits_visible_row": "coded target: coding lines read along the row axis",
    "decoding_bits_visible_col": "coded target: coding lines read along the column axis",
    "decoding_bit_errors_row": "coded target: bit errors along the row axis",
    "decoding_bit_errors_col": "coded target: bit errors along the column axis",
    "decoding_margin_row": "coded target: decoding margin along the row axis",
    "decoding_margin_col": "coded target: decoding margin along the column axis",
    "decoding_quadrant": "coded target: quarter turns resolved from the super-cell",
    "decoding_p_wrong": "coded target: probability, given the model of the cells read, that another "
                        "position is the true one",
    "field_model": "the field model fitted: 'rigid', 'affine' or 'lens' (measure's field option)",
    "field_anisotropy": "affine part of the local map at the image centre: (P00 - P11) / (P00 + P11) of its "
                        "stretch P (camera axes), dimensionless; 0 for a rigid model",
    "field_sigma_anisotropy": "1-sigma uncertainty of field_anisotropy (empty for a rigid model)",
    "field_shear": "symmetric shear 2 P01 / (P00 + P11) of the local map's stretch, dimensionless; 0 for a "
                   "rigid model",
    "field_sigma_shear": "1-sigma uncertainty of field_shear (empty for a rigid model)",
    "field_tilt_rad": "orthographic tilt of the target acos(s2 / s1) from the stretch's singular values, rad "
                      "(its sign is ambiguous)",
    "field_tilt_direction_rad": "camera-frame direction in which the target is foreshortened (the tilt's "
                                "axis is perpendicular to it), rad",
    "field_score": "score statistic of the affine model at the rigid fit (chi-square, 2 degrees of freedom, "
                   "on a rigid lattice)",
    "field_lens_k1": "radial distortion k1 of the lens the image was measured through (docs/lens.md), "
                     "dimensionless; empty without a lens",
    "field_lens_k2": "radial distortion k2 of that lens, dimensionless; empty without a lens",
    "field_lens_center_x_px": "the lens's distortion centre, px right of the image centre; empty without a lens",
    "field_lens_center_y_px": "the lens's distortion centre, px below the image centre; empty without a lens",
    "field_lens_s1": "the lens's thin prism s1 (x_u gains r_n rho^2 s1 along x, docs/lens.md), dimensionless; "
                     "empty without a lens",
    "field_lens_s2": "the lens's thin prism s2 (along y), dimensionless; empty without a lens",
    "tracked": "true when the frame was measured from the previous frame's fit (tracking), false when "
               "by the full single-frame path (first frame, a fallback, or tracking off)",
    "x_unwrapped_um": "x of one material point of the pattern followed over time, um "
                      "(periodic: unwrapped across frames; coded: x_um)",
    "y_unwrapped_um": "y of that point, um",
    "theta_unwrapped_rad": "rotation followed over time without 90-degree (periodic) or "
                           "360-degree jumps, rad",
}
COLUMNS = tuple(COLUMN_DOCS)
UNWRAPPED_COLUMNS = ("x_unwrapped_um", "y_unwrapped_um", "theta_unwrapped_rad")
#: The column naming the target of each row in a multi-target table (absent otherwise).
TARGET_COLUMN = "target"
TARGET_COLUMN_DOC = "name of the target this row measures (phasepose.Target; its pattern and region are in the sidecar)"


def table_columns(targets: bool = False) -> tuple:
    """The columns of a pose table, in file order.

    Parameters
    ----------
    targets : bool
        A multi-target table: :data:`TARGET_COLUMN` follows ``frame``.

    Returns
    -------
    tuple of str
        :data:`COLUMNS`, with the target column when ``targets``.
    """
    if not targets:
        return COLUMNS
    return COLUMNS[:1] + (TARGET_COLUMN,) + COLUMNS[1:]


#: Columns added after the first tables were written: a table without some of them is still
#: read (the centre point is computed from the pose, ``decoding_p_wrong`` and the field
#: figures read as NaN, ``field_model`` and ``polarity`` as '', ``tracked`` as false) and
#: resumed.
ADDED_COLUMNS = ("center_u_um", "center_v_um", "decoding_p_wrong", "field_model", "field_anisotropy",
                 "field_sigma_anisotropy", "field_shear", "field_sigma_shear", "field_tilt_rad",
                 "field_tilt_direction_rad", "field_score", "field_lens_k1", "field_lens_k2",
                 "field_lens_center_x_px", "field_lens_center_y_px", "tracked", "polarity", "field_lens_s1",
                 "field_lens_s2")


def now_iso() -> str:
    """The current time for provenance records.

    Returns
    -------
    str
        Local time, ISO 8601, to the second, with the UTC offset.
    """
    return _dt.datetime.now(_dt.timezone.utc).astimezone().isoformat(timespec="seconds")


def row_from_measurement(measurement) -> dict:
    """The pose columns of one measurement.

    Parameters
    ----------
    measurement : phasepose.Measurement

    Returns
    -------
    dict
        Column name -> value (:meth:`phasepose.Measurement.to_dict`, with each ``(row, col)``
        pair split into a ``_row`` and a ``_col`` column).

    Raises
    ------
    ValueError
        A field that has no column in :data:`COLUMNS`.
    """
    d = measurement.to_dict()
    row = {}
    for k, v in d.items():
        if isinstance(v, tuple):
            row[f"{k}_row"], row[f"{k}_col"] = v
        elif v is None and f"{k}_row" in COLUMN_DOCS:
            row[f"{k}_row"] = row[f"{k}_col"] = None
        else:
            row[k] = v
    unknown = set(row) - set(COLUMNS)
    if unknown:
        # A Measurement field this table does not know: say so rather than drop it.
        raise ValueError(f"Measurement fields {sorted(unknown)} have no column in the pose table's COLUMNS")
    return row


def _format(name: str, value) -> str:
    if value is None:
        return ""
    if name in _BOOL:
        return "true" if bool(value) else "false"
    if name in _STR:
        # One physical line per row: the resume logic relies on it.
        return " ".join(str(value).split())
    if name in _INT:
        if isinstance(value, float) and not math.isfinite(value):
            return ""
        return str(int(value))
    v = float(value)
    return "" if math.isnan(v) else repr(v)


def sidecar_path(path) -> str:
    """The provenance sidecar of a pose table: the table's full name plus ``.json``.

    Parameters
    ----------
    path : str or os.PathLike
        The pose table (CSV).

    Returns
    -------
    str
        ``poses.csv`` -> ``poses.csv.json``. Keeping the table's extension in the name means
        the sidecar can never be another file of the run (``-o pattern.csv`` must not write
        over ``pattern.json``).

    Raises
    ------
    ValueError
        The table's name ends in ``.json``.
    """
    path = os.fspath(path)
    if path.lower().endswith(".json"):
        raise ValueError(f"the pose table must not end in .json (got {path}); use e.g. poses.csv")
    return path + ".json"


def legacy_sidecar_path(path) -> str:
    """Where versions before the ``POSES.csv.json`` naming put the sidecar.

    Parameters
    ----------
    path : str or os.PathLike
        The pose table (CSV).

    Returns
    -------
    str
        ``poses.csv`` -> ``poses.json`` (read by a resume, never written).
    """
    return os.path.splitext(os.fspath(path))[0] + ".json"


def parquet_path(path) -> str:
    """The Parquet copy of a pose table.

    Parameters
    ----------
    path : str or os.PathLike
        The pose table (CSV).

    Returns
    -------
    str
        ``poses.csv`` -> ``poses.parquet``.
    """
    return os.path.splitext(os.fspath(path))[0] + ".parquet"


def output_paths(path, *, parquet: bool = False) -> list[str]:
    """Every file a run writing a pose table creates or replaces.

    Parameters
    ----------
    path : str or os.PathLike
        The pose table (CSV).
    parquet : bool
        Whether the run also writes the Parquet copy.

    Returns
    -------
    list of str
        The table, its sidecar and (with ``parquet``) the Parquet file.
    """
    out = [os.fspath(path), sidecar_path(path)]
    if parquet:
        out.append(parquet_path(path))
    return out


def _umask() -> int:
    """The process umask, read without changing it where the OS allows."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _atomic_write_text(path: str, text: str) -> None:
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=os.path.basename(path), dir=d)
    try:
        # mkstemp creates the file 0600; the result gets the mode open() would give it.
        if hasattr(os, "fchmod"):
            os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_sidecar(path, meta: dict) -> None:
    """Write the provenance sidecar of a pose table, atomically.

    Parameters
    ----------
    path : str or os.PathLike
        The pose table (CSV); the sidecar is :func:`sidecar_path` of it.
    meta : dict
        JSON-serialisable provenance (numpy scalars and arrays are converted).
    """
    _atomic_write_text(sidecar_path(path), json.dumps(meta, indent=2, default=_json_default) + "\n")


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, os.PathLike):
        return os.fspath(o)
    raise TypeError(f"cannot write {type(o).__name__} to JSON")


def read_sidecar(path) -> dict | None:
    """The provenance sidecar of pose table ``path``.

    Parameters
    ----------
    path : str or os.PathLike
        The pose table (CSV).

    Returns
    -------
    dict or None
        The sidecar's content; None when there is none. A sidecar named the way earlier
        versions named it (``poses.json`` beside ``poses.csv``) is read when the new one
        (``poses.csv.json``) is absent and it is a phasepose pose-table sidecar.

    Raises
    ------
    ValueError
        The sidecar is not valid JSON.
    """
    p = sidecar_path(path)
    legacy = False
    if not os.path.exists(p):
        p, legacy = legacy_sidecar_path(path), True
        if not os.path.exists(p):
            return None
    with open(p, encoding="utf-8") as f:
        try:
            meta = json.load(f)
        except json.JSONDecodeError as e:
            if legacy:
                return None  # some other JSON file that happens to share the name
            raise ValueError(f"sidecar {p} is not valid JSON: {e}; delete it or pass overwrite") from None
    if legacy and not (isinstance(meta, dict) and meta.get("format") == "phasepose pose table"):
        return None
    return meta


class PoseWriter:
    """Append rows to a pose CSV, flushing each one.

    Parameters
    ----------
    path : str or os.PathLike
        The CSV file.
    resume : bool
        Continue an existing file: its header must be :data:`COLUMNS` (or those of an
        earlier version, without some of :data:`ADDED_COLUMNS`); a last line cut by
        an interruption is removed (that frame is measured again). Without ``resume`` the
        file is created (``overwrite`` replaces an existing one, else FileExistsError).
    overwrite : bool
        Replace an existing file.
    targets : sequence of str, optional
        The target names of a multi-target run: the table has a ``target`` column, and a
        frame is done when every target has its row.

    Attributes
    ----------
    done : set of int
        Frame indices already in the file (with targets: whose every target has a row).
    done_rows : set
        Rows already in the file: frame indices, or ``(frame, target)`` pairs with targets.
        A row written again (a frame cut between two targets by an interruption) is skipped.
    columns : tuple of str
        The columns rows are written in (the file's own when resuming).
    """

    def __init__(self, path, *, resume: bool = False, overwrite: bool = False, targets=None):
        self.path = os.fspath(path)
        sidecar_path(self.path)  # refuses a .json name early
        self.targets = None if targets is None else tuple(targets)
        self.done: set[int] = set()
        self.done_rows: set = set()
        exists = os.path.exists(self.path)
        if exists and not (resume or overwrite):
            raise FileExistsError(
                f"output {self.path} already exists; pass resume=True (--resume) to measure only the "
                "frames not yet in it, or overwrite=True (--overwrite) to replace it"
            )
        if resume and overwrite:
            raise ValueError("resume and overwrite exclude each other; choose one")
        d = os.path.dirname(os.path.abspath(self.path))
        if not os.path.isdir(d):
            raise FileNotFoundError(f"the output folder {d} does not exist; create it first")
        self.columns = table_columns(self.targets is not None)
        if resume and exists:
            # Rows go on in the file's own columns (a table of an earlier version may lack
            # some); the table is rewritten with all of them when the run ends.
            self.done_rows, self.columns = _scan_done(self.path, self.columns)
            if self.targets is None:
                self.done = set(self.done_rows)
            else:
                per_frame: dict[int, set] = {}
                for frame, name in self.done_rows:
                    per_frame.setdefault(frame, set()).add(name)
                self.done = {f for f, names in per_frame.items() if names >= set(self.targets)}
            self._f = open(self.path, "a", encoding="utf-8", newline="")
        else:
            self._f = open(self.path, "w", encoding="utf-8", newline="")
            self._f.write(",".join(self.columns) + "\n")
            self._f.flush()
        self._w = csv.writer(self._f, lineterminator="\n")

    def write(self, row: dict) -> None:
        """Append one row (missing columns are left empty) and flush it to the OS.

        Parameters
        ----------
        row : dict
            Column name -> value; must hold ``"frame"`` (and ``"target"`` with targets).
        """
        if self.targets is None:
            key = int(row["frame"])
        else:
            key = (int(row["frame"]), str(row["target"]))
            if key in self.done_rows:
                return
        self._w.writerow([_format(c, row.get(c)) for c in self.columns])
        self._f.flush()
        self.done_rows.add(key)
        if self.targets is None:
            self.done.add(key)
        elif all((key[0], t) in self.done_rows for t in self.targets):
            self.done.add(key[0])

    def close(self) -> None:
        """Flush the file to disk and close it."""
        if not self._f.closed:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def _check_header(path: str, header: list[str]) -> tuple[str, ...]:
    """The columns of a table's header: :func:`table_columns`, or those of an earlier version."""
    header = tuple(header)
    # the columns in order, some of the added ones possibly left out
    def earlier_of(cols):
        return header == tuple(c for c in cols if c in header) and set(cols) - set(header) <= set(ADDED_COLUMNS)

    if not any(earlier_of(cols) for cols in (table_columns(False), table_columns(True))):
        raise ValueError(
            f"{path} is not a phasepose pose table of this version (its columns differ); "
            "measure into a new file, or pass overwrite to replace it"
        )
    return header


def _scan_done(path: str, new_columns: tuple = COLUMNS) -> tuple[set, tuple[str, ...]]:
    """Rows (frame indices, or (frame, target) pairs) and columns of an existing table.

    Cuts a last line left incomplete by a crash; an empty file gets the header of
    ``new_columns``. ValueError when the table has (or lacks) the target column that the
    run expects.
    """
    with open(path, "rb+") as f:
        data = f.read()
        if not data:
            f.write((",".join(new_columns) + "\n").encode())
            return set(), new_columns
        if not data.endswith(b"\n"):
            cut = data.rfind(b"\n") + 1
            logger.warning("%s: removing an incomplete last row left by an interruption", path)
            f.truncate(cut)
            data = data[:cut]
            if cut == 0:
                f.seek(0)
                f.write((",".join(new_columns) + "\n").encode())
                return set(), new_columns
    lines = data.decode("utf-8").splitlines()
    reader = csv.reader(lines)
    columns = _check_header(path, next(reader))
    with_targets = TARGET_COLUMN in columns
    if with_targets != (TARGET_COLUMN in new_columns):
        have = "has" if with_targets else "has no"
        raise ValueError(f"cannot resume {path}: it {have} a target column, so it was measured "
                         f"{'with' if with_targets else 'without'} targets; resume with the same targets, "
                         "or write to a new output")
    done = set()
    for k, rec in enumerate(reader, start=2):
        if len(rec) != len(columns):
            raise ValueError(f"{path} line {k} has {len(rec)} fields, expected {len(columns)}; the file is damaged")
        key = (int(rec[0]), rec[1]) if with_targets else int(rec[0])
        if key in done:
            what = f"frame {key[0]} of target {key[1]}" if with_targets else f"frame {key}"
            raise ValueError(f"{path} holds {what} twice (line {k}); the file is damaged")
        done.add(key)
    return done, columns


def table_from_rows(rows, *, targets=None) -> dict:
    """A pose table from rows.

    Parameters
    ----------
    rows : iterable of dict
        Column name -> value; columns not given are missing.
    targets : bool, optional
        Whether the table has a ``target`` column; default: when a row has a ``target``.

    Returns
    -------
    dict of numpy arrays
        One per column of :func:`table_columns`; missing values are NaN (floats), -1
        (integers), False (booleans) and '' (text).
    """
    rows = list(rows)
    if targets is None:
        targets = any(TARGET_COLUMN in r for r in rows)
    out = {}
    for c in table_columns(bool(targets)):
        vals = [r.get(c) for r in rows]
        if c in _STR:
            out[c] = np.array(["" if v is None else " ".join(str(v).split()) for v in vals], dtype=object)
        elif c in _BOOL:
            out[c] = np.array([bool(v) if v is not None else False for v in vals], dtype=bool)
        elif c in _INT:
            out[c] = np.array([-1 if v is None or (isinstance(v, float) and not math.isfinite(v)) else int(v)
                               for v in vals], dtype=np.int64)
        else:
            out[c] = np.array([math.nan if v is None else float(v) for v in vals], dtype=np.float64)
    return out


def _parse(name: str, text: str):
    if name in _STR:
        return text
    if text == "":
        return None
    if name in _BOOL:
        if text not in ("true", "false"):
            raise ValueError(f"column {name}: expected true or false (got {text!r})")
        return text == "true"
    if name in _INT:
        return int(text)
    return float(text)


def read_poses(path) -> dict:
    """Read a pose table written by :func:`phasepose.measure_stack`.

    Parameters
    ----------
    path : str or os.PathLike
        The CSV. A table of an earlier version, without some of :data:`ADDED_COLUMNS`, is
        read too (``tracked`` is then false): its centre point is computed from the pose (:func:`phasepose.Measurement.center_um`'s
        formula, so the numbers are the same).

    Returns
    -------
    dict of numpy arrays, one per column of :data:`COLUMNS` (and ``target`` when the table
    has that column: a multi-target run), in file order. Missing floats are NaN, missing
    integers -1.

    Raises
    ------
    FileNotFoundError, ValueError
        The file does not exist, or is not a pose table (its columns are named).
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"pose table not found: {path}")
    with open(path, encoding="utf-8", newline="") as f:
        reader = csv.reader(f)
        try:
            header = next(reader)
        except StopIteration:
            raise ValueError(f"{path} is empty; it is not a pose table") from None
        columns = _check_header(path, header)
        rows = []
        bad = None
        for k, rec in enumerate(reader, start=2):
            if bad is not None:
                raise ValueError(f"{path} line {bad[0]} has {bad[1]} fields, expected {len(columns)}")
            if len(rec) != len(columns):
                bad = (k, len(rec))
                continue
            row = {c: _parse(c, t) for c, t in zip(columns, rec)}
            if "center_u_um" not in row and row["x_um"] is not None:
                row["center_u_um"], row["center_v_um"] = center_point(row["x_um"], row["y_um"], row["theta_rad"])
            rows.append(row)
        if bad is not None:
            # Only the last line is cut: a run interrupted while writing it (resume removes it).
            logger.warning("%s: ignoring the incomplete last line %d (an interrupted run)", path, bad[0])
    return table_from_rows(rows, targets=TARGET_COLUMN in columns)


def write_poses(path, table) -> None:
    """Write a whole pose table, atomically (through a temporary file), replacing ``path``.

    Parameters
    ----------
    path : str or os.PathLike
        The CSV; it gets the mode the umask gives a new file.
    table : dict of numpy arrays
        One array per column of :data:`COLUMNS` (and ``target`` for a multi-target table).
    """
    n = len(table["frame"])
    columns = table_columns(TARGET_COLUMN in table)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for k in range(n):
        row = {}
        for c in columns:
            v = table[c][k]
            if c in _INT and int(v) == -1 and c != "frame":
                v = None
            row[c] = v
        w.writerow([_format(c, row[c]) for c in columns])
    _atomic_write_text(os.fspath(path), buf.getvalue())


def to_pandas(table):
    """The table as a ``pandas.DataFrame``.

    Parameters
    ----------
    table : dict of numpy arrays
        A pose table, columns :data:`COLUMNS`.

    Returns
    -------
    pandas.DataFrame

    Raises
    ------
    ImportError
        pandas is not installed.
    """
    try:
        import pandas as pd
    except ImportError:
        raise ImportError("to_pandas needs pandas; install it with `pip install pandas`") from None
    return pd.DataFrame({c: np.asarray(table[c]) for c in table_columns(TARGET_COLUMN in table)})


def require_parquet() -> None:
    """Check that Parquet output can be written (pandas and pyarrow importable).

    Raises
    ------
    ImportError
        pandas or pyarrow is missing; the message names it and how to install it.
    """
    for name in ("pandas", "pyarrow"):
        try:
            __import__(name)
        except ImportError:
            raise ImportError(f"Parquet output needs pandas and pyarrow, and {name} is not installed; "
                              f"install it with `pip install {name}`") from None


def write_parquet(path, table) -> None:
    """Write a pose table as a Parquet file.

    Parameters
    ----------
    path : str or os.PathLike
        The Parquet file (replaced if it exists).
    table : dict of numpy arrays
        The table, columns :data:`COLUMNS`.

    Raises
    ------
    ImportError
        pandas or pyarrow is missing (see :func:`require_parquet`).
    """
    require_parquet()
    to_pandas(table).to_parquet(os.fspath(path), index=False)
