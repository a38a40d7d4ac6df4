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

With ``train_throughput`` it also times SB3 PPO training on both envs
(:func:`time_training`): environment steps per second of ``model.learn``,
rollouts and updates together, once with one env in the learner's process
(``DummyVecEnv``) and once with ``train_workers`` ``SubprocVecEnv`` workers. One
rollout of warm-up is run first and not timed (env start-up, the first
backward pass). The policy is SB3's default for the observation space
(``MlpPolicy`` for highway-fast-v0's kinematics array, ``MultiInputPolicy``
for MCFFDrive-v0's Dict) unless the caller passes a features extractor for
MCFFDrive-v0 (``mcff env bench`` passes the agents' ``ObjectSetExtractor``).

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
    train_throughput: bool = False
    """Also time SB3 PPO training on both envs (:func:`time_training`)."""
    train_steps: int = 1024
    """Timed training steps per measurement, >= 1 (rounded up to whole rollouts)."""
    train_n_steps: int = 128
    """PPO's rollout length per env, >= 2."""
    train_workers: int = 2
    """``SubprocVecEnv`` workers of the second measurement, >= 2."""

    def __post_init__(self) -> None:
        for name, low in (
            ("steps", 1),
            ("warmup", 0),
            ("threads", 1),
            ("seed", 0),
            ("train_steps", 1),
            ("train_n_steps", 2),
            ("train_workers", 2),
        ):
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
class TrainTiming:
    """SB3 PPO training throughput on one env kind: env steps per second of ``learn``."""

    env_id: str
    perception: str | None
    n_envs: int
    vec_env: str
    """``"dummy"`` (the envs in the learner's process) or ``"subproc"`` (one process each)."""
    policy: str
    """SB3 policy and features extractor, e.g. ``MultiInputPolicy(ObjectSetExtractor)``."""
    n_steps: int
    rollouts: int
    """Timed rollouts, each followed by PPO's update (10 epochs over it)."""
    steps: int
    """Timed environment steps, ``rollouts * n_steps * n_envs``."""
    seconds: float
    steps_per_s: float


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
    training: list[TrainTiming] | None = None
    """With ``train_throughput``: highway-fast-v0 and MCFFDrive-v0, 1 env then workers."""
    training_ratios: dict[str, float] | None = None
    """MCFFDrive-v0's training steps/s over highway-fast-v0's, keyed by ``n_envs``."""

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


def time_training(
    make_env: Callable[[], Any],
    n_envs: int,
    steps: int,
    n_steps: int,
    seed: int,
    env_id: str,
    perception: str | None = None,
    subproc: bool = False,
    features_extractor: type | None = None,
) -> TrainTiming:
    """Time SB3 PPO's ``learn`` over at least ``steps`` env steps on ``n_envs`` envs.

    The envs are ``make_env()`` (pickled to each worker with ``subproc``). One
    untimed rollout and update come first; then ``ceil(steps / (n_steps * n_envs))``
    rollouts are timed with ``time.perf_counter``, each with its PPO update (SB3's
    defaults: 10 epochs of minibatches of 64, clipped to the rollout). The learner
    runs on the CPU with this process's torch threads.
    """
    from gymnasium import spaces
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    vec_cls: type[DummyVecEnv] | type[SubprocVecEnv] = SubprocVecEnv if subproc else DummyVecEnv
    env = make_vec_env(make_env, n_envs=n_envs, seed=seed, vec_env_cls=vec_cls)
    try:
        dict_obs = isinstance(env.observation_space, spaces.Dict)
        policy = "MultiInputPolicy" if dict_obs else "MlpPolicy"
        policy_kwargs: dict[str, Any] = {}
        if dict_obs and features_extractor is not None:
            policy_kwargs["features_extractor_class"] = features_extractor
        rollout = n_steps * n_envs
        model = PPO(
            policy,
            env,
            n_steps=n_steps,
            batch_size=min(64, rollout),
            seed=seed,
            device="cpu",
            verbose=0,
            policy_kwargs=policy_kwargs,
        )
        model.learn(total_timesteps=rollout)  # warm-up: start-up and the first update
        before = model.num_timesteps
        rollouts = -(-steps // rollout)
        start = time.perf_counter()
        model.learn(total_timesteps=rollouts * rollout, reset_num_timesteps=False)
        seconds = time.perf_counter() - start
        timed = model.num_timesteps - before
    finally:
        env.close()
    extractor = policy_kwargs.get("features_extractor_class")
    return TrainTiming(
        env_id=env_id,
        perception=perception,
        n_envs=n_envs,
        vec_env="subproc" if subproc else "dummy",
        policy=policy if extractor is None else f"{policy}({extractor.__name__})",
        n_steps=n_steps,
        rollouts=timed // rollout,
        steps=timed,
        seconds=seconds,
        steps_per_s=timed / seconds if seconds > 0 else float("inf"),
    )


def _highway_fast_maker(config: EnvBenchConfig) -> Callable[[], Any]:
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers highway-fast-v0)

    overrides: dict[str, Any] = {}
    if config.vehicles_count is not None:
        overrides["vehicles_count"] = config.vehicles_count
    if config.lanes_count is not None:
        overrides["lanes_count"] = config.lanes_count
    # The module prefix makes a subprocess worker import highway_env, which registers the id.
    return lambda: gym.make(
        "highway_env:highway-fast-v0", config=overrides, disable_env_checker=True
    )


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
    return lambda: gym.make("mcff_gym:MCFFDrive-v0", disable_env_checker=True, **kwargs)


def run_training_bench(
    config: EnvBenchConfig, features_extractor: type | None = None
) -> tuple[list[TrainTiming], dict[str, float]]:
    """:func:`time_training` of highway-fast-v0 and MCFFDrive-v0 (``config.perception``)
    with one env, then ``config.train_workers`` subprocess workers; returns the timings
    and MCFFDrive-v0's steps/s over highway-fast-v0's per env count."""
    envs = (
        (_highway_fast_maker(config), "highway-fast-v0", None, None),
        (_mcff_maker(config, config.perception), "MCFFDrive-v0", config.perception,
         features_extractor),
    )  # fmt: skip
    timings = []
    ratios: dict[str, float] = {}
    for n_envs, subproc in ((1, False), (config.train_workers, True)):
        pair = []
        for make, env_id, perception, extractor in envs:
            timing = time_training(
                make,
                n_envs,
                config.train_steps,
                config.train_n_steps,
                config.seed,
                env_id,
                perception=perception,
                subproc=subproc,
                features_extractor=extractor,
            )
            pair.append(timing)
        timings += pair
        ratios[str(n_envs)] = pair[1].steps_per_s / pair[0].steps_per_s
    return timings, ratios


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


def run_bench(
    config: EnvBenchConfig, progress: bool = True, features_extractor: type | None = None
) -> BenchResult:
    """Time highway-fast-v0, MCFFDrive-v0 (``config.perception``) and, optionally, oracle;
    with ``config.train_throughput`` PPO training on both too (``features_extractor``:
    MCFFDrive-v0's, as in :func:`time_training`)."""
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
    training, training_ratios = None, None
    if config.train_throughput:
        training, training_ratios = run_training_bench(config, features_extractor)
    return BenchResult(
        config=asdict(config),
        machine=machine_info(config.threads),
        highway_fast=highway,
        mcff=main,
        ratio=main.steps_per_s / highway.steps_per_s,
        oracle=oracle,
        oracle_ratio=None if oracle is None else oracle.steps_per_s / highway.steps_per_s,
        targets={"ratio": TARGET_RATIO, "oracle_ratio": TARGET_ORACLE_RATIO},
        training=training,
        training_ratios=training_ratios,
    )
