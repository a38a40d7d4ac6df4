"""The examples run end to end on tiny settings (they are documentation that must not rot)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from PIL import Image

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run_example(name: str, *args: str, cwd: Path) -> str:
    done = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_quickstart_writes_a_rendered_frame(tmp_path: Path) -> None:
    out = run_example("quickstart.py", "--steps", "2", "--out", "frame.png", cwd=tmp_path)
    assert "step 2:" in out
    with Image.open(tmp_path / "frame.png") as image:
        assert image.size[0] > image.size[1] > 0


def test_train_agent_trains_evaluates_and_compares(tmp_path: Path) -> None:
    run_example(
        "train_agent.py",
        *("--timesteps", "16", "--episodes", "1", "--perception", "oracle"),
        *("--out", str(tmp_path / "run")),
        cwd=tmp_path,
    )
    assert (tmp_path / "run" / "compare" / "compare.md").is_file()
