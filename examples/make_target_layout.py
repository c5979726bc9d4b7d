"""Fabrication files of a 12-bit, 9 um Megarena target: a 3 x 2 mm GDSII and a small SVG/PNG.

Usage::

    python examples/make_target_layout.py [OUTPUT_FOLDER]     # default ./out

with phasepose installed (`pip install -e .[layout]`), or from the checkout with
`PYTHONPATH=. python examples/make_target_layout.py`.

Writes ``megarena_3x2mm.gds`` (one rectangle per dot, layout coordinates in um, 1 nm grid),
``megarena_300x200um.svg`` and ``megarena_300x200um.png`` (0.5 um pixels), reads the GDSII
back with gdstk to check the count, and prints counts and timings. As a reference measured
in the same run, it also builds the same GDSII the plain way (one ``gdstk.rectangle`` per
dot in a Python list) and prints the ratio of the two.
"""

import argparse
import os
import time

import numpy as np

import phasepose
from synth import layout


def timed(fn, *args, **kwargs):
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def reference_gds(pattern, path, region):
    """The plain construction, one gdstk.rectangle per dot (the reference for the ratio)."""
    import gdstk

    i, j = layout.dots_in_region(pattern, region)
    rects = layout.dot_rectangles(pattern, i, j)
    lib = gdstk.Library(unit=1e-6, precision=1e-9)
    cell = lib.new_cell("REFERENCE")
    cell.add(*[gdstk.rectangle((a, b), (c, d)) for a, b, c, d in rects.tolist()])
    lib.write_gds(path)
    return len(rects)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", nargs="?", default="out", help="output folder (default ./out)")
    parser.add_argument("--period-um", type=float, default=9.0)
    parser.add_argument("--code-depth", type=int, default=12)
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)

    import gdstk

    region = (0.0, 0.0, 3000.0, 2000.0)
    small = (0.0, 0.0, 300.0, 200.0)
    pat = phasepose.MegarenaPattern(period_um=args.period_um, code_depth=args.code_depth,
                                    region_of_interest=region)
    print(f"pattern: {args.code_depth}-bit Megarena, period {args.period_um:g} um, dot "
          f"{pat.dot_size_um:g} um; target {pat.size_um / 1000:.1f} mm per side")

    gds = os.path.join(args.out, "megarena_3x2mm.gds")
    info, t_gds = timed(layout.write_gds, pat, gds)
    lib, t_read = timed(gdstk.read_gds, gds)
    (cell,) = lib.top_level()
    n_read = len(cell.polygons)
    bbox = np.asarray(cell.bounding_box())
    n_sites = (info.rows[1] - info.rows[0]) * (info.cols[1] - info.cols[0])
    print(f"{gds}: {info.n_dots} dots of {n_sites} sites ({info.rows[1] - info.rows[0]} rows x "
          f"{info.cols[1] - info.cols[0]} columns), read back {n_read} rectangles "
          f"({'OK' if n_read == info.n_dots else 'MISMATCH'}), bounding box {bbox.ravel().tolist()} um, "
          f"{os.path.getsize(gds) / 1e6:.2f} MB")
    ref_path = os.path.join(args.out, "reference_3x2mm.gds")
    n_ref, t_ref = timed(reference_gds, pat, ref_path, region)
    os.remove(ref_path)
    print(f"  write {t_gds:.3f} s (reference, one gdstk.rectangle per dot: {t_ref:.3f} s, "
          f"ratio {t_ref / t_gds:.2f}); read back {t_read:.3f} s")

    svg = os.path.join(args.out, "megarena_300x200um.svg")
    info_svg, t_svg = timed(layout.write_svg, pat, svg, region_um=small)
    print(f"{svg}: {info_svg.n_dots} dots, {t_svg:.3f} s, {os.path.getsize(svg) / 1e3:.0f} kB")
    svg_big = os.path.join(args.out, "megarena_3x2mm.svg")
    info_svg2, t_svg2 = timed(layout.write_svg, pat, svg_big)
    print(f"{svg_big}: {info_svg2.n_dots} dots, {t_svg2:.3f} s, {os.path.getsize(svg_big) / 1e6:.2f} MB")

    png = os.path.join(args.out, "megarena_300x200um.png")
    info_png, t_png = timed(layout.write_png, pat, png, region_um=small, pixel_um=0.5)
    print(f"{png}: {info_png.shape_px[0]} x {info_png.shape_px[1]} px of 0.5 um, "
          f"{info_png.n_dots} dots, {t_png:.3f} s")
    png_big = os.path.join(args.out, "megarena_3x2mm_1um.png")
    info_png2, t_png2 = timed(layout.write_png, pat, png_big, pixel_um=1.0)
    print(f"{png_big}: {info_png2.shape_px[0]} x {info_png2.shape_px[1]} px of 1 um, "
          f"{info_png2.n_dots} dots, {t_png2:.3f} s")
    return 0 if n_read == info.n_dots else 1


if __name__ == "__main__":
    raise SystemExit(main())
