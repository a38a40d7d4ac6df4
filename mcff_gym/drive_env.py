"""MCFFDrive-v0: highway driving with the MCFF detector in the loop.

One step (docs/design.md §6)::

    action -> traffic.step -> sensors.capture (scene sync, camera, LiDAR, ground truth,
           degradation) -> perception (detector, optional ACI) -> tracking -> observation
           -> reward / cost / termination (ground truth) -> info
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterator, Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from detector.errors import ConfigError
from mcff_gym.drive_config import DriveConfig
from mcff_gym.observation import (
    CLEAR_LANE_OFFSETS,
    EgoDetections,
    EgoState,
    boxes_camera_to_ego,
    build_observation,
    detections_in_ego,
    lane_clear_range_m,
    observation_space,
)
from mcff_gym.perception import Perception, PerceptionResult
from mcff_gym.reward import cost, reward, time_to_collision
from mcff_gym.sensing.degradation import Degradation
from mcff_gym.sensing.rig import ego_from_camera
from mcff_gym.sensing.sensors import Capture, SensorSuite
from mcff_gym.tracking import Tracker
from mcff_gym.world.traffic import LANE_WIDTH_M, Traffic, TrafficState, lane_center_y_m

TIMING_STAGES: tuple[str, ...] = (
    "traffic",
    "scene_sync",
    "camera",
    "lidar",
    "ground_truth",
    "degradation",
    "detector",
    "coverage",
    "tracking",
    "observation",
    "reward",
)
"""Keys of ``info["timings_ms"]`` (plus ``"total"``), in pipeline order."""

_SEED_BOUND = 2**63 - 1


class StepTimings(Mapping[str, float]):
    """Read-only ``{stage: milliseconds}`` of one step (``info["timings_ms"]``).

    Wall-clock times are measurements, not state: two of them compare equal
    when they time the same stages, so that determinism checks (Gymnasium's
    ``check_env`` compares infos of same-seed steps) compare the simulation
    only. ``dict(timings)`` gives the plain numbers.
    """

    def __init__(self, values: dict[str, float]) -> None:
        self._values = {k: float(v) for k, v in values.items()}

    def __getitem__(self, key: str) -> float:
        return self._values[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, StepTimings) and self._values.keys() == other._values.keys()

    def __hash__(self) -> int:
        return hash(tuple(self._values))

    def __repr__(self) -> str:
        return f"StepTimings({self._values!r})"


def _has_display() -> bool:
    """Whether a window can be opened: any platform but Linux, or a Linux X11/Wayland session."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class MCFFDriveEnv(gym.Env[dict[str, np.ndarray], Any]):
    """Highway driving on what a conformal camera-LiDAR fusion detector sees.

    ## Description

    highway-env traffic (IDM / MOBIL vehicles on a straight multi-lane road)
    is mirrored into a pybullet scene that renders the ego's RGB camera and
    casts its LiDAR; sensor degradation (fog, night, rain, camera failure,
    LiDAR dropout) is applied; the MCFF detector turns the frame into 3D
    boxes with calibrated bounds, NMI and MAU. Configure with
    ``gym.make("MCFFDrive-v0", **DriveConfig fields)``.

    ## Action Space

    ``Discrete(5)`` highway-env meta-actions (default) or ``Box(-1, 1, (2,))``
    ``(acceleration, steering)`` with ``action_type="continuous"``
    (positive steering turns left).

    | Num | Action     |
    |-----|------------|
    | 0   | LANE_LEFT  |
    | 1   | IDLE       |
    | 2   | LANE_RIGHT |
    | 3   | FASTER     |
    | 4   | SLOWER     |

    ## Observation Space

    A ``spaces.Dict`` (``mcff_gym.observation``): ``"ego"`` (6,), ``"objects"``
    (K, 14) nearest first, ``"mask"`` (K,), ``"scene"`` (3,), ``"clear_range"``
    (5,) per lane, ``"sensor_condition"`` (11,), optionally
    ``"rgb"``, ``"lidar"``, ``"lidar_count"``. All float32 (rgb uint8,
    lidar_count int64), finite and inside the declared boxes.

    ## Rewards

    ``mcff_gym.reward``: normalised speed over ``speed_range_mps`` plus a
    right-lane term while on the road, plus ``collision_weight`` on a crash;
    no survival bonus. ``info["cost"]`` is the Safety-Gymnasium cost.

    ## Episode End

    Terminated when the ego crashes; truncated at ``duration_s``, after
    ``config.max_episode_steps = ceil(duration_s * policy_frequency_hz)`` decisions.
    The ids register no ``max_episode_steps``: the env itself truncates.

    ## Info

    Every value is a plain Python scalar or string, a read-only mapping, or an
    array whose shape is fixed by the configuration, so that Gymnasium's vector
    envs can stack them (``gymnasium.make_vec``, ``AsyncVectorEnv``):

    - ``cost`` (float, 0 or 1), ``crashed`` (bool), ``speed_mps``, ``progress_m``,
      ``mean_speed_mps``, ``time_s``, ``ttc_s`` (floats; ``ttc_s`` is ``inf`` when
      nothing closes in ahead), ``detections`` (int), ``weather`` (str),
      ``severity`` (float);
    - ``gt_boxes`` (vehicles_count + stalled_vehicles, 7) float64 ego-frame ``x, y,
      z (centre), l, w, h, yaw`` of the camera-visible vehicles in rows ``0 .. gt_count - 1``,
      zeros below; ``gt_count`` (int) the number of them
      (``info["gt_boxes"][: info["gt_count"]]``);
    - ``timings_ms``, ``detector_timings_ms`` (:class:`StepTimings`);
    - present only where defined (a vector env's ``infos["_coverage"]`` etc.
      say which envs have them): ``coverage`` (float; absent when nothing
      matched), ``running_coverage`` (float; absent before the episode's first
      match), ``aci_alpha_t`` (float; absent without ACI or during its warm-up),
      ``lidar_points`` (int; absent when no LiDAR is simulated, the pixel-free
      oracle).
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 1}

    def __init__(
        self, render_mode: str | None = None, config: DriveConfig | None = None, **kwargs: Any
    ) -> None:
        if config is not None and kwargs:
            raise TypeError(
                f"give either config or keyword options, not both (got {sorted(kwargs)})"
            )
        self.config = config if config is not None else DriveConfig.from_kwargs(**kwargs)
        if render_mode == "human" and not _has_display():
            # matplotlib would fall back on a non-interactive backend and show nothing.
            raise ConfigError(
                "render_mode='human' needs a display, and this machine has none (no DISPLAY "
                "or WAYLAND_DISPLAY): use render_mode='rgb_array' and save the frames"
            )
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        self.render_mode = render_mode
        # The class lists "human" (so that gym.make passes it here, to be refused
        # headless, instead of wrapping the env in its own HumanRendering); an
        # instance lists it only where a window can open, for the env checkers.
        modes = [m for m in self.metadata["render_modes"] if m != "human" or _has_display()]
        self.metadata = {
            **self.metadata,
            "render_modes": modes,
            "render_fps": self.config.policy_frequency_hz,
        }
        cfg = self.config
        self._closed = False
        self.traffic: Traffic | None = None
        self.sensors: SensorSuite | None = None
        try:
            self.traffic = Traffic(cfg.traffic)
            self.sensors = SensorSuite(cfg.scene, cfg.camera, cfg.lidar, cfg.rig)
            self.perception = Perception(cfg)
        except BaseException:
            self.close()
            raise
        self.tracker = Tracker(cfg.tracking)
        self.action_space: spaces.Space = self.traffic.action_space
        self.observation_space = observation_space(cfg)  # type: ignore[assignment]
        self._ego_from_camera = ego_from_camera(cfg.rig)
        # The oracle reads only the labels: unless its observation carries the raw
        # sensors, its frames are labelled from geometry (SensorSuite.capture(
        # with_sensors=False)) and render() draws the camera on demand.
        self._render_sensors = cfg.perception != "oracle" or cfg.include_raw_sensors
        self._degradation: Degradation | None = None
        self._state: TrafficState | None = None
        self._start_x = 0.0
        self._steps = 0
        self._episode_seed = 0
        self.last_capture: Capture | None = None
        """The latest step's sensors and ground truth (for rendering)."""
        self.last_perception: PerceptionResult | None = None
        self._last_ego: EgoState | None = None
        self._last_clear_range_m: np.ndarray | None = None
        """The latest observation's clear range per lane, metres (for rendering)."""
        self._window: Any = None

    # --- episode ----------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        traffic, sensors = self._require_open()
        traffic_seed, degradation_seed, severity_seed, episode_seed = self.np_random.integers(
            0, _SEED_BOUND, size=4
        )
        severity = float(np.random.default_rng(severity_seed).uniform(0.0, 1.0))
        self._degradation = Degradation(self.config.degradation(severity))
        self._degradation.reset(np.random.default_rng(degradation_seed))
        self._episode_seed = int(episode_seed)
        self.tracker.reset()
        self.perception.reset()
        self._steps = 0
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        state = traffic.reset(np.random.default_rng(traffic_seed))
        timings["traffic"] = 1e3 * (time.perf_counter() - t0)
        self._start_x = float(state.position_m[0, 0])
        obs, info = self._observe(state, timings, t0)
        return obs, info

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        traffic, _ = self._require_open()
        if self._state is None:
            raise RuntimeError("MCFFDriveEnv.step called before reset")
        action = self._checked_action(action)
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        state = traffic.step(action)
        timings["traffic"] = 1e3 * (time.perf_counter() - t0)
        self._steps += 1
        obs, info = self._observe(state, timings, t0)

        t1 = time.perf_counter()
        cfg = self.config
        step_reward = float(
            reward(
                state.speed_mps[0],
                state.crashed,
                int(state.lane_index[0]),
                cfg.lanes_count,
                state.on_road,
                cfg.reward,
            )
        )
        terminated = bool(state.crashed)
        truncated = bool(state.time_s >= cfg.duration_s - 1e-9)
        timings["reward"] = 1e3 * (time.perf_counter() - t1)
        timings["total"] = 1e3 * (time.perf_counter() - t0)
        info["timings_ms"] = StepTimings(timings)
        if self.render_mode == "human":
            self.render()
        return obs, step_reward, terminated, truncated, info

    def _observe(
        self, state: TrafficState, timings: dict[str, float], t0: float
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Sensors -> perception -> tracking -> observation, and the step's info."""
        _, sensors = self._require_open()
        assert self._degradation is not None
        cfg = self.config
        capture = sensors.capture(
            f"{self._steps:06d}",
            state,
            self._degradation,
            seed=self._episode_seed,
            with_sensors=self._render_sensors,
        )
        timings.update(capture.timings_ms)
        percept = self.perception.perceive(capture.frame, capture.truth.corners)
        timings.update(percept.timings_ms)

        t1 = time.perf_counter()
        detections = detections_in_ego(percept.detections, sensors.calib, cfg.rig)
        velocities = self.tracker.update(
            detections.centre_m[:, :2], float(state.heading_rad[0]), 1.0 / cfg.policy_frequency_hz
        )
        t2 = time.perf_counter()
        ego = self._ego_state(state)
        oracle = cfg.perception == "oracle"
        clear_range_m = lane_clear_range_m(
            percept.detections, ego, sensors.calib, cfg.rig, oracle=oracle
        )
        obs = build_observation(
            ego,
            detections,
            velocities,
            cfg,
            rgb=capture.frame.image,
            points=capture.frame.points,
            clear_range_m=clear_range_m,
            # The oracle reads no sensors: its condition is the documented zeros.
            condition=None if oracle else percept.detections.condition,
        )
        self._last_ego = ego
        self._last_clear_range_m = clear_range_m
        t3 = time.perf_counter()
        timings["tracking"] = 1e3 * (t2 - t1)
        timings["observation"] = 1e3 * (t3 - t2)
        self._state = state
        self.last_capture = capture
        self.last_perception = percept
        info = self._info(state, capture, percept, detections, timings)
        timings.setdefault("reward", 0.0)
        timings["total"] = 1e3 * (time.perf_counter() - t0)
        info["timings_ms"] = StepTimings(timings)
        return obs, info

    def _ego_state(self, state: TrafficState) -> EgoState:
        lane = int(state.lane_index[0])
        return EgoState(
            speed_mps=float(state.speed_mps[0]),
            heading_rad=float(state.heading_rad[0]),
            lane_index=lane,
            lanes_count=self.config.lanes_count,
            lateral_offset_m=float(state.position_m[0, 1] - lane_center_y_m(lane)),
            lane_width_m=LANE_WIDTH_M,
            time_remaining=float(np.clip(1.0 - state.time_s / self.config.duration_s, 0.0, 1.0)),
        )

    def _info(
        self,
        state: TrafficState,
        capture: Capture,
        percept: PerceptionResult,
        detections: EgoDetections,
        timings: dict[str, float],
    ) -> dict[str, Any]:
        cfg = self.config
        ttc = time_to_collision(
            state.position_m, state.heading_rad, state.speed_mps, state.length_m, state.width_m
        )
        progress = float(state.position_m[0, 0]) - self._start_x
        meta = capture.frame.meta
        assert meta is not None
        gt_count, gt_boxes = self._padded_gt_boxes(
            boxes_camera_to_ego(capture.truth.labels.boxes, capture.frame.calib, cfg.rig)
        )
        info: dict[str, Any] = {
            "cost": float(cost(state.crashed, ttc, cfg.ttc_threshold_s)),
            "crashed": bool(state.crashed),
            "speed_mps": float(state.speed_mps[0]),
            "progress_m": progress,
            "mean_speed_mps": progress / state.time_s if state.time_s > 0 else 0.0,
            "time_s": float(state.time_s),
            "ttc_s": float(ttc),
            "gt_boxes": gt_boxes,
            "gt_count": gt_count,
            "detections": len(detections),
            "weather": meta.weather,
            "severity": float(meta.severity),
            "detector_timings_ms": StepTimings(percept.detector_timings_ms),
        }
        # Values that are undefined at a step are left out rather than set to None:
        # Gymnasium's vector envs stack each key into an array typed by the first
        # env's value, so a float in one env and None in another cannot be stacked;
        # a missing key is what their ``infos["_key"]`` masks are for.
        optional = {
            "coverage": percept.coverage,
            "running_coverage": self.perception.running_coverage,
            "aci_alpha_t": percept.alpha_t,
            # Left out, not 0, when no LiDAR was simulated (the oracle): nothing was lost.
            "lidar_points": len(capture.frame.points) if self._render_sensors else None,
        }
        info.update({key: value for key, value in optional.items() if value is not None})
        return info

    def _padded_gt_boxes(self, boxes: np.ndarray) -> tuple[int, np.ndarray]:
        """(G, 7) ego-frame boxes -> G and the (vehicles_count + stalled_vehicles, 7) array
        holding them in rows 0 .. G - 1, zeros below.

        A fixed shape, so that vector envs can stack ``info["gt_boxes"]``; at most
        that many other vehicles exist, so no box is ever cut.
        """
        capacity = self.config.vehicles_count + self.config.stalled_vehicles
        count = len(boxes)
        if count > capacity:
            raise RuntimeError(
                f"{count} ground-truth boxes but only {capacity} other vehicles "
                "(vehicles_count + stalled_vehicles)"
            )
        padded = np.zeros((capacity, 7), dtype=np.float64)
        padded[:count] = boxes
        return count, padded

    def _checked_action(self, action: Any) -> Any:
        space = self.action_space
        if isinstance(space, spaces.Box):
            array = np.asarray(action, dtype=np.float32)
            if array.shape != space.shape or not space.contains(array):
                raise ValueError(
                    f"action must lie in {space} (acceleration, steering), got {action!r}"
                )
            return array
        if isinstance(action, np.ndarray) and action.shape == (1,):
            action = action[0]
        if not space.contains(action):
            raise ValueError(f"action must be an integer in {space}, got {action!r}")
        return int(action)

    # --- rendering -----------------------------------------------------------------

    def render(self) -> np.ndarray | None:
        """The camera image with boxes beside a bird's-eye panel (``mcff_gym.rendering``)."""
        if self.render_mode is None:
            gym.logger.warn(
                "MCFFDriveEnv.render() called without a render_mode; "
                "pass render_mode='rgb_array' or 'human' to gym.make"
            )
            return None
        if self.last_capture is None or self.last_perception is None:
            raise RuntimeError("MCFFDriveEnv.render called before reset")
        from detector.boxes.geometry import boxes_to_corners
        from mcff_gym.rendering import render_scene

        capture = self.last_capture
        if capture.camera is None:
            # The pixel-free oracle: the camera of this very step, rendered now. The
            # degradation draws noise for it, which no observation depends on.
            _, sensors = self._require_open()
            assert self._state is not None and self._degradation is not None
            capture = sensors.capture(
                capture.frame.frame_id, self._state, self._degradation, seed=self._episode_seed
            )
            self.last_capture = capture
        image = render_scene(
            capture.frame.image,
            capture.frame.calib,
            boxes_to_corners(capture.truth.labels.boxes),
            self.last_perception.detections,
            boxes_camera_to_ego(capture.truth.labels.boxes, capture.frame.calib, self.config.rig),
            self._ego_from_camera,
            clear=self._clear_bands(),
        )
        if self.render_mode == "human":
            self._show(image)
            return None
        return image

    def _clear_bands(self) -> np.ndarray | None:
        """The latest clear range as bird's-eye bands (``mcff_gym.rendering.clear_bands``)."""
        from mcff_gym.rendering import clear_bands

        ego, ranges = self._last_ego, self._last_clear_range_m
        if ego is None or ranges is None:
            return None
        # Lane centres across the ego (its offset in the lane counted, its small
        # heading not: the bands run along the ego's x, as the corridors do).
        centres = np.asarray(CLEAR_LANE_OFFSETS) * ego.lane_width_m - ego.lateral_offset_m
        return clear_bands(centres, ego.lane_width_m, ranges, self.config.rig.camera_position_m[0])

    def _show(self, image: np.ndarray) -> None:
        import matplotlib.pyplot as plt

        if self._window is None:
            plt.ion()
            figure, axes = plt.subplots()
            axes.set_axis_off()
            self._window = (figure, axes.imshow(image))
        else:
            self._window[1].set_data(image)
        self._window[0].canvas.draw_idle()
        plt.pause(0.001)

    # --- lifetime -------------------------------------------------------------------

    def _require_open(self) -> tuple[Traffic, SensorSuite]:
        if self._closed or self.traffic is None or self.sensors is None:
            raise RuntimeError("MCFFDriveEnv is closed")
        return self.traffic, self.sensors

    def close(self) -> None:
        """Release the pybullet client, highway-env and any window (safe to call twice)."""
        self._closed = True
        if self.sensors is not None:
            self.sensors.close()
        if self.traffic is not None:
            self.traffic.close()
        if self._window_open():
            import matplotlib.pyplot as plt

            plt.close(self._window[0])
        self._window = None

    def _window_open(self) -> bool:
        return getattr(self, "_window", None) is not None
