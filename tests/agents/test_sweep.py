"""``mcff agent sweep``: planning, resume state and the table without Ray, then one local
sweep of two runs on two Ray workers and its resumption."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import pytest

from agents import sweep
from agents.evaluate import EpisodeStats, EvalConfig, summarize, write_json
from detector.errors import ConfigError, DataError
from mcff.cli import main

ROOT = Path(__file__).resolve().parents[2]

# Oracle perception, few cars, short episodes: the sweep's machinery is the point.
ENV_KWARGS: dict[str, Any] = {"vehicles_count": 4, "duration_s": 4.0}
TINY_TRAIN: dict[str, Any] = {
    "perception": "oracle",
    "timesteps": 32,
    "n_steps": 16,
    "batch_size": 16,
    "eval_freq": 1000,  # past the budget: no periodic evaluation
    "checkpoint_freq": 16,
    "tensorboard": False,
    "env_kwargs": ENV_KWARGS,
}


def _data(**changes: Any) -> dict[str, Any]:
    data: dict[str, Any] = {
        "seeds": [0],
        "train": dict(TINY_TRAIN),
        "eval": {"episodes": 2, "seed": 5},
        "variants": {"fast": {"learning_rate": "1e-3"}, "slow": {"gamma": 0.99}},
    }
    data.update(changes)
    return data


def _runs(tmp_path: Path, **changes: Any) -> list[sweep.RunSpec]:
    return sweep.plan_runs(sweep.parse_sweep(_data(**changes), "s.yaml"), tmp_path / "out")


# --- reading and planning ------------------------------------------------------


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"variant": {}}, r"unknown key\(s\) \['variant'\]"),
        ({"train": {"timestep": 5}}, r"train: unknown TrainConfig field\(s\) \['timestep'\]"),
        ({"eval": {"episode": 5}}, r"eval: unknown EvalConfig field\(s\) \['episode'\]"),
        ({"variants": {"a": {"seed": 3}}}, r"variants.a: \['seed'\] are set by the sweep"),
        ({"train": {"torch_threads": 2}}, r"train: \['torch_threads'\] are set by the sweep"),
        ({"variants": {"a": {"eval": {"preset": ["fog"]}}}}, r"variants.a.eval: unknown"),
        ({"variants": {"../a": {}}}, "variant name '../a'"),
        ({"variants": {}}, "variants must be a non-empty mapping"),
        ({"seeds": [0, 0]}, "seeds must be distinct"),
        ({"seeds": [-1]}, "seeds must be integers >= 0"),
        ({"seeds": []}, "seeds must be a non-empty list"),
    ],
)
def test_parse_sweep_names_the_bad_key(changes: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message) as info:
        sweep.parse_sweep(_data(**changes), "s.yaml")
    assert str(info.value).startswith("s.yaml: ")


def test_plan_is_the_grid_with_the_sweep_defaults_and_overrides(tmp_path: Path) -> None:
    runs = _runs(tmp_path, seeds=[3, 4])
    assert [(r.variant, r.seed) for r in runs] == [
        ("fast", 3), ("fast", 4), ("slow", 3), ("slow", 4)
    ]  # fmt: skip
    first = runs[0]
    assert first.run_dir == tmp_path / "out" / "fast" / "seed3"
    assert first.report_path == first.run_dir / "eval.json"
    assert first.train.seed == 3 and not first.train.resume
    # The sweep's defaults, then the shared block, then the variant (YAML's "1e-3" string).
    assert (first.train.n_envs, first.train.vec_env, first.train.progress_bar) == (
        1,
        "dummy",
        False,
    )
    assert first.train.learning_rate == 1e-3 and first.train.gamma == 0.9
    assert runs[2].train.gamma == 0.99 and runs[2].train.learning_rate == 5e-4
    assert first.num_cpus == 1
    # Evaluation: the training perception, weather and env kwargs unless given.
    assert first.eval == EvalConfig(
        presets=("clear",), episodes=2, seed=5, perception="oracle", env_kwargs=ENV_KWARGS
    )


def test_plan_eval_fields_override_and_replace_env_kwargs(tmp_path: Path) -> None:
    variants = {
        "mix": {"weather": "mix", "env_kwargs": {"weather_mix_weights": [1, 2, 1, 1, 1, 3]},
                "eval": {"env_kwargs": {}, "presets": ["fog", "clear"]}},
        "sac": {"algo": "sac", "vec_env": "subproc", "n_envs": 3},
    }  # fmt: skip
    mix, sac = _runs(tmp_path, variants=variants)
    assert mix.train.weather == "mix" and mix.eval.env_kwargs == {}
    assert mix.eval.presets == ("fog", "clear")
    assert sac.eval.presets == ("clear",)
    assert sac.eval.env_kwargs == {**ENV_KWARGS, "action_type": "continuous"}
    assert sac.num_cpus == 3  # its env processes


@pytest.mark.parametrize(
    ("variant", "message"),
    [
        ({"timesteps": 0}, r"variants.bad, seed 0: TrainConfig: timesteps must be an integer"),
        ({"perception": "lidar"}, "TrainConfig: perception must be one of"),
        ({"learning_rate": "fast"}, "TrainConfig: .*learning_rate|TrainConfig: '>' not"),
        ({"eval": {"episodes": 0}}, r"seed 0: EvalConfig: episodes must be an integer >= 1"),
        ({"eval": {"presets": ["snow"]}}, "EvalConfig: presets: 'snow' is not one of"),
        ({"env_kwargs": [1]}, r"seed 0: env_kwargs must be a mapping, got \[1\]"),
        ({"eval": {"env_kwargs": None}}, "seed 0: eval.env_kwargs must be a mapping, got None"),
        ({"eval": {"stochastic": True}, "cost_constraint": {"limt": 1}}, "cost_constraint"),
    ],
)
def test_plan_names_the_run_and_field_of_a_bad_value(
    tmp_path: Path, variant: dict[str, Any], message: str
) -> None:
    with pytest.raises(ConfigError, match=message):
        _runs(tmp_path, variants={"good": {}, "bad": variant})


def test_plan_refuses_a_missing_detector_checkpoint(tmp_path: Path) -> None:
    missing = tmp_path / "nope.pt"
    variants = {"mcff": {"perception": "mcff", "env_kwargs": {"detector_checkpoint": str(missing)}}}
    with pytest.raises(DataError, match=f"detector checkpoint {missing} does not exist"):
        _runs(tmp_path, variants=variants)
    assert len(_runs(tmp_path, variants={"mcff": {"perception": "mcff"}})) == 1  # shipped one


def test_the_example_sweep_plans(tmp_path: Path) -> None:
    runs = sweep.plan_runs(sweep.load_sweep(ROOT / "examples" / "sweep.yaml"), tmp_path)
    assert len(runs) == 9 and {r.variant for r in runs} == {"mcff", "blind", "mcff-oversampled"}
    oversampled = [r for r in runs if r.variant == "mcff-oversampled"][0]
    assert oversampled.train.env_kwargs and oversampled.eval.env_kwargs == {}


def test_load_sweep_refuses_missing_and_malformed_files(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="does not exist"):
        sweep.load_sweep(tmp_path / "none.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("seeds: [0\n")
    with pytest.raises(DataError, match="not valid YAML"):
        sweep.load_sweep(bad)


# --- run state ---------------------------------------------------------------------


def _trained(run: sweep.RunSpec, steps: int) -> None:
    run.run_dir.mkdir(parents=True, exist_ok=True)
    manifest = run.train.manifest() | {"num_timesteps": steps, "done": True}
    (run.run_dir / "manifest.json").write_text(json.dumps(manifest))
    (run.run_dir / "final_model.zip").write_bytes(b"")


def _episodes(crashed: list[bool], speeds: list[float]) -> list[EpisodeStats]:
    return [
        EpisodeStats(seed=i, steps=4, crashed=c, cost_rate=0.0, mean_speed_mps=v,
                     episode_return=v / 10, min_ttc_s=60.0, progress_m=80.0)
        for i, (c, v) in enumerate(zip(crashed, speeds, strict=True))
    ]  # fmt: skip


def _report(run: sweep.RunSpec, episodes: list[EpisodeStats], steps: int) -> dict[str, Any]:
    """A report in ``agents.evaluate.evaluate``'s layout, every preset with ``episodes``."""
    summary = {k: dataclasses.asdict(v) for k, v in summarize(episodes).items()}
    entry = {"metrics": summary, "episodes": [dataclasses.asdict(e) for e in episodes]}
    return {
        "policy": run.variant,
        "perception": run.eval.perception,
        "episodes": len(episodes),
        "presets": {p: entry for p in run.eval.presets},
        "sweep": sweep.sweep_entry(run, steps),
    }


