"""studies/detector_tables.py: the docs' tables come from the study's JSON, dashes where none."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType

import pytest

from mcff_gym.sensing.degradation import WEATHER_PRESETS

SCRIPT = Path(__file__).resolve().parents[2] / "studies" / "detector_tables.py"


@pytest.fixture(scope="module")
def tables() -> ModuleType:
    spec = importlib.util.spec_from_file_location("detector_tables", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def figures(ap3d: float, mau: float, frames: int) -> dict[str, float]:
    keys = [
        f"Car_{m}/{d}_{r}"
        for m in ("2d", "3d", "bev", "3d_unc")
        for d in ("easy", "moderate", "hard")
        for r in ("R11", "R40")
    ]
    out = {k: 50.0 for k in keys}
    out.update({"Car_3d/moderate_R40": ap3d, "MAU": mau, "num_frames": frames})
    out.update(coverage_coordinate=0.9, coverage_box=0.5, num_matched=10)
    out.update(width_x_m=1.0, width_y_m=0.5, width_z_m=2.0)
    return out


def write(path: Path, payload: dict[str, float]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload))


def test_weather_table_reads_each_preset_and_dashes_the_missing(
    tables: ModuleType, tmp_path: Path
) -> None:
    for i, preset in enumerate(WEATHER_PRESETS):
        write(
            tmp_path / "weather" / f"fusion_mix_{preset}.json", figures(10.0 + i, 1.5 + i, 20 + i)
        )
    write(
        tmp_path / "weather" / "lidar_mix_fog.json",
        figures(3.25, 2.0, 20 + WEATHER_PRESETS.index("fog")),
    )
    lines = tables.weather_table(tmp_path, ["fusion", "lidar"]).splitlines()
    assert lines[0] == (
        "| weather (frames) | AP3D moderate, fusion, NMI-weighted: retrained here "
        "| AP3D moderate, LiDAR only | MAU (m), fusion, NMI-weighted: retrained here "
        "| MAU (m), LiDAR only |"
    )
    rows = {line.split(" | ")[0].lstrip("| "): line for line in lines[2:]}
    assert len(rows) == len(WEATHER_PRESETS)
    fog = WEATHER_PRESETS.index("fog")
    assert rows[f"fog ({20 + fog})"] == (
        f"| fog ({20 + fog}) | {10.0 + fog:.2f} | 3.25 | {1.5 + fog:.3f} | 2.000 |"
    )
    assert rows["clear (20)"] == "| clear (20) | 10.00 | - | 1.500 | - |"


def test_weather_table_refuses_runs_over_different_frames(
    tables: ModuleType, tmp_path: Path
) -> None:
    write(tmp_path / "weather" / "a_mix_clear.json", figures(1.0, 1.0, 30))
    write(tmp_path / "weather" / "b_mix_clear.json", figures(1.0, 1.0, 31))
    with pytest.raises(ValueError, match=r"clear files count different frames: \[30, 31\]"):
        tables.weather_table(tmp_path, ["a", "b"])


def test_main_prints_the_weather_table_only_when_asked(
    tables: ModuleType, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write(tmp_path / "fusion_clear_coordinate.json", figures(71.5, 1.7, 300))
    write(tmp_path / "weather" / "fusion_mix_clear.json", figures(79.25, 1.6, 83))
    assert tables.main(["--eval", str(tmp_path), "--runs", "fusion"]) == 0
    plain = capsys.readouterr().out
    assert "| 50.00 / 71.50 / 50.00 |" in plain and "by weather" not in plain
    assert tables.main(["--eval", str(tmp_path), "--runs", "fusion", "--weather"]) == 0
    assert "| clear (83) | 79.25 | 1.600 |" in capsys.readouterr().out


def test_main_tables_the_lidar_dropout_test_set_from_its_own_files(
    tables: ModuleType, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write(tmp_path / "fusion_mix_coordinate.json", figures(55.5, 1.1, 300))
    write(tmp_path / "fusion_mix_boxwise.json", figures(55.5, 1.1, 300))
    write(tmp_path / "fusion_lidar_dropout_coordinate.json", figures(27.25, 1.3, 300))
    assert tables.main(["--eval", str(tmp_path), "--runs", "fusion"]) == 0
    out = capsys.readouterr().out
    section = out.split("### Test set `test_lidar_dropout`: accuracy")[1].split("###")[0]
    assert "| 50.00 / 27.25 / 50.00 |" in section and "55.50" not in section
    # The mix has a boxwise file and lidar_dropout none: that row is dashes there.
    bounds = out.split("### Test set `test_lidar_dropout`: bounds")[1].split("###")[0]
    assert (
        "| fusion, NMI-weighted: retrained here | boxwise | - | - | - | - / - / - | - |" in bounds
    )
