"""The product benchmarks behind docs/performance.md run from the repo root at a tiny size.

They check the report's content, never the time it took.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def run_bench(name: str, args: list[str], out: Path) -> dict:
    done = subprocess.run(
        [sys.executable, str(ROOT / "bench" / name), *args, "--json", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        check=False,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(out.read_text())


def test_iou_bench_counts_the_pairs_it_timed(tmp_path: Path) -> None:
    report = run_bench("iou.py", ["--n", "30", "--repeats", "1"], tmp_path / "iou.json")
    assert report["pairs"] == 30 * 30
    assert 0 <= report["pairs_iou_ge_0.7"] <= report["overlapping_pairs"] <= report["pairs"]
    assert report["seconds_best"] <= report["seconds_median"]


def test_kitti_eval_bench_scores_its_generated_frames(tmp_path: Path) -> None:
    report = run_bench("kitti_eval.py", ["--frames", "5", "--bounds"], tmp_path / "ke.json")
    assert report["frames"] == 5 and report["gt_rows"] > 0
    for key in ("Car_3d/moderate_R40", "Car_bev/moderate_R40", "Car_3d_unc/moderate_R40"):
        assert 0.0 <= report[key] <= 100.0


@pytest.mark.slow
def test_sensors_bench_reports_both_sensors_against_raw_pybullet(tmp_path: Path) -> None:
    report = run_bench("sensors.py", ["--frames", "1", "--repeats", "1"], tmp_path / "se.json")
    assert {"camera", "lidar", "target_overhead"} <= set(report)
