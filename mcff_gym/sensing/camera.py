"""The ego's pinhole RGB camera: intrinsics, OpenGL matrices, and rendering.

Pixel convention (KITTI's and OpenCV's): pixel ``(u, v)`` = (column, row) has
its centre at integer coordinates, row 0 at the top; a point ``X`` in the
camera frame (x right, y down, z forward) lands at ``K X / z``. The
OpenGL projection below reproduces exactly that projection for TinyRenderer,
which colours pixel ``(u, v)`` by what covers the integer window point
``(u, H - 1 - v)`` (measured from the bottom-left corner, NDC mapped onto
``[0, W] x [0, H]``); so labels projected with ``P2`` fall on the pixels the
renderer draws (checked in the tests to a pixel, depth to centimetres).

Rendering always uses pybullet's TinyRenderer (a CPU rasteriser with the same
output on every machine), never the OpenGL renderer, because the detector's
calibration depends on the pixels. Lighting is fixed. With the scene's
default ``road_renderer="analytic"`` TinyRenderer draws only the vehicles and
the road under them comes from ``mcff_gym.sensing.road_image``, which reproduces
TinyRenderer's road pixels in closed form at a fraction of the cost (the
road's large quads were most of a frame); ``"tinyrenderer"`` draws the road
with TinyRenderer too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pybullet

from detector.errors import ConfigError
from detector.frames import Calibration
from mcff_gym.sensing.rig import (
    RigConfig,
    camera_from_lidar,
    ego_from_lidar,
    rigid_inverse,
    world_from_camera,
)
from mcff_gym.sensing.road_image import (
    FACE_NORMALS,
    RoadColors,
    RoadLayout,
    downward_rays,
    pixel_rays,
    road_surface_of,
    shade,
    snap,
)
from mcff_gym.world.scene import SceneConfig, road_layout

if TYPE_CHECKING:
    from mcff_gym.world.scene import Scene
    from mcff_gym.world.traffic import TrafficState

KITTI_HORIZONTAL_FOV_DEG = 2.0 * math.degrees(math.atan(1242.0 / 2.0 / 721.5377))
"""About 81.4 degrees: KITTI's image width 1242 px at its focal length 721.54 px."""

_GL_FROM_CAMERA = np.diag([1.0, -1.0, -1.0, 1.0])
"""OpenGL's eye frame (x right, y up, looking down -z) from the KITTI camera frame."""


