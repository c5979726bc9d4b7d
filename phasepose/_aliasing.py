"""Harmonics that a pixel grid aliases onto the modelled components of a lattice.

A pixel grid sees the frequency ``w`` of a harmonic only modulo ``2 pi`` rad/px. When the
period is close to a rational number of pixels along a pixel axis, orders far apart share
one sampled frequency: at 9 px per period orders 4 and 5 of an axis fall on each other's
conjugate, at 12 px orders 5 and 7, at 6 px order 5 on the fundamental's conjugate. The
model ties the phase of every component to the pose (``n . phi``); a component that
carries an aliased order's content with another phase (``m . phi``) makes the pose
wrong by far more than its noise (``docs/method.md``, "Commensurate periods").

Two remedies, both only where an alias lands within reach of a modelled component:

- :func:`aliased_harmonics`: a harmonic that shares its sampled frequency with an order
  of significant amplitude is left out of the model, with that order. Neither biases the
  fit then; they carry little of the position information.
- :func:`alias_covariance`: an alias that lands on a fundamental (or on a strong harmonic
  kept) cannot be told from it. The bias it makes is computed to first order from the
  fit's own gradient and Hessian, for the amplitude that an amplitude model predicts for
  it (:func:`amplitude_model`: square dots, the 1 px pixel box and a Gaussian blur, fitted
  to the measured harmonics), and :data:`SAFETY` times its magnitude is added to the
  covariance as a systematic term; a bound above :data:`MAX_BIAS_PERIODS` of a period is
  refused.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from ._errors import PatternNotFoundError
from ._lattice import unmodelled_bias, wrap_frequencies

__all__ = [
    "ALIAS_BINS",
    "ALIAS_ORDER",
    "FIRE_SHARE",
    "MAX_BIAS_PERIODS",
    "SAFETY",
    "alias_bias",
    "alias_bound",
    "alias_covariance",
    "alias_orders",
    "aliased_harmonics",
    "amplitude_model",
    "clean_amplitude_model",
    "commensurate",
    "harmonics_seen",
    "predicted_amplitudes",
    "with_alias_bound",
]

#: Highest order per axis whose alias is looked for. Order 14 of square dots of half the
#: period, under a Gaussian blur of 0.3 px or more, is below 1e-6 of the fundamental at 3
#: to 6 px per period and below 1e-3 at 9 to 12 px (the default optics blur 9 um lattices
#: by 0.27 px at 6 px per period, 0.55 px at 12); without any blur it reaches 1e-2, which
#: the bound does not count.
ALIAS_ORDER = 13
#: Aliases farther than this from a modelled component (in frequency bins of the fitted
#: field, ``2 pi / side`` rad/px) are not counted: there the component sums of the field
#: (tapered, or the ``1 / (pi bins)`` side lobes of an untapered field) separate them, as
#: at any period.
ALIAS_BINS = 2.0
#: Factor between the bias bound and the first-order bias of the predicted amplitude: the
#: amplitude model (a Gaussian blur fitted to the measured harmonics) is checked against
#: renders with the Gaussian and the Airy optics to within this factor
#: (``examples/benchmark_commensurate.py``).
SAFETY = 2.0
#: Largest bias bound, as a share of a period, that a measurement is returned with.
MAX_BIAS_PERIODS = 0.01
#: The systematic term is added only where its bound exceeds this share of the phases'
#: statistical standard uncertainty: below, it changes sigma by less than 0.5 %.
FIRE_SHARE = 0.1

# The amplitude model's grid: dot side over period, and the Gaussian blur (px).
_FILL = np.linspace(0.02, 0.98, 49)
_BLUR = np.linspace(0.0, 3.0, 61)


@functools.lru_cache(maxsize=1)
def alias_orders() -> np.ndarray:
    """Every order ``(n1, n2)`` with ``|n1|, |n2| <= ALIAS_ORDER``, one of each +- pair.

    Returns
    -------
    numpy.ndarray (K, 2) of int
        Read-only; (0, 0) left out.
    """
    r = np.arange(-ALIAS_ORDER, ALIAS_ORDER + 1)
    n1, n2 = np.meshgrid(r, r, indexing="ij")
    o = np.stack([n1.ravel(), n2.ravel()], axis=1)
    o = o[(o[:, 0] > 0) | ((o[:, 0] == 0) & (o[:, 1] > 0))]
    o.setflags(write=False)
    return o


def _gauge(orders: np.ndarray, amps: np.ndarray) -> np.ndarray:
    """Signs ``(-1)^(n . s)`` that put amplitudes in the bright-dot gauge (both fundamentals
    positive; ``s`` flags the axes whose fundamental is negative)."""
    flip = (np.asarray(amps[:2]) < 0).astype(int)
    return np.where((orders @ flip) % 2 == 1, -1.0, 1.0)


def _shape(orders, omega, fill, blur):
    """The model's amplitudes over its grid, for unit scale: ``(len(fill), len(blur), K)``."""
    n = np.asarray(orders, dtype=float)
    dot = (fill[:, None, None] * np.sinc(n[None, :, :] * fill[:, None, None])).prod(axis=2)  # (F, K)
    box = np.sinc(omega[:, 0] / (2 * np.pi)) * np.sinc(omega[:, 1] / (2 * np.pi))  # (K,)
    blur_t = np.exp(-0.5 * np.outer(blur**2, np.sum(omega**2, axis=1)))  # (B, K)
    return dot[:, None, :] * (box[None, :] * blur_t)[None, :, :]


