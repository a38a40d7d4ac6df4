"""A short PPO run, its saved policy, resuming, ``mcff agent eval`` reproducibility, compare."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.type_aliases import TrainFreq

from agents import evaluate as evaluate_module
from agents.compare import compare
from agents.evaluate import (
    EpisodeStats,
    EvalConfig,
    evaluate,
    load_policy,
    mean_interval,
    summarize,
    t_two_sided_p,
    wilson_interval,
)
from agents.policies.rule import CautiousRuleConfig, CautiousRulePolicy
from agents.train import TrainConfig, latest_checkpoint, restore_eval_history, train
from mcff.cli import main

# Oracle perception, few cars and tiny sensors: the training loop is the point, not the detector.
ENV_KWARGS: dict[str, Any] = {
    "vehicles_count": 4,
    "duration_s": 6.0,
    "camera": {"width_px": 104, "height_px": 32},
    "lidar": {"beams": 8, "azimuth_steps": 32},
}
ENV_ARGS = [f"--env-arg={k}={json.dumps(v)}" for k, v in ENV_KWARGS.items()]


def _config(out: Path, **kwargs: object) -> TrainConfig:
    base: dict[str, object] = dict(
        algo="ppo",
        perception="oracle",
        timesteps=64,
        out_dir=out,
        n_envs=2,
        vec_env="dummy",
        n_steps=32,
        batch_size=32,
        eval_freq=64,
        eval_episodes=1,
        checkpoint_freq=32,
        progress_bar=False,
        tensorboard=True,
        env_kwargs=ENV_KWARGS,
    )
    base.update(kwargs)
    return TrainConfig(**base)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ppo_run")
    result = train(_config(out))
    assert result.num_timesteps == 64
    return out


def test_short_ppo_run_writes_its_folder(run_dir: Path) -> None:
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["algo"] == "ppo" and manifest["perception"] == "oracle"
    assert manifest["done"] is True and manifest["num_timesteps"] == 64
    assert (run_dir / "final_model.zip").is_file()
    assert (run_dir / "eval" / "evaluations.npz").is_file()
    assert any((run_dir / "tb").rglob("events.out.tfevents.*"))
    found = latest_checkpoint(run_dir)
    assert found is not None and found[1] == 64


def test_saved_policy_loads_and_acts(run_dir: Path) -> None:
    import gymnasium as gym

    loaded = load_policy(str(run_dir / "final_model.zip"))
    assert loaded.perception == "oracle" and not loaded.continuous
    env = gym.make("mcff_gym:MCFFDrive-v0", perception="oracle", **ENV_KWARGS)
    try:
        obs, _ = env.reset(seed=0)
        first, _ = loaded.policy.predict(obs, deterministic=True)
        again, _ = loaded.policy.predict(obs, deterministic=True)
        assert env.action_space.contains(int(first)) and int(first) == int(again)
        obs, *_ = env.step(int(first))
    finally:
        env.close()


def test_existing_run_needs_resume_and_same_arguments(run_dir: Path) -> None:
    with pytest.raises(ValueError, match="resume"):
        train(_config(run_dir))
    with pytest.raises(ValueError, match="perception"):
        train(_config(run_dir, perception="blind", resume=True))


def test_resume_continues_from_latest_checkpoint(tmp_path: Path, run_dir: Path) -> None:
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(run_dir, out)
    result = train(_config(out, timesteps=128, resume=True))
    assert result.resumed_from == out / "checkpoints" / "model_64_steps.zip"
    assert result.num_timesteps == 128
    assert latest_checkpoint(out) == (out / "checkpoints" / "model_128_steps.zip", 128)
    # The first piece's evaluation survives the resume (SB3's callback alone forgets it).
    with np.load(out / "eval" / "evaluations.npz") as saved:
        assert saved["timesteps"].tolist() == [64, 128]


def test_restore_eval_history_keeps_the_best_and_drops_redone_steps(tmp_path: Path) -> None:
    import gymnasium as gym
    from stable_baselines3.common.callbacks import EvalCallback

    path = tmp_path / "evaluations.npz"
    np.savez(
        path,
        timesteps=[100, 200, 300],
        results=[[1.0, 3.0], [5.0, 7.0], [9.0, 11.0]],
        ep_lengths=[[10, 10], [20, 20], [30, 30]],
        successes=[[True, False], [False, False], [True, True]],
    )
    callback = EvalCallback(gym.make("CartPole-v1"))
    restore_eval_history(callback, path, resumed_steps=200)
    assert callback.evaluations_timesteps == [100, 200]
    assert callback.evaluations_results == [[1.0, 3.0], [5.0, 7.0]]
    assert callback.evaluations_length == [[10, 10], [20, 20]]
    assert callback.evaluations_successes == [[True, False], [False, False]]
    # best_model.zip may hold the 300-step policy, so its mean return still counts.
    assert callback.best_mean_reward == 10.0

    fresh = EvalCallback(gym.make("CartPole-v1"))
    restore_eval_history(fresh, tmp_path / "missing.npz", resumed_steps=200)
    assert fresh.evaluations_timesteps == [] and fresh.best_mean_reward == -np.inf


def test_agent_eval_is_reproducible(tmp_path: Path, run_dir: Path) -> None:
    def run(seed: int, name: str) -> dict:
        argv = [
            "agent", "eval", "--policy", str(run_dir / "final_model.zip"), "--weather", "clear",
            "--episodes", "2", "--seed", str(seed), "--json", str(tmp_path / name),
            "--no-progress", *ENV_ARGS,
        ]  # fmt: skip
        assert main(argv) == 0
        return dict(json.loads((tmp_path / name).read_text()))

    reports = [run(7, "a.json"), run(7, "b.json")]
    assert reports[0] == reports[1]
    clear = reports[0]["presets"]["clear"]
    assert len(clear["episodes"]) == 2
    assert reports[0]["perception"] == "oracle"  # from the run's manifest
    assert reports[0]["actions"] == "deterministic"
    for metric in evaluate_module.METRICS:
        estimate = clear["metrics"][metric]
        assert estimate["low"] is None or estimate["low"] <= estimate["value"] <= estimate["high"]
    # A different seed gives other episodes.
    other = run(8, "c.json")["presets"]["clear"]["episodes"]
    assert [e["seed"] for e in other] != [e["seed"] for e in clear["episodes"]]


def test_stochastic_eval_is_reproducible_per_episode(tmp_path: Path, run_dir: Path) -> None:
    def run(episodes: int, name: str) -> dict:
        argv = [
            "agent", "eval", "--policy", str(run_dir / "final_model.zip"), "--weather", "clear",
            "--episodes", str(episodes), "--seed", "7", "--stochastic", "--json",
            str(tmp_path / name), "--no-progress", *ENV_ARGS,
        ]  # fmt: skip
        assert main(argv) == 0
        return dict(json.loads((tmp_path / name).read_text()))

    two, again, one = run(2, "a.json"), run(2, "b.json"), run(1, "c.json")
    assert two == again
    assert two["actions"] == "sampled"
    # Draws are reseeded from each episode's seed: episode 1 does not depend on how many follow.
    assert one["presets"]["clear"]["episodes"][0] == two["presets"]["clear"]["episodes"][0]


def test_stochastic_eval_refuses_a_rule_policy_before_running(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    out = tmp_path / "rule.json"
    argv = ["agent", "eval", "--policy", "cautious-rule", "--stochastic", "--json", str(out)]
    assert main(argv) == 2
    assert "--stochastic" in capsys.readouterr().err and not out.exists()


def test_rule_args_configure_the_rule_and_are_recorded(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    out = tmp_path / "rule.json"
    base = ["agent", "eval", "--weather", "clear", "--episodes", "1", "--seed", "1",
            "--perception", "oracle", "--no-progress", *ENV_ARGS, "--json", str(out)]  # fmt: skip
    # Refused before any episode: another policy, an unknown field, a bad value.
    assert main([*base, "--policy", "slower", "--rule-arg", "mau_margin=2"]) == 2
    assert "applies to cautious-rule" in capsys.readouterr().err
    assert main([*base, "--policy", "cautious-rule", "--rule-arg", "mau=2"]) == 2
    assert "unknown CautiousRuleConfig field(s) ['mau']" in capsys.readouterr().err
    assert main([*base, "--policy", "cautious-rule", "--rule-arg", "mau_margin=-1"]) == 2
    assert "mau_margin must be finite and >= 0" in capsys.readouterr().err
    assert not out.exists()
    rule = [
        "--policy",
        "cautious-rule",
        "--rule-arg",
        "mau_margin=2.5",
        "--rule-arg",
        "min_gap_m=7",
    ]
    assert main([*base, *rule]) == 0
    report = json.loads(out.read_text())
    expected = dataclasses.asdict(CautiousRuleConfig(mau_margin=2.5, min_gap_m=7.0))
    assert report["rule_config"] == expected
    assert report["policy"] == "cautious-rule mau_margin=2.5 min_gap_m=7"
    assert main([*base, "--policy", "cautious-rule"]) == 0
    assert json.loads(out.read_text())["rule_config"] == dataclasses.asdict(CautiousRuleConfig())
    # The rule drives at the env's decision rate, so its hold stays blind_hold_s seconds.
    five_hz = [*base, "--policy", "cautious-rule", "--env-arg", "policy_frequency_hz=5"]
    assert main([*five_hz, "--rule-arg", "policy_frequency_hz=2"]) == 2
    assert "differs from the env's policy_frequency_hz=5" in capsys.readouterr().err
    assert main([*five_hz, "--env-arg", "duration_s=2"]) == 0
    recorded = json.loads(out.read_text())["rule_config"]
    assert (recorded["policy_frequency_hz"], recorded["blind_hold_s"]) == (5.0, 5.0)


def test_load_policy_passes_the_rule_config_to_the_rule_only() -> None:
    config = CautiousRuleConfig(mau_margin=3.0)
    policy = load_policy("cautious-rule", rule=config).policy
    assert isinstance(policy, CautiousRulePolicy) and policy.config is config
    with pytest.raises(ValueError, match="cautious-rule only"):
        load_policy("slower", rule=config)


def test_evaluate_rule_and_constant_policies_and_compare(tmp_path: Path) -> None:
    paths = []
    for name in ("cautious-rule", "slower"):
        loaded = load_policy(name)
        config = EvalConfig(presets=("clear",), episodes=2, seed=1, perception="oracle",
                            env_kwargs=ENV_KWARGS)  # fmt: skip
        report = evaluate(loaded.policy, config, label=name)
        episodes = report["presets"]["clear"]["episodes"]
        speeds = [e["mean_speed_mps"] for e in episodes]
        assert report["presets"]["clear"]["metrics"]["mean_speed_mps"]["value"] == pytest.approx(
            float(np.mean(speeds))
        )
        path = tmp_path / f"{name}.json"
        evaluate_module.write_json(report, path)
        paths.append(path)
    result = compare(paths, tmp_path / "cmp")
    table = result.table_path.read_text()
    assert "cautious-rule (oracle)" in table and "slower (oracle)" in table
    main_table, paired = table.split("Paired collisions")
    assert main_table.count("| clear |") == 2
    # Same seed, same episodes: the two policies are paired, once.
    assert paired.count("| cautious-rule (oracle) | slower (oracle) | clear | 2 |") == 1
    assert result.plot_path.stat().st_size > 0


def test_default_policy_missing_exits_1(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(evaluate_module.SHIPPED_POLICIES, "default", tmp_path / "ppo_default.zip")
    assert main(["agent", "eval", "--policy", "default", "--episodes", "1"]) == 1
    err = capsys.readouterr().err
    assert "ppo_default.zip" in err and "mcff agent train" in err


def test_wilson_interval_known_value() -> None:
    # Wilson 95% for 3/10 (e.g. Newcombe 1998, Table I): 0.1078 to 0.6032.
    low, high = wilson_interval(3, 10)
    assert low == pytest.approx(0.1078, abs=1e-4) and high == pytest.approx(0.6032, abs=1e-4)
    # 0 of n: lower bound exactly 0, upper z^2 / (n + z^2).
    z2 = 1.959963984540054**2
    assert wilson_interval(0, 20) == pytest.approx((0.0, z2 / (20 + z2)))
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(11, 10)


@pytest.mark.parametrize(("df", "quantile"), [(1, 12.7062), (4, 2.7764), (30, 2.0423)])
def test_t_interval_known_quantiles(df: int, quantile: float) -> None:
    values = np.zeros(df + 1)
    values[0] = 1.0
    mean, low, high = mean_interval(values)
    half = quantile * values.std(ddof=1) / np.sqrt(df + 1)
    assert mean == pytest.approx(1.0 / (df + 1))
    assert (low, high) == pytest.approx((mean - half, mean + half), rel=1e-4)


@pytest.mark.parametrize(
    ("t", "df", "p"),
    # Two-sided 5% and 1% critical values of Student's t tables; t = 1 at 1 df is the
    # Cauchy's P(|T| >= 1) = 1/2 exactly.
    [(4.303, 2, 0.05), (2.776, 4, 0.05), (-3.169, 10, 0.01), (1.0, 1, 0.5), (0.0, 3, 1.0)],
)
def test_t_two_sided_p_known_values(t: float, df: int, p: float) -> None:
    assert t_two_sided_p(t, df) == pytest.approx(p, abs=2e-4)


def test_t_intervals_stay_inside_the_metric_support() -> None:
    # One costly step in one of 50 episodes: the plain t interval dips below 0.
    episodes = [
        EpisodeStats(i, 40, False, 0.025 if i == 0 else 0.0, 20.0, 1.0, 60.0, 800.0)
        for i in range(50)
    ]
    _, plain_low, plain_high = mean_interval([e.cost_rate for e in episodes])
    assert plain_low < 0.0
    summary = summarize(episodes)
    assert summary["cost_rate"].low == 0.0
    assert summary["cost_rate"].high == pytest.approx(plain_high)
    # Every episode at the TTC cap: zero spread, the bounds are the cap itself.
    assert (summary["min_ttc_s"].low, summary["min_ttc_s"].high) == (60.0, 60.0)
    one = summarize(episodes[:1])
    assert one["cost_rate"].low is None and one["cost_rate"].high is None


@pytest.mark.parametrize(
    ("field", "value"),
    [("exploration_fraction", 0.0), ("target_update_interval", 0), ("train_freq", 0)],
)
def test_bad_dqn_setting_names_the_field(tmp_path: Path, field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        _config(tmp_path, algo="dqn", **{field: value})


def test_dqn_gets_the_short_run_recipe(tmp_path: Path) -> None:
    # SB3's DQN defaults (target update every 10,000 steps, 10 % exploration)
    # would leave a 2e4-step run with one target update; the run passes its own.
    from agents.train import _make_envs, _new_model

    config = _config(tmp_path, algo="dqn", n_envs=1, target_update_interval=7)
    env = _make_envs(config, config.n_envs, config.seed, "dummy")
    try:
        model = _new_model(config, env)
        assert isinstance(model, DQN)
        assert model.target_update_interval == 7
        assert model.exploration_fraction == pytest.approx(0.7)
        assert isinstance(model.train_freq, TrainFreq)  # SB3 converts the int in setup
        assert model.train_freq.frequency == 1
    finally:
        env.close()


def test_train_cli_passes_gamma_and_rejects_a_bad_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    argv = ["agent", "train", "--perception", "oracle", "--timesteps", "64", "--out", str(out)]
    # A rollout of 64: one whole minibatch of TrainConfig's batch size.
    tiny = ["--n-envs", "1", "--dummy-vec-env", "--n-steps", "64", "--no-progress", *ENV_ARGS]
    assert main([*argv, *tiny, "--gamma", "1.5"]) == 2
    assert "gamma" in capsys.readouterr().err and not out.exists()
    assert main([*argv, *tiny, "--gamma", "0.99", "--eval-freq", "64"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["gamma"] == 0.99
    assert PPO.load(out / "final_model.zip").gamma == 0.99


def test_hidden_keys_train_a_policy_without_them_that_evaluates_on_the_full_env(
    tmp_path: Path, run_dir: Path
) -> None:
    import gymnasium as gym

    from agents.evaluate import policy_observation

    out = tmp_path / "bounds_only"
    hidden = ("clear_range", "sensor_condition")
    train(_config(out, timesteps=32, eval_freq=32, hidden_keys=hidden))
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["hidden_keys"] == list(hidden)
    loaded = load_policy(str(out / "final_model.zip"))
    space = loaded.policy.observation_space.spaces  # type: ignore[attr-defined]
    assert not set(hidden) & set(space) and {"objects", "ego", "scene"} <= set(space)
    # The full run's policy sees them: the wrapper is what removed them.
    full = load_policy(str(run_dir / "final_model.zip")).policy.observation_space.spaces  # type: ignore[attr-defined]
    assert set(hidden) <= set(full)
    env = gym.make("mcff_gym:MCFFDrive-v0", perception="oracle", **ENV_KWARGS)
    try:
        obs, _ = env.reset(seed=0)
        assert set(hidden) <= set(obs)
        action, _ = loaded.policy.predict(
            policy_observation(loaded.policy, obs), deterministic=True
        )
        assert env.action_space.contains(int(action))
    finally:
        env.close()
    with pytest.raises(ValueError, match="hidden_keys"):
        train(_config(out, timesteps=64, resume=True))


def test_a_run_made_before_hidden_keys_resumes(tmp_path: Path, run_dir: Path) -> None:
    import shutil

    out = tmp_path / "old"
    shutil.copytree(run_dir, out)
    manifest = json.loads((out / "manifest.json").read_text())
    del manifest["hidden_keys"]
    (out / "manifest.json").write_text(json.dumps(manifest))
    assert train(_config(out, timesteps=96, resume=True)).num_timesteps >= 96


@pytest.mark.parametrize("hidden", [("objects",), ("clear_range", "clear_range"), ("clear",)])
def test_bad_hidden_keys_name_the_field(tmp_path: Path, hidden: tuple[str, ...]) -> None:
    with pytest.raises(ValueError, match="hidden_keys"):
        _config(tmp_path, hidden_keys=hidden)
