"""The `dcuav` command: a thin argparse shell over callable entry points.

Each command lives with the code it drives; a module listed in `_COMMAND_MODULES` exposes
``register(subparsers)`` that adds its sub-commands with ``set_defaults(func=...)``. `func`
takes the parsed namespace and returns the exit code. Heavy imports (rerun, casadi, zenoh)
stay inside the command functions, so `dcuav uav` never pays for rerun.
"""

from __future__ import annotations

import argparse
import importlib
import sys

_COMMAND_MODULES = (
    "uav.cli",  # plan
    "gcu.cli",  # run
    "common.services",  # gcu, uav (the Zenoh services)
    "common.logger",  # record (the Rerun logger service)
    "common.bench",  # bench planner | avoidance | runtime | recording
)


class CliError(Exception):
    """A bad argument: printed as one line naming it, exit code 2."""


class _Parser(argparse.ArgumentParser):
    """Bad arguments give one line naming the argument (and exit code 2), not a usage dump."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser(modules=_COMMAND_MODULES) -> argparse.ArgumentParser:
    parser = _Parser(
        prog="dcuav",
        description="Safe UAV trajectory planning with the decomposition-coordination method.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in modules:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None, modules=_COMMAND_MODULES) -> int:
    """Parse `argv` with the commands of `modules` (default: all of dcuav's), run the one
    chosen and return its exit code (2 for a bad argument, 130 when interrupted)."""
    parser = build_parser(modules)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CliError as exc:
        print(f"dcuav {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader went away (`dcuav plan --json | head`)
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print(f"dcuav {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # `python -m common.cli`: run the imported module, whose CliError
    from common.cli import main as _main  # is the class the command modules raise

    sys.exit(_main())
