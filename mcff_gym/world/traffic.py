"""Highway traffic from highway-env, stated in the project's world frame.

highway-env supplies everything that moves: the straight multi-lane road
(``RoadNetwork.straight_road_network``), the other vehicles (its IDM
longitudinal / MOBIL lane-change ``IDMVehicle``), the ego's dynamics and its
action types (``DiscreteMetaAction`` by default, ``ContinuousAction`` as an
option). This module only seeds it, draws every vehicle's size and colour,
and converts its state.

World frame: right-handed, z up, x along the road, y to the LEFT, yaw
counter-clockwise from +x. highway-env's own frame has y pointing to the
right of the driving direction (screen coordinates), so ``y = -y_highway``
and ``yaw = -heading_highway``; its lane 0 is the leftmost lane, centred at
y = 0, and lane ``k`` is centred at ``y = -k * LANE_WIDTH_M``. For the
continuous action the steering sign is flipped too, so that a positive
steering command turns left (counter-clockwise) in the world frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike

from detector.errors import ConfigError

LANE_WIDTH_M = 4.0
"""Lane width of highway-env's straight road (``StraightLane.DEFAULT_WIDTH``; a test
checks they agree). Written out so that the scene and the sensors, which need only
this module's types, do not import highway-env (over a second)."""

_ACTION_TYPES = {"discrete": "DiscreteMetaAction", "continuous": "ContinuousAction"}
TRAFFIC_BACKENDS = ("highway-env", "vector")
"""``TrafficConfig.traffic_backend`` values: highway-env's own step, or
``mcff_gym.world.vector_traffic``."""
MAX_TARGET_SPEED_MPS = 40.0
"""Upper bound of ``TrafficConfig.target_speeds_mps``: ``mcff_gym.observation``'s speed scale."""

CAR_COLORS_RGB = np.array(
    [
        [0.92, 0.92, 0.92],  # white
        [0.70, 0.71, 0.73],  # silver
        [0.38, 0.39, 0.41],  # grey
        [0.08, 0.08, 0.09],  # black
        [0.65, 0.08, 0.08],  # red
        [0.10, 0.22, 0.55],  # blue
        [0.12, 0.35, 0.20],  # green
        [0.85, 0.70, 0.15],  # yellow
    ]
)
"""Base paints a vehicle's colour is drawn from (then jittered)."""


def lane_center_y_m(lane_index: int | np.ndarray) -> np.ndarray:
    """World y (metres) of the centre line of highway-env lane ``lane_index`` (0 = leftmost)."""
    return -LANE_WIDTH_M * np.asarray(lane_index, dtype=np.float64)


def _check_range(name: str, value: tuple[float, float], upper: float) -> tuple[float, float]:
    low, high = (float(v) for v in value)
    if not (0.0 < low <= high <= upper):
        raise ConfigError(
            f"TrafficConfig.{name} must be (lo, hi) with 0 < lo <= hi <= {upper}, got {value}"
        )
    return low, high


MAX_LANES = 10
"""Most lanes a TrafficConfig takes."""
MAX_VEHICLES = 200
"""Most other vehicles a TrafficConfig takes (each is simulated and drawn every step)."""
MAX_STALLED = 10
"""Most stalled cars a TrafficConfig takes."""
MAX_STALLED_DISTANCE_M = 2000.0
"""Upper bound of ``TrafficConfig.stalled_distance_m``."""
STALLED_CLEAR_BEHIND_M = 80.0
"""Free lane a stalled car gets behind it at reset (m): an IDMVehicle at the lanes'
30 m/s speed limit braking at highway-env's ``ACC_MAX`` (6 m/s^2) stops within 75 m,
so none starts too close to stop (the others do not check collisions among
themselves and would drive through it)."""
STALLED_CLEAR_AHEAD_M = 10.0
"""Free lane a stalled car gets ahead of it at reset (m), so that it overlaps no car."""


