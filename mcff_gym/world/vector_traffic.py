"""highway-env's traffic, stepped as numpy array operations over all vehicles.

``Traffic`` (``mcff_gym.world.traffic``) with ``TrafficConfig.traffic_backend =
"vector"`` lets highway-env build the road and the vehicles at reset (same
seeding, same sizes and colours drawn by the wrapper), copies their state into
arrays with :meth:`VectorTraffic.from_highway_env`, and from then on steps
here, without highway-env's per-vehicle Python (its ``Road.neighbour_vehicles``
and ``lane.local_coordinates`` loops). The equations, their order and every
constant are highway-env's, read from its classes and objects at reset:

- others, ``IDMVehicle``: IDM acceleration (``acceleration``, ``desired_gap``;
  each vehicle's own randomised ``DELTA``), the minimum of the current and the
  target lane's IDM while changing lanes, MOBIL lane changes (``mobil``) every
  ``LANE_CHANGE_DELAY`` seconds of each vehicle's own timer (started at
  ``(x + y) * pi mod LANE_CHANGE_DELAY`` by highway-env: deterministic, not
  random), and the abort of a lane change when a vehicle ahead targets the same
  lane (``change_lane_policy``); steering by ``ControlledVehicle.steering_control``;
- plain ``Vehicle`` others (``TrafficConfig.stalled_vehicles``): they decide
  nothing and keep their held action (zero), so only ``Vehicle.step`` (below)
  moves them; the others' IDM and MOBIL see them as any vehicle;
- the ego, ``MDPVehicle`` under ``DiscreteMetaAction`` (FASTER / SLOWER step
  between the target speeds from the current speed, LANE_LEFT / RIGHT move the
  target lane if reachable, then ``speed_control`` and ``steering_control`` at
  every sub-step), or a plain ``Vehicle`` holding highway-env's mapped command
  under ``ContinuousAction`` (mapped by highway-env's own ``get_action``);
- ``Vehicle.step``: the kinematic bicycle model with ``clip_actions`` (crashed
  vehicles brake to a stop, speeds clipped to ``[MIN_SPEED, MAX_SPEED]``), one
  call per sub-step (``simulation_frequency / policy_frequency`` per decision),
  then the closest lane (``get_closest_lane_index``: lateral distance plus
  heading difference);
- ``Road.step``'s collision pass: pairs ``(i, j > i)`` where either checks
  collisions (the ego only under ``HighwayEnvFast``), the same spherical
  pre-check and separating-axis test of the rotated rectangles
  (``utils.are_polygons_intersecting`` with the velocity displacement), both
  vehicles ``crashed`` when the rectangles intersect, and the half-translation
  ``impact`` applied at the next sub-step (setting ``crashed``) when they will.

Leaders and followers on every lane come from one sort by longitudinal
position (the straight road's lanes share it) and running minima / maxima
over each lane's members in that order; the only Python loops of a
step run over the sub-steps and, while lane changes are being aborted, a
fixed-point pass whose length is the number of vehicles changing lanes
(highway-env resolves aborts vehicle by vehicle in list order, each seeing the
targets its predecessors have just set; the pass reproduces that order).

Where the two backends differ, and why (and where they do not although they
might seem to):

1. Floating point. The formulas are evaluated in highway-env's order, but
   numpy's array kernels (``sin``, ``cos``, ``arcsin``, ``arctan``, ``power``)
   and its 2-vector ``dot`` / ``norm`` (BLAS, possibly fused multiply-add) may
   round differently in the last bit from the scalar calls highway-env makes.
   Trajectories then agree to rounding until a discrete decision (a MOBIL
   threshold, a crash test, the closest lane) falls within that rounding of
   its threshold; from then on the two episodes may part.
   ``bench/traffic_parity.py`` measures both (its figures:
   docs/notes/2026-12-24-vector-traffic.md).
2. Scope: the straight multi-lane road of ``RoadNetwork.straight_road_network``
   (one road of ``StraightLane`` s; reaching its end, where ``follow_road``
   finds no next road, changes nothing in highway-env either), ``IDMVehicle``
   others without a route (and plain ``Vehicle`` s that never act), parallel
   lanes starting side by side, no road objects, no trajectory history
   (``show_trajectories``), no connected-lane neighbour search;
   :meth:`VectorTraffic.from_highway_env` refuses anything else with a
   ``ConfigError``. Crash detection is not simplified: the rotated
   rectangles and their separating-axis test are highway-env's.
   After reset highway-env's own objects are no longer stepped: with this
   backend ``Traffic``'s highway-env env keeps the reset state.
3. highway-env's ``Road.act`` lets each vehicle read the other vehicles'
   ``target_lane_index`` as the vehicles before it in the list have just set
   it. Only the abort test reads other vehicles' targets, and it is resolved in
   that order (see above); everything else a vehicle decides reads positions,
   speeds, lanes and target speeds, which no other vehicle's decision changes
   within a sub-step (the ego, first in the list, decides first in both).
4. Exactly equal longitudinal positions: highway-env's leader is the last such
   vehicle in its list, its follower the first; the sort reproduces this.
5. The lane-change timer is not random: highway-env starts it from the
   position at creation (above) and adds ``dt`` per sub-step; it is copied at
   reset and advanced with the same additions.

Frames: arrays hold highway-env's frame (y to the right, heading clockwise);
:meth:`VectorTraffic.state` converts to the world frame exactly as
``Traffic._state`` does (``y = -y_highway``, ``yaw = -heading`` wrapped to
[-pi, pi)).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from detector.errors import ConfigError

__all__ = ["VectorTraffic", "speed_index"]


def speed_index(speed_mps: np.ndarray | float, target_speeds: np.ndarray) -> np.ndarray:
    """Index of the entry of ``target_speeds`` (m/s, increasing, evenly spaced) nearest
    each speed, clipped to the list: highway-env's ``MDPVehicle.speed_to_index``,
    vectorised (any shape of ``speed_mps``; an int64 array of that shape)."""
    speeds = np.asarray(target_speeds, dtype=np.float64)
    x = (np.asarray(speed_mps, dtype=np.float64) - speeds[0]) / (speeds[-1] - speeds[0])
    return np.clip(np.round(x * (speeds.size - 1)), 0, speeds.size - 1).astype(np.int64)


def _not_zero(x: np.ndarray, eps: float = 1e-2) -> np.ndarray:
    """highway-env's ``utils.not_zero`` over an array: ``|x| <= eps`` becomes ``+-eps``."""
    return np.where(np.abs(x) > eps, x, np.where(x >= 0, eps, -eps))


