"""The square-lattice image model over a pixel grid: frequencies, plane-wave bases, synthesis.

The image model over pixel coordinates ``xi`` (relative to the image centre, px) is

    mu(xi) = a0 + sum_m a_m cos(n1_m psi1(xi) + n2_m psi2(xi)),
    psi1 = kappa (cos th xi_x + sin th xi_y) + phi1,
    psi2 = kappa (-sin th xi_x + cos th xi_y) + phi2,

a lattice of symmetric dots (real, signed harmonic amplitudes ``a_m``, so every harmonic's
phase is tied to the fundamentals and carries position information). ``kappa`` is the
carrier wavenumber in rad/px, ``th`` the direction of the first carrier in rad.

A plane wave ``exp(i w . xi)`` over the grid is the outer product of a row and a column
factor, so the model is a low-rank matrix product and every projection of an image on the
components is two matrix products (:mod:`phasepose._lattice.passes`).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from .._threads import split_rows

__all__ = ["Grid", "Bases", "component_bases", "component_frequencies", "carrier_matrix", "wrap_frequencies",
           "alias_separations", "phase_identifiable", "edge_taper", "synthesis_factors", "phase_rotation",
           "phase_bins", "CELL_BINS", "cell_trig", "model_minimum", "mask_columns"]


def component_frequencies(orders: np.ndarray, kappa: float, theta: float) -> np.ndarray:
    """Camera-frame angular frequencies of harmonic orders.

    Parameters
    ----------
    orders : ndarray (M, 2) of int
        Harmonic orders ``(n1, n2)``.
    kappa : float
        Carrier wavenumber, rad/px.
    theta : float
        Direction of the first carrier, rad.

    Returns
    -------
    ndarray (M, 2)
        ``(w_x, w_y)`` of each component, rad/px.
    """
    return np.asarray(orders, dtype=float) @ carrier_matrix(kappa, theta)


def carrier_matrix(kappa: float, theta: float) -> np.ndarray:
    """The two carrier vectors of a rigid lattice, as rows.

    Parameters
    ----------
    kappa : float
        Carrier wavenumber, rad/px.
    theta : float
        Direction of the first carrier, rad.

    Returns
    -------
    ndarray (2, 2)
        ``K = kappa R(theta)^T``: rows ``k1 = kappa (cos, sin)``, ``k2 = kappa (-sin, cos)``,
        rad/px. The phase of order ``n`` is ``n @ K @ xi + n @ phi`` for any lattice, rigid or
        affine.
    """
    c, s = kappa * math.cos(theta), kappa * math.sin(theta)
    return np.array([[c, s], [-s, c]])


def wrap_frequencies(w: np.ndarray) -> np.ndarray:
    """Angular frequencies wrapped to [-pi, pi): what a pixel grid sees.

    Parameters
    ----------
    w : ndarray
        Angular frequencies, rad/px (any shape).

    Returns
    -------
    ndarray
        The same frequencies modulo ``2 pi``, in [-pi, pi) rad/px.
    """
    return (w + np.pi) % (2 * np.pi) - np.pi


def alias_separations(wrapped: np.ndarray) -> np.ndarray:
    """Distances between wrapped frequencies, each to the other or to its conjugate.

    A cosine's frequency is known up to its sign, so the nearer of the two counts.

    Parameters
    ----------
    wrapped : ndarray (M, 2)
        Frequencies wrapped by :func:`wrap_frequencies`, rad/px.

    Returns
    -------
    ndarray (M, M)
        Distances, rad/px (the diagonal is each frequency's distance to its own conjugate).
    """
    diff = np.hypot(*wrap_frequencies(wrapped[:, None, :] - wrapped[None, :, :]).transpose(2, 0, 1))
    summ = np.hypot(*wrap_frequencies(wrapped[:, None, :] + wrapped[None, :, :]).transpose(2, 0, 1))
    return np.minimum(diff, summ)


def phase_identifiable(wrapped: np.ndarray, min_sep: float) -> np.ndarray:
    """Whether each wrapped frequency is far enough from zero and from the Nyquist frequency.

    At zero, and at the Nyquist frequency (aliased onto its own conjugate), a component's
    phase cannot be told.

    Parameters
    ----------
    wrapped : ndarray (M, 2)
        Frequencies wrapped by :func:`wrap_frequencies`, rad/px.
    min_sep : float
        Least distance required, rad/px.

    Returns
    -------
    ndarray (M,) of bool
    """
    return (np.hypot(*wrapped.T) >= min_sep) & (np.hypot(*wrap_frequencies(2 * wrapped).T) >= min_sep)


@functools.lru_cache(maxsize=32)
def edge_taper(n: int, width: float) -> np.ndarray:
    """Raised-cosine apodisation of ``n`` samples, rising over ``width`` samples at each end.

    Multiplying the residual by it suppresses the spectral leakage of unmodelled harmonics
    (the Dirichlet side lobes of a bare rectangular field), at a small cost in variance when
    ``width`` is short beside ``n``.

    Parameters
    ----------
    n : int
        Number of samples (px).
    width : float
        Length of each rising edge, px; 0 or less: no taper (all ones).

    Returns
    -------
    ndarray (n,)
        Weights in [0, 1]; read-only (the result is cached).
    """
    d = np.minimum(np.arange(n) + 0.5, n - 0.5 - np.arange(n))  # distance to the nearer edge
    t = np.ones(n) if width <= 0 else np.where(d < width, 0.5 - 0.5 * np.cos(np.pi * d / width), 1.0)
    t.setflags(write=False)
    return t


def _powers(x: np.ndarray) -> np.ndarray:
    """``(1, x, x^2)`` as the rows of a (3, N) array."""
    out = np.empty((3, x.size))
    out[0] = 1.0
    out[1] = x
    np.multiply(x, x, out=out[2])
    return out


def mask_columns(xi_x: np.ndarray, taper=None) -> np.ndarray:
    """The columns whose products with the rows of a mask give the moments of :class:`Grid`.

    Parameters
    ----------
    xi_x : ndarray (W,)
        Column coordinates relative to the image centre, px.
    taper : (tx (W,), ty (H,)) or None
        As for :class:`Grid`.

    Returns
    -------
    ndarray (W, 4) or (W, 7) float32
        ``1`` and ``tx x^a`` (``a = 0, 1, 2``), then ``tx^2 x^a`` with a taper (px^a).
    """
    xi_x = np.asarray(xi_x).astype(float)
    W = xi_x.size
    tx = np.ones(W) if taper is None else np.asarray(taper[0], float)
    tapers = [tx] if taper is None else [tx, tx**2]
    cols = [np.ones(W)] + [t * xi_x**a for t in tapers for a in range(3)]
    return np.stack(cols, axis=1).astype(np.float32)


class Grid:
    """Pixel coordinates of a field, its weights and the weight moments the Hessian needs.

    The weight of a pixel is ``mask * ty[row] * tx[col]``: an optional 0/1 mask and an
    optional separable taper.

    Parameters
    ----------
    xi_x : ndarray (W,)
        Column coordinates relative to the image centre, px.
    xi_y : ndarray (H,)
        Row coordinates relative to the image centre, px.
    weights : ndarray (H, W) of 0/1 (float32 or uint8), or None
        The mask (None: every pixel counts).
    taper : (tx (W,), ty (H,)) or None
        Separable taper of the columns and rows (:func:`edge_taper`), or None.
    rows : ndarray (H, C) float32, optional
        ``weights @ mask_columns(xi_x, taper)``, if a pass over the mask made them already
        (:func:`mask_columns`); else this makes that pass.

    Attributes
    ----------
    n : float
        Sum of the mask (the number of pixels fitted).
    half_width : float
        Largest ``|xi_x|``, px: the lever arm of a rotation.
    moments : ndarray (3, 3)
        ``sum w (1, x, y)^T (1, x, y)`` with ``w = mask * taper``, px^(a+b).
    moments2 : ndarray (3, 3)
        The same with the squared taper (for the sandwich covariance); ``moments`` when
        there is no taper.
    """

    def __init__(self, xi_x: np.ndarray, xi_y: np.ndarray, weights: np.ndarray | None, taper=None, rows=None):
        self.xi_x = xi_x.astype(float)
        self.xi_y = xi_y.astype(float)
        self.half_width = float(np.abs(self.xi_x).max())  # px: the lever arm of a rotation
        self.spacing_x, self.spacing_y = _even_spacing(self.xi_x), _even_spacing(self.xi_y)
        self.weights = weights
        H, W = self.xi_y.size, self.xi_x.size
        tx, ty = (np.ones(W), np.ones(H)) if taper is None else (np.asarray(taper[0], float), np.asarray(taper[1], float))
        self.taper = taper
        self.tx, self.ty = tx, ty
        tapers = [(tx, ty)] if taper is None else [(tx, ty), (tx**2, ty**2)]
        if weights is None:
            self.n = float(H * W)
            moments = []
            powers_x, powers_y = _powers(self.xi_x), _powers(self.xi_y)  # (3, W), (3, H)
            for tx_, ty_ in tapers:
                sx, sy = powers_x @ tx_, powers_y @ ty_
                moments.append(self._moments(lambda a, b, sx=sx, sy=sy: sx[a] * sy[b]))
        else:
            # one pass over the mask for its count and the moments with every taper:
            # T[i, j] = sum_rows row_i (w @ cols)_j (unless a pass of the caller's made them)
            if rows is None:
                C = mask_columns(self.xi_x, taper)
                rows = np.empty((H, C.shape[1]), dtype=np.float32)
                split_rows(lambda r0, r1: np.matmul(weights[r0:r1], C, out=rows[r0:r1]), H, W)
            Z = rows.astype(float)
            self.n = float(Z[:, 0].sum())
            moments = []
            for k, t in enumerate(tapers):
                ys = np.stack([t[1] * self.xi_y**b for b in range(3)], axis=1)  # (H, 3)
                T = ys.T @ Z[:, 1 + 3 * k:4 + 3 * k]  # T[b, a] = sum w ty y^b tx x^a
                moments.append(self._moments(lambda a, b, T=T: T[b, a]))
        self.moments = moments[0]
        self.moments2 = moments[-1]

    @staticmethod
    def _moments(s) -> np.ndarray:
        """The 3 x 3 matrix of ``s(a, b) = sum w x^a y^b`` for ``(1, x, y)``."""
        return np.array([[s(0, 0), s(1, 0), s(0, 1)],
                         [s(1, 0), s(2, 0), s(1, 1)],
                         [s(0, 1), s(1, 1), s(0, 2)]])


class Bases:
    """Plane-wave factors of the components over a grid, and what the passes make of them.

    Made by :func:`component_bases`. ``row_cs = [cos, sin]`` (H, 2M) of the row parts
    ``wy y`` and ``col_cs`` (W, 2M) of the column parts ``wx x`` (``wx``, ``wy`` in rad/px,
    ``x``, ``y`` in px); the projection columns and the Gram matrix are made once per
    parameter set, when first needed. ``curvature=True`` appends the columns of the second
    ``x`` moment that Newton's residual-curvature terms need (:mod:`phasepose._lattice.newton`).

    Parameters
    ----------
    col_cs : ndarray (W, 2M)
        ``[cos, sin]`` of the column parts.
    row_cs : ndarray (H, 2M)
        ``[cos, sin]`` of the row parts.
    grid : Grid
        The grid they are over.
    """

    def __init__(self, col_cs: np.ndarray, row_cs: np.ndarray, grid: Grid):
        self.col_cs, self.row_cs, self.grid = col_cs, row_cs, grid
        self.M = col_cs.shape[1] // 2
        self._cols, self._cols32, self._gram = {}, {}, {}
        self._row_y = self._row_y2 = None

    def columns(self, curvature: bool = False) -> np.ndarray:
        """Tapered column factors ``tx [cos, sin, x cos, x sin, 1]`` (W, 4M+1), float64;
        with ``curvature``, ``tx [x^2 cos, x^2 sin]`` follow (W, 6M+1).

        ``(D * ty tx^T) @ cols = ty * (D @ (tx cols))``: the separable taper never costs a
        pass over the pixels.
        """
        if curvature not in self._cols:
            g, M = self.grid, self.M
            if curvature:
                base = self.columns()
                cols = np.empty((base.shape[0], 6 * M + 1))
                cols[:, :4 * M + 1] = base
                np.multiply(base[:, 2 * M:4 * M], g.xi_x[:, None], out=cols[:, 4 * M + 1:])
            else:
                cols = self._plain_columns(np.float64)
            self._cols[curvature] = cols
        return self._cols[curvature]

    def columns32(self, curvature: bool = False) -> np.ndarray:
        """:meth:`columns` in float32, for the products with the image (made from the float64
        ones when those exist, else straight from the factors: the same roundings)."""
        if curvature not in self._cols32:
            if curvature in self._cols or curvature:
                self._cols32[curvature] = self.columns(curvature).astype(np.float32)
            else:
                self._cols32[curvature] = self._plain_columns(np.float32)
        return self._cols32[curvature]

    def _plain_columns(self, dtype) -> np.ndarray:
        """``tx [cos, sin, x cos, x sin, 1]`` (W, 4M+1) in ``dtype``, each entry one float64
        product rounded once."""
        g, M = self.grid, self.M
        cols = np.empty((self.col_cs.shape[0], 4 * M + 1), dtype=dtype)
        tapered = self.col_cs if g.taper is None else self.col_cs * g.tx[:, None]
        cols[:, :2 * M] = tapered
        np.multiply(tapered, g.xi_x[:, None], out=cols[:, 2 * M:4 * M])
        cols[:, 4 * M] = g.tx
        return cols

    def gram(self, curvature: bool = False) -> np.ndarray:
        """``col_cs^T @ columns`` (2M, 4M+1 or 6M+1): the model's row projections in closed form."""
        if curvature not in self._gram:
            self._gram[curvature] = self.col_cs.T @ self.columns(curvature)
        return self._gram[curvature]

    def row_y(self) -> np.ndarray:
        """``row_cs`` times the row coordinates (H, 2M), for the ``xi_y`` moments."""
        if self._row_y is None:
            self._row_y = self.row_cs * self.grid.xi_y[:, None]
        return self._row_y

    def row_y2(self) -> np.ndarray:
        """``row_cs`` times the squared row coordinates (H, 2M), for the ``xi_y^2`` moments."""
        if self._row_y2 is None:
            self._row_y2 = self.row_y() * self.grid.xi_y[:, None]
        return self._row_y2


# Block length of the plane-wave tables (:func:`_plane_waves`).
_WAVE_BLOCK = 32


def _even_spacing(coord: np.ndarray) -> float | None:
    """The step ``d`` of evenly spaced coordinates ``x_j = x_0 + j d`` (None: not evenly
    spaced, or too few for :func:`_plane_waves`' tables)."""
    n = coord.size
    if n < 4 * _WAVE_BLOCK:
        return None
    d = float(coord[1] - coord[0])
    return d if np.array_equal(coord, coord[0] + d * np.arange(n)) else None


def _plane_waves(coord: np.ndarray, freqs: np.ndarray, spacing: float | None | bool = True) -> np.ndarray:
    """``exp(i freqs x)`` (N, K) at the coordinates ``x = coord`` (N,).

    Pixel coordinates are evenly spaced, ``x_j = x_0 + j d``: then
    ``e^{i f x_j} = e^{i f (x_0 + r d)} e^{i f q B d}`` for ``j = q B + r``, the product of
    two small tables of ``B`` and ``N / B`` rows, which is several times cheaper than N K
    complex exponentials and as exact (each factor is one exponential; the product adds
    one rounding). ``spacing``: that step ``d`` if known (:func:`_even_spacing`), None if
    the coordinates are not evenly spaced, True to check.
    """
    if spacing is True:
        spacing = _even_spacing(coord)
    if spacing is None:
        return np.exp(1j * np.multiply.outer(coord, freqs))
    n, d, B = coord.size, spacing, _WAVE_BLOCK
    nb = -(-n // B)
    j = np.arange(max(B, nb))
    lo = np.exp(1j * np.multiply.outer(coord[0] + d * j[:B], freqs))  # (B, K)
    hi = np.exp(1j * np.multiply.outer((B * d) * j[:nb], freqs))  # (nb, K)
    out = np.empty((nb, B, len(freqs)), dtype=complex)
    np.multiply(hi[:, None, :], lo[None, :, :], out=out)
    return out.reshape(nb * B, -1)[:n]


def component_bases(orders: np.ndarray, kappa: float, theta: float, grid: Grid, carriers=None) -> Bases:
    """Row and column plane-wave factors (cos, sin) of the components over a grid.

    Parameters
    ----------
    orders : ndarray (M, 2) of int
        Harmonic orders ``(n1, n2)``.
    kappa : float
        Carrier wavenumber, rad/px.
    theta : float
        Direction of the first carrier, rad.
    grid : Grid
        The pixel grid.
    carriers : ndarray (2, 2) or None
        The carrier vectors as rows (rad/px) of an affine lattice; then ``kappa`` and
        ``theta`` are not used. None: the rigid lattice of ``kappa`` and ``theta``.

    Returns
    -------
    Bases
        The factors at zero phase (the phases ``Phi = orders @ phi`` are applied by the
        passes).
    """
    orders = np.asarray(orders)
    M = orders.shape[0]
    # frequencies of the components along x (columns) and y (rows), rad/px
    if carriers is None:
        c, s = math.cos(theta), math.sin(theta)
        wx = kappa * (orders[:, 0] * c - orders[:, 1] * s)
        wy = kappa * (orders[:, 0] * s + orders[:, 1] * c)
    else:
        wx, wy = (orders @ np.asarray(carriers, dtype=float)).T

    def factors(coord, freqs, spacing):
        wave = _plane_waves(coord, freqs, spacing)
        cs = np.empty((coord.size, 2 * M))
        cs[:, :M] = wave.real
        cs[:, M:] = wave.imag
        return cs

    return Bases(factors(grid.xi_x, wx, grid.spacing_x), factors(grid.xi_y, wy, grid.spacing_y), grid)


def phase_rotation(amps, Phi) -> np.ndarray:
    """The (2M, 2M) matrix ``R`` with ``row_cs @ R = [a Re e^{i(wy y + Phi)}, -a Im e^{i(wy y + Phi)}]``.

    Parameters
    ----------
    amps : ndarray (M,)
        Signed amplitudes of the components (grey levels).
    Phi : ndarray (M,)
        Phases of the components at the image centre, rad.

    Returns
    -------
    ndarray (2M, 2M)
    """
    ac, as_ = amps * np.cos(Phi), amps * np.sin(Phi)
    M = len(amps)
    R = np.zeros((2 * M, 2 * M))
    i = np.arange(M)
    R[i, i] = ac
    R[i, M + i] = -as_
    R[M + i, i] = -as_
    R[M + i, M + i] = -ac
    return R


def synthesis_factors(a0, amps, Phi, bases: Bases):
    """The model as a float32 matrix product ``left @ right_t``.

    ``cos(wx x + wy y + Phi) = Re[e^{i(wy y + Phi)} e^{i wx x}]``, and the mean level is one
    more rank-one term.

    Parameters
    ----------
    a0 : float
        Mean level (grey levels).
    amps : ndarray (M,)
        Signed amplitudes (grey levels).
    Phi : ndarray (M,)
        Phases of the components at the image centre, rad.
    bases : Bases
        The components' factors.

    Returns
    -------
    left : ndarray (H, 2M+1) float32
    right_t : ndarray (2M+1, W) float32
        ``left @ right_t`` is the model image (grey levels).
    """
    H, W = bases.row_cs.shape[0], bases.col_cs.shape[0]
    M2 = 2 * bases.M
    left = np.empty((H, M2 + 1), dtype=np.float32)
    left[:, :M2] = bases.row_cs @ phase_rotation(amps, Phi)
    left[:, M2] = a0
    right_t = np.empty((M2 + 1, W), dtype=np.float32)
    right_t[:M2] = bases.col_cs.T
    right_t[M2] = 1.0
    return left, right_t


def phase_bins(xs, ys, p, n: int) -> np.ndarray:
    """Lattice-phase bin of every pixel of a grid.

    ``i_k = floor(psi_k n / 2 pi) mod n`` for the two carrier phases. Each phase is the
    outer sum of a column and a row part, in turns as 32-bit fixed point: the unsigned sum
    wraps modulo one turn by itself, and its top ``log2 n`` bits are the bin. Each part is
    rounded to 2^-32 turn, so only a pixel within ~1e-9 bin of an edge can fall in the
    neighbour.

    Parameters
    ----------
    xs : ndarray (W,)
        Column coordinates, px.
    ys : ndarray (H,)
        Row coordinates, px.
    p : sequence of 4 or 6 floats
        ``(phi1, phi2, theta, kappa)`` (rad, rad, rad, rad/px) of a rigid lattice, or
        ``(phi1, phi2, k1x, k1y, k2x, k2y)`` (rad, rad, then rad/px) of an affine one.
    n : int
        Bins per phase, a power of two.

    Returns
    -------
    ndarray (H * W,) of intp
        Flat index ``i1 * n + i2`` per pixel, rows first (``intp``, which ``bincount`` and
        ``take`` use without a conversion of their own).
    """
    c, s = (math.cos(p[2]), math.sin(p[2])) if len(p) == 4 else (0.0, 0.0)
    bits = int(n).bit_length() - 1
    turns = 2.0**32 / (2 * math.pi)  # fixed-point units per radian

    def fixed(phase):  # rad -> uint32 turns (modulo one turn)
        return (np.rint(phase * turns).astype(np.int64) & 0xFFFFFFFF).astype(np.uint32)

    def bins(col_part, row_part):
        b = np.add.outer(fixed(row_part), fixed(col_part))
        b >>= 32 - bits
        return b

    if len(p) == 6:
        b1 = bins(p[2] * xs + p[0], p[3] * ys)
        b2 = bins(p[4] * xs + p[1], p[5] * ys)
    else:
        b1 = bins(p[3] * c * xs + p[0], p[3] * s * ys)
        b2 = bins(-p[3] * s * xs + p[1], p[3] * c * ys)
    b1 <<= bits
    b1 |= b2
    return b1.ravel().astype(np.intp)


#: Samples per axis of the lattice cell for cell averages (:func:`cell_trig`): exact for
#: trigonometric polynomials of degree below 32, and finer grids change the Hessian's
#: weighted averages (a smooth, non-polynomial weight) only at the 1e-7 level of sigma.
CELL_BINS = 32


@functools.lru_cache(maxsize=32)
def cell_trig(orders_key: bytes, n: int):
    """cos and sin of every component over an ``n`` x ``n`` grid of one lattice cell.

    Cached: a fit evaluates them at every iteration for the same orders.

    Parameters
    ----------
    orders_key : bytes
        The orders (M, 2) as ``int64`` bytes (hashable).
    n : int
        Samples per phase axis (bin centres ``2 pi (k + 1/2) / n``, rad).

    Returns
    -------
    C, S : ndarray (M, n*n)
        Read-only.
    """
    orders = np.frombuffer(orders_key, dtype=np.int64).reshape(-1, 2)
    t = 2 * np.pi * (np.arange(n) + 0.5) / n
    p1, p2 = np.meshgrid(t, t, indexing="ij")
    arg = (orders[:, 0, None, None] * p1 + orders[:, 1, None, None] * p2).reshape(len(orders), -1)
    C, S = np.cos(arg), np.sin(arg)
    C.setflags(write=False)
    S.setflags(write=False)
    return C, S


def model_minimum(a0, amps, orders) -> float:
    """A lower bound of the model over the lattice cell.

    Its minimum on the cell grid (spacing ``h = 2 pi / n`` in both phases) less the most a
    smooth function can dip between grid points: at the true minimum the gradient is
    zero, the nearest grid point is within ``h / sqrt(2)``, and the Hessian of ``a cos(n .
    psi)`` has norm ``|a| |n|^2``, so the dip is at most ``(h^2 / 4) sum |a| |n|^2``.

    Parameters
    ----------
    a0 : float
        Mean level (grey levels).
    amps : ndarray (M,)
        Signed amplitudes (grey levels).
    orders : ndarray (M, 2) of int
        Harmonic orders.

    Returns
    -------
    float
        Grey levels.
    """
    C, _ = cell_trig(np.asarray(orders, dtype=np.int64).tobytes(), CELL_BINS)
    h = 2 * math.pi / CELL_BINS
    curvature = float(np.sum(np.abs(amps) * np.sum(np.asarray(orders, float) ** 2, axis=1)))
    return a0 + float(np.min(amps @ C)) - 0.25 * h * h * curvature
