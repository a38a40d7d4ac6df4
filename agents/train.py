"""SB3 training on MCFFDrive: ``mcff agent train``.

One run lives in one folder ``DIR``::

    DIR/manifest.json             the run's arguments (and, when done, its final step count)
    DIR/checkpoints/model_N_steps.zip   CheckpointCallback (+ replay buffers for DQN/SAC)
    DIR/best/best_model.zip       EvalCallback's best policy on the evaluation env
    DIR/eval/evaluations.npz      EvalCallback's periodic evaluations
    DIR/tb/                       TensorBoard logs
    DIR/lagrangian.csv            the cost constraint's multiplier per rollout (with one)
    DIR/final_model.zip           the policy after ``timesteps`` steps

A run that was stopped resumes from its latest checkpoint with ``resume=True``
(the same arguments; the manifest is checked), so that a long budget can be
spent in pieces. The evaluation history and the best mean return so far are
restored with it (:func:`restore_eval_history`): ``best_model.zip`` is the
best of the whole run, not of its last piece. No ``VecNormalize``: the
observation is already normalised to [-1, 1] by the env, and rewards are O(1)
per step.

The policy for every algorithm is SB3's ``MultiInputPolicy`` with
``agents.features.ObjectSetExtractor``. SAC needs continuous actions, so it
trains on ``action_type="continuous"``; PPO and DQN on the discrete meta-actions.
With a ``cost_constraint`` PPO trains on the safety cost as a constraint
(``agents.lagrangian``).
"""

from __future__ import annotations

import json
import os
import re
import sys
from dataclasses import asdict, dataclass, field, fields
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3 import DQN, PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    CheckpointCallback,
    EvalCallback,
)
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv

from agents.features import ObjectSetExtractor
from agents.lagrangian import (
    CostConstraint,
    CostPenalty,
    LagrangeMultiplierCallback,
    restore_multiplier,
)
from mcff_gym import PERCEPTION_MODES as PERCEPTIONS

ENV_ID = "mcff_gym:MCFFDrive-v0"
"""The env id with its module prefix: subprocess workers import ``mcff_gym`` from it."""

ALGORITHMS: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "dqn": DQN, "sac": SAC}

CHECKPOINT_PREFIX = "model"
MANIFEST = "manifest.json"
HIDEABLE_KEYS: tuple[str, ...] = ("clear_range", "sensor_condition")
"""Observation entries a run may hide from its policy; the others carry the objects."""
FINAL_MODEL = "final_model.zip"
LAGRANGIAN_LOG = "lagrangian.csv"

_RUN_KEYS = (
    "algo",
    "perception",
    "weather",
    "seed",
    "env_kwargs",
    "cost_constraint",
    "hidden_keys",
)
"""Manifest fields a resumed run must share with the original."""


