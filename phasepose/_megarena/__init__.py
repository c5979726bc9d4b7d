"""The Megarena absolute coded target (private): its layout (:mod:`.layout`), the reading of
its cells (:mod:`.cells`), the decoding of its code (:mod:`.decoding`) and the contrast of its
dots (:mod:`.polarity`); see ``docs/megarena.md``.

Other modules use only the names listed here.
"""

from .cells import (
    cell_frame,
    cell_indices,
    missing_dot_weights,
    read_cells,
    read_window,
)
from .decoding import (
    DEFAULT_MAX_P_WRONG,
    CellModel,
    Decoded,
    Posterior,
    code_evidence,
    decode_cells,
    soft_decode,
)
from .layout import check_depth, code_bits, dot_present, line_sequence, n_lines
from .polarity import (
    POLARITIES,
    check_polarity_option,
    choose_polarity,
    node_fit,
    node_phase,
    polarity_readings,
)

__all__ = [
    # layout facts (phasepose._patterns)
    "check_depth",
    "code_bits",
    "line_sequence",
    "n_lines",
    "dot_present",
    # reading the cells (phasepose._coded)
    "cell_frame",
    "cell_indices",
    "read_window",
    "read_cells",
    "missing_dot_weights",
    # decoding (phasepose._coded, phasepose._measure)
    "DEFAULT_MAX_P_WRONG",
    "Decoded",
    "decode_cells",
    "code_evidence",
    # the posterior itself (examples/benchmark_decoding.py's calibration)
    "CellModel",
    "Posterior",
    "soft_decode",
    # bright or dark dots (phasepose._patterns, phasepose._coded, phasepose._periodic)
    "POLARITIES",
    "check_polarity_option",
    "choose_polarity",
    "node_fit",
    "node_phase",
    "polarity_readings",
]
