"""The ``phasepose`` command: measure recorded stacks, then read their noise figures.

``phasepose demo`` runs the whole job on simulated frames (the only place where the
instrument calls the simulator ``synth``, imported lazily inside that command).

Subcommands are registered in ``COMMANDS`` (one ``Command`` each: its arguments and the
function that runs it), so a new one is one more ``register(Command(...))``.

Exit status: 0 success; 1 some frames could not be measured (the table says why);
2 bad input or usage (the message says what to change); 130 interrupted (Ctrl-C; the rows
measured so far are kept, ``--resume`` continues).

Every error goes to stderr as ``phasepose: error: <message>``, the form argparse uses for
its own usage errors. The library's messages name Python parameters (``resume=True``);
:func:`cli_wording` rewrites them with this command's flags (``--resume``).
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import os
import re
import sys
import textwrap
import warnings
from collections.abc import Callable
from dataclasses import dataclass

from ._version import __version__

__all__ = ["main", "Command", "COMMANDS", "register", "build_parser", "cli_wording"]

PROG = "phasepose"
EXIT_OK, EXIT_FAILED_FRAMES, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130

# Library parameter -> the flag that sets it here. Boolean parameters map to the flag that
# turns them on (``resume=True`` is ``--resume``).
_FLAGS = {
    "resume": "--resume", "overwrite": "--overwrite", "parquet": "--parquet", "workers": "--workers",
    "scheduler": "--scheduler", "chunk_size": "--chunk-size", "roi": "--roi", "mask": "--mask",
    "period_range_px": "--period-range", "average": "--average", "frame_interval_s": "--frame-interval",
    "target": "--target",
}
_NAMES = "|".join(sorted(_FLAGS, key=len, reverse=True))
_WORDING = (
    # "resume=True (--resume)": a message that already gives both; keep the flag.
    (re.compile(r"\b(?:" + _NAMES + r")=\w+ \((--[a-z-]+)\)"), lambda m: m.group(1)),
    # "resume=True" -> "--resume"
    (re.compile(r"\b(" + _NAMES + r")=True\b"), lambda m: _FLAGS[m.group(1)]),
    # "period_range_px=(8.0, 20.0)" -> "--period-range (8.0, 20.0)"
    (re.compile(r"\b(" + _NAMES + r")=(?=\S)"), lambda m: _FLAGS[m.group(1)] + " "),
    # "option roi was ..." (a recorded option of a run)
    (re.compile(r"\boption (" + _NAMES + r")\b"), lambda m: f"option {_FLAGS[m.group(1)]}"),
    # "pass overwrite", "either workers ... or scheduler"; not for names that are also
    # ordinary words ("or average them")
    (re.compile(r"\b(pass|either|or) (resume|overwrite|parquet|workers|scheduler|chunk_size|period_range_px)\b"),
     lambda m: f"{m.group(1)} {_FLAGS[m.group(2)]}"),
)


def cli_wording(message: str) -> str:
    """Reword a library message for the command line: Python parameters become flags.

    The library's messages tell a Python user which parameter to change (``resume=True``,
    ``period_range_px=(8, 20)``); at the command line the same advice names the flag
    (``--resume``, ``--period-range``). Only parameters that ``phasepose measure`` or
    ``phasepose noise`` exposes are rewritten; other text is left as it is.

    Parameters
    ----------
    message : str
        A message written for Python users.

    Returns
    -------
    str
        The message with every exposed parameter spelled as its flag.

    Examples
    --------
    >>> cli_wording("output poses.csv already exists; pass resume=True to measure the rest")
    'output poses.csv already exists; pass --resume to measure the rest'
    >>> cli_wording("lattice period 52.6 px is outside period_range_px=(8.0, 20.0)")
    'lattice period 52.6 px is outside --period-range (8.0, 20.0)'
    """
    for pattern, repl in _WORDING:
        message = pattern.sub(repl, message)
    return message


def _error(message: str) -> None:
    """Print ``message`` as a command-line error (stderr, the one prefix of this command)."""
    print(f"{PROG}: error: {cli_wording(message)}", file=sys.stderr)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Show a library warning as one plain line, in the command-line wording."""
    print(f"{PROG}: warning: {cli_wording(str(message))}", file=sys.stderr)


