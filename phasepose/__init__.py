"""phasepose: nanometre vision metrology of dot-lattice patterns by phase.

The public API (units, frames and the pose are defined in docs/conventions.md)::

    pat = phasepose.PeriodicPattern(period_um=9.0)      # or load_pattern("pattern.json")
    m = phasepose.measure(image, pat)
    m.x_um, m.y_um, m.theta_rad, m.sigma_x_um, ...

    res = phasepose.measure_stack("stack.tif", pat, output="poses.csv")
    phasepose.noise_report(res.table).std_l_nm          # precision figures, nm and urad

    # several targets in one view, and one in the frame of the other (docs/targets.md)
    res = phasepose.measure_stack("stack.tif", targets=[phasepose.Target("ref", pat, roi=(0, 512, 0, 512)),
                                                        phasepose.Target("stage", pat, roi=(0, 512, 512, 1024))])
    phasepose.noise_report(phasepose.relative_poses(res.table, reference="ref")).std_l_nm

Lengths are micrometres (``_um``), angles radians (``_rad``). Every name listed in
``phasepose.__all__`` is public; the modules whose names start with ``_`` are not.
"""

from ._version import __version__
from ._errors import DecodingError, MeasurementError, PatternNotFoundError
from ._measure import measure
from ._calibration import CameraCalibration
from ._calibrate import calibrate
from ._measurement import DecodingInfo, FieldModel, Measurement
from ._patterns import MegarenaPattern, PeriodicPattern, load_pattern, save_pattern
from ._precision import (
    CRLB,
    AllanDeviation,
    DriftFit,
    NoiseReport,
    RepeatabilityGroup,
    allan_deviation,
    average_frames,
    crlb,
    distances_to_mean,
    linear_drift,
    noise_report,
    orientation_precision,
    plot_noise,
    position_precision,
    repeatability,
)
from ._output import read_poses
from ._readers import (
    ArrayFrames,
    ConcatenatedFrames,
    FrameReadError,
    FrameSource,
    ImageFiles,
    NumpyFrames,
    TiffStack,
    UnreadableFile,
    VideoFrames,
    open_frames,
)
from ._stack import ClusterLostError, StackResult, measure_stack, unwrap_poses
from ._targets import Target, load_targets
from ._relative import relative_poses

__all__ = [
    "__version__",
    "MeasurementError",
    "PatternNotFoundError",
    "DecodingError",
    "measure",
    "Measurement",
    "CameraCalibration",
    "calibrate",
    "DecodingInfo",
    "FieldModel",
    "PeriodicPattern",
    "MegarenaPattern",
    "load_pattern",
    "save_pattern",
    "measure_stack",
    "StackResult",
    "Target",
    "load_targets",
    "relative_poses",
    "ClusterLostError",
    "unwrap_poses",
    "open_frames",
    "FrameSource",
    "FrameReadError",
    "TiffStack",
    "ImageFiles",
    "NumpyFrames",
    "UnreadableFile",
    "VideoFrames",
    "ArrayFrames",
    "ConcatenatedFrames",
    "read_poses",
    "crlb",
    "CRLB",
    "position_precision",
    "orientation_precision",
    "distances_to_mean",
    "average_frames",
    "linear_drift",
    "DriftFit",
    "allan_deviation",
    "AllanDeviation",
    "repeatability",
    "RepeatabilityGroup",
    "noise_report",
    "NoiseReport",
    "plot_noise",
]
