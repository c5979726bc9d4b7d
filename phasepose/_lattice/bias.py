"""The first-order bias of a lattice fit by image content it does not model.

A fit's fixed point moves, to first order, by ``H^-1 g``: ``g`` the gradient that the
unmodelled content adds (one pass of the fit, with its weights, mask and taper, over a
synthesis of that content) and ``H`` the fit's Hessian. Used to bound the bias of
harmonics that the pixel grid aliases onto the modelled ones (:mod:`phasepose._aliasing`).
"""

from __future__ import annotations

import numpy as np

from .hessian import (
    affine_design,
    cell_averages,
    hessians,
    phase_occupancy,
    pose_design,
    pose_gradient,
)
from .model import Grid, component_bases, edge_taper, model_minimum, synthesis_factors
from .passes import reduce_rows, residual_rows, tapered_rows

__all__ = ["unmodelled_bias"]


def unmodelled_bias(fit, xi, weights, taper_px, orders, amps) -> np.ndarray:
    """First-order bias of a fit's parameters by components it does not model.

    Parameters
    ----------
    fit : LatticeFit
        A converged fit, rigid or affine.
    xi : (numpy.ndarray, numpy.ndarray)
        Pixel coordinates of its columns and rows, px.
    weights : numpy.ndarray (H, W) of 0/1 (float32 or uint8), or None
        Its mask.
    taper_px : float or None
        Width of its edge taper, px (None: untapered).
    orders : numpy.ndarray (K, 2) of int
        Orders of the components left out, each at its tied phase ``n . phi`` and at its
        frequency ``n K`` (not wrapped: the pixel grid wraps it).
    amps : numpy.ndarray (K,)
        Their signed amplitudes, grey levels (in the fit's gauge).

    Returns
    -------
    numpy.ndarray (P,)
        The shift of ``(phi1, phi2, theta, kappa)`` (rad, rad, rad, rad/px), or of the
        affine parameters, that these components make.
    """
    fo = np.asarray(fit.orders)
    xs, ys = np.asarray(xi[0], float), np.asarray(xi[1], float)
    taper = None if taper_px is None else (edge_taper(xs.size, taper_px), edge_taper(ys.size, taper_px))
    grid = Grid(xs, ys, weights, taper)
    carriers = fit.carriers
    bases = component_bases(fo, fit.kappa, fit.theta, grid, carriers)
    Phi = fo @ fit.phi
    left, right_t = synthesis_factors(fit.a0, fit.amps, Phi, bases)
    orders = np.asarray(orders)
    lo, ro = synthesis_factors(0.0, np.asarray(amps, float), orders @ fit.phi,
                               component_bases(orders, fit.kappa, fit.theta, grid, carriers))
    image = left @ right_t + lo @ ro
    if weights is not None:
        image *= weights
    variance = fit.variance if fit.weighted else None
    Z, factor = residual_rows(image, weights, left, right_t, bases.columns32(), variance,
                              model_minimum(fit.a0, fit.amps, fo))
    S, Sx, Sy, _ = reduce_rows(tapered_rows(Z, grid, factor), Phi, bases, grid)
    omega = fo @ fit.carrier_matrix()
    G = pose_design(fo, omega, fit.kappa) if carriers is None else affine_design(fo)
    occupancy = phase_occupancy(grid, fit.kappa, fit.theta, fit.phi, carriers=carriers)
    cells = cell_averages(fit.a0, fit.amps, fo, variance, occupancy)
    return np.linalg.solve(hessians(fit.amps, G, grid.moments, cells)[0], pose_gradient(fit.amps, G, S, Sx, Sy))
