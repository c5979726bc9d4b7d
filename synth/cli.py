"""The ``synth`` command: render simulated camera images.

Examples
--------
``synth render -o demo.tif`` renders the default pattern (a 9 um, 12-bit Megarena target
seen at its centre) with the default camera. ``synth render --pattern P.json
--pose=-120.5,33.0,0.01 -o image.png --camera paper --rng 3`` renders a pattern file at a
pose (``x_um,y_um,theta_rad``; write ``--pose=...`` when it starts with a minus sign).
Outputs: ``.tif``/``.tiff`` (needs the optional ``tifffile``; the image description holds
the provenance as JSON: version, pattern, pose, camera, seed), ``.png`` (OpenCV, 8 or 16 bits) or ``.npy``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

__all__ = ["main", "build_parser"]

PRESETS = ("default", "paper", "scmos", "ideal")
EXTENSIONS = (".tif", ".tiff", ".png", ".npy")


def _pose(text: str):
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"pose must be X_UM,Y_UM,THETA_RAD (got {text!r})") from None
    if len(vals) != 3:
        raise argparse.ArgumentTypeError(f"pose needs 3 comma-separated numbers X_UM,Y_UM,THETA_RAD (got {text!r})")
    return tuple(vals)


def _shape(text: str):
    try:
        h, w = (int(v) for v in text.lower().replace("x", ",").split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"shape must be H,W (got {text!r})") from None
    return (h, w)


def _setting(text: str):
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"camera setting must be NAME=VALUE (got {text!r})")
    name, value = text.split("=", 1)
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value
    return name.strip(), parsed


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="synth", description="Simulated microscope images of dot-lattice patterns.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("render", help="render one image (or a stack of frames) of a pattern at a pose",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("--pattern", help="pattern JSON (phasepose or Vernier style); default: 9 um 12-bit Megarena")
    r.add_argument("--pose", type=_pose, help="X_UM,Y_UM,THETA_RAD (conventions.md; write --pose=-1,2,0 when it "
                                              "starts with a minus sign); default: the pattern centre (Megarena) "
                                              "or origin (periodic) at the image centre, theta 0")
    r.add_argument("-o", "--output", required=True, help="output file: .tif/.tiff, .png or .npy")
    r.add_argument("--camera", choices=PRESETS, default="default", help="camera preset (default: %(default)s)")
    r.add_argument("--shape", type=_shape, help="image shape H,W")
    r.add_argument("--pixel-size-um", type=float, help="object-space pixel size, um")
    r.add_argument("--set", dest="settings", type=_setting, action="append", default=[], metavar="NAME=VALUE",
                   help="any other synth.Camera field, e.g. --set psf=airy --set fill_factor=0.8")
    r.add_argument("--rng", type=int, default=None, help="seed of the per-frame noise (default: random)")
    r.add_argument("--frames", type=int, default=1, help="number of frames (a stack for .tif/.npy)")
    r.add_argument("--no-noise", action="store_true", help="noise-free image (ideal uniform sensor)")
    from .layout import add_layout_parser

    add_layout_parser(sub)
    return p


def _camera(args):
    import synth

    kw = {}
    if args.shape is not None:
        kw["shape"] = args.shape
    if args.pixel_size_um is not None:
        kw["pixel_size_um"] = args.pixel_size_um
    kw.update(dict(args.settings))
    from dataclasses import fields

    known = {f.name for f in fields(synth.Camera)}
    unknown = sorted(set(kw) - known)
    if unknown:
        raise ValueError(f"unknown camera setting(s) {unknown}; known: {sorted(known)}")
    if args.camera == "paper":
        return synth.Camera.paper(**kw)
    if args.camera == "scmos":
        return synth.Camera.scmos(**kw)
    if args.camera == "ideal":
        return synth.Camera.ideal(**kw)
    return synth.Camera(**kw)


def _default_pose(pattern):
    from phasepose import MegarenaPattern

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
            raise ValueError("writing TIFF needs the optional package tifffile: pip install 'phasepose[tiff]' "
                             "(or write .png / .npy)") from None
        # tifffile stores ``metadata`` as JSON in the image description (with the shape).
        tifffile.imwrite(path, stack if stack.shape[0] > 1 else stack[0], metadata=meta)
    elif ext == ".png":
        import cv2

        if not cv2.imwrite(path, stack[0]):
            raise ValueError(f"OpenCV could not write {path}")
    else:  # .npy (extensions are checked before rendering)
        np.save(path, stack if stack.shape[0] > 1 else stack[0])


def _render(args) -> int:
    import phasepose
    import synth

    ext = os.path.splitext(args.output)[1].lower()
    if ext not in EXTENSIONS:
        raise ValueError(f"unsupported output extension {ext!r}; use one of {', '.join(EXTENSIONS)}")
    if ext == ".png" and args.frames != 1:
        raise ValueError("PNG holds one frame; use .tif or .npy for --frames > 1")
    pattern = phasepose.load_pattern(args.pattern) if args.pattern else phasepose.MegarenaPattern(9.0, 12)
    camera = _camera(args)
    pose = args.pose if args.pose is not None else _default_pose(pattern)
    if args.frames < 1:
        raise ValueError(f"--frames must be >= 1 (got {args.frames})")
    gen = np.random.default_rng(args.rng)
    stack = np.array([synth.render(pattern, pose, camera, rng=gen, noise=not args.no_noise)
                      for _ in range(args.frames)])
    meta = {
        "generator": f"synth {synth.__version__}",
        "pattern": {type(pattern).__name__: pattern.to_dict()},
        "pose": {"x_um": pose[0], "y_um": pose[1], "theta_rad": pose[2]},
        "camera": camera.to_dict(),
        "rng": args.rng,
        "noise": not args.no_noise,
    }
    _write(args.output, stack, meta)
    print(f"wrote {args.output}: {args.frames} x {camera.shape[0]} x {camera.shape[1]} {stack.dtype}, "
          f"pose ({pose[0]:.4f} um, {pose[1]:.4f} um, {pose[2]:.6f} rad), mean {stack.mean():.1f} DN")
    return 0


def main(argv=None) -> int:
    """Entry point of the ``synth`` command; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        if args.command == "render":
            return _render(args)
        if args.command == "layout":
            return args.func(args)
    except (ValueError, FileNotFoundError) as e:
        print(f"synth: error: {e}", file=sys.stderr)
        return 2
    return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
