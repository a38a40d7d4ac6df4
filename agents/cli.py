"""The ``mcff`` command line.

It lives in ``agents``, the top of the import chain ``detector <- mcff_gym <-
agents``, because ``mcff demo`` and ``mcff agent`` need all three packages;
each package registers its own command group, so the lower packages never
import upward. Handlers return an exit code: 0 success, 1 not built yet or
failed, 2 bad arguments (argparse's convention).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import detector.cli
import mcff_gym.cli

_NOT_BUILT = {
    "train": "SB3 training on uncertainty observations",
    "eval": "policy evaluation with confidence intervals",
    "compare": "several policies in one table and plot",
}


def _not_built(name: str) -> int:
    print(f"mcff agent {name}: not implemented yet (issue 6)", file=sys.stderr)
    return 1


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``agent`` command group."""
    group = subparsers.add_parser("agent", help="SB3 agents on uncertainty observations")
    commands = group.add_subparsers(dest="agent_command", metavar="COMMAND", required=True)
    for name, summary in _NOT_BUILT.items():
        sub = commands.add_parser(name, help=f"{summary} (not built yet)")
        sub.set_defaults(handler=lambda args, name=name: _not_built(name))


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
