"""studies/ship_policy.py: the equivalent train command of a run's manifest, the shipped zip."""

from __future__ import annotations

import json
import shlex
import zipfile
from pathlib import Path

from ship_policy import copy_without_log_path, sha256, train_command

from agents.train import TrainConfig


def test_train_command_rebuilds_the_runs_config(tmp_path: Path) -> None:
    config = TrainConfig(
        perception="mcff",
        weather="mix",
        timesteps=25000,
        seed=3,
        gamma=0.99,
        n_envs=1,
        vec_env="dummy",
        eval_freq=5000,
        checkpoint_freq=2500,
        env_kwargs={"weather_mix_weights": [1, 2, 1, 1, 1, 3]},
        hidden_keys=("clear_range", "sensor_condition"),
        out_dir=tmp_path / "run",
    )
    command = train_command(config.manifest(), "runs/x")
    assert command == (
        "mcff agent train --algo ppo --perception mcff --weather mix --timesteps 25000 "
        "--seed 3 --gamma 0.99 --n-envs 1 --dummy-vec-env --eval-freq 5000 "
        "--checkpoint-freq 2500 --env-arg 'weather_mix_weights=[1,2,1,1,1,3]' "
        "--hide-obs clear_range,sensor_condition --out runs/x"
    )
    # The command line parses back into the same run (but its folder).
    from mcff.cli import build_parser

    args = build_parser().parse_args(shlex.split(command)[1:])
    assert args.hide_obs == ("clear_range", "sensor_condition") and args.seed == 3
    assert args.n_envs == 1 and args.dummy_vec_env and args.gamma == 0.99


def test_sha256_known_value(tmp_path: Path) -> None:
    path = tmp_path / "f"
    path.write_bytes(b"abc")
    assert sha256(path) == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"


def test_the_shipped_zip_drops_the_tensorboard_folder_and_keeps_the_rest(tmp_path: Path) -> None:
    model = tmp_path / "final_model.zip"
    data = {"tensorboard_log": "/somewhere/runs/x/tb", "gamma": 0.99, "n_steps": 256}
    with zipfile.ZipFile(model, "w") as zf:
        zf.writestr("data", json.dumps(data))
        zf.writestr("policy.pth", b"\x00\x01weights")
    target = tmp_path / "shipped.zip"
    copy_without_log_path(model, target)
    with zipfile.ZipFile(target) as zf:
        assert zf.namelist() == ["data", "policy.pth"]
        assert json.loads(zf.read("data")) == {**data, "tensorboard_log": None}
        assert zf.read("policy.pth") == b"\x00\x01weights"
    assert not list(tmp_path.glob(".*.tmp"))
