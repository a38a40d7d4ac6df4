"""A cautious rule-based driver on MCFFDrive's observation: IDM gap keeping shrunk by the bounds.

For each lane (the ego's, the one to the left, the one to the right) the
policy finds the nearest detected object ahead and behind in it and its
*effective* bumper gap (metres)::

    g_eff = |dx| - (l_obj + l_ego) / 2 - h_x - k_mau * MAU

with ``h_x`` the calibrated bound half-width along the ego's x and ``MAU`` the
object's mean interval width: the gap the bounds still guarantee, minus a
margin that grows with the detector's uncertainty. An object occupies a lane
when its lateral extent widened by ``h_y``, ``|y - y_lane| < (W + w_obj) / 2
+ h_y``, overlaps it, so an uncertain object blocks neighbouring lanes too.
The desired gap is IDM's (Treiber et al. 2000) at the ego's speed ``v`` and
closing speed ``dv`` (= -relative velocity along x)::

    s*(v, dv) = s0 + max(0, v T + v dv / (2 sqrt(a b)))

Decision, in order: ahead in the own lane ``g_eff < s*`` -> change to a safe
neighbouring lane (right first) or else SLOWER; ``v`` more than 0.5 m/s over
the target speed -> SLOWER; a safe lane to the right ->
LANE_RIGHT (keep right, as the reward asks); the own lane not clear (``g_eff <
clear_factor s*``) and a safe lane to the left -> LANE_LEFT (overtake); the own
lane clear and ``v`` below the target -> FASTER; else IDLE. A lane is safe
when its front gap exceeds ``clear_factor s*`` and its rear gap exceeds
``s0 + T max(0, dv_rear)`` for the follower's closing speed ``dv_rear``.

With ``clear_range`` on, the rule also drives within what perception
certifies: each lane's certified clear range ``R`` (``obs["clear_range"]``,
camera ``z`` in metres: no visible car in the lane's corridor went
unreported up to it) is read as a car just beyond it moving at the ego's
speed, so the lane's front gap is at most ``R + x_cam - l_ego / 2`` (``x_cam``
the camera's mounting ahead of the ego's centre) with no closing speed. In
fog, where the range shrinks, the own lane's desired gap ``s0 + v T`` then
caps the speed at about ``(R - s0) / T``. With ``clear_range_reading="stop"``
the range is read instead as what it certifies, that nothing unreported,
a stalled car included, stands before it: the rule keeps a speed from which
it can stop within it, ``v tau + v^2 / (2 b) <= R + x_cam - l_ego / 2 - s0``
(``tau`` one decision, ``b`` the rule's deceleration), in its own lane by
slowing to that speed and in a neighbouring lane by not changing into it
faster. It needs a perception that reports a clear range: the blind
observation's zeros read as nothing certified.

The sensors look forward only, so a car that draws alongside vanishes from
the observation: a lane that was not safe stays unsafe for
``blind_hold_s`` seconds after it last looked unsafe, counted in decisions of
``policy_frequency_hz`` (the policy's ``state``, passed back like an SB3
recurrent policy's).

Under ``perception="blind"`` (uncertainty features zeroed) this reduces to
plain IDM gap keeping on the detected boxes. Discrete meta-actions only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
from highway_env.road.lane import AbstractLane
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from agents.policies.constant import ACTION_INDEX, batch_size
from detector.errors import ConfigError
from mcff_gym.observation import (
    CLEAR_EGO,
    CLEAR_L,
    CLEAR_R,
    CLEAR_RANGE_HORIZON_M,
    DX_SCALE_M,
    DY_SCALE_M,
    EGO_LANE,
    EGO_OFFSET,
    EGO_SPEED,
    LENGTH_SCALE_M,
    MAX_HALF_WIDTH_M,
    MAX_SPEED_MPS,
    OBJ_DX,
    OBJ_DY,
    OBJ_HALF_X,
    OBJ_HALF_Y,
    OBJ_LENGTH,
    OBJ_MAU,
    OBJ_VX,
    OBJ_WIDTH,
    WIDTH_SCALE_M,
)
from mcff_gym.sensing.rig import RigConfig

LANE_OFFSETS = (-1, 0, 1)
"""Neighbouring lanes relative to the ego's, in ego-frame y order: right, own, left."""
CLEAR_COLUMNS = (CLEAR_R, CLEAR_EGO, CLEAR_L)
"""The ``"clear_range"`` entries of the ``LANE_OFFSETS`` lanes, in that order."""