class _Formatter(argparse.HelpFormatter):
    """Help layout: long description lines are wrapped, indented lines (examples) kept as written."""

    def _fill_text(self, text, width, indent):
        return "\n".join(line if line.startswith(" ") or len(indent + line) <= width
                         else textwrap.fill(line, width, initial_indent=indent, subsequent_indent=indent)
                         for line in text.splitlines())


class _Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors (in every subcommand) carry the one error prefix."""

    def error(self, message):
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{PROG}: error: {message}\n")


@dataclass(frozen=True)
class Command:
    """One subcommand of ``phasepose``.

    Parameters
    ----------
    name : str
        The subcommand's name on the command line (``phasepose NAME``).
    help : str
        One line for the list of commands in ``phasepose --help``.
    description : str
        The paragraph at the top of ``phasepose NAME --help`` (plain text).
    add_arguments : callable
        ``add_arguments(parser)`` declares the options on an ``argparse.ArgumentParser``.
    run : callable
        ``run(args)`` does the work with the parsed ``argparse.Namespace`` and returns the
        exit status (0, 1 or 2, see the module's documentation).
    epilog : str, optional
        Text after the options, e.g. examples (indented lines are kept as written).
    """

    name: str
    help: str
    description: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]
    epilog: str = ""


COMMANDS: dict[str, Command] = {}


def register(cmd: Command) -> Command:
    """Add a subcommand to ``phasepose``.

    Parameters
    ----------
    cmd : Command
        The subcommand; its name must be new.

    Returns
    -------
    Command
        ``cmd`` itself.

    Raises
    ------
    ValueError
        A subcommand of that name is already registered.
    """
    if cmd.name in COMMANDS:
        raise ValueError(f"subcommand {cmd.name!r} is already registered")
    COMMANDS[cmd.name] = cmd
    return cmd


def _ints(text: str, n: int, what: str) -> tuple[int, ...]:
    """``n`` comma-separated integers of an option's value (``what`` names it in the error)."""
    parts = [p for p in text.replace(" ", "").split(",") if p]
    try:
        vals = tuple(int(p) for p in parts)
    except ValueError:
        vals = ()
    if len(vals) != n:
        raise argparse.ArgumentTypeError(f"{what}: expected {n} comma-separated integers (got {text!r})")
    return vals


def _roi_arg(text):
    return _ints(text, 4, "--roi ROW0,ROW1,COL0,COL1")


def _range_arg(text):
    """--period-range MIN,MAX: two pixel periods with 0 < MIN < MAX."""
    parts = text.replace(" ", "").split(",")
    try:
        lo, hi = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--period-range MIN,MAX: expected two numbers of pixels (got {text!r})") from None
    if not (0 < lo < hi and math.isfinite(hi)):
        raise argparse.ArgumentTypeError(f"--period-range MIN,MAX: need 0 < MIN < MAX (got {text!r})")
    return (lo, hi)


def _positive_int(text):
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1 (got {text!r})")
    return v


def _positive_float(text):
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number (got {text!r})")
    return v


def _read_mask(path):
    """The --mask file (an image, non-zero = ignored, or a .npy) as a boolean array."""
    import numpy as np

    if not os.path.isfile(path):
        raise FileNotFoundError(f"mask file not found: {path}")
    if path.lower().endswith(".npy"):
        m = np.load(path, allow_pickle=False)
    else:
        import cv2

        m = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise ValueError(f"mask {path} is not a readable image; give a PNG/TIFF (non-zero = ignored) or a .npy")
    return np.asarray(m) != 0


# --------------------------------------------------------------------------- measure


def _region_args(p: argparse.ArgumentParser, verb: str) -> None:
    """--roi, --mask and --period-range (``verb`` starts the help of --roi)."""
    p.add_argument("--roi", type=_roi_arg, metavar="ROW0,ROW1,COL0,COL1",
                   help=f"{verb} only rows ROW0:ROW1 and columns COL0:COL1 of every frame (pixels)")
    p.add_argument("--mask", metavar="MASK",
                   help="image or .npy of the frame size, non-zero where pixels must be ignored (dust, defects)")
    p.add_argument("--period-range", type=_range_arg, metavar="MIN,MAX",
                   help="search the lattice period only in MIN..MAX pixels")


def _measure_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="image stacks: multi-page TIFF files, NumPy stacks (.npy/.npz), image files "
                        "(PNG/TIFF/JPEG), folders of them, glob patterns in quotes ('frames/*.png') or video "
                        "files; several are concatenated")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--pattern", "-p", metavar="PATTERN.json",
                      help="the pattern file (phasepose or Vernier-style JSON, described in docs/megarena.md), "
                           'e.g. {"PeriodicPattern": {"unit": "micrometer", "period": 9.0}}')
    what.add_argument("--target", "-t", action="append", metavar="NAME=PATTERN.json@ROW0,ROW1,COL0,COL1",
                      help="one of several targets in view (repeat the option for each): its name, its pattern "
                           "file and the rows ROW0:ROW1 and columns COL0:COL1 (pixels) where it is seen "
                           "(without @...: the whole frame). One row per frame and target, with a target column")
    what.add_argument("--targets", metavar="TARGETS.json",
                      help='the targets in a JSON file: {"targets": [{"name": "ref", "pattern": "ref.json", '
                           '"roi": [0, 256, 0, 256]}, ...]}; "pattern" is a pattern file (relative to TARGETS.json) '
                           "or a pattern object (docs/targets.md)")
    p.add_argument("--output", "-o", required=True, metavar="POSES.csv",
                   help="the pose table to write, one row per frame, streamed as frames are measured; "
                        "its provenance goes to POSES.csv.json beside it (no output may be an input)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true",
                   help="continue an interrupted run: measure only the frames not yet in POSES.csv")
    g.add_argument("--overwrite", action="store_true", help="replace an existing POSES.csv")
    p.add_argument("--workers", "-j", type=_positive_int, default=1, metavar="N",
                   help="worker processes on this machine (default 1: in this process)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on a Dask cluster instead, e.g. tcp://10.0.0.5:8786 (needs dask.distributed: "
                        "pip install 'dask[distributed]', or the project's [dask] extra)")
    p.add_argument("--chunk-size", type=_positive_int, default=1, metavar="N",
                   help="frames per task with --workers/--scheduler (default 1)")
    _region_args(p, "measure")
    p.add_argument("--no-unwrap", action="store_true",
                   help="do not fill the *_unwrapped columns (pose followed over time)")
    p.add_argument("--parquet", action="store_true",
                   help="also write POSES.parquet (needs pandas and pyarrow, checked before the first frame: "
                        "pip install pandas pyarrow, or the project's [parquet] extra)")
    p.add_argument("--no-tracking", action="store_true",
                   help="measure every frame by the single-frame path, not from the previous frame's fit")
    p.add_argument("--calibration", metavar="CAL.json",
                   help="the camera's lens calibration ('phasepose calibrate'): every frame is undistorted through "
                        "it and measured, the pose reported at the raw image centre (frames one by one, no tracking)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _print_summary(res, out) -> None:
    """Counts of measured and failed frames, and the first failures, in command-line wording."""
    counts = res.counts
    ok = counts.get("ok", 0)
    failed = {k: v for k, v in counts.items() if k != "ok"}
    if res.targets:
        print(f"{res.n_frames} frames x {len(res.targets)} targets: {ok} measured, {sum(failed.values())} failed"
              + (f", {res.n_missing} frames not measured" if res.n_missing else ""), file=out)
    else:
        print(f"{res.n_frames} frames: {ok} measured, {sum(failed.values())} failed"
              + (f", {res.n_missing} not measured" if res.n_missing else ""), file=out)
    if failed:
        print("failures by reason: " + ", ".join(f"{k} {v}" for k, v in sorted(failed.items())), file=out)
        import numpy as np

        bad = np.flatnonzero(res.table["status"] != "ok")
        for i in bad[:5]:
            who = f" target {res.table['target'][i]}" if res.targets else ""
            print(f"  frame {res.table['frame'][i]}{who}: {res.table['status'][i]}: "
                  f"{cli_wording(str(res.table['message'][i]))}", file=out)
        if bad.size > 5:
            print(f"  ... and {bad.size - 5} more (see the status and message columns)", file=out)


def _measure_targets(args):
    """The targets of --target/--targets (None without them) and the files they were read from."""
    from ._targets import parse_target, read_targets_file, target_pattern_file

    if args.targets:
        targets, files = read_targets_file(args.targets)
        return targets, [args.targets, *files]
    if args.target:
        return [parse_target(t) for t in args.target], [target_pattern_file(t) for t in args.target]
    return None, []


def _measure_run(args) -> int:
    from ._patterns import load_pattern
    from ._stack import ClusterLostError, measure_stack

    targets, target_files = _measure_targets(args)
    pattern = load_pattern(args.pattern) if targets is None else None
    if targets is not None and args.roi is not None:
        raise ValueError("--roi is for a single --pattern; with targets, give each target its region "
                         "(NAME=PATTERN.json@ROW0,ROW1,COL0,COL1)")
    mask = _read_mask(args.mask) if args.mask else None
    try:
        res = measure_stack(
            args.inputs, pattern, targets=targets, output=args.output, workers=args.workers,
            scheduler=args.scheduler, progress=not args.no_progress, roi=args.roi, mask=mask,
            period_range_px=args.period_range, resume=args.resume, overwrite=args.overwrite,
            unwrap=not args.no_unwrap, chunk_size=args.chunk_size, parquet=args.parquet,
            input_files=[f for f in (args.pattern, args.mask) if f] + target_files,
            tracking=not args.no_tracking, calibration=args.calibration,
        )
    except ClusterLostError as e:
        print(f"phasepose: error: {e.reason}; the rows measured so far are kept in {e.output}: run the same "
              "command again with --resume to complete the run", file=sys.stderr)
        return EXIT_FAILED_FRAMES
    _print_summary(res, sys.stdout)
    patterns = [pattern] if targets is None else [t.pattern for t in targets]
    kind = ("absolute" if all(p.absolute for p in patterns)
            else "periodic: the *_unwrapped columns follow the pose over time")
    if targets is not None:
        kind += f"; one row per frame and target: {', '.join(res.targets)}"
    print(f"wrote {res.output} and {res.sidecar} ({kind})")
    return EXIT_OK if res.n_failed == 0 and res.n_missing == 0 else EXIT_FAILED_FRAMES


register(Command(
    name="measure",
    help="measure every frame of image stacks into a pose table (CSV)",
    description="Measure the pose (x_um, y_um, theta_rad) and its uncertainty in every frame of recorded "
                "image stacks. One row per frame is written to the CSV as soon as it is measured: an "
                "interrupted run loses nothing and --resume continues it. Frames that cannot be read or "
                "measured get a row with the reason; the command then exits with status 1. With several "
                "targets in view (--target, repeated, or --targets), every frame gets one row per target, each "
                "measured in its own region; all poses refer to the image centre, so 'phasepose noise "
                "--relative-to NAME' can cancel the drift of the view common to all targets.",
    add_arguments=_measure_args,
    run=_measure_run,
    epilog="examples:\n"
           "  phasepose measure stack.tif --pattern pattern.json -o poses.csv\n"
           "  phasepose measure 'frames/*.png' -p pattern.json -o poses.csv --workers 2\n"
           "  phasepose measure stack.tif -p pattern.json -o poses.csv --resume\n"
           "  phasepose measure stack.tif -t ref=ref.json@0,512,0,512 -t stage=stage.json@0,512,512,1024 "
           "-o poses.csv\n"
           "  phasepose measure stack.tif --targets targets.json -o poses.csv\n"
           "  phasepose measure stack.tif -p pattern.json -o poses.csv --calibration cal.json\n"
           "then: phasepose noise poses.csv --plot noise.png\n"
           "  (several targets: phasepose noise poses.csv --relative-to ref)",
))


# --------------------------------------------------------------------------- noise


def _noise_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("table", metavar="POSES.csv", help="a pose table written by 'phasepose measure'")
    p.add_argument("--average", "-k", type=_positive_int, default=1, metavar="K",
                   help="average K consecutive poses first (the robot paper averages 3)")
    p.add_argument("--frame-interval", type=_positive_float, metavar="SECONDS",
                   help="time between frames, for drifts per second and times in seconds")
    p.add_argument("--plot", metavar="FIGURE.png",
                   help="draw positions, distances to the mean, angle deviations and Allan deviations "
                        "(needs matplotlib: pip install matplotlib, or the project's [plot] extra)")
    p.add_argument("--allan", action="store_true", help="print the Allan deviation against averaging time")
    p.add_argument("--labels", metavar="LABELS.csv",
                   help="CSV with columns frame,label naming the commanded position of each frame: prints the "
                        "repeatability of returns to each position")
    p.add_argument("--json", action="store_true", help="print the figures as JSON instead of text")
    p.add_argument("--relative-to", metavar="NAME",
                   help="a table of several targets: the figures of the differential pose, the other target "
                        "(--target) in the frame of target NAME, per frame, which cancels the drift and vibration "
                        "common to both; they follow the other target's point seen on average at the image centre "
                        "(docs/conventions.md, 'Differential poses')")
    p.add_argument("--target", metavar="NAME",
                   help="a table of several targets: the target to report (default: each in turn, or with "
                        "--relative-to the one other target)")


_POSES_CSV = "a pose table: the CSV that 'phasepose measure -o POSES.csv' writes"
_LABELS_CSV = "a labels table: a CSV with a header frame,label and one row per frame"


def _read_text_table(read, path, expected):
    """``read(path)`` of a CSV file; a folder or a binary file is refused naming the expected format."""
    if os.path.isdir(path):
        raise ValueError(f"{path} is a folder; give {expected}")
    try:
        return read(path)
    except UnicodeDecodeError as e:
        raise ValueError(f"{path} is not a text file (byte {e.start} is not UTF-8 text); give {expected}") from None
    except csv.Error as e:
        raise ValueError(f"{path} is not a CSV file ({e}); give {expected}") from None


def _read_labels(path):
    """The --labels file: frame index -> commanded position label."""
    if not os.path.isfile(path) and not os.path.isdir(path):
        raise FileNotFoundError(f"labels file not found: {path}")
    out = {}
    with open(path, encoding="utf-8", newline="") as f:
        rd = csv.DictReader(f)
        if rd.fieldnames is None or not {"frame", "label"} <= set(rd.fieldnames):
            raise ValueError(f"{path} must have a header with columns frame,label (got {rd.fieldnames})")
        for k, rec in enumerate(rd, start=2):
            try:
                out[int(rec["frame"])] = rec["label"]
            except ValueError:
                raise ValueError(f"{path} line {k}: frame must be an integer (got {rec['frame']!r})") from None
    return out


def _noise_tables(table, args):
    """(label, table) pairs to report: the table itself, each target's rows, or the differential pose."""
    import numpy as np

    from ._output import TARGET_COLUMN
    from ._relative import relative_poses

    if TARGET_COLUMN not in table:
        if args.relative_to or args.target:
            raise ValueError(f"{args.table} has no target column (it was measured with one --pattern); "
                             "--relative-to and --target are for tables measured with several targets")
        return [(None, table)]
    if args.relative_to:
        rel = relative_poses(table, args.relative_to, args.target)
        return [(f"{rel['target'][0]} relative to {args.relative_to}", rel)]
    names = list(dict.fromkeys(np.asarray(table[TARGET_COLUMN]).astype(str)))
    if args.target:
        if args.target not in names:
            raise ValueError(f"no target named {args.target!r} in {args.table} (its targets: {', '.join(names)})")
        names = [args.target]
    return [(n, {c: v[np.asarray(table[TARGET_COLUMN]).astype(str) == n] for c, v in table.items()}) for n in names]


def _noise_run(args) -> int:
    from ._output import read_poses
    from ._precision import plot_noise

    table = _read_text_table(read_poses, args.table, _POSES_CSV)
    parts = [(label, tab, *_noise_figures(tab, args, label)) for label, tab in _noise_tables(table, args)]
    # The figures first: a plot that cannot be drawn (no matplotlib) must not cost the numbers.
    if args.json:
        doc = parts[0][2] if len(parts) == 1 else {"table": args.table,
                                                   "targets": {label: res for label, _, res, _, _ in parts}}
        print(json.dumps(doc, indent=2, default=lambda o: None if isinstance(o, float) and math.isnan(o) else o))
    else:
        for _, _, result, rep, groups in parts:
            _print_noise(rep, args, result, groups)
    if args.plot:
        for label, tab, *_ in parts:
            path = args.plot if len(parts) == 1 else _plot_name(args.plot, label)
            sys.stdout.flush()
            title = os.path.basename(args.table) + ("" if label is None else f", {label}")
            plot_noise(tab, path, average=args.average, frame_interval_s=args.frame_interval, title=title)
            print(f"figure written to {path}")
    return EXIT_OK


def _plot_name(path, label):
    """``noise.png`` -> ``noise_LABEL.png``: one figure per target."""
    root, ext = os.path.splitext(path)
    return f"{root}_{label}{ext}"


def _noise_figures(table, args, label):
    """The figures of one pose table: (result dict, NoiseReport, repeatability groups or None)."""
    from ._precision import allan_deviation, average_frames, noise_report, poses_from_table, repeatability

    rep = noise_report(table, average=args.average, frame_interval_s=args.frame_interval)
    frame, x, y, t, *_ = poses_from_table(table)
    result = {"table": args.table, **rep.to_dict()}
    if label is not None:
        result["target"] = label
    if "point_u_um" in table:  # a differential pose: say which point it follows
        result["relative_to"] = args.relative_to
        result["point_um"] = [float(table["point_u_um"][0]), float(table["point_v_um"][0])]
    if args.allan:
        k = rep.average
        step = (args.frame_interval or 1.0) * k
        al = {}
        for name, vals, scale in (("x_nm", x, 1e3), ("y_nm", y, 1e3), ("theta_urad", t, 1e6)):
            ad = allan_deviation(average_frames(vals, k) * scale, dt=step)
            al[name] = ad.adev.tolist()
        al["tau"] = ad.tau.tolist()
        result["allan"] = al
    groups = None
    if args.labels:
        lab = _read_text_table(_read_labels, args.labels, _LABELS_CSV)
        missing = [int(f) for f in frame if int(f) not in lab]
        if missing:
            raise ValueError(f"{args.labels} has no label for frame(s) {missing[:5]}; label every measured frame")
        groups = repeatability(x, y, t, [lab[int(f)] for f in frame])
        result["repeatability"] = [
            {"label": g.label, "n_visits": g.n_visits, "std_l_nm": g.std_l * 1e3, "std_a_urad": g.std_a * 1e6,
             "std_x_nm": g.std_x * 1e3, "std_y_nm": g.std_y * 1e3, "max_l_nm": g.max_l * 1e3} for g in groups]
    return result, rep, groups


def _print_noise(rep, args, result, groups) -> None:
    """The noise figures as text (the figures of ``result`` and ``groups`` as computed)."""
    tunit = "s" if args.frame_interval else "frame"
    avg = f"averages of {rep.average} consecutive frames" if rep.average > 1 else "single frames"
    who = ""
    if "point_um" in result:
        u, v = result["point_um"]
        who = (f" [{result['target']}: differential pose, the point ({u:.4f}, {v:.4f}) um of "
               f"{result['target'].split(' relative to ')[0]} in {args.relative_to}'s frame]")
    elif "target" in result:
        who = f" [target {result['target']}]"
    print(f"{args.table}{who}: {rep.n_poses} poses used ({rep.n_excluded} rows without a pose excluded), {avg}")
    print(f"  position precision    std_l = {rep.std_l_nm:.3f} nm    (eq. 7: std of distances to the mean)")
    print(f"  orientation precision std_a = {rep.std_a_urad:.3f} urad  (eq. 8)")
    print(f"  per axis              std_x = {rep.std_x_nm:.3f} nm, std_y = {rep.std_y_nm:.3f} nm")
    print(f"  largest deviations    l = {rep.max_l_nm:.3f} nm, |theta - mean| = {rep.max_abs_dtheta_urad:.3f} urad")
    print(f"  stated uncertainty    sigma_x = {rep.mean_sigma_x_nm:.3f} nm, sigma_y = {rep.mean_sigma_y_nm:.3f} nm, "
          f"sigma_theta = {rep.mean_sigma_theta_urad:.3f} urad (mean over frames, single frame)")
    if args.frame_interval:
        dr = (f"x {rep.drift_x_nm_per_s:+.4g} nm/s, y {rep.drift_y_nm_per_s:+.4g} nm/s, "
              f"theta {rep.drift_theta_urad_per_s:+.4g} urad/s")
    else:
        dr = (f"x {rep.drift_x_nm_per_frame:+.4g} +- {rep.drift_x_sigma_nm_per_frame:.2g} nm/frame, "
              f"y {rep.drift_y_nm_per_frame:+.4g} +- {rep.drift_y_sigma_nm_per_frame:.2g} nm/frame, "
              f"theta {rep.drift_theta_urad_per_frame:+.4g} +- {rep.drift_theta_sigma_urad_per_frame:.2g} urad/frame")
    print(f"  drift (linear fit)    {dr}")
    print(f"  without the drift     std_l = {rep.std_l_detrended_nm:.3f} nm, std_a = {rep.std_a_detrended_urad:.3f} urad")
    print(f"  mean pose             x = {rep.mean_x_um:.6f} um, y = {rep.mean_y_um:.6f} um, "
          f"theta = {rep.mean_theta_rad:.9f} rad")
    if "allan" in result:
        al = result["allan"]
        print(f"  Allan deviation    tau ({tunit})       x (nm)     y (nm)  theta (urad)")
        for k in range(len(al["tau"])):
            print(f"                  {al['tau'][k]:10.4g} {al['x_nm'][k]:10.4f} {al['y_nm'][k]:10.4f} "
                  f"{al['theta_urad'][k]:12.4f}")
    if groups is not None:
        print("  repeatability by commanded position (visit = run of consecutive frames, poses averaged):")
        for g in groups:
            print(f"    {g.label}: {g.n_visits} visits, std_l = {g.std_l * 1e3:.3f} nm, "
                  f"std_a = {g.std_a * 1e6:.3f} urad, max l = {g.max_l * 1e3:.3f} nm")


register(Command(
    name="noise",
    help="precision and noise figures of a pose table (std_l, std_a, drift, plot)",
    description="Compute precision figures from a pose table: the position precision std_l (nm) and the "
                "orientation precision std_a (urad) as defined by eq. 7 and 8 of the robot paper "
                "(docs/conventions.md), per-axis standard deviations and drift, optionally over averages "
                "of K consecutive frames, and draw a figure like the paper's Fig. 8/9. A table of several "
                "targets gives the figures of each, or with --relative-to those of the differential pose "
                "(docs/targets.md).",
    add_arguments=_noise_args,
    run=_noise_run,
    epilog="examples:\n"
           "  phasepose noise poses.csv\n"
           "  phasepose noise poses.csv --average 3 --plot noise.png --frame-interval 0.154\n"
           "  phasepose noise poses.csv --relative-to ref    (a table of several targets)",
))


# --------------------------------------------------------------------------- demo


def _demo_seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = -1
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer seed (got {text!r})")
    return v


def _demo_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", "-o", default="phasepose-demo", metavar="FOLDER",
                   help="folder for the plots and the pose table (default ./phasepose-demo; created)")
    p.add_argument("--seed", type=_demo_seed, default=0, metavar="SEED",
                   help="seed of the simulated scenario (default 0)")
    p.add_argument("--visits", type=_positive_int, default=4, metavar="N",
                   help="returns to P1 (actuator 1 at +100 um) (default 4)")
    p.add_argument("--frames-per-visit", type=_positive_int, default=2, metavar="K",
                   help="frames taken and averaged at each visit (default 2)")


