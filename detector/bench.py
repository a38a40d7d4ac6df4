"""Latency of the detector per frame and per stage (``mcff detector bench``).

For each object count K (default 1, 5, 10) and torch thread count (default
1, 2) the benchmark times, on every benchmark frame:

- the RGB proposal network and the LiDAR proposals (road fit, ground removal,
  clustering) on the whole frame, and
- the rest of the pipeline (RoI batch, network, score and BEV NMS,
  calibration) on exactly K proposals: the frame's ground-truth car
  boxes when it has at least K, else its boxes repeated (with a one-pixel
  jitter from the seeded generator) up to K, so that the network sees K
  objects whatever the traffic. ``replicated`` reports how often that happened.

``total`` is the sum of the stages of one pass. Without a dataset the frames
come from :func:`synthetic_frame` (a flat road with K car-shaped point
clusters ahead, a noise image), so the command runs anywhere. Timings are
wall clock (``time.perf_counter``) after ``warmup`` untimed passes; medians
and 90th percentiles are over ``repeats`` passes per frame. The thread count
is torch's intra-op setting; numpy's own (BLAS) threads are left as they are.
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import cast

import numpy as np
import torch

from detector.boxes.geometry import alpha_from_box, boxes_to_corners, corners_to_bbox2d
from detector.detect import STAGES, CalibrationKind, DetectorConfig, MCFFDetector
from detector.errors import ConfigError
from detector.frames import Calibration, Frame, FrameMeta, ObjectLabels
from detector.proposals.proposal_set import SOURCE_ORACLE, Proposals

SYNTHETIC_IMAGE_HW = (128, 416)
"""(H, W) of the synthetic frames, the sandbox's default camera."""
_SENSOR_HEIGHT_M = 1.73
_CAMERA_HEIGHT_M = 1.65


@dataclass(frozen=True)
class LatencyBenchConfig:
    """What ``run_bench`` measures."""

    objects: tuple[int, ...] = (1, 5, 10)
    """Object counts K fed to the network, each in [1, 100]."""
    threads: tuple[int, ...] = (1, 2)
    """torch thread counts, each >= 1."""
    repeats: int = 20
    """Timed passes per frame and setting, >= 1."""
    warmup: int = 3
    """Untimed passes before timing each setting, >= 0."""
    max_frames: int = 5
    """Frames used from the dataset (or synthetic frames made), >= 1."""
    seed: int = 0
    """Seed of the box jitter and of the synthetic frames, >= 0."""

    def __post_init__(self) -> None:
        if not self.objects or any(not 1 <= int(k) <= 100 for k in self.objects):
            raise ConfigError(
                f"LatencyBenchConfig.objects must be counts in [1, 100], got {self.objects}"
            )
        if not self.threads or any(int(t) < 1 for t in self.threads):
            raise ConfigError(f"LatencyBenchConfig.threads must be counts >= 1, got {self.threads}")
        if self.repeats < 1:
            raise ConfigError(f"LatencyBenchConfig.repeats must be >= 1, got {self.repeats}")
        if self.warmup < 0:
            raise ConfigError(f"LatencyBenchConfig.warmup must be >= 0, got {self.warmup}")
        if self.max_frames < 1:
            raise ConfigError(f"LatencyBenchConfig.max_frames must be >= 1, got {self.max_frames}")
        if self.seed < 0:
            raise ConfigError(f"LatencyBenchConfig.seed must be >= 0, got {self.seed}")


@dataclass(frozen=True)
class StageStats:
    objects: int
    threads: int
    stage: str
    median_ms: float
    p90_ms: float
    samples: int


@dataclass(frozen=True)
class BenchResult:
    """Per (K, threads, stage) latency; ``replicated`` the fraction of (frame, K)
    pairs whose K boxes were padded by repetition; ``frames`` the frame ids."""

    stats: tuple[StageStats, ...]
    replicated: dict[int, float]
    frames: tuple[str, ...]
    config: LatencyBenchConfig
    environment: dict[str, str] = field(default_factory=dict)

    def get(self, objects: int, threads: int, stage: str) -> StageStats:
        for s in self.stats:
            if (s.objects, s.threads, s.stage) == (objects, threads, stage):
                return s
        raise KeyError((objects, threads, stage))

    def to_dict(self) -> dict[str, object]:
        return {
            "latency_ms": [vars(s) for s in self.stats],
            "replicated_fraction": {str(k): v for k, v in self.replicated.items()},
            "frames": list(self.frames),
            "objects": list(self.config.objects),
            "threads": list(self.config.threads),
            "repeats": self.config.repeats,
            "warmup": self.config.warmup,
            "environment": dict(self.environment),
        }

    def table(self) -> str:
        head = f"{'K':>3} {'thr':>3}  " + "  ".join(f"{s:>17}" for s in STAGES)
        lines = [head, f"{'':>3} {'':>3}  " + "  ".join(f"{'median/p90 ms':>17}" for _ in STAGES)]
        for k in self.config.objects:
            for t in self.config.threads:
                cells = []
                for stage in STAGES:
                    s = self.get(k, t, stage)
                    cells.append(f"{s.median_ms:>8.2f}/{s.p90_ms:<8.2f}")
                lines.append(f"{k:>3} {t:>3}  " + "  ".join(cells))
        return "\n".join(lines)


