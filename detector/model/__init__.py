"""The MCFF network: camera and LiDAR Gaussian encoders, their product, the box decoder.

``MCFFNet`` and ``ModelConfig`` live in :mod:`detector.model.mcff_net` and are
re-exported here.
"""

from detector.model.mcff_net import MCFFNet, ModelConfig

__all__ = ["MCFFNet", "ModelConfig"]
