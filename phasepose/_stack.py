"""Measure recorded image stacks: one row per frame, streamed to disk, in parallel if asked.

:func:`measure_stack` reads the frames of a stack (:func:`phasepose.open_frames`) one at a
time, measures each with :func:`phasepose.measure`, and appends one row per frame to a CSV
(:func:`phasepose.read_poses` reads it back) as soon as it is measured, so that an
interruption loses nothing already measured and ``resume=True`` continues where a run
stopped. Frames that cannot be read or measured get a row with the reason. With several
targets in view (``targets=``, :class:`phasepose.Target`) each frame gets one row per
target, each target measured in its own region of the frame. Each row
carries the pose followed over time (:class:`StreamUnwrapper`) as soon as every earlier
frame has its row; when the run ends the table is rewritten in frame order with all of
them (:func:`unwrap_poses`, the same numbers).

No output is ever one of the run's inputs (the sidecar is ``<name>.csv.json``; an output
path that names an input is refused before any work), and the sidecar records how every
run ended ("complete", "interrupted" or "failed" with the reason).

Backends: serial (``workers=1``), local worker processes (``workers=N``; each process
reopens the readers from their pickled description and reads its own frames, and ends
when the main process dies), or a Dask cluster (``scheduler="tcp://host:port"`` or a
``dask.distributed.Client``; needs ``distributed``; a lost cluster raises
:class:`ClusterLostError`). Only a bounded number of tasks is in flight at any time, so
memory does not grow with the stack length.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import math
import os
import time
import uuid
from dataclasses import dataclass, field

import numpy as np

from ._version import __version__
from ._calibration import CameraCalibration
from ._measure import measure
from ._output import (
    COLUMN_DOCS,
    STATUS_OK,
    TARGET_COLUMN,
    TARGET_COLUMN_DOC,
    UNWRAPPED_COLUMNS,
    PoseWriter,
    now_iso,
    output_paths,
    parquet_path,
    read_poses,
    read_sidecar,
    require_parquet,
    sidecar_path,
    table_from_rows,
    write_parquet,
    write_poses,
    write_sidecar,
)
from ._readers import FrameSource, open_frames
from ._targets import Target, TargetSet, as_targets
from ._backends import ClusterLostError, run_dask, run_processes, run_serial
from ._unwrap import UNWRAP_ASSUMPTION, UNWRAP_FILLED, StreamUnwrapper, fill_unwrapped, unwrap_poses

__all__ = ["measure_stack", "StackResult", "unwrap_poses", "StreamUnwrapper", "ClusterLostError"]

logger = logging.getLogger(__name__)




# --------------------------------------------------------------------------- driver


@dataclass(frozen=True)
class StackResult:
    """What :func:`measure_stack` returns.

    Attributes
    ----------
    table : dict of numpy arrays
        All rows in frame order, one array per column of the pose table.
    output, sidecar : str or None
        Paths of the CSV and its JSON sidecar (None when no output was asked).
    n_frames : int
        Frames in the input.
    counts : dict
        Rows by status (``"ok"``, ``"read_error"``, ...).
    meta : dict
        The provenance written to the sidecar.
    targets : tuple of str
        The targets' names of a multi-target run (one row per frame and target); empty for
        a single pattern.
    """

    table: dict
    output: str | None
    sidecar: str | None
    n_frames: int
    counts: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    targets: tuple = ()

    @property
    def n_ok(self) -> int:
        """Rows with a pose (one per frame, or per frame and target)."""
        return int(self.counts.get(STATUS_OK, 0))

    @property
    def n_failed(self) -> int:
        """Rows without a pose (the status says why)."""
        return int(sum(v for k, v in self.counts.items() if k != STATUS_OK))

    @property
    def n_missing(self) -> int:
        """Frames without a row (with targets: without a row for every target; none after a complete run)."""
        if not self.targets:
            return self.n_frames - len(self.table["frame"])
        frames, counts = np.unique(self.table["frame"], return_counts=True)
        return self.n_frames - int(np.count_nonzero(counts == len(self.targets)))

    def to_pandas(self):
        """The table as a ``pandas.DataFrame``.

        Returns
        -------
        pandas.DataFrame
            One column per column of the pose table.

        Raises
        ------
        ImportError
            pandas is not installed.
        """
        from ._output import to_pandas

        return to_pandas(self.table)


def _resolve_pattern(pattern):
    if isinstance(pattern, (str, os.PathLike)):
        from ._patterns import load_pattern

        return load_pattern(pattern)
    if not (hasattr(pattern, "period_um") and hasattr(pattern, "kind") and hasattr(pattern, "to_dict")):
        raise ValueError(
            f"pattern must be a PeriodicPattern, a MegarenaPattern or the path of a pattern JSON file "
            f"(got {type(pattern).__name__})"
        )
    return pattern


def _pattern_record(pattern) -> dict:
    return {"kind": type(pattern).__name__, **pattern.to_dict()}


def _resolve_targets(targets, pattern, roi):
    """The run's TargetSet (patterns read) and the pattern files it reads."""
    if pattern is not None:
        raise ValueError("give either a pattern or targets, not both (each Target has its own pattern); "
                         "pass pattern=None with targets")
    if roi is not None:
        raise ValueError("roi is for a single pattern; with targets, give each Target its own roi")
    ts = as_targets(targets)
    files = [os.fspath(t.pattern) for t in ts if isinstance(t.pattern, (str, os.PathLike))]
    return TargetSet(tuple(Target(t.name, _resolve_pattern(t.pattern), t.roi) for t in ts)), files