def _wrap_to_pi(x: np.ndarray) -> np.ndarray:
    """highway-env's ``utils.wrap_to_pi``."""
    return ((x + np.pi) % (2 * np.pi)) - np.pi


@dataclass(frozen=True)
class _Lanes:
    """The road's lanes, (L,) or (L, 2) arrays in highway-env's frame, lane id order."""

    start: np.ndarray
    direction: np.ndarray
    lateral: np.ndarray
    heading: np.ndarray
    width: np.ndarray
    length: np.ndarray
    speed_limit: np.ndarray  # nan where a lane has none
    forbidden: np.ndarray
    vehicle_length: float  # AbstractLane.VEHICLE_LENGTH, the margin of on_lane / reachable


@dataclass(frozen=True)
class _IDM:
    """``IDMVehicle``'s class constants (the per-vehicle ``DELTA`` lives in the arrays)."""

    acc_max: float
    comfort_acc_max: float
    comfort_acc_min: float
    distance_wanted: float
    time_wanted: float
    politeness: float
    min_acc_gain: float
    max_braking_imposed: float
    lane_change_delay: float

    @classmethod
    def of(cls, vehicle_class: Any) -> _IDM:
        c = vehicle_class
        return cls(
            acc_max=float(c.ACC_MAX),
            comfort_acc_max=float(c.COMFORT_ACC_MAX),
            comfort_acc_min=float(c.COMFORT_ACC_MIN),
            distance_wanted=float(c.DISTANCE_WANTED),
            time_wanted=float(c.TIME_WANTED),
            politeness=float(c.POLITENESS),
            min_acc_gain=float(c.LANE_CHANGE_MIN_ACC_GAIN),
            max_braking_imposed=float(c.LANE_CHANGE_MAX_BRAKING_IMPOSED),
            lane_change_delay=float(c.LANE_CHANGE_DELAY),
        )


@dataclass(frozen=True)
class _Controller:
    """``ControlledVehicle``'s gains, shared by the ego and the others."""

    kp_a: float
    kp_heading: float
    kp_lateral: float
    tau_pursuit: float
    max_steering: float

    @classmethod
    def of(cls, vehicle_class: Any) -> _Controller:
        c = vehicle_class
        return cls(
            float(c.KP_A),
            float(c.KP_HEADING),
            float(c.KP_LATERAL),
            float(c.TAU_PURSUIT),
            float(c.MAX_STEERING_ANGLE),
        )


