"""Sensor throughput through the project's code beside raw pybullet calls.

    python bench/sensors.py [--json OUT] [--frames N] [--repeats R]

On one traffic scene (highway-env traffic synced into a pybullet Scene) this
measures camera frames/s through ``Camera.render`` beside raw
``getCameraImage`` calls with the same matrices and lighting, both on a scene
whose road TinyRenderer draws (``road_renderer="tinyrenderer"``), and the
default camera (the road in closed form, the vehicles by TinyRenderer) against
the same raw calls, i.e. against TinyRenderer drawing the same image; and LiDAR
rays/s through ``Lidar.scan`` beside raw ``rayTestBatch`` calls on the same
rays with the ``"pybullet"`` caster, and prints the overhead ratios (target:
under 15%); it also times the default ``"analytic"`` caster on the same scan
against the same raw calls (its speed-up). The two sides
alternate in blocks and each reports its fastest block, so that other load on
the machine hits both alike.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from collections.abc import Callable

import numpy as np
import pybullet

from mcff_gym.sensing.camera import Camera, CameraConfig
from mcff_gym.sensing.lidar import RAY_BATCH_SIZE, Lidar, LidarConfig
from mcff_gym.sensing.rig import RigConfig
from mcff_gym.world.scene import Scene, SceneConfig
from mcff_gym.world.traffic import Traffic, TrafficConfig


def compare(
    ours: Callable[[], object], raw: Callable[[], object], calls: int, repeats: int
) -> tuple[float, float]:
    """Per-call seconds of each: the fastest of ``repeats`` blocks of ``calls`` calls.

    Blocks alternate between the two sides, so that bursts of load from other
    processes hit both alike; the fastest block is the least disturbed one.
    """
    ours(), raw()  # warm-up: renderer caches, first-call allocations
    best = {"ours": float("inf"), "raw": float("inf")}
    for _ in range(repeats):
        for name, fn in (("raw", raw), ("ours", ours)):
            start = time.perf_counter()
            for _ in range(calls):
                fn()
            best[name] = min(best[name], (time.perf_counter() - start) / calls)
    return best["ours"], best["raw"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", metavar="OUT", help="also write the figures to this JSON file")
    parser.add_argument("--frames", type=int, default=10, help="calls per block (default 10)")
    parser.add_argument("--repeats", type=int, default=15, help="blocks per side (default 15)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.frames < 1 or args.repeats < 1:
        parser.error("--frames and --repeats must be >= 1")

    # -- build one traffic scene -----------------------------------------------------------
    traffic = Traffic(TrafficConfig())
    state = traffic.reset(np.random.default_rng(args.seed))
    for _ in range(3):
        state = traffic.step(1)
    scene = Scene(SceneConfig(road_renderer="tinyrenderer"))
    scene.sync(state)
    analytic_scene = Scene(SceneConfig(road_renderer="analytic"))
    analytic_scene.sync(state)
    rig = RigConfig()
    camera = Camera(CameraConfig(), rig)
    lidar = Lidar(dataclasses.replace(LidarConfig(), caster="pybullet"), rig)
    analytic = Lidar(LidarConfig(caster="analytic"), rig)
    client = scene.client_id
    pose = state.ego_pose

    # -- camera ----------------------------------------------------------------------------
    cfg = camera.config
    view, projection = camera.pybullet_matrices(pose)

    def raw_camera() -> object:
        return pybullet.getCameraImage(
            cfg.width_px,
            cfg.height_px,
            viewMatrix=view,
            projectionMatrix=projection,
            lightDirection=cfg.light_direction,
            lightColor=(1.0, 1.0, 1.0),
            shadow=0,
            lightAmbientCoeff=cfg.ambient,
            lightDiffuseCoeff=cfg.diffuse,
            lightSpecularCoeff=cfg.specular,
            renderer=pybullet.ER_TINY_RENDERER,
            physicsClientId=client,
        )

    cam_ours, cam_raw = compare(
        lambda: camera.render(scene, state), raw_camera, args.frames, args.repeats
    )
    cam_analytic, cam_analytic_raw = compare(
        lambda: camera.render(analytic_scene, state), raw_camera, args.frames, args.repeats
    )

    # -- LiDAR -----------------------------------------------------------------------------
    _, ray_from, ray_to = lidar.rays_world(pose)
    threads = lidar.config.num_threads

    def raw_lidar() -> object:
        return [
            pybullet.rayTestBatch(
                ray_from[i : i + RAY_BATCH_SIZE],
                ray_to[i : i + RAY_BATCH_SIZE],
                numThreads=threads,
                physicsClientId=client,
            )
            for i in range(0, len(ray_to), RAY_BATCH_SIZE)
        ]

    lidar_ours, lidar_raw = compare(
        lambda: lidar.scan(scene, state), raw_lidar, args.frames, args.repeats
    )
    analytic_s, analytic_raw = compare(
        lambda: analytic.scan(scene, state), raw_lidar, args.frames, args.repeats
    )
    points = len(lidar.scan(scene, state))
    scene.close()
    analytic_scene.close()
    traffic.close()

    rays = lidar.config.rays
    figures = {
        "machine": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "scene": {"vehicles": len(state) - 1, "seed": args.seed},
        "camera": {
            "resolution": [cfg.width_px, cfg.height_px],
            "renderer": "ER_TINY_RENDERER",
            "project_fps": 1.0 / cam_ours,
            "raw_fps": 1.0 / cam_raw,
            "overhead": cam_ours / cam_raw - 1.0,
            "analytic_road_fps": 1.0 / cam_analytic,
            "analytic_road_speedup_vs_raw": cam_analytic_raw / cam_analytic,
        },
        "lidar": {
            "rays_per_scan": rays,
            "points_per_scan": points,
            "num_threads": threads,
            "project_rays_per_s": rays / lidar_ours,
            "raw_rays_per_s": rays / lidar_raw,
            "overhead": lidar_ours / lidar_raw - 1.0,
            "analytic_rays_per_s": rays / analytic_s,
            "analytic_speedup_vs_raw": analytic_raw / analytic_s,
        },
        "target_overhead": 0.15,
        "calls_per_block": args.frames,
        "blocks": args.repeats,
    }
    c, li = figures["camera"], figures["lidar"]
    print(
        f"camera {cfg.width_px}x{cfg.height_px}: Camera.render {c['project_fps']:.1f} frames/s, "
        f"raw getCameraImage {c['raw_fps']:.1f} frames/s, overhead {100 * c['overhead']:+.1f}%"
    )
    print(
        f"camera, road in closed form: {c['analytic_road_fps']:.1f} frames/s, "
        f"{c['analytic_road_speedup_vs_raw']:.2f}x raw getCameraImage drawing the road"
    )
    print(
        f"lidar {rays} rays ({points} points): Lidar.scan {li['project_rays_per_s']:.3g} rays/s, "
        f"raw rayTestBatch {li['raw_rays_per_s']:.3g} rays/s, overhead {100 * li['overhead']:+.1f}%"
    )
    print(
        f"lidar analytic caster: {li['analytic_rays_per_s']:.3g} rays/s, "
        f"{li['analytic_speedup_vs_raw']:.2f}x raw rayTestBatch"
    )
    print("target: overhead under 15% for both")
    if args.json:
        with open(args.json, "w") as out:
            json.dump(figures, out, indent=2)


if __name__ == "__main__":
    main()
