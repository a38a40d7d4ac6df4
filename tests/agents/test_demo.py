"""``mcff demo``: an MP4 and a JSON summary of a short episode; a clear exit without a detector."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

import detector.io.checkpoint
from agents.demo import DemoConfig, MissingCheckpointError, check_checkpoint
from mcff.cli import build_parser

SUMMARY_KEYS = {
    "return",
    "steps",
    "collision",
    "mean_speed_mps",
    "distance_m",
    "mean_mau_m",
    "mean_nmi",
    "cost",
    "weather",
    "video",
}


def test_demo_writes_video_and_summary(tmp_path, capsys, write_untrained_checkpoint) -> None:
    checkpoint = tmp_path / "untrained.pt"
    write_untrained_checkpoint(checkpoint, calibrators=("boxwise",))
    out = tmp_path / "demo"
    argv = ["demo", "--out", str(out), "--steps", "3", "--seed", "1", "--weather", "fog"]
    argv += ["--vehicles", "3", "--detector-checkpoint", str(checkpoint), "--no-progress"]
    args = build_parser().parse_args(argv)
    assert args.handler(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(summary)
    assert 1 <= summary["steps"] <= 3
    assert summary["weather"] == "fog" and summary["perception"] == "mcff"
    assert np.isfinite(summary["return"]) and summary["mean_speed_mps"] > 0
    assert summary["distance_m"] > 0
    video = out / "mcff-demo-episode-0.mp4"
    assert summary["video"] == str(video)
    # An MP4 starts with an ISO base media "ftyp" box.
    assert video.stat().st_size > 1000 and video.read_bytes()[4:8] == b"ftyp"
    assert "summary:" in capsys.readouterr().out


def test_missing_default_checkpoint_exits_1_naming_file_and_command(
    tmp_path, monkeypatch, capsys
) -> None:
    missing = tmp_path / "checkpoints" / "mcff_default.pt"
    monkeypatch.setattr(detector.io.checkpoint, "default_checkpoint_path", lambda: missing)
    out = tmp_path / "demo"
    args = build_parser().parse_args(["demo", "--out", str(out), "--no-progress"])
    assert args.handler(args) == 1
    err = capsys.readouterr().err
    assert str(missing) in err and "mcff detector train" in err and "--perception oracle" in err
    assert not out.exists()
    with pytest.raises(MissingCheckpointError, match="--detector-checkpoint"):
        check_checkpoint(str(tmp_path / "other.pt"))


@pytest.mark.parametrize(
    ("field", "value"),
    [("seed", -1), ("steps", 0), ("weather", "snowstorm"), ("perception", "lidar")],
)
def test_demo_config_names_the_bad_field(field: str, value: Any) -> None:
    with pytest.raises(ValueError, match=field):
        DemoConfig(**{field: value})
