"""The observation of MCFFDrive-v0: the ego's state and what the detector saw, how sure it was.

Ego frame: x forward, y left, z up (metres), origin at the ego's footprint
centre on the road. Every value is float32, finite and clipped into its Box.

``"ego"`` (6,): ``[speed / 40, sin heading, cos heading (relative to the road),
lane / max(1, lanes - 1), lateral offset from the lane centre / lane width,
time remaining fraction]``.

``"objects"`` (K, 14), nearest first (ego-frame centre distance), zeros in
invalid slots; columns ``OBJ_*``::

    OBJ_DX, OBJ_DY        box centre dx / 100, dy / 20
    OBJ_LENGTH, OBJ_WIDTH length / 10, width / 5
    OBJ_YAW_SIN/COS       yaw relative to the ego
    OBJ_HALF_X/Y/Z        calibrated bound half-widths per ego axis / 20: the mean over
                          corners of (upper - lower) / 2, rotated into the ego frame
                          (absolute values), capped at MAX_HALF_WIDTH_M
    OBJ_MAU               the box's mean interval width / 20
    OBJ_NMI               NMI clipped to [0, 1]
    OBJ_VX, OBJ_VY        relative velocity (mcff_gym.tracking) / 40
    OBJ_SCORE             detection score

``"mask"`` (K,): 1 for a valid slot. ``"scene"`` (3,): ``[mean MAU / 20,
mean NMI, detections / K]`` over all detections (not only the K shown).
With ``include_raw_sensors``: ``"rgb"`` (H, W, 3) uint8, ``"lidar"``
(max_points, 4) zero-padded LiDAR-frame points and ``"lidar_count"`` (the rows used).
Under ``perception="blind"`` the ``UNCERTAINTY_FEATURES`` and ``SCENE_UNCERTAINTY`` (``scene[0:2]``)
are 0, and so are ``"clear_range"`` and ``"sensor_condition"`` (``without_uncertainty``).

``"clear_range"`` (5,) in [0, 1]: per lane relative to the ego, in the order
``CLEAR_LANE_OFFSETS`` = left-left, left, ego, right, right-right (indices
``CLEAR_LL .. CLEAR_RR``), the certified clear range (docs/design.md §4.5) of
the lane's corridor, metres / ``CLEAR_RANGE_HORIZON_M`` (80 m): up to that
distance ahead of the camera no visible car in the corridor went un-held by
the detector, at level ``1 - alpha``. Lane -> corridor (:func:`lane_corridors`):
the lane's centre line at the ego (the point of it abeam of the ego, across
the road from the ego's footprint centre, which accounts for the ego's
lateral offset in its lane and its heading) is moved into the rectified
camera frame through the rig (the camera's mounting), and the corridor is
the band ``[e_j, e_{j+1})`` of ``Detections.corridor_edges_m`` holding its
camera ``x``. A lane that does not exist (beyond the road's edge) or whose
centre lies in no corridor gets 0 (nothing certified); so does every lane
when the detector gave no clear range (empty ``clear_range_m``: a checkpoint
without the clear-range calibration), the range being unknown. The oracle
reports every visible car exactly, so nothing is unreported: its clear range
is the horizon (1) in every lane that exists.

``"sensor_condition"`` (11,) in [0, 1]: the detector's sensor-condition
features (``detector.condition.CONDITION_FEATURES``, ``Detections.condition``),
each divided by ``condition_scales(config)`` and clipped::

    0-3   lidar_log1p_returns_{0_10,10_20,20_40,40_80}m   / log1p(LiDAR rays): 1 = a return per ray
    4     image_mean_luminance                            / 1 (luminance in [0, 1])
    5     image_rms_contrast                              / 0.5 (its largest value)
    6     image_laplacian_energy                          / 0.25 (clipped; see below)
    7, 8  lidar_ / rgb_proposals_confirmed                / 1 (shares in [0, 1])
    9, 10 log1p_rgb_ / log1p_lidar_proposals              / log1p(100) (clipped)

The Laplacian energy can reach 4 but stays under 0.1 on the simulated
camera (0.013 in fog to 0.092 at night, severity 1, with the oracle's
sensors), hence the scale 0.25 rather than 4. Zeros where the detector
measured nothing (empty ``condition``), under ``"blind"``, and for the
oracle, which reads no sensors (a documented constant, not a measurement).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from gymnasium import spaces

from detector.boxes.geometry import boxes_camera_to_lidar
from detector.condition import CONDITION_FEATURES
from detector.conformal.clear_range import ClearRangeConfig, corridor_index
from detector.frames import Calibration, Detections
from mcff_gym.sensing.rig import RigConfig, ego_from_camera, ego_from_lidar, rigid_inverse

if TYPE_CHECKING:
    from mcff_gym.drive_config import DriveConfig

(
    OBJ_DX,
    OBJ_DY,
    OBJ_LENGTH,
    OBJ_WIDTH,
    OBJ_YAW_SIN,
    OBJ_YAW_COS,
    OBJ_HALF_X,
    OBJ_HALF_Y,
    OBJ_HALF_Z,
    OBJ_MAU,
    OBJ_NMI,
    OBJ_VX,
    OBJ_VY,
    OBJ_SCORE,
) = range(14)
OBJECT_FEATURES = 14
UNCERTAINTY_FEATURES: tuple[int, ...] = (OBJ_HALF_X, OBJ_HALF_Y, OBJ_HALF_Z, OBJ_MAU, OBJ_NMI)
WIDTH_FEATURES: tuple[int, ...] = (OBJ_HALF_X, OBJ_HALF_Y, OBJ_HALF_Z, OBJ_MAU)
"""The uncertainty features that are widths (metres / ``MAX_HALF_WIDTH_M``)."""
SCENE_MAU, SCENE_NMI, SCENE_COUNT = range(3)
SCENE_UNCERTAINTY: tuple[int, ...] = (SCENE_MAU, SCENE_NMI)
"""The ``"scene"`` entries that ``perception="blind"`` zeroes."""
EGO_SPEED, EGO_HEADING_SIN, EGO_HEADING_COS, EGO_LANE, EGO_OFFSET, EGO_TIME_LEFT = range(6)
EGO_FEATURES = 6
SCENE_FEATURES = 3

MAX_HALF_WIDTH_M = 20.0
"""Half-widths and MAU are clipped here (infinite conformal bounds included)."""
MAX_SPEED_MPS = 40.0
"""Scale of speeds (highway-env's ``Vehicle.MAX_SPEED``)."""
DX_SCALE_M = 100.0
DY_SCALE_M = 20.0
LENGTH_SCALE_M = 10.0
WIDTH_SCALE_M = 5.0

CLEAR_LANE_OFFSETS: tuple[int, ...] = (2, 1, 0, -1, -2)
"""Lanes of ``"clear_range"``, counted from the ego's lane, positive to the left."""
CLEAR_LL, CLEAR_L, CLEAR_EGO, CLEAR_R, CLEAR_RR = range(5)
CLEAR_LANES = len(CLEAR_LANE_OFFSETS)
CLEAR_RANGE_HORIZON_M = float(ClearRangeConfig().horizon_m)
"""Scale of ``"clear_range"``: the clear-range calibrator's default horizon, metres."""
CONDITION_FEATURE_COUNT = len(CONDITION_FEATURES)
LAPLACIAN_SCALE = 0.25
"""Scale of the image Laplacian energy (see the module docstring)."""
MAX_PROPOSALS = 100
"""Proposal counts are scaled by ``log1p(MAX_PROPOSALS)``."""

_OBJECT_LOW = np.zeros(OBJECT_FEATURES, dtype=np.float32)
_OBJECT_LOW[[OBJ_DX, OBJ_DY, OBJ_YAW_SIN, OBJ_YAW_COS, OBJ_VX, OBJ_VY]] = -1.0
_EGO_LOW = np.array([-1.0, -1.0, -1.0, 0.0, -1.0, 0.0], dtype=np.float32)


@dataclass(frozen=True)
class EgoState:
    """The ego's own state (ground truth: the car knows its speed and lane).

    ``heading_rad`` relative to the road; ``lane_index`` 0 = leftmost;
    ``lateral_offset_m`` from the lane centre, positive to the left;
    ``time_remaining`` fraction of the episode left, in [0, 1].
    """

    speed_mps: float
    heading_rad: float
    lane_index: int
    lanes_count: int
    lateral_offset_m: float
    lane_width_m: float
    time_remaining: float


@dataclass(frozen=True)
class EgoDetections:
    """N detections in the ego frame (fresh arrays).

    ``centre_m`` (N, 3) box centres; ``size_m`` (N, 3) ``l, w, h``; ``yaw_rad``
    (N,) relative to the ego's x; ``half_width_m`` (N, 3) bound half-widths per
    ego axis; ``mau_m`` (N,); ``nmi`` (N,) raw; ``score`` (N,).
    """

    centre_m: np.ndarray
    size_m: np.ndarray
    yaw_rad: np.ndarray
    half_width_m: np.ndarray
    mau_m: np.ndarray
    nmi: np.ndarray
    score: np.ndarray

    def __len__(self) -> int:
        return len(self.score)

    @property
    def boxes(self) -> np.ndarray:
        """(N, 7) ego-frame boxes ``x, y, z (centre), l, w, h, yaw``."""
        return np.concatenate([self.centre_m, self.size_m, self.yaw_rad[:, None]], axis=1)


def boxes_camera_to_ego(boxes: np.ndarray, calib: Calibration, rig: RigConfig) -> np.ndarray:
    """(N, 7) camera boxes ``h, w, l, x, y, z, ry`` -> (N, 7) ego boxes ``x, y, z, l, w, h, yaw``.

    ``z`` is the box centre's height above the road; the LiDAR and the ego
    frames share their axes, so only the LiDAR's mounting offset is added.
    """
    lidar = boxes_camera_to_lidar(boxes, calib)
    lidar[:, :3] += ego_from_lidar(rig)[:3, 3]
    return lidar


def detections_in_ego(detections: Detections, calib: Calibration, rig: RigConfig) -> EgoDetections:
    """Camera-frame ``Detections`` -> ``EgoDetections`` (boxes, bound half-widths, MAU, NMI).

    The half-widths are the mean over the 8 corners of ``(upper - lower) / 2``
    per camera axis, rotated into the ego frame as ``|R| h`` (exact for the
    rig's axis permutation); infinite bounds become ``MAX_HALF_WIDTH_M``.
    """
    n = len(detections)
    boxes = boxes_camera_to_ego(detections.boxes, calib, rig)
    with np.errstate(invalid="ignore"):
        half_cam = (
            0.5 * (detections.upper - detections.lower).mean(axis=1) if n else np.zeros((0, 3))
        )
    half_cam = np.nan_to_num(half_cam, nan=MAX_HALF_WIDTH_M, posinf=MAX_HALF_WIDTH_M)
    ego_from_rect = ego_from_camera(rig)[:3, :3] @ calib.R0_rect.T
    half_ego = np.clip(half_cam, 0.0, MAX_HALF_WIDTH_M) @ np.abs(ego_from_rect).T
    mau = np.nan_to_num(detections.mau, nan=MAX_HALF_WIDTH_M, posinf=MAX_HALF_WIDTH_M)
    return EgoDetections(
        centre_m=boxes[:, :3].copy(),
        size_m=boxes[:, 3:6].copy(),
        yaw_rad=boxes[:, 6].copy(),
        half_width_m=half_ego.reshape(n, 3),
        mau_m=mau.copy(),
        nmi=detections.nmi.copy(),
        score=detections.score.copy(),
    )


def lane_centres_camera_x(ego: EgoState, calib: Calibration, rig: RigConfig) -> np.ndarray:
    """(5,) rectified-camera ``x`` (metres, right positive) of the ``CLEAR_LANE_OFFSETS`` lanes.

    A lane's point is its centre line abeam of the ego: ``d = j * lane_width -
    lateral_offset`` across the road from the ego's footprint centre (``j``
    lanes to the left), i.e. the ego-frame point ``(d sin h, d cos h, 0)`` for
    the ego's heading ``h`` relative to the road, moved into the camera frame
    through the rig and ``R0_rect``. Defined for lanes beyond the road too.
    """
    offsets = np.asarray(CLEAR_LANE_OFFSETS, dtype=np.float64)
    d = offsets * ego.lane_width_m - ego.lateral_offset_m  # (5,) metres, left positive
    h = ego.heading_rad
    ego_points = np.stack([d * np.sin(h), d * np.cos(h), np.zeros_like(d)], axis=1)  # (5, 3)
    camera_from_ego = rigid_inverse(ego_from_camera(rig))
    camera = ego_points @ camera_from_ego[:3, :3].T + camera_from_ego[:3, 3]
    rectified = camera @ calib.R0_rect.T
    return rectified[:, 0]


def lanes_exist(ego: EgoState) -> np.ndarray:
    """(5,) bool: whether each ``CLEAR_LANE_OFFSETS`` lane is on the road (0 = leftmost lane)."""
    index = ego.lane_index - np.asarray(CLEAR_LANE_OFFSETS)
    return (index >= 0) & (index < ego.lanes_count)


def lane_corridors(
    ego: EgoState, corridor_edges_m: np.ndarray, calib: Calibration, rig: RigConfig
) -> np.ndarray:
    """(5,) int64 corridor of each ``CLEAR_LANE_OFFSETS`` lane, -1 for none.

    The corridor ``j`` with ``e_j <= x < e_{j+1}`` for the lane centre's camera
    ``x`` (:func:`lane_centres_camera_x`); -1 for a lane off the road, a centre
    outside every corridor, or no edges (C = 0).
    """
    edges = np.asarray(corridor_edges_m, dtype=np.float64).reshape(-1)
    if len(edges) < 2:
        return np.full(CLEAR_LANES, -1, dtype=np.int64)
    corridor = corridor_index(lane_centres_camera_x(ego, calib, rig), tuple(edges.tolist()))
    return np.where(lanes_exist(ego), corridor, -1).astype(np.int64)


def lane_clear_range_m(
    detections: Detections,
    ego: EgoState,
    calib: Calibration,
    rig: RigConfig,
    *,
    oracle: bool = False,
) -> np.ndarray:
    """(5,) certified clear range per ``CLEAR_LANE_OFFSETS`` lane, metres (camera z).

    ``detections.clear_range_m[c]`` of the lane's corridor (:func:`lane_corridors`);
    0 where there is no lane or no corridor, and everywhere when the detector
    gave no clear range (unknown: nothing certified). ``oracle``: the oracle
    misses no visible car, so every lane on the road is clear to
    ``CLEAR_RANGE_HORIZON_M``.
    """
    if oracle:
        return np.where(lanes_exist(ego), CLEAR_RANGE_HORIZON_M, 0.0)
    ranges = np.nan_to_num(np.asarray(detections.clear_range_m, dtype=np.float64), nan=0.0)
    if len(ranges) == 0:
        return np.zeros(CLEAR_LANES)
    corridor = lane_corridors(ego, detections.corridor_edges_m, calib, rig)
    return np.where(corridor >= 0, ranges[np.maximum(corridor, 0)], 0.0)


def condition_scales(config: DriveConfig) -> np.ndarray:
    """(11,) divisors of the ``"sensor_condition"`` features (see the module docstring)."""
    bands = CONDITION_FEATURE_COUNT - 7
    proposals = np.log1p(MAX_PROPOSALS)
    return np.array(
        [np.log1p(config.lidar.rays)] * bands
        + [1.0, 0.5, LAPLACIAN_SCALE, 1.0, 1.0, proposals, proposals]
    )


def condition_observation(condition: np.ndarray | None, config: DriveConfig) -> np.ndarray:
    """(F,) raw condition features (``Detections.condition``) -> (11,) float32 in [0, 1].

    None or empty (not measured) gives zeros; another length than
    ``CONDITION_FEATURES`` (a detector with other range bands) raises ValueError.
    """
    values = np.zeros(0) if condition is None else np.asarray(condition, dtype=np.float64)
    values = values.reshape(-1)
    if len(values) == 0:
        return np.zeros(CONDITION_FEATURE_COUNT, dtype=np.float32)
    if len(values) != CONDITION_FEATURE_COUNT:
        raise ValueError(
            f"condition must have the {CONDITION_FEATURE_COUNT} features {CONDITION_FEATURES} "
            f"(or none), got {len(values)}"
        )
    scaled = np.nan_to_num(values / condition_scales(config), nan=0.0, posinf=1.0, neginf=0.0)
    return np.clip(scaled, 0.0, 1.0).astype(np.float32)


def observation_space(config: DriveConfig) -> spaces.Dict:
    """The ``spaces.Dict`` of ``build_observation`` for ``config`` (see the module docstring)."""
    k = config.max_objects
    entries: dict[str, spaces.Space] = {
        "ego": spaces.Box(_EGO_LOW, np.ones(EGO_FEATURES, dtype=np.float32), dtype=np.float32),
        "objects": spaces.Box(
            np.tile(_OBJECT_LOW, (k, 1)),
            np.ones((k, OBJECT_FEATURES), dtype=np.float32),
            dtype=np.float32,
        ),
        "mask": spaces.Box(0.0, 1.0, shape=(k,), dtype=np.float32),
        "scene": spaces.Box(0.0, 1.0, shape=(SCENE_FEATURES,), dtype=np.float32),
        "clear_range": spaces.Box(0.0, 1.0, shape=(CLEAR_LANES,), dtype=np.float32),
        "sensor_condition": spaces.Box(
            0.0, 1.0, shape=(CONDITION_FEATURE_COUNT,), dtype=np.float32
        ),
    }
    if config.include_raw_sensors:
        cam = config.camera
        limit = np.float32(config.lidar.range_m + 10.0)
        low = np.tile(
            np.array([-limit, -limit, -limit, 0.0], dtype=np.float32), (config.max_lidar_points, 1)
        )
        high = np.tile(
            np.array([limit, limit, limit, 1.0], dtype=np.float32), (config.max_lidar_points, 1)
        )
        entries["rgb"] = spaces.Box(0, 255, shape=(cam.height_px, cam.width_px, 3), dtype=np.uint8)
        entries["lidar"] = spaces.Box(low, high, dtype=np.float32)
        entries["lidar_count"] = spaces.Box(0, config.max_lidar_points, shape=(1,), dtype=np.int64)
    return spaces.Dict(entries)


def ego_features(ego: EgoState) -> np.ndarray:
    """(6,) float32 ``"ego"`` vector of an ``EgoState``, clipped into its Box."""
    values = np.array(
        [
            ego.speed_mps / MAX_SPEED_MPS,
            np.sin(ego.heading_rad),
            np.cos(ego.heading_rad),
            ego.lane_index / max(1, ego.lanes_count - 1),
            ego.lateral_offset_m / ego.lane_width_m,
            ego.time_remaining,
        ],
        dtype=np.float64,
    )
    return np.clip(np.nan_to_num(values), _EGO_LOW, 1.0).astype(np.float32)


def object_features(detections: EgoDetections, velocities_mps: np.ndarray) -> np.ndarray:
    """(N, 14) float32 feature rows of N detections (unsorted, unclipped scales applied)."""
    d = detections
    n = len(d)
    rows = np.zeros((n, OBJECT_FEATURES), dtype=np.float64)
    rows[:, OBJ_DX] = d.centre_m[:, 0] / DX_SCALE_M
    rows[:, OBJ_DY] = d.centre_m[:, 1] / DY_SCALE_M
    rows[:, OBJ_LENGTH] = d.size_m[:, 0] / LENGTH_SCALE_M
    rows[:, OBJ_WIDTH] = d.size_m[:, 1] / WIDTH_SCALE_M
    rows[:, OBJ_YAW_SIN] = np.sin(d.yaw_rad)
    rows[:, OBJ_YAW_COS] = np.cos(d.yaw_rad)
    rows[:, [OBJ_HALF_X, OBJ_HALF_Y, OBJ_HALF_Z]] = d.half_width_m / MAX_HALF_WIDTH_M
    rows[:, OBJ_MAU] = d.mau_m / MAX_HALF_WIDTH_M
    rows[:, OBJ_NMI] = d.nmi
    velocities = np.asarray(velocities_mps, dtype=np.float64).reshape(n, 2)
    rows[:, [OBJ_VX, OBJ_VY]] = velocities / MAX_SPEED_MPS
    rows[:, OBJ_SCORE] = d.score
    return np.clip(np.nan_to_num(rows), _OBJECT_LOW, 1.0).astype(np.float32)


def build_observation(
    ego: EgoState,
    detections: EgoDetections,
    velocities_mps: np.ndarray,
    config: DriveConfig,
    rgb: np.ndarray | None = None,
    points: np.ndarray | None = None,
    *,
    clear_range_m: np.ndarray | None = None,
    condition: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """One observation dict (fresh arrays) for ``observation_space(config)``.

    ``velocities_mps`` (N, 2) relative velocities of the N detections; ``rgb``
    (H, W, 3) uint8 and ``points`` (M, 4) LiDAR-frame points are required
    when ``config.include_raw_sensors``. ``clear_range_m`` (5,) metres per
    ``CLEAR_LANE_OFFSETS`` lane (:func:`lane_clear_range_m`) and ``condition``
    (F,) the raw ``Detections.condition``; None gives zeros (nothing certified,
    nothing measured).
    """
    k = config.max_objects
    n = len(detections)
    rows = object_features(detections, velocities_mps)
    order = np.argsort(np.linalg.norm(detections.centre_m[:, :2], axis=1), kind="stable")[:k]
    objects = np.zeros((k, OBJECT_FEATURES), dtype=np.float32)
    objects[: len(order)] = rows[order]
    mask = np.zeros(k, dtype=np.float32)
    mask[: len(order)] = 1.0
    if n:
        scene = np.array(
            [
                float(np.mean(np.minimum(detections.mau_m, MAX_HALF_WIDTH_M))) / MAX_HALF_WIDTH_M,
                float(np.mean(np.clip(detections.nmi, 0.0, 1.0))),
                min(n, k) / k,
            ]
        )
    else:
        scene = np.zeros(SCENE_FEATURES)
    scene = np.clip(np.nan_to_num(scene), 0.0, 1.0).astype(np.float32)
    clear = np.zeros(CLEAR_LANES) if clear_range_m is None else np.asarray(clear_range_m)
    clear = clear.astype(np.float64).reshape(CLEAR_LANES) / CLEAR_RANGE_HORIZON_M
    obs = {
        "ego": ego_features(ego),
        "objects": objects,
        "mask": mask,
        "scene": scene,
        "clear_range": np.clip(np.nan_to_num(clear), 0.0, 1.0).astype(np.float32),
        "sensor_condition": condition_observation(condition, config),
    }
    if config.perception == "blind":
        obs = without_uncertainty(obs)
    if config.include_raw_sensors:
        if rgb is None or points is None:
            raise ValueError("include_raw_sensors needs rgb and points")
        max_points = config.max_lidar_points
        limit = np.float32(config.lidar.range_m + 10.0)
        cloud = np.zeros((max_points, 4), dtype=np.float32)
        used = min(len(points), max_points)
        cloud[:used] = np.asarray(points, dtype=np.float32)[:used]
        cloud[:, :3] = np.clip(cloud[:, :3], -limit, limit)
        cloud[:, 3] = np.clip(cloud[:, 3], 0.0, 1.0)
        obs["rgb"] = np.array(rgb, dtype=np.uint8, copy=True)
        obs["lidar"] = cloud
        obs["lidar_count"] = np.array([used], dtype=np.int64)
    return obs


BLIND_ZEROED_KEYS: tuple[str, ...] = ("clear_range", "sensor_condition")
"""Whole entries that ``perception="blind"`` zeroes (when the observation has them)."""


def without_uncertainty(observation: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The observation as ``perception="blind"`` sees it: a copy with the
    ``UNCERTAINTY_FEATURES``, ``SCENE_UNCERTAINTY`` and ``BLIND_ZEROED_KEYS`` zeroed.

    Unbatched (``objects`` (K, 14), ``scene`` (3,)) or batched (``(B, K, 14)``,
    ``(B, 3)``); the other entries are shared with ``observation``, not copied.
    An observation without the ``BLIND_ZEROED_KEYS`` (an older layout) is fine.
    """
    objects = np.array(observation["objects"], copy=True)
    scene = np.array(observation["scene"], copy=True)
    objects[..., list(UNCERTAINTY_FEATURES)] = 0.0
    scene[..., list(SCENE_UNCERTAINTY)] = 0.0
    zeroed = {
        key: np.zeros_like(observation[key]) for key in BLIND_ZEROED_KEYS if key in observation
    }
    return {**observation, "objects": objects, "scene": scene, **zeroed}
