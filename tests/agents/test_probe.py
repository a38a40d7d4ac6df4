"""mcff agent probe: the edits, the caution, the commanded speed change, the verdicts, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agents.probe import (
    EDITS,
    OBSERVED,
    ProbeConfig,
    caution,
    clear_range_scaled,
    commanded_speed_change,
    edited,
    load_probed_policy,
    probe_frames,
    rises,
    speed_steps,
    widened,
)
from detector.errors import ConfigError, PolicyError
from mcff.cli import main
from mcff_gym.observation import (
    OBJ_DX,
    OBJ_HALF_X,
    OBJ_HALF_Y,
    OBJ_HALF_Z,
    OBJ_MAU,
    OBJ_NMI,
    OBJ_SCORE,
    SCENE_COUNT,
    SCENE_MAU,
    SCENE_NMI,
)
from mcff_gym.sensing.degradation import WEATHER_PRESETS

# highway-env's DiscreteMetaAction.ACTIONS_ALL, written out: the test checks against it.
ACTIONS = {0: "LANE_LEFT", 1: "IDLE", 2: "LANE_RIGHT", 3: "FASTER", 4: "SLOWER"}
FASTER, SLOWER = 3, 4
SPEEDS = (10.0, 15.0, 20.0, 25.0, 30.0)
K = 3


def _batch(b: int = 4, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    mask = np.zeros((b, K), dtype=np.float32)
    mask[:, :2] = 1.0
    objects = rng.uniform(0.1, 0.4, size=(b, K, 14)).astype(np.float32) * mask[..., None]
    ego = np.zeros((b, 6), dtype=np.float32)
    ego[:, 0] = 20.0 / 40.0  # mid-list: both steps are 5 m/s
    return {
        "ego": ego,
        "objects": objects,
        "mask": mask,
        "scene": rng.uniform(0.1, 0.4, size=(b, 3)).astype(np.float32),
        "clear_range": rng.uniform(0.2, 1.0, size=(b, 5)).astype(np.float32),
    }


def test_the_actions_are_highway_envs() -> None:
    from highway_env.envs.common.action import DiscreteMetaAction

    assert DiscreteMetaAction.ACTIONS_ALL == ACTIONS


def test_widths_edit_scales_exactly_the_width_columns_and_clips() -> None:
    obs = _batch()
    obs["objects"][0, 0, OBJ_MAU] = 0.3  # x4 = 1.2: clipped to 1
    before = {k: v.copy() for k, v in obs.items()}
    wide = widened(obs, 4.0)
    widths = [OBJ_HALF_X, OBJ_HALF_Y, OBJ_HALF_Z, OBJ_MAU]
    others = [c for c in range(14) if c not in widths]
    expected = np.minimum(before["objects"][..., widths] * 4.0, 1.0)
    np.testing.assert_allclose(wide["objects"][..., widths], expected, rtol=1e-6)
    assert wide["objects"][0, 0, OBJ_MAU] == 1.0
    np.testing.assert_array_equal(wide["objects"][..., others], before["objects"][..., others])
    assert OBJ_NMI in others and OBJ_SCORE in others and OBJ_DX in others
    # The scene's mean MAU is a width; its NMI and count are not.
    np.testing.assert_allclose(
        wide["scene"][:, SCENE_MAU], np.minimum(before["scene"][:, SCENE_MAU] * 4.0, 1.0)
    )
    for column in (SCENE_NMI, SCENE_COUNT):
        np.testing.assert_array_equal(wide["scene"][:, column], before["scene"][:, column])
    np.testing.assert_array_equal(wide["objects"][:, 2], 0.0)  # the invalid slot
    np.testing.assert_array_equal(wide["clear_range"], before["clear_range"])
    for key in before:  # a copy: the input is untouched
        np.testing.assert_array_equal(obs[key], before[key])
    with pytest.raises(ValueError, match="finite and >= 0"):
        widened(obs, -1.0)


def test_clear_range_edit_scales_it_and_clips_to_the_unit_interval() -> None:
    obs = _batch()
    before = obs["clear_range"].copy()
    half = clear_range_scaled(obs, 0.5)
    np.testing.assert_allclose(half["clear_range"], before * 0.5, rtol=1e-6)
    assert half["clear_range"].dtype == np.float32
    np.testing.assert_array_equal(clear_range_scaled(obs, 3.0)["clear_range"].max(), 1.0)
    np.testing.assert_array_equal(half["objects"], obs["objects"])
    np.testing.assert_array_equal(obs["clear_range"], before)
    by_name = {e.name: e for e in EDITS}
    np.testing.assert_allclose(
        edited(obs, by_name["clear x0.25"])["clear_range"], before * 0.25, rtol=1e-6
    )
    assert edited(obs, by_name[OBSERVED]) is obs
    with pytest.raises(ValueError, match="no 'clear_range'"):
        clear_range_scaled({k: v for k, v in obs.items() if k != "clear_range"}, 0.5)


def test_speed_steps_follow_the_target_speeds_and_stop_at_their_ends() -> None:
    speeds = np.array([10.0, 19.0, 21.0, 30.0, 35.0, 3.0])
    steps = speed_steps(ACTIONS, SPEEDS, speeds)
    np.testing.assert_array_equal(steps[:, FASTER], [5, 5, 5, 0, 0, 5])
    np.testing.assert_array_equal(steps[:, SLOWER], [0, -5, -5, -5, -5, 0])
    np.testing.assert_array_equal(steps[:, [0, 1, 2]], 0.0)
    # Uneven spacing (highway-env's index assumes an even one): the step is the list's own.
    uneven = speed_steps(ACTIONS, (20.0, 22.0, 30.0), np.array([23.0]))
    np.testing.assert_array_equal(uneven[0, [FASTER, SLOWER]], [8.0, -2.0])
    with pytest.raises(ValueError, match="increasing"):
        speed_steps(ACTIONS, (20.0,), speeds)


def test_commanded_speed_change_of_a_hand_made_table() -> None:
    probs = np.array(
        [
            [0.1, 0.2, 0.1, 0.5, 0.1],  # 5 * (0.5 - 0.1) = 2.0
            [0.0, 0.0, 0.0, 0.0, 1.0],  # -5
            [0.2, 0.2, 0.2, 0.2, 0.2],  # at the top speed: FASTER moves nothing, -5 * 0.2
        ]
    )
    steps = speed_steps(ACTIONS, SPEEDS, np.array([20.0, 20.0, 30.0]))
    np.testing.assert_allclose(commanded_speed_change(probs, steps), [2.0, -5.0, -1.0])
    np.testing.assert_allclose(caution(probs, ACTIONS), [-0.4, 1.0, 0.0])
    flat = np.array([0.0, 0.0, 0.0, 5.0, -5.0])  # one step row for all frames
    np.testing.assert_allclose(commanded_speed_change(probs, flat), [2.0, -5.0, 0.0])


def _softmax(logits: np.ndarray) -> np.ndarray:
    e = np.exp(logits - logits.max(axis=1, keepdims=True))
    return e / e.sum(axis=1, keepdims=True)


def _cautious(obs: dict[str, np.ndarray]) -> np.ndarray:
    """SLOWER's logit grows with the MAU and with a short clear range."""
    logits = np.zeros((len(obs["mask"]), 5))
    logits[:, SLOWER] = 5.0 * obs["objects"][:, 0, OBJ_MAU] + 2.0 * (1.0 - obs["clear_range"][:, 2])
    return _softmax(logits)


