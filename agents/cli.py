"""The ``mcff`` command line.

It lives in ``agents``, the top of the import chain ``detector <- mcff_gym <-
agents``, because ``mcff demo`` and ``mcff agent`` need all three packages;
each package registers its own command group, so the lower packages never
import upward. Handlers return an exit code: 0 success, 1 not built yet or
failed, 2 bad arguments (argparse's convention).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import detector.cli
import mcff_gym.cli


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


def _env_arg(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` with VALUE parsed as JSON where it is JSON (numbers, dicts), else a string."""
    key, sep, raw = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key, value


def _env_kwargs(pairs: list[tuple[str, Any]] | None) -> dict[str, Any]:
    return dict(pairs or [])


def _usage_error(command: str, message: str) -> int:
    print(f"mcff agent {command}: error: {message}", file=sys.stderr)
    return 2


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``agent`` command group: ``train``, ``eval``, ``compare``."""
    from mcff_gym.degradation import PRESET_NAMES

    group = subparsers.add_parser("agent", help="SB3 agents on uncertainty observations")
    commands = group.add_subparsers(dest="agent_command", metavar="COMMAND", required=True)
    env_arg_help = (
        "extra gym.make keyword argument, VALUE as JSON where possible "
        "(e.g. vehicles_count=10, camera='{\"width_px\": 208}'); repeatable"
    )

    train = commands.add_parser(
        "train",
        help="train an SB3 agent (checkpoints, evaluation, TensorBoard; resumable)",
        description="Train PPO/DQN/SAC with the object-set features extractor on MCFFDrive-v0.",
    )
    train.add_argument("--algo", choices=("ppo", "dqn", "sac"), default="ppo")
    train.add_argument("--perception", choices=("mcff", "blind", "oracle"), default="mcff")
    train.add_argument("--weather", choices=PRESET_NAMES, default="clear")
    train.add_argument("--timesteps", type=_positive_int, required=True, help="total env steps")
    train.add_argument("--seed", type=_seed, default=0)
    train.add_argument("--out", type=Path, required=True, help="the run's folder")
    train.add_argument(
        "--n-envs", type=_positive_int, default=None, help="parallel envs (default: the cores)"
    )
    train.add_argument("--dummy-vec-env", action="store_true", help="all envs in this process")
    train.add_argument("--resume", action="store_true", help="continue from the latest checkpoint")
    train.add_argument("--eval-freq", type=_positive_int, default=10_000, help="env steps")
    train.add_argument("--eval-episodes", type=_positive_int, default=5)
    train.add_argument("--checkpoint-freq", type=_positive_int, default=10_000, help="env steps")
    train.add_argument("--n-steps", type=_positive_int, default=256, help="PPO rollout per env")
    train.add_argument("--env-arg", type=_env_arg, action="append", help=env_arg_help)
    train.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    train.set_defaults(handler=run_train)

    evaluate = commands.add_parser(
        "eval",
        help="evaluate a policy with 95%% confidence intervals per weather preset",
        description="Collision rate (Wilson interval), cost rate, mean speed, return, "
        "minimum TTC and progress (Student t intervals over episodes), per preset.",
    )
    evaluate.add_argument(
        "--policy",
        required=True,
        help="an SB3 .zip, or default (the shipped PPO), cautious-rule, idle, slower",
    )
    evaluate.add_argument(
        "--algo", choices=("auto", "ppo", "dqn", "sac"), default="auto", help="for a .zip"
    )
    evaluate.add_argument(
        "--perception",
        choices=("mcff", "blind", "oracle"),
        default=None,
        help="default: the policy's training perception, else mcff",
    )
    evaluate.add_argument(
        "--weather", choices=PRESET_NAMES, nargs="+", default=["clear"], help="one or more presets"
    )
    evaluate.add_argument("--episodes", type=_positive_int, default=50, help="per preset")
    evaluate.add_argument("--seed", type=_seed, default=0)
    evaluate.add_argument("--json", type=Path, default=None, help="write the report here")
    evaluate.add_argument("--label", default=None, help="the policy's name in reports")
    evaluate.add_argument("--env-arg", type=_env_arg, action="append", help=env_arg_help)
    evaluate.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    evaluate.set_defaults(handler=run_eval)

    compare = commands.add_parser(
        "compare",
        help="several eval reports in one markdown table and one plot",
        description="Collision rate vs mean speed per preset, with confidence intervals.",
    )
    compare.add_argument("--inputs", type=Path, nargs="+", required=True, help="eval JSON files")
    compare.add_argument("--out", type=Path, required=True, help="folder for compare.md/.png")
    compare.set_defaults(handler=run_compare)


def run_train(args: argparse.Namespace) -> int:
    """``mcff agent train``: validate, then train (or resume) one run."""
    from agents.train import TrainConfig, available_cores, train

    try:
        config = TrainConfig(
            algo=args.algo,
            perception=args.perception,
            weather=args.weather,
            timesteps=args.timesteps,
            seed=args.seed,
            out_dir=args.out,
            n_envs=args.n_envs if args.n_envs is not None else available_cores(),
            vec_env="dummy" if args.dummy_vec_env else "subproc",
            resume=args.resume,
            eval_freq=args.eval_freq,
            eval_episodes=args.eval_episodes,
            checkpoint_freq=args.checkpoint_freq,
            n_steps=args.n_steps,
            progress_bar=not args.no_progress,
            env_kwargs=_env_kwargs(args.env_arg),
        )
    except ValueError as exc:
        return _usage_error("train", str(exc))
    if args.out.exists() and not args.out.is_dir():
        return _usage_error("train", f"argument --out: {str(args.out)!r} is a file")
    try:
        result = train(config)
    except ValueError as exc:
        return _usage_error("train", str(exc))
    resumed = f" (resumed from {result.resumed_from})" if result.resumed_from else ""
    print(f"trained {result.num_timesteps} steps{resumed}; policy in {result.model_path}")
    return 0


def run_eval(args: argparse.Namespace) -> int:
    """``mcff agent eval``: load the policy, run the episodes, print and write the report."""
    import torch

    from agents.evaluate import EvalConfig, evaluate, load_policy, write_json

    # Small policy networks: one thread is fastest, and the env's detector uses its own.
    torch.set_num_threads(1)
    if args.json is not None and args.json.is_dir():
        return _usage_error("eval", f"argument --json: {str(args.json)!r} is a folder")
    try:
        loaded = load_policy(args.policy, args.algo)
    except FileNotFoundError as exc:
        print(f"mcff agent eval: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:
        return _usage_error("eval", str(exc))
    env_kwargs = _env_kwargs(args.env_arg)
    if loaded.continuous:
        env_kwargs.setdefault("action_type", "continuous")
    try:
        config = EvalConfig(
            presets=tuple(args.weather),
            episodes=args.episodes,
            seed=args.seed,
            perception=args.perception or loaded.perception or "mcff",
            env_kwargs=env_kwargs,
        )
    except ValueError as exc:
        return _usage_error("eval", str(exc))

    bar = None
    if not args.no_progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(config.presets) * config.episodes, unit="episode", file=sys.stderr)

    def progress(preset: str, done: int, total: int) -> None:
        if bar is not None:
            bar.set_description(preset)
            bar.update(1)

    try:
        report = evaluate(
            loaded.policy, config, label=args.label or loaded.label, progress=progress
        )
    finally:
        if bar is not None:
            bar.close()
    for preset, entry in report["presets"].items():
        m = entry["metrics"]
        print(
            f"{preset}: collision rate {m['collision_rate']['value']:.3f} "
            f"[{m['collision_rate']['low']:.3f}, {m['collision_rate']['high']:.3f}], "
            f"mean speed {m['mean_speed_mps']['value']:.2f} m/s, "
            f"return {m['return']['value']:.2f}, cost rate {m['cost_rate']['value']:.3f}"
        )
    if args.json is not None:
        write_json(report, args.json)
    return 0


def run_compare(args: argparse.Namespace) -> int:
    """``mcff agent compare``: one table and one plot from saved eval reports."""
    from agents.compare import compare

    try:
        result = compare(list(args.inputs), args.out)
    except FileNotFoundError as exc:
        print(f"mcff agent compare: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:
        return _usage_error("compare", str(exc))
    print(f"wrote {result.table_path} and {result.plot_path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mcff", description="MCFF-Gym: uncertainty-aware driving with conformal fusion."
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    mcff_gym.cli.register(subparsers)
    detector.cli.register(subparsers)
    register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.handler(args))


if __name__ == "__main__":
    raise SystemExit(main())
