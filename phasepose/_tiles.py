"""The local lattice phases of tiles of the field, against a lattice predicted over it.

The lattice predicted is a whole-field (rigid) fit ``psi(y) = K y + phi`` seen through a
map ``y = T(x)`` of the image's pixels (the identity, or the current estimate of the
lens and affine field). Each tile is fitted with the whole-field model's components and
amplitudes and the predicted phases, and free: the two fundamental phases at the centre,
their gradients over the tile, a gain and an offset. Over a tile the predicted phases are
a plane wave (``T`` linearised at the tile centre ``x_c``: the model is then a matrix
product) plus the small remainder of ``T``, taken to first order. The gradients take up
the linear part of the misfit between the true map and ``T``, so the phase change
``delta`` at the centre is about the mean of the misfit's remainder over the tile. The
tile's position in the rigid fit's coordinates is ``T(x_c) + K^-1 delta``: the true map at
``x_c`` once ``T`` is right, whatever the curvature of the field (``docs/method.md``, "Lens
distortion").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._lattice import LatticeFit

__all__ = ["TilePhases", "normal_equations", "tile_grid", "tile_phases"]

# Tiles across a side: about this many periods each, within [MIN, MAX] tiles.
_PERIODS_PER_TILE = 12.0
_MIN_TILES, _MAX_TILES = 4, 8
# Least share of a tile's pixels that must be valid (unmasked) for it to be fitted.
_MIN_VALID = 0.5
# Gauss-Newton iterations of a tile, from the fundamentals' projections without a
# prediction: at least _MIN_ITER, and until the phase step is below _PHASE_TOL rad (the
# error left is about its square), at most _MAX_ITER. From the predicted phases of a map
# ``T`` (the lens path's iteration, which re-linearises about each new ``T``): until the
# same tolerance, at most _PREDICTED_ITER steps by default. On the shared real image the
# lens path then converges by a factor of about 0.02 a step, as with four (one step: 0.1).
_MIN_ITER, _MAX_ITER = 2, 4
_PHASE_TOL = 1e-3
_PREDICTED_ITER = 2


@dataclass
class TilePhases:
    """Tile displacements against a whole-field fit (module docstring).

    Attributes
    ----------
    centers : numpy.ndarray (n, 2)
        Tile centres ``x_c = (x, y)``, px from the image centre.
    positions : numpy.ndarray (n, 2)
        ``T(x_c) + K^-1 delta``: the mean of the true map over the tile, in the rigid fit's
        coordinates, px.
    cov : numpy.ndarray (n, 2, 2)
        Covariance of each position from the tile's residual (white-noise model), px^2.
    bounds : numpy.ndarray (n, 4)
        ``(x0, x1, y0, y1)``: the tile's first and last pixel centres, px from the image
        centre.
    """

    centers: np.ndarray
    positions: np.ndarray
    cov: np.ndarray
    bounds: np.ndarray


def tile_grid(shape, period_px: float, n_tiles=None) -> list[tuple[slice, slice]]:
    """Tiles ``(rows, cols)`` covering an ``(H, W)`` region: about 12 periods a side, 4 to 8 a side.

    ``n_tiles`` ``(ny, nx)`` overrides the count.
    """
    H, W = shape
    if n_tiles is None:
        ny, nx = (int(np.clip(round(n / (_PERIODS_PER_TILE * period_px)), _MIN_TILES, _MAX_TILES)) for n in (H, W))
    else:
        ny, nx = n_tiles
    rb = np.linspace(0, H, ny + 1).round().astype(int)
    cb = np.linspace(0, W, nx + 1).round().astype(int)
    return [(slice(rb[i], rb[i + 1]), slice(cb[j], cb[j + 1])) for i in range(ny) for j in range(nx)]


def tile_phases(image: np.ndarray, weights: np.ndarray | None, xi, fit: LatticeFit, field=None,
                n_tiles=None, mapped=None, tiles=None, min_valid: float = _MIN_VALID,
                predicted_iter: int = _PREDICTED_ITER) -> TilePhases:
    """The tiles of a region against a whole-field fit seen through a map (module docstring).

    Parameters
    ----------
    image : numpy.ndarray (H, W)
        The prepared region (mean-subtracted, zero where masked), grey levels.
    weights : numpy.ndarray (H, W) of 0/1, or None
        Valid pixels.
    xi : (numpy.ndarray, numpy.ndarray)
        Pixel coordinates of the region's columns and rows from the image centre, px.
    fit : LatticeFit
        The whole-field fit, over the coordinates ``y = T(x)``.
    field : object with ``forward`` and ``jacobian``, optional
        The map ``T`` (vectorised over (..., 2) px); default the identity.
    n_tiles : (int, int), optional
        Tiles along the rows and the columns (default :func:`tile_grid`'s).
    mapped : numpy.ndarray (H, W, 2), optional
        ``T`` at every pixel of the region, px, if already known (default: computed).
    tiles : list of (slice, slice), optional
        The tiles ``(rows, cols)`` of the region to measure (default: :func:`tile_grid`'s,
        covering it).
    min_valid : float
        Least share of a tile's pixels that must be valid for it to be fitted.
    predicted_iter : int
        Most Gauss-Newton steps of a tile from the phases predicted through ``field`` (they
        stop earlier once a phase step is below 1e-3 rad).

    Returns
    -------
    TilePhases
        One entry per tile with enough valid pixels.
    """
    K = fit.carrier_matrix()
    Kinv = np.linalg.inv(K)
    orders = np.asarray(fit.orders, float)
    amps = np.asarray(fit.amps, float)
    phi = np.asarray(fit.phi, float)
    if field is not None:  # T at every pixel
        Y = mapped if mapped is not None else field.forward(np.stack(np.meshgrid(xi[0], xi[1]), axis=-1))
    centers, positions, covs, bounds = [], [], [], []
    if tiles is None:
        tiles = tile_grid(image.shape, 2 * math.pi / fit.kappa, n_tiles)
    for rs, cs in tiles:
        sub = image[rs, cs].astype(float)
        xs, ys = xi[0][cs], xi[1][rs]
        w = None
        if weights is not None:
            w = (weights[rs, cs] > 0).astype(float)
            if w.sum() < min_valid * w.size:
                continue
            sub = sub * w
        xc = np.array([0.5 * (xs[0] + xs[-1]), 0.5 * (ys[0] + ys[-1])])
        dx, dy = xs - xc[0], ys - xc[1]
        if field is None:
            yc, Kt, rem = xc, K, None
        else:
            yc = field.forward(xc[None])[0]
            DT = field.jacobian(xc[None])[0]
            Kt = K @ DT  # the predicted carriers over the tile
            # the predicted phases' remainder beyond the plane wave, rad (h, w, 2)
            lin = yc + dx[None, :, None] * DT[:, 0] + dy[:, None, None] * DT[:, 1]
            rem = (Y[rs, cs] - lin) @ K.T
        fitted = _fit_tile(sub, w, dx, dy, K @ yc + phi, Kt, orders, amps, rem, predicted_iter)
        if fitted is None:
            continue
        delta, cov = fitted
        centers.append(xc)
        bounds.append((xs[0], xs[-1], ys[0], ys[-1]))
        positions.append(yc + Kinv @ delta)
        covs.append(Kinv @ cov @ Kinv.T)
    return TilePhases(np.array(centers).reshape(-1, 2), np.array(positions).reshape(-1, 2),
                      np.array(covs).reshape(-1, 2, 2), np.array(bounds, float).reshape(-1, 4))


def _fit_tile(data, w, dx, dy, psi_c, K, orders, amps, rem=None, predicted_iter=_MAX_ITER):
    """Gauss-Newton fit of one tile: phases at its centre, their gradients, gain, offset.

    Over the tile the model's phases are linear in position, so every component is a plane
    wave, the product of a column and a row factor: the model and its derivatives are
    matrix products.

    Parameters
    ----------
    data : numpy.ndarray (h, w)
        The tile, zero where masked.
    w : numpy.ndarray (h, w) or None
        0/1 weights.
    dx, dy : numpy.ndarray (w,), (h,)
        Column and row coordinates from the tile centre, px.
    psi_c : numpy.ndarray (2,)
        The whole-field fit's phases at the tile centre, rad.
    K : numpy.ndarray (2, 2)
        The predicted carriers over the tile (rows), rad/px.
    rem : numpy.ndarray (h, w, 2), optional
        The predicted phases beyond the plane wave, rad (first order: a few 0.01 rad).
    predicted_iter : int
        With ``rem``: most steps.

    Returns
    -------
    (delta (2,), cov (2, 2)) in rad, rad^2, or None when the fit is singular.
    """
    n1, n2 = orders[:, 0], orders[:, 1]
    coefs = np.stack([amps, amps * n1, amps * n2])  # (3, M)
    # start: the fundamentals' projections (sign of their amplitudes: the gauge)
    delta = np.zeros(2)
    for k in (0, 1) if rem is None else ():
        col = np.exp(-1j * K[k, 0] * dx)
        row = np.exp(-1j * K[k, 1] * dy)
        delta[k] = np.angle((row @ data @ col) * np.exp(-1j * psi_c[k]) * np.sign(amps[k]))
    G = np.zeros((2, 2))
    gain, offset = 1.0, 0.0
    n_used = data.size if w is None else float(w.sum())
    for it in range(1, (_MAX_ITER if rem is None else predicted_iter) + 1):
        phase0 = orders @ (psi_c + delta)  # (M,)
        omega = orders @ (K + G)  # (M, 2): each component's frequency over the tile
        cols = np.exp(1j * np.outer(dx, omega[:, 0]))  # (w, M)
        rows = np.exp(1j * np.outer(dy, omega[:, 1]))  # (h, M)
        Z = [rows @ ((c * np.exp(1j * phase0))[:, None] * cols.T) for c in coefs]
        shape_ = Z[0].real
        d1, d2 = -gain * Z[1].imag, -gain * Z[2].imag
        if rem is not None:  # the predicted shape, its remainder beyond the plane waves included
            shape_ = shape_ + (d1 * rem[..., 0] + d2 * rem[..., 1]) / gain
        model = offset + gain * shape_
        AtA, Atr, rr = normal_equations(d1, d2, shape_, data - model, w, dx, dy)
        try:
            step = np.linalg.solve(AtA, Atr)
        except np.linalg.LinAlgError:
            return None
        # the derivatives' columns are at the current gain: their coefficients are the
        # phase steps times the new gain over it (to first order; exact in the gain)
        ratio = gain / (gain + step[7])
        delta = delta + ratio * step[:2]
        G = G + ratio * step[2:6].reshape(2, 2)
        offset += step[6]
        gain += step[7]
        if np.max(np.abs(step[:2])) < _PHASE_TOL and (rem is not None or it >= _MIN_ITER):
            break
    # the residual after the last (small) step, to first order
    rss = max(rr - float(step @ Atr), 0.0)
    var = rss / max(n_used - 8, 1)
    try:
        cov = var * np.linalg.inv(AtA)[:2, :2]
    except np.linalg.LinAlgError:
        return None
    delta = (delta + math.pi) % (2 * math.pi) - math.pi
    return delta, cov


# The columns of a tile's Gauss-Newton step: (base, exponents of (x, y)), the bases
# (d psi1 model, d psi2 model, 1, model shape): the phases, their gradients, the offset and
# the gain.
_COLUMNS = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0, 1), (2, 0, 0), (3, 0, 0)]


def normal_equations(d1, d2, shape_, r, w, dx, dy):
    """``A^T W A``, ``A^T W r`` and ``r^T W r`` of a tile's step without forming ``A``.

    The columns of ``A`` are ``d1, d2, d1 x, d1 y, d2 x, d2 y, 1, shape`` over the tile's
    pixels (``x = dx`` along the columns, ``y = dy`` along the rows): every entry is a
    moment ``sum w f g x^a y^b`` (``a + b <= 2``) of a product of two bases, one product
    image and two small matrix products each.

    Parameters
    ----------
    d1, d2, shape_, r : numpy.ndarray (h, w)
        The model's derivatives by the two phases (rad^-1), its shape, the residual.
    w : numpy.ndarray (h, w) or None
        Pixel weights.
    dx, dy : numpy.ndarray (w,), (h,)
        Column and row coordinates from the tile centre, px.

    Returns
    -------
    (numpy.ndarray (8, 8), numpy.ndarray (8,), float)
    """
    vx = np.stack([np.ones_like(dx), dx, dx * dx], axis=1)  # (w, 3)
    vy = np.stack([np.ones_like(dy), dy, dy * dy], axis=1)  # (h, 3)

    def moments(P):  # [b, a] = sum P y^b x^a
        return vy.T @ (P @ vx)

    bases = [d1, d2, None, shape_]
    wb = [b if w is None else w * b for b in (d1, d2)] + [w, None]
    wb[3] = shape_ if w is None else w * shape_
    mom = {}
    for i in range(4):
        for j in range(i, 4):
            if i == 2 and j == 2:
                P = np.ones_like(d1) if w is None else w
            elif i == 2:
                P = wb[j]
            else:
                P = wb[i] * bases[j] if j != 2 else wb[i]
            mom[i, j] = mom[j, i] = moments(P)
    AtA = np.empty((8, 8))
    for p, (bi, ai, ci) in enumerate(_COLUMNS):
        for q, (bj, aj, cj) in enumerate(_COLUMNS):
            AtA[p, q] = mom[bi, bj][ci + cj, ai + aj]
    mr = [moments(wb[k] * r) if k != 2 else moments(r if w is None else w * r) for k in range(4)]
    Atr = np.array([mr[b][c, a] for b, a, c in _COLUMNS])
    rr = float(np.sum(r * r if w is None else w * r * r))
    return AtA, Atr, rr