def load_bench_detector(
    checkpoint: str, calibration: str = "auto", frozen_graphs: bool = True
) -> MCFFDetector:
    """The detector of ``checkpoint`` with ``calibration`` (``"auto"``: ``coordinate``
    where the checkpoint stores it, else ``none``), as ``mcff detector bench`` times it;
    ``frozen_graphs`` as in :class:`~detector.detect.DetectorConfig`."""
    detector = MCFFDetector.from_checkpoint(
        checkpoint, DetectorConfig(calibration="none", frozen_graphs=frozen_graphs)
    )
    if calibration == "auto":
        calibration = "coordinate" if "coordinate" in detector.calibrators else "none"
    # DetectorConfig checks the name: a kind the checkpoint lacks is a CheckpointError.
    return detector.with_config(
        replace(detector.config, calibration=cast(CalibrationKind, calibration))
    )


def synthetic_calibration() -> Calibration:
    """The sandbox's default rig: 416 x 128 camera, LiDAR 1.73 m above the road."""
    f = 241.67446312399355
    p2 = np.array([[f, 0.0, 207.5, 0.0], [0.0, f, 63.5, 0.0], [0.0, 0.0, 1.0, 0.0]])
    tr = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27]])
    return Calibration(P2=p2, R0_rect=np.eye(3), Tr_velo_to_cam=tr)


def synthetic_frame(num_cars: int, rng: np.random.Generator, frame_id: str = "bench") -> Frame:
    """A flat road with ``num_cars`` car-shaped point clusters ahead, and a noise image.

    Cars (KITTI's mean size, aligned with the road) stand in three lanes from
    8 m ahead, 6 m apart; each gets 300 points uniform in its volume; the road
    is 6000 points on the plane ``z = -1.73`` (LiDAR frame). Labels hold the
    cars, so oracle boxes exist. For timing only: nothing here looks real.
    """
    calib = synthetic_calibration()
    h, w, l_ = 1.53, 1.63, 3.88
    lanes = np.array([0.0, -3.5, 3.5])
    index = np.arange(num_cars)
    x_cam = lanes[index % 3]
    z_cam = 8.0 + 6.0 * (index // 3) + 2.0 * (index % 3)
    boxes = np.stack(
        [
            np.full(num_cars, h),
            np.full(num_cars, w),
            np.full(num_cars, l_),
            x_cam,
            np.full(num_cars, _CAMERA_HEIGHT_M),
            z_cam,
            np.full(num_cars, -np.pi / 2),
        ],
        axis=1,
    ).reshape(num_cars, 7)
    unit = rng.uniform(-0.5, 0.5, size=(num_cars, 300, 3))
    car_rect = np.stack(
        [
            x_cam[:, None] + w * unit[..., 0],
            _CAMERA_HEIGHT_M - h * (unit[..., 1] + 0.5),
            z_cam[:, None] + l_ * unit[..., 2],
        ],
        axis=-1,
    ).reshape(-1, 3)
    road = np.c_[rng.uniform(2.0, 60.0, 6000), rng.uniform(-15.0, 15.0, 6000), np.full(6000, -1.73)]
    xyz = np.concatenate([road, calib.rect_to_lidar(car_rect)])
    points = np.c_[xyz, rng.uniform(0.0, 1.0, len(xyz))].astype(np.float32)
    bbox = corners_to_bbox2d(boxes_to_corners(boxes), calib.P2, image_hw=SYNTHETIC_IMAGE_HW)
    labels = ObjectLabels(
        type=np.full(num_cars, "Car"),
        truncated=np.zeros(num_cars),
        occluded=np.zeros(num_cars, dtype=np.int64),
        alpha=alpha_from_box(boxes) if num_cars else np.zeros(0),
        bbox=bbox,
        dimensions=boxes[:, :3],
        location=boxes[:, 3:6],
        rotation_y=boxes[:, 6],
    )
    image = rng.integers(0, 256, size=(*SYNTHETIC_IMAGE_HW, 3), dtype=np.uint8)
    return Frame(
        frame_id=frame_id, image=image, points=points, calib=calib, labels=labels, meta=FrameMeta()
    )


def k_proposals(frame: Frame, k: int, rng: np.random.Generator) -> tuple[Proposals, bool]:
    """Exactly ``k`` oracle-like proposals of a frame, and whether they were padded.

    The frame's car boxes (first ``k``); fewer are repeated with a uniform
    +-1 px jitter; a frame without cars gets ``k`` boxes across the image centre.
    """
    labels = frame.labels
    height, width = frame.image.shape[:2]
    boxes = np.zeros((0, 4))
    if labels is not None:
        cars = labels.type == "Car"
        boxes = labels.bbox[cars]
        boxes = boxes[(boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])]
    padded = len(boxes) < k
    if len(boxes) == 0:
        u = np.linspace(0.1, 0.8, k) * width
        boxes = np.c_[u, np.full(k, 0.4 * height), u + 0.1 * width, np.full(k, 0.6 * height)]
    elif padded:
        boxes = np.resize(boxes, (k, 4)) + rng.uniform(-1.0, 1.0, size=(k, 4))
    boxes = np.asarray(boxes[:k], dtype=np.float64)
    limits = np.array([width - 1, height - 1, width - 1, height - 1], dtype=np.float64)
    boxes = np.clip(boxes, 0.0, limits)
    boxes[:, 2:] = np.maximum(boxes[:, 2:], boxes[:, :2])
    proposals = Proposals(
        boxes=boxes, scores=np.ones(k), source=np.full(k, SOURCE_ORACLE, dtype=np.int8)
    )
    return proposals, padded


