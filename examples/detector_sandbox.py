"""The detector sandbox, top to bottom: generate, train, calibrate, predict, evaluate, plot.

    python examples/detector_sandbox.py [--out sandbox-example] [--frames 120] [--epochs 3]

A short run to see every stage work; the shipped checkpoint's numbers and
the commands that made them are in docs/detector.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image

from detector.boxes.geometry import boxes_to_corners
from detector.conformal.calibrate import calibrate
from detector.detect import DetectorConfig, MCFFDetector
from detector.io.kitti import KittiDataset, read_split, write_predictions
from detector.metrics.kitti_eval import evaluate_folder
from detector.training.train import TrainConfig, train
from detector.training.training_log import plot_training_log
from mcff_gym.rendering import draw_camera_overlay
from mcff_gym.sandbox import SandboxConfig, generate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("sandbox-example"))
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--epochs", type=int, default=3)
    args = parser.parse_args()
    data, ckpt, pred = args.out / "data", args.out / "mcff.pt", args.out / "pred"

    # --- 1. a KITTI-layout dataset with ground truth, weather drawn per episode ---
    generate(data, SandboxConfig(frames=args.frames, seed=5, weather="mix"), overwrite=True)

    # --- 2. train the proposal net and the MCFF network from scratch ---------------
    summary = train(data, ckpt, TrainConfig(epochs=args.epochs, proposal_epochs=args.epochs))
    print(f"trained {summary.epochs_run} epochs in {summary.seconds:.0f} s; log {summary.log_csv}")

    # --- 3. conformal calibration on the calib split ---------------------------------
    # A briefly trained model matches few cars at IoU 0.7, so calibrate on looser matches.
    calibrate(ckpt, data, split="calib", match_iou=0.3)

    # --- 4. predict the test split and evaluate --------------------------------------
    detector = MCFFDetector.from_checkpoint(ckpt, DetectorConfig(calibration="coordinate"))
    dataset = KittiDataset(data)
    test_ids = read_split(data, "test")
    for frame_id in test_ids:
        frame = dataset.frame(frame_id)
        write_predictions(pred, frame_id, detector.detect(frame), frame.calib)
    result = evaluate_folder(data, pred, split="test")
    print(result.table())

    # --- 5. the paper's Fig. 2 (uncertainty vs NMI per epoch) and a Fig. 3 frame -------
    figure = plot_training_log(summary.log_csv, args.out / "fig2.png")
    print(f"Fig. 2: Pearson r of per-epoch U and NMI = {figure.pearson_r:.3f}")
    frame = dataset.frame(test_ids[0])
    det = detector.detect(frame)
    gt = boxes_to_corners(frame.labels.boxes) if frame.labels is not None else np.zeros((0, 8, 3))
    overlay = draw_camera_overlay(frame.image, frame.calib, gt, det.corners, det.lower, det.upper)
    Image.fromarray(overlay).save(args.out / "fig3.png")
    print(f"wrote {args.out / 'fig2.png'} and {args.out / 'fig3.png'}")


if __name__ == "__main__":
    main()
