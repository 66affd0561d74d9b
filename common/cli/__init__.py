"""The `dcuav` command: a thin argparse shell over callable entry points.

Each command lives with the code it drives; the module `COMMANDS` names for it exposes
``register(subparsers)`` that adds its sub-commands with ``set_defaults(func=...)``. `func`
takes the parsed namespace and returns the exit code. Heavy imports (rerun, casadi, zenoh)
stay inside the command functions, so `dcuav uav` never pays for rerun, and `main` imports
only the module of the command it is given (every module only for ``--help`` or an unknown
command): building the whole parser imports the benchmarks, the simulator and numpy, ~0.25 s
of CPU that every process of a run would pay at start. The parsing, the error handling and
the exit codes are `dcuav.common.runtime.process.dispatch`'s, so a service
behaves the same whether it was started as ``dcuav gcu`` or forked by the fork server.
"""

from __future__ import annotations

import argparse

from dcuav.common.runtime import process
from dcuav.common.runtime.process import SERVICE_COMMANDS, dispatch

COMMANDS = {
    "run": "dcuav.common.cli.run",
    "plan": "dcuav.common.cli.plan",
    "report": "dcuav.common.cli.report",
    "batch": "dcuav.common.cli.batch",  # many in-process runs in parallel, one results table
    "auth": "dcuav.common.cli.auth",  # credentials and the hub's access control for a run
    **SERVICE_COMMANDS,  # gcu, uav, record: the processes of a run
    "router": "dcuav.common.runtime.router",  # the zenoh router of a compose stack
    "health": "dcuav.common.runtime.router",  # a container's health check
    "bench": "dcuav.common.bench",  # bench planner | avoidance | fleet | traffic | ...
}
COMMAND_MODULES = tuple(dict.fromkeys(COMMANDS.values()))

__all__ = ["COMMANDS", "COMMAND_MODULES", "build_parser", "main"]


def build_parser(modules=COMMAND_MODULES) -> argparse.ArgumentParser:
    """The ``dcuav`` parser with the commands of `modules` (default: all of them)."""
    return process.build_parser(modules)


def main(argv: list[str] | None = None) -> int:
    """Run the ``dcuav`` command line `argv` (default: ``sys.argv[1:]``); its exit code."""
    return dispatch(argv, COMMANDS)
