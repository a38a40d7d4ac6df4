"""``mcff env bench``: the pure helpers, the training timer on tiny runs, and a 5-step run of
the real command."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from mcff.cli import build_parser
from mcff_gym.env_bench import (
    IDLE,
    EnvBenchConfig,
    action_sequence,
    mean_stage_ms,
    time_env,
    time_training,
)


class _CountingEnv:
    """A stand-in env whose episodes last three steps; records the actions it got."""

    def __init__(self) -> None:
        self.actions: list[int] = []
        self.resets: list[int | None] = []
        self.closed = False

    def reset(self, seed: int | None = None) -> tuple[dict, dict]:
        self.resets.append(seed)
        self._t = 0
        return {}, {}

    def step(self, action: int) -> tuple[dict, float, bool, bool, dict]:
        self.actions.append(int(action))
        self._t += 1
        return {}, 0.0, False, self._t >= 3, {"timings_ms": {"camera": 2.0, "total": 5.0}}

    def close(self) -> None:
        self.closed = True


def test_action_sequences_are_seeded_and_in_range() -> None:
    a = action_sequence("random", 50, np.random.default_rng(4))
    b = action_sequence("random", 50, np.random.default_rng(4))
    np.testing.assert_array_equal(a, b)
    assert a.min() >= 0 and a.max() <= 4 and len(np.unique(a)) > 1
    assert np.all(action_sequence("idle", 7, np.random.default_rng(0)) == IDLE)
    with pytest.raises(ValueError, match="policy"):
        action_sequence("brake", 3, np.random.default_rng(0))


def test_mean_stage_ms_orders_stages_and_drops_total() -> None:
    rows = [{"lidar": 4.0, "traffic": 1.0, "total": 9.0}, {"traffic": 3.0, "zzz": 1.0}]
    out = mean_stage_ms(rows)
    assert list(out) == ["traffic", "lidar", "zzz"]
    assert out == {"traffic": 2.0, "lidar": 2.0, "zzz": 0.5}
    assert mean_stage_ms([]) == {}


def test_time_env_steps_every_action_and_resets_between_episodes() -> None:
    env = _CountingEnv()
    timing = time_env(lambda: env, np.array([0, 1, 2, 3, 4, 0, 1]), 11, np.array([4]), "fake")
    assert env.actions == [4, 0, 1, 2, 3, 4, 0, 1]
    # Seeded once; episodes end after steps 3 and 6 of the 8 (both timed), each reset unseeded.
    assert env.resets == [11, None, None]
    assert timing.steps == 7 and timing.episodes_ended == 2 and env.closed
    assert timing.stages_ms["camera"] == 2.0 and "total" not in timing.stages_ms
    assert timing.steps_per_s > 0
    assert timing.ms_per_step == pytest.approx(1e3 * timing.seconds / 7)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("steps", 0),
        ("threads", 0),
        ("perception", "lidar"),
        ("vehicles_count", -1),
        ("train_steps", 0),
        ("train_n_steps", 1),
        ("train_workers", 1),
    ],
)
def test_bench_config_names_the_bad_field(field: str, value: Any) -> None:
    with pytest.raises(ValueError, match=field):
        EnvBenchConfig(**{field: value})


def test_cli_bench_writes_the_figures(tmp_path, capsys) -> None:
    out = tmp_path / "bench.json"
    argv = ["env", "bench", "--steps", "5", "--warmup", "1", "--perception", "oracle"]
    argv += ["--vehicles", "3", "--json", str(out), "--no-progress"]
    argv += ["--road-renderer", "tinyrenderer"]
    args = build_parser().parse_args(argv)
    assert args.handler(args) == 0
    result = json.loads(out.read_text())
    assert result["config"]["env_kwargs"] == {
        "road_renderer": "tinyrenderer",
        "traffic_backend": "vector",
    }
    assert {"highway_fast", "mcff", "ratio", "oracle", "oracle_ratio", "machine", "config"} <= set(
        result
    )
    assert result["mcff"]["perception"] == "oracle" and result["oracle"] is None
    assert result["highway_fast"]["steps"] == 5 and result["mcff"]["steps"] == 5
    assert result["ratio"] > 0
    assert result["ratio"] == pytest.approx(
        result["mcff"]["steps_per_s"] / result["highway_fast"]["steps_per_s"]
    )
    stages = result["mcff"]["stages_ms"]
    assert {"traffic", "camera", "lidar", "observation", "other"} <= set(stages)
    assert result["machine"]["torch_threads"] == 1
    assert result["training"] is None and result["training_ratios"] is None  # not asked for
    assert "ratio (oracle / highway-fast-v0)" in capsys.readouterr().out


def test_cli_bench_without_checkpoint_exits_1(tmp_path, capsys) -> None:
    missing = tmp_path / "nope.pt"
    args = build_parser().parse_args(["env", "bench", "--detector-checkpoint", str(missing)])
    assert args.handler(args) == 1
    assert str(missing) in capsys.readouterr().err


def test_time_training_counts_whole_rollouts_in_processes_and_in_place() -> None:
    import gymnasium as gym

    make = lambda: gym.make("CartPole-v1")  # noqa: E731  (light: the timing loop is the point)
    for n_envs, subproc in ((1, False), (2, True)):
        timing = time_training(make, n_envs, 10, 4, 0, "CartPole-v1", subproc=subproc)
        rollout = 4 * n_envs  # whole rollouts of n_steps per env covering the 10 steps
        assert timing.rollouts == -(-10 // rollout) and timing.steps == timing.rollouts * rollout
        assert (timing.n_envs, timing.vec_env) == (n_envs, "subproc" if subproc else "dummy")
        assert timing.policy == "MlpPolicy" and timing.perception is None
        assert timing.steps_per_s == pytest.approx(timing.steps / timing.seconds)


def test_time_training_on_mcff_drive_uses_the_given_extractor() -> None:
    from agents.features import ObjectSetExtractor
    from mcff_gym.env_bench import _mcff_maker

    make = _mcff_maker(EnvBenchConfig(perception="oracle", vehicles_count=3), "oracle")
    timing = time_training(make, 1, 6, 3, 0, "MCFFDrive-v0", "oracle",
                           features_extractor=ObjectSetExtractor)  # fmt: skip
    assert timing.policy == "MultiInputPolicy(ObjectSetExtractor)"
    assert (timing.rollouts, timing.steps, timing.perception) == (2, 6, "oracle")


def test_cli_bench_train_throughput_reports_both_envs_and_vec_envs(
    tmp_path, capsys, monkeypatch
) -> None:
    from mcff_gym import env_bench

    calls = []

    def fake_time_training(make, n_envs, steps, n_steps, seed, env_id, perception=None,
                           subproc=False, features_extractor=None):  # fmt: skip
        calls.append((env_id, n_envs, subproc, steps, n_steps, features_extractor))
        rate = (10.0 if env_id == "highway-fast-v0" else 5.0) * n_envs
        return env_bench.TrainTiming(env_id, perception, n_envs, "subproc" if subproc else "dummy",
                                     "policy", n_steps, 1, n_steps * n_envs, 1.0, rate)  # fmt: skip

    monkeypatch.setattr(env_bench, "time_training", fake_time_training)
    out = tmp_path / "bench.json"
    argv = ["env", "bench", "--steps", "2", "--warmup", "0", "--perception", "oracle"]
    argv += ["--vehicles", "3", "--json", str(out), "--no-progress", "--train-throughput"]
    argv += ["--train-steps", "10", "--train-n-steps", "4", "--train-workers", "3"]
    args = build_parser().parse_args(argv)
    assert args.handler(args) == 0
    from agents.features import ObjectSetExtractor

    assert calls == [
        ("highway-fast-v0", 1, False, 10, 4, None),
        ("MCFFDrive-v0", 1, False, 10, 4, ObjectSetExtractor),
        ("highway-fast-v0", 3, True, 10, 4, None),
        ("MCFFDrive-v0", 3, True, 10, 4, ObjectSetExtractor),
    ]
    result = json.loads(out.read_text())
    assert result["config"]["train_throughput"] is True
    kinds = [(t["env_id"], t["n_envs"], t["vec_env"]) for t in result["training"]]
    assert kinds == [
        ("highway-fast-v0", 1, "dummy"),
        ("MCFFDrive-v0", 1, "dummy"),
        ("highway-fast-v0", 3, "subproc"),
        ("MCFFDrive-v0", 3, "subproc"),
    ]
    assert result["training"][1]["perception"] == "oracle"
    assert result["training_ratios"] == {"1": 0.5, "3": 0.5}
    printed = capsys.readouterr().out
    assert "training ratio (3 env(s), oracle / highway-fast-v0): 0.500" in printed
