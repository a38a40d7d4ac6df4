"""Where the sensors sit on the ego, and the transforms between frames (pure).

Frames (all right-handed, metres):

- world: z up, x along the road, y to the left (see ``mcff_gym.world.traffic``).
- ego: origin at the centre of the ego's footprint on the ground, x forward,
  y left, z up; the ego pose is ``(x, y, yaw)`` in the world, yaw
  counter-clockwise from the world's +x.
- LiDAR: KITTI's velodyne axes, x forward, y left, z up.
- camera: KITTI's, x right, y down, z forward (optical axis).

The defaults copy KITTI's recording car: the LiDAR on the roof at 1.73 m, the
camera 1.65 m above the ground and 0.27 m ahead of the LiDAR, looking forward
along the ego's x. Transforms are (4, 4) homogeneous matrices ``a_from_b``
mapping points in frame b to frame a.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from detector.errors import ConfigError

EGO_FROM_CAMERA_ROTATION = np.array(
    [
        [0.0, 0.0, 1.0],
        [-1.0, 0.0, 0.0],
        [0.0, -1.0, 0.0],
    ]
)
"""Columns: the camera's x (right), y (down), z (forward) axes in the ego frame."""


@dataclass(frozen=True)
class RigConfig:
    """Mounting positions of the sensors in the ego frame (metres)."""

    camera_position_m: tuple[float, float, float] = (0.27, 0.0, 1.65)
    """Camera centre (x forward, y left, z up); KITTI: 1.65 m high, 0.27 m ahead of the LiDAR."""
    lidar_position_m: tuple[float, float, float] = (0.0, 0.0, 1.73)
    """LiDAR centre; KITTI's HDL-64E sits on the roof at 1.73 m."""

    def __post_init__(self) -> None:
        for name in ("camera_position_m", "lidar_position_m"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (3,) or not np.all(np.isfinite(value)):
                raise ConfigError(f"RigConfig.{name} must be 3 finite numbers, got {value}")
            if value[2] <= 0:
                raise ConfigError(f"RigConfig.{name} height (z) must be > 0 m, got {value[2]}")
            object.__setattr__(self, name, tuple(float(v) for v in value))


def world_from_ego(pose: np.ndarray) -> np.ndarray:
    """(..., 3) ego poses ``(x, y, yaw)`` (metres, radians) -> (..., 4, 4) world_from_ego."""
    pose = np.asarray(pose, dtype=np.float64)
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    out = np.zeros((*pose.shape[:-1], 4, 4))
    out[..., 0, 0], out[..., 0, 1] = c, -s
    out[..., 1, 0], out[..., 1, 1] = s, c
    out[..., 2, 2] = 1.0
    out[..., 0, 3], out[..., 1, 3] = pose[..., 0], pose[..., 1]
    out[..., 3, 3] = 1.0
    return out


def ego_from_camera(rig: RigConfig) -> np.ndarray:
    """(4, 4) transform from the KITTI camera frame to the ego frame."""
    out = np.eye(4)
    out[:3, :3] = EGO_FROM_CAMERA_ROTATION
    out[:3, 3] = rig.camera_position_m
    return out


def ego_from_lidar(rig: RigConfig) -> np.ndarray:
    """(4, 4) transform from the LiDAR frame to the ego frame (same axes, shifted)."""
    out = np.eye(4)
    out[:3, 3] = rig.lidar_position_m
    return out


def camera_from_lidar(rig: RigConfig) -> np.ndarray:
    """(4, 4) transform from the LiDAR to the camera frame (KITTI's Tr_velo_to_cam)."""
    return rigid_inverse(ego_from_camera(rig)) @ ego_from_lidar(rig)


def world_from_camera(pose: np.ndarray, rig: RigConfig) -> np.ndarray:
    """(..., 3) ego poses -> (..., 4, 4) world_from_camera."""
    return world_from_ego(pose) @ ego_from_camera(rig)


def world_from_lidar(pose: np.ndarray, rig: RigConfig) -> np.ndarray:
    """(..., 3) ego poses -> (..., 4, 4) world_from_lidar."""
    return world_from_ego(pose) @ ego_from_lidar(rig)


def rigid_inverse(transform: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms, without a general matrix inverse."""
    transform = np.asarray(transform, dtype=np.float64)
    rotation_t = np.swapaxes(transform[..., :3, :3], -1, -2)
    out = np.zeros_like(transform)
    out[..., :3, :3] = rotation_t
    out[..., :3, 3] = -(rotation_t @ transform[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out