class _TargetUnwrappers:
    """One :class:`StreamUnwrapper` per target; each row goes to its target's."""

    def __init__(self, tset: TargetSet):
        self.by_name = {t.name: StreamUnwrapper(t.pattern) for t in tset.targets}

    def add(self, row: dict) -> None:
        self.by_name[row[TARGET_COLUMN]].add(row)


def _fill_unwrapped(table: dict, pattern, tset) -> dict:
    """The unwrapped columns of a table in frame order, each target followed on its own."""
    if tset is None:
        return fill_unwrapped(table, pattern)
    for t in tset.targets:
        sel = np.flatnonzero(table[TARGET_COLUMN] == t.name)
        part = fill_unwrapped({c: v[sel] for c, v in table.items()}, t.pattern)
        for c in UNWRAPPED_COLUMNS:
            table[c][sel] = part[c]
    return table


def _row_order(table: dict, tset) -> np.ndarray:
    """Rows by frame, then (with targets) in the targets' order."""
    if tset is None:
        return np.argsort(table["frame"], kind="stable")
    rank = {name: k for k, name in enumerate(tset.names)}
    return np.lexsort((np.array([rank.get(str(v), len(rank)) for v in table[TARGET_COLUMN]]), table["frame"]))


def _reference_shape(src: FrameSource, n: int):
    """Shape of the first readable frame (None when no frame can be read)."""
    try:
        return tuple(src.shape)
    except Exception:
        for i in range(1, n):
            try:
                return tuple(src[i].shape)
            except Exception:
                continue
    return None


def _mask_record(mask):
    if mask is None:
        return None
    m = np.ascontiguousarray(np.asarray(mask, dtype=bool))
    return {"shape": list(m.shape), "n_masked": int(m.sum()), "sha1": hashlib.sha1(m.tobytes()).hexdigest()}


def _progress_bar(progress, total, initial):
    """An object with update(n) and close(); tqdm when asked and installed."""
    if callable(progress):
        state = {"done": initial}

        class _Cb:
            def update(self, n=1):
                state["done"] += n
                progress(state["done"], total)

            def close(self):
                pass

        return _Cb()
    if progress:
        try:
            from tqdm.auto import tqdm

            return tqdm(total=total, initial=initial, unit="frame", desc="measure", dynamic_ncols=True)
        except ImportError:
            logger.info("tqdm is not installed (pip install tqdm); logging progress instead")

    class _Log:
        def __init__(self):
            self.done, self.t0, self.last = initial, time.monotonic(), time.monotonic()

        def update(self, n=1):
            self.done += n
            now = time.monotonic()
            if now - self.last >= 10.0 or self.done == total:
                rate = (self.done - initial) / max(now - self.t0, 1e-9)
                logger.info("measured %d/%d frames (%.1f frames/s)", self.done, total, rate)
                self.last = now

        def close(self):
            pass

    return _Log()


