"""Quickstart: make MCFFDrive-v0, drive a few steps, save one rendered frame as a PNG.

    python examples/quickstart.py [--steps 5] [--out quickstart.png] [--weather fog]

The observation carries what the MCFF detector saw and how sure it was: per
object its box relative to the ego, the calibrated bound half-widths, MAU and
NMI (``obs["objects"]``, columns ``mcff_gym.observation.OBJ_*``), and scene
summaries (``obs["scene"]``). The frame shows the camera with ground truth in
black, predictions in green and the uncertainty bounds in purple, beside a
bird's-eye panel. Without a trained detector checkpoint the script says so and
uses ground-truth ("oracle") perception.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
from PIL import Image

import mcff_gym  # noqa: F401  (registers MCFFDrive-v0)
from detector.io.checkpoint import default_checkpoint_path
from mcff_gym.observation import DX_SCALE_M, MAX_HALF_WIDTH_M, OBJ_DX, OBJ_MAU, OBJ_NMI


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5, help="steps to drive (default 5)")
    parser.add_argument("--out", default="quickstart.png", help="PNG to write")
    parser.add_argument("--weather", default="clear", help="weather preset (default clear)")
    parser.add_argument("--seed", type=int, default=0, help="episode seed (default 0)")
    args = parser.parse_args()

    perception = "mcff"
    if not default_checkpoint_path().is_file():
        print(
            f"no detector checkpoint at {default_checkpoint_path()} (train one with "
            "`mcff detector train`); using perception='oracle' (ground-truth boxes)"
        )
        perception = "oracle"

    env = gym.make(
        "MCFFDrive-v0", render_mode="rgb_array", perception=perception, weather=args.weather
    )
    obs, info = env.reset(seed=args.seed)
    idle = 1  # highway-env's DiscreteMetaAction: 0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, ...
    for step in range(args.steps):
        obs, reward, terminated, truncated, info = env.step(idle)
        valid = obs["mask"] > 0
        nearest = obs["objects"][valid][:1]
        ahead = (
            f"nearest {nearest[0, OBJ_DX] * DX_SCALE_M:5.1f} m, "
            f"MAU {nearest[0, OBJ_MAU] * MAX_HALF_WIDTH_M:.2f} m, NMI {nearest[0, OBJ_NMI]:.2f}"
            if len(nearest)
            else "nothing detected"
        )
        print(
            f"step {step + 1}: reward {reward:.2f}, speed {info['speed_mps']:.1f} m/s, "
            f"{int(valid.sum())} objects ({ahead}), cost {info['cost']:.0f}"
        )
        if terminated or truncated:
            obs, info = env.reset()

    frame = env.render()
    assert isinstance(frame, np.ndarray)
    Image.fromarray(frame).save(args.out)
    print(f"wrote {args.out} ({frame.shape[1]} x {frame.shape[0]} px)")
    env.close()


if __name__ == "__main__":
    main()
