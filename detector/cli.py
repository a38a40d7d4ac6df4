"""``mcff detector`` subcommands.

``register(subparsers)`` adds the ``detector`` group to the top-level parser
that ``agents/cli.py`` builds; every leaf parser sets ``handler``, a function
``(args) -> int`` returning the exit status: 0 success, 1 failed or not built
yet, 2 bad input (reported before any evaluation starts). ``main`` runs the
group alone, for tests.

``mcff detector eval --data DIR --split test --pred PRED [--json OUT] [--iou 0.7]``
needs only ``DIR/training/label_2`` and ``DIR/ImageSets/<split>.txt`` (and
reads ``DIR/meta/<id>.json`` for the image scale where present). ``PRED``
holds KITTI result files ``<id>.txt``; a listed frame without one counts as
no detections (with one warning). Where ``PRED`` has ``<id>.npz`` bounds
files, MAU, coverage, interval widths and the uncertainty-aware AP3D
(``Car_3d_unc/...``, beside standard AP3D) are reported too.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

_NOT_BUILT = {
    "train": "train the MCFF detector",
    "calibrate": "conformal calibration on held-out frames",
    "predict": "write KITTI result and bounds files",
    "bench": "detector latency and IoU/evaluation benchmarks",
    "plot": "uncertainty-NMI figures from a training log",
}


class InputError(Exception):
    """Bad command-line input, reported with exit status 2."""


def _not_built(name: str) -> int:
    print(f"mcff detector {name}: not implemented yet (issue 4)", file=sys.stderr)
    return 1


def _iou(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number in (0, 1), got {text!r}") from None
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must lie in (0, 1), got {value}")
    return value


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``detector`` command group."""
    group = subparsers.add_parser("detector", help="the MCFF detector's life cycle")
    commands = group.add_subparsers(dest="detector_command", metavar="COMMAND", required=True)
    ev = commands.add_parser(
        "eval",
        help="KITTI AP (2D/BEV/3D, R40/R11) and uncertainty metrics of a prediction folder",
        description=(
            "Needs DIR/training/label_2 and DIR/ImageSets/<split>.txt. PRED holds KITTI result "
            "files <id>.txt (a missing one counts as no detections) and optionally <id>.npz "
            "bounds, which add MAU, coverage, widths and the uncertainty-aware AP3D."
        ),
    )
    ev.add_argument("--data", required=True, type=Path, help="KITTI-layout folder")
    ev.add_argument("--split", default="test", help="split list DIR/ImageSets/<split>.txt")
    ev.add_argument("--pred", required=True, type=Path, help="folder of <id>.txt [+ <id>.npz]")
    ev.add_argument("--json", type=Path, default=None, metavar="OUT", help="write figures here")
    ev.add_argument("--iou", type=_iou, default=0.7, help="IoU threshold (default 0.7)")
    ev.set_defaults(handler=run_eval)
    for name, summary in _NOT_BUILT.items():
        sub = commands.add_parser(name, help=f"{summary} (not built yet)")
        sub.set_defaults(handler=lambda args, name=name: _not_built(name))


def _check_eval_input(data: Path, split: str, pred: Path) -> tuple[list[str], int, bool]:
    """Frame ids, count of frames without a result file, whether bounds files exist."""
    from detector import kitti_io

    label_dir = data / "training" / "label_2"
    split_file = data / "ImageSets" / f"{split}.txt"
    if not data.is_dir():
        raise InputError(f"--data {data}: no such folder")
    if not label_dir.is_dir():
        raise InputError(f"--data {data}: no label folder {label_dir}")
    if not split_file.is_file():
        raise InputError(f"--split {split}: no split list {split_file}")
    if not pred.is_dir():
        raise InputError(f"--pred {pred}: no such folder")
    frame_ids = kitti_io.read_split(data, split)
    if not frame_ids:
        raise InputError(f"--split {split}: {split_file} lists no frames")
    no_label = [i for i in frame_ids if not kitti_io.label_path(data, i).is_file()]
    if no_label:
        raise InputError(
            f"{len(no_label)} frames in {split_file} have no label file in {label_dir} "
            f"(first: {', '.join(no_label[:5])})"
        )
    has_txt = [(pred / f"{i}.txt").is_file() for i in frame_ids]
    has_npz = [(pred / f"{i}.npz").is_file() for i in frame_ids]
    lacking = [i for i, t, b in zip(frame_ids, has_txt, has_npz, strict=True) if t and not b]
    if any(has_npz) and lacking:
        raise InputError(
            f"--pred {pred}: some result files have bounds (.npz) and {len(lacking)} do not "
            f"(first: {', '.join(lacking[:5])}); give all or none"
        )
    return frame_ids, has_txt.count(False), any(has_npz)


