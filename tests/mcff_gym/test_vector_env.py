"""Gymnasium vector envs of MCFFDrive-v0 with the shipped detector: the docs' recipe.

``gymnasium.make_vec("MCFFDrive-v0", num_envs=2, vectorization_mode=MODE)`` is
the call docs/environment.md and docs/agents.md give. Seeds 0 and 1 see
different numbers of cars at reset, so any info array whose shape follows the
scene would fail to stack.
"""

from __future__ import annotations

import importlib.util
import json
import multiprocessing
import sys
import threading
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

import mcff_gym  # noqa: F401  (registers the environments)
from mcff_gym.drive_config import DriveConfig
from mcff_gym.sensing.camera import CameraConfig
from mcff_gym.sensing.lidar import LidarConfig

SEEDS = [0, 1]
TIMEOUT_S = 240.0
ROOT = Path(__file__).resolve().parents[2]


def make_vec(mode: str) -> Any:
    """The recipe, built in a thread so that a deadlocked worker fails the test."""
    built: dict[str, Any] = {}

    def build() -> None:
        try:
            built["vec"] = gym.make_vec("MCFFDrive-v0", num_envs=2, vectorization_mode=mode)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the test below
            built["error"] = exc

    thread = threading.Thread(target=build, daemon=True)
    thread.start()
    thread.join(TIMEOUT_S)
    if thread.is_alive():
        for child in multiprocessing.active_children():
            child.terminate()
        pytest.fail(f"make_vec({mode!r}) hung: its workers never answered")
    if "error" in built:
        raise built["error"]
    return built["vec"]


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_make_vec_with_the_shipped_detector_resets_and_steps(mode: str) -> None:
    previous = torch.get_num_threads()
    # torch's default on a multi-core machine: tracing at it in the parent (where
    # Gymnasium builds one env) used to deadlock the forked async workers.
    torch.set_num_threads(2)
    vec = None
    try:
        vec = make_vec(mode)
        if mode == "async":
            vec.reset_async(seed=SEEDS)
            obs, info = vec.reset_wait(timeout=TIMEOUT_S)
        else:
            obs, info = vec.reset(seed=SEEDS)
        capacity = DriveConfig().vehicles_count
        assert info["gt_boxes"].shape == (2, capacity, 7)
        counts = info["gt_count"]
        assert counts[0] != counts[1], counts  # the case that could not be stacked
        for env, count in enumerate(counts):
            assert np.all(info["gt_boxes"][env, count:] == 0.0)
            assert np.all(info["gt_boxes"][env, :count, 3:6] > 0.0)  # real boxes have a size
        assert vec.observation_space.contains(obs)
        actions = np.array([1, 3])
        if mode == "async":
            vec.step_async(actions)
            obs, rewards, _, _, info = vec.step_wait(timeout=TIMEOUT_S)
        else:
            obs, rewards, _, _, info = vec.step(actions)
        assert rewards.shape == (2,) and np.all(np.isfinite(rewards))
        assert vec.observation_space.contains(obs)
        assert info["cost"].shape == (2,) and info["gt_boxes"].shape == (2, capacity, 7)
        # Optional keys come with Gymnasium's masks of the envs that have them.
        for key in ("coverage", "running_coverage"):
            if key in info:
                assert info[f"_{key}"].shape == (2,)
    finally:
        torch.set_num_threads(previous)
        if vec is not None:
            vec.close()


def load_bench() -> Any:
    spec = importlib.util.spec_from_file_location("vector_env", ROOT / "bench" / "vector_env.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["vector_env"] = module
    spec.loader.exec_module(module)
    return module


def test_the_vector_env_bench_counts_steps_and_records_errors() -> None:
    bench = load_bench()
    small = {
        "vehicles_count": 3,
        "camera": CameraConfig(width_px=208, height_px=64),
        "lidar": LidarConfig(beams=16, azimuth_steps=100),
    }
    run = bench.run_vector("sync", 3, env_id="MCFFDriveOracle-v0", **small)
    assert run.ok and run.steps == 3 and run.errors == [] and len(run.gt_counts_at_reset) == 2
    assert 0.0 < run.stepping_s < run.elapsed_s
    broken = bench.run_vector("sync", 3, env_id="MCFFDriveOracle-v0", no_such_option=1)
    assert not broken.ok and broken.steps == 0 and "no_such_option" in broken.errors[0]


def test_the_vector_env_bench_reports_sync_over_async_for_stepping_and_the_whole_run(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    bench = load_bench()
    times = {"sync": (10.0, 8.0), "async": (6.0, 4.0)}  # (whole run, stepping) seconds

    def fake(mode: str, steps: int, num_envs: int) -> Any:
        return bench.VectorRun(
            mode=mode,
            num_envs=num_envs,
            steps=steps,
            elapsed_s=times[mode][0],
            stepping_s=times[mode][1],
        )

    monkeypatch.setattr(bench, "run_vector", fake)
    out = tmp_path / "vector.json"
    assert bench.main(["--steps", "5", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert [r["mode"] for r in report["runs"]] == ["sync", "async"]
    assert report["speed_up"] == {"stepping": 2.0, "whole_run": 10.0 / 6.0}
    assert (
        bench.main(["--steps", "5", "--modes", "sync", "--json", str(tmp_path / "one.json")]) == 0
    )
    assert "speed_up" not in json.loads((tmp_path / "one.json").read_text())