@dataclass(frozen=True)
class TrainConfig:
    """One ``mcff agent train`` run."""

    algo: str = "ppo"
    """``"ppo"`` (default), ``"dqn"`` (discrete actions) or ``"sac"`` (continuous actions)."""
    perception: str = "mcff"
    """The env's perception: ``"mcff"``, ``"blind"`` or ``"oracle"``."""
    weather: str = "clear"
    """A preset of ``mcff_gym.sensing.degradation.PRESET_NAMES`` (``"mix"``: one drawn per
    episode)."""
    timesteps: int = 100_000
    """Total environment steps of the run (over all envs), >= 1."""
    seed: int = 0
    """Seed of the networks and of the envs' resets, >= 0."""
    out_dir: Path = Path("runs/ppo")
    """The run's folder."""
    n_envs: int = 2
    """Parallel training envs, >= 1."""
    vec_env: str = "subproc"
    """``"subproc"`` (one process per env) or ``"dummy"`` (all in this process)."""
    resume: bool = False
    """Continue from the latest checkpoint in ``out_dir``."""
    eval_freq: int = 10_000
    """Environment steps between periodic evaluations, >= 1."""
    eval_episodes: int = 5
    """Episodes per periodic evaluation, >= 1."""
    checkpoint_freq: int = 10_000
    """Environment steps between checkpoints, >= 1."""
    n_steps: int = 256
    """PPO's rollout length per env, >= 2 (SB3's 2048 is long for 40-step episodes); cut to
    ``ceil(timesteps / n_envs)`` for shorter runs. PPO's step count is a whole number of
    rollouts, so a run may end up to ``n_steps * n_envs - 1`` steps past ``timesteps``."""
    batch_size: int = 64
    """Minibatch size of PPO / DQN / SAC, >= 2."""
    learning_rate: float = 5e-4
    """Adam step size, > 0 (highway-env's SB3 examples use 5e-4)."""
    gamma: float = 0.9
    """Discount per decision (1 s at the default policy frequency), in (0, 1]."""
    buffer_size: int = 50_000
    """Replay buffer of DQN / SAC, >= 1 (SB3's 1e6 would allocate gigabytes of Dict obs)."""
    learning_starts: int = 200
    """DQN / SAC: steps of random exploration before learning, >= 0."""
    train_freq: int = 1
    """DQN / SAC: env steps between gradient steps, >= 1 (highway-env's DQN example: 1)."""
    target_update_interval: int = 50
    """DQN: env steps between target-network updates, >= 1. SB3's 10,000 suits Atari-length
    runs; highway-env's SB3 DQN example, which learns highway driving in 2e4 steps, uses 50."""
    exploration_fraction: float = 0.7
    """DQN: fraction of the run over which epsilon decays from 1 to 0.05, in (0, 1]
    (highway-env's example: 0.7)."""
    progress_bar: bool = True
    """Show a progress bar."""
    tensorboard: bool = True
    """Write TensorBoard logs to ``out_dir/tb``."""
    torch_threads: int = 1
    """torch threads of the learner, >= 1: the networks are small, and more threads on
    cores shared with the env workers make every update many times slower."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Further ``gym.make`` keyword arguments (e.g. ``vehicles_count``)."""
    cost_constraint: CostConstraint | None = None
    """PPO only: train on ``info["cost"]`` as a constraint (``agents.lagrangian``); None
    trains on the reward alone. A dict is read as ``CostConstraint`` fields."""
    hidden_keys: tuple[str, ...] = ()
    """Observation entries the policy never sees, any of ``HIDEABLE_KEYS`` (e.g.
    ``("clear_range", "sensor_condition")``: the bounds-only agent). They are removed
    by Gymnasium's ``FilterObservation``, so the policy's space lacks them and
    evaluation drops them too (``agents.evaluate.policy_observation``)."""

    def __post_init__(self) -> None:
        from mcff_gym.sensing.degradation import PRESET_NAMES

        if self.algo not in ALGORITHMS:
            raise ValueError(f"algo must be one of {tuple(ALGORITHMS)}, got {self.algo!r}")
        if self.perception not in PERCEPTIONS:
            raise ValueError(f"perception must be one of {PERCEPTIONS}, got {self.perception!r}")
        if self.weather not in PRESET_NAMES:
            raise ValueError(f"weather must be one of {PRESET_NAMES}, got {self.weather!r}")
        if self.vec_env not in ("subproc", "dummy"):
            raise ValueError(f"vec_env must be 'subproc' or 'dummy', got {self.vec_env!r}")
        minimum = {
            "timesteps": 1,
            "seed": 0,
            "n_envs": 1,
            "eval_freq": 1,
            "eval_episodes": 1,
            "checkpoint_freq": 1,
            "n_steps": 2,
            "batch_size": 2,
            "buffer_size": 1,
            "learning_starts": 0,
            "train_freq": 1,
            "target_update_interval": 1,
            "torch_threads": 1,
        }
        for name, low in minimum.items():
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= low):
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if not 0 < self.exploration_fraction <= 1:
            raise ValueError(
                f"exploration_fraction must be in (0, 1], got {self.exploration_fraction}"
            )
        for key in ("weather", "perception", "action_type"):
            if key in self.env_kwargs:
                raise ValueError(f"env_kwargs must not set {key!r}: the run sets it")
        if isinstance(self.cost_constraint, dict):
            unknown = set(self.cost_constraint) - {f.name for f in fields(CostConstraint)}
            if unknown:
                raise ValueError(f"cost_constraint has unknown fields {sorted(unknown)}")
            object.__setattr__(self, "cost_constraint", CostConstraint(**self.cost_constraint))
        if self.cost_constraint is not None:
            if not isinstance(self.cost_constraint, CostConstraint):
                raise ValueError(
                    "cost_constraint must be a CostConstraint or None, "
                    f"got {self.cost_constraint!r}"
                )
            if self.algo != "ppo":
                raise ValueError(
                    f"cost_constraint needs algo 'ppo', got {self.algo!r}: a replay buffer would "
                    "keep each reward at the multiplier it was collected with"
                )
        hidden = tuple(self.hidden_keys)
        unknown = [k for k in hidden if k not in HIDEABLE_KEYS]
        if unknown or len(set(hidden)) != len(hidden):
            raise ValueError(
                f"hidden_keys must be distinct entries of {HIDEABLE_KEYS}, got {hidden!r}"
            )
        object.__setattr__(self, "hidden_keys", hidden)
        object.__setattr__(self, "out_dir", Path(self.out_dir))

    @property
    def env_make_kwargs(self) -> dict[str, Any]:
        """The ``gym.make`` keyword arguments of the training and evaluation envs."""
        action_type = "continuous" if self.algo == "sac" else "discrete"
        return {
            "perception": self.perception,
            "weather": self.weather,
            "action_type": action_type,
            **self.env_kwargs,
        }

    def manifest(self) -> dict[str, Any]:
        """The JSON-ready arguments of the run."""
        out = asdict(self)
        out["out_dir"] = str(self.out_dir)
        out["hidden_keys"] = list(self.hidden_keys)
        return out