def amplitude_model(orders, omega, amps, sigma: float = 0.0, targets=None) -> tuple[float, float, float]:
    """The amplitude model fitted to measured harmonic amplitudes.

    ``a_n = A s(n1) s(n2) sinc(w_x / 2) sinc(w_y / 2) exp(-b^2 |w|^2 / 2)``: square dots
    of side ``f`` periods (``s(k) = sin(pi k f) / (pi k)``, ``s(0) = f``), integrated over
    1 px pixels and blurred by a Gaussian of ``b`` px, ``w`` the order's camera-frame
    frequency (not wrapped). ``f`` and ``b`` on a grid (0.02, 0.05 px), ``A`` by least
    squares, the amplitudes in the bright-dot gauge. Where few orders are measured, many
    ``(f, b)`` fit them alike: of those whose sum of squares is within 25 % and ``(3
    sigma)^2`` per order of the least, the one that predicts the largest amplitudes at
    ``targets`` is taken (a bound, not a best guess).

    Parameters
    ----------
    orders : numpy.ndarray (M, 2) of int
        The measured orders, the fundamentals first.
    omega : numpy.ndarray (M, 2)
        Their frequencies, rad/px.
    amps : numpy.ndarray (M,)
        Their signed amplitudes (grey levels), in any gauge.
    sigma : float
        Their standard uncertainty, grey levels.
    targets : (numpy.ndarray (K, 2) of int, numpy.ndarray (K, 2)) or None
        Orders and frequencies (rad/px) whose predicted amplitudes are to be bounded;
        None: the least-squares model.

    Returns
    -------
    (float, float, float)
        ``A`` (grey levels), ``f`` (dimensionless) and ``b`` (px).
    """
    a = np.asarray(amps, float) * _gauge(np.asarray(orders), amps)
    P = _shape(orders, np.asarray(omega, float), _FILL, _BLUR)  # (F, B, M)
    pp = np.einsum("fbm,fbm->fb", P, P)
    pa = P @ a
    scale = np.divide(pa, pp, out=np.zeros_like(pa), where=pp > 0)
    loss = float(a @ a) - scale * pa
    best = float(np.min(loss))
    if targets is None or len(targets[0]) == 0:
        score = -loss
    else:
        T = _shape(targets[0], np.asarray(targets[1], float), _FILL, _BLUR)  # (F, B, K)
        score = np.abs(scale)[:, :, None] * np.abs(T)
        score = np.where(loss <= 1.25 * best + len(a) * (3.0 * sigma) ** 2, score.sum(axis=2), -np.inf)
    i, j = np.unravel_index(int(np.argmax(score)), score.shape)
    return float(scale[i, j]), float(_FILL[i]), float(_BLUR[j])


