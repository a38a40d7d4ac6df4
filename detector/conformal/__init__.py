"""Conformal calibration of the detector's bounds (``docs/design.md`` §4).

The calibrators (:mod:`detector.conformal.calibrators`) are re-exported here;
:mod:`detector.conformal.calibrate` fits them for a checkpoint on held-out frames.
"""

from detector.conformal.calibrators import (
    AdaptiveConformal,
    BoxwiseCQR,
    Calibrator,
    CoordinateCQR,
    MondrianCQR,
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

__all__ = [
    "AdaptiveConformal",
    "BoxwiseCQR",
    "Calibrator",
    "CoordinateCQR",
    "MondrianCQR",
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