class TqdmProgress(BaseCallback):
    """A plain tqdm progress bar, used when SB3's own (it needs ``rich``) cannot be."""

    def __init__(self) -> None:
        super().__init__()
        self._bar: Any = None

    def _on_training_start(self) -> None:
        from tqdm.auto import tqdm

        total = self.locals["total_timesteps"] - self.model.num_timesteps
        self._bar = tqdm(total=total, unit="step", desc="training", file=sys.stderr)

    def _on_step(self) -> bool:
        self._bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self._bar.close()


def _sb3_progress_bar_available() -> bool:
    try:
        import rich  # noqa: F401
    except ImportError:
        return False
    return True


def latest_checkpoint(out_dir: Path) -> tuple[Path, int] | None:
    """The checkpoint with the most steps in ``out_dir/checkpoints`` and its step count."""
    pattern = re.compile(rf"^{CHECKPOINT_PREFIX}_(\d+)_steps\.zip$")
    found = []
    folder = out_dir / "checkpoints"
    if folder.is_dir():
        for path in folder.iterdir():
            match = pattern.match(path.name)
            if match:
                found.append((int(match.group(1)), path))
    if not found:
        return None
    steps, path = max(found)
    return path, steps


def restore_eval_history(callback: EvalCallback, path: Path, resumed_steps: int) -> None:
    """Give a fresh ``EvalCallback`` the evaluations an earlier piece of the run saved.

    SB3's callback starts empty, so without this a resumed run would overwrite
    ``evaluations.npz`` with its own evaluations only and replace
    ``best_model.zip`` at its first evaluation, however poor. Evaluations after
    ``resumed_steps`` (made by steps that are now done again) leave the history,
    but the best mean return counts them, since ``best_model.zip`` may be theirs.
    A missing file leaves the callback as it is.
    """
    if not path.is_file():
        return
    with np.load(path) as saved:
        timesteps = saved["timesteps"].astype(int).tolist()
        results = saved["results"].tolist()
        lengths = saved["ep_lengths"].astype(int).tolist()
        successes = saved["successes"].tolist() if "successes" in saved.files else None
    if results:
        callback.best_mean_reward = max(float(np.mean(r)) for r in results)
    keep = [i for i, steps in enumerate(timesteps) if steps <= resumed_steps]
    callback.evaluations_timesteps = [timesteps[i] for i in keep]
    callback.evaluations_results = [results[i] for i in keep]
    callback.evaluations_length = [lengths[i] for i in keep]
    if successes is not None:
        callback.evaluations_successes = [successes[i] for i in keep]


