"""Training on the safety cost as a constraint: a Lagrangian penalty (RCPO).

MCFFDrive-v0 reports a Safety-Gymnasium cost per step (``info["cost"]``: 1
for a crash or a time-to-collision under the threshold). Constrained RL
maximises the return subject to ``E[episode cost] <= limit``. Reward
Constrained Policy Optimisation (Tessler, Mankowitz and Mannor, ICLR 2019)
solves the Lagrangian ``max_pi min_{lambda >= 0} J_r - lambda (J_c - limit)``
by training the policy on the penalised reward ``r - lambda c`` while
``lambda`` ascends, on a slower time scale, on the constraint's violation::

    lambda <- max(0, lambda + lr * sum_i (C_i - limit))

over the episodes ``i`` finished in a rollout, ``C_i`` each one's summed
cost. ``lambda`` is held fixed within a rollout so that PPO's advantages are
computed on one reward. An optional warm-up holds ``lambda`` at its initial
value for the first steps: the untrained policy's crashes say nothing about
whether a trained one can meet the limit, yet with many short episodes in a
rollout they lift ``lambda`` by 1-2.4 in the first update (docs/agents.md),
before the policy has learnt to drive. Only PPO trains this way here: an
off-policy replay buffer would keep each transition's reward at the
``lambda`` it was collected with.

The learner sees the penalised reward; SB3's ``Monitor`` sits below this
wrapper, so ``rollout/ep_rew_mean`` and every evaluation report the env's own
reward. ``lambda``'s history is written to ``DIR/lagrangian.csv`` (one row
per rollout), from which a resumed run takes the multiplier it had at its
checkpoint.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

LOG_FIELDS = ("timesteps", "multiplier", "episodes", "mean_episode_cost")
"""Columns of ``lagrangian.csv``: the multiplier after the update at ``timesteps``."""


@dataclass(frozen=True)
class CostConstraint:
    """``E[episode cost] <= limit`` and the dual ascent that enforces it."""

    limit: float
    """Allowed expected cost per episode, in cost steps (``info["cost"]`` summed), >= 0."""
    multiplier_lr: float = 0.02
    """Step of ``lambda`` per episode and unit of violation, > 0."""
    initial_multiplier: float = 0.0
    """``lambda`` at the start of training, >= 0."""
    warmup_steps: int = 0
    """Env steps (summed over envs) during which ``lambda`` stays at ``initial_multiplier``,
    >= 0; the first update is after the first rollout that ends past them."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.limit) and self.limit >= 0):
            raise ValueError(f"cost limit must be a finite number >= 0, got {self.limit}")
        if not (math.isfinite(self.multiplier_lr) and self.multiplier_lr > 0):
            raise ValueError(f"multiplier_lr must be a finite number > 0, got {self.multiplier_lr}")
        if not (math.isfinite(self.initial_multiplier) and self.initial_multiplier >= 0):
            raise ValueError(
                f"initial_multiplier must be a finite number >= 0, got {self.initial_multiplier}"
            )
        if not (isinstance(self.warmup_steps, int) and self.warmup_steps >= 0):
            raise ValueError(f"warmup_steps must be an integer >= 0, got {self.warmup_steps!r}")

    def update(self, multiplier: float, episode_costs: np.ndarray, timesteps: int) -> float:
        """``lambda`` after a rollout ending at ``timesteps`` env steps, given the (E,)
        summed costs of its E finished episodes (unchanged for E = 0 or in the warm-up)."""
        if timesteps <= self.warmup_steps:
            return multiplier
        violation = float(np.sum(np.asarray(episode_costs, dtype=float) - self.limit))
        return max(0.0, multiplier + self.multiplier_lr * violation)


class CostPenalty(VecEnvWrapper):
    """Rewards ``r - multiplier * info["cost"]``; collects each finished episode's summed cost."""

    def __init__(self, venv: VecEnv, multiplier: float = 0.0) -> None:
        super().__init__(venv)
        self.multiplier = multiplier
        self._running = np.zeros(self.num_envs)
        self._finished: list[float] = []

    def reset(self) -> VecEnvObs:
        self._running[:] = 0.0
        return self.venv.reset()

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        try:
            costs = np.array([float(info["cost"]) for info in infos])
        except KeyError:
            raise KeyError("CostPenalty needs info['cost'] from every env step") from None
        self._running += costs
        for i in np.flatnonzero(dones):
            self._finished.append(float(self._running[i]))
            self._running[i] = 0.0
        return obs, rewards - self.multiplier * costs, dones, infos

    def pop_finished_costs(self) -> np.ndarray:
        """(E,) summed costs of the episodes finished since the last call."""
        out = np.array(self._finished)
        self._finished = []
        return out


def read_log(path: Path) -> list[dict[str, float]]:
    """The rows of a ``lagrangian.csv`` (empty when there is none)."""
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        if tuple(reader.fieldnames or ()) != LOG_FIELDS:
            raise ValueError(f"{path}: expected the columns {LOG_FIELDS}, got {reader.fieldnames}")
        try:
            return [{k: float(row[k]) for k in LOG_FIELDS} for row in reader]
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: a row is not numbers ({exc})") from None


def restore_multiplier(path: Path, resumed_steps: int, initial: float) -> float:
    """The multiplier at ``resumed_steps``; the log keeps only the rows up to it.

    Rows after the checkpoint were made by steps a resumed run does again. The
    log is rewritten through a temporary file, so a stop mid-write leaves the
    old one whole.
    """
    rows = [row for row in read_log(path) if row["timesteps"] <= resumed_steps]
    if path.is_file():
        _write_log(path, rows)
    return rows[-1]["multiplier"] if rows else initial


def _write_log(path: Path, rows: list[dict[str, float]]) -> None:
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=LOG_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


class LagrangeMultiplierCallback(BaseCallback):
    """After each rollout: ascend ``lambda``, log it (TensorBoard, ``lagrangian.csv``)."""

    def __init__(self, penalty: CostPenalty, constraint: CostConstraint, log_path: Path) -> None:
        super().__init__()
        self.penalty = penalty
        self.constraint = constraint
        self.log_path = log_path

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        costs = self.penalty.pop_finished_costs()
        self.penalty.multiplier = self.constraint.update(
            self.penalty.multiplier, costs, self.num_timesteps
        )
        self.logger.record("lagrangian/multiplier", self.penalty.multiplier)
        mean_cost = float("nan")
        if len(costs):
            mean_cost = float(np.mean(costs))
            self.logger.record("lagrangian/episode_cost", mean_cost)
        new_file = not self.log_path.is_file()
        with self.log_path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=LOG_FIELDS)
            if new_file:
                writer.writeheader()
            writer.writerow(
                {
                    "timesteps": self.num_timesteps,
                    "multiplier": self.penalty.multiplier,
                    "episodes": len(costs),
                    "mean_episode_cost": mean_cost,
                }
            )