MAX_IMAGE_PX = 4096
"""Largest camera width or height a CameraConfig takes, in pixels (4K)."""


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole camera with square pixels and a centred principal point.

    The default 416 x 128 px keeps KITTI's aspect ratio (1242 x 375) and field
    of view at a size the environment can render every step.
    """

    width_px: int = 416
    """Image width in pixels, in [1, MAX_IMAGE_PX = 4096]."""
    height_px: int = 128
    """Image height in pixels, in [1, MAX_IMAGE_PX = 4096]."""
    horizontal_fov_deg: float = KITTI_HORIZONTAL_FOV_DEG
    """Horizontal field of view between the outer pixel edges, in (0, 180) degrees."""
    near_m: float = 0.3
    """Near clipping distance along the optical axis, > 0."""
    far_m: float = 150.0
    """Far clipping distance, > near_m; pixels with no surface closer read this depth."""
    light_direction: tuple[float, float, float] = (0.4, 0.3, 1.0)
    """Direction towards the light in the world frame (fixed sun)."""
    ambient: float = 0.6
    """TinyRenderer ambient coefficient in [0, 1]."""
    diffuse: float = 0.4
    """TinyRenderer diffuse coefficient in [0, 1]."""
    specular: float = 0.05
    """TinyRenderer specular coefficient in [0, 1]."""
    sky_rgb: tuple[int, int, int] = (178, 200, 230)
    """Colour (uint8) of pixels where nothing was drawn; TinyRenderer leaves them white."""

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px"):
            value = getattr(self, name)
            # The renderer allocates several (H, W) buffers: bound them before any work.
            if (
                isinstance(value, bool)
                or not isinstance(value, int | np.integer)
                or not 1 <= value <= MAX_IMAGE_PX
            ):
                raise ConfigError(
                    f"CameraConfig.{name} must be an integer in [1, {MAX_IMAGE_PX}], got {value!r}"
                )
            object.__setattr__(self, name, int(value))
        if not 0.0 < self.horizontal_fov_deg < 180.0:
            raise ConfigError(
                "CameraConfig.horizontal_fov_deg must lie in (0, 180), "
                f"got {self.horizontal_fov_deg}"
            )
        if not (math.isfinite(self.near_m) and self.near_m > 0.0):
            raise ConfigError(f"CameraConfig.near_m must be finite and > 0, got {self.near_m}")
        if not (math.isfinite(self.far_m) and self.far_m > self.near_m):
            raise ConfigError(
                f"CameraConfig.far_m must be finite and > near_m={self.near_m}, got {self.far_m}"
            )
        light = np.asarray(self.light_direction, dtype=np.float64)
        if light.shape != (3,) or not np.all(np.isfinite(light)) or not np.any(light != 0):
            raise ConfigError(
                f"CameraConfig.light_direction must be 3 finite numbers, not all 0, got {light}"
            )
        object.__setattr__(self, "light_direction", tuple(float(v) for v in light))
        sky = np.asarray(self.sky_rgb)
        if sky.shape != (3,) or not np.all((sky >= 0) & (sky <= 255) & (sky == np.round(sky))):
            raise ConfigError(f"CameraConfig.sky_rgb must be 3 integers in [0, 255], got {sky}")
        object.__setattr__(self, "sky_rgb", tuple(int(v) for v in sky))
        for name in ("ambient", "diffuse", "specular"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"CameraConfig.{name} must lie in [0, 1], got {value}")


@dataclass(frozen=True)
class CameraImage:
    """One rendered frame.

    ``rgb`` (H, W, 3) uint8; ``depth_m`` (H, W) float32 metres along the
    optical axis (``far_m`` where nothing is closer, e.g. the sky);
    ``vehicle_id`` (H, W) int32 the ``TrafficState.ids`` of the vehicle seen in
    each pixel, -1 for road, ground and sky; ``world_from_camera`` (4, 4) the
    camera pose it was rendered from.
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    vehicle_id: np.ndarray
    world_from_camera: np.ndarray


def intrinsics(config: CameraConfig) -> np.ndarray:
    """(3, 3) intrinsic matrix K in pixels (centre-of-pixel convention, see module)."""
    fx = 0.5 * config.width_px / math.tan(math.radians(0.5 * config.horizontal_fov_deg))
    return np.array(
        [
            [fx, 0.0, 0.5 * (config.width_px - 1)],
            [0.0, fx, 0.5 * (config.height_px - 1)],
            [0.0, 0.0, 1.0],
        ]
    )


def projection_matrix(config: CameraConfig) -> np.ndarray:
    """(4, 4) OpenGL projection (row-major) matching ``intrinsics`` exactly.

    Maps the OpenGL eye frame to clip space so that, after the perspective
    divide and TinyRenderer's viewport (NDC onto ``[0, W] x [0, H]``, pixel
    ``(u, v)`` sampled at window point ``(u, H - 1 - v)``), a point lands on
    the pixel ``K X / z`` names.
    """
    k = intrinsics(config)
    w, h = config.width_px, config.height_px
    n, f = config.near_m, config.far_m
    return np.array(
        [
            [2.0 * k[0, 0] / w, 0.0, 1.0 - 2.0 * k[0, 2] / w, 0.0],
            [0.0, 2.0 * k[1, 1] / h, 2.0 * (k[1, 2] + 1.0) / h - 1.0, 0.0],
            [0.0, 0.0, -(f + n) / (f - n), -2.0 * f * n / (f - n)],
            [0.0, 0.0, -1.0, 0.0],
        ]
    )