def _reckless(obs: dict[str, np.ndarray]) -> np.ndarray:
    """FASTER's logit grows with the MAU and with a short clear range."""
    logits = np.zeros((len(obs["mask"]), 5))
    logits[:, FASTER] = 5.0 * obs["objects"][:, 0, OBJ_MAU] + 2.0 * (1.0 - obs["clear_range"][:, 2])
    return _softmax(logits)


def _blind_to_clear(obs: dict[str, np.ndarray]) -> np.ndarray:
    logits = np.zeros((len(obs["mask"]), 5))
    logits[:, SLOWER] = 5.0 * obs["objects"][:, 0, OBJ_MAU]
    return _softmax(logits)


def test_verdicts_pass_a_cautious_policy_and_fail_a_reckless_one() -> None:
    obs = _batch()
    cautious = probe_frames(_cautious, obs, ACTIONS, SPEEDS)
    assert cautious["frames"] == 4 and list(cautious["edits"]) == [e.name for e in EDITS]
    assert cautious["verdicts"] == {"widths x2 < x4": True, "clear x0.5 < x0.25": True}
    rows = cautious["edits"]
    assert rows[OBSERVED]["caution_change"] == 0.0
    assert rows["widths x4"]["caution_change"] > rows["widths x2"]["caution_change"] > 0
    # More SLOWER, less FASTER: the commanded speed falls (mid-list, steps of 5 m/s).
    assert rows["widths x4"]["speed_change_vs_observed_mps"] < 0
    p = np.array(rows["widths x2"]["probs"])
    assert rows["widths x2"]["speed_change_mps"] == pytest.approx(5 * (p[FASTER] - p[SLOWER]))

    reckless = probe_frames(_reckless, obs, ACTIONS, SPEEDS)
    assert reckless["verdicts"] == {"widths x2 < x4": False, "clear x0.5 < x0.25": False}
    assert reckless["edits"]["widths x4"]["speed_change_vs_observed_mps"] > 0
    # Equal answers are no rise: a policy blind to the clear range fails that verdict.
    blind = probe_frames(_blind_to_clear, obs, ACTIONS, SPEEDS)
    assert blind["verdicts"] == {"widths x2 < x4": True, "clear x0.5 < x0.25": False}
    assert blind["edits"]["clear x0.25"]["caution_change"] == 0.0


