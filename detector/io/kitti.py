"""Reading and writing the KITTI object benchmark's folder layout.

The same layout serves the sandbox's synthetic datasets and a real KITTI
download::

    ROOT/training/image_2/NNNNNN.png     RGB image
    ROOT/training/velodyne/NNNNNN.bin    float32 x, y, z, intensity (LiDAR frame)
    ROOT/training/calib/NNNNNN.txt       P0-P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo
    ROOT/training/label_2/NNNNNN.txt     15 fields a line (16 with a score)
    ROOT/meta/NNNNNN.json                sandbox conditions (absent in real KITTI)
    ROOT/ImageSets/{train,calib,test}.txt

Predictions (docs/design.md §1): ``PRED/NNNNNN.txt`` in KITTI's result format and
beside it ``PRED/NNNNNN.npz`` with ``corners``, ``lower``, ``upper`` (K, 8, 3,
camera frame, metres), ``nmi`` and ``mau`` (K) in the same row order, and the
frame's ``clear_range_m`` (C,), ``corridor_edges_m`` (C + 1,) and ``condition``
(F,) (:class:`~detector.frames.Detections`; empty when the detector has no clear
range), read back by :func:`read_clear_range`.

Every writer goes through a temporary file and ``os.replace``, so an
interrupted write never leaves a half-written file where a complete one stood.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import IO

import numpy as np
from PIL import Image

from detector.errors import DataError
from detector.frames import LABEL_FIELDS, Calibration, Detections, Frame, FrameMeta, ObjectLabels

FRAME_ID_DIGITS = 6
SPLITS = ("train", "calib", "test")


def format_frame_id(index: int) -> str:
    """``12 -> "000012"`` (KITTI's six-digit frame names)."""
    if index < 0:
        raise ValueError(f"frame index must be >= 0, got {index}")
    return f"{index:0{FRAME_ID_DIGITS}d}"


@dataclass(frozen=True)
class FramePaths:
    """Where one frame's files live in a KITTI-layout folder."""

    image: Path
    velodyne: Path
    calib: Path
    label: Path
    meta: Path


def frame_paths(root: str | Path, frame_id: str, split: str = "training") -> FramePaths:
    base = Path(root) / split
    return FramePaths(
        image=base / "image_2" / f"{frame_id}.png",
        velodyne=base / "velodyne" / f"{frame_id}.bin",
        calib=base / "calib" / f"{frame_id}.txt",
        label=base / "label_2" / f"{frame_id}.txt",
        meta=Path(root) / "meta" / f"{frame_id}.json",
    )


def label_path(root: str | Path, frame_id: str) -> Path:
    return frame_paths(root, frame_id).label


def meta_path(root: str | Path, frame_id: str) -> Path:
    return frame_paths(root, frame_id).meta


def file_mode() -> int:
    """Permissions of a new file under the current umask (mkstemp's are 0600)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def _atomic_write(path: str | Path, write: Callable[[IO[bytes]], object]) -> None:
    """Write through a temporary file in the same folder, then rename over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _write_text(path: str | Path, text: str) -> None:
    _atomic_write(path, lambda handle: handle.write(text.encode()))


def _shortest(value: float) -> str:
    # The shortest decimal that reads back as the same float: files stay as
    # readable as KITTI's own and a write-then-read round trip is exact.
    return np.format_float_positional(float(value), unique=True, trim="-")


# --- calibration ---------------------------------------------------------------

_CALIB_KEYS = ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo")


def read_calib(path: str | Path) -> Calibration:
    """Parse a KITTI calib file (``key: v1 v2 ...`` a line)."""
    values: dict[str, np.ndarray] = {}
    for line in Path(path).read_text().splitlines():
        if ":" not in line:
            continue
        key, _, rest = line.partition(":")
        try:
            values[key.strip()] = np.array([float(v) for v in rest.split()])
        except ValueError as exc:
            raise ValueError(f"{path}: cannot parse calibration entry {key!r}: {exc}") from exc
    # Some KITTI tools spell the rectification "R_rect" and the LiDAR transform "Tr_velo_cam".
    aliases = {
        "R_rect": "R0_rect",
        "Tr_velo_cam": "Tr_velo_to_cam",
        "Tr_imu_velo": "Tr_imu_to_velo",
    }
    for alias, key in aliases.items():
        if alias in values and key not in values:
            values[key] = values.pop(alias)
    for required in ("P2", "R0_rect", "Tr_velo_to_cam"):
        if required not in values:
            raise ValueError(f"{path}: calibration lacks {required}")
    shapes = {"R0_rect": (3, 3)}

    def matrix(key: str) -> np.ndarray | None:
        if key not in values:
            return None
        shape = shapes.get(key, (3, 4))
        if values[key].size != shape[0] * shape[1]:
            raise ValueError(
                f"{path}: {key} has {values[key].size} numbers, expected {shape[0] * shape[1]}"
            )
        return values[key].reshape(shape)

    return Calibration(
        P2=matrix("P2"),  # type: ignore[arg-type]
        R0_rect=matrix("R0_rect"),  # type: ignore[arg-type]
        Tr_velo_to_cam=matrix("Tr_velo_to_cam"),  # type: ignore[arg-type]
        P0=matrix("P0"),
        P1=matrix("P1"),
        P3=matrix("P3"),
        Tr_imu_to_velo=matrix("Tr_imu_to_velo"),
    )


def _format_numbers(values: np.ndarray) -> str:
    return " ".join(_shortest(v) for v in np.asarray(values).reshape(-1))


def write_calib(path: str | Path, calib: Calibration) -> None:
    lines = [f"{key}: {_format_numbers(getattr(calib, key))}" for key in _CALIB_KEYS]
    _write_text(path, "\n".join(lines) + "\n")


# --- labels and results --------------------------------------------------------


def parse_labels(text: str, source: str = "<string>") -> ObjectLabels:
    """Parse KITTI label lines (15 fields) or result lines (16: plus a score).

    Raises :class:`DataError` naming ``source`` and the line for a wrong field
    count, a non-numeric, NaN or infinite field, a negative 3D size or an
    inverted 2D box (right < left or bottom < top), so that a bad result file
    fails here instead of in the geometry, or by silently changing the AP.
    ``DontCare`` rows keep KITTI's placeholders (sizes -1) and skip the size test.
    """
    numbered = [(n, line.split()) for n, line in enumerate(text.splitlines(), 1) if line.strip()]
    rows = [row for _, row in numbered]
    if not rows:
        return ObjectLabels.empty()
    counts = {len(row) for row in rows}
    if not counts <= {LABEL_FIELDS, LABEL_FIELDS + 1} or len(counts) != 1:
        raise DataError(
            f"{source}: label lines must all have {LABEL_FIELDS} or {LABEL_FIELDS + 1} fields, "
            f"got {sorted(counts)}"
        )
    numbers = np.empty((len(rows), len(rows[0]) - 1))
    for k, (line_no, row) in enumerate(numbered):
        try:
            numbers[k] = [float(v) for v in row[1:]]
        except ValueError as exc:
            raise DataError(f"{source}, line {line_no}: non-numeric label field: {exc}") from None
    for k, (line_no, row) in enumerate(numbered):
        values = numbers[k]
        if not np.all(np.isfinite(values)):
            raise DataError(f"{source}, line {line_no}: a field is NaN or infinite")
        left, top, right, bottom = values[3:7]
        if right < left or bottom < top:
            raise DataError(
                f"{source}, line {line_no}: inverted 2D box (left {left:g}, top {top:g}, "
                f"right {right:g}, bottom {bottom:g})"
            )
        if row[0] != "DontCare" and np.any(values[7:10] < 0):
            raise DataError(
                f"{source}, line {line_no}: negative 3D size (h, w, l) = "
                f"({values[7]:g}, {values[8]:g}, {values[9]:g})"
            )
    return ObjectLabels(
        type=np.array([row[0] for row in rows]),
        truncated=numbers[:, 0],
        occluded=numbers[:, 1].astype(np.int64),
        alpha=numbers[:, 2],
        bbox=numbers[:, 3:7],
        dimensions=numbers[:, 7:10],
        location=numbers[:, 10:13],
        rotation_y=numbers[:, 13],
        score=numbers[:, 14] if numbers.shape[1] == LABEL_FIELDS else None,
    )


def read_labels(path: str | Path) -> ObjectLabels:
    path = Path(path)
    return parse_labels(path.read_text(), source=str(path))


def format_labels(labels: ObjectLabels) -> str:
    """KITTI label lines (result lines when the labels carry a score)."""
    lines = []
    for i in range(len(labels)):
        numbers = [
            labels.truncated[i],
            *labels.bbox[i],
            *labels.dimensions[i],
            *labels.location[i],
            labels.rotation_y[i],
        ]
        truncated, *rest = (_shortest(v) for v in numbers)
        fields = [
            str(labels.type[i]),
            truncated,
            str(int(labels.occluded[i])),
            _shortest(labels.alpha[i]),
            *rest,
        ]
        if labels.score is not None:
            fields.append(_shortest(labels.score[i]))
        lines.append(" ".join(fields))
    return "".join(line + "\n" for line in lines)


def write_labels(path: str | Path, labels: ObjectLabels) -> None:
    _write_text(path, format_labels(labels))


# --- images, point clouds, meta ------------------------------------------------


def read_image(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"), dtype=np.uint8).copy()


def write_image(path: str | Path, rgb: np.ndarray) -> None:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    # No compression-level randomness: PNG from PIL is deterministic for given pixels.
    _atomic_write(path, lambda handle: Image.fromarray(rgb).save(handle, format="PNG"))


def read_velodyne(path: str | Path) -> np.ndarray:
    """(N, 4) float32 ``x, y, z, intensity`` in the LiDAR frame."""
    data = np.fromfile(path, dtype=np.float32)
    if data.size % 4:
        raise ValueError(f"{path}: {data.size} floats is not a multiple of 4")
    return data.reshape(-1, 4)


def write_velodyne(path: str | Path, points: np.ndarray) -> None:
    points = np.ascontiguousarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"points must be (N, 4), got {points.shape}")
    _atomic_write(path, lambda handle: handle.write(points.tobytes()))


def read_meta(path: str | Path) -> FrameMeta:
    data = json.loads(Path(path).read_text())
    known = set(FrameMeta.__dataclass_fields__)
    unknown = set(data) - known
    if unknown:
        raise ValueError(f"{path}: unknown meta keys {sorted(unknown)}; known: {sorted(known)}")
    return FrameMeta(**data)


def write_meta(path: str | Path, meta: FrameMeta) -> None:
    payload = asdict(meta)
    payload["lidar_hits"] = list(meta.lidar_hits)
    _write_text(path, json.dumps(payload, indent=1, sort_keys=True) + "\n")


# --- split lists ---------------------------------------------------------------


def read_split(root: str | Path, name: str) -> list[str]:
    path = Path(root) / "ImageSets" / f"{name}.txt"
    if not path.is_file():
        raise FileNotFoundError(f"no split list {path}")
    return [line.strip() for line in path.read_text().splitlines() if line.strip()]


def write_split(root: str | Path, name: str, frame_ids: list[str]) -> None:
    _write_text(Path(root) / "ImageSets" / f"{name}.txt", "".join(f"{i}\n" for i in frame_ids))


# --- predictions ---------------------------------------------------------------


@dataclass(frozen=True)
class PredictionBounds:
    """Bounds beside a KITTI result file: (K, 8, 3) arrays and (K,) vectors."""

    corners: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    nmi: np.ndarray
    mau: np.ndarray

    def __post_init__(self) -> None:
        k = len(np.asarray(self.nmi).reshape(-1))
        for name in ("corners", "lower", "upper"):
            array = np.asarray(getattr(self, name), dtype=np.float64).reshape(k, 8, 3)
            object.__setattr__(self, name, array)
        for name in ("nmi", "mau"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), np.float64).reshape(k))

    def __len__(self) -> int:
        return len(self.nmi)


