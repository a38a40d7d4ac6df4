"""The sandbox writer and ``mcff sandbox``: files against the simulation they came from."""

from __future__ import annotations

import argparse
import hashlib
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import mcff.env_commands as cli
import mcff_gym.sandbox as sandbox
from detector.boxes.geometry import boxes_to_corners, points_in_boxes, project_corners
from detector.errors import ConfigError, DataError
from detector.io.kitti import KittiDataset, frame_paths, read_calib, read_labels, read_split
from mcff_gym.sandbox import SandboxConfig, generate, iter_frames, split_episodes
from mcff_gym.sensing.camera import CameraConfig
from mcff_gym.sensing.degradation import WEATHER_PRESETS
from mcff_gym.sensing.lidar import LidarConfig
from mcff_gym.world.ground_truth import difficulty_level
from mcff_gym.world.traffic import TrafficConfig

H, W = 64, 208
SMALL = {
    "camera": CameraConfig(width_px=W, height_px=H),
    "lidar": LidarConfig(beams=16, azimuth_steps=360),
    "traffic": TrafficConfig(vehicles_count=12),
}


def small(**overrides) -> SandboxConfig:
    settings = {
        "frames": 6,
        "seed": 3,
        "frames_per_episode": 2,
        "steps_between_frames": 1,
        **SMALL,
        **overrides,
    }
    return SandboxConfig(**settings)


def folder_hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A written dataset and the same run's frames in memory (with the raw id buffers)."""
    config = small()
    out = tmp_path_factory.mktemp("sandbox") / "data"
    summary = generate(out, config, progress=False)
    return config, out, summary, list(iter_frames(config))


# --- geometry of the written labels --------------------------------------------------


def test_label_corners_project_onto_the_vehicle_and_bbox_is_the_mask_box(run):
    config, out, _, captured = run
    checked = 0
    for frame in captured:
        paths = frame_paths(out, frame.frame.frame_id)
        calib, labels = read_calib(paths.calib), read_labels(paths.label)
        mask = frame.camera.vehicle_id
        assert len(labels) == len(frame.truth)
        for row, vid in enumerate(frame.truth.vehicle_ids):
            rows, cols = np.nonzero(mask == vid)
            np.testing.assert_array_equal(
                labels.bbox[row], [cols.min(), rows.min(), cols.max(), rows.max()]
            )
            if labels.occluded[row] != 0 or labels.truncated[row] > 0:
                continue
            uv = project_corners(boxes_to_corners(labels.boxes[row : row + 1]), calib.P2)[0]
            assert np.all((uv >= -0.5) & (uv <= [W - 0.5, H - 0.5])), uv
            # A corner of the tight box may float beside the narrower cabin: it must
            # still lie close to the vehicle's pixels, relative to the object's size.
            size = labels.bbox[row, 2] - labels.bbox[row, 0]
            if size < 4:
                continue  # a few pixels: quantisation dominates
            dist = np.hypot(uv[:, None, 0] - cols[None], uv[:, None, 1] - rows[None]).min(axis=1)
            assert np.all(dist <= 0.25 * size + 2.0), (dist, size)
            checked += 1
    assert checked >= 3


def test_lidar_hits_lie_in_their_labelled_boxes_and_ground_on_the_road(run):
    config, out, _, captured = run
    spans = []
    for frame in captured:
        paths = frame_paths(out, frame.frame.frame_id)
        calib, labels = read_calib(paths.calib), read_labels(paths.label)
        rect = calib.lidar_to_rect(frame.scan.points)
        ids = frame.scan.vehicle_id
        for row, vid in enumerate(frame.truth.vehicle_ids):
            hits = rect[ids == vid]
            assert frame.truth.lidar_hits[row] == len(hits)
            box = labels.boxes[row : row + 1]
            assert points_in_boxes(hits, box, margin_m=0.05).all()
            if len(hits) >= 20:
                h, w, length, x, y, z, ry = box[0]
                rel_x, rel_z = hits[:, 0] - x, hits[:, 2] - z
                along = rel_x * np.cos(ry) - rel_z * np.sin(ry)
                across = rel_x * np.sin(ry) + rel_z * np.cos(ry)
                spans.append(
                    (
                        np.ptp(along) / length,
                        np.ptp(across) / w,
                        np.ptp(hits[:, 1]) / h,
                    )
                )
        ground = rect[ids == -1]
        np.testing.assert_allclose(ground[:, 1], config.rig.camera_position_m[2], atol=0.02)
    assert spans, "no vehicle with 20 hits"
    spans_arr = np.array(spans)
    # Seen from behind the hits cover the tail's full width; from the side the full
    # length; from any side most of the height.
    assert np.all(spans_arr[:, :2].max(axis=1) >= 0.8), spans
    assert np.all(spans_arr[:, 2] >= 0.4), spans  # 16 rings: sparse in elevation
    assert spans_arr[:, 0].max() >= 0.75, spans