def view_matrix(world_from_cam: np.ndarray) -> np.ndarray:
    """(4, 4) OpenGL view matrix (row-major, eye from world) of a KITTI camera pose."""
    return _GL_FROM_CAMERA @ rigid_inverse(world_from_cam)


def pybullet_matrix(matrix: np.ndarray) -> list[float]:
    """Row-major (4, 4) -> the 16 column-major floats pybullet expects."""
    return [float(v) for v in np.asarray(matrix, dtype=np.float64).T.reshape(16)]


def rgb_with_background(rgba: np.ndarray, empty: np.ndarray, background: np.ndarray) -> np.ndarray:
    """(H, W, 4) uint8 RGBA -> a fresh (H, W, 3) uint8 RGB with ``background`` where ``empty``.

    ``background``: uint32 whole RGBA pixels, (H, W) (``RoadColors.words``) or
    one word. Works on whole pixels: a masked assignment into the 3-channel
    copy took ~2 ms a frame (416 x 128, measured under load), this ~0.4 ms.
    """
    words = np.ascontiguousarray(rgba, dtype=np.uint8).view(np.uint32)[..., 0]
    filled = np.where(empty, background, words)
    return np.ascontiguousarray(filled[..., None].view(np.uint8)[..., :3])


def rgb_with_sky(rgba: np.ndarray, sky: np.ndarray, sky_rgb: np.ndarray) -> np.ndarray:
    """(H, W, 4) uint8 RGBA -> a fresh (H, W, 3) uint8 RGB with ``sky_rgb`` where ``sky`` (H, W)."""
    sky_word = np.array([*sky_rgb, 255], dtype=np.uint8).view(np.uint32)[0]
    return rgb_with_background(rgba, sky, sky_word)


def linearize_depth(z_buffer: np.ndarray, near_m: float, far_m: float) -> np.ndarray:
    """OpenGL depth-buffer values in [0, 1] -> (same shape) float32 depth in metres.

    Inverts the projection's depth mapping: ``z = f n / (f - (f - n) d)``;
    ``d = 1`` (nothing drawn) gives ``far_m``.
    """
    # float64 inside: in float32, d = 1 would land millimetres short of far_m.
    d = np.asarray(z_buffer, dtype=np.float64)
    return (far_m * near_m / (far_m - (far_m - near_m) * d)).astype(np.float32)


