"""Conformal calibration of the detector's bounds (``docs/design.md`` §4).

The calibrators (:mod:`detector.conformal.calibrators`) are re-exported here;
:mod:`detector.conformal.calibrate` fits them for a checkpoint on held-out frames.

The certified clear range (:mod:`detector.conformal.clear_range`) bounds the
cars the detector misses; its calibrator and the object-level accounted share
are re-exported too.
"""

from detector.conformal.calibrators import (
    CALIBRATION_KINDS,
    AdaptiveConformal,
    BoxwiseCQR,
    Calibrator,
    CoordinateCQR,
    MondrianCQR,
    NormalizedCQR,
    NotFittedError,
    SmallCalibrationSetWarning,
    aci_error_bound,
    boxwise_scores,
    conformal_bounds,
    conformal_quantile,
    conformal_rank,
    cqr_scores,
    load_calibrator,
    min_calibration_size,
    nmi_bin_edges,
)
from detector.conformal.clear_range import (
    DEFAULT_EDGES,
    ClearRangeCalibrator,
    ClearRangeConfig,
    accounted_share,
)

__all__ = [
    "CALIBRATION_KINDS",
    "DEFAULT_EDGES",
    "ClearRangeCalibrator",
    "ClearRangeConfig",
    "accounted_share",
    "AdaptiveConformal",
    "BoxwiseCQR",
    "Calibrator",
    "CoordinateCQR",
    "MondrianCQR",
    "NormalizedCQR",
    "NotFittedError",
    "SmallCalibrationSetWarning",
    "aci_error_bound",
    "boxwise_scores",
    "conformal_bounds",
    "conformal_quantile",
    "conformal_rank",
    "cqr_scores",
    "load_calibrator",
    "min_calibration_size",
    "nmi_bin_edges",
]
