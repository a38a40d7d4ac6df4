"""Bad input meets one line on stderr and exit 2, and long runs keep what they did.

Every CLI case calls ``mcff.cli.main`` in-process and checks the exit code,
that stderr is one line naming the file or the field, and that no traceback
is printed.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from detector.errors import CheckpointError, ConfigError, PolicyError
from mcff.cli import main

LABEL = "Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59"


def one_line_error(capsys, code: int, *names: str) -> str:
    err = capsys.readouterr().err
    lines = [x for x in err.strip().splitlines() if not x.startswith("pybullet build time")]
    assert code == 2, err
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for name in names:
        assert name in lines[0], lines[0]
    return lines[0]


# --- detector eval: bad prediction files --------------------------------------------


@pytest.mark.parametrize(
    ("row", "reason"),
    [
        (LABEL + " nan", "NaN or infinite"),
        (LABEL.replace("1.65 1.67 3.64", "-1.65 1.67 3.64") + " 0.9", "negative 3D size"),
        (LABEL.replace("587.01 173.33 614.12", "614.12 173.33 587.01") + " 0.9", "inverted 2D box"),
    ],
)
def test_eval_refuses_bad_prediction_values_naming_file_and_line(tmp_path, capsys, row, reason):
    data, pred = tmp_path / "data", tmp_path / "pred"
    (data / "training" / "label_2").mkdir(parents=True)
    (data / "ImageSets").mkdir()
    (data / "training" / "label_2" / "000000.txt").write_text(LABEL + "\n")
    (data / "ImageSets" / "test.txt").write_text("000000\n")
    pred.mkdir()
    (pred / "000000.txt").write_text(f"{LABEL} 0.5\n{row}\n")
    code = main(["detector", "eval", "--data", str(data), "--pred", str(pred)])
    one_line_error(capsys, code, str(pred / "000000.txt"), "line 2", reason)


# --- checkpoints ----------------------------------------------------------------------


def test_non_finite_weights_are_a_checkpoint_error_naming_the_file(tmp_path):
    import torch

    from detector.io.checkpoint import load_checkpoint, save_checkpoint

    path = tmp_path / "diverged.pt"
    weights = {"fc.weight": torch.full((2, 2), float("nan")), "fc.bias": torch.zeros(2)}
    save_checkpoint(path, configs={}, models={"mcff": weights})
    with pytest.raises(CheckpointError, match="non-finite") as exc:
        load_checkpoint(path)
    assert str(path) in str(exc.value) and "mcff.fc.weight" in str(exc.value)


@pytest.mark.parametrize(
    "argv",
    [
        ["env", "bench", "--steps", "1", "--no-oracle", "--no-progress"],
        ["demo", "--policy", "idle", "--no-progress"],
    ],
)
def test_a_corrupt_detector_checkpoint_is_one_line(tmp_path, capsys, argv):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint\n")
    extra = ["--out", str(tmp_path / "demo")] if argv[0] == "demo" else []
    code = main([*argv, *extra, "--detector-checkpoint", str(bad)])
    one_line_error(capsys, code, str(bad), "corrupt")


# --- policies -------------------------------------------------------------------------


def test_a_zip_that_is_not_an_sb3_model_is_a_policy_error(tmp_path, capsys):
    bad = tmp_path / "model.zip"
    with zipfile.ZipFile(bad, "w") as archive:
        archive.writestr("readme.txt", "hello")
    code = main(["agent", "eval", "--policy", str(bad), "--episodes", "1", "--no-progress"])
    one_line_error(capsys, code, str(bad))


def test_a_policy_of_another_observation_space_is_refused_naming_it():
    from gymnasium import spaces

    from agents.evaluate import check_policy_fits

    class Policy:
        observation_space = spaces.Dict({"objects": spaces.Box(-1, 1, (5, 7))})

    class Env:
        observation_space = spaces.Dict({"objects": spaces.Box(-1, 1, (10, 7))})

    with pytest.raises(PolicyError, match=r"policy runs/a\.zip .*\(5, 7\).*\(10, 7\)"):
        check_policy_fits(Policy(), Env(), "runs/a.zip")
    Env.observation_space = Policy.observation_space
    check_policy_fits(Policy(), Env(), "runs/a.zip")
    check_policy_fits(object(), Env(), "idle")  # no space: the rules fit every env
    # Keys the env added since the policy was trained are dropped before predict: they fit;
    # a key the policy needs and the env lacks does not.
    Env.observation_space = spaces.Dict(
        {"objects": spaces.Box(-1, 1, (5, 7)), "clear_range": spaces.Box(0, 1, (5,))}
    )
    check_policy_fits(Policy(), Env(), "runs/a.zip")
    Env.observation_space = spaces.Dict({"clear_range": spaces.Box(0, 1, (5,))})
    with pytest.raises(PolicyError, match="another observation space"):
        check_policy_fits(Policy(), Env(), "runs/a.zip")


# --- arguments --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "names"),
    [
        (
            ["agent", "eval", "--policy", "idle", "--env-arg", "severity=2"],
            ["--env-arg", "severity"],
        ),
        (
            ["agent", "eval", "--policy", "idle", "--env-arg", "sevrity=0.5"],
            ["--env-arg", "sevrity"],
        ),
        (
            ["agent", "train", "--timesteps", "8", "--out", "x", "--env-arg", "severity=2"],
            ["--env-arg", "severity"],
        ),
    ],
)
def test_env_args_are_checked_at_argument_time(tmp_path, capsys, monkeypatch, argv, names):
    import gymnasium

    def no_env(*args, **kwargs):
        raise AssertionError("an env was built")

    monkeypatch.setattr(gymnasium, "make", no_env)
    monkeypatch.chdir(tmp_path)
    one_line_error(capsys, main(argv), *names)


def test_unwritable_outputs_fail_before_any_work(tmp_path, capsys, monkeypatch):
    import os

    locked = tmp_path / "locked"
    locked.mkdir()
    real_access = os.access
    # Root may write anywhere: a refused access check stands in for a read-only folder.
    monkeypatch.setattr(
        os, "access", lambda path, mode: False if Path(path) == locked else real_access(path, mode)
    )
    code = main(["demo", "--policy", "idle", "--perception", "oracle", "--out", str(locked / "d")])
    one_line_error(capsys, code, "--out", str(locked), "not writable")
    data = tmp_path / "data"
    for sub in ("training", "ImageSets"):
        (data / sub).mkdir(parents=True)
    (data / "ImageSets" / "test.txt").write_text("")
    out = str(locked / "pred")
    code = main(["detector", "predict", "--data", str(data), "--out", out])
    assert code == 2  # the empty split is found first; then the folder:
    (data / "ImageSets" / "test.txt").write_text("000000\n")
    for sub in ("image_2", "velodyne", "calib"):
        (data / "training" / sub).mkdir()
    for name in ("image_2/000000.png", "velodyne/000000.bin", "calib/000000.txt"):
        (data / "training" / name).write_bytes(b"")
    capsys.readouterr()
    code = main(["detector", "predict", "--data", str(data), "--out", out])
    one_line_error(capsys, code, "--out", "not writable")


# --- detector train: overwrite and resume ------------------------------------------------


@pytest.fixture
def train_data(tmp_path):
    """A KITTI layout whose one frame has every file training checks (empty files)."""
    root = tmp_path / "data"
    for sub in ("image_2", "velodyne", "calib", "label_2"):
        (root / "training" / sub).mkdir(parents=True)
    for name in ("image_2/000000.png", "velodyne/000000.bin", "calib/000000.txt"):
        (root / "training" / name).write_bytes(b"")
    (root / "training" / "label_2" / "000000.txt").write_text("")
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "train.txt").write_text("000000\n")
    return root


def test_train_refuses_to_overwrite_a_checkpoint_without_overwrite(tmp_path, capsys, train_data):
    out = tmp_path / "model.pt"
    out.write_bytes(b"trained for a week")
    code = main(["detector", "train", "--data", str(train_data), "--out", str(out)])
    one_line_error(capsys, code, str(out), "--overwrite")
    assert out.read_bytes() == b"trained for a week"


def test_resume_on_another_data_folder_is_refused_naming_both(tmp_path, capsys, train_data):
    from detector.io.checkpoint import save_checkpoint
    from detector.training.train import TrainConfig

    out = tmp_path / "model.pt"
    other = tmp_path / "other-data"
    save_checkpoint(
        out,
        configs={"train": TrainConfig()},
        models={},
        meta={"data_dir": str(other.absolute())},
    )
    before = out.read_bytes()
    code = main(["detector", "train", "--data", str(train_data), "--out", str(out), "--resume"])
    one_line_error(capsys, code, str(other), str(train_data.absolute()))
    assert out.read_bytes() == before


# --- the env and its configs ------------------------------------------------------------


def test_human_rendering_without_a_display_is_refused_at_make_time(monkeypatch):
    import gymnasium as gym

    import mcff_gym  # noqa: F401

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    with pytest.raises(ConfigError, match="render_mode='human' needs a display"):
        gym.make("MCFFDrive-v0", render_mode="human", perception="oracle")


@pytest.mark.parametrize(
    ("make", "field", "bound"),
    [
        (
            lambda: __import__("mcff_gym.sensing.lidar").sensing.lidar.LidarConfig(beams=10**6),
            "beams",
            "256",
        ),
        (
            lambda: __import__("mcff_gym.sensing.lidar").sensing.lidar.LidarConfig(
                azimuth_steps=8193
            ),
            "azimuth_steps",
            "8192",
        ),
        (
            lambda: __import__("mcff_gym.sensing.camera").sensing.camera.CameraConfig(
                width_px=4097
            ),
            "width_px",
            "4096",
        ),
        (
            lambda: __import__("mcff_gym.sensing.camera").sensing.camera.CameraConfig(
                height_px=10**5
            ),
            "height_px",
            "4096",
        ),
        (
            lambda: __import__("mcff_gym.world.traffic").world.traffic.TrafficConfig(
                vehicles_count=10**4
            ),
            "vehicles_count",
            "200",
        ),
    ],
)
def test_sensor_and_traffic_sizes_have_upper_bounds(make, field, bound):
    with pytest.raises(ConfigError, match=rf"{field} must be an integer in \[\d, {bound}\]"):
        make()


def test_the_largest_allowed_sizes_are_accepted():
    from mcff_gym.sensing.camera import MAX_IMAGE_PX, CameraConfig
    from mcff_gym.sensing.lidar import MAX_AZIMUTH_STEPS, MAX_BEAMS, LidarConfig

    assert LidarConfig(beams=MAX_BEAMS, azimuth_steps=MAX_AZIMUTH_STEPS).rays == 256 * 8192
    assert CameraConfig(width_px=MAX_IMAGE_PX, height_px=MAX_IMAGE_PX).width_px == 4096


# --- agent eval keeps every finished episode -----------------------------------------------


def test_eval_journals_each_episode_and_writes_the_report_atomically(tmp_path, monkeypatch):
    import agents.evaluate as evaluate

    out = tmp_path / "eval.json"
    journal = tmp_path / "eval.jsonl"
    real = evaluate.run_episode
    done = []

    def crash_on_third(env, policy, seed, observer=None):
        if len(done) == 2:
            # What had finished is on disk before the crash.
            assert [json.loads(x)["index"] for x in journal.read_text().splitlines()] == [0, 1]
            raise RuntimeError("simulator crashed")
        done.append(seed)
        return real(env, policy, seed, observer)

    monkeypatch.setattr(evaluate, "run_episode", crash_on_third)
    argv = ["agent", "eval", "--policy", "idle", "--perception", "oracle", "--episodes", "3"]
    argv += ["--env-arg", "duration_s=2", "--json", str(out), "--no-progress"]
    with pytest.raises(RuntimeError, match="simulator crashed"):
        main(argv)
    rows = [json.loads(x) for x in journal.read_text().splitlines()]
    assert [(r["preset"], r["index"], r["seed"]) for r in rows] == [
        ("clear", 0, done[0]),
        ("clear", 1, done[1]),
    ]
    assert all(np.isfinite(r["mean_speed_mps"]) for r in rows)
    assert not out.exists() and not list(tmp_path.glob(".eval.json*"))

    done.clear()
    monkeypatch.setattr(evaluate, "run_episode", real)
    assert main(argv) == 0
    report = json.loads(out.read_text())
    episodes = report["presets"]["clear"]["episodes"]
    assert [json.loads(x)["seed"] for x in journal.read_text().splitlines()] == [
        e["seed"] for e in episodes
    ]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval.json", "eval.jsonl"]