class Camera:
    """Renders the scene from the ego's camera.

    ``render`` expects the scene already synced to the same ``TrafficState``
    (``Scene.sync``); it reads the ego pose from row 0 of the state.
    """

    def __init__(self, config: CameraConfig | None = None, rig: RigConfig | None = None) -> None:
        self.config = config if config is not None else CameraConfig()
        self.rig = rig if rig is not None else RigConfig()
        self.intrinsics = intrinsics(self.config)
        self._projection = pybullet_matrix(projection_matrix(self.config))
        self._sky = np.array(self.config.sky_rgb, dtype=np.uint8)
        self._rays = pixel_rays(self.intrinsics, self.config.height_px, self.config.width_px)
        self._roads: dict[SceneConfig, tuple[RoadLayout, RoadColors]] = {}
        # The downward rays and their camera-frame directions, kept while the
        # camera's tilt (its rotation's last row, fixed on a level rig) stays.
        self._down_key: bytes | None = None
        self._down = np.zeros(0, dtype=np.int64)
        self._down_rays = np.zeros((0, 3))

    def _downward(self, world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(flat indices (M,), camera-frame rays (M, 3))`` of the pixels whose rays go down."""
        key = np.ascontiguousarray(world_from_cam[2, :3], dtype=np.float64).tobytes()
        if key != self._down_key:
            self._down = downward_rays(self._rays, world_from_cam)
            self._down_rays = np.ascontiguousarray(self._rays.reshape(-1, 3)[self._down])
            self._down_key = key
        return self._down, self._down_rays

    def road(self, scene_config: SceneConfig) -> tuple[RoadLayout, RoadColors]:
        """The road's geometry and its faces' flat-shaded colours under this camera's light."""
        road = self._roads.get(scene_config)
        if road is None:
            cfg = self.config
            lit = (cfg.light_direction, cfg.ambient, cfg.diffuse, cfg.specular)
            colors = RoadColors(
                asphalt=shade(np.array(scene_config.road_rgb), FACE_NORMALS, *lit),
                ground=shade(np.array(scene_config.ground_rgb), FACE_NORMALS[0], *lit),
                marking=shade(np.array(scene_config.marking_rgb), FACE_NORMALS, *lit),
                sky=self._sky,
            )
            road = self._roads[scene_config] = (road_layout(scene_config), colors)
        return road

    def pybullet_matrices(self, ego_pose: np.ndarray) -> tuple[list[float], list[float]]:
        """View and projection matrices (pybullet's column-major lists) for an ego pose."""
        return pybullet_matrix(view_matrix(world_from_camera(ego_pose, self.rig))), self._projection

    def render(self, scene: Scene, state: TrafficState) -> CameraImage:
        """Render RGB, depth and vehicle ids from the ego pose of ``state``."""
        pose = np.array([state.position_m[0, 0], state.position_m[0, 1], state.heading_rad[0]])
        world_from_cam = world_from_camera(pose, self.rig)
        cfg = self.config
        _, _, rgba, z_buffer, segmentation = pybullet.getCameraImage(
            cfg.width_px,
            cfg.height_px,
            viewMatrix=pybullet_matrix(view_matrix(world_from_cam)),
            projectionMatrix=self._projection,
            lightDirection=cfg.light_direction,
            lightColor=(1.0, 1.0, 1.0),
            shadow=0,
            lightAmbientCoeff=cfg.ambient,
            lightDiffuseCoeff=cfg.diffuse,
            lightSpecularCoeff=cfg.specular,
            renderer=pybullet.ER_TINY_RENDERER,
            physicsClientId=scene.client_id,
        )
        shape = (cfg.height_px, cfg.width_px)
        z_buffer = np.reshape(z_buffer, shape)
        nothing = z_buffer >= 1.0
        depth = linearize_depth(z_buffer, cfg.near_m, cfg.far_m)
        vehicle_id = scene.vehicle_ids_of_bodies(np.reshape(segmentation, shape))
        if scene.config.road_renderer == "analytic":
            # TinyRenderer drew the vehicles only; the road shows wherever none was drawn.
            layout, colors = self.road(scene.config)
            down, rays_cam = self._downward(world_from_cam)
            surface, road_depth = road_surface_of(
                layout,
                rays_cam @ world_from_cam[:3, :3].T,
                down,
                shape,
                world_from_cam,
                snap(pose[0], scene.config.dash_period_m),
                cfg.far_m,
            )
            rgb = rgb_with_background(np.reshape(rgba, (*shape, 4)), nothing, colors.words[surface])
            depth = np.where(nothing, road_depth, depth)
        else:
            rgb = rgb_with_sky(np.reshape(rgba, (*shape, 4)), nothing, self._sky)
        return CameraImage(
            rgb=rgb, depth_m=depth, vehicle_id=vehicle_id, world_from_camera=world_from_cam
        )


def calibration(camera_config: CameraConfig, rig_config: RigConfig) -> Calibration:
    """KITTI calibration of the sandbox's sensors.

    ``P2 = K [I | 0]`` (the camera is its own rectified frame, so
    ``R0_rect = I``; ``P0``-``P3`` all equal ``P2``), ``Tr_velo_to_cam`` from
    the rig and ``Tr_imu_to_velo`` = lidar_from_ego, i.e. the ego frame plays
    KITTI's IMU frame.
    """
    p2 = np.zeros((3, 4))
    p2[:, :3] = intrinsics(camera_config)
    return Calibration(
        P2=p2,
        R0_rect=np.eye(3),
        Tr_velo_to_cam=camera_from_lidar(rig_config)[:3],
        Tr_imu_to_velo=rigid_inverse(ego_from_lidar(rig_config))[:3],
    )
