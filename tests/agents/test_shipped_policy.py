"""The shipped PPO agent loads, drives with the shipped detector, and the demo uses it."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import pytest

from agents import evaluate as evaluate_module
from agents.evaluate import (
    DEFAULT_POLICY_PATH,
    DEFAULT_POLICY_PERCEPTION,
    ENV_ID,
    episode_seeds,
    load_policy,
    run_episode,
)
from mcff.cli import main


def test_the_default_policy_ships_small_and_loads() -> None:
    assert DEFAULT_POLICY_PATH.is_file(), f"no shipped policy at {DEFAULT_POLICY_PATH}"
    assert DEFAULT_POLICY_PATH.stat().st_size < 10 * 2**20
    loaded = load_policy("default")
    assert loaded.label == "default" and loaded.perception == DEFAULT_POLICY_PERCEPTION == "mcff"
    assert not loaded.continuous


def test_the_default_policy_drives_the_first_evaluation_episodes() -> None:
    # The first two of docs/agents.md's 50 weather-mix episodes (seed 0), with the
    # detector recalibrated on 2026-12-24 (box-wise bounds at the clear range's
    # threshold; the policy was trained on the 2026-12-20 detector): the agent
    # finished both without a crash at returns 17.0 and 12.0 (19.9 and 18.4 m/s)
    # with either of that day's two calibrations (cal_4100, then cal_4120),
    # where always-SLOWER averages 2.35. An untrained or wrongly loaded network
    # does not drive 40 steps at that speed.
    policy = load_policy("default").policy
    env = gym.make(ENV_ID, perception="mcff", weather="mix")
    try:
        stats = [run_episode(env, policy, seed) for seed in episode_seeds(0, 50)[:2]]
    finally:
        env.close()
    for episode in stats:
        assert not episode.crashed and episode.steps == 40, episode
        assert episode.episode_return > 8.0, episode
        assert episode.mean_speed_mps > 15.0, episode


def test_a_corrupt_policy_file_is_named(tmp_path: Path) -> None:
    bad = tmp_path / "policy.zip"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="policy.zip"):
        load_policy(str(bad))


def test_another_algorithms_zip_is_named_not_a_type_error(tmp_path: Path) -> None:
    import gymnasium as gym
    from stable_baselines3 import DQN

    env = gym.make("mcff_gym:MCFFDriveOracle-v0")
    try:
        DQN("MultiInputPolicy", env, seed=0, device="cpu", buffer_size=10).save(tmp_path / "q.zip")
    finally:
        env.close()
    # No manifest beside it, so "auto" reads it as PPO, the fallback.
    with pytest.raises(ValueError, match=r"q\.zip is not a readable SB3 ppo model"):
        load_policy(str(tmp_path / "q.zip"))
    assert load_policy(str(tmp_path / "q.zip"), algo="dqn").policy.__class__ is DQN


def test_demo_drives_with_the_named_policy(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "demo"
    argv = ["demo", "--out", str(out), "--steps", "2", "--vehicles", "2", "--no-progress"]
    argv += ["--perception", "oracle", "--policy", "slower"]
    assert main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["policy"] == "slower" and summary["steps"] == 2
    assert "policy slower" in capsys.readouterr().out


def test_demo_defaults_to_the_shipped_policy(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "ppo_default.zip"
    monkeypatch.setattr(evaluate_module, "DEFAULT_POLICY_PATH", missing)
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--perception", "oracle", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert str(missing) in err and "mcff agent train" in err
    assert not out.exists()
    assert main(["demo", "--out", str(out), "--policy", str(tmp_path / "none.zip")]) == 1
    assert "none.zip" in capsys.readouterr().err and not out.exists()
