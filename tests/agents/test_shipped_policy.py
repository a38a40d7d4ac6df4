"""The shipped PPO agents (the default and its blind twin) load and replay their recorded
episodes, and the demo drives the default."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import gymnasium as gym
import pytest

from agents import evaluate as evaluate_module
from agents.evaluate import (
    ENV_ID,
    SHIPPED_POLICIES,
    load_policy,
    run_episode,
    shipped_manifest,
)
from detector.io.checkpoint import default_checkpoint_path
from mcff.cli import main


@pytest.mark.parametrize("name", SHIPPED_POLICIES)
def test_the_shipped_policies_ship_small_with_their_manifests(name: str) -> None:
    path = SHIPPED_POLICIES[name]
    assert path.is_file(), f"no shipped policy {name!r} at {path}"
    assert path.stat().st_size < 10 * 2**20
    manifest = shipped_manifest(path)
    loaded = load_policy(name)
    assert loaded.label == name and loaded.perception == manifest["perception"]
    assert not loaded.continuous
    for key in ("algo", "weather", "env_kwargs", "train_command", "regression_episodes"):
        assert key in manifest, key
    # Trained and recorded with the detector shipped beside it: a new detector
    # must come with retrained (or re-recorded) policies.
    shipped = hashlib.sha256(default_checkpoint_path().read_bytes()).hexdigest()
    assert manifest["detector_checkpoint_sha256"] == shipped


def test_the_default_and_its_blind_twin_share_the_recipe() -> None:
    default = shipped_manifest(SHIPPED_POLICIES["default"])
    twin = shipped_manifest(SHIPPED_POLICIES["blind-twin"])
    assert default["perception"] == "mcff"
    assert twin["perception"] == "blind" and not default["hidden_keys"]
    same = ("algo", "weather", "env_kwargs", "timesteps", "seed", "gamma")
    assert {k: default[k] for k in same} == {k: twin[k] for k in same}


@pytest.mark.parametrize("name", SHIPPED_POLICIES)
def test_regression_check_the_shipped_policy_replays_its_recorded_episodes(name: str) -> None:
    # A regression check, not a benchmark: the episodes recorded when the policy was
    # shipped (studies/ship_policy.py), replayed with the shipped detector. The
    # tolerance admits another machine's float rounding, not a different policy.
    manifest = shipped_manifest(SHIPPED_POLICIES[name])
    policy = load_policy(name).policy
    env = gym.make(ENV_ID, perception=manifest["perception"], weather="mix")
    try:
        for recorded in manifest["regression_episodes"]:
            episode = run_episode(env, policy, recorded["seed"])
            assert episode.crashed == recorded["crashed"], (name, recorded, episode)
            assert episode.steps == recorded["steps"], (name, recorded, episode)
            assert episode.episode_return == pytest.approx(recorded["return"], abs=0.5)
            assert episode.mean_speed_mps == pytest.approx(recorded["mean_speed_mps"], abs=0.5)
    finally:
        env.close()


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
    monkeypatch.setitem(evaluate_module.SHIPPED_POLICIES, "default", missing)
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--perception", "oracle", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert str(missing) in err and "mcff agent train" in err
    assert not out.exists()
    assert main(["demo", "--out", str(out), "--policy", str(tmp_path / "none.zip")]) == 1
    assert "none.zip" in capsys.readouterr().err and not out.exists()
