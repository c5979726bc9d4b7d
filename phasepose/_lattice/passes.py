"""Projections of an image or a residual on the lattice components: the passes over the pixels.

Every pass is a matrix product of the pixels with the column factors of the components'
plane waves (:class:`phasepose._lattice.model.Bases`), giving per row the projections
``Z = D @ cols``; the row factors then reduce ``Z`` to the sums the fit needs,

    S = sum t D e^{i Psi},  Sx = sum t D xi_x e^{i Psi},  Sy = sum t D xi_y e^{i Psi},

(``t`` the separable taper, ``Psi`` the components' phases) and, for Newton's terms, the
second moments. The model's own projection is known in closed form from its low-rank
structure, so an unmasked residual's projection needs only the image's; a masked one is
synthesised block by block of rows (:func:`residual_rows`), which can also divide by a
variance model.
"""

from __future__ import annotations

import numpy as np

from .._threads import split_rows
from .model import Bases, Grid, phase_rotation, synthesis_factors

__all__ = ["residual_rows", "tapered_rows", "reduce_rows", "curvature_sums", "image_rows", "component_sums",
           "residual_projection"]

# Bytes of a block of rows of the synthesising pass (of each of its two buffers). No
# image-sized temporaries are made (each would cost its page faults on first touch). The
# block is large: each of the pass's threads takes the interpreter lock back once per numpy
# call, and with blocks of 256 kB those hand-overs cost a sixth of a 2048 x 2048 coded
# frame's measurement (56 instead of 48 ms; 2 MB, the L2 cache of a core here, and 4 MB
# measure the same).
BLOCK_BYTES = 2 * 1024 * 1024


