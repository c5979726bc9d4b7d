"""The lattice model and its weighted least-squares fit (private).

Modules, each with one job:

- :mod:`.model`: the image model over a pixel grid (frequencies, plane-wave bases, synthesis);
- :mod:`.passes`: the passes over the pixels (projections of an image or a residual);
- :mod:`.noise`: the noise model (the residual's noise part, the variance model);
- :mod:`.hessian`: gradient, Hessian and covariance; :mod:`.newton`: Newton's terms;
- :mod:`.fit`: the iteration and :func:`fit_lattice`;
- :mod:`.binned`: the whole-field fit's start from a binned copy;
- :mod:`.affine`: the two-carrier (affine lattice) fit;
- :mod:`.bias`: the first-order bias of a fit by content it does not model.

The measurement stages use only the names listed here.
"""

from .affine import AffineCarrierFit, fit_affine_carriers
from .bias import unmodelled_bias
from .binned import aliases_apart, binned_start
from .fit import WEIGHTINGS, LatticeFit, carrier_snr, fit_lattice, sample_start
from .model import (
    Grid,
    alias_separations,
    component_bases,
    component_frequencies,
    edge_taper,
    mask_columns,
    phase_identifiable,
    synthesis_factors,
    wrap_frequencies,
)
from .newton import newton_step, residual_curvature
from .passes import component_sums, residual_rows

__all__ = [
    "WEIGHTINGS",
    "AffineCarrierFit",
    "Grid",
    "LatticeFit",
    "alias_separations",
    "aliases_apart",
    "binned_start",
    "carrier_snr",
    "component_bases",
    "component_frequencies",
    "component_sums",
    "edge_taper",
    "fit_affine_carriers",
    "fit_lattice",
    "mask_columns",
    "newton_step",
    "phase_identifiable",
    "residual_curvature",
    "residual_rows",
    "sample_start",
    "synthesis_factors",
    "unmodelled_bias",
    "wrap_frequencies",
]