def predicted_amplitudes(params, orders, omega, gauge_amps) -> np.ndarray:
    """The amplitudes that :func:`amplitude_model`'s parameters predict for some orders.

    Parameters
    ----------
    params : (float, float, float)
        ``(A, f, b)`` of :func:`amplitude_model`.
    orders : numpy.ndarray (K, 2) of int
    omega : numpy.ndarray (K, 2)
        Their frequencies (not wrapped), rad/px.
    gauge_amps : numpy.ndarray
        Amplitudes of the fit (the fundamentals first), whose gauge the result takes.

    Returns
    -------
    numpy.ndarray (K,)
        Signed amplitudes, grey levels.
    """
    A, f, b = params
    s = _shape(orders, np.asarray(omega, float), np.array([f]), np.array([b]))[0, 0]
    return A * s * _gauge(np.asarray(orders), gauge_amps)


def _unmodelled(orders: np.ndarray) -> np.ndarray:
    """The :func:`alias_orders` that are not in ``orders`` (up to sign)."""
    ext = alias_orders()
    key = lambda o: o[:, 0] * 1000 + o[:, 1]
    modelled = np.concatenate([key(orders), key(-orders)])
    return ext[~np.isin(key(ext), modelled)]


def _near_pairs(w_a, w_b, bins_per_rad) -> np.ndarray:
    """Distance of every wrapped frequency of ``w_a`` to those of ``w_b`` or their
    conjugates, each axis scaled by ``bins_per_rad``: ``(len(w_a), len(w_b))``."""
    d = np.empty((len(w_a), len(w_b)))
    d[:] = np.inf
    for sign in (1.0, -1.0):
        v = wrap_frequencies(w_a[:, None, :] - sign * w_b[None, :, :])
        d = np.minimum(d, np.hypot(v[..., 0] * bins_per_rad[0], v[..., 1] * bins_per_rad[1]))
    return d


def _clean(orders, omega, min_sep: float, carriers) -> np.ndarray:
    """Which measured orders no order of less than twice theirs aliases onto, away from the
    Nyquist frequency (:func:`clean_amplitude_model`); the fundamentals always."""
    orders, omega = np.asarray(orders), np.asarray(omega, float)
    ext = alias_orders()
    d = _near_pairs(omega, ext @ np.asarray(carriers, float), (1.0, 1.0))  # (M, K)
    itself = np.all(orders[:, None, :] == ext[None], axis=2) | np.all(orders[:, None, :] == -ext[None], axis=2)
    comparable = np.hypot(*ext.T)[None, :] < 2 * np.hypot(*orders.T)[:, None]
    clean = ~np.any((d < min_sep) & comparable & ~itself, axis=1)
    clean &= np.hypot(*wrap_frequencies(2 * omega).T) >= min_sep
    clean[:2] = True
    return clean


def harmonics_seen(candidates, min_sep: float, carriers) -> bool:
    """Whether the measured amplitudes leave room for the square dots' harmonics.

    False where an order of 3 or more is measured clean of aliases (:func:`_clean`) and
    none such is significant (4 sigma and 1e-3 of the fundamentals): a cosine lattice, or
    a blur that leaves no harmonic, has none to alias, and the amplitude model (square
    dots) would invent them. True where one is, or where none can be measured clean (a
    grid so commensurate that every such order is aliased).

    Parameters
    ----------
    candidates : (orders, omega, amps, sigma)
        As for :func:`clean_amplitude_model`.
    min_sep : float
        Distance (rad/px) below which two wrapped frequencies are taken as one.
    carriers : numpy.ndarray (2, 2)
        The carrier vectors as rows, rad/px.

    Returns
    -------
    bool
    """
    orders, omega, amps, sigma = candidates
    orders, amps = np.asarray(orders), np.abs(np.asarray(amps, float))
    high = _clean(orders, omega, min_sep, carriers) & (np.max(np.abs(orders), axis=1) >= 3)
    if not np.any(high):
        return True
    return bool(np.any(high & (amps >= 4.0 * sigma) & (amps >= 1e-3 * float(np.max(amps[:2])))))


