"""The Lagrangian cost constraint: dual ascent, the penalised reward, its log and resuming."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from hypothesis import given
from hypothesis import strategies as st
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from test_train_eval import ENV_ARGS, _config

from agents.lagrangian import (
    LOG_FIELDS,
    CostConstraint,
    CostPenalty,
    read_log,
    restore_multiplier,
)
from agents.train import LAGRANGIAN_LOG, TrainConfig, train
from mcff.cli import main


class CostlyEnv(gym.Env):
    """Reward 1 per step, cost ``costs[t]`` at step t, ``len(costs)`` steps an episode."""

    observation_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
    action_space = spaces.Discrete(2)

    def __init__(self, costs: tuple[float, ...], with_cost: bool = True) -> None:
        self.costs = costs
        self.with_cost = with_cost
        self.t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> Any:
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action: Any) -> Any:
        info = {"cost": self.costs[self.t]} if self.with_cost else {}
        self.t += 1
        done = self.t == len(self.costs)
        return np.zeros(1, dtype=np.float32), 1.0, done, False, info


def test_update_is_projected_dual_ascent() -> None:
    c = CostConstraint(limit=0.5, multiplier_lr=0.1)
    # 0.5 + 0.1 * ((1 - 0.5) + (0 - 0.5) + (3 - 0.5))
    assert c.update(0.5, np.array([1.0, 0.0, 3.0]), timesteps=256) == pytest.approx(0.75)
    assert c.update(0.01, np.array([0.0, 0.0]), timesteps=256) == 0.0  # projected onto >= 0
    assert c.update(0.3, np.array([]), timesteps=256) == 0.3


def test_warmup_holds_the_multiplier_until_its_last_step() -> None:
    c = CostConstraint(limit=0.5, multiplier_lr=0.1, warmup_steps=512)
    costs = np.array([1.0, 0.0, 3.0])
    assert c.update(0.0, costs, timesteps=256) == 0.0
    assert c.update(0.0, costs, timesteps=512) == 0.0  # a rollout ending on the last warm-up step
    assert c.update(0.0, costs, timesteps=768) == pytest.approx(0.25)


@given(
    st.floats(0.0, 10.0),
    st.lists(st.floats(0.0, 40.0), max_size=20),
    st.floats(0.0, 5.0),
)
def test_multiplier_stays_nonnegative_and_moves_with_the_violation(
    multiplier: float, costs: list[float], limit: float
) -> None:
    c = CostConstraint(limit=limit, multiplier_lr=0.05)
    after = c.update(multiplier, np.array(costs), timesteps=1)
    assert after >= 0.0
    violation = sum(costs) - limit * len(costs)
    if violation > 1e-9:
        assert after > multiplier
    elif violation < -1e-9:
        assert after < multiplier or after == 0.0


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"limit": -1.0}, "cost limit"),
        ({"limit": math.nan}, "cost limit"),
        ({"limit": 1.0, "multiplier_lr": 0.0}, "multiplier_lr"),
        ({"limit": 1.0, "initial_multiplier": -0.1}, "initial_multiplier"),
        ({"limit": 1.0, "warmup_steps": -1}, "warmup_steps"),
        ({"limit": 1.0, "warmup_steps": 2.5}, "warmup_steps"),
    ],
)
def test_bad_constraint_names_its_field(kwargs: dict[str, Any], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        CostConstraint(**kwargs)


def test_penalty_subtracts_the_cost_and_sums_it_per_episode() -> None:
    costs = (0.0, 1.0, 1.0)
    # Monitor below the wrapper, as make_vec_env puts it: it sees the env's own reward.
    venv = DummyVecEnv([lambda: Monitor(CostlyEnv(costs)), lambda: Monitor(CostlyEnv((1.0,)))])
    penalty = CostPenalty(venv, multiplier=2.0)
    penalty.reset()
    rewards = []
    episodes = []
    for _ in range(3):
        _, r, _, infos = penalty.step(np.zeros(2, dtype=int))
        rewards.append(r)
        episodes += [info["episode"]["r"] for info in infos if "episode" in info]
    # env 0: costs 0, 1, 1 -> rewards 1, -1, -1; env 1 ends every step with cost 1 -> -1.
    np.testing.assert_allclose(np.array(rewards), [[1.0, -1.0], [-1.0, -1.0], [-1.0, -1.0]])
    assert sorted(penalty.pop_finished_costs().tolist()) == [1.0, 1.0, 1.0, 2.0]
    assert penalty.pop_finished_costs().size == 0
    assert sorted(episodes) == [1.0, 1.0, 1.0, 3.0]  # unpenalised returns


def test_penalty_refuses_an_env_without_cost() -> None:
    penalty = CostPenalty(DummyVecEnv([lambda: CostlyEnv((0.0,), with_cost=False)]))
    penalty.reset()
    with pytest.raises(KeyError, match="cost"):
        penalty.step(np.zeros(1, dtype=int))


def _write(path: Path, rows: list[tuple[object, ...]]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(LOG_FIELDS)
        writer.writerows(rows)


def test_restore_takes_the_multiplier_at_the_checkpoint(tmp_path: Path) -> None:
    log = tmp_path / "lagrangian.csv"
    _write(log, [(256, 0.1, 6, 1.5), (512, 0.25, 7, 2.0), (768, 0.4, 6, 1.0)])
    assert restore_multiplier(log, 600, initial=0.0) == 0.25
    assert [row["timesteps"] for row in read_log(log)] == [256, 512]
    assert restore_multiplier(log, 100, initial=0.7) == 0.7
    assert read_log(log) == []
    missing = tmp_path / "none.csv"
    assert restore_multiplier(missing, 500, initial=0.3) == 0.3
    assert not missing.exists()


def test_constraint_config_is_checked() -> None:
    with pytest.raises(ValueError, match="needs algo 'ppo'"):
        TrainConfig(algo="dqn", cost_constraint=CostConstraint(limit=1.0))
    config = TrainConfig(cost_constraint={"limit": 0.5, "multiplier_lr": 0.1})  # type: ignore[arg-type]
    assert config.cost_constraint == CostConstraint(limit=0.5, multiplier_lr=0.1)
    assert config.manifest()["cost_constraint"]["limit"] == 0.5
    with pytest.raises(ValueError, match="unknown fields \\['lmit'\\]"):
        TrainConfig(cost_constraint={"lmit": 0.5})  # type: ignore[arg-type]


def _check_recurrence(rows: list[dict[str, float]], constraint: CostConstraint) -> None:
    previous = constraint.initial_multiplier
    for row in rows:
        if row["episodes"] and row["timesteps"] > constraint.warmup_steps:
            violation = row["episodes"] * (row["mean_episode_cost"] - constraint.limit)
            expected = max(0.0, previous + constraint.multiplier_lr * violation)
        else:
            expected = previous
        assert row["multiplier"] == pytest.approx(expected)
        previous = row["multiplier"]


def test_constrained_ppo_run_logs_and_resumes_its_multiplier(tmp_path: Path) -> None:
    # Any mean episode cost but 0.05 moves lambda (6-step episodes: ~10 per rollout),
    # once the warm-up (the first rollout: 32 steps x 2 envs) is over.
    constraint = CostConstraint(
        limit=0.05, multiplier_lr=0.5, initial_multiplier=1.0, warmup_steps=64
    )
    out = tmp_path / "run"
    train(_config(out, cost_constraint=constraint))
    rows = read_log(out / LAGRANGIAN_LOG)
    assert [row["timesteps"] for row in rows] == [64]
    assert rows[0]["episodes"] >= 8 and rows[0]["multiplier"] == 1.0
    _check_recurrence(rows, constraint)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["cost_constraint"]["limit"] == 0.05
    events = next((out / "tb").rglob("events.out.tfevents.*"))
    accumulator = EventAccumulator(str(events.parent))
    accumulator.Reload()
    assert "lagrangian/multiplier" in accumulator.Tags()["scalars"]

    with pytest.raises(ValueError, match="cost_constraint"):
        train(_config(out, timesteps=128, resume=True))
    train(_config(out, timesteps=128, resume=True, cost_constraint=constraint))
    rows = read_log(out / LAGRANGIAN_LOG)
    assert [row["timesteps"] for row in rows] == [64, 128]
    assert rows[1]["episodes"] >= 8 and rows[1]["multiplier"] != 1.0
    _check_recurrence(rows, constraint)


def test_a_run_from_before_the_warmup_field_resumes(tmp_path: Path) -> None:
    constraint = CostConstraint(limit=0.05, multiplier_lr=0.5)
    out = tmp_path / "run"
    train(_config(out, cost_constraint=constraint))
    manifest_path = out / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    del manifest["cost_constraint"]["warmup_steps"]  # as runs made before it wrote it
    manifest_path.write_text(json.dumps(manifest))
    warmed = replace(constraint, warmup_steps=64)
    with pytest.raises(ValueError, match="cost_constraint"):
        train(_config(out, timesteps=128, resume=True, cost_constraint=warmed))
    train(_config(out, timesteps=128, resume=True, cost_constraint=constraint))
    assert [row["timesteps"] for row in read_log(out / LAGRANGIAN_LOG)] == [64, 128]


def test_cli_rejects_a_multiplier_step_without_a_limit(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["agent", "train", "--perception", "oracle", "--timesteps", "8", *ENV_ARGS]
    code = main([*base, "--out", str(tmp_path / "a"), "--multiplier-lr", "0.1"])
    assert code == 2 and "--cost-limit" in capsys.readouterr().err
    code = main([*base, "--out", str(tmp_path / "a"), "--multiplier-warmup", "100"])
    assert code == 2 and "--multiplier-warmup needs --cost-limit" in capsys.readouterr().err
    code = main([*base, "--out", str(tmp_path / "b"), "--cost-limit", "-1"])
    assert code == 2 and "cost limit" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_a_corrupt_log_is_named(tmp_path: Path) -> None:
    log = tmp_path / "lagrangian.csv"
    log.write_text("steps,lambda\n1,2\n")
    with pytest.raises(ValueError, match="lagrangian.csv: expected the columns"):
        restore_multiplier(log, 10, initial=0.0)
    _write(log, [(256, "x", 6, 1.5)])
    with pytest.raises(ValueError, match="not numbers"):
        read_log(log)
    assert "x" in log.read_text()  # left as it was
