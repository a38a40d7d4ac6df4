"""Crash causes: the corridor geometry, the classification, and replays of real crashes."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents.crashes import (
    CAUSES,
    CrashConfig,
    StepTrace,
    causes_table,
    classify_crash,
    crash_causes,
    nearest_ahead,
    summarize_causes,
    trace_step,
)
from agents.evaluate import EvalConfig, evaluate, write_json
from agents.policies.constant import ConstantPolicy
from mcff.cli import main
from mcff_gym.observation import (
    DX_SCALE_M,
    DY_SCALE_M,
    MAX_HALF_WIDTH_M,
    OBJ_DX,
    OBJ_DY,
    OBJ_MAU,
    OBJECT_FEATURES,
)

# Dense traffic and always FASTER: every episode ends in a crash within a few steps.
DENSE: dict[str, Any] = {"vehicles_count": 12, "duration_s": 15.0, "vehicles_density": 2.0}


def trace(gt: float, seen: bool, step: int = 0) -> StepTrace:
    return StepTrace(
        step=step,
        weather="clear",
        severity=0.0,
        lidar_points=100,
        speed_mps=25.0,
        action=3,
        gt_ahead_m=gt,
        observed_ahead_m=gt if seen else math.inf,
        seen=seen,
        seen_mau_m=1.0 if seen else math.nan,
    )


def observation(xy_m: list[tuple[float, float]], mau_m: list[float], k: int = 5) -> dict[str, Any]:
    objects = np.zeros((k, OBJECT_FEATURES), dtype=np.float32)
    mask = np.zeros(k, dtype=np.float32)
    for i, ((x, y), mau) in enumerate(zip(xy_m, mau_m, strict=True)):
        objects[i, OBJ_DX] = x / DX_SCALE_M
        objects[i, OBJ_DY] = y / DY_SCALE_M
        objects[i, OBJ_MAU] = mau / MAX_HALF_WIDTH_M
        mask[i] = 1.0
    return {"objects": objects, "mask": mask}


def info(gt_xy_m: list[tuple[float, float]]) -> dict[str, Any]:
    boxes = np.zeros((len(gt_xy_m), 7))
    boxes[:, :2] = np.asarray(gt_xy_m, dtype=np.float64).reshape(-1, 2)
    return {
        "gt_boxes": boxes,
        "weather": "fog",
        "severity": 0.5,
        "lidar_points": 0,
        "speed_mps": 30.0,
    }


def test_nearest_ahead_keeps_the_corridor_in_front() -> None:
    xy = np.array([[-5.0, 0.0], [30.0, 0.5], [12.0, 2.5], [20.0, -1.9], [40.0, 0.0]])
    assert nearest_ahead(xy, 2.0) == (20.0, 3)  # the car at 12 m is in the next lane
    assert nearest_ahead(xy, 3.0) == (12.0, 2)
    assert nearest_ahead(xy[:1], 2.0) == (math.inf, -1)  # only a car behind
    assert nearest_ahead(np.zeros((0, 2)), 2.0) == (math.inf, -1)


def test_trace_step_matches_the_observed_object_to_the_true_one() -> None:
    config = CrashConfig(match_m=5.0)
    gt = info([(30.0, 0.0), (10.0, 4.0)])
    # Observed 3 m short of the truth, in the corridor: seen, with its MAU.
    step = trace_step(0, observation([(27.0, 0.3), (10.0, 4.0)], [2.0, 1.0]), gt, 3, config)
    assert step.seen and step.gt_ahead_m == 30.0 and step.observed_ahead_m == pytest.approx(27.0)
    assert step.seen_mau_m == pytest.approx(2.0)
    assert (step.weather, step.lidar_points, step.action) == ("fog", 0, 3)
    # Observed 31 m further (the failure the replays found under LiDAR dropout): missed.
    far = trace_step(0, observation([(61.0, 0.0)], [5.0]), gt, 3, config)
    assert not far.seen and far.observed_ahead_m == pytest.approx(61.0)
    assert math.isnan(far.seen_mau_m)
    # At the right distance but in the next lane: the agent saw no car in its own.
    beside = trace_step(0, observation([(30.0, -3.5)], [1.0]), gt, 3, config)
    assert not beside.seen and beside.observed_ahead_m == math.inf
    # No valid slot at all.
    none = trace_step(0, observation([], []), gt, 3, config)
    assert not none.seen


def test_classify_crash_by_the_last_decisions() -> None:
    assert classify_crash([trace(40, False), trace(30, True), trace(20, True)], 2) == ("seen", 2)
    assert classify_crash([trace(40, True), trace(30, False), trace(20, True)], 2) == ("missed", 1)
    # The miss three decisions back is outside a lookback of 2, inside one of 3.
    traces = [trace(40, False), trace(30, True), trace(20, True)]
    assert classify_crash(traces, 3) == ("missed", 2)
    assert classify_crash([trace(20, True), trace(math.inf, False)], 2) == ("none_ahead", 0)
    # A step with nothing ahead cannot be a miss.
    assert classify_crash([trace(math.inf, False), trace(20, True)], 2) == ("seen", 1)
    with pytest.raises(ValueError, match="at least one"):
        classify_crash([], 2)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"lookback": 0}, "lookback"), ({"lookback": True}, "lookback"), ({"match_m": 0.0}, "match_m")]
    + [({"corridor_half_width_m": math.inf}, "corridor_half_width_m")],
)
def test_bad_crash_config_names_the_field(kwargs: dict[str, Any], field: str) -> None:
    with pytest.raises(ValueError, match=f"CrashConfig.{field}"):
        CrashConfig(**kwargs)


def test_summary_and_table_count_each_cause() -> None:
    rows = [
        {"weather": "fog", "cause": "missed", "replayed": True},
        {"weather": "fog", "cause": "seen", "replayed": True},
        {"weather": "clear", "cause": "seen", "replayed": False},
    ]
    summary = summarize_causes(rows)
    assert summary["by_cause"] == {"seen": 2, "missed": 1, "none_ahead": 0}
    assert summary["by_weather"]["fog"] == {"seen": 1, "missed": 1, "none_ahead": 0}
    assert summary["not_replayed"] == 1 and summary["crashes"] == 3
    table = causes_table([{"policy": "p", "summary": summary}])
    assert "| p | 3 | 2 | 1 | 0 | 1 | 1/0/0 | 1/1/0 |" in table


def test_oracle_crashes_replay_and_are_never_missed() -> None:
    policy = ConstantPolicy("FASTER")
    report = evaluate(
        policy,
        EvalConfig(presets=("clear",), episodes=4, seed=0, perception="oracle", env_kwargs=DENSE),
    )
    episodes = report["presets"]["clear"]["episodes"]
    assert all(e["weather"] == "clear" for e in episodes)  # recorded at reset
    crashed = [e for e in episodes if e["crashed"]]
    assert crashed, "dense traffic at full speed should crash"
    result = crash_causes(policy, report)
    rows = result["crashes"]
    assert [r["seed"] for r in rows] == [e["seed"] for e in crashed]
    assert all(r["replayed"] for r in rows)
    assert [r["steps"] for r in rows] == [e["steps"] for e in crashed]
    # Ground-truth perception puts every vehicle ahead where it is.
    assert all(r["cause"] in ("seen", "none_ahead") for r in rows)
    assert all(t["seen"] for r in rows for t in r["trace"] if math.isfinite(t["gt_ahead_m"]))
    assert set(result["summary"]["by_cause"]) == set(CAUSES)


def test_a_sampled_evaluation_replays_with_the_same_draws() -> None:
    import gymnasium as gym
    from stable_baselines3 import PPO

    from agents.evaluate import ENV_ID

    env = gym.make(ENV_ID, perception="oracle", **DENSE)
    model = PPO("MultiInputPolicy", env, seed=0, device="cpu")
    env.close()
    config = EvalConfig(
        presets=("clear",), episodes=6, seed=0, perception="oracle", env_kwargs=DENSE,
        stochastic=True,
    )  # fmt: skip
    report = evaluate(model, config)
    crashed = [e for e in report["presets"]["clear"]["episodes"] if e["crashed"]]
    assert crashed, "random actions in dense traffic should crash"
    rows = crash_causes(model, report)["crashes"]
    assert all(r["replayed"] for r in rows)
    assert [r["steps"] for r in rows] == [e["steps"] for e in crashed]
    with pytest.raises(ValueError, match="'actions'"):
        crash_causes(model, {**report, "actions": "greedy"})


def test_an_untrained_detector_misses_the_car_ahead(untrained_checkpoint: Path) -> None:
    policy = ConstantPolicy("FASTER")
    kwargs = {**DENSE, "detector_checkpoint": str(untrained_checkpoint)}
    report = evaluate(
        policy,
        EvalConfig(presets=("clear",), episodes=3, seed=0, perception="mcff", env_kwargs=kwargs),
    )
    result = crash_causes(policy, report, CrashConfig(match_m=2.0))
    assert result["crashes"] and all(r["replayed"] for r in result["crashes"])
    # Random weights do not put boxes within 2 m of the truth.
    assert result["summary"]["by_cause"]["missed"] >= 1
    assert all(r["lidar_points"] > 0 for r in result["crashes"])  # clear weather keeps the sweep


def test_crashes_cli_checks_its_inputs_then_writes(tmp_path: Path) -> None:
    policy = ConstantPolicy("FASTER")
    report = evaluate(
        policy,
        EvalConfig(presets=("clear",), episodes=2, seed=1, perception="oracle", env_kwargs=DENSE),
    )
    eval_json = tmp_path / "eval.json"
    write_json(report, eval_json)
    out = tmp_path / "crashes.json"
    # One policy per file, a sane lookback, files that exist: refused before any replay.
    assert main(["agent", "crashes", "--eval", str(eval_json), "--policy", "idle", "slower"]) == 2
    args = ["agent", "crashes", "--eval", str(eval_json), "--policy", "idle", "--no-progress"]
    with pytest.raises(SystemExit) as exc:  # argparse's own check
        main([*args, "--lookback", "0"])
    assert exc.value.code == 2
    assert main([*args, "--match-m", "-1"]) == 2
    missing = ["agent", "crashes", "--eval", str(tmp_path / "none.json"), "--policy", "idle"]
    assert main(missing) == 1
    not_a_report = tmp_path / "other.json"
    not_a_report.write_text('{"results": []}')
    both = ["agent", "crashes", "--eval", str(eval_json), str(not_a_report)]
    assert main([*both, "--policy", "idle", "idle"]) == 2  # refused before replaying the first
    assert not out.exists()
    # IDLE on FASTER's crashed episodes: a different policy need not crash again.
    assert main([*args, "--json", str(out)]) == 0
    written = json.loads(out.read_text())["results"][0]
    episodes = report["presets"]["clear"]["episodes"]
    assert len(written["crashes"]) == sum(e["crashed"] for e in episodes)
    assert written["summary"]["crashes"] == len(written["crashes"])


def test_a_rule_report_is_replayed_with_its_recorded_config(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from agents import evaluate as evaluate_module
    from agents.policies.rule import CautiousRuleConfig

    report = evaluate(
        ConstantPolicy("FASTER"),
        EvalConfig(presets=("clear",), episodes=1, seed=1, perception="oracle", env_kwargs=DENSE),
    )
    report["rule_config"] = {"mau_margin": 4.0, "min_gap_m": 9.0}
    eval_json = tmp_path / "rule.json"
    write_json(report, eval_json)
    loaded: list[tuple[str, CautiousRuleConfig | None]] = []
    real = evaluate_module.load_policy

    def recording(spec: str, algo: str = "auto", rule: CautiousRuleConfig | None = None) -> Any:
        loaded.append((spec, rule))
        return real(spec, algo, rule)

    monkeypatch.setattr(evaluate_module, "load_policy", recording)
    args = ["agent", "crashes", "--eval", str(eval_json), str(eval_json), "--no-progress"]
    assert main([*args, "--policy", "cautious-rule", "idle"]) == 0
    assert loaded == [("cautious-rule", CautiousRuleConfig(mau_margin=4.0, min_gap_m=9.0))] + [
        ("idle", None)
    ]