def clean_amplitude_model(candidates, min_sep: float, carriers, targets=None) -> tuple[float, float, float]:
    """:func:`amplitude_model` fitted to the measured orders that no comparable order aliases onto.

    An order's projection also measures every order that shares its sampled frequency; it
    is kept only where those are all of at least twice its order (``|m| >= 2 |n|``, whose
    amplitudes the dot's and the pixel's transfer make far smaller), and away from the
    Nyquist frequency (where its projection depends on its phase). The fundamentals are
    always kept.

    Parameters
    ----------
    candidates : (orders, omega, amps, sigma)
        Measured orders ((M, 2) of int, e.g. :data:`phasepose._pipeline.CANDIDATE_ORDERS`,
        the fundamentals first; the insignificant ones count too: their near-zero
        amplitudes tell the dot size), their frequencies ((M, 2), rad/px), their amplitudes
        by projection ((M,), grey levels) and the amplitudes' standard uncertainty (grey
        levels).
    min_sep : float
        Distance (rad/px) below which two wrapped frequencies are taken as one.
    carriers : numpy.ndarray (2, 2)
        The carrier vectors as rows, rad/px.
    targets : (numpy.ndarray (K, 2) of int, numpy.ndarray (K, 2)) or None
        As for :func:`amplitude_model`.

    Returns
    -------
    (float, float, float)
        As :func:`amplitude_model`.
    """
    orders, omega, amps, sigma = candidates
    clean = _clean(orders, omega, min_sep, carriers)
    orders, omega = np.asarray(orders), np.asarray(omega, float)
    return amplitude_model(orders[clean], omega[clean], np.asarray(amps)[clean], sigma, targets)


def aliased_harmonics(orders, omega, amps, sigma: float, min_sep: float, carriers, candidates) -> np.ndarray:
    """Which selected harmonics share their sampled frequency with another significant order.

    Parameters
    ----------
    orders : numpy.ndarray (M, 2) of int
        The harmonics selected so far, the fundamentals first.
    omega : numpy.ndarray (M, 2)
        Their frequencies, rad/px.
    amps : numpy.ndarray (M,)
        Their measured amplitudes (grey levels).
    sigma : float
        The amplitudes' standard uncertainty (grey levels).
    min_sep : float
        Distance below which two wrapped frequencies cannot be told apart, rad/px.
    carriers : numpy.ndarray (2, 2)
        The carrier vectors as rows, rad/px.
    candidates : (orders, omega, amps, sigma)
        Every candidate measured, for the amplitude model (:func:`clean_amplitude_model`).

    Returns
    -------
    numpy.ndarray (M,) of bool
        True for a harmonic (never a fundamental) to leave out (none where
        :func:`harmonics_seen` is False): on a commensurate grid (:func:`commensurate`
        of the crop), a harmonic within ``2 min_sep`` of a lower order selected or its
        conjugate; and one within ``min_sep`` of an order up to
        :data:`ALIAS_ORDER` not selected, whose predicted amplitude is significant (at least
        4 sigma and 1e-4 of the fundamentals), lies within ``min_sep`` of it. (The measured
        projection of such an order cannot tell: it is that of the harmonic it aliases onto.)
    """
    orders = np.asarray(orders)
    omega = np.asarray(omega, float)
    out = np.zeros(len(orders), bool)
    # on a commensurate grid, within a crop bin of a lower order (or its conjugate): the
    # fit's large-field Hessian, which takes the components as orthogonal, does not
    # converge to their joint optimum
    if commensurate(carriers, (round(np.pi / min_sep),) * 2):
        d = _near_pairs(omega, omega, (1.0, 1.0))
        lower = np.hypot(*orders.T)[None, :] < np.hypot(*orders.T)[:, None]
        out = np.any((d < 2 * min_sep) & lower, axis=1)
    ext = _unmodelled(orders)
    w_ext = ext @ np.asarray(carriers, float)
    close = _near_pairs(omega, w_ext, (1.0, 1.0)) < min_sep  # (M, K)
    close[:2] = False
    out[:2] = False
    if not (np.any(close) or np.any(out)) or not harmonics_seen(candidates, min_sep, carriers):
        return np.zeros(len(orders), bool)
    if np.any(close):
        cols = np.flatnonzero(close.any(axis=0))
        params = clean_amplitude_model(candidates, min_sep, carriers, (ext[cols], w_ext[cols]))
        a_ext = np.abs(predicted_amplitudes(params, ext[cols], w_ext[cols], amps))
        a_ref = float(np.max(np.abs(amps[:2])))
        big = (a_ext >= 4.0 * sigma) & (a_ext >= 1e-4 * a_ref)
        out |= np.any(close[:, cols] & big[None, :], axis=1)
    out[:2] = False
    return out


