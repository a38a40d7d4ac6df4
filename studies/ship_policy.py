"""Ship a trained run as one of the named policies, with its manifest and regression episodes.

    python studies/ship_policy.py --run RUN_DIR --name default|blind-twin \\
        [--made-by "the command that trained it"] [--episodes 2]

Copies ``RUN_DIR/final_model.zip`` to ``agents/checkpoints/`` under the
name's file (without its TensorBoard folder, an absolute path of the machine
that trained it) (``agents.evaluate.SHIPPED_POLICIES``) and writes its manifest
beside it: the run's training fields (``RUN_DIR/manifest.json``), the
equivalent ``mcff agent train`` command, the SHA-256 of the shipped detector
checkpoint it was trained and replayed with, and the regression episodes:
the first ``--episodes`` of the 50 weather-mix evaluation episodes of seed 0
(``agents.evaluate.episode_seeds(0, 50)``), replayed with the run's
perception, with their return, mean speed, steps and crash flag.
``tests/agents/test_shipped_policy.py`` replays them against these figures.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shlex
import zipfile
from pathlib import Path
from typing import Any

REGRESSION_SEED = 0
REGRESSION_EPISODES = 50
"""The regression episodes are the first of ``episode_seeds(REGRESSION_SEED, 50)``."""


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def train_command(manifest: dict[str, Any], out: str) -> str:
    """The ``mcff agent train`` command that builds the same ``TrainConfig`` as ``manifest``."""
    args = [
        "mcff", "agent", "train",
        "--algo", str(manifest["algo"]),
        "--perception", str(manifest["perception"]),
        "--weather", str(manifest["weather"]),
        "--timesteps", str(manifest["timesteps"]),
        "--seed", str(manifest["seed"]),
        "--gamma", f"{manifest['gamma']:g}",
        "--n-envs", str(manifest["n_envs"]),
    ]  # fmt: skip
    if manifest["vec_env"] == "dummy":
        args.append("--dummy-vec-env")
    args += ["--eval-freq", str(manifest["eval_freq"])]
    args += ["--checkpoint-freq", str(manifest["checkpoint_freq"])]
    for key, value in sorted(manifest.get("env_kwargs", {}).items()):
        args += ["--env-arg", f"{key}={json.dumps(value, separators=(',', ':'))}"]
    if manifest.get("hidden_keys"):
        args += ["--hide-obs", ",".join(manifest["hidden_keys"])]
    return shlex.join([*args, "--out", out])


def copy_without_log_path(model: Path, target: Path) -> None:
    """Copy an SB3 zip with its ``tensorboard_log`` (the training machine's absolute
    folder) cleared; every other member, the weights included, is copied byte for byte."""
    with zipfile.ZipFile(model) as source:
        members = [(info, source.read(info)) for info in source.infolist()]
    tmp = target.with_name(f".{target.name}.tmp")
    with zipfile.ZipFile(tmp, "w") as out:
        for info, payload in members:
            if info.filename == "data":
                data = json.loads(payload)
                data["tensorboard_log"] = None
                payload = json.dumps(data, indent=4).encode()
            out.writestr(info, payload)
    tmp.replace(target)


def regression_episodes(policy_spec: str, perception: str, episodes: int) -> list[dict[str, Any]]:
    """The first ``episodes`` regression episodes of a policy (an ``mcff agent eval
    --policy`` name or zip)."""
    import gymnasium as gym

    from agents.evaluate import ENV_ID, episode_seeds, load_policy, run_episode

    policy = load_policy(policy_spec).policy
    env = gym.make(ENV_ID, perception=perception, weather="mix")
    try:
        out = []
        for seed in episode_seeds(REGRESSION_SEED, REGRESSION_EPISODES)[:episodes]:
            stats = run_episode(env, policy, seed)
            out.append(
                {
                    "seed": int(seed),
                    "return": float(stats.episode_return),
                    "mean_speed_mps": float(stats.mean_speed_mps),
                    "steps": int(stats.steps),
                    "crashed": bool(stats.crashed),
                }
            )
        return out
    finally:
        env.close()


def main() -> None:
    from agents.evaluate import SHIPPED_POLICIES
    from detector.io.checkpoint import default_checkpoint_path

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--run", type=Path, required=True, help="a finished mcff agent train run")
    parser.add_argument("--name", choices=tuple(SHIPPED_POLICIES), required=True)
    parser.add_argument("--made-by", default=None, help="the command that trained the run")
    parser.add_argument("--episodes", type=int, default=2, help="regression episodes (default 2)")
    args = parser.parse_args()
    run_manifest = args.run / "manifest.json"
    model = args.run / "final_model.zip"
    if not (run_manifest.is_file() and model.is_file()):
        parser.error(f"--run {args.run}: needs manifest.json and final_model.zip")
    trained = json.loads(run_manifest.read_text())
    if not trained.get("done"):
        parser.error(f"--run {args.run}: its manifest does not say the run finished")
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    target = SHIPPED_POLICIES[args.name]
    copy_without_log_path(model, target)
    keys = ("algo", "perception", "hidden_keys", "weather", "env_kwargs", "timesteps", "seed")
    manifest: dict[str, Any] = {"name": args.name, **{k: trained.get(k) for k in keys}}
    manifest |= {
        "gamma": trained["gamma"],
        "num_timesteps": trained.get("num_timesteps"),
        "detector_checkpoint_sha256": sha256(default_checkpoint_path()),
        "train_command": train_command(trained, f"runs/{target.stem}"),
        "made_by": args.made_by,
        # The run's own zip (its manifest names the algorithm): the bytes just shipped.
        "regression_episodes": regression_episodes(
            str(model), str(trained["perception"]), args.episodes
        ),
    }
    target.with_suffix(".json").write_text(json.dumps(manifest, indent=1) + "\n")
    print(json.dumps(manifest, indent=1))


if __name__ == "__main__":
    main()
