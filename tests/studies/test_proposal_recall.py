"""studies/proposal_recall.py: recall per source and depth, split by the ego's lane."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from proposal_recall import recall_by_distance, table

from detector.io import kitti as kitti_io
from detector.proposals.proposal_set import SOURCE_LIDAR, SOURCE_RGB, Proposals

# (2D box, camera x, z): two cars in the ego's lane, two beside it; the last is occluded (2).
CARS = [
    ((10, 50, 60, 90), 0.0, 10.0),  # RGB and LiDAR
    ((100, 50, 150, 90), 1.0, 20.0),  # LiDAR only
    ((200, 50, 250, 90), -4.0, 20.0),  # RGB only
    ((300, 50, 350, 90), 4.0, 35.0),  # none
]


def proposals(rows: list[int], source: int) -> Proposals:
    boxes = np.array([CARS[i][0] for i in rows], dtype=np.float64).reshape(-1, 4)
    return Proposals(boxes, np.full(len(rows), 0.9), np.full(len(rows), source, dtype=np.int8))


class FakeDetector:
    def rgb_proposals(self, frame: object) -> Proposals:
        return proposals([0, 2], SOURCE_RGB)

    def lidar_proposals(self, frame: object) -> Proposals:
        return proposals([0, 1], SOURCE_LIDAR)


def test_recall_splits_by_source_depth_and_lane(monkeypatch) -> None:
    import proposal_recall

    lines = "".join(
        f"Car 0 0 0 {' '.join(map(str, b))} 1.5 1.6 4.0 {x} 1.6 {z} 0\n" for b, x, z in CARS
    )
    frame = SimpleNamespace(labels=kitti_io.parse_labels(lines, "hand-built"), frame_id="0")

    class Dataset:
        def __init__(self, data: object) -> None:
            pass

        def frames(self, split: str) -> list[SimpleNamespace]:
            return [frame]

    monkeypatch.setattr(proposal_recall, "KittiDataset", Dataset)
    det = FakeDetector()
    plain = recall_by_distance(det, "unused", "test", 0.5, 5.0)  # type: ignore[arg-type]
    assert plain["rgb"] == {"0-15": [1, 1], "15-30": [1, 2], "30-45": [0, 1], ">=45": [0, 0]}
    assert plain["either"]["15-30"] == [2, 2]
    split = recall_by_distance(det, "unused", "test", 0.5, 5.0, lane_split_m=2.0)  # type: ignore[arg-type]
    assert split["rgb, ego lane"]["15-30"] == [0, 1]  # the LiDAR-only car at x = 1 m
    assert split["lidar, ego lane"]["15-30"] == [1, 1]
    assert split["rgb, other lanes"]["15-30"] == [1, 1]
    assert split["either, other lanes"]["30-45"] == [0, 1]
    assert "| rgb, ego lane | 1.00 (1/1) | 0.00 (0/1) | - | - |" in table(split)