def commensurate(carriers, shape) -> bool:
    """Whether an order up to twice :data:`ALIAS_ORDER` lands within :data:`ALIAS_BINS` of
    zero frequency on the pixel grid: then orders ``n`` and ``n - d`` share a sampled
    frequency, and the pixel sums of lattice-periodic products are no longer their cell
    averages (which a weighted fit relies on).

    Parameters
    ----------
    carriers : numpy.ndarray (2, 2)
        The carrier vectors as rows, rad/px.
    shape : (int, int)
        Rows and columns of the fitted field, px.

    Returns
    -------
    bool
    """
    w = wrap_frequencies(_differences() @ np.asarray(carriers, float))
    bins = np.hypot(w[:, 0] * shape[1], w[:, 1] * shape[0]) / (2 * np.pi)
    return bool(np.min(bins) < ALIAS_BINS)


@functools.lru_cache(maxsize=1)
def _differences() -> np.ndarray:
    """Orders ``d`` with ``|d1|, |d2| <= 2 ALIAS_ORDER``, one of each +- pair, no (0, 0)."""
    r = np.arange(-2 * ALIAS_ORDER, 2 * ALIAS_ORDER + 1)
    d1, d2 = np.meshgrid(r, r, indexing="ij")
    d = np.stack([d1.ravel(), d2.ravel()], axis=1)
    return d[(d[:, 0] > 0) | ((d[:, 0] == 0) & (d[:, 1] > 0))]


def alias_bias(fit, xi, weights, taper_px, candidates, min_sep: float) -> np.ndarray:
    """First-order bias of a lattice fit's parameters by the orders it does not model.

    The orders up to :data:`ALIAS_ORDER` that the fit leaves out are synthesised at the
    amplitudes :func:`amplitude_model` predicts and at their tied phases ``n . phi``, over
    the fit's pixels; one pass of the fit (its weights, mask and taper) over them gives
    the gradient they add, and the fit's Hessian the step by which they move its fixed
    point. On the pixel grid that is each order at its sampled (aliased) frequency.

    Parameters
    ----------
    fit, xi, weights, taper_px
        As for :func:`phasepose._lattice.unmodelled_bias`: a converged fit (rigid or
        affine), its pixel coordinates (px), mask and edge taper (px).
    candidates : (orders, omega, amps, sigma)
        The crop's candidate amplitudes, for the amplitude model
        (:func:`clean_amplitude_model`), which bounds the orders within
        :data:`ALIAS_BINS` of a modelled component.
    min_sep : float
        The crop's half bin, rad/px.

    Returns
    -------
    numpy.ndarray (P,)
        The bias of ``(phi1, phi2, theta, kappa)`` (rad, rad, rad, rad/px), or of the affine
        parameters.
    """
    orders = np.asarray(fit.orders)
    K = fit.carrier_matrix()
    ext = _unmodelled(orders)
    w_ext = ext @ K
    xs, ys = xi
    near = np.min(_near_pairs(w_ext, orders @ K, (xs.size / (2 * np.pi), ys.size / (2 * np.pi))), axis=1) < ALIAS_BINS
    params = clean_amplitude_model(candidates, min_sep, K, (ext[near], w_ext[near]))
    a_ext = predicted_amplitudes(params, ext, w_ext, fit.amps)
    strong = np.abs(a_ext) >= 1e-6 * float(np.max(np.abs(fit.amps[:2])))
    return unmodelled_bias(fit, xi, weights, taper_px, ext[strong], a_ext[strong])