@dataclass(frozen=True)
class TrafficConfig:
    """Traffic on a straight highway.

    The defaults are highway-env's ``highway-fast-v0`` (3 lanes, 20 vehicles, a
    5 Hz simulation, one decision per second, 30 s episodes, collision checks
    for the ego only), so that the environment's speed target
    compares like with like. Vehicle sizes default to the spread of KITTI's
    cars (mean l, w, h about 3.9, 1.6, 1.5 m).
    """

    lanes_count: int = 3
    """Number of lanes, in [1, MAX_LANES = 10]."""
    vehicles_count: int = 20
    """Number of other vehicles, in [0, MAX_VEHICLES = 200]."""
    vehicles_density: float = 1.0
    """highway-env's density factor (> 0): spacing between vehicles scales with 1 / density."""
    duration_s: float = 30.0
    """Episode length in seconds (> 0); the env truncates when ``time_s >= duration_s``."""
    simulation_frequency_hz: int = 5
    """Dynamics steps per second; a positive multiple of ``policy_frequency_hz``."""
    policy_frequency_hz: int = 1
    """Decisions (``step`` calls) per second, >= 1."""
    action_type: str = "discrete"
    """``"discrete"`` (highway-env's meta-actions) or ``"continuous"`` (acceleration, steering)."""
    target_speeds_mps: tuple[float, ...] = (20.0, 25.0, 30.0)
    """Speeds FASTER / SLOWER step between under discrete actions (m/s), strictly
    increasing, in [0, 40]: highway-env's ``MDPVehicle.DEFAULT_TARGET_SPEEDS``, whose
    floor of 20 m/s leaves the ego no way to slow down for slower traffic but a
    lane change. 40 m/s is the observation's speed scale."""
    vehicle_length_m: tuple[float, float] = (3.5, 4.8)
    """Range of each vehicle's uniform length draw, (0, 5] m (highway-env spaces cars for 5 m)."""
    vehicle_width_m: tuple[float, float] = (1.55, 1.9)
    """Range of each vehicle's width, (0, 3] m."""
    vehicle_height_m: tuple[float, float] = (1.4, 1.75)
    """Range of each vehicle's height, (0, 4] m."""
    ego_spacing: float = 1.5
    """highway-env's ratio of the ego's spacing to the vehicle ahead (> 0)."""
    initial_lane_id: int | None = None
    """Lane the ego starts in (0 = leftmost), or ``None`` for a random lane."""
    others_check_collisions: bool = False
    """Whether other vehicles check collisions among themselves (highway-fast-v0: no)."""
    color_jitter: float = 0.05
    """Uniform jitter in [0, 0.5] added to each channel of a vehicle's base paint."""
    stalled_vehicles: int = 0
    """Broken-down cars standing in the road ahead of the ego at reset, in [0,
    MAX_STALLED = 10], besides the ``vehicles_count`` others: highway-env ``Vehicle`` s
    at speed 0 that never act; the others' IDM brakes behind them and MOBIL passes
    them. Each gets a lane drawn uniformly and a distance ahead of the ego drawn from
    ``stalled_distance_m`` (see :func:`stalled_placements`)."""
    stalled_distance_m: tuple[float, float] = (100.0, 500.0)
    """Range of each stalled car's distance ahead of the ego along the road at reset (m),
    ``0 < lo <= hi <= 2000``, before it is pushed on to a free stretch of its lane."""
    traffic_backend: str = "highway-env"
    """Who steps the traffic after highway-env's reset: ``"highway-env"`` (its own
    per-vehicle Python) or ``"vector"`` (the same models as numpy array operations,
    ``mcff_gym.world.vector_traffic``; its docstring lists where the two differ)."""

    def __post_init__(self) -> None:
        for name, low, high in (
            ("lanes_count", 1, MAX_LANES),
            ("vehicles_count", 0, MAX_VEHICLES),
            ("policy_frequency_hz", 1, 100),
            ("stalled_vehicles", 0, MAX_STALLED),
        ):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, int | np.integer)
                or not low <= value <= high
            ):
                raise ConfigError(
                    f"TrafficConfig.{name} must be an integer in [{low}, {high}], got {value!r}"
                )
        sim = self.simulation_frequency_hz
        if (
            isinstance(sim, bool)
            or not isinstance(sim, int | np.integer)
            or sim < self.policy_frequency_hz
            or sim % self.policy_frequency_hz
        ):
            raise ConfigError(
                "TrafficConfig.simulation_frequency_hz must be an integer multiple of "
                f"policy_frequency_hz={self.policy_frequency_hz}, got {sim!r}"
            )
        for name in ("vehicles_density", "duration_s", "ego_spacing"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"TrafficConfig.{name} must be finite and > 0, got {value}")
        if self.action_type not in _ACTION_TYPES:
            raise ConfigError(
                f"TrafficConfig.action_type must be one of {sorted(_ACTION_TYPES)}, "
                f"got {self.action_type!r}"
            )
        try:
            speeds = tuple(float(v) for v in self.target_speeds_mps)
        except (TypeError, ValueError):
            speeds = ()
        if not (
            speeds
            and all(math.isfinite(v) and 0.0 <= v <= MAX_TARGET_SPEED_MPS for v in speeds)
            and all(a < b for a, b in zip(speeds, speeds[1:], strict=False))
        ):
            raise ConfigError(
                "TrafficConfig.target_speeds_mps must be strictly increasing speeds in "
                f"[0, {MAX_TARGET_SPEED_MPS}] m/s, got {self.target_speeds_mps!r}"
            )
        object.__setattr__(self, "target_speeds_mps", speeds)
        for name, upper in (
            ("vehicle_length_m", 5.0),
            ("vehicle_width_m", 3.0),
            ("vehicle_height_m", 4.0),
        ):
            object.__setattr__(self, name, _check_range(name, getattr(self, name), upper))
        object.__setattr__(
            self,
            "stalled_distance_m",
            _check_range("stalled_distance_m", self.stalled_distance_m, MAX_STALLED_DISTANCE_M),
        )
        lane = self.initial_lane_id
        if lane is not None and (
            isinstance(lane, bool)
            or not isinstance(lane, int | np.integer)
            or not 0 <= lane < self.lanes_count
        ):
            raise ConfigError(
                f"TrafficConfig.initial_lane_id must be None or in [0, {self.lanes_count - 1}], "
                f"got {lane!r}"
            )
        if not 0.0 <= self.color_jitter <= 0.5:
            raise ConfigError(
                f"TrafficConfig.color_jitter must lie in [0, 0.5], got {self.color_jitter}"
            )
        if self.traffic_backend not in TRAFFIC_BACKENDS:
            raise ConfigError(
                f"TrafficConfig.traffic_backend must be one of {list(TRAFFIC_BACKENDS)}, "
                f"got {self.traffic_backend!r}"
            )