def _one_pass(detector: MCFFDetector, frame: Frame, proposals: Proposals) -> dict[str, float]:
    timer = detector.rgb_proposals, detector.lidar_proposals
    out: dict[str, float] = {}
    for name, stage in zip(("proposals", "lidar_proposals"), timer, strict=True):
        start = _now_ms()
        stage(frame)
        out[name] = _now_ms() - start
    timings = detector.detect_timed(frame, proposals=proposals).timings
    out.update(
        roi=timings.roi_ms,
        network=timings.network_ms,
        nms=timings.nms_ms,
        calibration=timings.calibration_ms,
        condition=timings.condition_ms,
    )
    out["total"] = sum(out.values())
    return out


def _now_ms() -> float:
    return time.perf_counter() * 1e3


def run_bench(
    detector: MCFFDetector,
    frames: Sequence[Frame] | None,
    config: LatencyBenchConfig | None = None,
    progress: Callable[[str], None] | None = None,
) -> BenchResult:
    """Time every stage of ``detector`` for each K and thread count (module docstring).

    ``frames``: dataset frames (the first ``max_frames``), or None for
    synthetic ones with ``max(objects)`` cars. The detector's score threshold
    and NMS are switched off here so that all K boxes reach calibration.
    """
    config = LatencyBenchConfig() if config is None else config
    rng = np.random.default_rng(config.seed)
    if frames is None:
        count = max(config.objects)
        frames = [
            synthetic_frame(count, rng, frame_id=f"synthetic{i}") for i in range(config.max_frames)
        ]
    frames = list(frames)[: config.max_frames]
    if not frames:
        raise ValueError("run_bench needs at least one frame")
    base = detector.config
    stats: list[StageStats] = []
    replicated: dict[int, float] = {}
    previous_threads = torch.get_num_threads()
    try:
        for k in config.objects:
            inputs = [k_proposals(frame, int(k), rng) for frame in frames]
            replicated[int(k)] = float(np.mean([padded for _, padded in inputs]))
            for threads in config.threads:
                bench_detector = detector.with_config(
                    DetectorConfig(
                        **{
                            **vars(base),
                            "score_threshold": 0.0,
                            "nms_iou_bev": 1.0,
                            "num_threads": int(threads),
                        }
                    )
                )
                torch.set_num_threads(int(threads))
                samples: dict[str, list[float]] = {stage: [] for stage in STAGES}
                for frame, (proposals, _) in zip(frames, inputs, strict=True):
                    for _ in range(config.warmup):
                        _one_pass(bench_detector, frame, proposals)
                    for _ in range(config.repeats):
                        for stage, ms in _one_pass(bench_detector, frame, proposals).items():
                            samples[stage].append(ms)
                for stage in STAGES:
                    values = np.asarray(samples[stage])
                    stats.append(
                        StageStats(
                            objects=int(k),
                            threads=int(threads),
                            stage=stage,
                            median_ms=float(np.median(values)),
                            p90_ms=float(np.percentile(values, 90)),
                            samples=len(values),
                        )
                    )
                if progress is not None:
                    total = stats[-1]
                    progress(
                        f"K={k} threads={threads}: total median {total.median_ms:.2f} ms, "
                        f"p90 {total.p90_ms:.2f} ms"
                    )
    finally:
        torch.set_num_threads(previous_threads)
    environment = {
        "torch": torch.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor() or "unknown",
    }
    return BenchResult(
        stats=tuple(stats),
        replicated=replicated,
        frames=tuple(f.frame_id for f in frames),
        config=config,
        environment=environment,
    )
