"""Typed containers shared by the sandbox, the environment and the detector.

Frames follow the KITTI object benchmark (see docs/design.md §1):

- LiDAR frame: x forward, y left, z up (metres).
- Rectified camera frame: x right, y down, z forward (metres).
- A box is the 7-vector ``(h, w, l, x, y, z, ry)`` in the label's field order:
  size in metres, ``(x, y, z)`` the centre of the box's *bottom* face in the
  rectified camera frame, ``ry`` the yaw about the camera's y axis (radians).

Everything here is a frozen dataclass of numpy arrays, so one frame is built
once and read by every stage without conversion.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

KITTI_IMAGE_HEIGHT_PX = 375
"""Image height of KITTI's object benchmark; pixel thresholds scale against it."""


def _as_matrix(name: str, value: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite, got {array}")
    return array


def _homogeneous(transform: np.ndarray) -> np.ndarray:
    """(3, 4) rigid transform -> (4, 4)."""
    out = np.eye(4)
    out[:3, :] = transform
    return out


@dataclass(frozen=True)
class Calibration:
    """KITTI calibration of one frame.

    ``P0``-``P3`` are (3, 4) projection matrices of the rectified cameras (the
    RGB image is camera 2), ``R0_rect`` the (3, 3) rectifying rotation,
    ``Tr_velo_to_cam`` and ``Tr_imu_to_velo`` (3, 4) rigid transforms.
    """

    P2: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    P0: np.ndarray | None = None
    P1: np.ndarray | None = None
    P3: np.ndarray | None = None
    Tr_imu_to_velo: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "P2", _as_matrix("P2", self.P2, (3, 4)))
        object.__setattr__(self, "R0_rect", _as_matrix("R0_rect", self.R0_rect, (3, 3)))
        object.__setattr__(
            self, "Tr_velo_to_cam", _as_matrix("Tr_velo_to_cam", self.Tr_velo_to_cam, (3, 4))
        )
        # Files from other tools may omit the unused cameras: fall back on P2 so
        # that a written file always carries P0-P3 as KITTI's does.
        for name in ("P0", "P1", "P3"):
            value = getattr(self, name)
            object.__setattr__(
                self, name, self.P2.copy() if value is None else _as_matrix(name, value, (3, 4))
            )
        imu = self.Tr_imu_to_velo
        object.__setattr__(
            self,
            "Tr_imu_to_velo",
            np.eye(4)[:3] if imu is None else _as_matrix("Tr_imu_to_velo", imu, (3, 4)),
        )

    @property
    def velo_to_rect(self) -> np.ndarray:
        """(4, 4) transform from LiDAR to rectified camera coordinates."""
        r0 = np.eye(4)
        r0[:3, :3] = self.R0_rect
        return r0 @ _homogeneous(self.Tr_velo_to_cam)

    @property
    def rect_to_velo(self) -> np.ndarray:
        """(4, 4) transform from rectified camera to LiDAR coordinates."""
        return np.linalg.inv(self.velo_to_rect)

    def lidar_to_rect(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) LiDAR points -> (..., 3) rectified camera points, metres."""
        t = self.velo_to_rect
        return np.asarray(points)[..., :3] @ t[:3, :3].T + t[:3, 3]

    def rect_to_lidar(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) rectified camera points -> (..., 3) LiDAR points, metres."""
        t = self.rect_to_velo
        return np.asarray(points)[..., :3] @ t[:3, :3].T + t[:3, 3]

    def rect_to_image(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (..., 3) rectified camera points with ``P2``.

        Returns ``(uv, depth)``: (..., 2) pixel coordinates and (...) depth along
        the optical axis in metres. Points with ``depth <= 0`` get NaN pixels.
        """
        pts = np.asarray(points, dtype=np.float64)[..., :3]
        hom = pts @ self.P2[:, :3].T + self.P2[:, 3]
        depth = hom[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = hom[..., :2] / depth[..., None]
        uv = np.where((depth > 0)[..., None], uv, np.nan)
        return uv, pts[..., 2]


LABEL_FIELDS = 15
"""Fields of a KITTI label line: type, truncated, occluded, alpha, bbox (4),
dimensions h w l (3), location x y z (3), rotation_y."""


@dataclass(frozen=True)
class ObjectLabels:
    """N objects in KITTI label layout, column by column.

    ``bbox`` is (N, 4) ``left, top, right, bottom`` in pixels; ``dimensions``
    (N, 3) ``h, w, l`` in metres; ``location`` (N, 3) the bottom-face centre in
    the rectified camera frame; ``rotation_y`` (N,) radians; ``score`` (N,) is
    present for detections (KITTI's result format) and ``None`` for ground truth.
    """

    type: np.ndarray
    truncated: np.ndarray
    occluded: np.ndarray
    alpha: np.ndarray
    bbox: np.ndarray
    dimensions: np.ndarray
    location: np.ndarray
    rotation_y: np.ndarray
    score: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(np.asarray(self.type))
        object.__setattr__(self, "type", np.asarray(self.type, dtype=str).reshape(n))
        columns = {
            "truncated": ((n,), np.float64),
            "occluded": ((n,), np.int64),
            "alpha": ((n,), np.float64),
            "bbox": ((n, 4), np.float64),
            "dimensions": ((n, 3), np.float64),
            "location": ((n, 3), np.float64),
            "rotation_y": ((n,), np.float64),
        }
        for name, (shape, dtype) in columns.items():
            array = np.asarray(getattr(self, name), dtype=dtype)
            if array.size == 0:
                array = array.reshape(shape)
            if array.shape != shape:
                raise ValueError(f"ObjectLabels.{name} must have shape {shape}, got {array.shape}")
            object.__setattr__(self, name, array)
        if self.score is not None:
            score = np.asarray(self.score, dtype=np.float64).reshape(-1)
            if score.shape != (n,):
                raise ValueError(f"ObjectLabels.score must have shape {(n,)}, got {score.shape}")
            object.__setattr__(self, "score", score)

    def __len__(self) -> int:
        return len(self.type)

    @property
    def boxes(self) -> np.ndarray:
        """(N, 7) boxes ``h, w, l, x, y, z, ry`` (rectified camera frame)."""
        return np.concatenate(
            [self.dimensions, self.location, self.rotation_y[:, None]], axis=1
        ).reshape(len(self), 7)

    def of_class(self, name: str) -> np.ndarray:
        """(N,) whether each row's type is ``name``, ignoring case."""
        return np.char.lower(self.type.astype(str)) == name.lower()

    def select(self, index: np.ndarray) -> ObjectLabels:
        """Rows picked by a boolean mask or an integer index array."""
        return ObjectLabels(
            type=self.type[index],
            truncated=self.truncated[index],
            occluded=self.occluded[index],
            alpha=self.alpha[index],
            bbox=self.bbox[index],
            dimensions=self.dimensions[index],
            location=self.location[index],
            rotation_y=self.rotation_y[index],
            score=None if self.score is None else self.score[index],
        )

    @classmethod
    def empty(cls, with_score: bool = False) -> ObjectLabels:
        return cls(
            type=np.zeros(0, dtype=str),
            truncated=np.zeros(0),
            occluded=np.zeros(0, dtype=np.int64),
            alpha=np.zeros(0),
            bbox=np.zeros((0, 4)),
            dimensions=np.zeros((0, 3)),
            location=np.zeros((0, 3)),
            rotation_y=np.zeros(0),
            score=np.zeros(0) if with_score else None,
        )

    @classmethod
    def concatenate(cls, parts: list[ObjectLabels]) -> ObjectLabels:
        if not parts:
            return cls.empty()
        scored = [p.score is not None for p in parts]
        if any(scored) and not all(scored):
            raise ValueError("cannot concatenate labels with and without scores")
        return cls(
            type=np.concatenate([p.type for p in parts]),
            truncated=np.concatenate([p.truncated for p in parts]),
            occluded=np.concatenate([p.occluded for p in parts]),
            alpha=np.concatenate([p.alpha for p in parts]),
            bbox=np.concatenate([p.bbox for p in parts]),
            dimensions=np.concatenate([p.dimensions for p in parts]),
            location=np.concatenate([p.location for p in parts]),
            rotation_y=np.concatenate([p.rotation_y for p in parts]),
            score=np.concatenate([p.score for p in parts if p.score is not None])
            if all(scored)
            else None,
        )


@dataclass(frozen=True)
class FrameMeta:
    """Conditions a sandbox frame was made under (``meta/NNNNNN.json``).

    ``image_scale`` is the image height over KITTI's 375 px, by which the KITTI
    difficulty thresholds in pixels are scaled. ``lidar_hits`` holds, per label
    row, the number of LiDAR returns on that object (ground truth, before
    degradation removes any).
    """

    weather: str = "clear"
    severity: float = 0.0
    seed: int = 0
    image_scale: float = 1.0
    lidar_hits: tuple[int, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if not 0.0 <= self.severity <= 1.0:
            raise ValueError(f"FrameMeta.severity must lie in [0, 1], got {self.severity}")
        if self.image_scale <= 0:
            raise ValueError(f"FrameMeta.image_scale must be > 0, got {self.image_scale}")
        object.__setattr__(self, "lidar_hits", tuple(int(h) for h in self.lidar_hits))


@dataclass(frozen=True)
class Frame:
    """One synchronised sensor frame.

    ``image`` (H, W, 3) uint8 RGB; ``points`` (N, 4) float32 ``x, y, z,
    intensity`` in the LiDAR frame; ``labels`` the ground truth when known.
    """

    frame_id: str
    image: np.ndarray
    points: np.ndarray
    calib: Calibration
    labels: ObjectLabels | None = None
    meta: FrameMeta | None = None

    def __post_init__(self) -> None:
        image = np.asarray(self.image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(
                f"Frame.image must be (H, W, 3) uint8, got {image.shape} {image.dtype}"
            )
        points = np.asarray(self.points, dtype=np.float32)
        if points.ndim != 2 or points.shape[1] != 4:
            raise ValueError(f"Frame.points must be (N, 4), got {points.shape}")
        object.__setattr__(self, "points", points)

    @property
    def image_scale(self) -> float:
        """Image height relative to KITTI's 375 px."""
        return self.image.shape[0] / KITTI_IMAGE_HEIGHT_PX


def box_uncertainty(lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """(K, 8, 3) bounds -> (K,) ``u``: the mean of ``upper - lower`` over the 24
    coordinates, metres (the per-object MAU of docs/design.md §5; infinite bounds
    give an infinite ``u``). The one home of the formula."""
    lower, upper = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
    return (upper - lower).reshape(len(lower), 24).mean(axis=1)


_PER_OBJECT = ("boxes", "corners", "lower", "upper", "bbox", "score", "nmi", "mau")


@dataclass(frozen=True)
class Detections:
    """K detected objects with calibrated bounds, in the rectified camera frame.

    Per object: ``boxes`` (K, 7) ``h, w, l, x, y, z, ry``; ``corners``,
    ``lower``, ``upper`` (K, 8, 3) mean corners and their bounds in metres
    (KITTI devkit corner order); ``bbox`` (K, 4) 2D boxes in pixels; ``score``
    (K,) the ranking confidence; ``nmi`` (K,) raw normalised mutual
    information (not clipped); ``mau`` (K,) per-object mean interval width,
    metres (:func:`box_uncertainty`).

    Per frame: ``clear_range_m`` (C,) the certified clear range of each
    lateral corridor, metres forward (docs/design.md §4), and
    ``corridor_edges_m`` (C + 1,) the corridors' edges on camera x (right
    positive, metres); both empty (C = 0) when the detector has no clear-range
    calibration. ``condition`` (F,) the sensor-condition features the detector
    measured on the frame (:data:`detector.condition.CONDITION_FEATURES`;
    empty when not measured).
    """

    boxes: np.ndarray
    corners: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    bbox: np.ndarray
    score: np.ndarray
    nmi: np.ndarray
    mau: np.ndarray
    clear_range_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    corridor_edges_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    condition: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        k = len(np.asarray(self.score).reshape(-1))
        shapes = {
            "boxes": (k, 7),
            "corners": (k, 8, 3),
            "lower": (k, 8, 3),
            "upper": (k, 8, 3),
            "bbox": (k, 4),
            "score": (k,),
            "nmi": (k,),
            "mau": (k,),
        }
        for name, shape in shapes.items():
            array = np.asarray(getattr(self, name), dtype=np.float64)
            if array.size == 0:
                array = array.reshape(shape)
            if array.shape != shape:
                raise ValueError(f"Detections.{name} must have shape {shape}, got {array.shape}")
            object.__setattr__(self, name, array)
        for name in ("clear_range_m", "corridor_edges_m", "condition"):
            array = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            object.__setattr__(self, name, array)
        c = len(self.clear_range_m)
        if len(self.corridor_edges_m) != (c + 1 if c else 0):
            raise ValueError(
                f"Detections.corridor_edges_m must have C + 1 = {c + 1 if c else 0} entries "
                f"for {c} clear ranges, got {len(self.corridor_edges_m)}"
            )

    def __len__(self) -> int:
        return len(self.score)

    @classmethod
    def empty(cls, **per_frame: np.ndarray) -> Detections:
        """No objects; ``per_frame`` may give ``clear_range_m``, ``corridor_edges_m``,
        ``condition``."""
        return cls(
            boxes=np.zeros((0, 7)),
            corners=np.zeros((0, 8, 3)),
            lower=np.zeros((0, 8, 3)),
            upper=np.zeros((0, 8, 3)),
            bbox=np.zeros((0, 4)),
            score=np.zeros(0),
            nmi=np.zeros(0),
            mau=np.zeros(0),
            **per_frame,
        )

    def select(self, index: np.ndarray) -> Detections:
        """The objects picked by ``index``; the per-frame fields are kept."""
        return replace(self, **{name: getattr(self, name)[index] for name in _PER_OBJECT})

    def with_bounds(self, lower: np.ndarray, upper: np.ndarray) -> Detections:
        """The same objects with new (K, 8, 3) bounds and their MAU."""
        return replace(self, lower=lower, upper=upper, mau=box_uncertainty(lower, upper))
