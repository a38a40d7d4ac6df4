"""Do trained PPO policies read the bounds? The action probabilities of docs/agents.md's probe.

    python studies/agent_probe.py --policies RUN.zip [RUN.zip ...] [--labels A B ...] \\
        [--driver default] [--weather mix] [--episodes 20] [--seed 5] [--factors 2,4] \\
        [--permutation-seed 0] [--quantiles 0.1,0.9] [--json OUT]

One driver policy (``--driver``, any ``mcff agent eval --policy``) drives
MCFFDrive-v0 with the MCFF perception for ``--episodes`` episodes, and every
observation it met is kept, so that every probed policy is shown the same
frames. Each probed policy then answers them as observed, with the bound
widths times each factor, and blind (``sensitivity``): the mean
probability of SLOWER and FASTER, the mean total-variation distance from the
observed answer and the fraction of frames whose most probable action
changes, over all frames and per weather. Prints a markdown table.

A second table permutes one feature group at a time (``FEATURE_GROUPS``:
widths, NMI, the scene's MAU and NMI, score, and three yardsticks, relative
velocity, position and ego speed) across the frames (``--permutation-seed``).
There each policy answers the frames as its own perception shows them: a
policy trained ``blind`` (its run's manifest) gets the uncertainty zeroed, so
its rows for the uncertainty groups are 0 by construction and its others are
the control. ``--policies default`` is the shipped policy (trained ``mcff``).
A third table, on the same views, gives the direction: P(SLOWER) with every
frame's group at each ``--quantiles`` of the values observed
(``QUANTILE_GROUPS``).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from sensitivity import (
    FEATURE_GROUPS,
    QUANTILE_GROUPS,
    Sensitivity,
    action_sensitivity,
    permutation_sensitivity,
    quantile_sensitivity,
    variant_names,
)

from agents.evaluate import load_policy
from agents.probe import ActionProbs, ProbeConfig, replay, sb3_action_probs
from mcff_gym.observation import without_uncertainty


def collect(
    driver: str, weather: str, episodes: int, seed: int
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The observations (batched) the driver met, and the weather of each (B,)."""
    config = ProbeConfig(weather=weather, episodes=episodes, seed=seed, perception="mcff")
    met = replay(load_policy(driver).policy, config, label=driver)
    return met.observations, met.weathers


def subset(observations: dict[str, np.ndarray], keep: np.ndarray) -> dict[str, np.ndarray]:
    return {k: v[keep] for k, v in observations.items()}


def row(label: str, frames: str, n: int, rows: list[Sensitivity]) -> str:
    cells = [label, frames, str(n)]
    cells += [f"{r.p('SLOWER'):.3f}" for r in rows]
    cells += [f"{r.p('FASTER'):.3f}" for r in rows]
    cells += [f"{r.total_variation:.3f} / {r.changed:.2f}" for r in rows[1:]]
    return "| " + " | ".join(cells) + " |"


def permutation_cells(rows: list[Sensitivity]) -> list[str]:
    """Per permuted group: the change of P(SLOWER) / total variation from observed."""
    observed = rows[0].p("SLOWER")
    return [f"{r.p('SLOWER') - observed:+.3f} / {r.total_variation:.3f}" for r in rows[1:]]


def quantile_cells(rows: list[Sensitivity], per_group: int) -> list[str]:
    """Per group: P(SLOWER) at each of its ``per_group`` quantiles."""
    shifted = rows[1:]
    return [
        " / ".join(f"{r.p('SLOWER'):.3f}" for r in shifted[i : i + per_group])
        for i in range(0, len(shifted), per_group)
    ]


def print_header(header: list[str]) -> None:
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))


