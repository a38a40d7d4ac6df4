"""MCFF detector: box geometry, KITTI metrics, conformal calibration and the model.

Pure ML on arrays and KITTI-layout files; it never imports pybullet,
highway-env or Gymnasium, so the same code runs on sandbox data and on a real
KITTI download.
"""

from detector.frames import Calibration, Detections, Frame, FrameMeta, ObjectLabels

__all__ = ["Calibration", "Detections", "Frame", "FrameMeta", "ObjectLabels"]
__version__ = "0.1.0"