def stalled_placements(
    lane_of: np.ndarray,
    s_of: np.ndarray,
    s_ego: float,
    lanes_count: int,
    count: int,
    distance_m: tuple[float, float],
    rng: np.random.Generator,
) -> list[tuple[int, float]]:
    """Where ``count`` stalled cars stand at reset: ``(lane, s)`` each, in draw order.

    ``lane_of`` / ``s_of`` (N,): the lane index and longitudinal coordinate (m,
    along the straight road) of every vehicle on the road, the ego included.
    Each car draws a lane uniformly and a distance ahead of the ego from
    ``distance_m``; while a vehicle (or a stalled car placed before it) of that
    lane lies less than ``STALLED_CLEAR_BEHIND_M`` behind or
    ``STALLED_CLEAR_AHEAD_M`` ahead of it, it moves on to ``STALLED_CLEAR_BEHIND_M``
    past that vehicle, so that every car placed has a free stretch and the
    search ends. Two draws per car, from ``rng`` only.
    """
    positions = [float(v) for v in np.asarray(s_of, dtype=np.float64)]
    occupied = list(zip((int(k) for k in lane_of), positions, strict=True))
    out: list[tuple[int, float]] = []
    for _ in range(count):
        lane = int(rng.integers(lanes_count))
        s = float(s_ego + rng.uniform(*distance_m))
        # Each push passes at least one more vehicle, so len(occupied) pushes suffice.
        for _ in range(len(occupied) + 1):
            # v + behind > s, not v > s - behind: the test must fail for the s it just
            # set, max(blocking) + behind, whatever the rounding.
            blocking = [
                v
                for k, v in occupied
                if k == lane and v + STALLED_CLEAR_BEHIND_M > s and v < s + STALLED_CLEAR_AHEAD_M
            ]
            if not blocking:
                break
            s = max(blocking) + STALLED_CLEAR_BEHIND_M
        else:
            raise RuntimeError(f"stalled_placements: no free stretch found in lane {lane}")
        occupied.append((lane, s))
        out.append((lane, s))
    return out