def test_difficulty_and_meta_agree_with_the_written_labels(run):
    config, out, _, captured = run
    data = KittiDataset(out)
    for frame in captured:
        labels = data.labels(frame.frame.frame_id)
        meta = data.meta(frame.frame.frame_id)
        assert labels is not None and meta is not None
        expected = difficulty_level(
            labels.bbox[:, 3] - labels.bbox[:, 1], labels.occluded, labels.truncated, H
        )
        np.testing.assert_array_equal(frame.truth.difficulty, expected)
        assert meta.lidar_hits == tuple(frame.truth.lidar_hits.tolist())
        assert meta.image_scale == pytest.approx(H / 375)
        assert (meta.weather, meta.seed) == ("clear", config.seed)


# --- the files ------------------------------------------------------------------------


def test_write_then_read_is_lossless(run):
    _, out, _, captured = run
    data = KittiDataset(out)
    assert data.ids() == [f.frame.frame_id for f in captured]
    for frame in captured:
        expected = frame.frame
        back = data.frame(expected.frame_id)
        assert back.image.tobytes() == expected.image.tobytes()
        assert back.points.dtype == np.float32
        assert back.points.tobytes() == expected.points.tobytes()
        for name in ("P2", "R0_rect", "Tr_velo_to_cam"):
            np.testing.assert_array_equal(getattr(back.calib, name), getattr(expected.calib, name))
        assert back.labels is not None and expected.labels is not None
        for name in ("truncated", "occluded", "alpha", "bbox", "dimensions", "location"):
            np.testing.assert_array_equal(
                getattr(back.labels, name), getattr(expected.labels, name)
            )
        assert back.meta == expected.meta
        line_fields = {
            len(line.split())
            for line in frame_paths(out, expected.frame_id).label.read_text().splitlines()
        }
        assert line_fields <= {15}


def test_splits_cover_every_frame_and_keep_episodes_whole(run):
    _, out, summary, captured = run
    lists = {name: read_split(out, name) for name in ("train", "calib", "test")}
    every = [i for ids in lists.values() for i in ids]
    assert sorted(every) == sorted(f.frame.frame_id for f in captured)
    assert len(set(every)) == len(every)
    split_of = {i: name for name, ids in lists.items() for i in ids}
    by_episode: dict[int, set[str]] = {}
    for f in captured:
        by_episode.setdefault(f.episode, set()).add(split_of[f.frame.frame_id])
    assert all(len(s) == 1 for s in by_episode.values())
    assert summary.episodes == len(by_episode) >= 3
    assert all(len(ids) > 0 for ids in lists.values())
    assert summary.split_frames == {name: len(ids) for name, ids in lists.items()}


def test_same_seed_same_bytes_different_seed_different_scene(run, tmp_path):
    config, out, _, _ = run
    again = tmp_path / "again"
    generate(again, config, progress=False)
    assert folder_hashes(again) == folder_hashes(out)
    other = tmp_path / "other"
    generate(other, small(frames=1, seed=4), progress=False)
    a = KittiDataset(out).frame("000000")
    b = KittiDataset(other).frame("000000")
    assert a.image.tobytes() != b.image.tobytes()
    assert a.points.shape != b.points.shape or not np.array_equal(a.points, b.points)


def test_fog_lowers_contrast_and_returns_monotonically_in_severity():
    def first_frame(weather: str, severity: float):
        frames = iter_frames(small(frames=1, weather=weather, severity_range=(severity, severity)))
        try:
            return next(frames).frame
        finally:
            frames.close()

    def contrast(image: np.ndarray) -> float:
        return float((image.astype(np.float64) @ [0.299, 0.587, 0.114]).std())

    clear = first_frame("clear", 0.0)
    fogs = [first_frame("fog", s) for s in (0.0, 0.5, 1.0)]
    assert fogs[0].image.tobytes() == clear.image.tobytes()
    contrasts = [contrast(f.image) for f in fogs]
    returns = [len(f.points) for f in fogs]
    assert contrasts[0] > contrasts[1] > contrasts[2], contrasts
    assert returns[0] > returns[1] > returns[2], returns
    # Degradation never touches the ground truth.
    for f in fogs:
        assert f.labels is not None and clear.labels is not None
        np.testing.assert_array_equal(f.labels.bbox, clear.labels.bbox)