def _demo_run(args) -> int:
    # The one place where the instrument calls the simulator: imported here, inside this
    # command only, so that importing phasepose never imports synth.
    import time

    from synth.chain import demo

    t0 = time.perf_counter()
    res = demo(args.out, seed=args.seed, n_visits=args.visits, frames_per_visit=args.frames_per_visit, echo=print)
    if not res.result.ok.any():
        print("no frame could be measured: " + ", ".join(sorted(set(res.result.status))), file=sys.stderr)
        return EXIT_FAILED_FRAMES
    print(f"\nwrote {', '.join(res.written)} in {args.out} ({time.perf_counter() - t0:.0f} s)")
    return EXIT_OK if res.all_measured else EXIT_FAILED_FRAMES


register(Command(
    name="demo",
    help="simulate the robot, render its camera frames, measure them and compare with the truth",
    description="Run the main job end to end on built-in defaults, without a camera: the robot of the "
                "paper is commanded to P1 a few times (actuator noise), the camera frames of the coded "
                "target glued on its platform are rendered, measured by phasepose, and the measured poses "
                "and precision are printed beside the truth and the prediction, each table with a legend of "
                "its columns. The pose table (demo_poses.csv), the first frame and a figure go to --out.",
    add_arguments=_demo_args,
    run=_demo_run,
    epilog="examples:\n"
           "  phasepose demo\n"
           "  phasepose demo --out /some/folder --visits 6 --frames-per-visit 3",
))