def _check_workers(workers, scheduler, chunk_size):
    """ValueError for a bad number of workers or chunk size, or workers with a scheduler."""
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1 (got {workers!r}); 1 runs in this process")
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise ValueError(f"chunk_size must be an integer >= 1 frames per task (got {chunk_size!r})")
    if scheduler is not None and workers != 1:
        raise ValueError("give either workers (local processes) or scheduler (Dask), not both; "
                         "the Dask cluster decides its own number of workers")


def _resolve_calibration(calibration, measure_fn):
    """The calibration (loaded when a path) and the files it was read from."""
    if calibration is None:
        return None, []
    if measure_fn is not None:
        raise ValueError("give calibration or a measuring function, not both")
    if isinstance(calibration, (str, os.PathLike)):
        return CameraCalibration.load(calibration), [os.fspath(calibration)]
    if not isinstance(calibration, CameraCalibration):
        raise ValueError(f"calibration must be a phasepose.CameraCalibration or the path of its JSON file (got "
                         f"{type(calibration).__name__})")
    return calibration, []


def _check_resume(meta_old, meta_new, output):
    """ValueError when a resumed run's pattern, frames or options differ from the recorded ones."""
    if meta_old is None:
        logger.warning("%s has no sidecar; resuming without checking that the inputs are the same", output)
        return
    for key, what in (("pattern", "pattern"), ("targets", "targets"), ("n_frames", "number of frames"),
                      ("frame_shape", "frame shape")):
        if meta_old.get(key) != meta_new.get(key):
            raise ValueError(
                f"cannot resume {output}: its {what} was {meta_old.get(key)!r}, now {meta_new.get(key)!r}; "
                "resume only the same inputs with the same pattern, or write to a new output"
            )
    for key in ("roi", "mask", "period_range_px", "calibration"):
        if meta_old.get("options", {}).get(key) != meta_new["options"].get(key):
            raise ValueError(
                f"cannot resume {output}: option {key} was {meta_old['options'].get(key)!r}, now "
                f"{meta_new['options'].get(key)!r}; use the same options or a new output"
            )


def _cell(table: dict, column: str, k: int):
    """One value of a table as a plain Python object (NaN floats as None)."""
    v = table[column][k]
    if isinstance(v, np.floating):
        return None if math.isnan(v) else float(v)
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    return v


def _close_run(meta: dict, run: dict, status: str, reason, n: int) -> None:
    """Record how a run ended: never left "running" (a failure gives its reason); ``n`` rows make it complete."""
    run["end"] = now_iso()
    run["status"] = status
    meta["status"] = "complete" if (status == "complete" and meta["n_rows"] == n) else status
    if reason is not None:
        run["reason"] = reason
        meta["reason"] = reason
    else:
        meta.pop("reason", None)


def _refuse_inputs_as_outputs(outputs, inputs) -> None:
    """ValueError when a file the run would write is one it reads (same device and inode)."""
    existing = {}
    for out in outputs:
        try:
            st = os.stat(out)
        except OSError:
            continue  # not there yet, so it is none of the inputs (they exist)
        existing[(st.st_dev, st.st_ino)] = out
    if not existing:
        return
    for inp in inputs:
        try:
            st = os.stat(inp)
        except OSError:
            continue
        out = existing.get((st.st_dev, st.st_ino))
        if out is not None:
            raise ValueError(
                f"output {out} is an input of this run ({inp}); writing it would destroy that input. "
                "Choose another output name"
            )