class VectorTraffic:
    """All vehicles of one highway-env episode as arrays (row 0 is the ego).

    Build it with :meth:`from_highway_env` right after highway-env's reset (and
    after the wrapper has set each vehicle's size); then :meth:`step` advances
    one decision and returns the fields of the world-frame ``TrafficState``.
    """

    def __init__(self) -> None:  # filled by from_highway_env
        self.n = 0

    # --- construction ------------------------------------------------------------

    @classmethod
    def from_highway_env(
        cls,
        env: Any,
        ids: np.ndarray,
        height_m: np.ndarray,
        color_rgb: np.ndarray,
    ) -> VectorTraffic:
        """Copy a freshly reset highway-env ``env`` (ego first, then ``env.road.vehicles``).

        ``ids``, ``height_m`` (N,) and ``color_rgb`` (N, 3) are what the wrapper
        adds to each vehicle, in the same order. Raises ``ConfigError`` for a
        road, vehicle type or action type this backend does not reproduce.
        """
        traffic = cls()
        traffic._load(env, ids, height_m, color_rgb)
        return traffic

    def _load(self, env: Any, ids: np.ndarray, height_m: np.ndarray, color_rgb: np.ndarray) -> None:
        from highway_env.envs.common.action import ContinuousAction, DiscreteMetaAction
        from highway_env.road.lane import StraightLane
        from highway_env.vehicle.behavior import IDMVehicle
        from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
        from highway_env.vehicle.kinematics import Vehicle

        road = env.road
        graph = road.network.graph
        edges = [(a, b) for a, tos in graph.items() for b in tos]
        if len(edges) != 1 or edges[0][1] in graph:
            raise ConfigError(
                f"traffic_backend='vector' needs highway-env's one straight road, got roads {edges}"
            )
        lanes = graph[edges[0][0]][edges[0][1]]
        if not all(type(lane) is StraightLane for lane in lanes):
            raise ConfigError("traffic_backend='vector' needs StraightLane lanes")
        if road.objects or road.record_history or road.neighbour_vehicles_connected_lanes:
            raise ConfigError(
                "traffic_backend='vector' supports no road objects, trajectory history "
                "or connected-lane neighbour search"
            )
        ego = env.vehicle
        others = [v for v in road.vehicles if v is not ego]
        if road.vehicles[:1] != [ego]:
            raise ConfigError("traffic_backend='vector' needs the ego first on the road")
        if any(type(v) not in (IDMVehicle, Vehicle) or getattr(v, "route", None) for v in others):
            raise ConfigError(
                "traffic_backend='vector' needs IDMVehicle (or plain, never acting Vehicle) "
                "other vehicles without a route"
            )
        action_type = env.action_type
        discrete = isinstance(action_type, DiscreteMetaAction)
        if discrete:
            if not isinstance(ego, MDPVehicle):
                raise ConfigError("traffic_backend='vector': discrete actions need an MDPVehicle")
        elif not (
            isinstance(action_type, ContinuousAction)
            and type(action_type) is ContinuousAction
            and type(ego).__name__ == "Vehicle"
            and action_type.lateral
            and action_type.longitudinal
            and action_type.speed_range is None
        ):
            raise ConfigError(
                "traffic_backend='vector' supports DiscreteMetaAction or a kinematic "
                "two-axis ContinuousAction"
            )
        direction = np.array([lane.direction for lane in lanes])
        along = np.array([lane.start @ lane.direction for lane in lanes])
        if not (np.all(direction == direction[0]) and np.all(along == along[0])):
            raise ConfigError("traffic_backend='vector' needs parallel lanes starting side by side")
        ctrl = _Controller.of(IDMVehicle)
        if discrete and _Controller.of(type(ego)) != ctrl:
            raise ConfigError("traffic_backend='vector': the ego's gains differ from IDMVehicle's")

        vehicles = [ego, *others]
        n = len(vehicles)
        self.n = n
        self._discrete = discrete
        self._action_type = action_type
        self._labels = dict(action_type.actions) if discrete else {}
        self._frames = int(env.config["simulation_frequency"] // env.config["policy_frequency"])
        self._dt = 1 / env.config["simulation_frequency"]
        self._policy_dt = 1 / env.config["policy_frequency"]
        self.time_s = float(env.time)
        self._idm = _IDM.of(IDMVehicle)
        self._ctrl = ctrl
        self._two_sqrt_ab = 2 * np.sqrt(-self._idm.comfort_acc_max * self._idm.comfort_acc_min)
        self._lanes = _Lanes(
            start=np.array([lane.start for lane in lanes], dtype=np.float64),
            direction=np.array([lane.direction for lane in lanes], dtype=np.float64),
            lateral=np.array([lane.direction_lateral for lane in lanes], dtype=np.float64),
            heading=np.array([lane.heading for lane in lanes], dtype=np.float64),
            width=np.array([lane.width for lane in lanes], dtype=np.float64),
            length=np.array([lane.length for lane in lanes], dtype=np.float64),
            speed_limit=np.array(
                [np.nan if lane.speed_limit is None else lane.speed_limit for lane in lanes],
                dtype=np.float64,
            ),
            forbidden=np.array([bool(lane.forbidden) for lane in lanes]),
            vehicle_length=float(StraightLane.VEHICLE_LENGTH),
        )

        def column(values: list[Any], dtype: Any = np.float64) -> np.ndarray:
            return np.array(values, dtype=dtype)

        self.position = column([v.position for v in vehicles]).reshape(n, 2)
        self.heading = column([v.heading for v in vehicles])
        self.speed = column([v.speed for v in vehicles])
        self.length = column([v.LENGTH for v in vehicles])
        self.width = column([v.WIDTH for v in vehicles])
        self.diagonal = column([v.diagonal for v in vehicles])
        self.max_speed = column([v.MAX_SPEED for v in vehicles])
        self.min_speed = column([v.MIN_SPEED for v in vehicles])
        self.crashed = column([v.crashed for v in vehicles], bool)
        self.impact = np.zeros((n, 2))
        self.has_impact = column([v.impact is not None for v in vehicles], bool)
        if self.has_impact.any():
            self.impact[self.has_impact] = [v.impact for v in vehicles if v.impact is not None]
        self.lane = column([v.lane_index[2] for v in vehicles], np.int64)
        self.target_lane = column(
            [getattr(v, "target_lane_index", v.lane_index)[2] for v in vehicles], np.int64
        )
        # A plain ego Vehicle has no target speed: IDM reads getattr(..., "target_speed", 0).
        self.target_speed = column([getattr(v, "target_speed", 0.0) for v in vehicles])
        self.delta = column([getattr(v, "DELTA", np.nan) for v in vehicles])
        self.timer = column([getattr(v, "timer", 0.0) for v in vehicles])
        self.is_idm = column(
            [i > 0 and type(v) is IDMVehicle for i, v in enumerate(vehicles)], bool
        )
        self.lane_changes = column(
            [getattr(v, "enable_lane_change", False) for v in vehicles], bool
        )
        self.controlled = column([isinstance(v, ControlledVehicle) for v in vehicles], bool)
        self.acc_held = column([v.action["acceleration"] for v in vehicles])
        self.steer_held = column([v.action["steering"] for v in vehicles])
        if discrete:
            self._target_speeds = np.array(ego.target_speeds)
            self._speed_index = int(ego.speed_index)
        check = column([v.check_collisions for v in vehicles], bool)
        pi, pj = np.triu_indices(n, k=1)
        keep = check[pi] | check[pj]
        self._pair_i, self._pair_j = pi[keep], pj[keep]
        # The spherical pre-check's fixed part, (diagonal_i + diagonal_j) / 2 per pair.
        self._pair_reach = (self.diagonal[self._pair_i] + self.diagonal[self._pair_j]) / 2
        self._ego_index = np.zeros(1, dtype=np.int64)
        self._s, self._r = self._coords(self.position)

        self.ids = np.asarray(ids, dtype=np.int64).copy()
        self.height_m = np.asarray(height_m, dtype=np.float64).copy()
        self.color_rgb = np.asarray(color_rgb, dtype=np.float64).reshape(n, 3).copy()
        # Constants of the neighbour search and the collision test.
        n_lanes = len(lanes)
        self._arange = np.arange(n)
        self._minus_index = -self._arange
        self._next_buffer = np.full((n_lanes, n + 1), n, dtype=np.int64)
        self._order_buffer = np.full(n + 1, -1, dtype=np.int64)
        self._prev_buffer = np.full((n_lanes, n + 1), -1, dtype=np.int64)
        self._on_lane_half_width = self._lanes.width / 2 + 1
        self._corner_l = np.array([-1.0, -1.0, 1.0, 1.0])
        self._corner_w = np.array([-1.0, 1.0, 1.0, -1.0])
        self._next_corner = np.array([1, 2, 3, 0, 5, 6, 7, 4])
        self._own_buffer = np.zeros((n, n_lanes))
        self._speed_limits = bool(np.any(~np.isnan(self._lanes.speed_limit)))

    # --- world-frame state ---------------------------------------------------------

    def state(self) -> dict[str, Any]:
        """The fields of the vehicles' ``TrafficState`` now, converted as
        ``Traffic._state`` converts highway-env's (``Traffic`` builds the state, so
        that this module need not import the one that selects it)."""
        heading = -self.heading
        s, r = self._s, self._r
        lanes = self._lanes
        k = self.lane[0]
        on_road = bool(
            np.abs(r[0, k]) <= lanes.width[k] / 2
            and -lanes.vehicle_length <= s[0] < lanes.length[k] + lanes.vehicle_length
        )
        return dict(
            ids=self.ids.copy(),
            position_m=self.position * np.array([1.0, -1.0]),
            heading_rad=(heading + np.pi) % (2 * np.pi) - np.pi,
            speed_mps=self.speed.copy(),
            length_m=self.length.copy(),
            width_m=self.width.copy(),
            height_m=self.height_m.copy(),
            color_rgb=self.color_rgb.copy(),
            lane_index=self.lane.copy(),
            crashed=bool(self.crashed[0]),
            time_s=float(self.time_s),
            on_road=on_road,
        )

    # --- one decision ----------------------------------------------------------------

    def step(self, action: Any) -> dict[str, Any]:
        """Apply one (already validated) decision, advance one policy period, return :meth:`state`.

        ``action``: a meta-action index (discrete), or highway-env's continuous
        command ``[acceleration, steering]`` in [-1, 1] in highway-env's sign.
        """
        self.time_s += self._policy_dt
        if self._discrete:
            label: str | None = self._labels[int(action)]
        else:
            command = self._action_type.get_action(action)
            self.acc_held[0] = float(command["acceleration"])
            self.steer_held[0] = float(command["steering"])
            label = None
        for frame in range(self._frames):
            self._act(label if frame == 0 else None)
            self._advance()
        return self.state()

    # --- geometry ------------------------------------------------------------------

    def _coords(self, position: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``StraightLane.local_coordinates`` of ``position`` (M, 2) on every lane.

        Returns the (M,) longitudinal coordinate, the same on every lane of the
        straight road (checked at construction), and the (M, L) lateral ones.
        """
        lanes = self._lanes
        dx = position[:, 0:1] - lanes.start[:, 0]
        dy = position[:, 1:2] - lanes.start[:, 1]
        s = dx * lanes.direction[:, 0] + dy * lanes.direction[:, 1]
        r = dx * lanes.lateral[:, 0] + dy * lanes.lateral[:, 1]
        return s[:, 0], r

    def _reachable(self, s: np.ndarray, r: np.ndarray, lane: np.ndarray) -> np.ndarray:
        """``StraightLane.is_reachable_from``: ``s``, ``r`` on ``lane`` (same shapes)."""
        lanes = self._lanes
        return (
            ~lanes.forbidden[lane]
            & (np.abs(r) <= 2 * lanes.width[lane])
            & (s >= 0)
            & (s < lanes.length[lane] + lanes.vehicle_length)
        )

    def _neighbours(self) -> tuple[np.ndarray, np.ndarray]:
        """``Road.neighbour_vehicles`` of every vehicle on every lane, one sort.

        Returns ``front``, ``rear`` (N, L) int: vehicle ``i``'s leader /
        follower among the vehicles on lane ``k`` (``on_lane`` with a 1 m margin;
        ``i`` itself excluded), -1 for none. A leader has ``s_j >= s_i`` (the
        smallest; on ties the last in the list), a follower ``s_j < s_i`` (the
        largest; on ties the first), as highway-env's loop picks them.
        """
        n = self.n
        lanes = self._lanes
        s, r = self._s, self._r
        on = (
            (np.abs(r) <= self._on_lane_half_width)
            & (s[:, None] >= -lanes.vehicle_length)
            & (s[:, None] < lanes.length + lanes.vehicle_length)
        )
        order = np.argsort(s, kind="stable")
        sorted_s = s[order]
        ties = sorted_s[1:] == sorted_s[:-1]
        any_ties = bool(ties.any())
        if any_ties:
            # Equal s in descending list index, so that the first leader found is
            # the last in the list and the last follower found is the first.
            order = np.lexsort((self._minus_index, s))
        rank = np.empty(n, dtype=np.int64)
        rank[order] = self._arange
        if any_ties:
            # First rank of each vehicle's group of equal s: those there or beyond lead.
            new_group = np.ones(n, dtype=bool)
            new_group[1:] = ~ties
            first = np.maximum.accumulate(np.where(new_group, self._arange, 0))[rank]
        else:
            first = rank
        on_sorted = on[order].T  # (L, N)
        # next_on[k, p]: first on-lane rank >= p (n: none); prev_on[k, p + 1]: last <= p.
        next_on = self._next_buffer
        next_on[:, :n] = np.minimum.accumulate(
            np.where(on_sorted, self._arange, n)[:, ::-1], axis=1
        )[:, ::-1]
        prev_on = self._prev_buffer
        prev_on[:, 1:] = np.maximum.accumulate(np.where(on_sorted, self._arange, -1), axis=1)
        lead = next_on[:, first]
        lead = np.where(lead == rank, next_on[:, rank + 1], lead)
        order_ext = self._order_buffer  # rank n, or -1, -> no vehicle (its last entry)
        order_ext[:n] = order
        return order_ext[lead].T, order_ext[prev_on[:, first]].T

    # --- decisions -----------------------------------------------------------------

    def _prepare(self) -> None:
        """Per-vehicle terms of this sub-step's decisions (states are fixed during ``act``)."""
        lanes = self._lanes
        self._cos, self._sin = np.cos(self.heading), np.sin(self.heading)
        self._vx, self._vy = self.speed * self._cos, self.speed * self._sin
        # IDM's free-road ratio speed / target speed of each vehicle as the one
        # driving, its target clipped to its lane's speed limit.
        target = self.target_speed
        if self._speed_limits:
            limit = lanes.speed_limit[self.lane]
            target = np.where(np.isnan(limit), target, np.minimum(np.maximum(target, 0), limit))
        self._ratio = np.maximum(self.speed, 0) / np.abs(_not_zero(target))

    def _idm_acceleration(
        self, decider: np.ndarray, ego: np.ndarray, front: np.ndarray
    ) -> np.ndarray:
        """``IDMVehicle.acceleration`` of ``decider`` for vehicle ``ego`` behind ``front``.

        Index arrays of one shape; ``ego`` -1 gives 0, ``front`` -1 no leader
        (their values at index -1 are computed and discarded). The decider's
        ``DELTA`` and constants apply, the ego vehicle's speed, target and lane.
        """
        p = self._idm
        speed_e = self.speed[ego]
        acc = p.comfort_acc_max * (1 - np.power(self._ratio[ego], self.delta[decider]))
        dv = (self._vx[ego] - self._vx[front]) * self._cos[ego] + (
            self._vy[ego] - self._vy[front]
        ) * self._sin[ego]
        gap = p.distance_wanted + speed_e * p.time_wanted + speed_e * dv / self._two_sqrt_ab
        d = self._s[front] - self._s[ego]
        acc = np.where(front >= 0, acc - p.comfort_acc_max * np.power(gap / _not_zero(d), 2), acc)
        return np.where(ego >= 0, acc, 0.0)

    def _steering(self, who: np.ndarray, lane: np.ndarray) -> np.ndarray:
        """``ControlledVehicle.steering_control`` of vehicles ``who`` towards ``lane``."""
        c = self._ctrl
        speed = _not_zero(self.speed[who])
        lateral_speed_command = -c.kp_lateral * self._r[who, lane]
        heading_command = np.arcsin(np.minimum(np.maximum(lateral_speed_command / speed, -1), 1))
        heading_ref = self._lanes.heading[lane] + np.minimum(
            np.maximum(heading_command, -np.pi / 4), np.pi / 4
        )
        heading_rate_command = c.kp_heading * _wrap_to_pi(heading_ref - self.heading[who])
        slip_angle = np.arcsin(
            np.minimum(np.maximum(self.length[who] / 2 / speed * heading_rate_command, -1), 1)
        )
        steering = np.arctan(2 * np.tan(slip_angle))
        return np.minimum(np.maximum(steering, -c.max_steering), c.max_steering)

    def _ego_meta_action(self, label: str) -> None:
        """``MDPVehicle.act`` / ``ControlledVehicle.act``: the target speed or lane."""
        if label in ("FASTER", "SLOWER"):
            speeds = self._target_speeds
            index = int(speed_index(self.speed[0], speeds))
            index += 1 if label == "FASTER" else -1
            self._speed_index = int(np.clip(index, 0, speeds.size - 1))
            self.target_speed[0] = speeds[self._speed_index]
        elif label in ("LANE_LEFT", "LANE_RIGHT"):
            step = -1 if label == "LANE_LEFT" else 1
            lane = int(np.clip(self.target_lane[0] + step, 0, len(self._lanes.width) - 1))
            lanes = np.array([lane])
            if self._reachable(self._s[:1], self._r[0, lanes], lanes)[0]:
                self.target_lane[0] = lane

    def _mobil_candidates(
        self, deciders: np.ndarray, front: np.ndarray, rear: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The lane changes MOBIL weighs, and the IDM evaluations they need.

        Each decider's left (id - 1) then right (id + 1) lane, as (2m,) arrays
        ``who``, ``lane``, ``candidate`` (clipped to the road) and ``possible``
        (on the road, reachable, moving), then the ``(decider, ego, front)``
        index triples of the new and old followers' accelerations (4 x 2m).
        """
        n_lanes = len(self._lanes.width)
        lane = self.lane[deciders]
        cand = np.concatenate([lane - 1, lane + 1])
        who = np.concatenate([deciders, deciders])
        own = np.concatenate([lane, lane])
        cand_c = np.minimum(np.maximum(cand, 0), n_lanes - 1)
        possible = (cand >= 0) & (cand < n_lanes)
        possible &= self._reachable(self._s[who], self._r[who, cand_c], cand_c)
        possible &= ~(np.abs(self.speed[who]) < 1)
        new_front, new_rear = front[who, cand_c], rear[who, cand_c]
        old_front, old_rear = front[who, own], rear[who, own]
        triples = (
            np.concatenate([who, who, who, who]),
            np.concatenate([new_rear, new_rear, old_rear, old_rear]),
            np.concatenate([new_front, who, who, old_front]),
        )
        return who, own, cand_c, possible, triples[0], triples[1], triples[2]

    def _mobil(
        self,
        deciders: np.ndarray,
        who: np.ndarray,
        own: np.ndarray,
        cand: np.ndarray,
        possible: np.ndarray,
        followers_a: np.ndarray,
        own_a: np.ndarray,
    ) -> np.ndarray:
        """``IDMVehicle.mobil`` over the candidates: each decider's new target lane.

        ``followers_a`` (4, 2m): the new follower's acceleration behind its
        leader and behind the decider, the old follower's behind the decider and
        behind its leader; ``own_a`` (N, L) each vehicle's IDM on each lane.
        """
        p = self._idm
        m = len(deciders)
        new_following_a, new_following_pred_a, old_following_a, old_following_pred_a = followers_a
        self_pred_a, self_a = own_a[who, cand], own_a[who, own]
        ok = possible & ~(new_following_pred_a < -p.max_braking_imposed)
        jerk = (
            self_pred_a
            - self_a
            + p.politeness
            * (new_following_pred_a - new_following_a + old_following_pred_a - old_following_a)
        )
        ok &= ~(jerk < p.min_acc_gain)
        # highway-env tries left then right and keeps the last accepted.
        target = np.where(ok[:m], cand[:m], self.target_lane[deciders])
        return np.where(ok[m:], cand[m:], target)

    def _aborts(self, changing: np.ndarray, target_after: np.ndarray) -> np.ndarray:
        """Which of the vehicles ``changing`` lanes abort (``change_lane_policy``).

        Vehicle ``i`` aborts when a controlled vehicle ``j`` ahead within its IDM
        desired gap, not on ``i``'s target lane, targets that lane, as ``j``'s
        target stands when ``i`` acts: already updated for ``j`` before ``i`` in
        the list (``target_after``, with the aborts of this pass), not yet for
        ``j`` after it.
        """
        p = self._idm
        target0 = self.target_lane
        lane_i = self.lane[changing]
        tgt_i = target0[changing]
        i = changing[:, None]
        speed_i = self.speed[i]
        d = self._s - self._s[i]
        dv = (self._vx[i] - self._vx) * self._cos[i] + (self._vy[i] - self._vy) * self._sin[i]
        d_star = p.distance_wanted + speed_i * p.time_wanted + speed_i * dv / self._two_sqrt_ab
        geometric = (
            (self._arange != i)
            & self.controlled
            & (self.lane != tgt_i[:, None])
            & (0 < d)
            & (d < d_star)
        )
        before = self._arange < i
        aborted = np.zeros(len(changing), dtype=bool)
        # Aborts depend only on those of vehicles earlier in the list: the pass
        # settles in at most len(changing) + 1 rounds.
        for _ in range(len(changing) + 1):
            after = target_after.copy()
            after[changing] = np.where(aborted, lane_i, tgt_i)
            seen = np.where(before, after, target0)
            new = np.any(geometric & (seen == tgt_i[:, None]), axis=1)
            if np.array_equal(new, aborted):
                break
            aborted = new
        return aborted

    def _act(self, label: str | None) -> None:
        """``Road.act`` (with the ego's meta-action first on a decision's first sub-step)."""
        if label is not None:
            self._ego_meta_action(label)
        self._prepare()
        front, rear = self._neighbours()
        n_lanes = front.shape[1]
        acting = self.is_idm & ~self.crashed
        who = np.flatnonzero(acting)
        policy = acting & self.lane_changes
        changing_mask = policy & (self.lane != self.target_lane)
        deciders_mask = policy & ~changing_mask & (self._idm.lane_change_delay < self.timer)
        deciding = bool(deciders_mask.any())
        # One IDM call for the sub-step: every acting vehicle behind its leader
        # on every lane (its own IDM, and MOBIL's self_a / self_pred_a), then
        # MOBIL's follower terms.
        decider = ego = np.repeat(who, n_lanes)
        lead = front[who].ravel()
        if deciding:
            deciders = np.flatnonzero(deciders_mask)
            who_c, own_c, cand_c, possible, d_f, e_f, l_f = self._mobil_candidates(
                deciders, front, rear
            )
            decider = np.concatenate([decider, d_f])
            ego = np.concatenate([ego, e_f])
            lead = np.concatenate([lead, l_f])
        acc = self._idm_acceleration(decider, ego, lead)
        own_a = self._own_buffer
        own_a[who] = acc[: len(who) * n_lanes].reshape(-1, n_lanes)

        target_after = self.target_lane.copy()
        if deciding:
            self.timer[deciders] = 0.0
            followers_a = acc[len(who) * n_lanes :].reshape(4, -1)
            target_after[deciders] = self._mobil(
                deciders, who_c, own_c, cand_c, possible, followers_a, own_a
            )
        if changing_mask.any():
            changing = np.flatnonzero(changing_mask)
            aborted = changing[self._aborts(changing, target_after)]
            target_after[aborted] = self.lane[aborted]
        self.target_lane = target_after

        if len(who):
            lane, target = self.lane[who], target_after[who]
            a_lane, a_target = own_a[who, lane], own_a[who, target]
            # While changing lanes, the more cautious of the two lanes' IDM.
            acc = np.where(lane != target, np.minimum(a_lane, a_target), a_lane)
            limit = self._idm.acc_max
            self.acc_held[who] = np.minimum(np.maximum(acc, -limit), limit)
        if self._discrete:
            who = np.concatenate((self._ego_index, who))
            self.acc_held[0] = self._ctrl.kp_a * (self.target_speed[0] - self.speed[0])
        if len(who):
            self.steer_held[who] = self._steering(who, target_after[who])

    # --- dynamics ------------------------------------------------------------------

    def _advance(self) -> None:
        """``Road.step``: every ``Vehicle.step``, the closest lanes, then collisions."""
        dt = self._dt
        speed = self.speed
        # clip_actions, written back as highway-env mutates the held action.
        crashed = self.crashed
        steer, acc = self.steer_held, self.acc_held
        if crashed.any():
            steer = np.where(crashed, 0.0, steer)
            acc = np.where(crashed, -1.0 * speed, acc)
        fast, slow = speed > self.max_speed, speed < self.min_speed
        if fast.any() or slow.any():
            acc = np.where(fast, np.minimum(acc, 1.0 * (self.max_speed - speed)), acc)
            acc = np.where(slow & ~fast, np.maximum(acc, 1.0 * (self.min_speed - speed)), acc)
        self.steer_held, self.acc_held = steer, acc
        self.timer[1:] += dt  # IDMVehicle.step's; read only for IDMVehicles (is_idm)
        beta = np.arctan(1 / 2 * np.tan(steer))
        course = self.heading + beta
        position = np.empty_like(self.position)
        position[:, 0] = self.position[:, 0] + speed * np.cos(course) * dt
        position[:, 1] = self.position[:, 1] + speed * np.sin(course) * dt
        if self.has_impact.any():
            position[self.has_impact] += self.impact[self.has_impact]
            self.crashed = crashed | self.has_impact
            self.has_impact = np.zeros(self.n, dtype=bool)
        self.position = position
        self.heading = self.heading + speed * np.sin(beta) / (self.length / 2) * dt
        self.speed = speed + acc * dt
        self._s, self._r = self._coords(position)
        self.lane = self._closest_lane()
        self._collide()

    def _closest_lane(self) -> np.ndarray:
        """``RoadNetwork.get_closest_lane_index`` with the heading term, (N,) lane ids."""
        lanes = self._lanes
        s = self._s[:, None]
        angle = np.abs(_wrap_to_pi(self.heading[:, None] - lanes.heading))
        distance = (
            np.abs(self._r) + np.maximum(s - lanes.length, 0) + np.maximum(0 - s, 0) + 1.0 * angle
        )
        return np.argmin(distance, axis=1)

    def _polygons(self, who: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``RoadObject.polygon``'s corners: (M, 4) x and y of the rotated rectangles."""
        half_l = self.length[who, None] / 2 * self._corner_l
        half_w = self.width[who, None] / 2 * self._corner_w
        heading = self.heading[who, None]
        c, s = np.cos(heading), np.sin(heading)
        x = c * half_l - s * half_w + self.position[who, 0:1]
        y = s * half_l + c * half_w + self.position[who, 1:2]
        return x, y

    def _collide(self) -> None:
        """The collision pass of ``Road.step`` over the checked pairs ``(i, j > i)``."""
        i, j = self._pair_i, self._pair_j
        if not len(i):
            return
        dt = self._dt
        gap = self.position[j] - self.position[i]
        near = np.sqrt(gap[:, 0] ** 2 + gap[:, 1] ** 2) <= self._pair_reach + self.speed[i] * dt
        if not near.any():
            return
        i, j = i[near], j[near]
        intersecting, will_intersect, t = self._separating_axes(i, j, dt)
        self.crashed[i[intersecting]] = True
        self.crashed[j[intersecting]] = True
        if len(t):
            # Pairs run in (i, j) order and each overwrites both impacts: the
            # last pair a vehicle is in wins.
            rows = np.stack([i[will_intersect], j[will_intersect]], axis=1).ravel()
            values = np.stack([t / 2, -t / 2], axis=1).reshape(-1, 2)
            vehicles, first_from_end = np.unique(rows[::-1], return_index=True)
            self.impact[vehicles] = values[len(rows) - 1 - first_from_end]
            self.has_impact[vehicles] = True

    def _separating_axes(
        self, i: np.ndarray, j: np.ndarray, dt: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``utils.are_polygons_intersecting`` of pairs ``(i, j)`` moving ``velocity * dt``.

        Returns (P,) intersecting, (P,) will intersect and the (W, 2)
        translations of the W pairs that will intersect, in pair order.
        """
        m = len(i)
        x, y = self._polygons(np.concatenate([i, j]))
        ax, ay, bx, by = x[:m], y[:m], x[m:], y[m:]
        # The 8 edge normals, a's edges then b's, in highway-env's loop order.
        px, py = np.concatenate([ax, bx], axis=1), np.concatenate([ay, by], axis=1)
        # Edge p1 -> p2 (the next corner, closing on the first): normal (-p2_y + p1_y, p2_x - p1_x).
        nx = -py[:, self._next_corner] + py
        ny = px[:, self._next_corner] - px
        norm = np.sqrt(nx**2 + ny**2)
        nx, ny = nx / norm, ny / norm
        proj_a = nx[:, :, None] * ax[:, None, :] + ny[:, :, None] * ay[:, None, :]  # (P, 8, 4)
        proj_b = nx[:, :, None] * bx[:, None, :] + ny[:, :, None] * by[:, None, :]
        min_a, max_a = proj_a.min(axis=2), proj_a.max(axis=2)
        min_b, max_b = proj_b.min(axis=2), proj_b.max(axis=2)

        def interval_distance(lo_a: np.ndarray, hi_a: np.ndarray) -> np.ndarray:
            return np.where(lo_a < min_b, min_b - hi_a, lo_a - max_b)

        intersecting = ~np.any(interval_distance(min_a, max_a) > 0, axis=1)
        # velocity * dt of a minus that of b.
        vx = self.speed[i, None] * np.cos(self.heading[i, None])
        vy = self.speed[i, None] * np.sin(self.heading[i, None])
        wx = self.speed[j, None] * np.cos(self.heading[j, None])
        wy = self.speed[j, None] * np.sin(self.heading[j, None])
        dx, dy = (vx * dt - wx * dt)[:, 0], (vy * dt - wy * dt)[:, 0]
        projection = nx * dx[:, None] + ny * dy[:, None]
        min_a = np.where(projection < 0, min_a + projection, min_a)
        max_a = np.where(projection < 0, max_a, max_a + projection)
        distance = interval_distance(min_a, max_a)
        will_intersect = ~np.any(distance > 0, axis=1)
        if not will_intersect.any():  # the common case: near, but apart along some axis
            return intersecting, will_intersect, np.zeros((0, 2))
        w = np.flatnonzero(will_intersect)
        distance, nx, ny = distance[w], nx[w], ny[w]
        ax, ay, bx, by = ax[w], ay[w], bx[w], by[w]
        best = np.argmin(np.abs(distance), axis=1)
        rows = np.arange(len(w))
        axis_x, axis_y = nx[rows, best], ny[rows, best]
        centre_x = ax.sum(axis=1) / 4 - bx.sum(axis=1) / 4
        centre_y = ay.sum(axis=1) / 4 - by.sum(axis=1) / 4
        sign = np.where(centre_x * axis_x + centre_y * axis_y > 0, 1.0, -1.0)
        size = np.abs(distance[rows, best])
        translation = np.stack([size * (sign * axis_x), size * (sign * axis_y)], axis=1)
        return intersecting, will_intersect, translation
