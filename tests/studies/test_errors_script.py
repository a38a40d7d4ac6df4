"""studies/detector_errors.py: the errors and oracle AP of prediction folders, end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from detector_errors import main as errors_main  # studies/ is on pytest's path

from detector.io import kitti as kitti_io

SCRIPT = Path(__file__).resolve().parents[2] / "studies" / "detector_errors.py"
FRAMES = 21  # more than 40 ground truths, so that a perfect detector reaches AP 100


def write_cars(path: Path, rows: list[tuple[float, float, float]], score: bool) -> None:
    """KITTI label lines of cars ``(x, z, length)`` (m), heading along camera x."""
    tail = " 0.9" if score else ""
    lines = [f"Car 0 0 0 100 100 200 180 1.5 1.6 {ln} {x} 1.6 {z} 0{tail}\n" for x, z, ln in rows]
    kitti_io.write_labels(path, kitti_io.parse_labels("".join(lines), str(path)))


@pytest.fixture
def data(tmp_path: Path) -> Path:
    root = tmp_path / "data"
    (root / "training" / "label_2").mkdir(parents=True)
    ids = [f"{i:06d}" for i in range(FRAMES)]
    for frame_id in ids:
        write_cars(kitti_io.label_path(root, frame_id), [(0.0, 20.0, 4.0), (8.0, 30.0, 4.0)], False)
    kitti_io.write_split(root, "test", ids)
    return root


def predictions(folder: Path, rows: list[tuple[float, float, float]]) -> Path:
    folder.mkdir()
    for i in range(FRAMES):
        write_cars(folder / f"{i:06d}.txt", rows, True)
    return folder


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True)


def test_errors_and_oracles_of_two_folders(data: Path, tmp_path: Path) -> None:
    # "short": both cars at the right place, each 1.2 m too short (AP3D 0 as
    # predicted, 100 with the size fixed). "far": car 0 found 1.5 m deep (its
    # 1.6 m width overlaps 0.1 m), car 1 missed by 3 m (not found).
    short = predictions(tmp_path / "short", [(0.0, 20.0, 2.8), (8.0, 30.0, 2.8)])
    far = predictions(tmp_path / "far", [(0.0, 21.5, 4.0), (11.0, 30.0, 4.0)])
    out = tmp_path / "errors.json"
    args = ["--data", str(data), "--pred", str(short), "--pred", str(far)]
    done = run(*args, "--labels", "short,far", "--ranges", "25", "--json", str(out))
    assert done.returncode == 0, done.stderr
    assert "| short | 1.000 (42) | 0.000 | 0.000 |" in done.stdout
    runs = json.loads(out.read_text())["runs"]
    s, f = runs["short"], runs["far"]
    assert s["errors"]["dimension_l_bias"] == pytest.approx(-1.2)
    assert s["errors"]["dimension_l_corr"] is None  # constant sizes: no correlation
    assert s["ap"]["as predicted"]["Car_3d/moderate_R40"] == 0.0
    assert s["ap"]["dimensions"]["Car_3d/moderate_R40"] == pytest.approx(100.0)
    assert s["ap"]["location"]["Car_3d/moderate_R40"] == 0.0
    assert f["errors"]["recall"] == pytest.approx(0.5)
    assert f["errors"]["location_z_bias"] == pytest.approx(1.5)
    # By depth: the car at 20 m is found, the one at 30 m is not.
    assert f["by_range"]["0-25"]["recall"] == 1.0 and f["by_range"]["0-25"]["num_gt"] == 21
    assert f["by_range"]["25-inf"]["recall"] == 0.0
    assert f["by_range"]["25-inf"]["location_z_bias"] is None
    # Fixing depth makes the found car perfect; the missed one stays missed, and
    # the detection 3 m off it stays a false positive of the same score: precision
    # 0.5 at the 20 of 40 recall positions up to 0.5, AP 25.
    assert f["ap"]["location_z"]["Car_3d/moderate_R40"] == pytest.approx(25.0)
    assert f["ap"]["box"] == f["ap"]["location_z"]


def test_a_frame_without_a_result_file_is_counted_as_missed_with_a_warning(
    data: Path, tmp_path: Path
) -> None:
    a = predictions(tmp_path / "a", [(0.0, 20.0, 4.0), (8.0, 30.0, 4.0)])
    (a / "000003.txt").unlink()
    out = tmp_path / "errors.json"
    done = run("--data", str(data), "--pred", str(a), "--json", str(out))
    assert done.returncode == 0, done.stderr
    assert "1 of 21 frames have no result file" in done.stderr
    assert json.loads(out.read_text())["runs"]["a"]["errors"]["recall"] == pytest.approx(40 / 42)


def refused(capsys: pytest.CaptureFixture[str], *args: str) -> str:
    """The script's ``main`` on ``args`` in this process: exit status 2, its stderr."""
    try:
        code = errors_main(list(args))
    except SystemExit as exit_info:  # argparse's own refusals
        code = exit_info.code
    assert code == 2, args
    return capsys.readouterr().err


