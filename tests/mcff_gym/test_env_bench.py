"""``mcff env bench``: the pure helpers, and a 5-step run of the real command."""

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
    [("steps", 0), ("threads", 0), ("perception", "lidar"), ("vehicles_count", -1)],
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
    assert result["config"]["env_kwargs"] == {"road_renderer": "tinyrenderer"}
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
    assert "ratio (oracle / highway-fast-v0)" in capsys.readouterr().out


def test_cli_bench_without_checkpoint_exits_1(tmp_path, capsys) -> None:
    missing = tmp_path / "nope.pt"
    args = build_parser().parse_args(["env", "bench", "--detector-checkpoint", str(missing)])
    assert args.handler(args) == 1
    assert str(missing) in capsys.readouterr().err
