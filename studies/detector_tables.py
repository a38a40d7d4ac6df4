"""Markdown tables of docs/detector.md from the JSON that studies/detector_study.sh writes.

    python studies/detector_tables.py --eval eval [--runs fusion,lidar,camera,fixednmi]
        [--seeds 0,1,2] [--weather]

Reads ``EVAL/<run>_<test>_<calibration>.json`` (``mcff detector eval``; tests
``clear``, ``mix`` and ``lidar_dropout``) and
``EVAL/<run>_fig2.json`` (``mcff detector plot``); a missing file is a row of
dashes, never a number from elsewhere. With ``--seeds``, a last table puts
the training seeds of each run side by side (``SEED=S studies/detector_study.sh``
names seed S's files ``<run>_s<S>_...``; seed 0's carry no suffix). With
``--weather``, a table of the mix test set by the weather each frame drew, from
``EVAL/weather/<run>_mix_<preset>.json`` (``mcff detector eval --weather``).
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path
from typing import Any

from mcff_gym.sensing.degradation import WEATHER_PRESETS

DIFFICULTIES = ("easy", "moderate", "hard")
# The test sets of studies/detector_study.sh (data/test_<name>).
TESTS = ("clear", "mix", "lidar_dropout")
RUN_NAMES = {
    "shipped": "fusion, NMI-weighted: the shipped checkpoint",
    "fusion": "fusion, NMI-weighted: retrained here",
    "fixednmi": "fusion, NMI fixed at 0.5",
    "lidar": "LiDAR only",
    "camera": "camera only",
}


def load(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.is_file() else None


def ap(figures: dict[str, Any] | None, metric: str, recall: str = "R40") -> str:
    """``easy / moderate / hard`` AP of one metric, or dashes without the file."""
    if figures is None:
        return "- / - / -"
    return " / ".join(f"{figures[f'Car_{metric}/{d}_{recall}']:.2f}" for d in DIFFICULTIES)


def table(header: list[str], rows: list[list[str]]) -> str:
    """A markdown table."""
    lines = ["| " + " | ".join(cells) + " |" for cells in (header, *rows)]
    lines.insert(1, "|" + "---|" * len(header))
    return "\n".join(lines)


def number(figures: dict[str, Any] | None, key: str, fmt: str = ".3f") -> str:
    if figures is None or figures.get(key) is None:
        return "-"
    return format(figures[key], fmt)


def accuracy_table(eval_dir: Path, runs: list[str], test: str) -> str:
    header = ["model", "AP3D R40 e / m / h", "AP_BEV R40", "AP2D R40", "AP3D R11"]
    header.append("AP3D with bounds (R40)")
    rows = []
    for run in runs:
        f = load(eval_dir / f"{run}_{test}_coordinate.json")
        rows.append(
            [RUN_NAMES.get(run, run), ap(f, "3d"), ap(f, "bev"), ap(f, "2d")]
            + [ap(f, "3d", "R11"), ap(f, "3d_unc")]
        )
    return table(header, rows)


def uncertainty_table(eval_dir: Path, runs: list[str], test: str) -> str:
    header = ["model", "calibration", "MAU (m)", "coverage per coordinate", "box-wise"]
    header += ["widths x / y / z (m)", "matched"]
    rows = []
    for run in runs:
        for cal in ("coordinate", "boxwise", "mondrian"):
            f = load(eval_dir / f"{run}_{test}_{cal}.json")
            widths = " / ".join(number(f, f"width_{a}_m", ".2f") for a in "xyz")
            rows.append(
                [RUN_NAMES.get(run, run), cal, number(f, "MAU"), number(f, "coverage_coordinate")]
                + [number(f, "coverage_box"), widths, number(f, "num_matched", ".0f")]
            )
    return table(header, rows)


def fig2_table(eval_dir: Path, runs: list[str]) -> str:
    rows = []
    for run in runs:
        f = load(eval_dir / f"{run}_fig2.json")
        rows.append([RUN_NAMES.get(run, run), number(f, "pearson_r"), number(f, "epochs", ".0f")])
    return table(["model", "Pearson r (per-epoch U, NMI)", "epochs"], rows)


def weather_table(eval_dir: Path, runs: list[str]) -> str:
    """Per preset of the mix test set: each run's moderate AP3D (R40), then each run's MAU."""
    names = [RUN_NAMES.get(run, run) for run in runs]
    header = ["weather (frames)", *(f"AP3D moderate, {n}" for n in names)]
    header += [f"MAU (m), {n}" for n in names]
    rows = []
    for preset in WEATHER_PRESETS:
        found = [load(eval_dir / "weather" / f"{run}_mix_{preset}.json") for run in runs]
        frames = {f["num_frames"] for f in found if f is not None}
        if len(frames) > 1:
            raise ValueError(f"the runs' {preset} files count different frames: {sorted(frames)}")
        label = f"{preset} ({frames.pop()})" if frames else preset
        rows.append(
            [label, *(number(f, "Car_3d/moderate_R40", ".2f") for f in found)]
            + [number(f, "MAU") for f in found]
        )
    return table(header, rows)


def seeded(run: str, seed: int) -> str:
    """The file stem of one training seed of a run (seed 0 has no suffix)."""
    return run if seed == 0 else f"{run}_s{seed}"


def spread(values: list[float], fmt: str) -> str:
    """``v1 / v2 / v3 (mean +- sd)`` of the values found; dashes for the missing."""
    shown = " / ".join(format(v, fmt) for v in values) or "-"
    if len(values) < 2:
        return shown
    return f"{shown} (mean {statistics.mean(values):{fmt}} +- {statistics.stdev(values):{fmt}})"


def seeds_table(eval_dir: Path, runs: list[str], seeds: list[int], test: str) -> str:
    """Per run, its seeds' moderate AP3D, MAU and coverages side by side."""
    header = [
        "model",
        "seeds found",
        "moderate AP3D R40",
        "MAU (m), coordinate",
        "coverage per coordinate",
        "box-wise coverage, boxwise",
    ]
    rows = []
    for run in runs:
        found, ap3d, mau, cover, boxwise = [], [], [], [], []
        for seed in seeds:
            f = load(eval_dir / f"{seeded(run, seed)}_{test}_coordinate.json")
            b = load(eval_dir / f"{seeded(run, seed)}_{test}_boxwise.json")
            if f is None or b is None:
                continue
            found.append(str(seed))
            ap3d.append(f["Car_3d/moderate_R40"])
            mau.append(f["MAU"])
            cover.append(f["coverage_coordinate"])
            boxwise.append(b["coverage_box"])
        rows.append(
            [RUN_NAMES.get(run, run), ",".join(found) or "-", spread(ap3d, ".2f")]
            + [spread(mau, ".3f"), spread(cover, ".3f"), spread(boxwise, ".3f")]
        )
    return table(header, rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--eval", type=Path, required=True, help="folder of the study's JSON")
    parser.add_argument(
        "--runs", default="shipped,fusion,lidar,camera,fixednmi", help="comma-separated"
    )
    parser.add_argument("--seeds", default="", help="training seeds to compare, e.g. 0,1,2")
    parser.add_argument(
        "--weather", action="store_true", help="also the mix test set by weather (EVAL/weather/)"
    )
    args = parser.parse_args(argv)
    if not args.eval.is_dir():
        parser.error(f"--eval {args.eval} is not a folder")
    runs = [r for r in args.runs.split(",") if r]
    try:
        seeds = [int(x) for x in args.seeds.split(",") if x]
    except ValueError:
        parser.error(f"--seeds must be comma-separated integers, got {args.seeds!r}")
    for test in TESTS:
        print(f"### Test set `test_{test}`: accuracy (coordinate calibration)\n")
        print(accuracy_table(args.eval, runs, test) + "\n")
        print(f"### Test set `test_{test}`: bounds\n")
        print(uncertainty_table(args.eval, runs, test) + "\n")
    print("### Fig. 2\n")
    print(fig2_table(args.eval, runs))
    if seeds:
        trained = [r for r in runs if r != "shipped"]
        for test in TESTS:
            print(f"\n### Test set `test_{test}`: training seeds {args.seeds}\n")
            print(seeds_table(args.eval, trained, seeds, test))
    if args.weather:
        print("\n### Test set `test_mix` by weather (coordinate calibration)\n")
        print(weather_table(args.eval, runs))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