def alias_bound(fit, xi, weights, taper_px, candidates, min_sep: float) -> np.ndarray | None:
    """:data:`SAFETY` times the magnitude of :func:`alias_bias`, or None where that is below
    :data:`FIRE_SHARE` of both phases' standard uncertainties.

    Parameters
    ----------
    fit, xi, weights, taper_px, candidates, min_sep
        As for :func:`alias_bias`.

    Returns
    -------
    numpy.ndarray (P,) or None
        The bound of each parameter's bias (units of :func:`alias_bias`).
    """
    u = SAFETY * np.abs(alias_bias(fit, xi, weights, taper_px, candidates, min_sep))
    sig = np.sqrt(np.maximum(np.diag(fit.cov)[:2], 0.0))
    return u if np.any(u[:2] > FIRE_SHARE * sig) else None


def alias_covariance(fit, u) -> np.ndarray:
    """The systematic covariance term ``diag(u^2)`` of a bias bound ``u``.

    Parameters
    ----------
    fit : LatticeFit
    u : numpy.ndarray (P,)
        :func:`alias_bound`.

    Returns
    -------
    numpy.ndarray (P, P)

    Raises
    ------
    PatternNotFoundError
        The bound of a phase exceeds :data:`MAX_BIAS_PERIODS` of a period.
    """
    bound = float(np.max(u[:2])) / (2 * math.pi)
    if bound > MAX_BIAS_PERIODS:
        raise PatternNotFoundError(
            f"the lattice period ({2 * math.pi / fit.kappa:.4f} px) is commensurate with the pixel grid along "
            f"its axes: harmonics alias onto the carriers and may bias the position by up to {bound:.3f} "
            "period; rotate the target by a few milliradians or change the magnification")
    return np.diag(u**2)


def with_alias_bound(candidate_amplitudes):
    """A decorator of a whole-field fit ``fit_field(prep, crop, model, **options)`` for
    commensurate periods.

    ``candidate_amplitudes(crop)`` gives the crop's amplitudes of the candidate orders,
    ``(orders, omega, amps, sigma)``, for the amplitude model. Where the period is
    commensurate with the pixel grid (:func:`commensurate`) and the
    aliases the amplitude model predicts would bias the fit (:func:`alias_bound`): a fit
    weighted by a variance model is made again with uniform weights (the weights follow
    the lattice, and on a commensurate grid they couple aliased orders into the
    carriers), and what bias is left is bounded in the covariance
    (:func:`alias_covariance`). Elsewhere the fit is returned as it is.
    """

    def decorate(fit_field):
        @functools.wraps(fit_field)
        def fit_with_bound(prep, crop, model, **options):
            return _bounded(fit_field, candidate_amplitudes, prep, crop, model, options)

        return fit_with_bound

    return decorate


def _bounded(fit_field, candidate_amplitudes, prep, crop, model, options):
    """:func:`with_alias_bound`'s fit."""
    fit = fit_field(prep, crop, model, **options)
    if not (fit.converged and np.all(np.isfinite(fit.cov)) and commensurate(fit.carrier_matrix(),
                                                                             prep.img.shape)):
        return fit
    weights = options.get("weights")
    weights = prep.weights if weights is None else weights
    candidates = candidate_amplitudes(crop)
    if not harmonics_seen(candidates, np.pi / min(crop.shape), crop.fit.carrier_matrix()):
        return fit

    def bound(f):
        same = len(f.orders) == len(model.orders) and np.array_equal(f.orders, model.orders)
        return alias_bound(f, prep.xi, weights, None if model.complete and same else crop.taper_px, candidates,
                           np.pi / min(crop.shape))

    u = bound(fit)
    if u is not None and fit.weighted:
        # the weights follow the lattice: on a commensurate grid they carry aliased orders
        # into the carriers; uniform weights do not (only aliases onto a modelled component
        # bias them). The fit of the smaller bound is kept.
        uniform = fit_field(prep, crop, model, **{**options, "weighting": "uniform"})
        if uniform.converged and np.all(np.isfinite(uniform.cov)):
            u_uniform = bound(uniform)
            if u_uniform is None or np.max(u_uniform[:2]) < np.max(u[:2]):
                fit, u = uniform, u_uniform
    return fit if u is None else dataclasses.replace(fit, cov=fit.cov + alias_covariance(fit, u))
