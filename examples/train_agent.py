"""Train a small PPO agent on MCFFDrive-v0 and evaluate it beside the cautious rule.

Run from the repository root:  python examples/train_agent.py [--timesteps 2048]

It reads top to bottom (inside ``main``, because the subprocess env workers
re-import this file): arguments, the run, training (checkpoints, periodic
evaluation and TensorBoard logs in ``runs/example``; rerun with --resume to
continue), evaluation with confidence intervals, and the comparison table. The
same steps are the ``mcff agent train / eval / compare`` commands.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from agents.compare import compare
from agents.evaluate import EvalConfig, evaluate, load_policy, write_json
from agents.train import TrainConfig, train


def main() -> None:
    # --- arguments ---------------------------------------------------------------
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=2048)
    parser.add_argument("--perception", default="mcff", choices=("mcff", "blind", "oracle"))
    parser.add_argument("--weather", default="clear")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path("runs/example"))
    parser.add_argument("--resume", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)  # the policy is tiny; the env workers want the cores

    # Fewer cars than the default keep the example quick; drop this for real runs.
    env_kwargs = {"vehicles_count": 10}

    # --- train -------------------------------------------------------------------
    config = TrainConfig(
        algo="ppo",
        perception=args.perception,
        weather=args.weather,
        timesteps=args.timesteps,
        seed=args.seed,
        out_dir=args.out,
        n_envs=2,
        vec_env="subproc",
        resume=args.resume,
        eval_freq=max(args.timesteps // 4, 1),
        eval_episodes=2,
        checkpoint_freq=max(args.timesteps // 4, 1),
        env_kwargs=env_kwargs,
    )
    result = train(config)
    print(f"policy after {result.num_timesteps} steps: {result.model_path}")

    # --- evaluate: the trained agent and the cautious rule on the same episodes ---------
    eval_config = EvalConfig(
        presets=(args.weather,),
        episodes=args.episodes,
        seed=1000 + args.seed,
        perception=args.perception,
        env_kwargs=env_kwargs,
    )
    reports = []
    for spec, name in ((str(result.model_path), "ppo"), ("cautious-rule", "cautious-rule")):
        report = evaluate(load_policy(spec).policy, eval_config, label=name)
        path = args.out / f"eval_{name}.json"
        write_json(report, path)
        reports.append(path)
        metrics = report["presets"][args.weather]["metrics"]
        crash = metrics["collision_rate"]
        print(
            f"{name}: collision rate {crash['value']:.2f} "
            f"[{crash['low']:.2f}, {crash['high']:.2f}], "
            f"mean speed {metrics['mean_speed_mps']['value']:.1f} m/s, "
            f"return {metrics['return']['value']:.2f}"
        )

    # --- compare -------------------------------------------------------------------
    table = compare(reports, args.out / "compare")
    print(table.table_path.read_text())
    print(f"plot: {table.plot_path}")


if __name__ == "__main__":
    main()
