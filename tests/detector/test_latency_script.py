"""bench/detector_latency.py: checkpoints timed in turn on the same frames."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from detector.detect import STAGES
from detector.io import kitti as kitti_io

SCRIPT = Path(__file__).resolve().parents[2] / "bench" / "detector_latency.py"


def test_two_checkpoints_side_by_side(tmp_path: Path, write_untrained_checkpoint) -> None:
    from mcff_gym.sandbox import SandboxConfig, generate

    data = tmp_path / "data"
    generate(data, SandboxConfig(frames=2, seed=3, frames_per_episode=2), progress=False)
    ids = sorted(p.stem for p in (data / "training" / "label_2").glob("*.txt"))
    kitti_io.write_split(data, "test", ids)
    big = write_untrained_checkpoint(tmp_path / "big.pt", calibrators=("coordinate",))
    small = write_untrained_checkpoint(tmp_path / "small.pt", small=True)
    out = tmp_path / "latency.json"
    cmd = [sys.executable, str(SCRIPT), "--data", str(data), "--checkpoint", str(big)]
    cmd += ["--checkpoint", str(small), "--objects", "1,3", "--rounds", "2", "--repeats", "2"]
    cmd += ["--frames", "1", "--json", str(out)]
    printed = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    rows = json.loads(out.read_text())["rows"]
    assert [(r["checkpoint"], r["objects"]) for r in rows] == [
        (str(big), 1),
        (str(big), 3),
        (str(small), 1),
        (str(small), 3),
    ]
    for row in rows:
        assert set(row["median_ms"]) == set(STAGES)
        for stage, values in row["round_medians_ms"].items():
            assert len(values) == 2 and all(v >= 0 for v in values)
            assert row["median_ms"][stage] == pytest.approx(sum(values) / 2)  # 2 rounds
    # The first checkpoint is the reference: its ratio is 1 exactly.
    assert rows[0]["total_ratio_to_first"] == 1.0 and rows[1]["total_ratio_to_first"] == 1.0
    small_1 = rows[2]
    ratios = [
        a / b
        for a, b in zip(
            small_1["round_medians_ms"]["total"], rows[0]["round_medians_ms"]["total"], strict=True
        )
    ]
    assert small_1["total_ratio_to_first"] == pytest.approx(sum(ratios) / 2)  # round by round
    assert f"| {small} | 3 |" in printed
    # The machine reference is timed once a round; each row is read against it round by round.
    reference = json.loads(out.read_text())["reference_ms"]
    assert len(reference) == 2 and all(v > 0 for v in reference)
    totals = small_1["round_medians_ms"]["total"]
    per_reference = [t / r for t, r in zip(totals, reference, strict=True)]
    assert small_1["total_per_reference"] == pytest.approx(sum(per_reference) / 2)
    assert "machine reference:" in printed


def test_a_checkpoint_named_twice_is_refused(tmp_path: Path) -> None:
    cmd = [sys.executable, str(SCRIPT), "--data", str(tmp_path), "--checkpoint", "default"]
    cmd += ["--checkpoint", "default"]
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 2 and "each checkpoint once" in done.stderr


def test_eager_adds_each_checkpoints_eager_row(tmp_path: Path, write_untrained_checkpoint) -> None:
    from mcff_gym.sandbox import SandboxConfig, generate

    data = tmp_path / "data"
    generate(data, SandboxConfig(frames=1, seed=4, frames_per_episode=1), progress=False)
    ids = sorted(p.stem for p in (data / "training" / "label_2").glob("*.txt"))
    kitti_io.write_split(data, "test", ids)
    small = write_untrained_checkpoint(tmp_path / "small.pt", small=True)
    out = tmp_path / "latency.json"
    cmd = [sys.executable, str(SCRIPT), "--data", str(data), "--checkpoint", str(small), "--eager"]
    cmd += ["--objects", "2", "--rounds", "1", "--repeats", "1", "--frames", "1"]
    cmd += ["--json", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    rows = json.loads(out.read_text())["rows"]
    assert [r["checkpoint"] for r in rows] == [str(small), f"{small} (eager)"]
    assert rows[0]["total_ratio_to_first"] == 1.0
