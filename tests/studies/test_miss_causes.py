"""studies/miss_causes.py: one cause per visible car, on a hand-built frame and detector."""

from __future__ import annotations

from collections import Counter
from types import SimpleNamespace

import numpy as np
from miss_causes import count_causes, depth_label, frame_causes, markdown

from detector.frames import FrameMeta
from detector.io import kitti as kitti_io
from detector.proposals.proposal_set import SOURCE_RGB, Proposals

# (2D box, camera x, z) per car; the last one is 10 px tall: not visible (moderate).
CARS = [
    ((10, 50, 60, 90), 0.0, 10.0),  # found
    ((100, 50, 150, 90), -4.0, 25.0),  # no proposal
    ((200, 50, 250, 90), 4.0, 30.0),  # a proposal, but its box is 6 m deep
    ((300, 50, 350, 90), 8.0, 50.0),  # its box is right but scores 0.095 < 0.4
    ((400, 50, 450, 90), -8.0, 15.0),  # right box, 0.9, not reported: "other"
    ((500, 50, 550, 60), 0.0, 60.0),
]


def camera_box(x: float, z: float) -> list[float]:
    return [1.5, 1.6, 4.0, x, 1.6, z, 0.0]


class FakeDetector:
    config = SimpleNamespace(merge_iou=0.5, proposal_score_weight=0.5, score_threshold=0.4)

    def active_clear_range(self) -> None:
        return None

    def detect(self, frame: object) -> SimpleNamespace:
        return SimpleNamespace(boxes=np.array([camera_box(0.0, 10.0)]), score=np.array([0.9]))

    def rgb_proposals(self, frame: object) -> Proposals:
        boxes = np.array([CARS[i][0] for i in (0, 2, 3, 4)], dtype=np.float64)
        return Proposals(boxes, np.full(4, 0.9), np.full(4, SOURCE_RGB, dtype=np.int8))

    def lidar_proposals(self, frame: object) -> Proposals:
        return Proposals(np.zeros((0, 4)), np.zeros(0), np.zeros(0, dtype=np.int8))

    def raw(self, frame: object, proposals: Proposals) -> SimpleNamespace:
        boxes = [camera_box(0, 10), camera_box(4, 36), camera_box(8, 50), camera_box(-8, 15)]
        return SimpleNamespace(boxes=np.array(boxes), network_score=np.array([0.9, 0.9, 0.01, 0.9]))


def frame() -> SimpleNamespace:
    lines = "".join(
        f"Car 0 0 0 {' '.join(map(str, box))} 1.5 1.6 4.0 {x} 1.6 {z} 0\n" for box, x, z in CARS
    )
    labels = kitti_io.parse_labels(lines, "hand-built")
    return SimpleNamespace(labels=labels, meta=FrameMeta(weather="fog", image_scale=1.0))


def test_each_visible_car_gets_its_cause() -> None:
    causes = frame_causes(FakeDetector(), frame(), threshold=0.4)  # type: ignore[arg-type]
    assert causes == [
        ("found", 10.0),
        ("no proposal", 25.0),
        ("box off", 30.0),
        ("below threshold", 50.0),
        ("other", 15.0),
    ]


def test_counts_by_weather_and_depth(monkeypatch) -> None:
    import miss_causes

    class Dataset:
        def __init__(self, data: object) -> None:
            pass

        def frames(self, split: str) -> list[SimpleNamespace]:
            return [frame(), frame()]

    monkeypatch.setattr(miss_causes, "KittiDataset", Dataset)
    table = count_causes(FakeDetector(), "unused", "test", None)  # type: ignore[arg-type]
    assert table["fog"]["all"] == Counter(
        {"found": 2, "no proposal": 2, "box off": 2, "below threshold": 2, "other": 2}
    )
    assert table["fog"]["0-20"] == Counter({"found": 2, "other": 2})
    assert table["fog"][">=45"] == Counter({"below threshold": 2})
    assert count_causes(FakeDetector(), "unused", "test", {"clear"}) == {}  # type: ignore[arg-type]
    assert "| fog | all | 10 | 2 (0.20) |" in markdown(table)
    assert [depth_label(z) for z in (0.0, 19.9, 20.0, 80.0)] == ["0-20", "0-20", "20-45", ">=45"]
