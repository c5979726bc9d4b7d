"""Reading the lattice cells of a coded target: which dots are there.

A lattice fit gives the phase planes, hence the centre of every lattice cell in view. The
contrast of each cell (its centre against its four corners, sampled by bilinear
interpolation) normalised by the local level of present dots says whether the dot is
there (``docs/megarena.md``, "What decoding has to find").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from .._errors import DecodingError
from .._geometry import rotation_matrix

if TYPE_CHECKING:
    from .._lattice import LatticeFit
    from .._pipeline import Prepared

__all__ = [
    "Cells",
    "cell_frame",
    "cell_indices",
    "missing_dot_weights",
    "read_cells",
    "read_window",
    "renormalise",
]

# The code is read on a central square of 10 n periods (3.3 n bits per axis, beside the
# n + guard that a vouched decoding needs): beyond, more bits add margin nobody needs and
# cost time on large fields.
_READ_PERIODS_PER_BIT = 10.0
# cv2.remap is several times faster on wide maps than on maps of a few columns, and takes
# maps below 32767 rows and columns: sample positions are laid out in rows of this width.
_MAP_WIDTH = 4096
_MAP_ROWS = 32000


@dataclass
class Cells:
    """The lattice cells in view, indexed by fit-frame cell coordinates ``(m1, m2)``.

    Attributes
    ----------
    m1, m2 : numpy.ndarray of int, shapes (n1,) and (n2,)
        Cell indices along the first and the second carrier of the fit.
    score : numpy.ndarray, shape (n2, n1)
        Presence score: about 1 for a present dot, 0 for a missing one, NaN unread.
    contrast : numpy.ndarray, shape (n2, n1)
        Raw dot contrast (grey levels), NaN unread.
    """

    m1: np.ndarray
    m2: np.ndarray
    score: np.ndarray
    contrast: np.ndarray


def cell_frame(fit: LatticeFit) -> np.ndarray:
    """The fit's two carriers over their mean wavenumber.

    Parameters
    ----------
    fit : LatticeFit

    Returns
    -------
    numpy.ndarray, shape (2, 2)
        The carriers as rows (pixel frame) over ``kappa``: ``R(theta)^T`` for a rigid
        fit, ``K / kappa`` for an affine one (``kappa = sqrt(det K)``).
    """
    if fit.carriers is not None:
        return fit.carriers / fit.kappa
    return rotation_matrix(fit.theta).T.copy()


def _to_pixels(fit: LatticeFit, Q: np.ndarray) -> np.ndarray:
    """The matrix ``M`` with ``pixel offset = v @ M`` for a lattice-frame offset ``v`` (px):
    ``Q^-T``, which is ``Q`` for a rigid fit."""
    return Q if fit.carriers is None else np.linalg.inv(Q).T


def cell_indices(prep: Prepared, fit: LatticeFit, rows: slice, cols: slice):
    """Fit-frame indices of every lattice cell that meets ``rows x cols`` of the prepared region.

    Parameters
    ----------
    prep : Prepared
    fit : LatticeFit
    rows, cols : slice
        Part of the prepared region.

    Returns
    -------
    m1, m2 : numpy.ndarray of int
        Cell indices along the first and the second carrier.
    """
    Q = cell_frame(fit)
    xi_x, xi_y = prep.xi
    xs = np.array([xi_x[cols.start], xi_x[cols.stop - 1]])
    ys = np.array([xi_y[rows.start], xi_y[rows.stop - 1]])
    corners = np.array([[x, y] for x in xs for y in ys])
    m_corner = (fit.kappa * corners @ Q.T + fit.phi) / (2 * math.pi)
    m1 = np.arange(math.floor(m_corner[:, 0].min()), math.ceil(m_corner[:, 0].max()) + 1)
    m2 = np.arange(math.floor(m_corner[:, 1].min()), math.ceil(m_corner[:, 1].max()) + 1)
    return m1, m2


def read_window(shape: tuple[int, int], period: float, code_depth: int) -> tuple[slice, slice]:
    """Central square of a region in which the code is read.

    Parameters
    ----------
    shape : (int, int)
        Shape of the region, px.
    period : float
        Lattice period, px.
    code_depth : int
        Code depth ``n``.

    Returns
    -------
    (slice, slice)
        Rows and columns of a square of 10 periods per code bit, or of the whole region if
        smaller.
    """
    side = int(math.ceil(_READ_PERIODS_PER_BIT * code_depth * period))
    H, W = shape
    h, w = min(H, side), min(W, side)
    r0, c0 = (H - h) // 2, (W - w) // 2
    return slice(r0, r0 + h), slice(c0, c0 + w)


def _offset_maps(x: np.ndarray, y: np.ndarray, offs: np.ndarray) -> np.ndarray:
    """``cv2.remap`` maps (2, rows, _MAP_WIDTH) float32 of the positions ``(x_i + ox_j, y_i + oy_j)``
    for points ``x, y`` (any shape) and offsets ``offs`` (k, 2), point-major, zero-padded.

    The positions are written into the maps directly (no intermediate (points, k) arrays).
    """
    k = offs.shape[0]
    n = x.size * k
    rows = -(-n // _MAP_WIDTH)
    maps = np.zeros((2, rows * _MAP_WIDTH), np.float32)
    for axis, coord in enumerate((x, y)):
        np.add(coord.astype(np.float32).reshape(-1, 1), offs[None, :, axis], out=maps[axis, :n].reshape(-1, k))
    return maps.reshape(2, rows, _MAP_WIDTH)


def _sample(img: np.ndarray, maps: np.ndarray, shape: tuple[int, int], border: int, value: float = 0.0) -> np.ndarray:
    """Bilinear samples of ``img`` at the positions of ``maps`` (:func:`_offset_maps`), as
    (points, offsets) = ``shape``."""
    rows = maps.shape[1]
    out = np.empty((rows, _MAP_WIDTH), np.float32)
    for r0 in range(0, rows, _MAP_ROWS):
        r1 = r0 + _MAP_ROWS
        out[r0:r1] = cv2.remap(img, maps[0, r0:r1], maps[1, r0:r1], cv2.INTER_LINEAR,
                               borderMode=border, borderValue=value)
    return out.ravel()[:shape[0] * shape[1]].reshape(shape)


def read_cells(prep: Prepared, fit: LatticeFit, rows: slice, cols: slice, dot_fraction: float,
               dark: bool = False) -> Cells:
    """Presence scores of the cells whose centres lie inside ``rows x cols`` of the prepared region.

    Parameters
    ----------
    prep : Prepared
    fit : LatticeFit
        Places the cells: its phases are zero at the dots' centres.
    rows, cols : slice
        Part of the prepared region.
    dot_fraction : float
        Dot side over period.
    dark : bool
        Dark dots on a bright background: the contrast is the corners minus the centre.

    Returns
    -------
    Cells
        Scores against a first guess of the local level of present dots (see
        :func:`renormalise`); cells near the edges or on masked pixels unread.

    Raises
    ------
    DecodingError
        No cell could be read.
    """
    Q = cell_frame(fit)
    kappa = fit.kappa
    period = 2 * math.pi / kappa
    xi_x, xi_y = prep.xi
    x0, y0 = xi_x[0], xi_y[0]
    m1, m2 = cell_indices(prep, fit, rows, cols)
    M1, M2 = np.meshgrid(m1, m2)
    # cell centre: psi = 2 pi m  =>  xi = Q^-1 (2 pi m - phi) / kappa (Q^-1 = Q^T when rigid)
    Qi = _to_pixels(fit, Q)
    cen = (np.stack([2 * math.pi * M1 - fit.phi[0], 2 * math.pi * M2 - fit.phi[1]], axis=-1) / kappa) @ Qi
    col = cen[..., 0] - x0
    row = cen[..., 1] - y0
    margin = 0.5 * period + 1.0
    inside = ((col >= cols.start + margin) & (col <= cols.stop - 1 - margin)
              & (row >= rows.start + margin) & (row <= rows.stop - 1 - margin))
    # samples: 3x3 inside the dot (at +-1/4 of its side) and the four cell corners
    q = 0.25 * dot_fraction * period
    offs_in = [(a, b) for a in (-q, 0.0, q) for b in (-q, 0.0, q)]
    h = 0.5 * period
    offs_bg = [(-h, -h), (-h, h), (h, -h), (h, h)]
    offs = (np.array(offs_in + offs_bg) @ Qi).astype(np.float32)  # pattern-frame offsets -> pixel offsets
    maps, shape = _offset_maps(col, row, offs), (col.size, len(offs))
    vals = _sample(prep.img, maps, shape, cv2.BORDER_REPLICATE)
    # mean of the dot samples minus mean of the corners, as one product
    diff = np.concatenate([np.full(len(offs_in), 1.0 / len(offs_in)), np.full(len(offs_bg), -1.0 / len(offs_bg))])
    contrast = (vals @ diff.astype(np.float32)).reshape(M1.shape).astype(float)
    if dark:
        contrast = -contrast
    ok = inside
    if prep.weights is not None:
        wv = _sample(prep.weights, maps, shape, cv2.BORDER_CONSTANT, 0.0)
        ok = ok & (wv.min(axis=1).reshape(M1.shape) > 0.999)
    contrast[~ok] = np.nan
    if not np.isfinite(contrast).any():
        raise DecodingError("no lattice cell could be read in the field of view")
    # Local level of present dots: the maximum over 7x7 cells (every such window of the
    # target holds present dots) of the 3x3-median-filtered contrast (isolated bright specks
    # removed); only a first guess, refined once the super-cell is known (renormalise).
    filled = np.where(np.isfinite(contrast), contrast, np.nanmedian(contrast)).astype(np.float32)
    # (OpenCV's 3x3 median and 7x7 dilation replicate the border, as mode="nearest" would)
    level = cv2.dilate(cv2.medianBlur(filled, 3), np.ones((7, 7), np.uint8), borderType=cv2.BORDER_REPLICATE)
    level = level.astype(float)
    ref = np.nanmedian(level[ok]) if ok.any() else 0.0
    score = np.where(ok & (level > 0.2 * ref) & (level > 0), contrast / np.where(level > 0, level, 1.0), np.nan)
    return Cells(m1, m2, score, contrast)


def renormalise(cells: Cells, r1: int, d1: int, r2: int, d2: int, size: int = 7) -> Cells:
    """Presence scores against the local level of the dots that are always present.

    Once the super-cell is known (residues ``r`` and index directions ``d`` per axis), the
    cells of lines of class 0 and 2 on both axes (but not the (0, 0) marks) must hold dots:
    their local mean contrast (normalised convolution over ``size`` x ``size`` cells) is
    the level a present dot has there, whatever the illumination, blur or vignetting.

    Parameters
    ----------
    cells : Cells
    r1, d1, r2, d2 : int
        Residue (0..2) and index direction (+-1) of each axis (:func:`~.decoding.orientation`).
    size : int
        Side of the neighbourhood, cells.

    Returns
    -------
    Cells
        The same cells with new scores.
    """
    c1 = ((cells.m1 - r1) * d1) % 3
    c2 = ((cells.m2 - r2) * d2) % 3
    C1, C2 = np.meshgrid(c1, c2)
    always = (C1 != 1) & (C2 != 1) & ~((C1 == 0) & (C2 == 0)) & np.isfinite(cells.contrast)
    # local means over size x size cells, zero outside (OpenCV's box filter)
    box = dict(ksize=(size, size), normalize=True, borderType=cv2.BORDER_CONSTANT)
    num = cv2.boxFilter(np.where(always, cells.contrast, 0.0), -1, **box)
    den = cv2.boxFilter(always.astype(float), -1, **box)
    level = np.divide(num, den, out=np.zeros_like(num), where=den > 0.5 / size**2)
    ref = np.median(level[always]) if always.any() else 0.0
    ok = np.isfinite(cells.contrast) & (level > 0.2 * ref)
    score = np.where(ok, cells.contrast / np.where(level > 0, level, 1.0), np.nan)
    return Cells(cells.m1, cells.m2, score, cells.contrast)


def missing_dot_weights(prep: Prepared, fit: LatticeFit, m1, m2, present: np.ndarray, window=None) -> np.ndarray:
    """Pixel weights that mask the cells of missing dots.

    Parameters
    ----------
    prep : Prepared
    fit : LatticeFit
        Places the cells.
    m1, m2 : numpy.ndarray of int
        Cell indices along the two carriers.
    present : numpy.ndarray of bool, shape (len(m2), len(m1))
        ``present[m2 - m2[0], m1 - m1[0]]``: whether the cell holds a dot.
    window : (slice, slice), optional
        Rows and columns of the prepared region to cover (default: all of it).

    Returns
    -------
    numpy.ndarray of uint8
        0 on the pixels of cells without a dot and where the prepared weights are 0, 1
        elsewhere (cells outside those given included). One byte a pixel: the whole
        field's weights live as long as its fit, beside the prepared image, and a float32
        copy would take four times the memory (products with them are exact either way).
    """
    rows, cols = window if window is not None else (slice(0, prep.img.shape[0]), slice(0, prep.img.shape[1]))
    H, W = rows.stop - rows.start, cols.stop - cols.start
    kappa = fit.kappa
    c, s = math.cos(fit.theta), math.sin(fit.theta)
    x0, y0 = prep.xi[0][cols.start], prep.xi[1][rows.start]
    k = kappa / (2 * math.pi)
    if fit.carriers is None:
        A = np.array([[k * c, k * s, (kappa * (c * x0 + s * y0) + fit.phi[0]) / (2 * math.pi) - m1[0]],
                      [-k * s, k * c, (kappa * (-s * x0 + c * y0) + fit.phi[1]) / (2 * math.pi) - m2[0]]])
    else:  # the cell coordinates (psi / 2 pi - m0) as an affine function of the pixel
        K = fit.carriers
        A = np.column_stack([K / (2 * math.pi), (K @ [x0, y0] + fit.phi) / (2 * math.pi) - [m1[0], m2[0]]])
    src = present.astype(np.uint8)
    # nearest cell centre (cv2 rounds to nearest); outside the sampled cells: keep
    w = cv2.warpAffine(src, A, (W, H), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=1)
    if prep.weights is not None:
        w &= prep.weights[rows, cols] > 0
    return w
