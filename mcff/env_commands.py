"""``mcff`` subcommands of the simulation package: ``sandbox`` and ``env``.

``register(subparsers)`` adds the groups to the top-level parser that
``agents/cli.py`` builds; every leaf parser sets ``handler``, a handler
``(args) -> int`` returning the exit status. Bad arguments exit with status
2 and a message naming the argument, before any work starts. The heavy
modules (highway-env, pybullet) are imported inside the handlers, so that
``mcff --help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mcff.arguments import (
    check_writable,
    float_list,
    folder,
    non_negative_int,
    positive_int,
    usage_error,
)
from mcff_gym import PERCEPTION_MODES as PERCEPTIONS
from mcff_gym.sensing.degradation import PRESET_NAMES
from mcff_gym.sensing.raycast import CASTERS
from mcff_gym.sensing.road_image import ROAD_RENDERERS
from mcff_gym.world.traffic import TRAFFIC_BACKENDS


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``sandbox generate`` and ``env bench`` to ``mcff``'s subparsers."""
    sandbox = subparsers.add_parser("sandbox", help="synthetic KITTI-layout datasets")
    sandbox_commands = sandbox.add_subparsers(dest="sandbox_command", metavar="COMMAND")
    sandbox_commands.required = True
    generate = sandbox_commands.add_parser(
        "generate",
        help="write a KITTI-layout dataset with ground truth",
        description="Write a KITTI-layout synthetic dataset (image_2, velodyne, calib, "
        "label_2, meta, ImageSets) from the traffic simulation.",
    )
    generate.add_argument("--out", required=True, type=folder, help="output folder")
    generate.add_argument("--frames", required=True, type=positive_int, help="frames to write")
    generate.add_argument("--seed", type=non_negative_int, default=0, help="root seed (default 0)")
    generate.add_argument(
        "--weather",
        choices=PRESET_NAMES,
        default="clear",
        help="degradation preset, or 'mix' for one drawn per episode (default clear)",
    )
    generate.add_argument(
        "--weather-mix-weights",
        type=float_list,
        default=None,
        metavar="W1,...,W6",
        help="with --weather mix: the odds of clear, fog, night, rain, camera_failure, "
        "lidar_dropout (default uniform)",
    )
    generate.add_argument(
        "--overwrite", action="store_true", help="replace a non-empty output folder"
    )
    generate.add_argument(
        "--splits",
        type=_fractions,
        default=(0.7, 0.15, 0.15),
        metavar="TRAIN,CALIB,TEST",
        help="fractions of the episodes in ImageSets/{train,calib,test} (default 0.7,0.15,0.15;"
        " 0,0,1 makes a pure test set)",
    )
    generate.add_argument(
        "--lidar-caster",
        choices=CASTERS,
        default=CASTERS[0],
        help="how the LiDAR is cast (default analytic; 'pybullet' reproduces data written "
        "before the closed-form caster, byte for byte)",
    )
    generate.add_argument(
        "--road-renderer",
        choices=ROAD_RENDERERS,
        default=ROAD_RENDERERS[0],
        help="how the camera draws the road (default analytic; 'tinyrenderer' reproduces data "
        "written before the closed-form road, byte for byte)",
    )
    generate.add_argument(
        "--workers",
        type=positive_int,
        default=1,
        help="processes generating whole episodes, at most --frames; the files are the same "
        "bytes for any number (default 1)",
    )
    generate.add_argument("--json", type=Path, default=None, help="write the summary as JSON")
    generate.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    generate.set_defaults(handler=run_generate)

    env = subparsers.add_parser("env", help="the driving environment")
    env_commands = env.add_subparsers(dest="env_command", metavar="COMMAND")
    env_commands.required = True
    bench = env_commands.add_parser(
        "bench",
        help="MCFFDrive-v0 steps/s beside highway-fast-v0",
        description="Time MCFFDrive-v0 (the chosen perception, and oracle perception) beside "
        "highway-env's highway-fast-v0 in one run, with the same seeded actions; print the "
        "ratio and the per-stage breakdown of info['timings_ms'].",
    )
    bench.add_argument("--steps", type=positive_int, default=200, help="timed steps per env")
    bench.add_argument(
        "--warmup", type=non_negative_int, default=3, help="untimed steps first (default 3)"
    )
    bench.add_argument(
        "--perception", choices=PERCEPTIONS, default="mcff", help="main run (default mcff)"
    )
    bench.add_argument(
        "--no-oracle", action="store_true", help="skip the extra perception='oracle' run"
    )
    bench.add_argument(
        "--threads", type=positive_int, default=1, help="torch threads (default 1: one core)"
    )
    bench.add_argument(
        "--seed", type=non_negative_int, default=0, help="action and reset seed (default 0)"
    )
    bench.add_argument(
        "--policy", choices=("random", "idle"), default="random", help="shared action sequence"
    )
    bench.add_argument(
        "--vehicles",
        type=non_negative_int,
        default=None,
        help="other vehicles in both sims (default: each's)",
    )
    bench.add_argument(
        "--lanes", type=positive_int, default=None, help="lanes in both sims (default: each's)"
    )
    bench.add_argument(
        "--detector-checkpoint", default="default", metavar="CKPT", help="CKPT or 'default'"
    )
    bench.add_argument(
        "--road-renderer",
        choices=ROAD_RENDERERS,
        default=ROAD_RENDERERS[0],
        help="how the camera draws the road (default analytic)",
    )
    bench.add_argument(
        "--traffic-backend",
        choices=TRAFFIC_BACKENDS,
        default="vector",
        help="who steps MCFFDrive-v0's traffic (default vector; highway-env: its own Python "
        "vehicles, as highway-fast-v0 does)",
    )
    bench.add_argument(
        "--train-throughput",
        action="store_true",
        help="also time SB3 PPO training (env steps/s with updates) on both envs, with 1 env "
        "and with --train-workers SubprocVecEnv workers",
    )
    bench.add_argument(
        "--train-steps", type=positive_int, default=1024, help="timed training steps (1024)"
    )
    bench.add_argument(
        "--train-n-steps", type=positive_int, default=128, help="PPO rollout per env (128)"
    )
    bench.add_argument(
        "--train-workers", type=positive_int, default=2, help="SubprocVecEnv workers (2)"
    )
    bench.add_argument("--json", type=Path, default=None, metavar="OUT", help="write figures here")
    bench.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    bench.set_defaults(handler=run_env_bench)


