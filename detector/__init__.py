"""MCFF detector: box geometry, KITTI metrics, conformal calibration and the model.

Pure ML on arrays and KITTI-layout files; it never imports pybullet,
highway-env or Gymnasium, so the same code runs on sandbox data and on a real
KITTI download.

The public API is importable from here. The containers, the error family and
the sensor-condition features are light; the detector itself
(``MCFFDetector``, ``DetectorConfig``) loads torch, so it is imported on first
use (``from detector import MCFFDetector``), not with the package.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from detector.condition import CONDITION_FEATURES, Condition, condition_features
from detector.errors import (
    CheckpointError,
    ConfigError,
    DataError,
    MCFFError,
    MissingCheckpointError,
    PolicyError,
)
from detector.frames import Calibration, Detections, Frame, FrameMeta, ObjectLabels

if TYPE_CHECKING:
    from detector.detect import DetectorConfig, MCFFDetector

__all__ = [
    "CONDITION_FEATURES",
    "Calibration",
    "CheckpointError",
    "Condition",
    "ConfigError",
    "DataError",
    "Detections",
    "DetectorConfig",
    "Frame",
    "FrameMeta",
    "MCFFDetector",
    "MCFFError",
    "MissingCheckpointError",
    "ObjectLabels",
    "PolicyError",
    "condition_features",
]
__version__ = "0.1.0"

_LAZY = {"MCFFDetector": "detector.detect", "DetectorConfig": "detector.detect"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'detector' has no attribute {name!r}")
