"""The ``mcff`` command line.

It lives in ``agents``, the top of the import chain ``detector <- mcff_gym <-
agents``, because ``mcff demo`` and ``mcff agent`` need all three packages;
each package registers its own command group, so the lower packages never
import upward. Handlers return an exit code: 0 success, 1 not built yet or
failed, 2 bad arguments (argparse's convention).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import signal
import sys
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import mcff.detector_commands
import mcff.env_commands
from detector.errors import ConfigError, MCFFError
from mcff.arguments import (
    check_writable,
    folder,
    key_value,
    non_negative_int,
    positive_int,
    usage_error,
)


def _env_kwargs(pairs: list[tuple[str, Any]] | None) -> dict[str, Any]:
    """The ``--env-arg`` pairs as ``gym.make`` keywords, checked by building a DriveConfig.

    A bad key or value (``severity=2``) is then a ConfigError naming it at
    argument time, not an error when the first env is built (in a subprocess
    of a vectorised training run, or after a long policy load).
    """
    from mcff_gym.drive_config import DriveConfig

    kwargs = dict(pairs or [])
    try:
        DriveConfig.from_kwargs(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"argument --env-arg: {exc}") from None
    return kwargs


def _add_policy_algo(parser: argparse.ArgumentParser) -> None:
    """``--algo`` of a command that loads a policy (``agents.evaluate.load_policy``)."""
    parser.add_argument(
        "--algo", choices=("auto", "ppo", "dqn", "sac"), default="auto", help="for a .zip"
    )


def _add_eval_perception(parser: argparse.ArgumentParser) -> None:
    """``--perception`` of a command that drives a trained policy."""
    from mcff_gym import PERCEPTION_MODES

    parser.add_argument(
        "--perception",
        choices=PERCEPTION_MODES,
        default=None,
        help="default: the policy's training perception, else mcff",
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``agent`` command group: ``train``, ``eval``, ``compare``, ``crashes``, ``probe``,
    ``sweep``."""
    from mcff_gym import PERCEPTION_MODES
    from mcff_gym.sensing.degradation import PRESET_NAMES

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
    train.add_argument("--perception", choices=PERCEPTION_MODES, default="mcff")
    train.add_argument("--weather", choices=PRESET_NAMES, default="clear")
    train.add_argument("--timesteps", type=positive_int, required=True, help="total env steps")
    train.add_argument("--seed", type=non_negative_int, default=0)
    train.add_argument("--out", type=Path, required=True, help="the run's folder")
    train.add_argument(
        "--n-envs", type=positive_int, default=None, help="parallel envs (default: the cores)"
    )
    train.add_argument("--dummy-vec-env", action="store_true", help="all envs in this process")
    train.add_argument("--resume", action="store_true", help="continue from the latest checkpoint")
    train.add_argument("--eval-freq", type=positive_int, default=10_000, help="env steps")
    train.add_argument("--eval-episodes", type=positive_int, default=5)
    train.add_argument("--checkpoint-freq", type=positive_int, default=10_000, help="env steps")
    train.add_argument("--n-steps", type=positive_int, default=256, help="PPO rollout per env")
    train.add_argument(
        "--gamma",
        type=float,
        default=None,
        help="discount per decision, in (0, 1] (default: TrainConfig's, 0.9)",
    )
    train.add_argument(
        "--cost-limit",
        type=float,
        default=None,
        help="PPO: train with info['cost'] as a constraint, at most this summed cost per "
        "episode on average (a Lagrangian penalty, agents/lagrangian.py; default: no constraint)",
    )
    train.add_argument(
        "--multiplier-lr",
        type=float,
        default=None,
        help="with --cost-limit: the Lagrange multiplier's step per episode and unit of "
        "violation (default: CostConstraint's, 0.02)",
    )
    train.add_argument(
        "--multiplier-warmup",
        type=non_negative_int,
        default=None,
        help="with --cost-limit: env steps before the multiplier starts to move (default: 0)",
    )
    train.add_argument(
        "--hide-obs",
        type=lambda text: tuple(k for k in text.split(",") if k),
        default=(),
        metavar="KEY[,KEY]",
        help="observation entries the policy never sees: clear_range, sensor_condition "
        "(both: the bounds-only agent)",
    )
    train.add_argument("--env-arg", type=key_value, action="append", help=env_arg_help)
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
        help="an SB3 .zip, or default or blind-twin (the shipped PPO pair), cautious-rule, "
        "idle, slower",
    )
    _add_policy_algo(evaluate)
    _add_eval_perception(evaluate)
    evaluate.add_argument(
        "--weather", choices=PRESET_NAMES, nargs="+", default=["clear"], help="one or more presets"
    )
    evaluate.add_argument("--episodes", type=positive_int, default=50, help="per preset")
    evaluate.add_argument("--seed", type=non_negative_int, default=0)
    evaluate.add_argument("--json", type=Path, default=None, help="write the report here")
    evaluate.add_argument("--label", default=None, help="the policy's name in reports")
    evaluate.add_argument("--env-arg", type=key_value, action="append", help=env_arg_help)
    evaluate.add_argument(
        "--rule-arg",
        type=key_value,
        action="append",
        help="a CautiousRuleConfig field for --policy cautious-rule, e.g. mau_margin=2; "
        "repeatable (recorded in the report as rule_config)",
    )
    evaluate.add_argument(
        "--stochastic",
        action="store_true",
        help="draw a PPO policy's actions from its distribution, as in training, with a "
        "generator seeded per episode (default: its deterministic mode)",
    )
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

    crashes = commands.add_parser(
        "crashes",
        help="replay an evaluation's crashes: was the vehicle ahead in the observation?",
        description="Replays every crashed episode of each eval JSON with its policy and "
        "classifies the crash as seen (the vehicle ahead was observed in the last LOOKBACK "
        "decisions), missed (it was not, at least once) or none_ahead (agents.crashes).",
    )
    crashes.add_argument(
        "--eval", type=Path, nargs="+", required=True, help="mcff agent eval JSON files"
    )
    crashes.add_argument(
        "--policy",
        nargs="+",
        required=True,
        help="the policy of each eval JSON, in the same order (as for mcff agent eval)",
    )
    _add_policy_algo(crashes)
    crashes.add_argument(
        "--lookback", type=positive_int, default=3, help="decisions before the crash checked"
    )
    crashes.add_argument(
        "--match-m", type=float, default=5.0, help="distance error that still counts as seen (m)"
    )
    crashes.add_argument(
        "--env-arg",
        type=key_value,
        action="append",
        help="override an eval JSON's gym.make argument (e.g. road_renderer=tinyrenderer "
        "for a report written before it was recorded); repeatable",
    )
    crashes.add_argument("--json", type=Path, default=None, help="write the results here")
    crashes.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    crashes.set_defaults(handler=run_crashes)

    probe = commands.add_parser(
        "probe",
        help="does a policy slow down when its bounds widen or its clear range shrinks?",
        description="Replay episodes driven by the policy, then ask it about every frame as "
        "observed, with the bound widths x2 and x4 and the clear range x0.5 and x0.25: mean "
        "P(SLOWER) - P(FASTER), the commanded speed change, and whether caution rises with "
        "each stronger edit (agents.probe).",
    )
    probe.add_argument("--policy", required=True, help="an SB3 PPO .zip, or default or blind-twin")
    _add_policy_algo(probe)
    probe.add_argument("--seed", type=non_negative_int, default=0)
    # A plain int: ProbeConfig refuses < 1 with a one-line ConfigError, as it does from Python.
    probe.add_argument("--episodes", type=int, default=5)
    probe.add_argument("--weather", choices=PRESET_NAMES, default="mix")
    _add_eval_perception(probe)
    probe.add_argument(
        "--max-steps", type=positive_int, default=None, help="decisions per episode at most"
    )
    probe.add_argument("--env-arg", type=key_value, action="append", help=env_arg_help)
    probe.add_argument("--json", type=Path, default=None, help="write the report here")
    probe.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    probe.set_defaults(handler=run_probe)

    sweep = commands.add_parser(
        "sweep",
        help="a grid of variants x seeds of train + eval on Ray, resumable, in one table",
        description="Train and evaluate every (variant, seed) run of a sweep YAML "
        "(docs/agents.md, Sweeps) as Ray tasks of one CPU each, locally on all cores or on a "
        "cluster (--address); gather the reports into DIR/sweep.csv and DIR/sweep.md.",
    )
    sweep.add_argument("--config", type=Path, required=True, help="the sweep YAML")
    sweep.add_argument(
        "--address", default=None, help="a Ray cluster to join, e.g. HOST:6379 (default: local)"
    )
    sweep.add_argument(
        "--num-cpus", type=positive_int, default=None, help="local Ray's cores (default: all)"
    )
    sweep.add_argument(
        "--out", type=folder, default=None, help="the sweep's folder (default: the YAML's out)"
    )
    sweep.add_argument(
        "--resume", action="store_true", help="skip finished runs, continue interrupted ones"
    )
    sweep.add_argument(
        "--tables-only",
        action="store_true",
        help="run nothing: gather the reports the folder holds into its tables and list the "
        "runs without one (e.g. while the sweep runs elsewhere)",
    )
    sweep.set_defaults(handler=run_sweep)