@pytest.mark.parametrize("preset", ["fog", "lidar_dropout"])
def test_mix_weights_steer_the_preset_drawn_per_episode(preset):
    weights = tuple(1.0 if p == preset else 0.0 for p in WEATHER_PRESETS)
    config = small(weather="mix", weather_mix_weights=weights, frames=4)
    assert {c.frame.meta.weather for c in iter_frames(config)} == {preset}
    # The uniform default draws more than one preset over the same episodes.
    uniform = small(weather="mix", frames=12)
    assert len({c.frame.meta.weather for c in iter_frames(uniform)}) > 1


def test_empty_scene_writes_empty_label_files(tmp_path):
    out = tmp_path / "empty"
    summary = generate(
        out, small(frames=2, traffic=TrafficConfig(vehicles_count=0)), progress=False
    )
    assert summary.objects == 0
    for frame_id in ("000000", "000001"):
        assert frame_paths(out, frame_id).label.read_text() == ""
        meta = KittiDataset(out).meta(frame_id)
        assert meta is not None and meta.lidar_hits == ()


# --- bad input and the output folder ----------------------------------------------------


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"frames": 0}, "frames"),
        ({"frames": -5}, "frames"),
        ({"seed": -1}, "seed"),
        ({"weather": "snow"}, "weather"),
        ({"severity_range": (0.6, 0.2)}, "severity_range"),
        ({"severity_range": (0.0, 1.5)}, "severity_range"),
        ({"frames_per_episode": 0}, "frames_per_episode"),
        ({"split_fractions": (0.5, 0.5, 0.5)}, "split_fractions"),
        ({"policy": "aggressive"}, "policy"),
        ({"camera": "big"}, "camera"),
        ({"weather": "fog", "weather_mix_weights": (1, 2, 1, 1, 1, 2)}, "weather_mix_weights"),
        ({"weather": "mix", "weather_mix_weights": (1, 2)}, "weather_mix_weights"),
        ({"weather": "mix", "weather_mix_weights": (1, -1, 1, 1, 1, 1)}, "weather_mix_weights"),
        ({"weather": "mix", "weather_mix_weights": (0,) * 6}, "weather_mix_weights"),
    ],
)
def test_bad_config_names_the_field(overrides, field):
    with pytest.raises(ValueError, match=field):
        SandboxConfig(**overrides)


def test_output_path_checks_come_before_any_work(tmp_path, monkeypatch):
    def no_work(*args, **kwargs):
        raise AssertionError("started work")

    monkeypatch.setattr(sandbox, "Traffic", no_work)
    file = tmp_path / "file.txt"
    file.write_text("keep")
    with pytest.raises(ValueError, match="out_dir"):
        generate(file, small(frames=1))
    with pytest.raises(ValueError, match="out_dir"):
        generate(file / "sub", small(frames=1))
    full = tmp_path / "full"
    full.mkdir()
    (full / "mine.txt").write_text("keep")
    with pytest.raises(ValueError, match="not empty"):
        generate(full, small(frames=1))
    assert file.read_text() == "keep" and (full / "mine.txt").read_text() == "keep"


def test_overwrite_replaces_the_folder_and_a_failed_run_keeps_the_old_one(tmp_path, monkeypatch):
    out = tmp_path / "data"
    first = generate(out, small(frames=2), progress=False)
    assert not first.replaced
    summary = generate(out, small(frames=1), overwrite=True, progress=False)
    assert summary.replaced
    assert (out / "training" / "image_2" / "000000.png").is_file()
    assert not (out / "training" / "image_2" / "000001.png").is_file()
    before = folder_hashes(out)

    calls = []

    def failing_write(root, frame):
        calls.append(frame.frame_id)
        if len(calls) > 1:
            raise OSError("disk full")
        return sandbox_write(root, frame)

    sandbox_write = sandbox.write_frame
    monkeypatch.setattr(sandbox, "write_frame", failing_write)
    with pytest.raises(OSError, match="disk full"):
        generate(out, small(frames=3), overwrite=True, progress=False)
    assert folder_hashes(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]  # no temporary folder left


