"""studies/detector_shared.py: two prediction folders compared on the cars both matched."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from detector.boxes.geometry import boxes_to_corners
from detector.frames import ObjectLabels
from detector.io import kitti as kitti_io

SCRIPT = Path(__file__).resolve().parents[2] / "studies" / "detector_shared.py"


def cars(x: list[float], score: float | None = None) -> ObjectLabels:
    """Cars 20 m ahead at lateral offsets ``x`` (m), as KITTI label lines."""
    tail = "" if score is None else f" {score}"
    lines = [f"Car 0 0 0 100 100 200 180 1.5 1.6 3.9 {xi} 1.6 20 0{tail}\n" for xi in x]
    return kitti_io.parse_labels("".join(lines), "cars")


def predictions(folder: Path, found: list[list[float]], half_width: float) -> Path:
    """Result files with the given cars and bounds ``half_width`` m either side of each corner."""
    folder.mkdir()
    for i, x in enumerate(found):
        labels = cars(x, score=0.9)
        kitti_io.write_labels(folder / f"{i:06d}.txt", labels)
        corners = boxes_to_corners(labels.boxes)
        n = len(x)
        bounds = kitti_io.PredictionBounds(
            corners,
            corners - half_width,
            corners + half_width,
            np.ones(n),
            np.full(n, 2 * half_width),
        )
        kitti_io.write_bounds(folder / f"{i:06d}.npz", bounds)
    return folder


@pytest.fixture
def data(tmp_path: Path) -> Path:
    root = tmp_path / "data"
    (root / "training" / "label_2").mkdir(parents=True)
    ground_truth = [[0.0, 8.0], [-6.0]]
    for i, x in enumerate(ground_truth):
        kitti_io.write_labels(kitti_io.label_path(root, f"{i:06d}"), cars(x))
    kitti_io.write_split(root, "test", ["000000", "000001"])
    return root


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True)


def test_shared_cars_and_their_widths(data: Path, tmp_path: Path) -> None:
    # A finds all three cars with 0.2 m intervals, B two of them (and a false one)
    # with 0.5 m: the comparison is on the two both found.
    a = predictions(tmp_path / "a", [[0.0, 8.0], [-6.0]], 0.1)
    b = predictions(tmp_path / "b", [[8.0, 30.0], [-6.0]], 0.25)
    out = tmp_path / "shared.json"
    done = run("--data", str(data), "--pred", str(a), "--pred", str(b), "--labels", "nmi,fixed")
    assert done.returncode == 0, done.stderr
    assert "| nmi / fixed | 3 / 2 | 2 (2) |" in done.stdout
    done = run("--data", str(data), "--pred", str(a), "--pred", str(b), "--json", str(out))
    figures = json.loads(out.read_text())
    assert (figures["num_objects"], figures["num_frames"]) == (2, 2)
    assert (figures["num_matched_a"], figures["num_matched_b"]) == (3, 2)
    assert figures["mau_a"] == pytest.approx(0.2)
    assert figures["mau_b"] == pytest.approx(0.5)
    assert figures["difference"] == pytest.approx(-0.3)
    assert figures["difference_low"] == pytest.approx(-0.3)
    assert figures["difference_high"] == pytest.approx(-0.3)
    assert figures["fraction_a_narrower"] == 1.0
    assert figures["coverage_box_a"] == figures["coverage_box_b"] == 1.0


def test_bad_input_is_refused_before_reading(data: Path, tmp_path: Path) -> None:
    a = predictions(tmp_path / "a", [[0.0], [-6.0]], 0.1)
    one = run("--data", str(data), "--pred", str(a))
    assert one.returncode == 2 and "exactly two folders" in one.stderr
    missing = run("--data", str(data), "--pred", str(a), "--pred", str(tmp_path / "none"))
    assert missing.returncode == 2 and "no such folder" in missing.stderr
    (a / "000001.npz").unlink()
    no_bounds = run("--data", str(data), "--pred", str(a), "--pred", str(a))
    assert no_bounds.returncode == 2 and "000001.npz: no bounds file" in no_bounds.stderr