def run_train(args: argparse.Namespace) -> int:
    """``mcff agent train``: validate, then train (or resume) one run."""
    from agents.lagrangian import CostConstraint
    from agents.train import TrainConfig, available_cores, train

    # CostConstraint field -> (its flag, the value given); unset flags keep the field's default.
    constraint_flags = {
        "multiplier_lr": ("--multiplier-lr", args.multiplier_lr),
        "warmup_steps": ("--multiplier-warmup", args.multiplier_warmup),
    }
    given = {name: value for name, (_, value) in constraint_flags.items() if value is not None}
    if given and args.cost_limit is None:
        flag = constraint_flags[next(iter(given))][0]
        return usage_error("agent train", f"argument {flag} needs --cost-limit")
    try:
        constraint = None
        if args.cost_limit is not None:
            constraint = CostConstraint(limit=args.cost_limit, **given)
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
            **({} if args.gamma is None else {"gamma": args.gamma}),
            progress_bar=not args.no_progress,
            env_kwargs=_env_kwargs(args.env_arg),
            cost_constraint=constraint,
            hidden_keys=args.hide_obs,
        )
    except ValueError as exc:
        return usage_error("agent train", str(exc))
    if args.out.exists() and not args.out.is_dir():
        return usage_error("agent train", f"argument --out: {str(args.out)!r} is a file")
    try:
        result = train(config)
    except ValueError as exc:
        return usage_error("agent train", str(exc))
    resumed = f" (resumed from {result.resumed_from})" if result.resumed_from else ""
    print(f"trained {result.num_timesteps} steps{resumed}; policy in {result.model_path}")
    return 0


