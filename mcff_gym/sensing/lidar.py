"""A spinning LiDAR on the ego's roof, cast against the scene's geometry.

Rays form a grid of ``beams`` elevations (ring 0 the highest, like KITTI's
HDL-64E: +2 to -24.8 degrees) by ``azimuth_steps`` azimuths spread evenly
over ``horizontal_fov_deg`` around the LiDAR's +x (from left to right, the
way a Velodyne sweeps). Every ray that hits something within ``range_m``
becomes a point; misses produce nothing.

Default field of view: the env only detects what the camera sees, so the
default LiDAR covers 90 degrees (just wider than the camera's 81.4) with 250
steps of 0.36 degrees: 64 x 250 = 16,000 rays, one pybullet batch, which keeps
the env's per-step cost within the speed target. ``LidarConfig.dense()`` is a
full 360-degree sweep for the sandbox.

Two casters see the same geometry (the ground and every vehicle's
``car_parts`` boxes) and give the same hits (tested ray for ray):
``"analytic"`` (the default) intersects the boxes in closed form
(``mcff_gym.sensing.raycast``), about 10x faster; ``"pybullet"`` asks the scene's
pybullet client with ``rayTestBatch``, the reference.

Intensity is synthetic: ``reflectivity(class) * |cos(incidence)| *
exp(-range_attenuation_per_m * r)`` in [0, 1], with one reflectivity for the
ground and one for vehicles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from itertools import chain
from operator import itemgetter
from typing import TYPE_CHECKING

import numpy as np
import pybullet

from detector.errors import ConfigError
from mcff_gym.sensing.raycast import (
    CASTERS,
    AzimuthIndex,
    azimuth_index,
    cast_rays,
    yaw_rotations,
)
from mcff_gym.sensing.rig import RigConfig, world_from_lidar
from mcff_gym.world.vehicle_shape import car_parts

if TYPE_CHECKING:
    from mcff_gym.world.scene import Scene
    from mcff_gym.world.traffic import TrafficState

RAY_BATCH_SIZE = int(getattr(pybullet, "MAX_RAY_INTERSECTION_BATCH_SIZE", 16384)) - 1
"""Rays per ``rayTestBatch`` call. pybullet rejects more than its cap (16384) and,
at exactly the cap, drops the last ray's result (pybullet 3.2.7), so chunks
stay one below it."""

_UID = itemgetter(0)
_FRACTION = itemgetter(2)
_NORMAL = itemgetter(4)


MAX_BEAMS = 256
"""Most rings a LidarConfig takes (the largest real scanners have 128)."""
MAX_AZIMUTH_STEPS = 8192
"""Most rays per ring a LidarConfig takes."""


@dataclass(frozen=True)
class LidarConfig:
    """Ray pattern, range and intensity model of the LiDAR."""

    beams: int = 64
    """Number of rings (elevations), in [1, MAX_BEAMS = 256] (real scanners have up to 128)."""
    elevation_max_deg: float = 2.0
    """Elevation of ring 0, in [-90, 90] degrees."""
    elevation_min_deg: float = -24.8
    """Elevation of the last ring, in [-90, elevation_max_deg]."""
    azimuth_steps: int = 250
    """Rays per ring, in [1, MAX_AZIMUTH_STEPS = 8192] (a 0.044 degree step over 360)."""
    horizontal_fov_deg: float = 90.0
    """Horizontal coverage, in (0, 360] degrees, centred on ``azimuth_center_deg``."""
    azimuth_center_deg: float = 0.0
    """Azimuth of the coverage's centre, counter-clockwise from the LiDAR's +x."""
    range_m: float = 80.0
    """Maximum range, > 0."""
    caster: str = CASTERS[0]
    """How rays are cast: ``"analytic"`` (slab tests) or ``"pybullet"`` (``rayTestBatch``)."""
    num_threads: int = 1
    """pybullet ``rayTestBatch`` threads: 1 single core (the env's default), 0 all cores."""
    ground_reflectivity: float = 0.3
    """Reflectivity of the road and ground, in [0, 1]."""
    vehicle_reflectivity: float = 0.7
    """Reflectivity of vehicle bodies, in [0, 1]."""
    range_attenuation_per_m: float = 0.01
    """Exponential intensity fall-off with range, >= 0 per metre."""

    def __post_init__(self) -> None:
        # Upper bounds: the ray arrays grow with beams x azimuth_steps, and a typo
        # (beams=10**6) would allocate gigabytes before failing with MemoryError.
        for name, low, high in (
            ("beams", 1, MAX_BEAMS),
            ("azimuth_steps", 1, MAX_AZIMUTH_STEPS),
            ("num_threads", 0, 1024),
        ):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, int | np.integer)
                or not low <= value <= high
            ):
                raise ConfigError(
                    f"LidarConfig.{name} must be an integer in [{low}, {high}], got {value!r}"
                )
            object.__setattr__(self, name, int(value))
        if not -90.0 <= self.elevation_max_deg <= 90.0:
            raise ConfigError(
                f"LidarConfig.elevation_max_deg must lie in [-90, 90], got {self.elevation_max_deg}"
            )
        if not -90.0 <= self.elevation_min_deg <= self.elevation_max_deg:
            raise ConfigError(
                "LidarConfig.elevation_min_deg must lie in "
                f"[-90, elevation_max_deg={self.elevation_max_deg}], got {self.elevation_min_deg}"
            )
        if self.caster not in CASTERS:
            raise ConfigError(f"LidarConfig.caster must be one of {CASTERS}, got {self.caster!r}")
        if not 0.0 < self.horizontal_fov_deg <= 360.0:
            raise ConfigError(
                "LidarConfig.horizontal_fov_deg must lie in (0, 360], "
                f"got {self.horizontal_fov_deg}"
            )
        if not math.isfinite(self.azimuth_center_deg):
            raise ConfigError(
                f"LidarConfig.azimuth_center_deg must be finite, got {self.azimuth_center_deg}"
            )
        if not (math.isfinite(self.range_m) and self.range_m > 0):
            raise ConfigError(f"LidarConfig.range_m must be finite and > 0, got {self.range_m}")
        for name in ("ground_reflectivity", "vehicle_reflectivity"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"LidarConfig.{name} must lie in [0, 1], got {value}")
        if not (math.isfinite(self.range_attenuation_per_m) and self.range_attenuation_per_m >= 0):
            raise ConfigError(
                "LidarConfig.range_attenuation_per_m must be finite and >= 0, "
                f"got {self.range_attenuation_per_m}"
            )

    @property
    def rays(self) -> int:
        """Rays per scan."""
        return self.beams * self.azimuth_steps

    @classmethod
    def dense(cls, **overrides: object) -> LidarConfig:
        """A full 360-degree HDL-64E-like sweep (64 x 1024 rays) for the sandbox."""
        values: dict[str, object] = {"horizontal_fov_deg": 360.0, "azimuth_steps": 1024}
        values.update(overrides)
        return cls(**values)  # type: ignore[arg-type]


