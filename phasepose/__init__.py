"""phasepose: nanometre vision metrology of dot-lattice patterns by phase.

The public API (see ``conventions.md`` for units, frames and the pose definition)::

    pat = phasepose.PeriodicPattern(period_um=9.0)
    m = phasepose.measure(image, pat)
    m.x_um, m.y_um, m.theta_rad, m.sigma_x_um, ...
"""

from ._version import __version__
from .errors import DecodingError, MeasurementError, PatternNotFoundError
from .measure import measure
from .measurement import DecodingInfo, Measurement
from .patterns import MegarenaPattern, PeriodicPattern, load_pattern, save_pattern

__all__ = [
    "__version__",
    "MeasurementError",
    "PatternNotFoundError",
    "DecodingError",
    "measure",
    "Measurement",
    "DecodingInfo",
    "PeriodicPattern",
    "MegarenaPattern",
    "load_pattern",
    "save_pattern",
]