CLEAR_RANGE_READINGS = ("follow", "stop")
"""The readings of the certified clear range: ``CautiousRuleConfig.clear_range_reading``."""


@dataclass(frozen=True)
class CautiousRuleConfig:
    """Parameters of ``CautiousRulePolicy`` (highway-env's IDM defaults where it has them)."""

    time_headway_s: float = IDMVehicle.TIME_WANTED
    """IDM's desired time headway T (s), > 0."""
    min_gap_m: float = 5.0
    """IDM's jam distance s0: the bumper gap kept at standstill (m), >= 0."""
    accel_mps2: float = IDMVehicle.COMFORT_ACC_MAX
    """IDM's maximum acceleration a (m/s^2), > 0."""
    decel_mps2: float = -IDMVehicle.COMFORT_ACC_MIN
    """IDM's comfortable deceleration b (m/s^2), > 0."""
    mau_margin: float = 1.0
    """k_mau: metres of extra gap per metre of the object's MAU, >= 0."""
    clear_factor: float = 1.5
    """A gap counts as clear above clear_factor * s*, >= 1."""
    target_speed_mps: float = 30.0
    """Speed the policy drives at (m/s), > 0: FASTER below it, SLOWER 0.5 m/s over it
    (before 2026-12-25, seventh session, only the former: it never slowed down to it)."""
    lanes_count: int = 3
    """Lanes of the road (MCFFDrive's default); the observation's lane index is normalised by it."""
    lane_width_m: float = float(AbstractLane.DEFAULT_WIDTH)
    """Lane width W (m), > 0."""
    ego_length_m: float = Vehicle.LENGTH
    """The ego's length (m), > 0."""
    blind_hold_s: float = 5.0
    """Seconds for which a neighbouring lane stays unsafe after a close car in it was last
    seen, >= 0: the sensors look forward, so a car that drew alongside vanishes. (Before
    2026-12-25, eighth session, ``blind_hold_steps`` decisions: 5, the same 5 s at 1 Hz
    but only 1 s at 5 Hz.)"""
    policy_frequency_hz: float = 1.0
    """The env's decisions per second (MCFFDrive's ``policy_frequency_hz``, default 1),
    > 0: what ``blind_hold_s`` is counted in. ``mcff agent eval`` sets it from
    ``--env-arg policy_frequency_hz``."""
    clear_range: bool = False
    """Also keep each lane's front gap within its certified clear range (module docstring)."""
    clear_range_reading: str = "follow"
    """How ``clear_range`` reads the range (module docstring): ``"follow"``, a car just
    beyond it at the ego's speed (the rule's reading before 2026-12-25, eighth session),
    or ``"stop"``, a speed from which the ego can stop within it."""
    camera_forward_m: float = RigConfig().camera_position_m[0]
    """The camera's mounting ahead of the ego's centre (m), where the clear range starts."""

    def __post_init__(self) -> None:
        positive = (
            "time_headway_s",
            "accel_mps2",
            "decel_mps2",
            "target_speed_mps",
            "policy_frequency_hz",
        )
        for name in (*positive, "lane_width_m", "ego_length_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(
                    f"CautiousRuleConfig.{name} must be finite and > 0, got {value!r}"
                )
        if not math.isfinite(self.camera_forward_m):
            raise ConfigError(
                f"CautiousRuleConfig.camera_forward_m must be finite, got {self.camera_forward_m!r}"
            )
        if not isinstance(self.clear_range, bool):
            raise ConfigError(
                f"CautiousRuleConfig.clear_range must be true or false, got {self.clear_range!r}"
            )
        if self.clear_range_reading not in CLEAR_RANGE_READINGS:
            raise ConfigError(
                f"CautiousRuleConfig.clear_range_reading must be one of {CLEAR_RANGE_READINGS}, "
                f"got {self.clear_range_reading!r}"
            )
        for name in ("min_gap_m", "mau_margin", "blind_hold_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(
                    f"CautiousRuleConfig.{name} must be finite and >= 0, got {value!r}"
                )
        if not (math.isfinite(self.clear_factor) and self.clear_factor >= 1):
            raise ConfigError(
                "CautiousRuleConfig.clear_factor must be finite and >= 1, "
                f"got {self.clear_factor!r}"
            )
        if not (isinstance(self.lanes_count, int) and self.lanes_count >= 1):
            raise ConfigError(
                f"CautiousRuleConfig.lanes_count must be an integer >= 1, got {self.lanes_count!r}"
            )

    @property
    def blind_hold_steps(self) -> int:
        """``blind_hold_s`` in decisions: ``ceil(blind_hold_s * policy_frequency_hz)``."""
        return int(math.ceil(self.blind_hold_s * self.policy_frequency_hz - 1e-9))