def _fractions(text: str) -> tuple[float, float, float]:
    values = float_list(text)
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"expected three fractions TRAIN,CALIB,TEST, got {text!r}")
    return values  # type: ignore[return-value]


def run_generate(args: argparse.Namespace) -> int:
    """``mcff sandbox generate``: validate everything, then write the dataset."""
    from mcff_gym.sandbox import SandboxConfig, check_out_dir, generate
    from mcff_gym.sensing.lidar import LidarConfig
    from mcff_gym.world.scene import SceneConfig

    command = "sandbox generate"
    if args.json is not None and args.json.is_dir():
        return usage_error(command, f"argument --json: {str(args.json)!r} is a folder")
    if args.workers > args.frames:
        return usage_error(
            command,
            f"argument --workers: at most --frames ({args.frames}), got {args.workers}",
        )
    try:
        config = SandboxConfig(
            frames=args.frames,
            seed=args.seed,
            weather=args.weather,
            **(
                {}
                if args.weather_mix_weights is None
                else {"weather_mix_weights": args.weather_mix_weights}
            ),
            split_fractions=args.splits,
            lidar=LidarConfig.dense(caster=args.lidar_caster),
            scene=SceneConfig(road_renderer=args.road_renderer),
        )
    except ValueError as exc:
        return usage_error(command, str(exc))
    try:
        check_out_dir(args.out, args.overwrite)
    except ValueError as exc:
        return usage_error(command, f"argument --out: {exc}")
    if args.json is not None:
        check_writable(args.json, "--json")

    summary = generate(
        args.out,
        config,
        overwrite=args.overwrite,
        progress=not args.no_progress,
        workers=args.workers,
    )
    if summary.replaced:
        print(f"replaced the sandbox dataset that was in {summary.out_dir}")
    print(
        f"wrote {summary.frames} frames ({summary.episodes} episodes, {summary.objects} objects) "
        f"to {summary.out_dir} in {summary.elapsed_s:.1f} s ({summary.frames_per_s:.2f} frames/s)"
    )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary.to_dict(), indent=1, sort_keys=True) + "\n")
    return 0