def test_run_status_follows_what_the_folder_holds(tmp_path: Path) -> None:
    run = _runs(tmp_path)[0]
    assert sweep.run_status(run) == "new"
    run.run_dir.mkdir(parents=True)
    (run.run_dir / "manifest.json").write_text(json.dumps(run.train.manifest()))
    assert sweep.run_status(run) == "resume"  # stopped part-way: continue from its checkpoint
    _trained(run, 32)
    assert sweep.run_status(run) == "evaluate"
    two = _episodes([False, True], [20.0, 22.0])
    write_json(_report(run, two, 32), run.report_path)
    assert sweep.eval_complete(run) and sweep.run_status(run) == "done"
    # A stale or short report is evaluated again; a raised budget trains on.
    write_json(_report(run, two[:1], 32), run.report_path)
    assert sweep.run_status(run) == "evaluate"
    other = dataclasses.replace(run, eval=dataclasses.replace(run.eval, seed=6))
    write_json(_report(run, two, 32), run.report_path)
    assert sweep.run_status(other) == "evaluate"
    longer = dataclasses.replace(run, train=dataclasses.replace(run.train, timesteps=64))
    assert sweep.run_status(longer) == "resume"
    run.report_path.write_text('{"presets": ')  # not JSON
    assert sweep.run_status(run) == "evaluate"


