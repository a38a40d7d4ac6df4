"""studies/near_clutter.py: cell counts, timing and the bar sweep on a small foggy set."""

from __future__ import annotations

import json
from pathlib import Path

from near_clutter import main as near_clutter_main  # studies/ is on pytest's path

from detector.io import kitti as kitti_io


def run(*args: str) -> None:
    """The script's ``main`` on ``args``, in this process (an interpreter costs ~2 s)."""
    assert near_clutter_main(list(args)) == 0


def test_cells_time_and_sweep_on_dense_fog(tmp_path: Path, write_untrained_checkpoint) -> None:
    from mcff_gym.sandbox import SandboxConfig, generate

    data = tmp_path / "fog"
    config = SandboxConfig(
        frames=2, seed=5, frames_per_episode=2, weather="fog", severity_range=(1.0, 1.0)
    )
    generate(data, config, progress=False)
    ids = sorted(p.stem for p in (data / "training" / "label_2").glob("*.txt"))
    kitti_io.write_split(data, "test", ids)

    cells = tmp_path / "cells.json"
    run("cells", "--data", str(data), "--weather", "fog", "--json", str(cells))
    rows = {tuple(r["band_m"]): r for r in json.loads(cells.read_text())["rows"]}
    # Dense fog's backscatter fills the first metres, and the test drops it there.
    nearest = rows[(1.0, 2.0)]
    assert nearest["points"] > 100
    assert nearest["kept"] < 0.05
    assert nearest["cell_count_p10_p50_p90_p99"] == sorted(nearest["cell_count_p10_p50_p90_p99"])

    timed = tmp_path / "time.json"
    run("time", "--data", str(data), "--rounds", "2", "--json", str(timed))
    best = json.loads(timed.read_text())["best_ms"]
    assert set(best) == {"with", "without"} and all(v > 0 for v in best.values())

    ckpt = write_untrained_checkpoint(tmp_path / "ckpt.pt", calibrators=("coordinate",))
    swept = tmp_path / "sweep.json"
    run(
        "sweep", "--data", str(data), "--checkpoint", str(ckpt), "--bars", "0,60",
        "--weather", "fog", "--out", str(tmp_path / "sweep"), "--json", str(swept),
    )  # fmt: skip
    results = json.loads(swept.read_text())["rows"]
    assert [(r["bar"], r["weather"]) for r in results] == [
        (0.0, "all"), (0.0, "fog"), (60.0, "all"), (60.0, "fog"),
    ]  # fmt: skip
    assert all(r["frames"] == len(ids) for r in results)
    for bar in (0, 60):
        assert (tmp_path / "sweep" / f"bar_{bar}").is_dir()