def sensitivity_json(rows: list[Sensitivity]) -> list[dict[str, Any]]:
    return [
        {
            "variant": r.variant,
            "probs": r.probs.tolist(),
            "total_variation": r.total_variation,
            "changed": r.changed,
        }
        for r in rows
    ]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--policies", nargs="+", required=True, type=Path)
    parser.add_argument("--labels", nargs="+")
    parser.add_argument("--driver", default="default")
    parser.add_argument("--weather", default="mix")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--factors", default="2,4")
    parser.add_argument("--permutation-seed", type=int, default=0)
    parser.add_argument("--quantiles", default="0.1,0.9")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    labels = args.labels or [p.parent.name or str(p) for p in args.policies]  # "default"
    if len(labels) != len(args.policies):
        parser.error(f"{len(args.policies)} policies but {len(labels)} labels")
    try:
        factors = [float(f) for f in args.factors.split(",")]
    except ValueError:
        parser.error(f"--factors must be numbers separated by commas, got {args.factors!r}")
    if not all(np.isfinite(f) and f >= 0.0 for f in factors):
        parser.error(f"--factors must be finite and >= 0, got {args.factors!r}")
    try:
        quantiles = [float(q) for q in args.quantiles.split(",")]
    except ValueError:
        parser.error(f"--quantiles must be numbers separated by commas, got {args.quantiles!r}")
    if not all(0.0 <= q <= 1.0 for q in quantiles):
        parser.error(f"--quantiles must be in [0, 1], got {args.quantiles!r}")
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.json is not None and args.json.exists():
        parser.error(f"{args.json} exists; not overwriting it")

    try:  # a missing, corrupt or non-PPO zip is refused before any episode runs
        loaded = [load_policy(str(path)) for path in args.policies]
        probes = [sb3_action_probs(policy.policy) for policy in loaded]
    except (ValueError, FileNotFoundError) as error:
        parser.error(str(error))
    observations, weathers = collect(args.driver, args.weather, args.episodes, args.seed)
    variants = variant_names(factors)
    shifted = variants[1:]
    print(
        f"{len(weathers)} frames of {args.episodes} episodes (driver {args.driver}, "
        f"weather {args.weather}, seed {args.seed}); cells: P(SLOWER) and P(FASTER) per "
        "variant, then total variation from observed / fraction of argmax changed\n"
    )
    header = ["policy", "frames", "n"]
    header += [f"P(SLOWER) {v}" for v in variants] + [f"P(FASTER) {v}" for v in variants]
    header += [f"TV / changed, {v}" for v in shifted]
    print_header(header)
    report: dict[str, Any] = {"frames": len(weathers), "variants": variants, "policies": {}}
    groups = [("all", np.ones(len(weathers), dtype=bool))]
    groups += [(w, weathers == w) for w in sorted(set(weathers.tolist()))]
    for label, probe in zip(labels, probes, strict=True):
        report["policies"][label] = {}
        for name, keep in groups:
            rows = action_sensitivity(probe, subset(observations, keep), factors)
            print(row(label, name, int(keep.sum()), rows))
            report["policies"][label][name] = sensitivity_json(rows)

    views = [policy.perception or "unknown" for policy in loaded]  # unknown, oracle: as observed
    # Each perception's view of the frames, split by weather once for both tables.
    blind_view = without_uncertainty(observations)
    frames = {
        view: {
            name: subset(blind_view if view == "blind" else observations, keep)
            for name, keep in groups
        }
        for view in set(views)
    }

    def own_view_table(
        probe_rows: Callable[[ActionProbs, dict[str, np.ndarray]], list[Sensitivity]],
        cells: Callable[[list[Sensitivity]], list[str]],
    ) -> dict[str, Any]:
        """Each policy's rows on its own perception's view, all frames and per weather."""
        table: dict[str, Any] = {}
        for label, probe, view in zip(labels, probes, views, strict=True):
            entry: dict[str, Any] = {"view": view}
            for name, keep in groups:
                rows = probe_rows(probe, frames[view][name])
                line = [label, view, name, str(int(keep.sum())), f"{rows[0].p('SLOWER'):.3f}"]
                print("| " + " | ".join(line + cells(rows)) + " |")
                entry[name] = sensitivity_json(rows)
            table[label] = entry
        return table

    print(
        f"\nPermutation probe (seed {args.permutation_seed}), each policy on its own "
        "perception's view; cells: P(SLOWER) observed, then per permuted group "
        "the change of P(SLOWER) / total variation from observed\n"
    )
    print_header(["policy", "view", "frames", "n", "P(SLOWER)", *FEATURE_GROUPS])
    report["permutation"] = {
        "seed": args.permutation_seed,
        # One generator per row: a row's permutations do not depend on the rows before it.
        "policies": own_view_table(
            lambda probe, obs: permutation_sensitivity(
                probe, obs, np.random.default_rng(args.permutation_seed)
            ),
            permutation_cells,
        ),
    }
    print(
        f"\nQuantile probe, each policy on its own perception's view; cells: P(SLOWER) "
        f"observed, then per group P(SLOWER) with the group at quantile "
        f"{' / '.join(f'{q:g}' for q in quantiles)} of the frames' values\n"
    )
    print_header(["policy", "view", "frames", "n", "P(SLOWER)", *QUANTILE_GROUPS])
    report["quantile"] = {
        "quantiles": quantiles,
        "policies": own_view_table(
            lambda probe, obs: quantile_sensitivity(probe, obs, quantiles=quantiles),
            lambda rows: quantile_cells(rows, len(quantiles)),
        ),
    }
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