def test_rises_is_strict_and_needs_the_observed_below() -> None:
    assert rises({OBSERVED: 0.0, "a": 0.1, "b": 0.2}, "a", "b")
    assert not rises({OBSERVED: 0.0, "a": 0.2, "b": 0.2}, "a", "b")
    assert not rises({OBSERVED: 0.3, "a": 0.1, "b": 0.2}, "a", "b")
    assert not rises({OBSERVED: 0.0, "a": 0.2, "b": 0.1}, "a", "b")


def test_bad_input_is_refused_before_any_env(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="episodes"):
        ProbeConfig(episodes=0)
    with pytest.raises(ConfigError, match="action_type"):
        ProbeConfig(env_kwargs={"action_type": "continuous"})
    with pytest.raises(PolicyError, match="none.zip"):
        load_probed_policy(str(tmp_path / "none.zip"))
    with pytest.raises(PolicyError, match="no action distribution"):
        load_probed_policy("cautious-rule")


def test_a_continuous_policy_is_refused(tmp_path: Path) -> None:
    import gymnasium as gym
    from stable_baselines3 import PPO

    env = gym.make("mcff_gym:MCFFDriveOracle-v0", action_type="continuous")
    try:
        PPO("MultiInputPolicy", env, seed=0, device="cpu", n_steps=8, batch_size=8).save(
            tmp_path / "c.zip"
        )
    finally:
        env.close()
    with pytest.raises(PolicyError, match="Discrete"):
        load_probed_policy(str(tmp_path / "c.zip"))


QUICK = [
    "--perception=oracle",
    "--env-arg=vehicles_count=4",
    "--env-arg=duration_s=6.0",
    '--env-arg=camera={"width_px": 104, "height_px": 32}',
    '--env-arg=lidar={"beams": 8, "azimuth_steps": 32}',
    "--no-progress",
]


def test_cli_probes_the_shipped_policy_end_to_end(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "probe.json"
    argv = ["agent", "probe", "--policy", "default", "--episodes", "1", "--seed", "3", *QUICK]
    assert main([*argv, "--json", str(out)]) == 0
    table = capsys.readouterr().out
    report = json.loads(out.read_text())
    assert report["actions"] == [ACTIONS[i] for i in range(5)]
    assert report["target_speeds_mps"] == list(SPEEDS)
    assert report["observes"] == {"widths": True, "clear_range": True}
    frames = report["all"]["frames"]
    assert 1 <= frames <= 6 and set(report["by_weather"]) <= set(WEATHER_PRESETS)
    assert sum(e["frames"] for e in report["by_weather"].values()) == frames
    assert "| clear x0.5 |" in table and "| widths x2 < x4 |" in table
    assert not list(tmp_path.glob(".*.tmp"))  # the atomic write left no temp file


def test_cli_marks_the_clear_range_edits_of_a_policy_that_does_not_see_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from agents.train import TrainConfig, train

    run = tmp_path / "bounds_only"
    config = TrainConfig(
        perception="oracle",
        timesteps=32,
        out_dir=run,
        n_envs=1,
        vec_env="dummy",
        n_steps=32,
        batch_size=32,
        eval_freq=32,
        eval_episodes=1,
        checkpoint_freq=32,
        progress_bar=False,
        tensorboard=False,
        env_kwargs={"vehicles_count": 4, "duration_s": 6.0},
        hidden_keys=("clear_range", "sensor_condition"),
    )
    train(config)
    out = tmp_path / "probe.json"
    policy = str(run / "final_model.zip")
    argv = ["agent", "probe", "--policy", policy, "--episodes", "1", "--seed", "3", *QUICK]
    assert main([*argv, "--json", str(out)]) == 0
    table = capsys.readouterr().out
    report = json.loads(out.read_text())
    assert report["observes"] == {"widths": True, "clear_range": False}
    rows = report["all"]["edits"]
    for name in ("clear x0.5", "clear x0.25"):  # not observed: cannot move
        assert rows[name]["caution_change"] == 0.0
    assert report["all"]["verdicts"]["clear x0.5 < x0.25"] is False
    assert "| clear x0.5 (not observed) |" in table


def test_cli_bad_input_exits_2_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["agent", "probe", "--no-progress"]
    cases = [
        (["--policy", str(tmp_path / "none.zip")], "none.zip"),
        (["--policy", "default", "--episodes", "0"], "episodes must be an integer >= 1"),
        (["--policy", "idle"], "no action distribution"),
        (["--policy", "default", "--json", str(tmp_path)], "is a folder"),
    ]
    for args, message in cases:
        assert main([*base, *args]) == 2, args
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, err