@dataclass(frozen=True)
class TrafficState:
    """Every vehicle at one instant, in the world frame (row 0 is the ego).

    ``ids`` (N,) int64, stable within an episode (the ego is 0); ``position_m``
    (N, 2) footprint centre ``x, y``; ``heading_rad`` (N,) yaw in [-pi, pi);
    ``speed_mps`` (N,); ``length_m``, ``width_m``, ``height_m`` (N,) the tight
    box of the car shape (``mcff_gym.world.vehicle_shape``); ``color_rgb`` (N, 3) in
    [0, 1]; ``lane_index`` (N,) highway-env lane (0 = leftmost, centred at
    y = 0); ``crashed`` / ``on_road`` the ego's flags; ``time_s`` since reset.
    """

    ids: np.ndarray
    position_m: np.ndarray
    heading_rad: np.ndarray
    speed_mps: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    height_m: np.ndarray
    color_rgb: np.ndarray
    lane_index: np.ndarray
    crashed: bool
    time_s: float
    on_road: bool = True

    def __len__(self) -> int:
        return len(self.ids)

    @classmethod
    def placed(
        cls,
        poses: ArrayLike,
        sizes: ArrayLike,
        ids: ArrayLike | None = None,
        colors: ArrayLike | None = None,
        speeds_mps: ArrayLike | None = None,
    ) -> TrafficState:
        """A hand-placed, motionless scene (ego first), e.g. to render a chosen layout.

        ``poses`` (N, 3) world ``x, y`` (m) and yaw (rad); ``sizes`` (N, 3)
        ``length, width, height`` (m); ``ids`` default ``0 .. N-1``; ``colors``
        (N, 3) in [0, 1], default mid grey; ``speeds_mps`` default 0; lane 0.
        """
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        sizes = np.asarray(sizes, dtype=np.float64).reshape(-1, 3)
        n = len(poses)
        if len(sizes) != n:
            raise ValueError(f"TrafficState.placed: {n} poses but {len(sizes)} sizes")
        if np.any(sizes <= 0.0):
            raise ValueError("TrafficState.placed: sizes must be positive")
        return cls(
            ids=np.arange(n, dtype=np.int64) if ids is None else np.asarray(ids, dtype=np.int64),
            position_m=poses[:, :2].copy(),
            heading_rad=poses[:, 2].copy(),
            speed_mps=np.zeros(n) if speeds_mps is None else np.asarray(speeds_mps, dtype=float),
            length_m=sizes[:, 0].copy(),
            width_m=sizes[:, 1].copy(),
            height_m=sizes[:, 2].copy(),
            color_rgb=np.full((n, 3), 0.5) if colors is None else np.asarray(colors, dtype=float),
            lane_index=np.zeros(n, dtype=np.int64),
            crashed=False,
            time_s=0.0,
        )

    @property
    def ego_pose(self) -> np.ndarray:
        """(3,) the ego's ``x, y, yaw`` (metres, radians)."""
        return np.array([self.position_m[0, 0], self.position_m[0, 1], self.heading_rad[0]])


@dataclass
class _Extras:
    """What this module adds to a highway-env vehicle."""

    vehicle: Any  # keeps the object alive, so that its id() cannot be reused
    vehicle_id: int
    height_m: float
    color_rgb: np.ndarray