@dataclass(frozen=True)
class LidarScan:
    """The returns of one sweep.

    ``points`` (N, 4) float32 ``x, y, z, intensity`` in the LiDAR frame (x
    forward, y left, z up; metres; intensity in [0, 1]); ``vehicle_id`` (N,)
    int32 the ``TrafficState.ids`` of the vehicle hit, -1 for the ground;
    ``beam`` (N,) int16 ring index (0 = highest elevation); ``world_from_lidar``
    (4, 4) the LiDAR pose of the sweep.
    """

    points: np.ndarray
    vehicle_id: np.ndarray
    beam: np.ndarray
    world_from_lidar: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


def ray_elevations_rad(config: LidarConfig) -> np.ndarray:
    """(beams,) elevation of each ring in radians, ring 0 first (highest)."""
    return np.radians(np.linspace(config.elevation_max_deg, config.elevation_min_deg, config.beams))


def ray_azimuths_rad(config: LidarConfig) -> np.ndarray:
    """(azimuth_steps,) azimuths in radians, left to right, centred in equal bins of the FOV."""
    fraction = 0.5 - (np.arange(config.azimuth_steps) + 0.5) / config.azimuth_steps
    return np.radians(config.azimuth_center_deg + config.horizontal_fov_deg * fraction)


def ray_directions(config: LidarConfig) -> np.ndarray:
    """(R, 3) unit ray directions in the LiDAR frame, ``R = beams * azimuth_steps``.

    Ray ``b * azimuth_steps + k`` belongs to ring ``b`` and azimuth ``k``.
    """
    elevation = ray_elevations_rad(config)[:, None]
    azimuth = ray_azimuths_rad(config)[None, :]
    cos_el = np.cos(elevation)
    out = np.stack(
        np.broadcast_arrays(cos_el * np.cos(azimuth), cos_el * np.sin(azimuth), np.sin(elevation)),
        axis=-1,
    )
    return out.reshape(-1, 3)