def test_check_out_dir_needs_resume_and_the_same_run(tmp_path: Path) -> None:
    runs = _runs(tmp_path)
    sweep.check_out_dir(runs, resume=False)  # nothing there yet
    _trained(runs[0], 32)
    with pytest.raises(ConfigError, match="already holds a run; pass --resume"):
        sweep.check_out_dir(runs, resume=False)
    sweep.check_out_dir(runs, resume=True)
    blind = dataclasses.replace(runs[0].train, perception="blind")
    (runs[0].run_dir / "manifest.json").write_text(json.dumps(blind.manifest()))
    with pytest.raises(ConfigError, match="fast/seed0: cannot resume .* perception='blind'"):
        sweep.check_out_dir(runs, resume=True)


def test_gather_writes_one_row_per_run_and_preset(tmp_path: Path) -> None:
    runs = _runs(tmp_path, seeds=[0, 1], eval={"episodes": 2, "presets": ["clear", "fog"]})
    for run, crashed in zip(runs[:3], ([False, False], [True, False], [True, True]), strict=True):
        _trained(run, 48)
        write_json(_report(run, _episodes(crashed, [20.0, 24.0]), 48), run.report_path)
    csv_path, md_path, missing = sweep.write_tables(runs, tmp_path / "out")
    assert missing == [runs[3]]
    rows = list(csv.DictReader(io.StringIO(csv_path.read_text())))
    assert [(r["variant"], r["seed"], r["preset"]) for r in rows] == [
        ("fast", "0", "clear"), ("fast", "0", "fog"), ("fast", "1", "clear"),
        ("fast", "1", "fog"), ("slow", "0", "clear"), ("slow", "0", "fog"),
    ]  # fmt: skip
    assert [float(r["collision_rate"]) for r in rows[::2]] == [0.0, 0.5, 1.0]
    # Wilson 95% for 1 of 2: (0.0945, 0.9055); speed 22 -+ t_{0.975,1} s / sqrt(2), s = 2 sqrt(2).
    assert float(rows[2]["collision_low"]) == pytest.approx(0.0945, abs=1e-4)
    assert float(rows[2]["collision_high"]) == pytest.approx(0.9055, abs=1e-4)
    assert float(rows[0]["mean_speed_mps"]) == 22.0 and float(rows[0]["return"]) == 2.2
    assert float(rows[0]["mean_speed_high"]) == pytest.approx(22.0 + 12.7062 * 2, rel=1e-4)
    assert rows[0]["num_timesteps"] == "48" and rows[0]["episodes"] == "2"
    table = md_path.read_text()
    assert "| variant | seed | preset | episodes | steps | crash rate |" in table
    assert "| fast | 1 | clear | 2 | 48 | 0.500 [0.095, 0.905] | 22.00 [" in table
    assert table.count("\n| ") == 6  # six rows under the header and its rule


def test_a_one_episode_report_has_no_t_interval_in_the_table(tmp_path: Path) -> None:
    run = _runs(tmp_path, eval={"episodes": 1})[0]
    write_json(_report(run, _episodes([False], [21.0]), 32), run.report_path)
    rows, _ = sweep.gather([run])
    assert rows[0]["mean_speed_low"] is None
    assert "| 0.000 [0.000, 0.793] | 21.00 | 2.10 |" in sweep.markdown_table(rows)
    assert ",21.0,,,2.1,," in sweep.csv_table(rows)


# --- the command -------------------------------------------------------------------


def _write(path: Path, data: dict[str, Any]) -> Path:
    import yaml

    path.write_text(yaml.safe_dump(data))
    return path