def residual_rows(image, weights, left, right_t, cols_t, variance, mu_min: float):
    """Row projections of the weighted residual, synthesising the model by blocks of rows.

    ``Z = (w (image - mu) / v) @ cols_t`` with ``mu = left @ right_t``, ``w`` the 0/1
    ``weights`` and ``v`` the variance model ``max(alpha + beta mu, floor)`` up to the
    scalar ``beta``; the caller applies the returned ``factor`` (``1 / beta``, or 1), which
    saves a pass over the pixels. No image-sized temporary is made.

    Parameters
    ----------
    image : ndarray (H, W) float32
        The image (grey levels), zero where ``weights`` are.
    weights : ndarray (H, W) of 0/1 (float32 or uint8), or None
        The mask (None: all pixels).
    left, right_t : ndarray (H, K) and (K, W) float32
        The model's factors (:func:`phasepose._lattice.model.synthesis_factors`).
    cols_t : ndarray (W, C) float32
        The columns to project on.
    variance : (alpha, beta, floor) or None
        Variance model, grey levels^2 (``beta`` in grey levels); None: no division.
    mu_min : float
        A lower bound of the model (grey levels): the floor is applied only where it can
        bind.

    Returns
    -------
    Z : ndarray (H, C) float32
        Row projections (:func:`tapered_rows` makes them float64).
    factor : float
        What ``Z`` must be multiplied by.
    """
    H, W = image.shape
    rows = max(8, BLOCK_BYTES // (4 * W))
    factor, shift, clip = 1.0, None, None
    if variance is not None:
        alpha, beta, floor = variance
        if beta <= 0:
            factor = 1.0 / max(alpha, floor)
            variance = None
        else:
            # alpha + beta mu = beta (mu + alpha / beta); the floor binds only where the
            # model dips below mu_min (a lower bound of mu)
            factor = 1.0 / beta
            shift = np.float32(alpha / beta)
            clip = np.float32(floor / beta) if alpha + beta * mu_min < floor else None
    Z = np.empty((H, cols_t.shape[1]), dtype=np.float32)

    def work(r_start, r_stop):  # the rows of one thread, by blocks, with its own buffers
        mu_buf = np.empty((min(rows, r_stop - r_start), W), dtype=np.float32)
        d_buf = np.empty_like(mu_buf)
        for r0 in range(r_start, r_stop, rows):
            r1 = min(r_stop, r0 + rows)
            mu, d = mu_buf[: r1 - r0], d_buf[: r1 - r0]
            np.matmul(left[r0:r1], right_t, out=mu)
            np.subtract(image[r0:r1], mu, out=d)
            if weights is not None:
                d *= weights[r0:r1]
            if shift is not None:
                mu += shift
                if clip is not None:
                    np.maximum(mu, clip, out=mu)
                d /= mu
            np.matmul(d, cols_t, out=Z[r0:r1])

    split_rows(work, H, W, align=rows)
    return Z, factor


def tapered_rows(Z: np.ndarray, grid: Grid, factor: float = 1.0) -> np.ndarray:
    """Row projections times ``factor`` and the row taper, as float64.

    In place when ``Z`` is float64 (the callers own it), else in the cast.

    Parameters
    ----------
    Z : ndarray (H, C)
        Row projections.
    grid : Grid
        Its ``ty`` is the row taper.
    factor : float
        A scalar factor (e.g. from :func:`residual_rows`).

    Returns
    -------
    ndarray (H, C) float64
    """
    if grid.taper is None and factor == 1.0:
        return Z if Z.dtype == np.float64 else Z.astype(float)
    rows = grid.ty if factor == 1.0 else factor * grid.ty
    if Z.dtype == np.float64:
        Z *= rows[:, None]
        return Z
    return np.multiply(Z, rows[:, None], dtype=np.float64)


def _model_rows(a0, amps, Phi, bases: Bases, curvature: bool = False) -> np.ndarray:
    """Row projections ``mu @ columns`` of the model, from its low-rank form (no pixel pass)."""
    Z = bases.row_cs @ (phase_rotation(amps, Phi) @ bases.gram(curvature))
    Z += a0 * bases.columns(curvature).sum(axis=0)
    return Z


def _row_sums(row_cs: np.ndarray, Zr: np.ndarray) -> np.ndarray:
    """``sum_r (cy + i sy)(C + i S)`` per component for each pair ``[C, S]`` of ``Zr``
    (H, 2K, M), in real sums: (K, M) complex."""
    M = Zr.shape[2]
    c = np.einsum("rm,rkm->km", row_cs[:, :M], Zr)
    s = np.einsum("rm,rkm->km", row_cs[:, M:], Zr)
    return (c[0::2] - s[1::2]) + 1j * (s[0::2] + c[1::2])


def reduce_rows(Z: np.ndarray, Phi, bases: Bases, grid: Grid):
    """The component sums of a residual ``D`` from its row projections ``Z = D @ columns``.

    Parameters
    ----------
    Z : ndarray (H, 4M+1 or more) float64
        Tapered row projections (:meth:`Bases.columns` order).
    Phi : ndarray (M,)
        Phases of the components at the image centre, rad.
    bases : Bases
    grid : Grid

    Returns
    -------
    S, Sx, Sy : ndarray (M,) complex
        ``sum D e^{i Psi}``, ``sum D xi_x e^{i Psi}``, ``sum D xi_y e^{i Psi}`` (grey levels
        times px^0, px, px).
    total : float
        ``sum D``.
    """
    H, M = Z.shape[0], bases.M
    Zr = Z[:, :4 * M].reshape(H, 4, M)  # [C, S, xC, xS] per row
    ph = np.exp(1j * Phi)
    S, Sx = ph * _row_sums(bases.row_cs, Zr)
    Sy = ph * _row_sums(bases.row_y(), Zr[:, :2])[0]
    return S, Sx, Sy, float(Z[:, 4 * M].sum())


def curvature_sums(Z: np.ndarray, Phi, bases: Bases):
    """The second-moment component sums of a residual, for Newton's terms.

    Parameters
    ----------
    Z : ndarray (H, 6M+1) float64
        Tapered row projections with the curvature columns (``Bases.columns(True)``).
    Phi : ndarray (M,)
        Phases of the components at the image centre, rad.
    bases : Bases

    Returns
    -------
    Sxx, Sxy, Syy : ndarray (M,) complex
        ``sum D xi_x^2 e^{i Psi}``, ``sum D xi_x xi_y e^{i Psi}``, ``sum D xi_y^2 e^{i Psi}``
        (grey levels px^2).
    """
    H, M = Z.shape[0], bases.M
    ph = np.exp(1j * Phi)
    Sxx = ph * _row_sums(bases.row_cs, Z[:, 4 * M + 1:6 * M + 1].reshape(H, 2, M))[0]
    Sxy = ph * _row_sums(bases.row_y(), Z[:, 2 * M:4 * M].reshape(H, 2, M))[0]
    Syy = ph * _row_sums(bases.row_y2(), Z[:, :2 * M].reshape(H, 2, M))[0]
    return Sxx, Sxy, Syy


def image_rows(D: np.ndarray, bases: Bases, grid: Grid, curvature: bool = False) -> np.ndarray:
    """Tapered row projections ``D @ columns`` of an image (one float32 matrix product).

    Parameters
    ----------
    D : ndarray (H, W) float32
        The image (grey levels).
    bases : Bases
    grid : Grid
    curvature : bool
        Include the curvature columns.

    Returns
    -------
    ndarray (H, 4M+1 or 6M+1) float64
    """
    cols = bases.columns32(curvature)
    Z = np.empty((D.shape[0], cols.shape[1]), dtype=np.float32)
    split_rows(lambda r0, r1: np.matmul(D[r0:r1], cols, out=Z[r0:r1]), D.shape[0], D.shape[1])
    return tapered_rows(Z, grid)


def component_sums(D: np.ndarray, Phi, bases: Bases) -> np.ndarray:
    """``S = sum t D e^{i Psi}`` alone, ``t`` the grid's taper (if any).

    For judging amplitudes: half the columns of a full projection, which also gives the
    coordinate moments. The taper is applied on the factors, not on the pixels.

    Parameters
    ----------
    D : ndarray (H, W) float32
        Image or residual (grey levels).
    Phi : ndarray (M,)
        Phases of the components at the image centre, rad.
    bases : Bases

    Returns
    -------
    ndarray (M,) complex
        Grey levels (a sum over pixels).
    """
    g = bases.grid
    cols = bases.col_cs if g.taper is None else bases.col_cs * g.tx[:, None]
    rows = bases.row_cs if g.taper is None else bases.row_cs * g.ty[:, None]
    Z = (D @ cols.astype(np.float32)).astype(float)  # (H, 2M): [C, S] per row
    return np.exp(1j * Phi) * _row_sums(rows, Z.reshape(Z.shape[0], 2, bases.M))[0]


def residual_projection(image, a0, amps, Phi, bases: Bases, grid: Grid, projected=None, curvature: bool = False):
    """Component sums of the weighted residual ``w (image - mu)``, ``w = mask * taper``.

    Unmasked: the image is projected (or its projections ``projected`` at these bases are
    given) and the model's projection, known in closed form from its low-rank structure, is
    subtracted in float64. Masked: the model is synthesised and the residual projected.

    Parameters
    ----------
    image : ndarray (H, W) float32
        The image (grey levels), already masked.
    a0, amps, Phi
        The model: mean level and amplitudes (grey levels), phases (rad).
    bases : Bases
    grid : Grid
    projected : ndarray or None
        The image's projections at these bases (:func:`image_rows`), if already made.
    curvature : bool
        Also the second moments, for Newton's terms.

    Returns
    -------
    sums : tuple
        ``S, Sx, Sy, total`` of :func:`reduce_rows`.
    curvature : tuple or None
        ``Sxx, Sxy, Syy`` of :func:`curvature_sums` (None without ``curvature``).
    """
    if grid.weights is None:
        if projected is None:
            projected = image_rows(image, bases, grid, curvature)
        Z = tapered_rows(_model_rows(a0, amps, Phi, bases, curvature), grid)
        np.subtract(projected, Z, out=Z)
    else:
        left, right_t = synthesis_factors(a0, amps, Phi, bases)
        Z, _ = residual_rows(image, grid.weights, left, right_t, bases.columns32(curvature), None, 0.0)
        Z = tapered_rows(Z, grid)
    return reduce_rows(Z, Phi, bases, grid), (curvature_sums(Z, Phi, bases) if curvature else None)

