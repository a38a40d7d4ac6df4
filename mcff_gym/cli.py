"""``mcff`` subcommands of the simulation package: ``sandbox``, ``env`` and ``demo``.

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

from mcff_gym.degradation import PRESET_NAMES

DEMO_OUT = Path("mcff-demo-sandbox")
"""Where ``mcff demo`` writes (relative to the working folder)."""
DEMO_FRAMES = 20
DEMO_MARKER = ".mcff-demo"
"""File that marks a folder as ``mcff demo``'s own output, which it may replace."""


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {value}")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {value}")
    return value


def _folder(text: str) -> Path:
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a file, not a folder")
    return path


def _usage_error(command: str, message: str) -> int:
    print(f"mcff {command}: error: {message}", file=sys.stderr)
    return 2


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``sandbox generate``, ``env bench`` and ``demo`` to ``mcff``'s subparsers."""
    sandbox = subparsers.add_parser("sandbox", help="synthetic KITTI-layout datasets")
    sandbox_commands = sandbox.add_subparsers(dest="sandbox_command", metavar="COMMAND")
    sandbox_commands.required = True
    generate = sandbox_commands.add_parser(
        "generate",
        help="write a KITTI-layout dataset with ground truth",
        description="Write a KITTI-layout synthetic dataset (image_2, velodyne, calib, "
        "label_2, meta, ImageSets) from the traffic simulation.",
    )
    generate.add_argument("--out", required=True, type=_folder, help="output folder")
    generate.add_argument("--frames", required=True, type=_positive_int, help="frames to write")
    generate.add_argument("--seed", type=_seed, default=0, help="root seed (default 0)")
    generate.add_argument(
        "--weather",
        choices=PRESET_NAMES,
        default="clear",
        help="degradation preset, or 'mix' for one drawn per episode (default clear)",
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
    generate.add_argument("--json", type=Path, default=None, help="write the summary as JSON")
    generate.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    generate.set_defaults(handler=run_generate)

    env = subparsers.add_parser("env", help="the driving environment")
    env_commands = env.add_subparsers(dest="env_command", metavar="COMMAND")
    env_commands.required = True
    bench = env_commands.add_parser("bench", help="environment throughput (not implemented yet)")
    bench.set_defaults(handler=run_env_bench)

    demo = subparsers.add_parser(
        "demo",
        help=f"until the environment exists: a {DEMO_FRAMES}-frame sandbox into ./{DEMO_OUT}",
    )
    demo.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    demo.set_defaults(handler=run_demo)


def _fractions(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected three numbers like 0.7,0.15,0.15, got {text!r}"
        ) from None
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"expected three fractions TRAIN,CALIB,TEST, got {text!r}")
    return values  # type: ignore[return-value]


def run_generate(args: argparse.Namespace) -> int:
    """``mcff sandbox generate``: validate everything, then write the dataset."""
    from mcff_gym.sandbox import SandboxConfig, check_out_dir, generate

    command = "sandbox generate"
    if args.json is not None and args.json.is_dir():
        return _usage_error(command, f"argument --json: {str(args.json)!r} is a folder")
    try:
        config = SandboxConfig(
            frames=args.frames, seed=args.seed, weather=args.weather, split_fractions=args.splits
        )
    except ValueError as exc:
        return _usage_error(command, str(exc))
    try:
        check_out_dir(args.out, args.overwrite)
    except ValueError as exc:
        return _usage_error(command, f"argument --out: {exc}")

    summary = generate(args.out, config, overwrite=args.overwrite, progress=not args.no_progress)
    print(
        f"wrote {summary.frames} frames ({summary.episodes} episodes, {summary.objects} objects) "
        f"to {summary.out_dir} in {summary.elapsed_s:.1f} s ({summary.frames_per_s:.2f} frames/s)"
    )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary.to_dict(), indent=1, sort_keys=True) + "\n")
    return 0


def run_env_bench(args: argparse.Namespace) -> int:
    """``mcff env bench``: not built yet."""
    print("mcff env bench: not implemented yet (issue 5)", file=sys.stderr)
    return 1


def run_demo(args: argparse.Namespace) -> int:
    """``mcff demo``: until the environment exists, a small sandbox into ``./mcff-demo-sandbox``.

    Replaces the folder only when it is empty or marked as an earlier demo's output.
    """
    from mcff_gym.sandbox import SandboxConfig, generate

    out = DEMO_OUT
    if out.exists() and not out.is_dir():
        return _usage_error("demo", f"{str(out)!r} is a file; move it away to run the demo")
    ours = (out / DEMO_MARKER).is_file()
    if out.is_dir() and any(out.iterdir()) and not ours:
        return _usage_error(
            "demo", f"{str(out)!r} exists and is not an earlier demo's output; move it away"
        )
    print(
        f"mcff demo: the driving environment is not built yet (issue 5); writing a "
        f"{DEMO_FRAMES}-frame sandbox dataset into ./{out} instead"
    )
    summary = generate(
        out,
        SandboxConfig(frames=DEMO_FRAMES, seed=0, weather="mix"),
        overwrite=ours,
        progress=not args.no_progress,
    )
    (out / DEMO_MARKER).write_text("written by `mcff demo`; it may replace this folder\n")
    print(
        f"wrote {summary.frames} frames ({summary.objects} objects) to {summary.out_dir} "
        f"in {summary.elapsed_s:.1f} s ({summary.frames_per_s:.2f} frames/s)"
    )
    return 0
