"""bench/agent_seeds.py: sides named apart from the text they put in the file name."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "bench" / "agent_seeds.py"


def write_report(path: Path, crashes: list[bool], speed: float) -> None:
    episodes = [{"seed": i, "crashed": c} for i, c in enumerate(crashes)]
    metrics = {
        "collision_rate": {"value": sum(crashes) / len(crashes)},
        "mean_speed_mps": {"value": speed},
        "return": {"value": 9.0},
    }
    path.write_text(json.dumps({"presets": {"mix": {"episodes": episodes, "metrics": metrics}}}))


def test_a_label_can_stand_for_other_text_in_the_pattern(tmp_path: Path) -> None:
    # One run evaluated twice: deterministic (no suffix) and sampled ("_stoch").
    write_report(tmp_path / "run_s0.json", [True, True, True, False], 19.0)
    write_report(tmp_path / "run_s0_stoch.json", [False, True, False, False], 18.0)
    cmd = [sys.executable, str(SCRIPT), "--eval", str(tmp_path), "--seeds", "0"]
    cmd += [
        "--pattern",
        "run_s{seed}{perception}",
        "--a",
        "sampled=_stoch",
        "--b",
        "deterministic=",
    ]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    assert "sampled collisions" in out and "deterministic collisions" in out
    # Episodes 0 and 2 crashed deterministically only; none crashed sampled only.
    assert "| 0 | 0.25 | 18.0 | 9.00 | 0.75 | 19.0 | 9.00 | 0 / 2 |" in out
    same = subprocess.run(
        [*cmd[:-4], "--a", "x=_stoch", "--b", "x="], capture_output=True, text=True
    )
    assert same.returncode == 2 and "two different" in same.stderr
