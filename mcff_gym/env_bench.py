"""``mcff env bench``: MCFFDrive-v0 throughput beside highway-env's ``highway-fast-v0``.

One run times, on the same machine and in the same process:

1. ``highway-fast-v0`` (highway-env's own fast preset, the yardstick of the speed targets);
2. ``MCFFDrive-v0`` with the chosen perception (default ``"mcff"``: render,
   LiDAR, degradation, detector, observation);
3. unless that already is it, ``MCFFDrive-v0`` with ``perception="oracle"``
   (the simulation and sensors without the detector).

Every env gets the same seeded action sequence (``policy="random"``: uniform
over the five meta-actions; ``"idle"``: always IDLE) and the same traffic size
where it is overridden. Only ``env.step`` is timed (``time.perf_counter``);
resets after an episode ends and ``warmup`` untimed steps after the first
reset are excluded, so lazy initialisation does not count. The per-stage
breakdown is the mean of the env's ``info["timings_ms"]`` over the timed steps;
``other`` is the rest of the measured step (Gymnasium's wrappers, info assembly).

torch runs on ``threads`` intra-op threads (default 1: the speed targets are
for one core), a process-wide setting made by the entry point.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

from detector.errors import ConfigError
from mcff_gym import PERCEPTION_MODES as PERCEPTIONS

POLICIES: tuple[str, ...] = ("random", "idle")
N_META_ACTIONS = 5
IDLE = 1
"""highway-env's DiscreteMetaAction: 0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER."""
TARGET_RATIO = 0.5
"""Target: full perception at least half of highway-fast-v0's steps/s on one core."""
TARGET_ORACLE_RATIO = 1.0
"""Target: oracle perception at least as fast as highway-fast-v0."""


