"""The ``synth`` command: simulated camera images (``synth render``) and fabrication files
(``synth layout``) of dot-lattice patterns.

Exit status: 0 success; 2 bad input or usage (``synth: error: <message>`` on stderr, the
message says which option to change).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from dataclasses import fields

import numpy as np

from phasepose import MegarenaPattern, __version__, load_pattern

__all__ = ["main", "build_parser"]

EXIT_OK, EXIT_USAGE = 0, 2

PRESETS = ("default", "paper", "scmos", "ideal")
EXTENSIONS = (".tif", ".tiff", ".png", ".npy")

RENDER_DESCRIPTION = """\
Render one camera frame, or a stack of frames, of a dot pattern at a pose.

The pose X_UM,Y_UM,THETA_RAD places pattern point p at camera point R(theta) p + (x, y),
in um and rad, with the camera origin at the image centre (docs/conventions.md). To look
at target point (u, v) with theta = 0, pass --pose=-u,-v,0. Default pose: a Megarena
target's centre, or a periodic lattice's origin, at the image centre.

Real optics (docs/conventions.md, "The field model"): --distortion-k1/-k2 with
--distortion-center and --distortion-radius give the camera a radial lens distortion,
--tilt TX,TY tilts the target plane (rad, about the camera's x and y axes), and
--set pixel_aspect=A makes the pixels non-square.

Outputs: .tif/.tiff (needs the optional tifffile; the image description holds the
provenance as JSON: version, pattern, pose, camera, seed), .png (OpenCV, 8 or 16 bits;
one frame) or .npy."""

RENDER_EPILOG = """\
examples:
  synth render -o demo.tif
      the default pattern (9 um, 12-bit Megarena target) seen at its centre
  synth render --pattern P.json --pose=-120.5,33.0,0.01 --camera paper --rng 3 -o image.png
      a pattern file at a pose (write --pose=... when the value starts with a minus sign)
  synth render --pattern P.json --frames 100 --shape 512,512 -o stack.tif
  synth render --distortion-k1 0.003 --distortion-center=-60,-65 --tilt 0.02,0 -o lens.tif
      barrel distortion about an off-centre point, and a target tilted by 20 mrad"""

LAYOUT_DESCRIPTION = """\
Write a region of a dot pattern as GDSII (one rectangle per dot, um, 1 nm grid), SVG
(um viewBox, y down) or PNG (exact area coverage), in the layout coordinates of the
Megarena format: pattern coordinates + P/4 on both axes (docs/megarena.md)."""

LAYOUT_EPILOG = """\
examples:
  synth layout --pattern target.json --region 0,0,3000,2000 -o target.gds
  synth layout --pattern target.json --region=-100,0,300,200 -o part.svg
  synth layout --pattern target.json --pixel-um 0.9 --png-mode binary -o target.png"""


class _Parser(argparse.ArgumentParser):
    """argparse with one error style for the command and its subcommands: ``synth: error: ...``."""

    def error(self, message):
        # "argument --rng: --rng must be ..." -> "--rng must be ...": the message names its option.
        message = re.sub(r"^argument ([^:]+): (?=\1 )", "", message)
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"synth: error: {message}\n")


# --------------------------------------------------------------------------- argument types
def _pose(text: str):
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--pose must be X_UM,Y_UM,THETA_RAD (got {text!r})") from None
    if len(vals) != 3:
        raise argparse.ArgumentTypeError(f"--pose needs 3 comma-separated numbers X_UM,Y_UM,THETA_RAD (got {text!r})")
    return tuple(vals)


def _shape(text: str):
    try:
        h, w = (int(v) for v in text.lower().replace("x", ",").split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shape must be H,W in pixels, e.g. --shape 512,512 (got {text!r})") from None
    return (h, w)


def _setting(text: str):
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--set must be NAME=VALUE, e.g. --set psf=airy (got {text!r})")
    name, value = text.split("=", 1)
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value
    return name.strip(), parsed


def _pair_option(flag: str, names: str):
    def parse(text: str):
        try:
            a, b = (float(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} must be {names}, two comma-separated numbers "
                                             f"(got {text!r}); for a negative first value write {flag}=-1,0") from None
        return (a, b)

    return parse


def _seed(text: str):
    try:
        v = int(text)
    except ValueError:
        v = -1
    if v < 0:
        raise argparse.ArgumentTypeError(f"--rng must be a non-negative integer seed (got {text!r})")
    return v


def _frames(text: str):
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v < 1:
        raise argparse.ArgumentTypeError(f"--frames must be an integer >= 1 (got {text!r})")
    return v


def _region(text: str):
    from .layout._geometry import check_region

    try:
        return check_region(tuple(float(v) for v in text.split(",")))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--region must be U0,V0,W,H in um with W, H > 0 (got {text!r}); "
            "for a negative U0 write --region=-100,0,300,200"
        ) from None


# Library messages name Python parameters; the command line names its options instead.
_RENDER_FLAGS = {"pixel_size_um": "--pixel-size-um", "rng": "--rng", "noise": "--no-noise"}
_RENDER_PHRASES = {"distortion k1": "--distortion-k1", "distortion k2": "--distortion-k2",
                   "distortion center_px": "--distortion-center", "distortion radius_px": "--distortion-radius",
                   "tilt must": "--tilt must"}
_LAYOUT_FLAGS = {"region_um": "--region", "pixel_um": "--pixel-um", "mode": "--png-mode", "bit_depth": "--bit-depth",
                 "max_sites": "--max-sites", "layer": "--layer", "datatype": "--datatype",
                 "cell_name": "--cell-name", "frame": "--frame"}


_LAYOUT_PHRASES = {"use profile='square' (write_png renders the 'cosine' intensity)":
                   "use a pattern file with square dots, or write the 'cosine' intensity with -o FILE.png",
                   "region_um=(u0, v0, width, height)": "--region U0,V0,W,H",
                   "region_um (u0, v0, width, height) in um": "--region U0,V0,W,H",
                   "(e.g. set the pattern's region_of_interest) or raise max_sites knowingly":
                   "(or set regionOfInterest in the pattern file) or raise --max-sites knowingly"}


def _in_cli_terms(message: str, flags: dict, phrases: dict | None = None) -> str:
    """``message`` with ``name=value`` and bare parameter names written as the options that set them."""
    for python, cli in (phrases or {}).items():
        message = message.replace(python, cli)
    for name, flag in flags.items():
        message = re.sub(rf"\b{name}=(['\"]?)([^'\",;)\s]+)\1", rf"{flag} \2", message)
        if "_" in name:  # plain words (mode, frame, layer) stay words
            message = re.sub(rf"(?<![-\w.]){name}\b", flag, message)
    return message


# --------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``synth`` command and its subcommands.

    Returns
    -------
    argparse.ArgumentParser
    """
    p = _Parser(prog="synth", description="Simulated microscope images and fabrication files of dot-lattice "
                                          "patterns (the simulator beside phasepose).",
                formatter_class=argparse.RawDescriptionHelpFormatter,
                epilog="Units: micrometres (_um) and radians (_rad). Run `synth COMMAND --help` for the options "
                       "of a command.")
    p.add_argument("--version", action="version", version=f"synth {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    r = sub.add_parser("render", help="render one image (or a stack of frames) of a pattern at a pose",
                       description=RENDER_DESCRIPTION, epilog=RENDER_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("--pattern", metavar="P.json",
                   help="pattern JSON (phasepose or Vernier style); default: 9 um 12-bit Megarena")
    r.add_argument("--pose", type=_pose, metavar="X_UM,Y_UM,THETA_RAD",
                   help="pose of the pattern in the camera (docs/conventions.md; write --pose=-1,2,0 when it "
                        "starts with a minus sign); default: the pattern centre (Megarena) or origin (periodic) "
                        "at the image centre, theta 0")
    r.add_argument("-o", "--output", required=True, metavar="FILE", help="output file: .tif/.tiff, .png or .npy")
    r.add_argument("--camera", choices=PRESETS, default="default", help="camera preset (default: %(default)s)")
    r.add_argument("--shape", type=_shape, metavar="H,W", help="image shape in pixels")
    r.add_argument("--pixel-size-um", type=float, metavar="UM", help="object-space pixel size, um")
    r.add_argument("--set", dest="settings", type=_setting, action="append", default=[], metavar="NAME=VALUE",
                   help="any other synth.Camera field, e.g. --set psf=airy --set fill_factor=0.8")
    r.add_argument("--distortion-k1", type=float, default=None, metavar="K1",
                   help="radial lens distortion k1 (dimensionless; > 0 barrel: ~k1 * radius px at the corners)")
    r.add_argument("--distortion-k2", type=float, default=None, metavar="K2", help="radial lens distortion k2")
    r.add_argument("--distortion-center", type=_pair_option("--distortion-center", "CX,CY in px"), default=None,
                   metavar="CX,CY", help="distortion centre, px from the image centre (default 0,0)")
    r.add_argument("--distortion-radius", type=float, default=None, metavar="PX",
                   help="normalising radius of the distortion, px (default: the frame's half-diagonal)")
    r.add_argument("--tilt", type=_pair_option("--tilt", "TX,TY in rad"), default=None, metavar="TX,TY",
                   help="tilt of the target plane about the camera's x and y axes, rad (default none)")
    r.add_argument("--rng", type=_seed, default=None, metavar="SEED",
                   help="seed of the per-frame noise (default: random)")
    r.add_argument("--frames", type=_frames, default=1, metavar="N", help="number of frames (a stack for .tif/.npy)")
    r.add_argument("--no-noise", action="store_true", help="noise-free image (ideal uniform sensor)")
    r.set_defaults(func=_render)
    _add_layout_parser(sub)
    return p


def _add_layout_parser(sub) -> None:
    from .layout import DEFAULT_MAX_SITES, FRAMES

    q = sub.add_parser("layout", help="write fabrication files (GDSII, SVG, PNG) of a pattern region",
                       description=LAYOUT_DESCRIPTION, epilog=LAYOUT_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    q.add_argument("--pattern", required=True, metavar="P.json", help="pattern file (phasepose or Vernier-style JSON)")
    q.add_argument("-o", "--output", required=True, metavar="FILE",
                   help="output file; format from the suffix: .gds/.gdsii, .svg or .png")
    q.add_argument("--region", type=_region, default=None, metavar="U0,V0,W,H",
                   help="region in um (layout coordinates = pattern + P/4 unless --frame pattern); dots whose "
                        "whole square lies inside are written. Default: the pattern's regionOfInterest, else its "
                        "whole extent. Negative U0: --region=-100,0,300,200")
    q.add_argument("--frame", choices=FRAMES, default="layout", help="frame of --region (default: %(default)s)")
    q.add_argument("--pixel-um", type=float, default=None, metavar="UM", help="PNG pixel size in um (default P/10)")
    q.add_argument("--png-mode", choices=("coverage", "binary"), default="coverage",
                   help="PNG values: exact area coverage or binary (>= half covered) (default: %(default)s)")
    q.add_argument("--bit-depth", type=int, choices=(8, 16), default=8, help="PNG bit depth (default: %(default)s)")
    q.add_argument("--layer", type=int, default=0, help="GDSII layer (0..32767, default 0)")
    q.add_argument("--datatype", type=int, default=0, help="GDSII datatype (0..32767, default 0)")
    q.add_argument("--cell-name", default=None, help="GDSII cell name (default from the pattern)")
    q.add_argument("--max-sites", type=int, default=DEFAULT_MAX_SITES, metavar="N",
                   help=f"refuse regions with more lattice sites (default {DEFAULT_MAX_SITES})")
    q.set_defaults(func=_layout)


# --------------------------------------------------------------------------- render
def _camera(args):
    import synth

    kw = {}
    if args.shape is not None:
        kw["shape"] = args.shape
    if args.pixel_size_um is not None:
        kw["pixel_size_um"] = args.pixel_size_um
    kw.update(dict(args.settings))
    lens = {k: v for k, v in (("k1", args.distortion_k1), ("k2", args.distortion_k2),
                              ("center_px", args.distortion_center), ("radius_px", args.distortion_radius))
            if v is not None}
    if lens:
        if "distortion" in kw:
            raise ValueError("give the distortion by --distortion-k1/-k2/-center/-radius or by --set distortion=..., "
                             "not both")
        kw["distortion"] = synth.Distortion(**lens)
    known = {f.name for f in fields(synth.Camera)}
    unknown = sorted(set(kw) - known)
    if unknown:
        raise ValueError(f"unknown camera setting(s) {unknown} in --set NAME=VALUE; known names: {sorted(known)}")
    if args.camera == "paper":
        return synth.Camera.paper(**kw)
    if args.camera == "scmos":
        return synth.Camera.scmos(**kw)
    if args.camera == "ideal":
        return synth.Camera.ideal(**kw)
    return synth.Camera(**kw)


def _default_pose(pattern):
    if isinstance(pattern, MegarenaPattern):
        half = pattern.size_um / 2.0
        return (-half, -half, 0.0)  # t = -c for theta = 0: the target centre at the image centre
    return (0.0, 0.0, 0.0)


def _write(path, stack, meta):
    ext = os.path.splitext(path)[1].lower()
    if ext in (".tif", ".tiff"):
        try:
            import tifffile
        except ImportError:
            raise ValueError("writing TIFF needs the optional package tifffile: pip install tifffile, or the "
                             "project's [tiff] extra (or write .png / .npy with -o)") from None
        # tifffile stores ``metadata`` as JSON in the image description (with the shape).
        tifffile.imwrite(path, stack if stack.shape[0] > 1 else stack[0], metadata=meta)
    elif ext == ".png":
        import cv2

        if not cv2.imwrite(path, stack[0]):
            raise ValueError(f"OpenCV could not write {path}")
    else:  # .npy (extensions are checked before rendering)
        np.save(path, stack if stack.shape[0] > 1 else stack[0])


def _render(args) -> int:
    import synth

    ext = os.path.splitext(args.output)[1].lower()
    if ext not in EXTENSIONS:
        raise ValueError(f"unsupported output extension {ext!r} in -o; use one of {', '.join(EXTENSIONS)}")
    if ext == ".png" and args.frames != 1:
        raise ValueError("PNG holds one frame; use -o with .tif or .npy for --frames > 1")
    pattern = load_pattern(args.pattern) if args.pattern else MegarenaPattern(9.0, 12)
    try:
        camera = _camera(args)
    except ValueError as e:
        raise ValueError(_in_cli_terms(str(e), _RENDER_FLAGS, _RENDER_PHRASES)) from None
    pose = args.pose if args.pose is not None else _default_pose(pattern)
    gen = np.random.default_rng(args.rng)
    try:
        stack = np.array([synth.render(pattern, pose, camera, rng=gen, noise=not args.no_noise, tilt=args.tilt)
                          for _ in range(args.frames)])
    except ValueError as e:
        raise ValueError(_in_cli_terms(str(e), _RENDER_FLAGS, _RENDER_PHRASES)) from None
    meta = {
        "generator": f"synth {synth.__version__}",
        "pattern": {type(pattern).__name__: pattern.to_dict()},
        "pose": {"x_um": pose[0], "y_um": pose[1], "theta_rad": pose[2]},
        "camera": camera.to_dict(),
        "tilt_rad": None if args.tilt is None else list(args.tilt),
        "rng": args.rng,
        "noise": not args.no_noise,
    }
    _write(args.output, stack, meta)
    print(f"wrote {args.output}: {args.frames} x {camera.shape[0]} x {camera.shape[1]} {stack.dtype}, "
          f"pose ({pose[0]:.4f} um, {pose[1]:.4f} um, {pose[2]:.6f} rad), mean {stack.mean():.1f} DN")
    return EXIT_OK


# --------------------------------------------------------------------------- layout
def _layout(args) -> int:
    from .layout import FORMATS, write_layout

    pattern = load_pattern(args.pattern)
    fmt = FORMATS.get(os.path.splitext(args.output)[1].lower())
    kwargs = dict(region_um=args.region, frame=args.frame, max_sites=args.max_sites)
    if fmt == "gds":
        kwargs.update(layer=args.layer, datatype=args.datatype, cell_name=args.cell_name)
    elif fmt == "png":
        kwargs.update(pixel_um=args.pixel_um, mode=args.png_mode, bit_depth=args.bit_depth)
    t0 = time.perf_counter()
    try:
        info = write_layout(pattern, args.output, **kwargs)
    except (ValueError, ImportError) as e:
        raise type(e)(_in_cli_terms(str(e), _LAYOUT_FLAGS, _LAYOUT_PHRASES)) from None
    dt = time.perf_counter() - t0
    u0, v0, w, h = info.region_um
    extra = f", {info.shape_px[0]} x {info.shape_px[1]} px of {info.pixel_um:g} um" if info.shape_px else ""
    print(f"{info.path}: {info.n_dots} dots, region u0={u0:g} v0={v0:g} width={w:g} height={h:g} um "
          f"(layout coordinates), rows {info.rows[0]}..{info.rows[1] - 1}, "
          f"columns {info.cols[0]}..{info.cols[1] - 1}{extra}; {dt:.2f} s")
    return EXIT_OK


# --------------------------------------------------------------------------- main
def main(argv=None) -> int:
    """Run the ``synth`` command.

    Parameters
    ----------
    argv : list of str, optional
        Arguments after the program name (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit status: 0 success, 2 bad input or usage (message on stderr). Without a
        subcommand the help is printed (status 2, as ``phasepose`` does).
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return EXIT_USAGE
    try:
        return int(args.func(args))
    except (ValueError, OSError, ImportError) as e:
        print(f"synth: error: {e}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
