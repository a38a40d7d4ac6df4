"""Draw docs/figures/demo_frame.png: one frame of MCFFDrive-v0 as the demo renders it.

    python docs/figures/make_demo_frame.py [--perception mcff] [--weather fog] [--steps 4]

The camera (ground truth black, predictions green, calibrated bounds purple)
beside the bird's-eye panel, from ``env.render()`` after a few IDLE steps.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np
from PIL import Image

import mcff_gym  # noqa: F401  (registers MCFFDrive-v0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--perception", default="mcff", choices=("mcff", "oracle", "blind"))
    parser.add_argument("--weather", default="fog")
    parser.add_argument("--severity", type=float, default=0.5)
    parser.add_argument("--steps", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("demo_frame.png"))
    args = parser.parse_args()

    env = gym.make(
        "MCFFDrive-v0",
        render_mode="rgb_array",
        perception=args.perception,
        weather=args.weather,
        severity=args.severity,
    )
    env.reset(seed=args.seed)
    for _ in range(args.steps):
        _, _, terminated, truncated, _ = env.step(1)  # IDLE
        if terminated or truncated:
            break
    frame = env.render()
    env.close()
    assert isinstance(frame, np.ndarray)
    Image.fromarray(frame).save(args.out, optimize=True)
    print(f"wrote {args.out} ({frame.shape[1]} x {frame.shape[0]} px, {args.out.stat().st_size} B)")


if __name__ == "__main__":
    main()