def run_eval(args: argparse.Namespace) -> int:
    """``mcff agent eval``: load the policy, run the episodes, print and write the report."""
    import torch

    from agents.evaluate import (
        EpisodeJournal,
        EvalConfig,
        evaluate,
        journal_path,
        load_policy,
        write_json,
    )
    from agents.policies.rule import CautiousRulePolicy, rule_config
    from agents.policies.sampled import sampled

    # Small policy networks: one thread is fastest, and the env's detector uses its own.
    torch.set_num_threads(1)
    if args.json is not None and args.json.is_dir():
        return usage_error("agent eval", f"argument --json: {str(args.json)!r} is a folder")
    if args.json is not None:
        check_writable(args.json, "--json")
    env_kwargs = _env_kwargs(args.env_arg)  # checked before the policy loads
    rule = None
    if args.rule_arg or args.policy == "cautious-rule":
        try:
            # The rule counts its hold in the env's decisions: it drives at the env's rate.
            rule = rule_config(dict(args.rule_arg or []), env_kwargs)
        except ValueError as exc:
            return usage_error("agent eval", f"argument --rule-arg: {exc}")
    try:
        # load_policy refuses a rule configuration for any policy but the rule.
        loaded = load_policy(args.policy, args.algo, rule)
    except FileNotFoundError as exc:
        print(f"mcff agent eval: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:
        return usage_error("agent eval", str(exc))
    policy = loaded.policy
    if args.stochastic:
        try:
            policy = sampled(policy)
        except ValueError as exc:
            return usage_error("agent eval", f"argument --stochastic: {exc}")
    if loaded.continuous:
        env_kwargs.setdefault("action_type", "continuous")
    try:
        config = EvalConfig(
            presets=tuple(args.weather),
            episodes=args.episodes,
            seed=args.seed,
            perception=args.perception or loaded.perception or "mcff",
            env_kwargs=env_kwargs,
            stochastic=args.stochastic,
        )
    except ValueError as exc:
        return usage_error("agent eval", str(exc))

    bar = None
    if not args.no_progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(config.presets) * config.episodes, unit="episode", file=sys.stderr)

    def progress(preset: str, done: int, total: int) -> None:
        if bar is not None:
            bar.set_description(preset)
            bar.update(1)

    # Each finished episode goes to OUT.jsonl at once: a crash keeps what was done.
    journal = None if args.json is None else EpisodeJournal(journal_path(args.json))
    try:
        label = args.label or loaded.label
        if args.label is None and args.rule_arg:
            label += "".join(f" {key}={value}" for key, value in args.rule_arg)
        report = evaluate(policy, config, label=label, progress=progress, on_episode=journal)
    finally:
        if bar is not None:
            bar.close()
        if journal is not None:
            journal.close()
    for preset, entry in report["presets"].items():
        m = entry["metrics"]
        print(
            f"{preset}: collision rate {m['collision_rate']['value']:.3f} "
            f"[{m['collision_rate']['low']:.3f}, {m['collision_rate']['high']:.3f}], "
            f"mean speed {m['mean_speed_mps']['value']:.2f} m/s, "
            f"return {m['return']['value']:.2f}, cost rate {m['cost_rate']['value']:.3f}"
        )
    if isinstance(loaded.policy, CautiousRulePolicy):
        report["rule_config"] = dataclasses.asdict(loaded.policy.config)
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
        return usage_error("agent compare", str(exc))
    print(f"wrote {result.table_path} and {result.plot_path}")
    return 0