def _make_envs(config: TrainConfig, n_envs: int, seed: int, vec: str) -> VecEnv:
    cls: type[DummyVecEnv] | type[SubprocVecEnv] = (
        SubprocVecEnv if vec == "subproc" else DummyVecEnv
    )
    return make_vec_env(
        ENV_ID,
        n_envs=n_envs,
        seed=seed,
        env_kwargs=config.env_make_kwargs,
        vec_env_cls=cls,
        wrapper_class=partial(hide_keys, keys=config.hidden_keys) if config.hidden_keys else None,
    )


def hide_keys(env: gym.Env, keys: tuple[str, ...]) -> gym.Env:
    """``env`` with the Dict observation's entries ``keys`` removed (``FilterObservation``)."""
    from gymnasium.wrappers import FilterObservation

    kept = [k for k in env.observation_space.spaces if k not in keys]  # type: ignore[attr-defined]
    return FilterObservation(env, kept)


def _new_model(config: TrainConfig, env: VecEnv) -> BaseAlgorithm:
    policy_kwargs = {"features_extractor_class": ObjectSetExtractor}
    common: dict[str, Any] = {
        "learning_rate": config.learning_rate,
        "gamma": config.gamma,
        "batch_size": config.batch_size,
        "seed": config.seed,
        "verbose": 0,
        "device": "cpu",
        "policy_kwargs": policy_kwargs,
        "tensorboard_log": str(config.out_dir / "tb") if config.tensorboard else None,
    }
    if config.algo == "ppo":
        # PPO learns in whole rollouts of n_steps * n_envs: a short run gets a shorter
        # rollout rather than overshooting its budget.
        n_steps = max(2, min(config.n_steps, -(-config.timesteps // config.n_envs)))
        return PPO("MultiInputPolicy", env, n_steps=n_steps, **common)
    off_policy: dict[str, Any] = {
        "buffer_size": config.buffer_size,
        "learning_starts": config.learning_starts,
        "train_freq": config.train_freq,
    }
    if config.algo == "dqn":
        return DQN(
            "MultiInputPolicy",
            env,
            target_update_interval=config.target_update_interval,
            exploration_fraction=config.exploration_fraction,
            **off_policy,
            **common,
        )
    return SAC("MultiInputPolicy", env, **off_policy, **common)


def _check_manifest(config: TrainConfig) -> None:
    """Refuse to overwrite a run that saved something, or to resume it with other arguments."""
    path = config.out_dir / MANIFEST
    if not path.is_file():
        return
    saved = (
        latest_checkpoint(config.out_dir) is not None or (config.out_dir / FINAL_MODEL).is_file()
    )
    if not config.resume:
        if saved:
            raise ValueError(
                f"out_dir {config.out_dir} already holds a run ({path}); pass resume=True "
                "(--resume) to continue it or choose another folder"
            )
        return  # a run that stopped before its first checkpoint: start it again
    previous = json.loads(path.read_text())
    ours = config.manifest()
    if isinstance(previous.get("cost_constraint"), dict):
        # Fields added since a run was made take their defaults, so that it still resumes.
        try:
            previous["cost_constraint"] = asdict(CostConstraint(**previous["cost_constraint"]))
        except (TypeError, ValueError):
            pass  # not a constraint this version reads: the comparison below names it
    previous.setdefault("hidden_keys", [])  # runs made before the field hid nothing
    for key in _RUN_KEYS:
        if previous.get(key) != ours[key]:
            raise ValueError(
                f"cannot resume {config.out_dir}: it was run with {key}={previous.get(key)!r}, "
                f"not {ours[key]!r}"
            )


@dataclass(frozen=True)
class TrainResult:
    """Where a finished run left its policy."""

    model_path: Path
    num_timesteps: int
    resumed_from: Path | None


def train(config: TrainConfig) -> TrainResult:
    """Train (or resume) one run as the module docstring lays out; returns the final model.

    An entry point: it sets torch's thread count (``config.torch_threads``) for the process.
    """
    import torch

    torch.set_num_threads(config.torch_threads)
    # --- set up the folder -------------------------------------------------
    _check_manifest(config)
    out = config.out_dir
    out.mkdir(parents=True, exist_ok=True)
    (out / MANIFEST).write_text(json.dumps(config.manifest(), indent=1, sort_keys=True) + "\n")

    # --- envs: resumed runs draw fresh episode seeds, not the first run's again -------
    checkpoint = latest_checkpoint(out) if config.resume else None
    done_steps = checkpoint[1] if checkpoint else 0
    env = _make_envs(config, config.n_envs, config.seed + done_steps, config.vec_env)
    # One evaluation env, of the training envs' kind (SB3 warns about mixed kinds).
    eval_env = _make_envs(config, 1, config.seed + 1_000_003 + done_steps, config.vec_env)
    multiplier_callback: LagrangeMultiplierCallback | None = None
    try:
        if config.cost_constraint is not None:
            # Always restored (to 0 steps for a fresh run), so that a log an unsaved run
            # left behind does not seed this one.
            log = out / LAGRANGIAN_LOG
            penalty = CostPenalty(
                env, restore_multiplier(log, done_steps, config.cost_constraint.initial_multiplier)
            )
            multiplier_callback = LagrangeMultiplierCallback(penalty, config.cost_constraint, log)
            env = penalty
            # The same wrapper with lambda pinned at 0: evaluations score the env's own reward.
            eval_env = CostPenalty(eval_env, 0.0)
        # --- model -----------------------------------------------------------------
        if checkpoint is not None:
            path, steps = checkpoint
            model = ALGORITHMS[config.algo].load(
                str(path), env=env, device="cpu", tensorboard_log=str(out / "tb")
            )
            buffer = path.with_name(f"{CHECKPOINT_PREFIX}_replay_buffer_{steps}_steps.pkl")
            if isinstance(model, OffPolicyAlgorithm) and buffer.is_file():
                model.load_replay_buffer(str(buffer))
        else:
            model = _new_model(config, env)

        # --- callbacks ---------------------------------------------------------------
        per_call = config.n_envs
        evaluation = EvalCallback(
            eval_env,
            n_eval_episodes=config.eval_episodes,
            eval_freq=max(config.eval_freq // per_call, 1),
            log_path=str(out / "eval"),
            best_model_save_path=str(out / "best"),
            deterministic=True,
            verbose=0,
        )
        if checkpoint is not None:
            restore_eval_history(evaluation, out / "eval" / "evaluations.npz", done_steps)
        callbacks: list[BaseCallback] = [
            CheckpointCallback(
                save_freq=max(config.checkpoint_freq // per_call, 1),
                save_path=str(out / "checkpoints"),
                name_prefix=CHECKPOINT_PREFIX,
                save_replay_buffer=config.algo != "ppo",
            ),
            evaluation,
        ]
        if multiplier_callback is not None:
            callbacks.append(multiplier_callback)
        sb3_bar = config.progress_bar and _sb3_progress_bar_available()
        if config.progress_bar and not sb3_bar:
            callbacks.append(TqdmProgress())

        # --- learn -------------------------------------------------------------------
        remaining = config.timesteps - model.num_timesteps
        if remaining > 0:
            model.learn(
                total_timesteps=remaining,
                callback=CallbackList(callbacks),
                reset_num_timesteps=checkpoint is None,
                tb_log_name=config.algo,
                progress_bar=sb3_bar,
            )
        model_path = out / FINAL_MODEL
        model.save(str(model_path))
        manifest = config.manifest() | {"num_timesteps": int(model.num_timesteps), "done": True}
        (out / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
        return TrainResult(
            model_path, int(model.num_timesteps), checkpoint[0] if checkpoint else None
        )
    finally:
        env.close()
        eval_env.close()


def available_cores() -> int:
    """CPU cores this process may use (the affinity mask where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1
