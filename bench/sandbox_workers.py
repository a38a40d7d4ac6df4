"""`mcff sandbox generate --workers 2` against one worker, beside the machine's own ceiling.

    python bench/sandbox_workers.py --frames 600 --rounds 3 [--seed 7] [--out DIR] [--json OUT]

Each round runs three commands back to back, each a fresh ``mcff sandbox
generate`` process under ``OMP_NUM_THREADS=1``, timed from its start to its exit:

- ``one``: ``--workers 1`` over ``--frames`` frames;
- ``two``: ``--workers 2`` over the same frames, which must be byte-identical to ``one``'s;
- ``ceiling``: two ``--workers 1`` processes of the first half of the frames
  each, started together, which share nothing: what two cores give this
  machine at that moment for as much work, start-up included.

The speed-up is ``one / two``; ``one / ceiling`` is about the most any split
of the work into two processes could give in that round, since these
machines' cores do not always run two processes at full speed. Medians over
the rounds. Exits with status 1 if any ``two`` differs from ``one``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _command(out: Path, frames: int, seed: int, workers: int) -> list[str]:
    return [
        sys.executable, "-m", "mcff.cli", "sandbox", "generate", "--out", str(out),
        "--frames", str(frames), "--seed", str(seed), "--workers", str(workers), "--no-progress",
    ]  # fmt: skip


def _timed(*commands: list[str]) -> float:
    """Wall seconds from starting every command together until the last exits."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    start = time.perf_counter()
    processes = [
        subprocess.Popen(c, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        for c in commands
    ]
    for process, command in zip(processes, commands, strict=True):
        _, err = process.communicate()
        if process.returncode != 0:
            raise SystemExit(f"{' '.join(command)} failed:\n{err.decode()[-2000:]}")
    return time.perf_counter() - start


def tree_digest(root: Path) -> str:
    """sha256 over every file's relative path and bytes under ``root``, in sorted order."""
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


def run_rounds(frames: int, rounds: int, seed: int, scratch: Path) -> dict[str, object]:
    """``rounds`` rounds of one / two / ceiling in ``scratch`` -> the report."""
    rows = []
    for r in range(rounds):
        one, two = scratch / f"one_{r}", scratch / f"two_{r}"
        halves = [scratch / f"half_{r}_{k}" for k in range(2)]
        t_one = _timed(_command(one, frames, seed, 1))
        t_two = _timed(_command(two, frames, seed, 2))
        t_ceiling = _timed(*(_command(h, frames // 2, seed, 1) for h in halves))
        same = tree_digest(one) == tree_digest(two)
        row = {"one_s": t_one, "two_s": t_two, "ceiling_s": t_ceiling, "byte_identical": same,
               "speed_up": t_one / t_two, "ceiling_speed_up": t_one / t_ceiling}  # fmt: skip
        rows.append(row)
        print(
            f"round {r + 1}: one {t_one:.2f} s, two {t_two:.2f} s ({row['speed_up']:.2f}x), "
            f"ceiling {t_ceiling:.2f} s ({row['ceiling_speed_up']:.2f}x), "
            f"{'byte-identical' if same else 'OUTPUTS DIFFER'}",
            flush=True,
        )
        for path in (one, two, *halves):
            shutil.rmtree(path, ignore_errors=True)
    return {
        "frames": frames,
        "seed": seed,
        "rounds": rows,
        "median_speed_up": float(np.median([row["speed_up"] for row in rows])),
        "median_ceiling_speed_up": float(np.median([row["ceiling_speed_up"] for row in rows])),
        "byte_identical": all(row["byte_identical"] for row in rows),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--frames", type=int, default=600, help="frames per run, >= 2")
    parser.add_argument("--rounds", type=int, default=3, help=">= 1")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--out", type=Path, default=None, help="scratch folder (default: a temp)")
    parser.add_argument("--json", type=Path, default=None, help="write the report here")
    args = parser.parse_args(argv)
    if args.frames < 2 or args.rounds < 1:
        parser.error("--frames must be >= 2 and --rounds >= 1")
    with tempfile.TemporaryDirectory(dir=args.out) as scratch:
        report = run_rounds(args.frames, args.rounds, args.seed, Path(scratch))
    print(
        f"median speed-up {report['median_speed_up']:.2f}x "
        f"(ceiling {report['median_ceiling_speed_up']:.2f}x) over {args.rounds} rounds "
        f"of {args.frames} frames"
    )
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0 if report["byte_identical"] else 1


if __name__ == "__main__":
    sys.exit(main())