def measure_stack(frames, pattern=None, *, targets=None, output=None, workers: int = 1, scheduler=None,
                  progress=False, roi=None, mask=None, period_range_px=None, resume: bool = False,
                  overwrite: bool = False, unwrap: bool = True, chunk_size: int = 1, parquet: bool = False,
                  input_files=(), tracking: bool = True, calibration=None, _measure=None) -> StackResult:
    """Measure every frame of a stack; stream one row per frame (and target) to ``output``.

    Parameters
    ----------
    frames : FrameSource, path, glob, sequence of paths, or array (N, H, W)
        The stack (see :func:`phasepose.open_frames`).
    pattern : PeriodicPattern, MegarenaPattern, or path of a pattern JSON file
        The one pattern in view; None with ``targets``.
    targets : sequence of Target, mapping, or path, optional
        Several targets in the same view (:class:`phasepose.Target`: a name, a pattern and
        a region of the frame), or a mapping ``name -> (pattern, roi)``, or the path of a
        targets JSON file (:func:`phasepose.load_targets`). Each frame is read once and
        each target measured in its region; the table gets one row per frame and target
        with a ``target`` column, and a frame counts as done (for ``resume``) when every
        target has its row. All poses refer to the whole image's centre, so they share one
        camera frame (:func:`phasepose.relative_poses`).
    output : str or os.PathLike, optional
        CSV written row by row as frames are measured (flushed each row), with a JSON
        sidecar named after it plus ``.json`` (``poses.csv.json``). Without it the rows are
        kept in memory only.
    workers : int
        1 (default): measure in this process. N > 1: N worker processes (spawned; each
        reopens the readers and reads its own frames).
    scheduler : str or dask.distributed.Client, optional
        Run on a Dask cluster instead: its address (``"tcp://host:8786"``) or a client.
    progress : bool or callable
        True: a tqdm progress bar if tqdm is installed, else a log line every 10 s.
        A callable is called as ``progress(done, total)`` after each frame.
    roi, mask, period_range_px
        Passed to :func:`phasepose.measure` for every frame (``roi = (row0, row1, col0,
        col1)`` pixels; ``mask`` True where pixels are ignored). Checked against the first
        frame before anything is written. With ``targets`` each target's own ``roi`` is
        used (``roi`` must then be None); ``mask`` and ``period_range_px`` apply to all.
    resume : bool
        Continue an existing ``output``: frames already in it are skipped (rows may be in
        any order); the inputs, pattern and options must be those recorded in the sidecar.
    overwrite : bool
        Replace an existing ``output``. Without ``resume`` or ``overwrite`` an existing
        output is an error: nothing is overwritten silently.
    unwrap : bool
        Fill the ``*_unwrapped`` columns (:func:`unwrap_poses`; the sidecar states the
        assumption): in each row as it is written when every earlier frame has its row
        (:class:`StreamUnwrapper`), and in the whole table when the run ends.
    chunk_size : int
        Frames per task for the parallel backends.
    parquet : bool
        Also write ``<name>.parquet`` when the run ends (needs pandas and pyarrow, checked
        before the first frame).
    input_files : sequence of str or os.PathLike
        Other files the run reads (the pattern file, a mask file): like the frames' files,
        none of them may be an output of the run.
    tracking : bool
        Measure each frame from the previous frame's fit (default): its carriers and
        phases, and on a coded target its decoding, which skips the carrier search (and the
        first crop fit, the reading of the cells and the decoding), with a fall back to the
        full single-frame path of :func:`phasepose.measure` on a jump, a changed code, a
        poor fit or any failed check; the poses equal that path's within a small fraction
        of their standard uncertainties, and the ``tracked`` column says which frames were
        tracked. Each task of the parallel backends (``chunk_size`` frames) starts afresh.
        False: every frame by the single-frame path.
    calibration : CameraCalibration or path, optional
        The camera's lens (:func:`phasepose.calibrate`, or a file written by
        :meth:`CameraCalibration.save`): every frame is undistorted through it and
        measured, the pose reported at the raw image centre (``docs/method.md``, "Lens
        calibration"); frames are then measured one by one (no tracking). The sidecar
        records it, and a resume must use the same.

    Returns
    -------
    StackResult
        The table in frame order, counts by status and the provenance.

    Raises
    ------
    ValueError
        Empty input, bad options (both or neither of ``pattern`` and ``targets``; a target
        region outside the frame), an output (table, sidecar, Parquet file) that is one of
        the inputs, or a resume that does not match the recorded run.
    FileNotFoundError, FileExistsError
        A missing input or pattern file; an existing output without resume/overwrite.
    ImportError
        ``parquet=True`` without pandas or pyarrow (raised before the first frame).
    ClusterLostError
        The Dask cluster went away during the run; the rows measured so far are kept and a
        call with ``resume=True`` completes the run.
    KeyboardInterrupt
        Re-raised after the rows measured so far are written and the sidecar closed.

    Notes
    -----
    A frame that cannot be read, has another size than the stack's first frame, or in
    which the pattern cannot be measured gets a row whose ``status`` says why; the run goes
    on. With parallel backends rows are appended in the order they complete, and the
    table is sorted by frame when the run ends.

    Examples
    --------
    >>> import numpy as np, phasepose
    >>> fake = lambda img, pat, **kw: (_ for _ in ()).throw(phasepose.PatternNotFoundError("flat"))
    >>> res = measure_stack(np.zeros((2, 32, 32)), phasepose.PeriodicPattern(period_um=9.0), _measure=fake)
    >>> res.counts
    {'pattern_not_found': 2}
    """
    _check_workers(workers, scheduler, chunk_size)
    if parquet and output is None:
        raise ValueError("parquet=True needs an output path (the Parquet file is written beside it)")
    if parquet:
        require_parquet()
    if targets is not None:
        tset, pattern_files = _resolve_targets(targets, pattern, roi)
    else:
        if pattern is None:
            raise ValueError("give the pattern in view, or targets=[Target(name, pattern, roi=...), ...] for "
                             "several")
        tset = None
        pattern_files = [os.fspath(pattern)] if isinstance(pattern, (str, os.PathLike)) else []
        pattern = _resolve_pattern(pattern)
    calibration, calibration_files = _resolve_calibration(calibration, _measure)
    if calibration is not None:
        _measure = functools.partial(measure, calibration=calibration)
    src = open_frames(frames)
    if output is not None:
        inputs = list(src.files()) + [os.fspath(p) for p in input_files] + pattern_files + calibration_files
        _refuse_inputs_as_outputs(output_paths(output, parquet=parquet), inputs)
    n = len(src)
    if n == 0:
        raise ValueError("the input holds no frame; give a stack with at least one frame")
    ref_shape = _reference_shape(src, n)
    if ref_shape is not None and tset is not None:
        from ._validate import region_weights

        for t in tset.targets:
            try:
                region_weights(ref_shape, t.roi, mask)
            except ValueError as e:
                raise ValueError(f"target {t.name!r}: {e}") from None
    elif ref_shape is not None and (roi is not None or mask is not None):
        from ._validate import region_weights

        region_weights(ref_shape, roi, mask)  # raises ValueError naming roi or mask
    opts = {"roi": None if roi is None else tuple(int(v) for v in roi), "mask": mask,
            "period_range_px": None if period_range_px is None else tuple(float(v) for v in period_range_px)}
    # Options left at None are not passed, so that measure()'s own defaults apply.
    opts = {k: v for k, v in opts.items() if v is not None}
    backend = "dask" if scheduler is not None else ("processes" if workers > 1 else "serial")
    patterns = {t.name: t.pattern for t in tset.targets} if tset is not None else {None: pattern}
    kinds = {name: "absolute" if p.absolute else "periodic" for name, p in patterns.items()}
    coded_text = "coded pattern: poses are absolute; only theta is unwrapped across +-pi"
    assumptions = {name: coded_text if p.absolute else UNWRAP_ASSUMPTION for name, p in patterns.items()}
    meta = {
        "format": "phasepose pose table",
        "package": "phasepose",
        "version": __version__,
        "pattern": None if tset is not None else _pattern_record(pattern),
        "inputs": src.describe(),
        "n_frames": n,
        "frame_shape": None if ref_shape is None else list(ref_shape),
        "options": {"roi": None if roi is None else list(opts["roi"]), "mask": _mask_record(mask),
                    "period_range_px": None if period_range_px is None else list(opts["period_range_px"]),
                    "unwrap": bool(unwrap), "tracking": bool(tracking) and _measure is None,
                    "calibration": None if calibration is None else calibration.to_dict()},
        "columns": COLUMN_DOCS,
        "unwrapping": {"applied": bool(unwrap), "kind": kinds.get(None, kinds),
                       "assumption": assumptions.get(None, assumptions),
                       "columns": ["x_unwrapped_um", "y_unwrapped_um", "theta_unwrapped_rad"],
                       "filled": UNWRAP_FILLED if unwrap else "never (unwrap=False)"},
        "runs": [],
    }
    if tset is not None:
        # Recorded (and checked on resume) beside the pattern, which is then None.
        meta = {**{k: meta[k] for k in ("format", "package", "version", "pattern")},
                "targets": [t.record() for t in tset.targets],
                **{k: v for k, v in meta.items() if k not in ("format", "package", "version", "pattern")}}
        meta["columns"] = {"frame": COLUMN_DOCS["frame"], TARGET_COLUMN: TARGET_COLUMN_DOC,
                           **{k: v for k, v in COLUMN_DOCS.items() if k != "frame"}}
    n_rows_expected = n if tset is None else n * len(tset.targets)
    run = {"start": now_iso(), "end": None, "status": "running", "backend": backend,
           "workers": int(workers), "chunk_size": int(chunk_size),
           "scheduler": None if scheduler is None else (scheduler if isinstance(scheduler, str) else "client"),
           "frames_measured": 0}

    writer = None
    rows_mem: list[dict] = []
    if output is not None:
        output = os.fspath(output)
        old = read_sidecar(output) if (resume and os.path.exists(output)) else None
        if resume and os.path.exists(output):
            _check_resume(old, meta, output)
        writer = PoseWriter(output, resume=resume, overwrite=overwrite,
                            targets=None if tset is None else tset.names)
        if old is not None:
            meta["runs"] = list(old.get("runs", []))
        run["resumed_with"] = len(writer.done)
        meta["runs"].append(run)
        meta["status"] = "running"
        write_sidecar(output, meta)
        done = writer.done
    else:
        done = set()
        meta["runs"].append(run)
    todo = [i for i in range(n) if i not in done]
    if done:
        logger.info("resuming: %d of %d frames already measured", len(done), n)
    ctx = {"token": uuid.uuid4().hex, "source": src, "ref_shape": ref_shape,
           "pattern": pattern if tset is None else tset,
           "opts": opts, "measure_fn": _measure, "output": output, "run": run, "tracking": bool(tracking)}
    bar = None
    status, reason = "failed", None
    # From here on the sidecar says "running": every way out records how the run ended.
    try:
        if not unwrap:
            unwrapper = None
        else:
            unwrapper = StreamUnwrapper(pattern) if tset is None else _TargetUnwrappers(tset)
        if unwrapper is not None and writer is not None and writer.done_rows:
            # The rows already in the table carry the unwrapping state up to the first missing frame.
            old_table = read_poses(output)
            state = ("frame", "status", "x_um", "y_um", "theta_rad", "absolute")
            if tset is not None:
                state += (TARGET_COLUMN,)
            for k in _row_order(old_table, tset):
                unwrapper.add({c: _cell(old_table, c, k) for c in state})
        # Progress counts rows: frames, or frames x targets.
        per_frame = 1 if tset is None else len(tset.targets)
        bar = _progress_bar(progress, n_rows_expected, (n - len(todo)) * per_frame)
        if not todo:
            rows = iter(())
        elif backend == "serial":
            rows = run_serial(ctx, todo)
        elif backend == "processes":
            rows = run_processes(ctx, todo, int(workers), int(chunk_size))
        else:
            rows = run_dask(ctx, todo, scheduler, int(chunk_size))
        for row in rows:
            if unwrapper is not None:
                unwrapper.add(row)
            if writer is not None:
                writer.write(row)
            else:
                rows_mem.append(row)
            # A frame's rows arrive together, in the targets' order: its last one completes it.
            run["frames_measured"] += 1 if tset is None else int(row[TARGET_COLUMN] == tset.names[-1])
            bar.update(1)
        status = "complete"
    except KeyboardInterrupt:
        status, reason = "interrupted", "interrupted (KeyboardInterrupt)"
        raise
    except BaseException as e:
        reason = f"{type(e).__name__}: {e}"
        raise
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
        src.close()
        try:
            table = (read_poses(output) if output is not None
                     else table_from_rows(rows_mem, targets=tset is not None))
            order = _row_order(table, tset)
            table = {c: v[order] for c, v in table.items()}
            if unwrap:
                table = _fill_unwrapped(table, pattern, tset)
            stat, cnt = np.unique(table["status"].astype(str), return_counts=True)
            counts = {str(s): int(c) for s, c in zip(stat, cnt)}
            meta["counts"] = counts
            meta["n_rows"] = int(len(table["frame"]))
            if output is not None:
                write_poses(output, table)
                if parquet and status == "complete":
                    write_parquet(parquet_path(output), table)
        except BaseException as e:
            status, reason = "failed", f"{type(e).__name__}: {e}"
            meta.setdefault("n_rows", None)
            _close_run(meta, run, status, reason, n_rows_expected)
            if output is not None:
                write_sidecar(output, meta)
            raise
        _close_run(meta, run, status, reason, n_rows_expected)
        if output is not None:
            write_sidecar(output, meta)
    return StackResult(table=table, output=output, sidecar=None if output is None else sidecar_path(output),
                       n_frames=n, counts=counts, meta=meta, targets=() if tset is None else tset.names)