def test_cli_refuses_a_bad_sweep_in_one_line_before_any_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    bad = _write(tmp_path / "bad.yaml", _data(variants={"a": {}, "b": {"timesteps": -1}}))
    assert main(["agent", "sweep", "--config", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "variants.b, seed 0: TrainConfig: timesteps" in err
    assert not out.exists()  # not even variant a started
    assert main(["agent", "sweep", "--config", str(tmp_path / "none.yaml"), "--out", str(out)]) == 2
    assert "none.yaml does not exist" in capsys.readouterr().err
    good = _write(tmp_path / "good.yaml", _data())
    assert main(["agent", "sweep", "--config", str(good)]) == 2
    assert "give --out or an 'out' folder" in capsys.readouterr().err


def test_cli_without_ray_says_how_to_install_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    config = _write(tmp_path / "s.yaml", _data())
    assert main(["agent", "sweep", "--config", str(config), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs ray; install it with: pip install" in err


def test_cli_tables_only_gathers_what_is_there_and_runs_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # nothing may start Ray
    out = tmp_path / "out"
    config = _write(tmp_path / "s.yaml", _data(seeds=[0, 1]))
    args = ["agent", "sweep", "--config", str(config), "--out", str(out), "--tables-only"]
    assert main(args) == 2
    assert "does not exist" in capsys.readouterr().err
    runs = _runs(tmp_path, seeds=[0, 1])
    _trained(runs[0], 32)
    write_json(_report(runs[0], _episodes([True, False], [20.0, 24.0]), 32), runs[0].report_path)
    _trained(runs[1], 32)
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "table of 1 runs" in printed
    assert "fast/seed1: trained, not evaluated" in printed and "slow/seed0: not started" in printed
    rows = list(csv.DictReader(io.StringIO((out / sweep.TABLE_CSV).read_text())))
    assert [(r["variant"], r["seed"], r["collision_rate"]) for r in rows] == [("fast", "0", "0.5")]
    assert not (runs[1].report_path).exists()  # not evaluated either
    assert main([*args, "--num-cpus", "2"]) == 2
    assert "--tables-only: runs nothing" in capsys.readouterr().err


@pytest.mark.slow
def test_local_sweep_on_two_workers_then_resume_skips_the_finished_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # A fresh, short Ray folder (its socket paths have a length limit).
    ray_tmp = tempfile.mkdtemp(prefix="ray")
    monkeypatch.setenv("RAY_TMPDIR", ray_tmp)
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    config = _write(tmp_path / "s.yaml", _data())
    out = tmp_path / "out"
    argv = ["agent", "sweep", "--config", str(config), "--out", str(out), "--num-cpus", "2"]
    try:
        assert main(argv) == 0
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)
    assert "2 runs, 0 finished (skipped), 2 to run" in capsys.readouterr().out
    rows = list(csv.DictReader(io.StringIO((out / "sweep.csv").read_text())))
    assert [(r["variant"], r["seed"], r["preset"], r["episodes"]) for r in rows] == [
        ("fast", "0", "clear", "2"), ("slow", "0", "clear", "2")
    ]  # fmt: skip
    for row in rows:
        assert row["num_timesteps"] == "32"
        assert 0.0 <= float(row["collision_low"]) <= float(row["collision_rate"]) <= 1.0
    for variant in ("fast", "slow"):
        run_dir = out / variant / "seed0"
        manifest = json.loads((run_dir / "manifest.json").read_text())
        assert manifest["done"] and manifest["torch_threads"] == 1
        assert (run_dir / "checkpoints" / "model_32_steps.zip").is_file()
    reports = {p: p.stat().st_mtime_ns for p in out.glob("*/seed0/eval.json")}
    table = (out / "sweep.md").read_text()
    assert "| fast | 0 | clear | 2 | 32 |" in table and "| slow | 0 | clear | 2 | 32 |" in table

    # Without --resume the finished runs are refused; with it they are skipped (no Ray needed).
    assert main(argv) == 2
    assert "already holds a run; pass --resume" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "ray", None)  # a run that reached Ray would fail
    assert main([*argv, "--resume"]) == 0
    assert "2 runs, 2 finished (skipped), 0 to run" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in reports} == reports
    assert (out / "sweep.md").read_text() == table

    # An interrupted training (its last checkpoint at 16 of 32 steps, no final model, no
    # report) continues from that checkpoint; the run then is evaluated as before.
    run = sweep.plan_runs(sweep.load_sweep(config), out)[0]
    (run.run_dir / "checkpoints" / "model_32_steps.zip").unlink()
    (run.run_dir / "final_model.zip").unlink()
    report = json.loads(run.report_path.read_text())
    run.report_path.unlink()
    (run.run_dir / "manifest.json").write_text(json.dumps(run.train.manifest()))
    assert sweep.run_status(run) == "resume"
    outcome = sweep.execute_run(run)
    assert outcome.resumed_from == run.run_dir / "checkpoints" / "model_16_steps.zip"
    assert (outcome.status, outcome.num_timesteps) == ("resume", 32)
    assert sweep.run_status(run) == "done"
    again = json.loads(run.report_path.read_text())
    assert again["sweep"] == report["sweep"] and set(again["presets"]) == {"clear"}