def ray_beams(config: LidarConfig) -> np.ndarray:
    """(R,) int16 ring index of every ray of ``ray_directions``."""
    return np.repeat(np.arange(config.beams, dtype=np.int16), config.azimuth_steps)


def synthetic_intensity(
    cos_incidence: np.ndarray, range_m: np.ndarray, reflectivity: np.ndarray, config: LidarConfig
) -> np.ndarray:
    """(N,) float32 intensity in [0, 1] from |cos incidence|, range (m) and reflectivity."""
    value = reflectivity * np.abs(cos_incidence) * np.exp(-config.range_attenuation_per_m * range_m)
    return np.clip(value, 0.0, 1.0).astype(np.float32)


class Lidar:
    """Casts the ray pattern from the ego's LiDAR into a ``Scene``.

    ``scan`` expects the scene already synced to the same ``TrafficState``.
    """

    def __init__(self, config: LidarConfig | None = None, rig: RigConfig | None = None) -> None:
        self.config = config if config is not None else LidarConfig()
        self.rig = rig if rig is not None else RigConfig()
        self.directions = ray_directions(self.config)
        self.beams = ray_beams(self.config)
        # The rays sorted by azimuth in the LiDAR's frame, once: a sweep turns
        # them by the ego's yaw only (the LiDAR sits level on the ego).
        self._azimuths: AzimuthIndex = azimuth_index(self.directions)

    def rays_world(self, ego_pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(world_from_lidar (4, 4), ray_from (R, 3), ray_to (R, 3))`` in world metres."""
        transform = world_from_lidar(ego_pose, self.rig)
        origin = transform[:3, 3]
        ray_to = origin + (self.config.range_m * self.directions) @ transform[:3, :3].T
        # pybullet reads a C-contiguous float64 array without a per-element copy.
        ray_from = np.ascontiguousarray(np.broadcast_to(origin, ray_to.shape))
        return transform, ray_from, ray_to

    def scan(self, scene: Scene, state: TrafficState, parts: np.ndarray | None = None) -> LidarScan:
        """One sweep from the ego pose of ``state`` (``scene`` synced to it for ``"pybullet"``).

        ``parts`` (N, P, 2, 3): ``car_parts`` of all the state's sizes (row 0
        the ego), if already at hand; the analytic caster computes them otherwise.
        """
        cfg = self.config
        pose = np.array([state.position_m[0, 0], state.position_m[0, 1], state.heading_rad[0]])
        if cfg.caster == "analytic":
            transform = world_from_lidar(pose, self.rig)
            vehicle_all, range_all, normals = self._cast_analytic(state, transform, parts)
        else:
            transform, ray_from, ray_to = self.rays_world(pose)
            vehicle_all, range_all, normals = self._cast_pybullet(scene, ray_from, ray_to)
        hit = np.flatnonzero(vehicle_all > -2)
        vehicle_id = vehicle_all[hit]
        range_m = range_all[hit]
        xyz = self.directions[hit] * range_m[:, None]

        is_vehicle = vehicle_id >= 0
        world_dirs_z = self.directions[hit] @ transform[2, :3]
        cos_incidence = world_dirs_z.copy()
        if is_vehicle.any():
            vehicle_dirs = self.directions[hit[is_vehicle]] @ transform[:3, :3].T
            cos_incidence[is_vehicle] = np.einsum("ij,ij->i", vehicle_dirs, normals)
        reflectivity = np.where(is_vehicle, cfg.vehicle_reflectivity, cfg.ground_reflectivity)
        intensity = synthetic_intensity(cos_incidence, range_m, reflectivity, cfg)
        points = np.empty((len(hit), 4), dtype=np.float32)
        points[:, :3] = xyz
        points[:, 3] = intensity
        return LidarScan(
            points=points,
            vehicle_id=vehicle_id,
            beam=self.beams[hit],
            world_from_lidar=transform,
        )

    def _cast_analytic(
        self, state: TrafficState, transform: np.ndarray, all_parts: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(vehicle (R,), range_m (R,), normals (V, 3))`` by closed-form casts.

        ``vehicle`` is a ``TrafficState.ids`` value, -1 for the ground, -2 for
        a miss; ``normals`` the world normals of the V vehicle hits, in ray order.
        """
        if all_parts is None:
            parts = car_parts(state.length_m[1:], state.width_m[1:], state.height_m[1:])
        else:
            parts = np.asarray(all_parts, dtype=np.float64)[1:]
        yaw = np.asarray(state.heading_rad[1:], dtype=np.float64)
        # The scene places each body at (x, y, 0) turned by its heading.
        centres = np.einsum("nij,npj->npi", yaw_rotations(yaw), parts[..., 0, :])
        centres[..., :2] += np.asarray(state.position_m[1:], dtype=np.float64)[:, None, :]
        hits = cast_rays(
            transform[:3, 3],
            self.directions @ transform[:3, :3].T,
            self.config.range_m,
            centres,
            parts[..., 1, :],
            yaw,
            index=replace(
                self._azimuths, yaw_rad=float(np.arctan2(transform[1, 0], transform[0, 0]))
            ),
        )
        others = np.asarray(state.ids[1:], dtype=np.int32)
        vehicle = np.where(
            hits.target >= 0, others[np.maximum(hits.target, 0)] if len(others) else -1, hits.target
        ).astype(np.int32)
        return vehicle, hits.distance_m, hits.normal[hits.target >= 0]

    def _cast_pybullet(
        self, scene: Scene, ray_from: np.ndarray, ray_to: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As ``_cast_analytic``, by pybullet's ``rayTestBatch`` on the synced scene."""
        cfg = self.config
        client = scene.client_id
        vehicle_parts, fraction_parts, normal_parts = [], [], []
        for start in range(0, len(ray_to), RAY_BATCH_SIZE):
            stop = start + RAY_BATCH_SIZE
            results = pybullet.rayTestBatch(
                ray_from[start:stop],
                ray_to[start:stop],
                numThreads=cfg.num_threads,
                physicsClientId=client,
            )
            count = len(results)
            # -2 marks a miss; -1 (not a vehicle) is the ground.
            uid = np.fromiter(map(_UID, results), dtype=np.int32, count=count)
            vehicle = np.where(uid >= 0, scene.vehicle_ids_of_bodies(uid), np.int32(-2))
            vehicle_parts.append(vehicle)
            fraction_parts.append(np.fromiter(map(_FRACTION, results), np.float64, count))
            # Only vehicle hits need pybullet's normals: the ground's is +z.
            on_vehicle = np.flatnonzero(vehicle >= 0)
            picked = map(_NORMAL, map(results.__getitem__, on_vehicle.tolist()))
            normal_parts.append(
                np.fromiter(chain.from_iterable(picked), np.float64, 3 * len(on_vehicle)).reshape(
                    -1, 3
                )
            )
        vehicle_all = np.concatenate(vehicle_parts)
        assert len(vehicle_all) == len(self.directions), "pybullet returned fewer results"
        range_all = np.concatenate(fraction_parts) * cfg.range_m
        return vehicle_all, range_all, np.concatenate(normal_parts)
