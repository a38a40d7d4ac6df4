"""The traffic mirrored into a pybullet world, for the camera and the LiDAR.

Each ``Scene`` owns one pybullet client in DIRECT mode (every call passes its
``physicsClientId``; the global default client is never used), so several
scenes, e.g. vector-env workers, never see each other. Nothing is simulated:
``sync`` only places bodies where the traffic says they are.

World frame as in ``mcff_gym.world.traffic`` (z up, x along the road, y left).
Contents:

- a "treadmill" that follows the ego along x in steps of the dash period (so
  that the markings stand still in the world): a 10 km wide collision slab
  with its top at z = 0 (what the LiDAR hits between cars), and, with
  ``road_renderer="tinyrenderer"``, visual-only ground, asphalt and lane
  markings spanning ``[-road_behind_m, road_ahead_m]`` (by default the camera
  draws that road in closed form instead: ``mcff_gym.sensing.road_image``);
- one body per vehicle other than the ego (the sensors sit inside the ego,
  which therefore has no body), made of the boxes of
  ``mcff_gym.world.vehicle_shape.car_parts`` for that vehicle's size and coloured
  from ``TrafficState.color_rgb``; created on first sight, removed when the
  vehicle leaves the state.

pybullet keeps the shapes of removed bodies until the world is reset, so the
scene resets its world (and rebuilds the road) when every vehicle has been
replaced, i.e. on a new episode, or once ``max_bodies_per_world`` bodies have
been created; memory stays flat over any number of episodes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet

from detector.errors import ConfigError
from mcff_gym.sensing.road_image import ROAD_RENDERERS, RoadLayout, snap
from mcff_gym.world.traffic import LANE_WIDTH_M, TrafficState
from mcff_gym.world.vehicle_shape import PART_NAMES, car_parts

MARKING_STYLES = ("dashed", "solid", "none")

MAX_SHAPES_PER_ARRAY = 16
"""pybullet 3.2.7 crashes (segfault) on a ``create*ShapeArray`` of more than 16 shapes."""

_CABIN_TINT_RGB = np.array([0.12, 0.14, 0.17])
_WHEEL_RGB = (0.04, 0.04, 0.04, 1.0)
_MARKING_HEIGHT_M = 0.01
_ROAD_THICKNESS_M = 0.02
_HIDDEN_VISUAL_DEPTH_M = 100.0
_GROUND_DROP_M = 0.01
_GROUND_HALF_SIZE_M = 5000.0


@dataclass(frozen=True)
class SceneConfig:
    """Road layout and look. ``lanes_count`` and ``lane_width_m`` must match the traffic's."""

    lanes_count: int = 3
    """Number of lanes, >= 1 (``TrafficConfig.lanes_count``)."""
    lane_width_m: float = LANE_WIDTH_M
    """Lane width, > 0 (highway-env's straight road: 4 m)."""
    shoulder_m: float = 1.0
    """Asphalt beyond each edge line, >= 0."""
    road_ahead_m: float = 160.0
    """Drawn road ahead of the ego, > 0; keep it beyond the camera's far plane."""
    road_behind_m: float = 40.0
    """Drawn road behind the ego, >= 0."""
    marking_style: str = "dashed"
    """Lines between lanes: ``"dashed"``, ``"solid"`` or ``"none"`` (edge lines are solid)."""
    marking_width_m: float = 0.15
    """Width of every painted line, > 0."""
    dash_length_m: float = 3.0
    """Painted part of a dash, in (0, dash_period_m]."""
    dash_period_m: float = 12.0
    """Dash plus gap, > 0."""
    road_rgb: tuple[float, float, float] = (0.30, 0.30, 0.32)
    ground_rgb: tuple[float, float, float] = (0.33, 0.45, 0.25)
    marking_rgb: tuple[float, float, float] = (0.95, 0.95, 0.92)
    max_bodies_per_world: int = 512
    """Vehicle bodies created before the world is reset to free their shapes, >= 1."""
    road_renderer: str = "analytic"
    """How the camera draws the road: ``"analytic"`` (closed form, ``mcff_gym.sensing.road_image``;
    the vehicles still by TinyRenderer) or ``"tinyrenderer"`` (visual road bodies, the
    reference it is tested against). The LiDAR is unaffected."""

    def __post_init__(self) -> None:
        for name, low in (("lanes_count", 1), ("max_bodies_per_world", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
                raise ConfigError(f"SceneConfig.{name} must be an integer >= {low}, got {value!r}")
        for name in ("lane_width_m", "road_ahead_m", "marking_width_m", "dash_period_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"SceneConfig.{name} must be finite and > 0, got {value}")
        for name in ("shoulder_m", "road_behind_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"SceneConfig.{name} must be finite and >= 0, got {value}")
        if not 0 < self.dash_length_m <= self.dash_period_m:
            raise ConfigError(
                f"SceneConfig.dash_length_m must lie in (0, dash_period_m={self.dash_period_m}], "
                f"got {self.dash_length_m}"
            )
        if self.road_renderer not in ROAD_RENDERERS:
            raise ConfigError(
                f"SceneConfig.road_renderer must be one of {ROAD_RENDERERS}, "
                f"got {self.road_renderer!r}"
            )
        if self.marking_style not in MARKING_STYLES:
            raise ConfigError(
                f"SceneConfig.marking_style must be one of {MARKING_STYLES}, "
                f"got {self.marking_style!r}"
            )
        for name in ("road_rgb", "ground_rgb", "marking_rgb"):
            rgb = np.asarray(getattr(self, name), dtype=np.float64)
            if rgb.shape != (3,) or not np.all((rgb >= 0) & (rgb <= 1)):
                raise ConfigError(f"SceneConfig.{name} must be 3 values in [0, 1], got {rgb}")


def yaw_quaternions(yaw: np.ndarray) -> np.ndarray:
    """(N,) yaw about +z (radians) -> (N, 4) quaternions ``x, y, z, w`` (pybullet's order)."""
    half = 0.5 * np.asarray(yaw, dtype=np.float64)
    zero = np.zeros_like(half)
    return np.stack([zero, zero, np.sin(half), np.cos(half)], axis=-1)


def road_layout(config: SceneConfig) -> RoadLayout:
    """The road's geometry as planes and bands: what :func:`road_boxes` builds and
    ``mcff_gym.sensing.road_image`` draws."""
    cfg = config
    top = 0.5 * cfg.lane_width_m
    bottom = -(cfg.lanes_count - 0.5) * cfg.lane_width_m
    separators = tuple((top - cfg.lane_width_m * np.arange(1, cfg.lanes_count)).tolist())
    x0, x1 = -cfg.road_behind_m - cfg.dash_period_m, cfg.road_ahead_m + cfg.dash_period_m
    return RoadLayout(
        x_min=x0,
        x_max=x1,
        asphalt_center_y=0.5 * (top + bottom),
        asphalt_half_width=0.5 * (top - bottom) + cfg.shoulder_m,
        ground_half_width=0.5 * (x1 - x0),
        solid_y=(top, bottom) + (separators if cfg.marking_style == "solid" else ()),
        dashed_y=separators if cfg.marking_style == "dashed" else (),
        dash_length=cfg.dash_length_m,
        dash_period=cfg.dash_period_m,
        marking_half_width=0.5 * cfg.marking_width_m,
        marking_height=_MARKING_HEIGHT_M,
        ground_drop=_GROUND_DROP_M,
    )


def road_boxes(config: SceneConfig) -> tuple[np.ndarray, np.ndarray]:
    """The treadmill's boxes in its own frame (x along the road, origin at the ego's snap point).

    Returns ``(boxes, rgb)``: (B, 2, 3) centres and half extents, (B, 3) colours;
    ground first, then asphalt, then the painted lines; built from :func:`road_layout`.
    """
    cfg, road = config, road_layout(config)
    xc, hx = 0.5 * (road.x_min + road.x_max), 0.5 * (road.x_max - road.x_min)
    yc = road.asphalt_center_y
    boxes = [
        # Ground: wide enough to reach the horizon on either side.
        ((xc, yc, -road.ground_drop - 0.5), (road.ground_half_width, road.ground_half_width, 0.5)),
        (
            (xc, yc, -0.5 * _ROAD_THICKNESS_M),
            (hx, road.asphalt_half_width, 0.5 * _ROAD_THICKNESS_M),
        ),
    ]
    colors = [cfg.ground_rgb, cfg.road_rgb]
    half_line = (road.marking_half_width, 0.5 * road.marking_height)
    boxes += [((xc, y, half_line[1]), (hx, *half_line)) for y in road.solid_y]
    if road.dashed_y:
        period = road.dash_period
        starts = np.arange(math.floor(road.x_min / period), math.ceil(road.x_max / period))
        dash_x = (starts * period + 0.5 * road.dash_length).tolist()
        half_dash = 0.5 * road.dash_length
        boxes += [
            ((x, y, half_line[1]), (half_dash, *half_line)) for y in road.dashed_y for x in dash_x
        ]
    colors += [cfg.marking_rgb] * (len(boxes) - len(colors))
    return np.array(boxes, dtype=np.float64), np.array(colors, dtype=np.float64)


@dataclass
class _Body:
    uid: int
    key: tuple[float, ...]


class Scene:
    """A pybullet world that mirrors one ``TrafficState`` at a time."""

    def __init__(self, config: SceneConfig | None = None) -> None:
        self.config = config if config is not None else SceneConfig()
        self._client = pybullet.connect(pybullet.DIRECT)
        if self._client < 0:
            raise RuntimeError("pybullet.connect(DIRECT) failed")
        self._bodies: dict[int, _Body] = {}
        self._lut = np.full(2, -1, dtype=np.int32)
        self._created = 0
        self._road_uids: list[int] = []
        self._build_static()

    # -- lifetime -------------------------------------------------------------
    @property
    def client_id(self) -> int:
        """The pybullet client id every sensor call must pass."""
        if self._client < 0:
            raise RuntimeError("Scene is closed")
        return self._client

    @property
    def closed(self) -> bool:
        return self._client < 0

    def close(self) -> None:
        """Disconnect the pybullet client (idempotent)."""
        if self._client >= 0:
            if pybullet.isConnected(physicsClientId=self._client):
                pybullet.disconnect(physicsClientId=self._client)
            self._client = -1
            self._bodies = {}

    def __enter__(self) -> Scene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        # A forgotten scene must not keep its client (and its memory) alive.
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown may have torn pybullet down
            pass

    # -- lookup ---------------------------------------------------------------
    def vehicle_id_of_body(self, body_uid: int) -> int:
        """``TrafficState.ids`` value of a body, -1 for the road or an unknown body."""
        return int(self.vehicle_ids_of_bodies(np.asarray([body_uid]))[0])

    def vehicle_ids_of_bodies(self, body_uids: np.ndarray) -> np.ndarray:
        """Vectorised ``vehicle_id_of_body``: int array -> int32 array of the same shape."""
        # The table's first and last entries are -1, so clipping sends -1, any
        # negative and any uid past the table to "not a vehicle".
        return np.take(self._lut, np.asarray(body_uids) + 1, mode="clip")

    def body_of_vehicle(self, vehicle_id: int) -> int | None:
        """The body uid showing a vehicle, ``None`` when it has none."""
        body = self._bodies.get(int(vehicle_id))
        return None if body is None else body.uid

    @property
    def road_body_uids(self) -> tuple[int, ...]:
        """Bodies of the road treadmill (ground slab, asphalt, markings): never vehicles."""
        return tuple(self._road_uids)

    @property
    def vehicle_ids(self) -> np.ndarray:
        """Ids of the vehicles that currently have a body, sorted."""
        return np.array(sorted(self._bodies), dtype=np.int64)

    # -- sync -----------------------------------------------------------------
    def sync(self, state: TrafficState) -> None:
        """Place every vehicle of ``state`` (bodies created or removed as needed)."""
        client = self.client_id
        ids = state.ids[1:].tolist()
        keys = [
            tuple(v)
            for v in np.column_stack(
                [state.length_m[1:], state.width_m[1:], state.height_m[1:], state.color_rgb[1:]]
            ).tolist()
        ]
        survivors = [
            i
            for i, key in zip(ids, keys, strict=True)
            if i in self._bodies and self._bodies[i].key == key
        ]
        new_count = len(ids) - len(survivors)
        if (
            self._bodies and not survivors
        ) or self._created + new_count > self.config.max_bodies_per_world:
            self._reset_world()
        else:
            wanted = dict(zip(ids, keys, strict=True))
            for vid in [v for v, b in self._bodies.items() if wanted.get(v) != b.key]:
                pybullet.removeBody(self._bodies.pop(vid).uid, physicsClientId=client)
        for vid, key in zip(ids, keys, strict=True):
            if vid not in self._bodies:
                self._bodies[vid] = _Body(self._create_vehicle(key), key)
        self._rebuild_lut()

        quats = yaw_quaternions(state.heading_rad[1:]).tolist()
        xy = state.position_m[1:].tolist()
        for vid, (x, y), quat in zip(ids, xy, quats, strict=True):
            pybullet.resetBasePositionAndOrientation(
                self._bodies[vid].uid, (x, y, 0.0), quat, physicsClientId=client
            )
        snap_x = snap(float(state.position_m[0, 0]), self.config.dash_period_m)
        for uid in self._road_uids:
            pybullet.resetBasePositionAndOrientation(
                uid, (snap_x, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), physicsClientId=client
            )

    # -- building -------------------------------------------------------------
    def _reset_world(self) -> None:
        pybullet.resetSimulation(physicsClientId=self._client)
        self._bodies = {}
        self._created = 0
        self._build_static()

    def _build_static(self) -> None:
        client = self._client
        # A thick box rather than GEOM_PLANE: creating a plane body costs ~20 ms.
        ground = pybullet.createCollisionShape(
            pybullet.GEOM_BOX,
            halfExtents=(_GROUND_HALF_SIZE_M, _GROUND_HALF_SIZE_M, 0.5),
            collisionFramePosition=(0.0, 0.0, -0.5),
            physicsClientId=client,
        )
        # A body without a visual shape is drawn with its collision shape in white;
        # this slab's top coincides with the asphalt's and would win the depth test
        # once the treadmill moves. A tiny visual far below keeps it out of the image.
        hidden = pybullet.createVisualShape(
            pybullet.GEOM_BOX,
            halfExtents=(0.01, 0.01, 0.01),
            visualFramePosition=(0.0, 0.0, -_HIDDEN_VISUAL_DEPTH_M),
            physicsClientId=client,
        )
        self._road_uids = [
            pybullet.createMultiBody(0.0, ground, hidden, (0.0, 0.0, 0.0), physicsClientId=client)
        ]
        self._lut = np.full(2, -1, dtype=np.int32)
        if self.config.road_renderer != "tinyrenderer":
            return
        boxes, rgb = road_boxes(self.config)
        rgba = np.column_stack([rgb, np.ones(len(rgb))])
        for start in range(0, len(boxes), MAX_SHAPES_PER_ARRAY):
            part = slice(start, start + MAX_SHAPES_PER_ARRAY)
            visual = pybullet.createVisualShapeArray(
                shapeTypes=[pybullet.GEOM_BOX] * len(boxes[part]),
                halfExtents=boxes[part, 1].tolist(),
                visualFramePositions=boxes[part, 0].tolist(),
                rgbaColors=rgba[part].tolist(),
                physicsClientId=client,
            )
            self._road_uids.append(
                pybullet.createMultiBody(0.0, -1, visual, (0.0, 0.0, 0.0), physicsClientId=client)
            )

    def _create_vehicle(self, key: tuple[float, ...]) -> int:
        client = self._client
        length, width, height = key[:3]
        color = np.asarray(key[3:6])
        parts = car_parts(length, width, height)
        cabin = np.clip(0.35 * color + _CABIN_TINT_RGB, 0.0, 1.0)
        colors = [(*color, 1.0), (*cabin, 1.0)] + [_WHEEL_RGB] * (len(PART_NAMES) - 2)
        n = len(PART_NAMES)
        collision = pybullet.createCollisionShapeArray(
            shapeTypes=[pybullet.GEOM_BOX] * n,
            halfExtents=parts[:, 1].tolist(),
            collisionFramePositions=parts[:, 0].tolist(),
            physicsClientId=client,
        )
        visual = pybullet.createVisualShapeArray(
            shapeTypes=[pybullet.GEOM_BOX] * n,
            halfExtents=parts[:, 1].tolist(),
            visualFramePositions=parts[:, 0].tolist(),
            rgbaColors=[list(c) for c in colors],
            physicsClientId=client,
        )
        self._created += 1
        return pybullet.createMultiBody(
            0.0, collision, visual, (0.0, 0.0, -100.0), physicsClientId=client
        )

    def _rebuild_lut(self) -> None:
        top = max((b.uid for b in self._bodies.values()), default=-1)
        lut = np.full(top + 3, -1, dtype=np.int32)
        for vid, body in self._bodies.items():
            lut[body.uid + 1] = vid
        self._lut = lut