class Traffic:
    """highway-env traffic behind a small interface.

    >>> traffic = Traffic(TrafficConfig())
    >>> state = traffic.reset(np.random.default_rng(0))
    >>> state = traffic.step(1)  # IDLE
    """

    def __init__(self, config: TrafficConfig | None = None) -> None:
        from highway_env.envs.highway_env import HighwayEnv, HighwayEnvFast

        self.config = config if config is not None else TrafficConfig()
        env_class = HighwayEnv if self.config.others_check_collisions else HighwayEnvFast
        # highway-env resets itself inside __init__ (unseeded); reset() reseeds it.
        self._env = env_class(config=self._highway_config())
        self._rng: np.random.Generator | None = None
        self._extras: dict[int, _Extras] = {}
        self._next_id = 0
        self._vector: Any = None  # the VectorTraffic of this episode, when that backend steps

    def _highway_config(self) -> dict[str, Any]:
        cfg = self.config
        return {
            # highway-env only computes its observation on reset here (step skips
            # it); Kinematics works with both ego classes.
            "observation": {"type": "Kinematics", "vehicles_count": 1},
            "action": {"type": _ACTION_TYPES[cfg.action_type]}
            | (
                {"target_speeds": list(cfg.target_speeds_mps)}
                if cfg.action_type == "discrete"
                else {}
            ),
            "lanes_count": cfg.lanes_count,
            "vehicles_count": cfg.vehicles_count,
            "vehicles_density": cfg.vehicles_density,
            "duration": cfg.duration_s,
            "simulation_frequency": cfg.simulation_frequency_hz,
            "policy_frequency": cfg.policy_frequency_hz,
            "ego_spacing": cfg.ego_spacing,
            "initial_lane_id": cfg.initial_lane_id,
        }

    @property
    def action_space(self) -> spaces.Space:
        """highway-env's action space: ``Discrete(5)`` or ``Box(-1, 1, (2,))``."""
        return self._env.action_space

    @property
    def action_type(self) -> Any:
        """highway-env's action type (``DiscreteMetaAction`` or ``ContinuousAction``): the
        index -> name map and, for meta-actions, the ``target_speeds`` (m/s) the ego steps along."""
        return self._env.action_type

    @property
    def action_labels(self) -> dict[int, str] | None:
        """Meta-action names by index (discrete), ``None`` for continuous actions."""
        actions = getattr(self._env.action_type, "actions", None)
        return dict(actions) if actions is not None else None

    def reset(self, rng: np.random.Generator) -> TrafficState:
        """Start an episode; everything random is drawn from ``rng``."""
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"Traffic.reset needs a numpy Generator, got {type(rng).__name__}")
        self._rng = rng
        self._reset_highway_env(int(rng.integers(0, 2**63 - 1)))
        self._extras = {}
        self._next_id = 0
        state = self._state()
        if self.config.traffic_backend == "vector":
            from mcff_gym.world.vector_traffic import VectorTraffic

            self._vector = VectorTraffic.from_highway_env(
                self._env, state.ids, state.height_m, state.color_rgb
            )
            return TrafficState(**self._vector.state())
        return state

    def _reset_highway_env(self, seed: int) -> None:
        """``AbstractEnv.reset`` minus the observation and info it would compute and we
        discard (a pandas frame, about 20 ms a reset): the same seeding and scene.

        Neither draws from the env's generator (the Kinematics observation is sorted,
        and the info's action is sampled from the action space's own generator).
        """
        env = self._env
        gym.Env.reset(env, seed=seed)
        env.update_metadata()
        env.define_spaces()  # first, to set the controlled vehicle class
        env.time = env.steps = 0
        env.done = False
        env._reset()
        if env.road is not None:
            env.road.neighbour_vehicles_connected_lanes = env.config[
                "neighbour_vehicles_connected_lanes"
            ]
        env.define_spaces()  # again, to link the action type to the new vehicles
        if self.config.stalled_vehicles:
            self._add_stalled()

    def _add_stalled(self) -> None:
        """Append ``stalled_vehicles`` motionless highway-env ``Vehicle`` s to the road."""
        from highway_env.vehicle.kinematics import Vehicle

        assert self._rng is not None
        road = self._env.road
        ego = self._env.vehicle
        start, end, _ = ego.lane_index
        lanes = road.network.graph[start][end]  # the one straight road's lanes
        lane_of = np.array([v.lane_index[2] for v in road.vehicles])
        s_of = np.array(
            [
                lanes[k].local_coordinates(v.position)[0]
                for k, v in zip(lane_of, road.vehicles, strict=True)
            ]
        )
        s_ego = float(s_of[road.vehicles.index(ego)])
        cfg = self.config
        for lane_id, s in stalled_placements(
            lane_of,
            s_of,
            s_ego,
            len(lanes),
            cfg.stalled_vehicles,
            cfg.stalled_distance_m,
            self._rng,
        ):
            lane = lanes[lane_id]
            vehicle = Vehicle(road, lane.position(s, 0.0), lane.heading_at(s), 0.0)
            # As highway-env's HighwayEnvFast sets it for every vehicle it does not control.
            vehicle.check_collisions = cfg.others_check_collisions
            road.vehicles.append(vehicle)

    def step(self, action: Any) -> TrafficState:
        """Apply one decision and advance ``1 / policy_frequency_hz`` seconds."""
        if self._rng is None:
            raise RuntimeError("Traffic.step called before reset")
        space = self.action_space
        if isinstance(space, spaces.Box):
            action = np.asarray(action, dtype=np.float32)
            if not space.contains(action):
                raise ValueError(f"action must lie in {space}, got {action}")
            if action.shape[-1] == 2:
                # [acceleration, steering]: world yaw is minus highway-env's heading.
                action = action * np.array([1.0, -1.0], dtype=np.float32)
        elif not space.contains(action):
            raise ValueError(f"action must lie in {space}, got {action!r}")
        if self._vector is not None:
            return TrafficState(**self._vector.step(action))
        env = self._env
        # AbstractEnv.step minus the observation, reward and info it would compute
        # and the env discards: the same dynamics and timing.
        env.time += 1 / env.config["policy_frequency"]
        env._simulate(action)
        return self._state()

    def close(self) -> None:
        """Release highway-env's resources (idempotent)."""
        self._env.close()

    def _extras_of(self, vehicle: Any) -> _Extras:
        extras = self._extras.get(id(vehicle))
        if extras is None:
            extras = self._new_vehicle(vehicle)
            self._extras[id(vehicle)] = extras
        return extras

    def _new_vehicle(self, vehicle: Any) -> _Extras:
        cfg = self.config
        rng = self._rng
        assert rng is not None
        length = float(rng.uniform(*cfg.vehicle_length_m))
        width = float(rng.uniform(*cfg.vehicle_width_m))
        height = float(rng.uniform(*cfg.vehicle_height_m))
        paint = CAR_COLORS_RGB[rng.integers(len(CAR_COLORS_RGB))]
        color = np.clip(paint + rng.uniform(-cfg.color_jitter, cfg.color_jitter, 3), 0.0, 1.0)
        # Instance attributes shadow the class constants that highway-env's
        # collision polygons, IDM gaps and bicycle model read.
        vehicle.LENGTH = length
        vehicle.WIDTH = width
        vehicle.diagonal = math.hypot(length, width)
        extras = _Extras(vehicle, self._next_id, height, color)
        self._next_id += 1
        return extras

    def _state(self) -> TrafficState:
        env = self._env
        ego = env.vehicle
        vehicles = [ego, *(v for v in env.road.vehicles if v is not ego)]
        extras = [self._extras_of(v) for v in vehicles]
        alive = {id(v) for v in vehicles}
        if len(self._extras) > len(alive):
            self._extras = {k: e for k, e in self._extras.items() if k in alive}
        position = np.array([v.position for v in vehicles], dtype=np.float64).reshape(-1, 2)
        heading = -np.array([v.heading for v in vehicles], dtype=np.float64)
        return TrafficState(
            ids=np.array([e.vehicle_id for e in extras], dtype=np.int64),
            position_m=position * np.array([1.0, -1.0]),
            heading_rad=(heading + np.pi) % (2 * np.pi) - np.pi,
            speed_mps=np.array([v.speed for v in vehicles], dtype=np.float64),
            length_m=np.array([v.LENGTH for v in vehicles], dtype=np.float64),
            width_m=np.array([v.WIDTH for v in vehicles], dtype=np.float64),
            height_m=np.array([e.height_m for e in extras], dtype=np.float64),
            color_rgb=np.array([e.color_rgb for e in extras], dtype=np.float64).reshape(-1, 3),
            lane_index=np.array([v.lane_index[2] for v in vehicles], dtype=np.int64),
            crashed=bool(ego.crashed),
            time_s=float(env.time),
            on_road=bool(ego.on_road),
        )