LEGACY_HOLD_FIELD = "blind_hold_steps"
"""The hold's field in decisions, as reports written before ``blind_hold_s`` record it."""


def rule_config(
    overrides: Mapping[str, Any], env_kwargs: Mapping[str, Any] | None = None
) -> CautiousRuleConfig:
    """The default ``CautiousRuleConfig`` with ``overrides`` (field name -> value) applied.

    ``env_kwargs``, the ``gym.make`` options of the env it will drive, sets
    ``policy_frequency_hz`` to the env's (a different one in ``overrides`` is
    refused). ValueError naming the unknown fields and the known ones, the
    field ``__post_init__`` refuses, or a value of the wrong type.
    """
    if env_kwargs is not None and "policy_frequency_hz" in env_kwargs:
        env_hz = float(env_kwargs["policy_frequency_hz"])
        given = overrides.get("policy_frequency_hz", env_hz)
        if float(given) != env_hz:
            raise ValueError(
                f"policy_frequency_hz={given!r} differs from the env's policy_frequency_hz="
                f"{env_kwargs['policy_frequency_hz']!r}; give it once, as --env-arg"
            )
        overrides = {**overrides, "policy_frequency_hz": env_hz}
    legacy_steps = None
    if LEGACY_HOLD_FIELD in overrides:
        # A report of the earlier rule: its hold was so many decisions of the env's rate,
        # converted once the rate is known to be valid.
        overrides = dict(overrides)
        legacy_steps = overrides.pop(LEGACY_HOLD_FIELD)
        if "blind_hold_s" in overrides:
            raise ValueError(f"give blind_hold_s or {LEGACY_HOLD_FIELD}, not both")
        if not (isinstance(legacy_steps, int) and legacy_steps >= 0):
            raise ValueError(f"{LEGACY_HOLD_FIELD} must be an integer >= 0, got {legacy_steps!r}")
    known = [f.name for f in fields(CautiousRuleConfig)]
    unknown = sorted(set(overrides) - set(known))
    if unknown:
        raise ValueError(f"unknown CautiousRuleConfig field(s) {unknown}; the fields: {known}")
    try:
        config = CautiousRuleConfig(**overrides)
    except TypeError as exc:  # a value of the wrong type, e.g. a string where a number goes
        raise ValueError(f"CautiousRuleConfig{dict(overrides)}: {exc}") from exc
    if legacy_steps is None:
        return config
    return replace(config, blind_hold_s=legacy_steps / config.policy_frequency_hz)


def desired_gap_m(
    speed_mps: np.ndarray | float, closing_mps: np.ndarray | float, config: CautiousRuleConfig
) -> np.ndarray:
    """IDM's desired bumper gap ``s0 + max(0, v T + v dv / (2 sqrt(a b)))`` (m); broadcasts."""
    v = np.asarray(speed_mps, dtype=np.float64)
    dv = np.asarray(closing_mps, dtype=np.float64)
    dynamic = v * config.time_headway_s + v * dv / (
        2.0 * math.sqrt(config.accel_mps2 * config.decel_mps2)
    )
    return config.min_gap_m + np.maximum(0.0, dynamic)


@dataclass(frozen=True)
class LaneGaps:
    """Per lane of ``LANE_OFFSETS`` (columns right, own, left), batched (B, 3).

    ``front_m``/``rear_m``: effective bumper gaps to the nearest object ahead /
    behind (inf when none); ``front_closing_mps``: how fast the ego closes on
    the one ahead; ``rear_closing_mps``: how fast the one behind closes on the ego.
    """

    front_m: np.ndarray
    rear_m: np.ndarray
    front_closing_mps: np.ndarray
    rear_closing_mps: np.ndarray