# --------------------------------------------------------------------------- calibrate


def _calibrate_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="images of a target through the camera, as for 'phasepose measure': multi-page TIFF files, "
                        "NumPy stacks, image files, folders or glob patterns; all frames of one size")
    p.add_argument("--pattern", "-p", required=True, metavar="PATTERN.json", help="the target's pattern file")
    p.add_argument("--output", "-o", required=True, metavar="CAL.json", help="the calibration file to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing CAL.json")
    _region_args(p, "use")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _calibrate_run(args) -> int:
    from ._calibrate import calibrate
    from ._patterns import load_pattern
    from ._readers import open_frames

    if os.path.exists(args.output) and not args.overwrite:
        raise ValueError(f"{args.output} exists; give --overwrite to replace it, or another --output")
    src = open_frames(args.inputs)
    inputs = {os.path.realpath(f) for f in src.files()} | {os.path.realpath(args.pattern)}
    if os.path.realpath(args.output) in inputs:
        raise ValueError(f"--output {args.output} is one of the inputs; write the calibration to a new file")
    pattern = load_pattern(args.pattern)
    options = {k: v for k, v in (("roi", args.roi), ("mask", _read_mask(args.mask) if args.mask else None),
                                 ("period_range_px", args.period_range)) if v is not None}
    cal = calibrate(src, pattern, progress=not args.no_progress, **options)
    cal.save(args.output)
    cx, cy = cal.center_px
    scx, scy = cal.sigma_center_px
    print(f"{cal.frames} of {len(src)} frames used: k1 = {cal.k1:.6g} +- {cal.sigma_k1:.2g}, "
          f"k2 = {cal.k2:.6g} +- {cal.sigma_k2:.2g}, centre = ({cx:.2f} +- {scx:.2f}, {cy:.2f} +- {scy:.2f}) px "
          f"from the image centre (radius {cal.radius_px:.1f} px)")
    print(f"wrote {args.output}")
    return EXIT_OK