@given(n=st.integers(0, 200), a=st.floats(0, 1), b=st.floats(0, 1))
def test_split_episodes_counts(n, a, b):
    raw = np.array([a, b, 1.0]) + 1e-3
    fractions = tuple(raw / raw.sum())
    splits = split_episodes(n, fractions)  # type: ignore[arg-type]
    counts = np.bincount(splits, minlength=3)
    assert counts.sum() == n and np.all(np.diff(splits) >= 0)
    if n >= 3:
        assert np.all(counts >= 1)
    # Within one episode of the exact share, or of the minimum-one rule.
    assert np.all(np.abs(counts - np.asarray(fractions) * n) <= 2)


# --- the command line ---------------------------------------------------------------


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="mcff")
    cli.register(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(argv)


@pytest.mark.parametrize(
    ("argv", "field"),
    [
        (["--frames", "-3"], "--frames"),
        (["--frames", "0"], "--frames"),
        (["--frames", "ten"], "--frames"),
        (["--frames", "2", "--weather", "snow"], "--weather"),
        (["--frames", "2", "--seed", "-1"], "--seed"),
        (["--frames", "2", "--weather-mix-weights", "1,x"], "--weather-mix-weights"),
    ],
)
def test_cli_bad_arguments_exit_2_naming_the_argument(tmp_path, capsys, argv, field):
    with pytest.raises(SystemExit) as exc:
        parse(["sandbox", "generate", "--out", str(tmp_path / "d"), *argv])
    assert exc.value.code == 2
    assert field in capsys.readouterr().err


def test_cli_out_path_checks_exit_2(tmp_path, capsys):
    file = tmp_path / "file"
    file.write_text("x")
    with pytest.raises(SystemExit) as exc:
        parse(["sandbox", "generate", "--out", str(file), "--frames", "1"])
    assert exc.value.code == 2 and "--out" in capsys.readouterr().err
    full = tmp_path / "full"
    full.mkdir()
    (full / "x").write_text("x")
    args = parse(["sandbox", "generate", "--out", str(full), "--frames", "1"])
    assert args.handler(args) == 2
    assert "--out" in capsys.readouterr().err and (full / "x").is_file()


def test_cli_mix_weights_with_one_preset_is_one_line_before_any_work(tmp_path, capsys):
    out = tmp_path / "d"
    args = parse(
        ["sandbox", "generate", "--out", str(out), "--frames", "1", "--weather", "fog"]
        + ["--weather-mix-weights", "1,2,1,1,1,2"]
    )
    assert args.handler(args) == 2
    err = capsys.readouterr().err
    assert "weather_mix_weights" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_cli_generate_writes_a_dataset(tmp_path, capsys):
    import json

    out, summary_path = tmp_path / "cli", tmp_path / "summary.json"
    args = parse(
        [
            "sandbox",
            "generate",
            "--out",
            str(out),
            "--frames",
            "1",
            "--seed",
            "2",
            "--json",
            str(summary_path),
            "--no-progress",
            "--weather",
            "mix",
        ]
    )
    assert args.handler(args) == 0
    summary = json.loads(summary_path.read_text())
    assert summary["frames"] == 1 and summary["out_dir"] == str(out)
    assert KittiDataset(out).ids() == ["000000"]


def generate_each(tmp_path, flag: str, values: tuple[str, ...], frames: int) -> dict[str, list]:
    """``mcff sandbox generate --FLAG VALUE`` (seed 3) for each value -> its frames, in order."""
    out = {}
    for value in values:
        folder = tmp_path / value
        args = parse(
            ["sandbox", "generate", "--out", str(folder), "--frames", str(frames), "--seed", "3"]
            + ["--no-progress", flag, value]
        )
        assert args.handler(args) == 0
        out[value] = [KittiDataset(folder).frame(f"{i:06d}") for i in range(frames)]
    with pytest.raises(SystemExit):
        parse(["sandbox", "generate", "--out", str(tmp_path / "x"), "--frames", "1", flag, "bad"])
    return out


def test_cli_lidar_caster_changes_the_points_only_within_bullets_tolerance(tmp_path):
    frames = generate_each(tmp_path, "--lidar-caster", ("analytic", "pybullet"), 1)
    a, b = frames["analytic"][0], frames["pybullet"][0]
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.labels.location, b.labels.location)
    # The same rays hit (up to a handful of grazing ones), at the same places up to mm.
    assert abs(len(a.points) - len(b.points)) <= 0.001 * len(b.points)
    if len(a.points) == len(b.points):
        close = np.abs(a.points[:, :3] - b.points[:, :3]).max(axis=1) < 1e-3
        assert close.mean() > 0.999