def lane_gaps(
    objects: np.ndarray, mask: np.ndarray, ego: np.ndarray, config: CautiousRuleConfig
) -> LaneGaps:
    """Effective gaps per lane (module docstring) from batched observation arrays.

    ``objects`` (B, K, F), ``mask`` (B, K), ``ego`` (B, 6), normalised as in
    ``mcff_gym.observation``.
    """
    valid = np.asarray(mask) > 0.5  # (B, K)
    o = np.asarray(objects, dtype=np.float64)
    dx = o[..., OBJ_DX] * DX_SCALE_M
    # The ego's lateral offset (positive left) moves every object relative to the lane centre.
    offset = np.asarray(ego, dtype=np.float64)[:, EGO_OFFSET] * config.lane_width_m
    y = o[..., OBJ_DY] * DY_SCALE_M + offset[:, None]
    length = o[..., OBJ_LENGTH] * LENGTH_SCALE_M
    width = o[..., OBJ_WIDTH] * WIDTH_SCALE_M
    half_x = o[..., OBJ_HALF_X] * MAX_HALF_WIDTH_M
    half_y = o[..., OBJ_HALF_Y] * MAX_HALF_WIDTH_M
    mau = o[..., OBJ_MAU] * MAX_HALF_WIDTH_M
    rel_vx = o[..., OBJ_VX] * MAX_SPEED_MPS
    gap = np.abs(dx) - 0.5 * (length + config.ego_length_m) - half_x - config.mau_margin * mau
    lanes = np.asarray(LANE_OFFSETS, dtype=np.float64) * config.lane_width_m  # (3,)
    reach = 0.5 * (config.lane_width_m + width) + half_y  # (B, K)
    occupies = valid[..., None] & (np.abs(y[..., None] - lanes) < reach[..., None])  # (B, K, 3)
    ahead = (dx > 0)[..., None]

    def nearest(selected: np.ndarray, closing: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gaps = np.where(selected, gap[..., None], np.inf)  # (B, K, 3)
        index = np.argmin(gaps, axis=1)  # (B, 3)
        best = np.take_along_axis(gaps, index[:, None, :], axis=1)[:, 0]
        speed = np.take_along_axis(closing[..., None].repeat(3, -1), index[:, None, :], axis=1)
        return best, np.where(np.isfinite(best), speed[:, 0], 0.0)

    front, front_closing = nearest(occupies & ahead, -rel_vx)
    rear, rear_closing = nearest(occupies & ~ahead, rel_vx)
    return LaneGaps(front, rear, front_closing, rear_closing)


def within_clear_range(
    gaps: LaneGaps, clear_range: np.ndarray, config: CautiousRuleConfig
) -> LaneGaps:
    """``gaps`` with each lane's front gap capped by its certified clear range.

    ``clear_range`` (B, 5) the observation's normalised ``"clear_range"``; the
    range ``R`` acts as a car just beyond it at the ego's speed (module
    docstring): front gap ``min(gap, R + x_cam - l_ego / 2)``, closing 0 where it binds.
    """
    virtual = certified_gap_m(clear_range, config)
    binds = virtual < gaps.front_m
    return LaneGaps(
        front_m=np.where(binds, virtual, gaps.front_m),
        rear_m=gaps.rear_m,
        front_closing_mps=np.where(binds, 0.0, gaps.front_closing_mps),
        rear_closing_mps=gaps.rear_closing_mps,
    )


def certified_gap_m(clear_range: np.ndarray, config: CautiousRuleConfig) -> np.ndarray:
    """(B, 3) gap ahead of the ego's front bumper that the clear range certifies (m).

    ``clear_range`` (B, 5) the observation's normalised ``"clear_range"``, whose
    range ``R`` is camera ``z``; per ``LANE_OFFSETS`` lane ``R + x_cam - l_ego / 2``.
    """
    ranges = np.asarray(clear_range, dtype=np.float64)[:, list(CLEAR_COLUMNS)]
    return ranges * CLEAR_RANGE_HORIZON_M + config.camera_forward_m - 0.5 * config.ego_length_m


def stopping_speed_mps(
    gap_m: np.ndarray, reaction_s: float, decel_mps2: float, min_gap_m: float
) -> np.ndarray:
    """Largest speed ``v`` (m/s) with ``v tau + v^2 / (2 b) <= gap - s0``; broadcasts.

    ``tau`` = ``reaction_s`` before braking starts, ``b`` = ``decel_mps2`` > 0; 0
    where the gap is under ``s0`` = ``min_gap_m``. The closed form of the quadratic:
    ``b (sqrt(tau^2 + 2 (gap - s0) / b) - tau)``, clipped at 0 (for a ``tau`` whose
    square underflows, the difference rounds below it).
    """
    room = np.maximum(np.asarray(gap_m, dtype=np.float64) - min_gap_m, 0.0)
    speed = decel_mps2 * (np.sqrt(reaction_s**2 + 2.0 * room / decel_mps2) - reaction_s)
    return np.maximum(speed, 0.0)


def decide(
    observation: dict[str, np.ndarray], config: CautiousRuleConfig, hold: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(B,) int64 meta-actions for a batched observation (module docstring's rules).

    ``hold`` (B, 3) int: decisions each lane stays unsafe (None: all 0). Returns the
    actions and the next ``hold``.
    """
    ego = np.asarray(observation["ego"], dtype=np.float64)
    gaps = lane_gaps(observation["objects"], observation["mask"], ego, config)
    speed = ego[:, EGO_SPEED] * MAX_SPEED_MPS
    cap = np.full((speed.shape[0], len(LANE_OFFSETS)), np.inf)  # (B, 3) speed each lane allows
    if config.clear_range:
        if "clear_range" not in observation:
            raise ValueError(
                "CautiousRuleConfig.clear_range needs the observation's 'clear_range' entry"
            )
        if config.clear_range_reading == "follow":
            gaps = within_clear_range(gaps, observation["clear_range"], config)
        else:
            cap = stopping_speed_mps(
                certified_gap_m(observation["clear_range"], config),
                1.0 / config.policy_frequency_hz,
                config.decel_mps2,
                config.min_gap_m,
            )
    lane = np.rint(ego[:, EGO_LANE] * max(1, config.lanes_count - 1))
    has_lane = np.stack(
        [lane < config.lanes_count - 1, np.ones_like(lane, dtype=bool), lane > 0], axis=1
    )  # right (higher index), own, left (lower index)
    desired = desired_gap_m(speed[:, None], gaps.front_closing_mps, config)  # (B, 3)
    rear_needed = config.min_gap_m + config.time_headway_s * np.maximum(0.0, gaps.rear_closing_mps)
    seen_clear = (gaps.front_m > config.clear_factor * desired) & (gaps.rear_m > rear_needed)
    previous = np.zeros_like(seen_clear, dtype=np.int64) if hold is None else np.asarray(hold)
    next_hold = np.where(seen_clear, np.maximum(previous - 1, 0), config.blind_hold_steps)
    safe = has_lane & seen_clear & (previous == 0) & (speed[:, None] <= cap + 0.5)
    right, own, left = 0, 1, 2
    brake = gaps.front_m[:, own] < desired[:, own]
    clear = gaps.front_m[:, own] > config.clear_factor * desired[:, own]
    target = np.minimum(config.target_speed_mps, cap[:, own])
    slow = speed < target - 0.5
    fast = speed > target + 0.5
    conditions = [
        brake & safe[:, right],
        brake & safe[:, left],
        brake | fast,
        safe[:, right],
        ~clear & slow & safe[:, left],
        clear & slow,
    ]
    choices = [
        ACTION_INDEX["LANE_RIGHT"],
        ACTION_INDEX["LANE_LEFT"],
        ACTION_INDEX["SLOWER"],
        ACTION_INDEX["LANE_RIGHT"],
        ACTION_INDEX["LANE_LEFT"],
        ACTION_INDEX["FASTER"],
    ]
    actions = np.select(conditions, choices, default=ACTION_INDEX["IDLE"]).astype(np.int64)
    return actions, next_hold


class CautiousRulePolicy:
    """IDM-style gap keeping where the gap is shrunk by the calibrated bounds and MAU."""

    def __init__(self, config: CautiousRuleConfig | None = None) -> None:
        self.config = CautiousRuleConfig() if config is None else config

    def predict(
        self,
        observation: dict[str, Any],
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(action, state)`` like SB3's recurrent policies: action shape () for one
        observation, (B,) for a batch; ``state`` (B, 3) the lanes' hold counters, to pass
        back with the next observation (None, or ``episode_start`` true, starts afresh)."""
        batch = batch_size(observation)
        single = batch is None
        if single:
            keys = ("ego", "objects", "mask", "clear_range")  # decide() reads what it needs
            observation = {k: np.asarray(observation[k])[None] for k in keys if k in observation}
        hold = None if state is None else np.array(state, dtype=np.int64).reshape(-1, 3)
        if hold is not None and episode_start is not None:
            starts = np.asarray(episode_start, dtype=bool).reshape(-1)
            hold[starts] = 0
        actions, next_hold = decide(observation, self.config, hold)
        return (actions.reshape(()) if single else actions), next_hold