@dataclass(frozen=True)
class EnvBenchConfig:
    """What ``mcff env bench`` measures."""

    steps: int = 200
    """Timed steps per env, >= 1."""
    warmup: int = 3
    """Untimed steps after the first reset, >= 0."""
    perception: Literal["mcff", "oracle", "blind"] = "mcff"
    """Perception mode of the main MCFFDrive-v0 run."""
    compare_oracle: bool = True
    """Also time ``perception="oracle"`` (skipped when that is the main run)."""
    threads: int = 1
    """torch intra-op threads, >= 1."""
    seed: int = 0
    """Seed of the action sequence and of every env's first reset, >= 0."""
    policy: Literal["random", "idle"] = "random"
    """Action sequence shared by all envs."""
    vehicles_count: int | None = None
    """Other vehicles in both sims (None: each env's default), >= 0."""
    lanes_count: int | None = None
    """Lanes in both sims (None: each env's default), >= 1."""
    detector_checkpoint: str = "default"
    """Detector checkpoint for the mcff and blind runs (path or ``"default"``)."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Further ``gym.make("MCFFDrive-v0", **env_kwargs)`` keys (e.g. ``weather``)."""

    def __post_init__(self) -> None:
        for name, low in (("steps", 1), ("warmup", 0), ("threads", 1), ("seed", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ConfigError(
                    f"EnvBenchConfig.{name} must be an integer >= {low}, got {value!r}"
                )
        for name, low in (("vehicles_count", 0), ("lanes_count", 1)):
            value = getattr(self, name)
            if value is not None and (
                isinstance(value, bool) or not isinstance(value, int) or value < low
            ):
                raise ConfigError(
                    f"EnvBenchConfig.{name} must be None or an integer >= {low}, got {value!r}"
                )
        if self.perception not in PERCEPTIONS:
            raise ConfigError(
                f"EnvBenchConfig.perception must be one of {PERCEPTIONS}, got {self.perception!r}"
            )
        if self.policy not in POLICIES:
            raise ConfigError(
                f"EnvBenchConfig.policy must be one of {POLICIES}, got {self.policy!r}"
            )


@dataclass(frozen=True)
class EnvTiming:
    """Throughput of one env over ``steps`` timed steps."""

    env_id: str
    steps: int
    seconds: float
    steps_per_s: float
    ms_per_step: float
    episodes_ended: int
    """Episodes that terminated or were truncated during the timed steps."""
    stages_ms: dict[str, float] = field(default_factory=dict)
    """Mean ``info["timings_ms"]`` per stage, plus ``other`` (the untimed rest)."""
    perception: str | None = None


@dataclass(frozen=True)
class BenchResult:
    """Everything ``mcff env bench --json`` writes."""

    config: dict[str, Any]
    machine: dict[str, Any]
    highway_fast: EnvTiming
    mcff: EnvTiming
    ratio: float
    """``mcff.steps_per_s / highway_fast.steps_per_s``."""
    oracle: EnvTiming | None
    oracle_ratio: float | None
    targets: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def action_sequence(policy: str, steps: int, rng: np.random.Generator) -> np.ndarray:
    """(steps,) int64 meta-actions: uniform random from ``rng``, or all IDLE."""
    if policy == "random":
        return rng.integers(0, N_META_ACTIONS, size=steps)
    if policy == "idle":
        return np.full(steps, IDLE, dtype=np.int64)
    raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")


def mean_stage_ms(timings: Iterable[dict[str, float]]) -> dict[str, float]:
    """Mean of each stage over steps' ``info["timings_ms"]`` (stages missing in a step count 0)."""
    rows = list(timings)
    if not rows:
        return {}
    # The env's stages in pipeline order, then any other keys; the env's "total" is left
    # out (the step time is measured here).
    from mcff_gym.drive_env import TIMING_STAGES

    keys = [k for k in TIMING_STAGES if any(k in r for r in rows)]
    keys += sorted({k for r in rows for k in r} - set(TIMING_STAGES) - {"total"})
    return {k: float(np.mean([float(r.get(k, 0.0)) for r in rows])) for k in keys}


def time_env(
    make_env: Callable[[], Any],
    actions: np.ndarray,
    seed: int,
    warmup_actions: np.ndarray,
    env_id: str,
    perception: str | None = None,
    progress: bool = False,
) -> EnvTiming:
    """Step a fresh env through ``warmup_actions`` (untimed), then ``actions``, timing ``step``.

    The env is reset with ``seed`` and again (unseeded, continuing its own
    generator) whenever an episode ends; resets are not timed.
    """
    env = make_env()
    try:
        env.reset(seed=seed)
        for action in warmup_actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        seconds = 0.0
        ended = 0
        timings: list[dict[str, float]] = []
        steps = range(len(actions))
        if progress:
            from tqdm import tqdm

            steps = tqdm(steps, desc=env_id if perception is None else f"{env_id} ({perception})")
        for i in steps:
            start = time.perf_counter()
            _, _, terminated, truncated, info = env.step(actions[i])
            seconds += time.perf_counter() - start
            if "timings_ms" in info:
                timings.append(dict(info["timings_ms"]))
            if terminated or truncated:
                ended += 1
                env.reset()
    finally:
        env.close()
    n = len(actions)
    ms_per_step = 1e3 * seconds / n
    stages = mean_stage_ms(timings)
    if stages:
        stages["other"] = max(0.0, ms_per_step - sum(stages.values()))
    return EnvTiming(
        env_id=env_id,
        steps=n,
        seconds=seconds,
        steps_per_s=n / seconds if seconds > 0 else float("inf"),
        ms_per_step=ms_per_step,
        episodes_ended=ended,
        stages_ms=stages,
        perception=perception,
    )


def _highway_fast_maker(config: EnvBenchConfig) -> Callable[[], Any]:
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers highway-fast-v0)

    overrides: dict[str, Any] = {}
    if config.vehicles_count is not None:
        overrides["vehicles_count"] = config.vehicles_count
    if config.lanes_count is not None:
        overrides["lanes_count"] = config.lanes_count
    return lambda: gym.make("highway-fast-v0", config=overrides, disable_env_checker=True)


def _mcff_maker(config: EnvBenchConfig, perception: str) -> Callable[[], Any]:
    import gymnasium as gym

    import mcff_gym  # noqa: F401  (registers MCFFDrive-v0)

    kwargs: dict[str, Any] = {"perception": perception, **config.env_kwargs}
    if perception != "oracle":
        kwargs["detector_checkpoint"] = config.detector_checkpoint
        kwargs["detector_threads"] = config.threads
    if config.vehicles_count is not None:
        kwargs["vehicles_count"] = config.vehicles_count
    if config.lanes_count is not None:
        kwargs["lanes_count"] = config.lanes_count
    return lambda: gym.make("MCFFDrive-v0", disable_env_checker=True, **kwargs)


def machine_info(threads: int) -> dict[str, Any]:
    """Where the figures were measured (for ``docs/performance.md``)."""
    import torch

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "torch_threads": threads,
    }


def run_bench(config: EnvBenchConfig, progress: bool = True) -> BenchResult:
    """Time highway-fast-v0, MCFFDrive-v0 (``config.perception``) and, optionally, oracle."""
    import torch

    torch.set_num_threads(config.threads)
    actions = action_sequence(
        config.policy, config.warmup + config.steps, np.random.default_rng(config.seed)
    )
    warmup, timed = actions[: config.warmup], actions[config.warmup :]

    def measure(make: Callable[[], Any], env_id: str, perception: str | None) -> EnvTiming:
        return time_env(make, timed, config.seed, warmup, env_id, perception, progress)

    highway = measure(_highway_fast_maker(config), "highway-fast-v0", None)
    main = measure(_mcff_maker(config, config.perception), "MCFFDrive-v0", config.perception)
    oracle = None
    if config.compare_oracle and config.perception != "oracle":
        oracle = measure(_mcff_maker(config, "oracle"), "MCFFDrive-v0", "oracle")
    return BenchResult(
        config=asdict(config),
        machine=machine_info(config.threads),
        highway_fast=highway,
        mcff=main,
        ratio=main.steps_per_s / highway.steps_per_s,
        oracle=oracle,
        oracle_ratio=None if oracle is None else oracle.steps_per_s / highway.steps_per_s,
        targets={"ratio": TARGET_RATIO, "oracle_ratio": TARGET_ORACLE_RATIO},
    )
