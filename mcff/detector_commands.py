"""``mcff detector`` subcommands.

``register(subparsers)`` adds the ``detector`` group to the top-level parser
that ``agents/cli.py`` builds; every leaf parser sets ``handler``, a function
``(args) -> int`` returning the exit status: 0 success, 1 failed or not built
yet, 2 bad input (reported before any evaluation starts). ``main`` runs the
group alone, for tests.

``mcff detector train --data DIR --out CKPT [--epochs E] [--seed S] [--modalities M]
[--fixed-nmi X] [--batch-size B] [--proposal-epochs P] [--proposal-stride 4|8] [--resume]``,
``mcff detector calibrate --data DIR --checkpoint CKPT [--split calib] [--alpha 0.1]
[--match centre|iou] [--no-clear-range] [--clear-range-bounds coordinate|boxwise|...]
[--clear-range-mondrian range|condition] [--clear-range-bins N]
[--out CKPT2] [--lidar-set FIELD=VALUE]``,
``mcff detector predict --data DIR --split test --checkpoint CKPT|default
[--calibration coordinate|boxwise|normalized|...|none]
[--proposals merged|rgb|lidar|oracle] --out PRED [--overwrite] [--lidar-set FIELD=VALUE]``,
``mcff detector bench --checkpoint CKPT|default [--data DIR]``
and ``mcff detector plot --log CSV --out PNG``: each checks its input (folders, split
lists, the checkpoint, which must load) and exits 2 on bad input before any work;
each takes ``--json OUT``. The logic lives in ``detector.training.train``,
``detector.conformal.calibrate``, ``detector.detect``, ``detector.bench`` and
``detector.training.training_log``.

``mcff detector eval --data DIR --split test --pred PRED [--json OUT] [--iou 0.7]
[--weather PRESET] [--alpha 0.1]`` needs only ``DIR/training/label_2`` and
``DIR/ImageSets/<split>.txt`` (and reads ``DIR/meta/<id>.json`` for the image
scale where present). ``PRED`` holds KITTI result files ``<id>.txt``; a listed
frame without one counts as no detections (with one warning). Where ``PRED`` has ``<id>.npz`` bounds
files, MAU, coverage, interval widths and the uncertainty-aware AP3D
(``Car_3d_unc/...``, beside standard AP3D) are reported too. The headline
coverage (``coverage_coordinate``, ``coverage_box``) is over every detection
matched to a car by the honest centre rule (bird's-eye centre distance < 2 m,
greedy by score); the coverage over the detections matched at 3D IoU >=
``--iou`` is reported beside it as ``*_iou_conditional`` (conditional on a
good box), with the coverage by IoU bucket, the mean interval score at
``--alpha`` and the detected share of the visible (moderate) cars.
Where the prediction files hold
a clear range (``clear_range_m``, ``corridor_edges_m``), so is the
object-level table (docs/design.md §5): of the visible (moderate) cars, the
share accounted for (held by a centre-matched detection with all 8 corners
inside its bounds, or beyond its corridor's clear range), detected, held, and
the median clear range of the ego's corridor (``object_level`` in the JSON).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from detector.boxes.nms import PROPOSAL_BOX_NMS_IOU
from detector.conformal.calibrators import CALIBRATION_KINDS
from detector.errors import DataError
from mcff.arguments import (
    box_nms_iou,
    check_writable,
    float_list,
    key_value,
    non_negative_int,
    positive_int,
    positive_int_list,
    probability,
    unit_interval,
    usage_error,
)


class InputError(DataError):
    """Bad command-line input, reported with exit status 2."""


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
    ev.add_argument(
        "--iou",
        type=_iou,
        default=0.7,
        help="IoU threshold of AP and of the conditional coverage (default 0.7)",
    )
    ev.add_argument(
        "--alpha",
        type=_iou,
        default=0.1,
        help="nominal miscoverage of the interval score (default 0.1)",
    )
    ev.add_argument(
        "--weather",
        default=None,
        metavar="PRESET",
        help="only the split's frames of this weather (meta/<id>.json), e.g. lidar_dropout",
    )
    ev.set_defaults(handler=run_eval)
    _register_lifecycle(commands)


def _check_eval_input(
    data: Path, split: str, pred: Path, weather: str | None = None
) -> tuple[list[str], int, bool]:
    """Frame ids (of ``weather`` only, if given), count of frames without a result
    file, whether bounds files exist."""
    from detector.io import kitti as kitti_io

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
    if weather is not None:
        frame_ids = _frames_of_weather(data, split, frame_ids, weather)
    has_txt = [(pred / f"{i}.txt").is_file() for i in frame_ids]
    has_npz = [(pred / f"{i}.npz").is_file() for i in frame_ids]
    lacking = [i for i, t, b in zip(frame_ids, has_txt, has_npz, strict=True) if t and not b]
    if any(has_npz) and lacking:
        raise InputError(
            f"--pred {pred}: some result files have bounds (.npz) and {len(lacking)} do not "
            f"(first: {', '.join(lacking[:5])}); give all or none"
        )
    return frame_ids, has_txt.count(False), any(has_npz)


def _frames_of_weather(data: Path, split: str, frame_ids: list[str], weather: str) -> list[str]:
    from detector.io import kitti as kitti_io

    no_meta = [i for i in frame_ids if not kitti_io.meta_path(data, i).is_file()]
    if no_meta:
        raise InputError(
            f"--weather {weather}: {len(no_meta)} frames of split {split} have no meta file "
            f"to read their weather from (first: {', '.join(no_meta[:5])})"
        )
    drawn = {i: kitti_io.read_meta(kitti_io.meta_path(data, i)).weather for i in frame_ids}
    kept = [i for i in frame_ids if drawn[i] == weather]
    if not kept:
        raise InputError(
            f"--weather {weather}: no frame of split {split} has it; "
            f"the split has {', '.join(sorted(set(drawn.values())))}"
        )
    return kept


def _finite_or_none(values: dict[str, float]) -> dict[str, float | None]:
    # JSON has no NaN: an undefined figure (e.g. coverage with no match) is null.
    return {k: (v if math.isfinite(v) else None) for k, v in values.items()}


def run_eval(args: argparse.Namespace) -> int:
    """Handler of ``mcff detector eval``."""
    from detector.io import kitti as kitti_io
    from detector.metrics.kitti_eval import EvalConfig, evaluate, load_split
    from detector.metrics.uncertainty import evaluate_with_uncertainty

    # --- check the input ------------------------------------------------------
    try:
        frame_ids, missing, with_bounds = _check_eval_input(
            args.data, args.split, args.pred, args.weather
        )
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
        loaded = load_split(args.data, args.pred, args.split, frame_ids=frame_ids)
        if with_bounds:
            lower, upper = kitti_io.read_split_bounds(args.pred, loaded.frame_ids, loaded.dt)
    except (OSError, ValueError) as exc:
        print(f"mcff detector eval: error: {exc}", file=sys.stderr)
        return 2

    try:
        object_level = _read_object_level(args.pred, loaded)
    except DataError as exc:
        print(f"mcff detector eval: error: {exc}", file=sys.stderr)
        return 2

    # --- evaluate -----------------------------------------------------------------
    figures: dict[str, object] = {}
    if with_bounds:
        result, unc = evaluate_with_uncertainty(
            loaded.gt,
            loaded.dt,
            lower,
            upper,
            image_scale=loaded.image_scale,
            config=config,
            match="centre",
            alpha=args.alpha,
        )
    else:
        result = evaluate(loaded.gt, loaded.dt, image_scale=loaded.image_scale, config=config)
    figures.update(result.to_dict())
    only = "" if args.weather is None else f" (weather {args.weather} only)"
    print(f"{len(frame_ids)} frames of split {args.split!r} in {args.data}{only}")
    print(result.table())
    if with_bounds:
        print(unc.table())
        figures.update(_finite_or_none(unc.to_dict()))
    if object_level is not None:
        print(_object_level_table(object_level))
        figures["object_level"] = _object_level_figures(object_level)

    # --- save ---------------------------------------------------------------------
    if args.json is not None:
        payload = {
            **figures,
            "num_frames": len(frame_ids),
            "iou_threshold": args.iou,
            "split": args.split,
            "weather": args.weather,
            "missing_predictions": missing,
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(payload, indent=1, sort_keys=True) + "\n")
        print(f"wrote {args.json}")
    return 0


def _read_object_level(pred: Path, loaded: Any) -> Any:
    """The object-level figures (``ObjectLevel``) of a prediction folder, or None
    when none of its ``.npz`` files holds a clear range.

    A listed frame without any prediction file counts with a clear range of 0
    (nothing certified) and no detections. Raises DataError naming the file
    for a bad or missing field, a file without a clear range among files with
    one, corridor edges that differ between files, or rows that do not match
    the result file.
    """
    import numpy as np

    from detector.conformal.clear_range import evaluate_accounted, frame_cars
    from detector.io import kitti as kitti_io

    paths = [pred / f"{i}.npz" for i in loaded.frame_ids]
    fields = [kitti_io.read_clear_range(p) if p.is_file() else None for p in paths]
    with_range = [f for f in fields if f is not None]
    if not with_range:
        return None
    first = next(p for p, f in zip(paths, fields, strict=True) if f is not None)
    edges = with_range[0].corridor_edges_m
    frames, ranges = [], []
    for path, field_, gt, dt, scale in zip(
        paths, fields, loaded.gt, loaded.dt, loaded.image_scale, strict=True
    ):
        if field_ is None and path.is_file():
            raise DataError(f"{path}: no clear range, but other files of {pred} have one")
        if field_ is not None and not np.array_equal(field_.corridor_edges_m, edges):
            raise DataError(
                f"{path}: corridor_edges_m {field_.corridor_edges_m.tolist()} differ from "
                f"{edges.tolist()} of {first}"
            )
        if path.is_file():
            try:
                bounds = kitti_io.read_bounds(path)
            except (OSError, ValueError) as exc:
                raise DataError(f"{path}: cannot read the bounds: {exc}") from None
        else:
            bounds = kitti_io.PredictionBounds(
                *(np.zeros((0, 8, 3)),) * 3, np.zeros(0), np.zeros(0)
            )
        if len(bounds) != len(dt):
            raise DataError(f"{path}: {len(bounds)} bounds rows but {len(dt)} result rows")
        score = dt.score if dt.score is not None else np.zeros(len(dt))
        frames.append(
            frame_cars(gt, float(scale), bounds.corners, bounds.lower, bounds.upper, score)
        )
        ranges.append(np.zeros(len(edges) - 1) if field_ is None else field_.clear_range_m)
    return evaluate_accounted(frames, np.stack(ranges), tuple(edges))


def _object_level_figures(level: Any) -> dict[str, Any]:
    """The object-level figures for the JSON (``object_level``)."""
    out: dict[str, Any] = _finite_or_none(level.share.summary.to_dict())
    out["clear_event_rate"] = [float(v) for v in level.clear_events.mean(axis=0)]
    return out


def _object_level_table(level: Any) -> str:
    """The object-level figures in a few lines."""
    summary = level.share.summary
    rates = ", ".join(f"{v:.3f}" for v in level.clear_events.mean(axis=0))
    return (
        f"object level: {summary.n_cars} visible (moderate) cars in {summary.n_frames} frames\n"
        f"  accounted {summary.accounted_share:.3f}  (held {summary.held_share:.3f} + beyond "
        f"their corridor's clear range {summary.beyond_share:.3f})\n"
        f"  detected {summary.detected_share:.3f}\n"
        f"  median clear range of the ego corridor ({summary.ego_corridor}) "
        f"{summary.median_ego_range_m:.1f} m\n"
        f"  frames whose corridor has no un-held car inside its clear range (the certified "
        f"event, per corridor): {rates}"
    )


# --------------------------------------------------------------------------- #
# train / calibrate / predict / bench / plot
# --------------------------------------------------------------------------- #


def _edges(text: str) -> tuple[float, ...]:
    values = float_list(text)
    if any(not 0.0 < v < 1.0 for v in values) or any(
        b <= a for a, b in zip(values, values[1:], strict=False)
    ):
        raise argparse.ArgumentTypeError(
            f"must be strictly increasing numbers in (0, 1), got {text!r}"
        )
    return values


def _add_json(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", type=Path, default=None, metavar="OUT", help="write figures here")


def _add_proposal_box_nms(parser: argparse.ArgumentParser) -> None:
    default = PROPOSAL_BOX_NMS_IOU
    parser.add_argument(
        "--proposal-box-nms-iou",
        type=box_nms_iou,
        default=default,
        metavar="IOU|peaks",
        help="how the RGB heatmap becomes proposals: greedy 2D NMS of every cell's box at "
        f"this IoU (default {default}), or 'peaks', its 3 x 3 maxima (checkpoints "
        "calibrated before 2026-12-24's third round); calibrate and predict alike",
    )


def _add_lidar_set(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--lidar-set",
        type=key_value,
        action="append",
        metavar="FIELD=VALUE",
        help="replace a field of the checkpoint's LiDAR stage (LidarProposalConfig), e.g. "
        "near_clutter_points_1m=0 to run it without the near-clutter test; repeatable",
    )


def _lidar_overrides(pairs: list[tuple[str, Any]] | None) -> dict[str, Any]:
    pairs = pairs or []
    names = [name for name, _ in pairs]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise InputError(f"--lidar-set {', '.join(twice)} given more than once")
    return dict(pairs)


def _add_progress(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


# Spelled out rather than imported from detector.detect / detector.model, so that
# building the parser does not load torch (`mcff --help` stays fast); a test checks
# them. The calibration kinds come from their light home.
PROPOSAL_SOURCES = ("merged", "rgb", "lidar", "oracle")
MODALITIES = ("fusion", "camera", "lidar")


def _register_lifecycle(commands: argparse._SubParsersAction) -> None:
    tr = commands.add_parser(
        "train",
        help="train the MCFF detector (proposal net + fusion network) on a sandbox folder",
        description="Needs DIR/training and DIR/ImageSets/train.txt. Writes CKPT, its CSV and "
        "TensorBoard logs beside it; --resume continues CKPT from its last epoch.",
    )
    tr.add_argument("--data", required=True, type=Path, help="KITTI-layout folder")
    tr.add_argument("--out", required=True, type=Path, metavar="CKPT", help="checkpoint to write")
    tr.add_argument("--epochs", type=positive_int, default=None, help="fusion-network epochs")
    tr.add_argument("--seed", type=non_negative_int, default=None, help="training seed")
    tr.add_argument("--modalities", choices=MODALITIES, default=None, help="ablation branches")
    tr.add_argument(
        "--fixed-nmi",
        type=unit_interval,
        default=None,
        metavar="X",
        help="hold the loss's NMI at X (the fixed-balance ablation)",
    )
    tr.add_argument("--batch-size", type=positive_int, default=None, help="RoIs per step")
    tr.add_argument(
        "--proposal-epochs", type=non_negative_int, default=None, help="proposal-net epochs"
    )
    tr.add_argument(
        "--proposal-stride",
        type=int,
        choices=(4, 8),
        default=None,
        help="output stride of the RGB proposal net's heatmap, pixels (ProposalNetConfig.stride)",
    )
    tr.add_argument(
        "--set",
        type=key_value,
        action="append",
        metavar="FIELD=VALUE",
        help="any TrainConfig field by dotted path, VALUE as JSON, applied after the flags above "
        "(e.g. model.camera.crop_size_px=32, proposal_net.widths=[8,16,24,32]); repeatable",
    )
    tr.add_argument("--resume", action="store_true", help="continue CKPT")
    tr.add_argument(
        "--overwrite", action="store_true", help="replace an existing CKPT (without --resume)"
    )
    _add_progress(tr)
    _add_json(tr)
    tr.set_defaults(handler=run_train)

    ca = commands.add_parser(
        "calibrate",
        help="fit the conformal calibrators on held-out frames and store them in the checkpoint",
        description="Runs the detector uncalibrated on DIR/ImageSets/<split>.txt, matches its "
        "detections to ground-truth cars (--match centre: nearest car with bird's-eye centre "
        "distance < 2 m, greedy by score; --match iou: 3D IoU >= --match-iou) and fits the "
        "coordinate, boxwise, normalized, normalized_coordinate and mondrian calibrators; "
        "writes CKPT in place unless --out is given.",
    )
    ca.add_argument("--data", required=True, type=Path, help="KITTI-layout folder")
    ca.add_argument("--checkpoint", required=True, help="CKPT or 'default'")
    ca.add_argument("--split", default="calib", help="split list (default calib)")
    ca.add_argument("--alpha", type=probability, default=0.1, help="miscoverage (default 0.1)")
    ca.add_argument("--out", type=Path, default=None, metavar="CKPT2", help="write here instead")
    ca.add_argument(
        "--match",
        choices=("centre", "iou"),
        default="centre",
        help="matching rule of the calibration objects: centre (default; never looks at how "
        "well the box fits) or iou (the former rule, at --match-iou: only good boxes)",
    )
    ca.add_argument(
        "--match-iou",
        type=unit_interval,
        default=0.7,
        help="with --match iou: the 3D IoU a detection needs to count (default 0.7)",
    )
    ca.add_argument(
        "--proposals",
        choices=PROPOSAL_SOURCES,
        default="merged",
        help="proposal source (use the test-time one)",
    )
    _add_proposal_box_nms(ca)
    ca.add_argument(
        "--nmi-edges",
        type=_edges,
        default=None,
        metavar="E1,E2,..",
        help="interior NMI bin edges of the mondrian calibrator (default 0.25,0.5,0.75)",
    )
    ca.add_argument(
        "--nmi-bins",
        type=positive_int,
        default=None,
        metavar="N",
        help="instead of --nmi-edges: N equal-count NMI bins, from the matched detections "
        "of --nmi-bins-split (not the calibration split)",
    )
    ca.add_argument(
        "--nmi-bins-split",
        default="train",
        help="split whose detections place the --nmi-bins edges (default train)",
    )
    ca.add_argument(
        "--clear-range",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also fit the certified clear range per corridor, with the score threshold it "
        "needs, at level --alpha (default on)",
    )
    ca.add_argument(
        "--clear-range-bounds",
        choices=CALIBRATION_KINDS[:-1],
        default="boxwise",
        help="bounds whose containment of a car's 8 corners makes it held; the clear range "
        "applies only when predicting with this --calibration (default boxwise, predict's)",
    )
    ca.add_argument(
        "--clear-range-mondrian",
        choices=("range", "condition"),
        default=None,
        help="what the clear range's Mondrian bins split: each corridor's nominal range, or "
        "groups of frames by their condition features (default: ClearRangeConfig's)",
    )
    ca.add_argument(
        "--clear-range-bins",
        type=int,
        default=None,
        metavar="N",
        help="Mondrian bins (or condition groups) of the clear range, >= 1 "
        "(default: ClearRangeConfig's)",
    )
    ca.add_argument(
        "--clear-range-detected-share",
        type=float,
        default=None,
        metavar="SHARE",
        help="the share of visible cars the score threshold keeps detected (conformal risk "
        "control), in (0, 1) (default: ClearRangeConfig's 0.93)",
    )
    _add_lidar_set(ca)
    _add_progress(ca)
    _add_json(ca)
    ca.set_defaults(handler=run_calibrate)

    pr = commands.add_parser(
        "predict",
        help="write KITTI result files and bounds (.npz) for every frame of a split",
        description="PRED/<id>.txt in KITTI's result format and PRED/<id>.npz with corners, "
        "lower, upper (K x 8 x 3), nmi and mau (K), for every frame of the split.",
    )
    pr.add_argument("--data", required=True, type=Path, help="KITTI-layout folder")
    pr.add_argument("--split", default="test", help="split list (default test)")
    pr.add_argument("--checkpoint", default="default", help="CKPT or 'default'")
    pr.add_argument(
        "--calibration",
        choices=CALIBRATION_KINDS,
        default="boxwise",
        help="bounds to write (default boxwise: all 8 corners at once, what the clear range uses)",
    )
    pr.add_argument("--proposals", choices=PROPOSAL_SOURCES, default="merged")
    _add_proposal_box_nms(pr)
    pr.add_argument("--out", required=True, type=Path, metavar="PRED", help="prediction folder")
    pr.add_argument("--overwrite", action="store_true", help="allow a non-empty PRED")
    _add_lidar_set(pr)
    _add_progress(pr)
    _add_json(pr)
    pr.set_defaults(handler=run_predict)

    be = commands.add_parser(
        "bench",
        help="detector latency per frame and stage for K objects on 1 and 2 threads",
        description="Median and p90 ms per stage (proposals, lidar proposals, roi build, "
        "network, nms, calibration, total). Without --data, synthetic frames are used.",
    )
    be.add_argument("--checkpoint", default="default", help="CKPT or 'default'")
    be.add_argument("--data", type=Path, default=None, help="KITTI-layout folder (optional)")
    be.add_argument("--split", default="test", help="split list of --data (default test)")
    be.add_argument(
        "--calibration",
        choices=(*CALIBRATION_KINDS, "auto"),
        default="auto",
        help="calibrator to time (auto: coordinate if stored, else none)",
    )
    be.add_argument("--objects", type=positive_int_list, default=(1, 5, 10), metavar="K1,K2,..")
    be.add_argument("--threads", type=positive_int_list, default=(1, 2), metavar="T1,T2,..")
    be.add_argument("--repeats", type=positive_int, default=20, help="timed passes per frame")
    be.add_argument("--warmup", type=non_negative_int, default=3, help="untimed passes")
    be.add_argument("--frames", type=positive_int, default=5, help="frames to time on")
    be.add_argument("--seed", type=non_negative_int, default=0)
    be.add_argument(
        "--eager",
        action="store_true",
        help="time the eager networks, not their frozen graphs (DetectorConfig.frozen_graphs)",
    )
    _add_json(be)
    be.set_defaults(handler=run_bench)

    pl = commands.add_parser(
        "plot",
        help="the paper's Fig. 2 (mean uncertainty and NMI per epoch) from a training log",
    )
    pl.add_argument(
        "--log",
        required=True,
        type=Path,
        metavar="CSV|CKPT",
        help="training log CSV, or a checkpoint (.pt or 'default') whose stored history to plot",
    )
    pl.add_argument("--out", required=True, type=Path, metavar="PNG", help="figure to write")
    _add_json(pl)
    pl.set_defaults(handler=run_plot)


def _write_json(path: Path | None, payload: dict[str, object]) -> None:
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=1, sort_keys=True, default=str) + "\n")
    print(f"wrote {path}")


def _check_split(data: Path, split: str, need_labels: bool) -> list[str]:
    """Frame ids of ``DIR/ImageSets/<split>.txt``; InputError when anything is missing."""
    from detector.io import kitti as kitti_io

    if not data.is_dir():
        raise InputError(f"--data {data}: no such folder")
    if not (data / "training").is_dir():
        raise InputError(f"--data {data}: no training/ folder (not a KITTI layout)")
    split_file = data / "ImageSets" / f"{split}.txt"
    if not split_file.is_file():
        raise InputError(f"--split {split}: no split list {split_file}")
    ids = kitti_io.read_split(data, split)
    if not ids:
        raise InputError(f"--split {split}: {split_file} lists no frames")
    for frame_id in ids:
        paths = kitti_io.frame_paths(data, frame_id)
        needed = [paths.image, paths.velodyne, paths.calib] + ([paths.label] if need_labels else [])
        absent = [p for p in needed if not p.is_file()]
        if absent:
            raise InputError(f"frame {frame_id} of {split_file}: missing {absent[0]}")
    return ids


def _finite_json(value: float) -> float | None:
    return value if math.isfinite(value) else None


def run_train(args: argparse.Namespace) -> int:
    """Handler of ``mcff detector train``.

    A fresh run starts from ``TrainConfig()`` with the flags applied and
    replaces an existing ``--out``. ``--resume`` continues ``--out`` with the
    configuration stored in it (only ``--epochs`` may change), or starts
    afresh when the file does not exist yet.
    """
    import dataclasses

    from detector.io.checkpoint import (
        CheckpointError,
        config_from_dict,
        config_with,
        load_checkpoint,
    )

    try:
        from detector.training.train import TrainConfig, check_data_dir, check_out_path, train
    except ImportError as exc:
        return usage_error("detector train", f"training is not available: {exc}", status=1)

    # --- check the input and build the configuration ------------------------------
    try:
        check_data_dir(args.data)
        check_out_path(args.out)
        check_writable(args.out, "--out")
        if args.json is not None:
            check_writable(args.json, "--json")
        if args.out.exists() and not args.resume and not args.overwrite:
            raise InputError(
                f"--out {args.out} already holds a checkpoint: pass --resume to continue it "
                "or --overwrite to replace it"
            )
        config = TrainConfig()
        if args.resume and args.out.is_file():
            saved = load_checkpoint(args.out)
            config = config_from_dict(TrainConfig, saved["configs"]["train"])
        changes: dict[str, Any] = {}
        for name in ("epochs", "seed", "batch_size", "proposal_epochs"):
            if getattr(args, name) is not None:
                changes[name] = getattr(args, name)
        if args.modalities is not None:
            changes["model"] = dataclasses.replace(config.model, modalities=args.modalities)
        if args.fixed_nmi is not None:
            changes["loss"] = dataclasses.replace(config.loss, nmi_override=args.fixed_nmi)
        if args.proposal_stride is not None:
            changes["proposal_net"] = dataclasses.replace(
                config.proposal_net, stride=args.proposal_stride
            )
        config = dataclasses.replace(config, **changes)
        if args.set:
            keys = [key for key, _ in args.set]
            twice = sorted({key for key in keys if keys.count(key) > 1})
            if twice:
                raise ValueError(f"--set {', '.join(twice)} given more than once")
            config = config_with(config, dict(args.set))
    except (CheckpointError, KeyError) as exc:
        return usage_error("detector train", f"--resume {args.out}: {exc}")
    except ValueError as exc:
        return usage_error("detector train", exc)

    # --- train ------------------------------------------------------------------
    try:
        summary = train(
            args.data,
            args.out,
            config,
            resume=args.resume,
            progress=not args.no_progress,
            overwrite=args.overwrite,
        )
    except ValueError as exc:  # e.g. a resumed run whose configuration differs
        return usage_error("detector train", exc)
    print(
        f"trained {summary.epochs_run} epochs in {summary.seconds:.1f} s -> {summary.checkpoint} "
        f"(log {summary.log_csv})"
    )
    _write_json(
        args.json,
        {
            "checkpoint": str(summary.checkpoint),
            "log_csv": str(summary.log_csv),
            "epochs_run": summary.epochs_run,
            "seconds": summary.seconds,
            "final": {k: _finite_json(float(v)) for k, v in summary.final.items()},
        },
    )
    return 0


def run_calibrate(args: argparse.Namespace) -> int:
    """Handler of ``mcff detector calibrate``."""
    import warnings

    from detector.conformal.calibrate import DEFAULT_NMI_EDGES, calibrate
    from detector.conformal.calibrators import SmallCalibrationSetWarning
    from detector.detect import DetectorConfig, MCFFDetector
    from detector.io.checkpoint import CheckpointError

    # --- check the input ------------------------------------------------------
    try:
        _check_split(args.data, args.split, need_labels=True)
        # The calibrators go into --out, or into the checkpoint itself.
        if args.out is not None or args.checkpoint != "default":
            check_writable(args.out if args.out is not None else args.checkpoint, "--out")
        if args.json is not None:
            check_writable(args.json, "--json")
        lidar_overrides = _lidar_overrides(args.lidar_set)
        # Loading the networks, not only the file, so that weights that do not fit
        # their configs are bad input too.
        MCFFDetector.from_checkpoint(
            args.checkpoint, DetectorConfig(calibration="none"), lidar_overrides
        )
        if args.checkpoint == "default" and args.out is None:
            raise InputError("--checkpoint default: give --out (the shipped file is not changed)")
        if args.nmi_bins is not None:
            if args.nmi_edges is not None:
                raise InputError("give --nmi-edges or --nmi-bins, not both")
            if args.nmi_bins < 2:
                raise InputError(f"argument --nmi-bins: must be >= 2, got {args.nmi_bins}")
            if args.nmi_bins_split == args.split:
                raise InputError(
                    f"--nmi-bins-split {args.nmi_bins_split!r} is the calibration split: "
                    "bins drawn from the calibration objects break the per-bin guarantee"
                )
            _check_split(args.data, args.nmi_bins_split, need_labels=True)
        clear_range_config = _clear_range_config(args)
    except (InputError, CheckpointError, ValueError) as exc:
        return usage_error("detector calibrate", exc)

    # --- calibrate --------------------------------------------------------------
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", SmallCalibrationSetWarning)
        try:
            summary = calibrate(
                args.checkpoint,
                args.data,
                split=args.split,
                alpha=args.alpha,
                out_path=args.out,
                progress=not args.no_progress,
                match_iou=args.match_iou,
                nmi_edges=args.nmi_edges or DEFAULT_NMI_EDGES,
                detector_config=DetectorConfig(
                    proposals=args.proposals,
                    calibration="none",
                    proposal_box_nms_iou=args.proposal_box_nms_iou,
                ),
                nmi_bins=args.nmi_bins,
                nmi_bins_split=args.nmi_bins_split,
                lidar_overrides=lidar_overrides,
                match=args.match,
                clear_range=args.clear_range,
                clear_range_bounds=args.clear_range_bounds,
                clear_range_config=clear_range_config,
            )
        except ValueError as exc:
            return usage_error("detector calibrate", exc, status=1)
    for w in caught:
        print(f"mcff detector calibrate: warning: {w.message}", file=sys.stderr)
    rule = (
        f"by centre distance < {summary.max_distance_m} m"
        if summary.match == "centre"
        else f"at 3D IoU >= {summary.match_iou}"
    )
    print(
        f"{summary.num_frames} frames of split {summary.split!r}: {summary.num_detections} "
        f"detections, {summary.num_gt} cars, n = {summary.n['coordinate']} matched {rule} "
        f"(at least {summary.n['min_needed']} needed for alpha "
        f"{summary.alpha}); mondrian bins {list(summary.mondrian_bins)} at NMI edges "
        f"{list(summary.nmi_edges)}; raw quantile coverage {summary.raw_coverage:.3f}"
    )
    names = ", ".join(k for k in summary.n if k != "min_needed")
    if summary.clear_range is not None:
        print(_clear_range_line(summary.clear_range))
        names += ", clear_range"
    print(f"wrote calibrators {names} into {summary.checkpoint}")
    _write_json(args.json, summary.to_dict())
    return 0


def _clear_range_config(args: argparse.Namespace) -> Any:
    """The ``ClearRangeConfig`` of the calibrate flags (None: the default at ``--alpha``)."""
    from detector.conformal.clear_range import ClearRangeConfig

    given = {
        name: value
        for name, value in (
            ("mondrian_by", args.clear_range_mondrian),
            ("mondrian_bins", args.clear_range_bins),
            ("target_detected_share", args.clear_range_detected_share),
        )
        if value is not None
    }
    if not given:
        return None
    if not args.clear_range:
        raise InputError(
            "--clear-range-mondrian / --clear-range-bins / --clear-range-detected-share "
            "need --clear-range"
        )
    try:
        return ClearRangeConfig(alpha=args.alpha, **given)
    except ValueError as exc:
        flags = {
            "mondrian_bins": "--clear-range-bins",
            "target_detected_share": "--clear-range-detected-share",
        }
        flag = next((f for k, f in flags.items() if k in str(exc)), "--clear-range-mondrian")
        raise InputError(f"argument {flag}: {exc}") from None


def _clear_range_line(fit: dict[str, Any]) -> str:
    """The clear range's fit summary in one line."""
    ranges = ", ".join(f"{r:.1f}" for r in fit["median_range_m"])
    detected = fit["detected_share"]
    return (
        f"clear range at alpha {fit['alpha']} on {fit['bounds']} bounds: score threshold "
        f"{fit['score_threshold']:.4f} (detected share {detected:.3f} on the calibration "
        f"frames), median range per corridor {ranges} m (edges {fit['edges']}), "
        f"frames per part {fit['part_sizes']}"
        if detected is not None
        else f"clear range: no visible car in the calibration frames; parts {fit['part_sizes']}"
    )