def run_crashes(args: argparse.Namespace) -> int:
    """``mcff agent crashes``: check every input first, then replay and classify."""
    import torch

    from agents.compare import load_report
    from agents.crashes import CrashConfig, causes_table, crash_causes
    from agents.evaluate import load_policy, write_json
    from agents.policies.rule import rule_config

    torch.set_num_threads(1)
    if len(args.eval) != len(args.policy):
        return usage_error(
            "agent crashes",
            f"give one --policy per --eval file: {len(args.eval)} files, "
            f"{len(args.policy)} policies",
        )
    if args.json is not None and args.json.is_dir():
        return usage_error("agent crashes", f"argument --json: {str(args.json)!r} is a folder")
    try:
        config = CrashConfig(lookback=args.lookback, match_m=args.match_m)
    except ValueError as exc:
        return usage_error("agent crashes", str(exc))
    reports, policies = [], []
    for path, spec in zip(args.eval, args.policy, strict=True):
        try:
            report = load_report(path)
            report["env_kwargs"] = {**report.get("env_kwargs", {}), **_env_kwargs(args.env_arg)}
            reports.append(report)
            # A rule evaluated with --rule-arg is replayed with the configuration it drove with.
            rule = None
            if spec == "cautious-rule":
                rule = rule_config(report.get("rule_config", {}), report["env_kwargs"])
            policies.append(load_policy(spec, args.algo, rule))
        except FileNotFoundError as exc:
            print(f"mcff agent crashes: {exc}", file=sys.stderr)
            return 1
        except ValueError as exc:  # json.JSONDecodeError included
            return usage_error("agent crashes", f"{path}: {exc}")
    results = []
    for path, report, loaded in zip(args.eval, reports, policies, strict=True):
        bar = None
        if not args.no_progress:
            from tqdm.auto import tqdm

            bar = tqdm(unit="crash", desc=path.name, file=sys.stderr)

        def progress(done: int, total: int, bar: Any = bar) -> None:
            if bar is not None:
                bar.total = total
                bar.update(1)

        try:
            results.append(crash_causes(loaded.policy, report, config, progress=progress))
        except ValueError as exc:
            return usage_error("agent crashes", f"{path}: {exc}")
        finally:
            if bar is not None:
                bar.close()
    print(causes_table(results))
    if args.json is not None:
        write_json({"results": results}, args.json)
    return 0


def run_probe(args: argparse.Namespace) -> int:
    """``mcff agent probe``: check the output and the policy, replay, ask, print and write."""
    import torch

    from agents.evaluate import write_json
    from agents.probe import (
        ProbeConfig,
        load_probed_policy,
        probe_report,
        probe_table,
        replay,
    )
    from detector.errors import DataError

    torch.set_num_threads(1)
    if args.json is not None:
        if args.json.is_dir():
            raise DataError(f"argument --json: {str(args.json)!r} is a folder")
        check_writable(args.json, "--json")
    config = ProbeConfig(  # ConfigError: one line, exit 2 (main)
        weather=args.weather,
        episodes=args.episodes,
        seed=args.seed,
        perception=args.perception or "mcff",
        max_steps=args.max_steps,
        env_kwargs=_env_kwargs(args.env_arg),
    )
    probed = load_probed_policy(args.policy, args.algo)  # PolicyError: one line, exit 2
    if args.perception is None and probed.loaded.perception is not None:
        config = dataclasses.replace(config, perception=probed.loaded.perception)
    bar = None
    if not args.no_progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=config.episodes, unit="episode", file=sys.stderr)

    def progress(done: int, total: int) -> None:
        if bar is not None:
            bar.update(1)

    try:
        met = replay(probed.loaded.policy, config, label=probed.loaded.label, progress=progress)
    finally:
        if bar is not None:
            bar.close()
    report = probe_report(probed, met, config)
    print(probe_table(report))
    if args.json is not None:
        write_json(report, args.json)
    return 0