def read_bounds(path: str | Path) -> PredictionBounds:
    """The bounds of ``PRED/<id>.npz``; DataError naming the file when it is unreadable,
    lacks a field or holds fields of the wrong sizes."""
    try:
        with np.load(path) as data:
            missing = {"corners", "lower", "upper", "nmi", "mau"} - set(data.files)
            if missing:
                raise DataError(f"{path}: bounds file lacks {sorted(missing)}")
            arrays = {key: data[key] for key in ("corners", "lower", "upper", "nmi", "mau")}
    except DataError:
        raise
    except (OSError, ValueError, EOFError) as exc:
        raise DataError(f"{path}: cannot read the prediction file: {exc}") from None
    try:
        return PredictionBounds(**arrays)
    except ValueError as exc:
        raise DataError(f"{path}: bounds of mismatched sizes: {exc}") from None


def read_split_bounds(
    pred_dir: str | Path, frame_ids: Sequence[str], detections: Sequence[ObjectLabels]
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Lower and upper (K_i, 8, 3) bounds of each frame's result rows, from ``PRED/<id>.npz``.

    ``detections`` are the frames' result files as read; a frame without
    detections may lack its bounds file (no rows), any other may not.
    """
    pred_dir = Path(pred_dir)
    lower, upper = [], []
    for frame_id, dt in zip(frame_ids, detections, strict=True):
        path = pred_dir / f"{frame_id}.npz"
        if not path.is_file() and not len(dt):
            lower.append(np.zeros((0, 8, 3)))
            upper.append(np.zeros((0, 8, 3)))
            continue
        if not path.is_file():
            raise ValueError(f"{path}: no bounds file for the {len(dt)} result rows of {frame_id}")
        bounds = read_bounds(path)
        if len(bounds) != len(dt):
            raise ValueError(f"{path}: {len(bounds)} bounds rows but {len(dt)} result rows")
        lower.append(bounds.lower)
        upper.append(bounds.upper)
    return lower, upper


PER_FRAME_FIELDS = ("clear_range_m", "corridor_edges_m", "condition")
"""Per-frame arrays of a ``PRED/<id>.npz`` beside the per-row bounds."""


@dataclass(frozen=True)
class FrameClearRange:
    """The per-frame fields of a prediction file: ``clear_range_m`` (C,) metres forward,
    ``corridor_edges_m`` (C + 1,) camera x, metres; ``condition`` (F,) features."""

    clear_range_m: np.ndarray
    corridor_edges_m: np.ndarray
    condition: np.ndarray


def read_clear_range(path: str | Path) -> FrameClearRange | None:
    """The clear range of ``PRED/<id>.npz``, or None where it holds none.

    None when the file has none of :data:`PER_FRAME_FIELDS` (written before
    they existed) or an empty clear range (a detector without one). Raises
    :class:`~detector.errors.DataError`, one line naming the file, when it is
    unreadable, has some of the fields but not all, or holds a clear range
    that is not ``C >= 1`` finite ranges ``>= 0`` with ``C + 1`` finite,
    strictly increasing edges, or a condition that is not a finite vector.
    """
    try:
        with np.load(path) as data:
            present = [k for k in PER_FRAME_FIELDS if k in data.files]
            arrays = {k: np.asarray(data[k]) for k in present}
    except (OSError, ValueError, EOFError) as exc:
        raise DataError(f"{path}: cannot read the prediction file: {exc}") from None
    if not present:
        return None
    if len(present) != len(PER_FRAME_FIELDS):
        absent = [k for k in PER_FRAME_FIELDS if k not in present]
        raise DataError(f"{path}: has {', '.join(present)} but lacks {', '.join(absent)}")
    for key, array in arrays.items():
        if array.ndim != 1 or array.dtype.kind not in "fiu":
            raise DataError(
                f"{path}: {key} must be a 1-D numeric array, got shape {array.shape} {array.dtype}"
            )
    ranges = arrays["clear_range_m"].astype(np.float64)
    edges = arrays["corridor_edges_m"].astype(np.float64)
    condition = arrays["condition"].astype(np.float64)
    if not np.all(np.isfinite(condition)):
        raise DataError(f"{path}: condition must be finite, got {condition.tolist()}")
    if len(ranges) == 0:
        if len(edges):
            raise DataError(f"{path}: corridor_edges_m has {len(edges)} entries but no clear range")
        return None
    if len(edges) != len(ranges) + 1:
        raise DataError(
            f"{path}: corridor_edges_m must have C + 1 = {len(ranges) + 1} entries for "
            f"{len(ranges)} clear ranges, got {len(edges)}"
        )
    if not (np.all(np.isfinite(edges)) and np.all(np.diff(edges) > 0)):
        raise DataError(
            f"{path}: corridor_edges_m must be finite and strictly increasing, got {edges.tolist()}"
        )
    if not (np.all(np.isfinite(ranges)) and np.all(ranges >= 0)):
        raise DataError(f"{path}: clear_range_m must be finite and >= 0, got {ranges.tolist()}")
    return FrameClearRange(clear_range_m=ranges, corridor_edges_m=edges, condition=condition)


def write_bounds(
    path: str | Path,
    bounds: PredictionBounds,
    per_frame: dict[str, np.ndarray] | None = None,
) -> None:
    """``PRED/<id>.npz``: the bounds and, when given, the :data:`PER_FRAME_FIELDS`."""
    arrays = {key: getattr(bounds, key) for key in ("corners", "lower", "upper", "nmi", "mau")}
    for key, value in (per_frame or {}).items():
        if key not in PER_FRAME_FIELDS:
            raise ValueError(f"unknown per-frame field {key!r}; known: {PER_FRAME_FIELDS}")
        arrays[key] = np.asarray(value, dtype=np.float64).reshape(-1)
    _atomic_write(path, lambda handle: np.savez(handle, **arrays))


def detections_to_labels(detections: Detections, calib: Calibration) -> ObjectLabels:
    """KITTI result rows (type Car, unknown truncation/occlusion) for detections."""
    from detector.boxes.geometry import alpha_from_box

    boxes = detections.boxes
    k = len(detections)
    return ObjectLabels(
        type=np.full(k, "Car"),
        truncated=np.full(k, -1.0),
        occluded=np.full(k, -1, dtype=np.int64),
        alpha=alpha_from_box(boxes) if k else np.zeros(0),
        bbox=detections.bbox,
        dimensions=boxes[:, :3],
        location=boxes[:, 3:6],
        rotation_y=boxes[:, 6],
        score=detections.score,
    )


def write_predictions(
    pred_dir: str | Path, frame_id: str, detections: Detections, calib: Calibration
) -> None:
    """``PRED/<id>.txt`` (KITTI results) and ``PRED/<id>.npz`` (bounds, same row order,
    and the frame's clear range, corridor edges and condition features)."""
    pred_dir = Path(pred_dir)
    write_labels(pred_dir / f"{frame_id}.txt", detections_to_labels(detections, calib))
    write_bounds(
        pred_dir / f"{frame_id}.npz",
        PredictionBounds(
            corners=detections.corners,
            lower=detections.lower,
            upper=detections.upper,
            nmi=detections.nmi,
            mau=detections.mau,
        ),
        {key: getattr(detections, key) for key in PER_FRAME_FIELDS},
    )


# --- whole datasets ------------------------------------------------------------


class KittiDataset:
    """A KITTI-layout folder (sandbox or real KITTI), read frame by frame."""

    def __init__(self, root: str | Path, split: str = "training") -> None:
        self.root = Path(root)
        self.split = split
        if not (self.root / split).is_dir():
            raise FileNotFoundError(f"{self.root} has no {split}/ folder (not a KITTI layout)")

    def ids(self, split: str | None = None) -> list[str]:
        """Frame ids of an ImageSets list, or of every label file when ``split`` is None."""
        if split is not None:
            return read_split(self.root, split)
        folder = self.root / self.split / "image_2"
        return sorted(p.stem for p in folder.glob("*.png"))

    def paths(self, frame_id: str) -> FramePaths:
        return frame_paths(self.root, frame_id, self.split)

    def labels(self, frame_id: str) -> ObjectLabels | None:
        path = self.paths(frame_id).label
        return read_labels(path) if path.is_file() else None

    def meta(self, frame_id: str) -> FrameMeta | None:
        path = self.paths(frame_id).meta
        return read_meta(path) if path.is_file() else None

    def frame(self, frame_id: str) -> Frame:
        paths = self.paths(frame_id)
        for required in (paths.image, paths.velodyne, paths.calib):
            if not required.is_file():
                raise FileNotFoundError(f"frame {frame_id}: missing {required}")
        return Frame(
            frame_id=frame_id,
            image=read_image(paths.image),
            points=read_velodyne(paths.velodyne),
            calib=read_calib(paths.calib),
            labels=self.labels(frame_id),
            meta=self.meta(frame_id),
        )

    def frames(self, split: str | None = None) -> Iterator[Frame]:
        for frame_id in self.ids(split):
            yield self.frame(frame_id)


def write_frame(root: str | Path, frame: Frame) -> FramePaths:
    """Write every file of one frame into a KITTI-layout folder."""
    paths = frame_paths(root, frame.frame_id)
    write_image(paths.image, frame.image)
    write_velodyne(paths.velodyne, frame.points)
    write_calib(paths.calib, frame.calib)
    write_labels(paths.label, frame.labels if frame.labels is not None else ObjectLabels.empty())
    if frame.meta is not None:
        write_meta(paths.meta, frame.meta)
    return paths
