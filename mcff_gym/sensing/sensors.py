"""The ego's sensor suite: scene, camera, LiDAR and calibration, and the frame they make.

Shared by the sandbox (``mcff_gym.sandbox``) and the environment
(``mcff_gym.drive_env``), so that both produce the same frame from the same
traffic state: ``capture`` syncs the pybullet scene, renders the camera,
casts the LiDAR, labels the ground truth from the *clean* sensor buffers
(before degradation) and degrades the sensors, timing each stage.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from detector.frames import KITTI_IMAGE_HEIGHT_PX, Calibration, Frame, FrameMeta
from mcff_gym.sensing.camera import Camera, CameraConfig, CameraImage, calibration
from mcff_gym.sensing.degradation import Degradation, DegradedSensors
from mcff_gym.sensing.lidar import Lidar, LidarConfig, LidarScan
from mcff_gym.sensing.rig import RigConfig, rigid_inverse, world_from_camera
from mcff_gym.world.ground_truth import GroundTruth, geometric_view, ground_truth
from mcff_gym.world.scene import Scene, SceneConfig
from mcff_gym.world.traffic import TrafficState
from mcff_gym.world.vehicle_shape import car_parts

CAPTURE_STAGES: tuple[str, ...] = ("scene_sync", "camera", "lidar", "ground_truth", "degradation")
"""Keys of ``Capture.timings_ms``, in pipeline order."""


@dataclass(frozen=True)
class Capture:
    """One captured step.

    ``frame`` the degraded sensors with the ground-truth labels and meta;
    ``truth`` the full ground truth (before degradation); ``camera`` and
    ``scan`` the raw sensor outputs (with their id buffers); ``sensors`` the
    degraded outputs (with the per-point ids); ``timings_ms`` wall-clock
    milliseconds per ``CAPTURE_STAGES`` stage. A capture without sensors
    (``SensorSuite.capture(..., with_sensors=False)``) has ``camera``, ``scan``
    and ``sensors`` None and a frame with a (0, 0, 3) image and no points.
    """

    frame: Frame
    truth: GroundTruth
    camera: CameraImage | None
    scan: LidarScan | None
    sensors: DegradedSensors | None
    timings_ms: dict[str, float] = field(default_factory=dict)


class SensorSuite:
    """Scene, camera and LiDAR on one pybullet client (``close`` releases it).

    One client for the suite's whole life, so that many episodes do not open
    one each; ``close`` is idempotent.
    """

    def __init__(
        self,
        scene: SceneConfig | None = None,
        camera: CameraConfig | None = None,
        lidar: LidarConfig | None = None,
        rig: RigConfig | None = None,
    ) -> None:
        self.scene_config = scene if scene is not None else SceneConfig()
        self.camera_config = camera if camera is not None else CameraConfig()
        self.lidar_config = lidar if lidar is not None else LidarConfig()
        self.rig = rig if rig is not None else RigConfig()
        kinds = {
            "scene": (self.scene_config, SceneConfig),
            "camera": (self.camera_config, CameraConfig),
            "lidar": (self.lidar_config, LidarConfig),
            "rig": (self.rig, RigConfig),
        }
        for name, (value, kind) in kinds.items():
            if not isinstance(value, kind):
                raise ValueError(
                    f"SensorSuite {name} must be a {kind.__name__}, got {type(value).__name__}"
                )
        self.calib: Calibration = calibration(self.camera_config, self.rig)
        self.camera = Camera(self.camera_config, self.rig)
        self.lidar = Lidar(self.lidar_config, self.rig)
        self._parts_key: bytes | None = None
        self._parts = np.zeros((0, 0, 2, 3))
        # Last: the scene opens the pybullet client, which nothing above can leak.
        self.scene = Scene(self.scene_config)

    def _car_parts(self, state: TrafficState) -> np.ndarray:
        """(N, P, 2, 3) ``car_parts`` of ``state``'s sizes, kept while the sizes stay.

        A vehicle's size never changes, so from step to step the traffic's
        sizes change only when a vehicle comes or goes: the ground truth, the
        pixel-free view and the LiDAR share one computation, redone only then.
        """
        sizes = np.stack([state.length_m, state.width_m, state.height_m]).astype(np.float64)
        key = sizes.tobytes()
        if key != self._parts_key:
            self._parts = car_parts(sizes[0], sizes[1], sizes[2])
            self._parts_key = key
        return self._parts

    @property
    def image_scale(self) -> float:
        """Image height over KITTI's 375 px (scales the difficulty thresholds)."""
        return self.camera_config.height_px / KITTI_IMAGE_HEIGHT_PX

    @property
    def closed(self) -> bool:
        return self.scene.closed

    def capture(
        self,
        frame_id: str,
        state: TrafficState,
        degradation: Degradation,
        seed: int = 0,
        with_sensors: bool = True,
    ) -> Capture:
        """Sync, render, scan, label (before degradation), degrade: one frame of ``state``.

        ``seed`` is recorded in the frame's meta (the run's or episode's seed).
        ``with_sensors=False`` labels the frame from geometry alone
        (``ground_truth.geometric_view``): no pybullet call, no
        pixels, no points, LiDAR hits -1; for consumers of the labels only
        (the oracle perception when nothing asks for the pixels).
        """
        if not with_sensors:
            return self._capture_labels(frame_id, state, degradation, seed)
        clock = time.perf_counter
        t0 = clock()
        self.scene.sync(state)
        t1 = clock()
        image = self.camera.render(self.scene, state)
        t2 = clock()
        parts = self._car_parts(state)
        scan = self.lidar.scan(self.scene, state, parts)
        t3 = clock()
        camera_from_world = rigid_inverse(image.world_from_camera)
        truth = ground_truth(
            state, camera_from_world, self.calib, image.vehicle_id, scan.vehicle_id, parts=parts
        )
        t4 = clock()
        sensors = degradation.apply(
            image.rgb, image.depth_m, scan.points, scan.beam, scan.vehicle_id, state.time_s
        )
        t5 = clock()
        meta = FrameMeta(
            weather=sensors.preset,
            severity=float(sensors.severity),
            seed=seed,
            image_scale=self.image_scale,
            lidar_hits=tuple(int(h) for h in truth.lidar_hits),
        )
        frame = Frame(
            frame_id=frame_id,
            image=sensors.rgb,
            points=sensors.points,
            calib=self.calib,
            labels=truth.labels,
            meta=meta,
        )
        stamps = (t0, t1, t2, t3, t4, t5)
        timings = {name: 1e3 * (stamps[k + 1] - stamps[k]) for k, name in enumerate(CAPTURE_STAGES)}
        return Capture(
            frame=frame, truth=truth, camera=image, scan=scan, sensors=sensors, timings_ms=timings
        )

    def _capture_labels(
        self, frame_id: str, state: TrafficState, degradation: Degradation, seed: int
    ) -> Capture:
        t0 = time.perf_counter()
        camera_from_world = rigid_inverse(world_from_camera(state.ego_pose, self.rig))
        image_hw = (self.camera_config.height_px, self.camera_config.width_px)
        parts = self._car_parts(state)
        view = geometric_view(
            state,
            camera_from_world,
            self.calib,
            image_hw,
            far_m=self.camera_config.far_m,
            parts=parts,
        )
        truth = ground_truth(
            state,
            camera_from_world,
            self.calib,
            view.vehicle_id_mask,
            None,
            silhouettes=view.silhouettes,
            parts=parts,
        )
        t1 = time.perf_counter()
        meta = FrameMeta(
            weather=degradation.preset,
            severity=float(degradation.config.severity_at(state.time_s)),
            seed=seed,
            image_scale=self.image_scale,
            lidar_hits=tuple(int(h) for h in truth.lidar_hits),
        )
        frame = Frame(
            frame_id=frame_id,
            image=np.zeros((0, 0, 3), dtype=np.uint8),
            points=np.zeros((0, 4), dtype=np.float32),
            calib=self.calib,
            labels=truth.labels,
            meta=meta,
        )
        timings = dict.fromkeys(CAPTURE_STAGES, 0.0)
        timings["ground_truth"] = 1e3 * (t1 - t0)
        return Capture(
            frame=frame, truth=truth, camera=None, scan=None, sensors=None, timings_ms=timings
        )

    def close(self) -> None:
        """Release the pybullet client (idempotent)."""
        self.scene.close()