def run_sweep(args: argparse.Namespace) -> int:
    """``mcff agent sweep``: validate every run, then run the unfinished ones on Ray."""
    from agents import sweep

    command = "agent sweep"
    if args.address is not None and args.num_cpus is not None:
        return usage_error(command, "argument --num-cpus: a cluster (--address) has its own")
    if args.tables_only and (args.address is not None or args.num_cpus is not None):
        return usage_error(command, "argument --tables-only: runs nothing, so takes no cores")
    try:
        spec = sweep.load_sweep(args.config)
    except ImportError as exc:
        print(f"mcff {command}: {exc}", file=sys.stderr)
        return 1
    out = args.out if args.out is not None else spec.out
    if out is None:
        return usage_error(command, "give --out or an 'out' folder in the sweep file")
    if out.exists() and not out.is_dir():
        return usage_error(command, f"the sweep folder {str(out)!r} is a file")
    runs = sweep.plan_runs(spec, out)  # ConfigError / DataError: one line, exit 2 (main)
    if args.tables_only:
        if not out.is_dir():
            return usage_error(command, f"the sweep folder {str(out)!r} does not exist")
        csv_path, md_path, missing = sweep.write_tables(runs, out)
        print(f"table of {len(runs) - len(missing)} runs: {csv_path}, {md_path}")
        state = {"evaluate": "trained, not evaluated", "resume": "part-trained"}
        for run in missing:
            print(f"  {run.name}: {state.get(sweep.run_status(run), 'not started')}")
        return 0
    sweep.check_out_dir(runs, args.resume)
    todo = [run for run in runs if sweep.run_status(run) != "done"]
    print(f"{len(runs)} runs, {len(runs) - len(todo)} finished (skipped), {len(todo)} to run")
    failed: dict[str, str] = {}
    if todo:

        def on_done(run: Any, outcome: Any, error: str | None) -> None:
            if error is not None:
                failed[run.name] = error
                print(f"  {run.name}: failed: {error}", file=sys.stderr)
            else:
                print(f"  {run.name}: {outcome.num_timesteps} steps ({outcome.status}), "
                      f"{outcome.report_path}")  # fmt: skip

        try:
            sweep.run_on_ray(todo, address=args.address, num_cpus=args.num_cpus, on_done=on_done)
        except ImportError as exc:
            print(f"mcff {command}: {exc}", file=sys.stderr)
            return 1
    csv_path, md_path, missing = sweep.write_tables(runs, out)
    print(f"table of {len(runs) - len(missing)} runs: {csv_path}, {md_path}")
    return 1 if failed or missing else 0


DEMO_OUT = Path("mcff-demo")
"""Where ``mcff demo`` writes by default (relative to the working folder)."""


def register_demo(subparsers: argparse._SubParsersAction) -> None:
    """Add ``mcff demo``: it needs the env (mcff_gym) and a policy (agents), so it lives here."""
    from mcff.env_commands import PERCEPTIONS
    from mcff_gym.sensing.degradation import PRESET_NAMES

    demo = subparsers.add_parser(
        "demo",
        help="one MCFFDrive-v0 episode as an MP4 and a JSON summary",
        description="Drive one MCFFDrive-v0 episode with the detector and the shipped PPO "
        "agent (or --policy); write DIR/mcff-demo-episode-0.mp4 (the camera with ground-truth, "
        "predicted and uncertainty boxes beside a bird's-eye panel) and DIR/summary.json.",
    )
    demo.add_argument("--out", type=folder, default=DEMO_OUT, help=f"folder (default {DEMO_OUT})")
    demo.add_argument("--seed", type=non_negative_int, default=0, help="episode seed (default 0)")
    demo.add_argument(
        "--weather", choices=PRESET_NAMES, default="mix", help="degradation preset (default mix)"
    )
    demo.add_argument(
        "--steps", type=positive_int, default=None, help="most steps (default: whole episode)"
    )
    demo.add_argument(
        "--perception",
        choices=PERCEPTIONS,
        default="mcff",
        help="mcff (default), oracle (ground truth, no checkpoint needed) or blind",
    )
    demo.add_argument(
        "--detector-checkpoint", default="default", metavar="CKPT", help="CKPT or 'default'"
    )
    demo.add_argument(
        "--policy",
        default="default",
        metavar="POLICY",
        help="an SB3 .zip, or default (the shipped PPO agent) or blind-twin, cautious-rule, "
        "idle, slower",
    )
    demo.add_argument(
        "--vehicles",
        type=non_negative_int,
        default=None,
        help="other vehicles (default: the env's)",
    )
    demo.add_argument("--fps", type=positive_int, default=None, help="video frame rate")
    demo.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    demo.set_defaults(handler=run_demo)