def test_cli_road_renderer_changes_no_label_and_hardly_a_pixel(tmp_path):
    frames = generate_each(tmp_path, "--road-renderer", ("analytic", "tinyrenderer"), 2)
    for a, b in zip(frames["analytic"], frames["tinyrenderer"], strict=True):
        assert ((a.image != b.image).any(axis=-1)).sum() <= 10
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.labels.location, b.labels.location)


# --- concurrent runs, unrelated files, interruptions ----------------------------------


def test_overwrite_refuses_a_folder_holding_files_it_did_not_write(tmp_path, monkeypatch):
    monkeypatch.setattr(sandbox, "Traffic", None)  # no work may start
    out = tmp_path / "data"
    (out / "training").mkdir(parents=True)
    (out / "notes.txt").write_text("mine")
    (out / "training" / "results").mkdir()
    with pytest.raises(DataError, match="notes.txt, training/results") as exc:
        generate(out, small(frames=1), overwrite=True, progress=False)
    assert "refusing to overwrite" in str(exc.value)
    assert (out / "notes.txt").read_text() == "mine"


def test_a_second_run_on_a_locked_folder_is_refused_before_any_work(tmp_path, monkeypatch):
    import fcntl

    monkeypatch.setattr(sandbox, "Traffic", None)
    out = tmp_path / "data"
    # Another run holds the lock (flock conflicts between open files, even in one process).
    with open(sandbox.lock_path(out), "a") as other:
        fcntl.flock(other.fileno(), fcntl.LOCK_EX)
        with pytest.raises(DataError, match="another run is writing"):
            generate(out, small(frames=1), progress=False)
    assert not out.exists()
    assert not list(tmp_path.glob(".data.partial-*"))


def test_a_folder_that_appears_during_the_run_is_never_replaced(tmp_path, monkeypatch):
    out = tmp_path / "data"
    real = sandbox._write_frames

    def racing(root, config, progress, workers=1):
        result = real(root, config, progress, workers)
        # A writer that ignores the lock finishes first (a dataset, even: still not replaced).
        (out / "training").mkdir(parents=True)
        (out / "training" / "theirs.txt").write_text("theirs")
        return result

    monkeypatch.setattr(sandbox, "_write_frames", racing)
    for overwrite in (False, True):
        with pytest.raises(DataError, match="written by someone else"):
            generate(out, small(frames=1), overwrite=overwrite, progress=False)
        assert (out / "training" / "theirs.txt").read_text() == "theirs"
        assert sorted(p.name for p in out.rglob("*")) == ["theirs.txt", "training"]
        assert not list(tmp_path.glob(".data.partial-*"))
        shutil.rmtree(out)


SIGNAL_RUN = """
import sys
import mcff_gym.sandbox as sandbox
from mcff.cli import main

real = sandbox.write_frame

def announcing(root, frame):
    real(root, frame)
    print("wrote", flush=True)  # the partial folder exists now

sandbox.write_frame = announcing
raise SystemExit(main(["sandbox", "generate", "--out", sys.argv[1], "--frames", "500",
                       "--no-progress"]))
"""