def _write_json(path: Path, payload: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=1, sort_keys=True) + "\n")


def _format_stages(stages: dict[str, float]) -> str:
    return ", ".join(f"{name} {ms:.2f}" for name, ms in stages.items())


def run_env_bench(args: argparse.Namespace) -> int:
    """``mcff env bench``: parse, time the three envs (and training), print, save."""
    from mcff_gym.env_bench import EnvBenchConfig, run_bench

    command = "env bench"
    if args.json is not None and args.json.is_dir():
        return usage_error(command, f"argument --json: {str(args.json)!r} is a folder")
    if args.json is not None:
        check_writable(args.json, "--json")
    try:
        config = EnvBenchConfig(
            steps=args.steps,
            warmup=args.warmup,
            perception=args.perception,
            compare_oracle=not args.no_oracle,
            threads=args.threads,
            seed=args.seed,
            policy=args.policy,
            vehicles_count=args.vehicles,
            lanes_count=args.lanes,
            detector_checkpoint=args.detector_checkpoint,
            env_kwargs={
                "road_renderer": args.road_renderer,
                "traffic_backend": args.traffic_backend,
            },
            train_throughput=args.train_throughput,
            train_steps=args.train_steps,
            train_n_steps=args.train_n_steps,
            train_workers=args.train_workers,
        )
    except ValueError as exc:
        return usage_error(command, str(exc))
    if config.perception != "oracle":
        from agents.demo import MissingCheckpointError, check_checkpoint

        try:
            check_checkpoint(config.detector_checkpoint)
        except MissingCheckpointError as exc:
            print(f"mcff {command}: {exc}", file=sys.stderr)
            return 1

    extractor = None
    if config.train_throughput:
        # The agents' extractor, as `mcff agent train` uses it (mcff_gym cannot import agents).
        from agents.features import ObjectSetExtractor

        extractor = ObjectSetExtractor
    result = run_bench(config, progress=not args.no_progress, features_extractor=extractor)
    runs = [result.highway_fast, result.mcff] + ([result.oracle] if result.oracle else [])
    print(f"{config.steps} steps each, torch threads {config.threads}, policy {config.policy}")
    for run in runs:
        name = run.env_id if run.perception is None else f"{run.env_id} ({run.perception})"
        print(f"  {name:<30} {run.steps_per_s:8.2f} steps/s  {run.ms_per_step:8.2f} ms/step")
        if run.stages_ms:
            print(f"    stages ms: {_format_stages(run.stages_ms)}")
    print(f"  ratio ({config.perception} / highway-fast-v0): {result.ratio:.3f}")
    if result.oracle_ratio is not None:
        print(f"  ratio (oracle / highway-fast-v0): {result.oracle_ratio:.3f}")
    if result.training is not None and result.training_ratios is not None:
        print(f"PPO training, n_steps {config.train_n_steps}, rollouts and updates timed:")
        for timing in result.training:
            name = (
                timing.env_id
                if timing.perception is None
                else (f"{timing.env_id} ({timing.perception})")
            )
            envs = f"{timing.n_envs} {timing.vec_env}"
            print(f"  {name:<30} {envs:<10} {timing.steps_per_s:8.2f} steps/s  ({timing.policy})")
        for n_envs, ratio in result.training_ratios.items():
            print(f"  training ratio ({n_envs} env(s), {config.perception} / highway-fast-v0): "
                  f"{ratio:.3f}")  # fmt: skip
    if args.json is not None:
        _write_json(args.json, result.to_dict())
    return 0