def run_demo(args: argparse.Namespace) -> int:
    """``mcff demo``: one recorded episode with the shipped (or a named) policy."""
    from agents.demo import DemoConfig, MissingCheckpointError, check_checkpoint
    from agents.demo import run_demo as drive
    from agents.evaluate import load_policy

    command = "demo"
    check_writable(args.out, "--out")
    try:
        loaded = load_policy(args.policy)
    except FileNotFoundError as exc:
        print(f"mcff {command}: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:
        return usage_error(command, str(exc))
    env_kwargs: dict[str, Any] = {} if args.vehicles is None else {"vehicles_count": args.vehicles}
    if loaded.continuous:
        env_kwargs["action_type"] = "continuous"
    try:
        config = DemoConfig(
            seed=args.seed,
            weather=args.weather,
            steps=args.steps,
            perception=args.perception,
            detector_checkpoint=args.detector_checkpoint,
            fps=args.fps,
            env_kwargs=env_kwargs,
        )
    except ValueError as exc:
        return usage_error(command, str(exc))
    if config.perception != "oracle":
        try:
            check_checkpoint(config.detector_checkpoint)  # loads it: a corrupt file fails here
        except MissingCheckpointError as exc:
            print(f"mcff {command}: {exc}", file=sys.stderr)
            return 1

    try:
        summary = drive(
            args.out,
            config,
            loaded.policy,
            progress=not args.no_progress,
            policy_label=loaded.label,
        )
    except MissingCheckpointError as exc:
        print(f"mcff {command}: {exc}", file=sys.stderr)
        return 1
    print(
        f"{summary.steps} steps, return {summary.episode_return:.2f}, "
        f"collision {summary.collision}, mean speed {summary.mean_speed_mps:.1f} m/s, "
        f"distance {summary.distance_m:.0f} m, weather {summary.weather}, "
        f"policy {summary.policy}"
    )
    print(f"video: {summary.video}\nsummary: {args.out / 'summary.json'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mcff", description="MCFF-Gym: uncertainty-aware driving with conformal fusion."
    )
    parser.add_argument(
        "--debug", action="store_true", help="show the traceback of an error instead of one line"
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    mcff.env_commands.register(subparsers)
    register_demo(subparsers)
    mcff.detector_commands.register(subparsers)
    register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; any :class:`~detector.errors.MCFFError` becomes one line and exit 2.

    ``--debug`` (before the command) lets the traceback through instead.
    Ctrl-C ends with one line and exit 130, and SIGTERM with one line and
    exit 143, as a shell reports them; both unwind the command first, so that
    it removes what it had half written (e.g. the sandbox's partial folder).
    """
    args = build_parser().parse_args(argv)
    with _sigterm_raises():
        try:
            return int(args.handler(args))
        except MCFFError as exc:
            if args.debug:
                raise
            return usage_error(args.command, exc)
        except KeyboardInterrupt:
            if args.debug:
                raise
            print(f"mcff {args.command}: interrupted", file=sys.stderr)
            return 130
        except TerminatedError:
            if args.debug:
                raise
            print(f"mcff {args.command}: terminated (SIGTERM)", file=sys.stderr)
            return 143


class TerminatedError(BaseException):
    """SIGTERM arrived during a command (a BaseException, like KeyboardInterrupt)."""


@contextlib.contextmanager
def _sigterm_raises() -> Iterator[None]:
    """Raise :class:`TerminatedError` on SIGTERM while a command runs (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: object) -> None:
        raise TerminatedError()

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    raise SystemExit(main())