def test_bad_input_is_refused_before_reading(
    data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = predictions(tmp_path / "a", [(0.0, 20.0, 4.0)])
    assert "one name per --pred" in refused(
        capsys, "--data", str(data), "--pred", str(a), "--labels", "x,y"
    )
    assert "no such folder" in refused(
        capsys, "--data", str(data), "--pred", str(tmp_path / "none")
    )
    assert "--max-distance" in refused(
        capsys, "--data", str(data), "--pred", str(a), "--max-distance", "0"
    )
    for bad in ("30,15", "0,15", "15,nan", "x"):
        assert "--ranges" in refused(capsys, "--data", str(data), "--pred", str(a), "--ranges", bad)
    assert "ImageSets/val.txt" in refused(
        capsys, "--data", str(data), "--pred", str(a), "--split", "val"
    )


def test_bounds_split_the_mau_between_detections_near_a_car_and_the_rest(
    data: Path, tmp_path: Path
) -> None:
    # "far" again: car 0 found (0.5 m off), the detection 3 m off car 1 is near
    # no car. Their bounds are 0.4 and 3.0 m wide in every coordinate, so the
    # MAU is their mean, 1.7, while the found car's boxes are 0.4 wide.
    far = predictions(tmp_path / "far", [(0.0, 20.5, 4.0), (11.0, 30.0, 4.0)])
    for i in range(FRAMES):
        corners = np.zeros((2, 8, 3))
        half = np.array([0.2, 1.5])[:, None, None] * np.ones((2, 8, 3))
        bounds = kitti_io.PredictionBounds(corners, -half, half, np.full(2, 0.5), 2 * half[:, 0, 0])
        kitti_io.write_bounds(far / f"{i:06d}.npz", bounds)
    txt_only = predictions(tmp_path / "txt_only", [(0.0, 20.0, 4.0)])
    out = tmp_path / "errors.json"
    args = ["--data", str(data), "--pred", str(far), "--pred", str(txt_only), "--ranges", "25"]
    done = run(*args, "--json", str(out))
    assert done.returncode == 0, done.stderr
    assert "| txt_only | no bounds files |" in done.stdout
    runs = json.loads(out.read_text())["runs"]
    b = runs["far"]["bounds"]
    assert b["num_detections"] == 2 * FRAMES and b["mau"] == pytest.approx(1.7)
    assert (b["num_near"], b["num_rest"]) == (FRAMES, FRAMES)
    assert b["u_near"] == pytest.approx(0.4) and b["u_rest"] == pytest.approx(3.0)
    assert b["rest_beyond"] == 1.0 and b["far_m"] == 25.0  # the rest lies at 30 m
    assert b["rest_score_median"] == pytest.approx(0.9)
    assert runs["txt_only"]["bounds"] is None
