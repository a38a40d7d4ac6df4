"""LiDAR proposals: car-sized clusters of non-ground points, projected into the image.

Pure numpy, so that a camera failure (black, dark or fogged image) still
yields proposals (docs/design.md §2, "Proposals"). The pipeline, all in the LiDAR
frame (x forward, y left, z up, metres):

1. Ground: every ``ground_stride``-th point is binned into coarse
   ``ground_cell_m`` cells; each cell with enough points contributes its
   ``ground_percentile``-th lowest height (read from a 5 cm histogram, no
   sort), as cars hide little of a 4 m cell and a low percentile lands on the
   road. A plane ``z = a x + b y + c`` is fitted to those samples by least
   squares, starting from the horizontal plane at their median and refitting
   on the samples within ``ground_inlier_m`` of the current plane (cells
   filled by a car or a wall drop out as outliers). With fewer than three
   samples the plane falls back to ``z = -sensor_height_m``. Deterministic:
   no RANSAC.
2. Points between ``ground_clearance_m`` and ``max_point_height_m`` above the
   plane, inside ``x_range_m`` x ``y_range_m``, are kept.
3. Kept points are binned into a dense ``cell_m`` BEV occupancy grid over
   the region; 8-connected occupied cells form clusters (vectorised
   union-find with pointer jumping over the occupied cells only).
4. Clusters are kept if car-sized: at least ``min_points`` points, longest
   horizontal side of their axis-aligned extent in ``[min_footprint_m,
   max_footprint_m]``, top in ``[min_height_m, max_height_m]`` above ground.
5. Each cluster's axis-aligned box, from the ground plane under its centre
   (the clearance band cut the wheels off) to its highest point, is projected
   through the calibration, clipped at the camera's near plane and to the
   image. Clusters wholly behind the camera or outside the image are dropped.

The score of a proposal is ``n / (n + points_half_score)`` for its ``n``
points: dense clusters are surer to be objects than sparse ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from detector.boxes.geometry import corners_to_bbox2d
from detector.errors import ConfigError
from detector.frames import Calibration
from detector.proposals.proposal_set import SOURCE_LIDAR, Proposals

# Half of the 8-neighbourhood, (dx, dy) in cells: each undirected edge once.
_NEIGHBOURS = np.array([[1, -1], [1, 0], [1, 1], [0, 1]], dtype=np.int64)

_GROUND_BIN_M = 0.05
"""Height resolution of the per-cell z histograms the ground is read from."""


@dataclass(frozen=True)
class LidarProposalConfig:
    """Ground removal, clustering and filtering of LiDAR proposals (LiDAR frame, metres)."""

    x_range_m: tuple[float, float] = (-5.0, 80.0)
    """Forward extent of the region clustered; behind the camera only to catch cars beside it."""
    y_range_m: tuple[float, float] = (-40.0, 40.0)
    """Lateral extent of the region clustered (y left)."""
    ground_cell_m: float = 4.0
    """Side of the coarse cells whose low percentile samples the ground."""
    ground_percentile: float = 10.0
    """Percentile of a cell's z taken as its ground sample, in [0, 100]."""
    ground_band_m: float = 2.0
    """Half-height of the band around ``z = -sensor_height_m`` searched for the road."""
    ground_stride: int = 4
    """Every how many points the ground is estimated from (a percentile needs few)."""
    ground_min_points: int = 4
    """Points a cell needs to give a ground sample."""
    ground_inlier_m: float = 0.2
    """Distance of a ground sample to the plane under which it refits the plane."""
    ground_iterations: int = 3
    """Refits of the ground plane on its inliers."""
    sensor_height_m: float = 1.73
    """LiDAR height above a flat road, for the fallback plane ``z = -sensor_height_m``."""
    ground_clearance_m: float = 0.25
    """Points less than this above the ground plane count as ground."""
    near_clutter_cell_m: float = 0.3
    """Side of the cubic cells (LiDAR frame) in which points near the sensor are counted."""
    near_clutter_points_1m: float = 60.0
    """Non-ground points in a cell holding fewer than this over ``r ** 2`` points
    (``r`` the cell centre's range, metres) are dropped with the ground; 0 keeps all.

    A surface near the sensor is hit by a hundred rays or more a cell, a number
    that falls as ``1 / r ** 2``; fog backscatter, spread along each ray over
    metres, leaves a few (a median of 7 a cell at 1-2 m in the sandbox's fog).
    Beyond ``sqrt(near_clutter_points_1m)`` metres (7.7 m) a lone point passes."""
    max_point_height_m: float = 4.0
    """Points more than this above the ground (bridges, trees) are ignored."""
    cell_m: float = 0.4
    """Side of the BEV cells that are connected into clusters."""
    min_points: int = 8
    """Points a cluster needs to become a proposal."""
    min_footprint_m: float = 0.8
    """Shortest allowed longest horizontal side of a cluster's extent."""
    max_footprint_m: float = 7.0
    """Longest allowed longest horizontal side (drops walls, rails, buildings)."""
    min_height_m: float = 0.5
    """Lowest allowed top of a cluster above the ground."""
    max_height_m: float = 3.0
    """Highest allowed top of a cluster above the ground."""
    points_half_score: float = 30.0
    """Point count at which a proposal's score is 0.5."""
    near_m: float = 0.1
    """Camera near plane (depth, metres) at which projected boxes are clipped."""
    min_box_px: float = 2.0
    """Width and height a clipped image box needs; smaller ones lie outside the image."""

    def __post_init__(self) -> None:
        for name in ("x_range_m", "y_range_m"):
            # Configs come back from checkpoints and JSON with lists where tuples were.
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
            if len(getattr(self, name)) != 2:
                raise ConfigError(
                    f"LidarProposalConfig.{name} must be (low, high), got {getattr(self, name)}"
                )
            lo, hi = getattr(self, name)
            if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
                raise ConfigError(
                    f"LidarProposalConfig.{name} must be finite (low, high) with low < high, "
                    f"got {(lo, hi)}"
                )
        positive = (
            "ground_cell_m",
            "near_clutter_cell_m",
            "ground_band_m",
            "ground_inlier_m",
            "sensor_height_m",
            "cell_m",
            "max_footprint_m",
            "max_height_m",
            "points_half_score",
            "near_m",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(
                    f"LidarProposalConfig.{name} must be > 0, got {getattr(self, name)}"
                )
        non_negative = (
            "ground_clearance_m",
            "near_clutter_points_1m",
            "min_footprint_m",
            "min_height_m",
            "min_box_px",
        )
        for name in non_negative:
            if not getattr(self, name) >= 0:
                raise ConfigError(
                    f"LidarProposalConfig.{name} must be >= 0, got {getattr(self, name)}"
                )
        if not 0.0 <= self.ground_percentile <= 100.0:
            raise ConfigError(
                f"LidarProposalConfig.ground_percentile must lie in [0, 100], "
                f"got {self.ground_percentile}"
            )
        for name in ("ground_stride", "ground_min_points", "min_points"):
            if getattr(self, name) < 1:
                raise ConfigError(
                    f"LidarProposalConfig.{name} must be >= 1, got {getattr(self, name)}"
                )
        if self.ground_iterations < 0:
            raise ConfigError(
                f"LidarProposalConfig.ground_iterations must be >= 0, got {self.ground_iterations}"
            )
        if not self.max_point_height_m > self.ground_clearance_m:
            raise ConfigError(
                "LidarProposalConfig.max_point_height_m must be > ground_clearance_m "
                f"({self.ground_clearance_m}), got {self.max_point_height_m}"
            )
        if not self.min_footprint_m < self.max_footprint_m:
            raise ConfigError(
                f"LidarProposalConfig.min_footprint_m must be < max_footprint_m "
                f"({self.max_footprint_m}), got {self.min_footprint_m}"
            )
        if not self.min_height_m < self.max_height_m:
            raise ConfigError(
                f"LidarProposalConfig.min_height_m must be < max_height_m ({self.max_height_m}), "
                f"got {self.min_height_m}"
            )


class LidarClusters(NamedTuple):
    """C car-sized clusters in the LiDAR frame (metres).

    ``lower`` / ``upper`` (C, 3): the axis-aligned extent ``x, y, z``, with
    ``lower[:, 2]`` the ground plane under the cluster's centre; ``counts``
    (C,) points per cluster; ``ground`` (3,) the plane ``a, b, c`` of
    ``z = a x + b y + c``.
    """

    lower: np.ndarray
    upper: np.ndarray
    counts: np.ndarray
    ground: np.ndarray


def _columns(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, >=3) points -> contiguous ``x, y, z`` columns (N,) each.

    Masking 1D columns is several times faster than masking rows of an (N, 4)
    array, which is what keeps a 20k-point cloud near a millisecond.
    """
    array = np.asarray(points)
    if array.size == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    if array.ndim != 2 or array.shape[1] < 3:
        raise ValueError(f"points must have shape (N, 3) or (N, 4), got {array.shape}")
    x, y, z = np.ascontiguousarray(array[:, :3].T)
    return x, y, z


def cell_occupancy(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, side_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Cubic cells of side ``side_m`` (metres, cell edges at multiples of it).

    ``x, y, z`` (N,) LiDAR frame, metres -> ``(counts, centre_range_sq)``, each
    (N,): how many of the points share each one's cell, and the squared range
    (m^2) of that cell's centre.
    """
    if len(x) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    # Column by column: reductions over an (N, 3) array's axis 0 are several
    # times slower here than over three contiguous columns.
    cells = [np.floor(np.asarray(v) / side_m) for v in (x, y, z)]
    keys = [(c - c.min()).astype(np.int64) for c in cells]
    ny, nz = int(keys[1].max()) + 1, int(keys[2].max()) + 1
    flat = (keys[0] * ny + keys[1]) * nz + keys[2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    centre = [(c + 0.5) * side_m for c in cells]
    return counts[inverse.ravel()], centre[0] ** 2 + centre[1] ** 2 + centre[2] ** 2


def near_clutter(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, config: LidarProposalConfig
) -> np.ndarray:
    """(N,) mask of the points in sparse cells near the sensor (fog backscatter).

    ``x, y, z`` (N,) LiDAR frame, metres; the test is that of
    ``LidarProposalConfig.near_clutter_points_1m``. A cell's points share its
    fate, so the points it keeps pass it again: dropping the clutter of a cloud
    twice drops nothing more.
    """
    clutter = np.zeros(len(x), dtype=bool)
    bar, side = config.near_clutter_points_1m, config.near_clutter_cell_m
    if bar == 0.0 or len(x) == 0:
        return clutter
    # Only points whose cell centre may lie within sqrt(bar) m can fail.
    reach = np.sqrt(bar) + side * np.sqrt(3.0)
    near = np.flatnonzero(x * x + y * y + z * z < reach * reach)
    counts, range_sq = cell_occupancy(x[near], y[near], z[near], side)
    clutter[near] = counts * range_sq < bar
    return clutter


def _grid_shape(config: LidarProposalConfig, cell_m: float) -> tuple[int, int]:
    nx = int(np.ceil((config.x_range_m[1] - config.x_range_m[0]) / cell_m))
    ny = int(np.ceil((config.y_range_m[1] - config.y_range_m[0]) / cell_m))
    return nx, ny


def _grid_index(
    x: np.ndarray, y: np.ndarray, config: LidarProposalConfig, cell_m: float
) -> np.ndarray:
    """(N,) point coordinates -> (N,) flat ids of their ``cell_m`` cells, -1 outside the region."""
    nx, ny = _grid_shape(config, cell_m)
    fx = (x - config.x_range_m[0]) / cell_m
    fy = (y - config.y_range_m[0]) / cell_m
    inside = (fx >= 0) & (fx < nx) & (fy >= 0) & (fy < ny)
    ids = np.minimum(fx.astype(np.int64), nx - 1) * ny + np.minimum(fy.astype(np.int64), ny - 1)
    return np.where(inside, ids, -1)


def estimate_ground(points: np.ndarray, config: LidarProposalConfig) -> np.ndarray:
    """(N, >=3) LiDAR points -> (3,) plane ``a, b, c`` of the road ``z = a x + b y + c``.

    Low-percentile samples of coarse cells, fitted by iteratively refitted
    least squares (see the module docstring). The percentile is read from a
    per-cell histogram of z in ``_GROUND_BIN_M`` bins over ``ground_band_m``
    either side of the nominal road ``z = -sensor_height_m``, so that no sort
    of the whole cloud is needed; points outside the band or the region are
    ignored.
    """
    x, y, z = _columns(np.asarray(points)[:: config.ground_stride])
    fallback = np.array([0.0, 0.0, -config.sensor_height_m])
    z0 = -config.sensor_height_m - config.ground_band_m
    n_bins = int(np.ceil(2.0 * config.ground_band_m / _GROUND_BIN_M))
    nx, ny = _grid_shape(config, config.ground_cell_m)
    n_cells = nx * ny
    zbin = (z - z0) / _GROUND_BIN_M
    cell = _grid_index(x, y, config, config.ground_cell_m)
    usable = (cell >= 0) & (zbin >= 0) & (zbin < n_bins)
    # Unusable points land in one overflow bin past the histogram instead of being masked out.
    flat = np.where(usable, cell * n_bins + np.minimum(zbin.astype(np.int64), n_bins - 1), -1)
    hist = np.bincount(flat + 1, minlength=n_cells * n_bins + 1)[1:].reshape(n_cells, n_bins)
    counts = hist.sum(axis=1)
    sampled = np.flatnonzero(counts >= config.ground_min_points)
    if len(sampled) < 3:
        return fallback
    rank = np.maximum(np.ceil(config.ground_percentile / 100.0 * counts[sampled]), 1)
    rows = hist[sampled]
    # One flat cumsum minus each row's offset beats a row-wise cumsum by ~5x.
    cumulative = np.cumsum(rows.reshape(-1)).reshape(rows.shape)
    cumulative -= (cumulative[:, -1] - counts[sampled])[:, None]
    first = np.argmax(cumulative >= rank[:, None], axis=1)
    ix, iy = np.divmod(sampled, ny)
    samples = np.stack(
        [
            config.x_range_m[0] + (ix + 0.5) * config.ground_cell_m,
            config.y_range_m[0] + (iy + 0.5) * config.ground_cell_m,
            z0 + (first + 0.5) * _GROUND_BIN_M,
        ],
        axis=1,
    )  # (S, 3) cell centre and its ground sample
    middle = len(samples) // 2
    plane = np.array([0.0, 0.0, np.partition(samples[:, 2], middle)[middle]])
    design = np.c_[samples[:, :2], np.ones(len(samples))]
    for _ in range(config.ground_iterations):
        inlier = np.abs(design @ plane - samples[:, 2]) < config.ground_inlier_m
        if inlier.sum() < 3:
            break
        a = design[inlier]
        try:
            plane = np.linalg.solve(a.T @ a, a.T @ samples[inlier, 2])
        except np.linalg.LinAlgError:
            # Samples on one line (a single row of cells) fix no slope: keep the plane so far.
            break
    return plane


def grid_components(occupied: np.ndarray) -> np.ndarray:
    """(NX, NY) bool occupancy -> (NX, NY) int64 labels of its 8-connected components.

    Empty cells get -1; components are numbered 0..C-1 in raster order of their
    first cell (see ``cell_components``).
    """
    occupied = np.asarray(occupied, dtype=bool)
    if occupied.ndim != 2:
        raise ValueError(f"occupied must be a 2D grid, got shape {occupied.shape}")
    nx, ny = occupied.shape
    ids = np.flatnonzero(occupied)
    labels = np.full(nx * ny, -1, dtype=np.int64)
    labels[ids] = cell_components(ids, nx, ny)
    return labels.reshape(nx, ny)


def cell_components(ids: np.ndarray, nx: int, ny: int) -> np.ndarray:
    """(M,) sorted distinct flat ids ``ix * ny + iy`` of occupied cells -> (M,) labels.

    8-connected components of the occupied cells of an (NX, NY) grid, numbered
    0..C-1 in order of their first id. Union-find over the neighbour edges,
    vectorised: every round hooks the larger root of each edge onto the
    smaller one, then jumps pointers to the roots, until no edge joins two
    roots. Neighbours are found by binary search in ``ids``, so the cost
    follows the occupied cells, not the grid.
    """
    ids = np.asarray(ids, dtype=np.int64)
    m = len(ids)
    if m == 0:
        return np.zeros(0, dtype=np.int64)
    ix, iy = np.divmod(ids, ny)
    tails, heads = [], []
    for dx, dy in _NEIGHBOURS:
        jx, jy = ix + dx, iy + dy
        inside = np.flatnonzero((jx < nx) & (jy >= 0) & (jy < ny))
        target = jx[inside] * ny + jy[inside]
        pos = np.minimum(np.searchsorted(ids, target), m - 1)
        found = ids[pos] == target
        tails.append(inside[found])
        heads.append(pos[found])
    u = np.concatenate(tails)
    v = np.concatenate(heads)
    parent = np.arange(m)
    while True:
        pu, pv = parent[u], parent[v]
        joins = pu != pv
        if not joins.any():
            break
        np.minimum.at(parent, np.maximum(pu, pv)[joins], np.minimum(pu, pv)[joins])
        while True:
            jumped = parent[parent]
            if np.array_equal(jumped, parent):
                break
            parent = jumped
    # Roots are their own parents and parents only decrease, so roots sit in id order.
    is_root = parent == np.arange(m)
    return (np.cumsum(is_root) - 1)[parent]


def cluster_points(
    points: np.ndarray,
    config: LidarProposalConfig,
    ground: np.ndarray | None = None,
    clutter_removed: bool = False,
) -> LidarClusters:
    """(N, >=3) LiDAR points -> the car-sized clusters of their non-ground points.

    ``ground`` is the road plane from :func:`estimate_ground`, estimated here when
    not given (a caller that also needs it elsewhere passes it to fit it once).
    Only points above the plane and outside the near clutter
    (:func:`near_clutter`) count, so the whole cloud and the part
    :func:`detector.model.roi.non_ground_points` keeps give the same clusters.
    ``clutter_removed`` says ``points`` are that part already, whose clutter
    test would keep them all, and skips it (the detector's per-frame path).
    """
    ground = estimate_ground(points, config) if ground is None else ground
    x, y, z = _columns(points)
    empty = LidarClusters(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, dtype=np.int64), ground)
    height = z - (x * ground[0] + y * ground[1] + ground[2])
    above = np.flatnonzero(height > config.ground_clearance_m)
    kept = height[above] < config.max_point_height_m
    if not clutter_removed:
        # The clutter test counts what non_ground_points counts: every point above the plane.
        kept &= ~near_clutter(x[above], y[above], z[above], config)
    keep = above[kept]
    cell = _grid_index(x[keep], y[keep], config, config.cell_m)
    keep, cell = keep[cell >= 0], cell[cell >= 0]
    if len(keep) == 0:
        return empty
    nx, ny = _grid_shape(config, config.cell_m)
    ids, point_cell = np.unique(cell, return_inverse=True)
    label = cell_components(ids, nx, ny)[point_cell]
    counts = np.bincount(label)
    order = keep[np.argsort(label, kind="stable")]
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    sorted_xyz = np.stack([x[order], y[order], z[order]], axis=1).astype(np.float64)
    lower = np.minimum.reduceat(sorted_xyz, starts, axis=0)
    upper = np.maximum.reduceat(sorted_xyz, starts, axis=0)
    centre = 0.5 * (lower[:, :2] + upper[:, :2])
    ground_z = centre @ ground[:2] + ground[2]
    footprint = (upper[:, :2] - lower[:, :2]).max(axis=1)
    top = upper[:, 2] - ground_z
    car_sized = (
        (counts >= config.min_points)
        & (footprint >= config.min_footprint_m)
        & (footprint <= config.max_footprint_m)
        & (top >= config.min_height_m)
        & (top <= config.max_height_m)
    )
    lower = lower[car_sized]
    lower[:, 2] = ground_z[car_sized]
    return LidarClusters(lower, upper[car_sized], counts[car_sized], ground)


def extent_corners(lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """(C, 3) x (C, 3) axis-aligned extents -> (C, 8, 3) corners, same frame.

    KITTI's corner layout: four bottom corners in cyclic order, then the four
    top corners above them, so that the devkit's 12 edges are the cuboid's.
    """
    lower = np.asarray(lower, dtype=np.float64).reshape(-1, 3)
    upper = np.asarray(upper, dtype=np.float64).reshape(-1, 3)
    x = np.stack([upper[:, 0], upper[:, 0], lower[:, 0], lower[:, 0]], axis=1)
    y = np.stack([upper[:, 1], lower[:, 1], lower[:, 1], upper[:, 1]], axis=1)
    bottom = np.stack([x, y, np.repeat(lower[:, 2:3], 4, axis=1)], axis=-1)
    top = np.stack([x, y, np.repeat(upper[:, 2:3], 4, axis=1)], axis=-1)
    return np.concatenate([bottom, top], axis=1)


def lidar_proposals(
    points: np.ndarray,
    calib: Calibration,
    image_hw: tuple[int, int],
    config: LidarProposalConfig | None = None,
    ground: np.ndarray | None = None,
    clutter_removed: bool = False,
) -> Proposals:
    """(N, 4) LiDAR points -> image proposals ``SOURCE_LIDAR`` of their car-sized clusters.

    ``image_hw = (height, width)`` in pixels; boxes are clipped to ``[0, width
    - 1] x [0, height - 1]``. An empty cloud gives no proposals. ``ground`` and
    ``clutter_removed`` as in :func:`cluster_points`.
    """
    config = LidarProposalConfig() if config is None else config
    height, width = image_hw
    if height <= 0 or width <= 0:
        raise ValueError(f"image_hw must be positive (height, width), got {image_hw}")
    clusters = cluster_points(points, config, ground, clutter_removed)
    if len(clusters.counts) == 0:
        return Proposals.empty()
    corners = calib.lidar_to_rect(extent_corners(clusters.lower, clusters.upper))
    boxes = corners_to_bbox2d(corners, calib.P2, image_hw=image_hw, near_m=config.near_m)
    visible = np.isfinite(boxes).all(axis=1)
    visible[visible] = (boxes[visible, 2] - boxes[visible, 0] >= config.min_box_px) & (
        boxes[visible, 3] - boxes[visible, 1] >= config.min_box_px
    )
    counts = clusters.counts[visible]
    return Proposals(
        boxes=boxes[visible],
        scores=counts / (counts + config.points_half_score),
        source=np.full(len(counts), SOURCE_LIDAR, dtype=np.int8),
    )