def test_sigterm_removes_the_partial_folder_and_ends_with_one_line(tmp_path):
    signum, status, line = 15, 143, "terminated (SIGTERM)"
    import os
    import signal
    import subprocess
    import sys

    out = tmp_path / "data"
    process = subprocess.Popen(
        [sys.executable, "-c", SIGNAL_RUN, str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    try:
        assert process.stdout is not None
        assert process.stdout.readline().strip() == "wrote"
        assert list(tmp_path.glob(".data.partial-*"))
        process.send_signal(signal.Signals(signum))
        _, err = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == status
    # pybullet's C library prints its build time on import: not ours.
    lines = [x for x in err.strip().splitlines() if not x.startswith("pybullet build time")]
    assert lines == [f"mcff sandbox: {line}"]
    assert not list(tmp_path.glob(".data.partial-*")) and not out.exists()


def test_cli_unwritable_out_is_one_line_before_any_work(tmp_path, capsys, monkeypatch):
    import os

    from mcff.cli import main

    monkeypatch.setattr(sandbox, "Traffic", None)
    locked = tmp_path / "locked"
    locked.mkdir()
    real_access = os.access
    # Root may write anywhere: a refused access check stands in for a read-only folder.
    monkeypatch.setattr(
        os, "access", lambda path, mode: False if Path(path) == locked else real_access(path, mode)
    )
    code = main(["sandbox", "generate", "--out", str(locked / "data"), "--frames", "1"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "not writable" in err and str(locked) in err and "Traceback" not in err


def test_ctrl_c_removes_the_partial_folder_and_ends_with_one_line(tmp_path, capsys, monkeypatch):
    from mcff.cli import main

    out = tmp_path / "data"
    real = sandbox._write_frames

    def interrupted(root, config, progress, workers=1):
        real(root, config, progress, workers)
        assert list(tmp_path.glob(".data.partial-*"))
        raise KeyboardInterrupt

    monkeypatch.setattr(sandbox, "_write_frames", interrupted)
    code = main(["sandbox", "generate", "--out", str(out), "--frames", "1", "--no-progress"])
    assert code == 130 and capsys.readouterr().err.strip() == "mcff sandbox: interrupted"
    assert sorted(p.name for p in tmp_path.iterdir()) == []


# --- workers ---------------------------------------------------------------------------


def test_two_workers_write_the_same_bytes_as_one(tmp_path):
    # 2 frames per episode and 5 frames: three episodes or more, the budget cuts the last.
    config = small(frames=5)
    one = generate(tmp_path / "one", config, progress=False)
    two = generate(tmp_path / "two", config, progress=False, workers=2)
    assert one.episodes >= 3
    hashes = folder_hashes(tmp_path / "one")
    assert len(hashes) == 5 * 5 + 3  # five files per frame, three split lists
    assert folder_hashes(tmp_path / "two") == hashes
    drop = {"out_dir", "elapsed_s", "frames_per_s"}
    assert {k: v for k, v in one.to_dict().items() if k not in drop} == {
        k: v for k, v in two.to_dict().items() if k not in drop
    }
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one", "two"]


@pytest.mark.parametrize("workers", [0, -1, 4, True, 1.5])
def test_bad_workers_are_refused_before_any_work(tmp_path, monkeypatch, workers):
    monkeypatch.setattr(sandbox, "Traffic", None)
    with pytest.raises(ConfigError, match=r"workers must be an integer in \[1, 3\]"):
        generate(tmp_path / "data", small(frames=3), progress=False, workers=workers)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("value", ["0", "-2", "two"])
def test_cli_bad_workers_exit_2_naming_the_argument(tmp_path, capsys, value):
    with pytest.raises(SystemExit) as exc:
        parse(
            ["sandbox", "generate", "--out", str(tmp_path / "d"), "--frames", "2"]
            + ["--workers", value]
        )
    assert exc.value.code == 2 and "--workers" in capsys.readouterr().err


def test_cli_more_workers_than_frames_is_one_line_before_any_work(tmp_path, capsys, monkeypatch):
    from mcff.cli import main

    monkeypatch.setattr(sandbox, "Traffic", None)
    code = main(
        ["sandbox", "generate", "--out", str(tmp_path / "d"), "--frames", "2", "--workers", "3"]
    )
    err = capsys.readouterr().err.strip()
    assert code == 2 and err == (
        "mcff sandbox generate: error: argument --workers: at most --frames (2), got 3"
    )
    assert list(tmp_path.iterdir()) == []


def test_sigterm_with_workers_stops_them_and_removes_the_partial_folder(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "data"
    process = subprocess.Popen(
        [sys.executable, "-m", "mcff.cli", "sandbox", "generate", "--out", str(out)]
        + ["--frames", "500", "--workers", "2", "--no-progress"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    try:
        deadline = time.monotonic() + 60
        # Wait until a worker has written a frame into the partial folder.
        while not list(tmp_path.glob(".data.partial-*/.episodes/*/training/image_2/*.png")):
            assert process.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        process.send_signal(signal.SIGTERM)
        _, err = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 143
    lines = [x for x in err.strip().splitlines() if not x.startswith("pybullet build time")]
    assert lines == ["mcff sandbox: terminated (SIGTERM)"]
    # A worker still running would write into (and so recreate) the partial folder.
    time.sleep(1.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == []
