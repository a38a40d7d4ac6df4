"""Configuration of MCFFDrive-v0: one frozen, validated object built from ``gym.make`` kwargs.

``gym.make("MCFFDrive-v0", weather="fog", perception="blind")`` passes its
keyword arguments to ``DriveConfig(**kwargs)``: a misspelt key raises
``TypeError`` naming it, a bad value ``ValueError`` naming the field and its
allowed range. Nested configs (``reward``, ``camera``, ``lidar``, ``rig``,
``tracking``) also accept a plain dict of their fields.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field
from typing import Any

from detector.conformal.calibrators import CALIBRATION_KINDS
from detector.errors import ConfigError
from mcff_gym import PERCEPTION_MODES
from mcff_gym.reward import RewardConfig
from mcff_gym.sensing.camera import CameraConfig
from mcff_gym.sensing.degradation import (
    PRESET_NAMES,
    UNIFORM_MIX,
    DegradationConfig,
    SeveritySchedule,
    checked_mix_weights,
)
from mcff_gym.sensing.lidar import LidarConfig
from mcff_gym.sensing.rig import RigConfig
from mcff_gym.sensing.road_image import ROAD_RENDERERS
from mcff_gym.tracking import TrackerConfig
from mcff_gym.world.scene import SceneConfig
from mcff_gym.world.traffic import TrafficConfig

CALIBRATIONS: tuple[str, ...] = CALIBRATION_KINDS
"""The detector's bound sources (``detector.conformal.calibrators.CALIBRATION_KINDS``)."""
ACTION_TYPES: tuple[str, ...] = ("discrete", "continuous")


def _is_int(value: object) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_real(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


@dataclass(frozen=True)
class DriveConfig:
    """Everything an MCFFDrive-v0 episode depends on (defaults in brackets)."""

    # --- traffic (highway-env) ---
    lanes_count: int = 3
    """Lanes of the straight highway, in [1, 10]."""
    vehicles_count: int = 20
    """Other vehicles, in [0, 100]."""
    vehicles_density: float = 1.0
    """highway-env's density factor, > 0 (spacing scales with 1 / density)."""
    duration_s: float = 40.0
    """Episode length in seconds, > 0; the env truncates at ``time >= duration_s``."""
    simulation_frequency_hz: int = 5
    """Dynamics steps per second, a positive multiple of ``policy_frequency_hz``."""
    policy_frequency_hz: int = 1
    """Decisions (``step`` calls) per second, >= 1."""
    initial_lane_id: int | None = None
    """Lane the ego starts in (0 = leftmost), or None for a random one."""
    stalled_vehicles: int = 0
    """Broken-down cars standing in the road ahead at reset, in [0, 10], besides
    ``vehicles_count`` (``TrafficConfig.stalled_vehicles``: speed 0, each in a random lane)."""
    stalled_distance_m: tuple[float, float] = (100.0, 500.0)
    """Range of each stalled car's distance ahead of the ego at reset (m), 0 < lo <= hi <= 2000."""
    action_type: str = "discrete"
    """``"discrete"`` (highway-env's DiscreteMetaAction) or ``"continuous"`` (ContinuousAction)."""
    target_speeds_mps: tuple[float, ...] = (10.0, 15.0, 20.0, 25.0, 30.0)
    """Speeds FASTER / SLOWER step between (discrete actions; m/s, strictly increasing, in
    [0, 40]). Not highway-env's (20, 25, 30): from a floor of 20 m/s the ego cannot slow
    down for slower traffic and can only change lanes, into cars its forward sensors
    do not see; with (20, 25, 30) the cautious rule crashed in 5 of 20 clear oracle
    episodes, with this default in 1 (docs/agents.md)."""
    traffic_backend: str = "vector"
    """Who steps the traffic: ``"vector"`` (highway-env's IDM / MOBIL / MDPVehicle
    equations and parameters as numpy array operations over all vehicles,
    ``mcff_gym/world/vector_traffic.py``: equal to highway-env's step within 1e-12 m
    in 500 of 500 seeded episodes, about 11x faster; straight road only) or
    ``"highway-env"`` (its own Python vehicles, the reference)."""
    # --- weather ---
    weather: str = "clear"
    """A ``mcff_gym.sensing.degradation.PRESET_NAMES`` preset, or ``"mix"`` (one drawn per
    episode)."""
    weather_mix_weights: tuple[float, ...] = UNIFORM_MIX
    """Relative odds of each ``WEATHER_PRESETS`` entry (clear, fog, night, rain,
    camera_failure, lidar_dropout) under ``weather="mix"``: six finite numbers >= 0,
    not all 0; uniform by default. Training can oversample the degraded presets
    while evaluation keeps the uniform mix."""
    severity: float | None = None
    """Constant severity in [0, 1]; None draws one per episode, uniform in [0, 1]."""
    severity_schedule: SeveritySchedule | None = None
    """Severity over episode time (weather drifting); excludes ``severity``."""
    # --- perception ---
    perception: str = "mcff"
    """``"mcff"`` (the detector), ``"oracle"`` (ground truth, zero-width bounds) or
    ``"blind"`` (the detector, uncertainty features zeroed)."""
    detector_checkpoint: str = "default"
    """Checkpoint path, or ``"default"`` for the shipped one (unused by ``"oracle"``)."""
    detector_lidar: dict[str, Any] = field(default_factory=dict)
    """Fields of the detector's LiDAR stage (``LidarProposalConfig``) replacing the
    checkpoint's, e.g. ``{"near_clutter_points_1m": 0}`` to perceive as before
    2026-12-22, when the near-clutter test came in."""
    calibration: str = "boxwise"
    """The checkpoint's calibrator giving the bounds: one of ``CALIBRATIONS``."""
    detector_threads: int = 1
    """torch threads while detecting, >= 1 (1: one core per env, as vector envs want)."""
    online_calibration: bool = False
    """Re-scale the bounds every step with ACI updated from the simulator's ground truth."""
    aci_alpha: float = 0.1
    """ACI's target box miscoverage, in (0, 1)."""
    aci_gamma: float = 0.005
    """ACI's step size, > 0 (Gibbs & Candes 2021)."""
    aci_window: int = 500
    """Latest box scores ACI keeps as its score set, >= 1 (tracks drift)."""
    match_iou: float = 0.5
    """3D IoU at which a detection is matched to ground truth (coverage, ACI), in (0, 1]."""
    # --- observation ---
    max_objects: int = 10
    """K, the object slots of the observation, in [1, 100]."""
    include_raw_sensors: bool = False
    """Add ``"rgb"``, ``"lidar"`` and ``"lidar_count"`` to the observation."""
    tracking: TrackerConfig = field(default_factory=TrackerConfig)
    """Gates of the frame-to-frame association giving relative velocities."""
    # --- reward and cost ---
    reward: RewardConfig = field(default_factory=RewardConfig)
    """Reward weights (``mcff_gym.reward``)."""
    ttc_threshold_s: float = 2.0
    """Cost is 1 when the time-to-collision ahead is below this, seconds, > 0."""
    # --- sensors ---
    camera: CameraConfig = field(default_factory=CameraConfig)
    """The RGB camera (416 x 128 px, KITTI's field of view)."""
    lidar: LidarConfig = field(default_factory=LidarConfig)
    """The LiDAR (64 x 250 rays over 90 degrees)."""
    rig: RigConfig = field(default_factory=RigConfig)
    """Sensor mounting on the ego."""
    road_renderer: str = "analytic"
    """How the camera draws the road: ``"analytic"`` (closed form) or ``"tinyrenderer"``
    (``mcff_gym.world.scene.SceneConfig.road_renderer``; the pixels agree but for the odd
    sample on a marking's edge)."""

    def __post_init__(self) -> None:
        nested: dict[str, type] = {
            "reward": RewardConfig,
            "camera": CameraConfig,
            "lidar": LidarConfig,
            "rig": RigConfig,
            "tracking": TrackerConfig,
        }
        for name, kind in nested.items():
            value = getattr(self, name)
            if isinstance(value, dict):
                value = kind(**value)
                object.__setattr__(self, name, value)
            if not isinstance(value, kind):
                raise ConfigError(
                    f"DriveConfig.{name} must be a {kind.__name__} (or a dict of its fields), "
                    f"got {type(value).__name__}"
                )
        for name, low, high in (
            ("lanes_count", 1, 10),
            ("vehicles_count", 0, 100),
            ("max_objects", 1, 100),
            ("detector_threads", 1, 256),
            ("aci_window", 1, 10**7),
            ("policy_frequency_hz", 1, 100),
        ):
            value = getattr(self, name)
            if not (_is_int(value) and low <= value <= high):
                raise ConfigError(
                    f"DriveConfig.{name} must be an integer in [{low}, {high}], got {value!r}"
                )
        sim = self.simulation_frequency_hz
        if not (
            _is_int(sim) and sim >= self.policy_frequency_hz and sim % self.policy_frequency_hz == 0
        ):
            raise ConfigError(
                "DriveConfig.simulation_frequency_hz must be an integer multiple of "
                f"policy_frequency_hz={self.policy_frequency_hz}, got {sim!r}"
            )
        for name in ("vehicles_density", "duration_s", "ttc_threshold_s", "aci_gamma"):
            value = getattr(self, name)
            if not (_is_real(value) and math.isfinite(value) and value > 0):
                raise ConfigError(f"DriveConfig.{name} must be a finite number > 0, got {value!r}")
        if not (_is_real(self.aci_alpha) and 0.0 < self.aci_alpha < 1.0):
            raise ConfigError(f"DriveConfig.aci_alpha must lie in (0, 1), got {self.aci_alpha!r}")
        if not (_is_real(self.match_iou) and 0.0 < self.match_iou <= 1.0):
            raise ConfigError(f"DriveConfig.match_iou must lie in (0, 1], got {self.match_iou!r}")
        lane = self.initial_lane_id
        if lane is not None and not (_is_int(lane) and 0 <= lane < self.lanes_count):
            raise ConfigError(
                f"DriveConfig.initial_lane_id must be None or in [0, {self.lanes_count - 1}], "
                f"got {lane!r}"
            )
        for name, allowed in (
            ("action_type", ACTION_TYPES),
            ("weather", PRESET_NAMES),
            ("perception", PERCEPTION_MODES),
            ("calibration", CALIBRATIONS),
            ("road_renderer", ROAD_RENDERERS),
        ):
            value = getattr(self, name)
            if value not in allowed:
                raise ConfigError(
                    f"DriveConfig.{name} must be one of {list(allowed)}, got {value!r}"
                )
        object.__setattr__(
            self,
            "weather_mix_weights",
            checked_mix_weights(self.weather_mix_weights, self.weather, "DriveConfig"),
        )
        if self.severity is not None and not (
            _is_real(self.severity) and 0.0 <= self.severity <= 1.0
        ):
            raise ConfigError(
                f"DriveConfig.severity must be None or in [0, 1], got {self.severity!r}"
            )
        if self.severity_schedule is not None:
            if not isinstance(self.severity_schedule, SeveritySchedule):
                raise ConfigError(
                    "DriveConfig.severity_schedule must be a SeveritySchedule or None, "
                    f"got {type(self.severity_schedule).__name__}"
                )
            if self.severity is not None:
                raise ValueError("DriveConfig: give either severity or severity_schedule, not both")
        for name in ("online_calibration", "include_raw_sensors"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"DriveConfig.{name} must be a bool, got {getattr(self, name)!r}")
        if not isinstance(self.detector_checkpoint, str) or not self.detector_checkpoint:
            raise ConfigError(
                "DriveConfig.detector_checkpoint must be a non-empty path or 'default', "
                f"got {self.detector_checkpoint!r}"
            )
        self._check_detector_lidar()
        # Fails here, naming the traffic's field, rather than at the first reset;
        # TrafficConfig also gives the speeds and distances their canonical tuple form.
        traffic = self.traffic
        object.__setattr__(self, "target_speeds_mps", traffic.target_speeds_mps)
        object.__setattr__(self, "stalled_distance_m", traffic.stalled_distance_m)

    def _check_detector_lidar(self) -> None:
        # The numpy-only LiDAR stage: checked here without loading torch.
        from detector.proposals.lidar import LidarProposalConfig

        if not isinstance(self.detector_lidar, dict):
            raise ConfigError(
                "DriveConfig.detector_lidar must be a dict of LidarProposalConfig fields, "
                f"got {type(self.detector_lidar).__name__}"
            )
        known = {f.name for f in dataclasses.fields(LidarProposalConfig)}
        unknown = sorted(set(self.detector_lidar) - known)
        if unknown:
            raise ConfigError(
                f"DriveConfig.detector_lidar: {unknown} are not LidarProposalConfig fields"
            )
        try:
            dataclasses.replace(LidarProposalConfig(), **self.detector_lidar)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"DriveConfig.detector_lidar: {exc}") from exc
        object.__setattr__(self, "detector_lidar", dict(self.detector_lidar))

    @classmethod
    def from_kwargs(cls, **kwargs: Any) -> DriveConfig:
        """``DriveConfig(**kwargs)``, with the unknown keys named in a ``TypeError``."""
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(kwargs) - known)
        if unknown:
            raise TypeError(
                f"unknown MCFFDrive option(s) {unknown}; known options: {sorted(known)}"
            )
        return cls(**kwargs)

    @property
    def traffic(self) -> TrafficConfig:
        """The highway-env traffic these options describe."""
        return TrafficConfig(
            lanes_count=self.lanes_count,
            vehicles_count=self.vehicles_count,
            vehicles_density=float(self.vehicles_density),
            duration_s=float(self.duration_s),
            simulation_frequency_hz=self.simulation_frequency_hz,
            policy_frequency_hz=self.policy_frequency_hz,
            action_type=self.action_type,
            target_speeds_mps=self.target_speeds_mps,
            initial_lane_id=self.initial_lane_id,
            stalled_vehicles=self.stalled_vehicles,
            stalled_distance_m=self.stalled_distance_m,
            traffic_backend=self.traffic_backend,
        )

    @property
    def scene(self) -> SceneConfig:
        """The pybullet road for ``lanes_count`` lanes."""
        return SceneConfig(lanes_count=self.lanes_count, road_renderer=self.road_renderer)

    @property
    def max_episode_steps(self) -> int:
        """``ceil(duration_s * policy_frequency_hz)`` decisions per episode."""
        return int(math.ceil(self.duration_s * self.policy_frequency_hz - 1e-9))

    @property
    def max_lidar_points(self) -> int:
        """Rows of the raw ``"lidar"`` observation: one per ray (extra returns are dropped)."""
        return self.lidar.rays

    def degradation(self, severity: float) -> DegradationConfig:
        """The episode's degradation with a drawn ``severity`` (ignored under a schedule)."""
        if self.severity_schedule is not None:
            value = 0.0  # the schedule replaces the constant severity
        else:
            value = self.severity if self.severity is not None else severity
        return DegradationConfig(
            preset=self.weather,
            severity=float(value),
            schedule=self.severity_schedule,
            mix_weights=self.weather_mix_weights,
        )