register(Command(
    name="calibrate",
    help="estimate the camera's lens distortion from images of a target (JSON)",
    description="Estimate the radial lens distortion (k1, k2 and the distortion centre, with their "
                "uncertainties) from one or more images of a target, each frame with its own pose and affine "
                "part (docs/method.md, 'Lens calibration'). The calibration file is then given to "
                "'phasepose measure --calibration', which undistorts every frame before measuring it.",
    add_arguments=_calibrate_args,
    run=_calibrate_run,
    epilog="examples:\n"
           "  phasepose calibrate calib_stack.tif --pattern pattern.json -o cal.json\n"
           "  phasepose measure stack.tif -p pattern.json -o poses.csv --calibration cal.json",
))


# --------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser of ``phasepose`` with every registered subcommand.

    Returns
    -------
    argparse.ArgumentParser
        The parser; ``parse_args`` gives a namespace whose ``_run`` is the chosen
        subcommand's function (absent when no subcommand was given).
    """
    parser = _Parser(
        prog=PROG,
        description="Nanometre pose measurement of dot-lattice patterns in recorded camera frames. "
                    "Typical use: 'phasepose measure' turns a stack of frames into a pose table (CSV), "
                    "then 'phasepose noise' reads its precision figures.",
        formatter_class=_Formatter,
        epilog="Units: micrometres (_um) and radians (_rad) in files; nm and urad in noise figures.\n"
               "Frames, units and the pose are defined in docs/conventions.md of the repository.\n"
               "Run 'phasepose COMMAND --help' for the options of a command.",
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    parser.add_argument("--verbose", "-v", action="count", default=0, help="more log messages (-vv: debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for cmd in COMMANDS.values():
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.description, epilog=cmd.epilog or None,
                           formatter_class=_Formatter)
        cmd.add_arguments(p)
        p.set_defaults(_run=cmd.run)
    return parser


def main(argv=None) -> int:
    """Run the ``phasepose`` command.

    Parameters
    ----------
    argv : list of str, optional
        The arguments after the program name; default ``sys.argv[1:]``.

    Returns
    -------
    int
        The exit status: 0 success, 1 some frames could not be measured, 2 bad input or
        usage, 130 interrupted. Usage errors found by argparse exit with status 2 through
        ``SystemExit``, as ``--help`` and ``--version`` exit with 0.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return EXIT_USAGE
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    with warnings.catch_warnings():
        warnings.showwarning = _show_warning
        try:
            return int(args._run(args))
        except KeyboardInterrupt:
            print(f"\n{PROG}: interrupted: the rows measured so far are kept; run again with --resume to continue",
                  file=sys.stderr)
            return EXIT_INTERRUPTED
        except (ValueError, ImportError, OSError) as e:
            # OSError: files that exist but cannot be read or written (a folder, no permission)
            _error(str(e))
            return EXIT_USAGE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