def run_predict(args: argparse.Namespace) -> int:
    """Handler of ``mcff detector predict``."""
    import time

    import numpy as np
    from tqdm.auto import tqdm

    from detector.detect import DetectorConfig, MCFFDetector
    from detector.io import kitti as kitti_io
    from detector.io.checkpoint import CheckpointError

    # --- check the input ------------------------------------------------------
    try:
        ids = _check_split(args.data, args.split, need_labels=args.proposals == "oracle")
        if args.out.exists() and not args.out.is_dir():
            raise InputError(f"--out {args.out} is a file")
        if args.out.is_dir() and any(args.out.iterdir()) and not args.overwrite:
            raise InputError(f"--out {args.out} is not empty: pass --overwrite to write into it")
        check_writable(args.out, "--out")
        if args.json is not None:
            check_writable(args.json, "--json")
        lidar_overrides = _lidar_overrides(args.lidar_set)
        detector = MCFFDetector.from_checkpoint(
            args.checkpoint,
            DetectorConfig(
                proposals=args.proposals,
                calibration=args.calibration,
                proposal_box_nms_iou=args.proposal_box_nms_iou,
            ),
            lidar_overrides,
        )
    except (InputError, CheckpointError, ValueError) as exc:
        return usage_error("detector predict", exc)

    # --- predict ----------------------------------------------------------------
    dataset = kitti_io.KittiDataset(args.data)
    args.out.mkdir(parents=True, exist_ok=True)
    counts, total_ms = [], []
    start = time.perf_counter()
    for frame_id in tqdm(ids, desc="predict", disable=args.no_progress):
        frame = dataset.frame(frame_id)
        result = detector.detect_timed(frame)
        kitti_io.write_predictions(args.out, frame_id, result.detections, frame.calib)
        counts.append(len(result.detections))
        total_ms.append(result.timings.total_ms)
    seconds = time.perf_counter() - start
    print(
        f"wrote {len(ids)} frames ({sum(counts)} detections, calibration "
        f"{args.calibration!r}, proposals {args.proposals!r}) to {args.out} in {seconds:.1f} s"
    )
    clear_range = detector.active_clear_range()
    threshold = detector.config.score_threshold
    if clear_range is not None:
        threshold = max(threshold, clear_range.fitted_threshold)
        print(f"with the clear range per corridor, at its fitted score threshold {threshold:.4f}")
    _write_json(
        args.json,
        {
            "num_frames": len(ids),
            "num_detections": int(sum(counts)),
            "split": args.split,
            "calibration": args.calibration,
            "proposals": args.proposals,
            "checkpoint": detector.source,
            "lidar_overrides": lidar_overrides,
            "median_frame_ms": float(np.median(total_ms)),
            "clear_range": clear_range is not None,
            "score_threshold": threshold,
            "seconds": seconds,
        },
    )
    return 0