def _finite_or_none(values: dict[str, float]) -> dict[str, float | None]:
    # JSON has no NaN: an undefined figure (e.g. coverage with no match) is null.
    return {k: (v if math.isfinite(v) else None) for k, v in values.items()}


def run_eval(args: argparse.Namespace) -> int:
    """Handler of ``mcff detector eval``."""
    import numpy as np

    from detector import kitti_io
    from detector.kitti_eval import EvalConfig, evaluate, load_split
    from detector.uncertainty import evaluate_with_uncertainty

    # --- check the input ------------------------------------------------------
    try:
        frame_ids, missing, with_bounds = _check_eval_input(args.data, args.split, args.pred)
    except InputError as exc:
        print(f"mcff detector eval: error: {exc}", file=sys.stderr)
        return 2
    if missing:
        print(
            f"mcff detector eval: warning: {missing} of {len(frame_ids)} frames have no result "
            f"file in {args.pred}; counted as no detections",
            file=sys.stderr,
        )
    config = EvalConfig(iou_threshold=args.iou)

    # --- read ---------------------------------------------------------------------
    try:
        loaded = load_split(args.data, args.pred, args.split)
        lower, upper = [], []
        if with_bounds:
            for frame_id, dt in zip(loaded.frame_ids, loaded.dt, strict=True):
                path = args.pred / f"{frame_id}.npz"
                if not path.is_file():
                    # Only frames without a result file get here (checked above).
                    lower.append(np.zeros((0, 8, 3)))
                    upper.append(np.zeros((0, 8, 3)))
                    continue
                bounds = kitti_io.read_bounds(path)
                if len(bounds) != len(dt):
                    raise ValueError(f"{path}: {len(bounds)} bounds rows but {len(dt)} result rows")
                lower.append(bounds.lower)
                upper.append(bounds.upper)
    except (OSError, ValueError) as exc:
        print(f"mcff detector eval: error: {exc}", file=sys.stderr)
        return 2

    # --- evaluate -----------------------------------------------------------------
    figures: dict[str, object] = {}
    if with_bounds:
        result, unc = evaluate_with_uncertainty(
            loaded.gt, loaded.dt, lower, upper, image_scale=loaded.image_scale, config=config
        )
    else:
        result = evaluate(loaded.gt, loaded.dt, image_scale=loaded.image_scale, config=config)
    figures.update(result.to_dict())
    print(f"{len(frame_ids)} frames of split {args.split!r} in {args.data}")
    print(result.table())
    if with_bounds:
        print(unc.table())
        figures.update(_finite_or_none(unc.to_dict()))

    # --- save ---------------------------------------------------------------------
    if args.json is not None:
        payload = {
            **figures,
            "num_frames": len(frame_ids),
            "iou_threshold": args.iou,
            "split": args.split,
            "missing_predictions": missing,
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(payload, indent=1, sort_keys=True) + "\n")
        print(f"wrote {args.json}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``detector`` group alone: ``main(["detector", "eval", ...])``."""
    parser = argparse.ArgumentParser(prog="mcff")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    register(subparsers)
    args = parser.parse_args(argv)
    return int(args.handler(args))


if __name__ == "__main__":
    raise SystemExit(main())
