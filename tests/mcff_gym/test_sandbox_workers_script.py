"""bench/sandbox_workers.py: one worker, two, and the two-process ceiling on the same frames."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "bench" / "sandbox_workers.py"


def _module():
    spec = importlib.util.spec_from_file_location("sandbox_workers", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_tree_digest_sees_a_byte_a_name_and_a_missing_file(tmp_path: Path) -> None:
    digest = _module().tree_digest
    root = tmp_path / "a"
    (root / "sub").mkdir(parents=True)
    (root / "sub" / "x.txt").write_bytes(b"abc")
    (root / "y.txt").write_bytes(b"")
    before = digest(root)
    (root / "sub" / "x.txt").write_bytes(b"abd")
    changed = digest(root)
    (root / "sub" / "x.txt").rename(root / "sub" / "z.txt")
    renamed = digest(root)
    (root / "y.txt").unlink()
    assert len({before, changed, renamed, digest(root)}) == 4


def test_one_round_reports_the_speed_ups_and_equal_bytes(tmp_path: Path) -> None:
    out = tmp_path / "report.json"
    cmd = [sys.executable, str(SCRIPT), "--frames", "2", "--rounds", "1", "--seed", "3"]
    cmd += ["--out", str(tmp_path), "--json", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    report = json.loads(out.read_text())
    (row,) = report["rounds"]
    assert report["byte_identical"] and row["byte_identical"]
    assert row["speed_up"] == report["median_speed_up"] == row["one_s"] / row["two_s"]
    assert row["ceiling_speed_up"] == row["one_s"] / row["ceiling_s"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]  # scratch removed