def run_bench(args: argparse.Namespace) -> int:
    """Handler of ``mcff detector bench``."""
    from detector.bench import LatencyBenchConfig, load_bench_detector
    from detector.bench import run_bench as bench
    from detector.io import kitti as kitti_io
    from detector.io.checkpoint import CheckpointError

    # --- check the input ------------------------------------------------------
    try:
        if args.data is not None:
            ids = _check_split(args.data, args.split, need_labels=False)
        config = LatencyBenchConfig(
            objects=args.objects,
            threads=args.threads,
            repeats=args.repeats,
            warmup=args.warmup,
            max_frames=args.frames,
            seed=args.seed,
        )
        detector = load_bench_detector(
            args.checkpoint, args.calibration, frozen_graphs=not args.eager
        )
        calibration = detector.config.calibration
    except (InputError, CheckpointError, ValueError) as exc:
        return usage_error("detector bench", exc)

    # --- measure ----------------------------------------------------------------
    frames = None
    if args.data is not None:
        dataset = kitti_io.KittiDataset(args.data)
        frames = [dataset.frame(i) for i in ids[: config.max_frames]]
    where = f"{len(frames)} frames of {args.data}" if frames else "synthetic frames"
    networks = "eager" if args.eager else "frozen"
    print(f"bench {detector.source} (calibration {calibration!r}, {networks}) on {where}")
    result = bench(detector, frames, config, progress=print)
    print(result.table())
    payload = result.to_dict()
    payload.update(checkpoint=detector.source, calibration=calibration, networks=networks)
    _write_json(args.json, payload)
    return 0


def run_plot(args: argparse.Namespace) -> int:
    """Handler of ``mcff detector plot``."""
    from detector.io.checkpoint import resolve_checkpoint

    if not resolve_checkpoint(args.log).is_file():
        return usage_error("detector plot", f"--log {args.log}: no such file")
    try:
        from detector.training.training_log import plot_training_log
    except ImportError as exc:
        return usage_error("detector plot", f"plotting is not available: {exc}", status=1)
    try:
        summary = plot_training_log(args.log, args.out)
    except (ValueError, KeyError, OSError) as exc:
        return usage_error("detector plot", exc)
    print(
        f"{summary.epochs} epochs: Pearson r of per-epoch mean U and NMI = "
        f"{summary.pearson_r:.3f}; wrote {args.out}"
    )
    _write_json(
        args.json,
        {
            "pearson_r": _finite_json(float(summary.pearson_r)),
            "epochs": summary.epochs,
            "log": str(args.log),
            "figure": str(args.out),
        },
    )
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
