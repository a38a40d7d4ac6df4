"""The README's Python quick starts run as written (they are documentation that must not rot).

Each fenced ```python block of README.md runs in its own interpreter, in a
fresh folder, and must exit 0.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
FENCE = re.compile(r"^```python\n(.*?)^```", re.MULTILINE | re.DOTALL)


def python_snippets() -> list[str]:
    return FENCE.findall(README.read_text(encoding="utf-8"))


def test_readme_has_the_three_quick_starts() -> None:
    snippets = python_snippets()
    assert len(snippets) == 3
    assert any('gym.make("MCFFDrive-v0"' in s for s in snippets)
    assert any("PPO(" in s and ".learn(" in s for s in snippets)
    assert any("generate(" in s for s in snippets)


@pytest.mark.parametrize("index", range(len(python_snippets())))
def test_readme_snippet_runs(index: int, tmp_path: Path) -> None:
    snippet = python_snippets()[index]
    env = dict(os.environ, OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    # The snippets import the packages of this checkout, as an installed copy would.
    root = str(README.parent)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [root, env.get("PYTHONPATH")]))
    done = subprocess.run(
        [sys.executable, "-c", snippet],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert done.returncode == 0, (
        f"snippet {index}:\n{snippet}\n--- stderr ---\n{done.stderr[-3000:]}"
    )
