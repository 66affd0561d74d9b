"""The `dcuav` command: a thin argparse shell over callable entry points.

Each command lives with the code it drives; the module `_COMMANDS` names for it exposes
``register(subparsers)`` that adds its sub-commands with ``set_defaults(func=...)``. `func`
takes the parsed namespace and returns the exit code. Heavy imports (rerun, casadi, zenoh)
stay inside the command functions, so `dcuav uav` never pays for rerun, and `main` imports
only the module of the command it is given (every module only for ``--help`` or an unknown
command): building the whole parser imports the benchmarks, the simulator and numpy, ~0.25 s
of CPU that every process of a run would pay at start.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys

_COMMANDS = {
    "plan": "uav.cli",
    "run": "gcu.cli",
    "gcu": "common.services",  # the Zenoh services
    "uav": "common.services",
    "record": "common.logger",  # the Rerun logger service
    "bench": "common.bench",  # bench planner | avoidance | runtime | recording
}
_COMMAND_MODULES = tuple(dict.fromkeys(_COMMANDS.values()))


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


def main(argv: list[str] | None = None) -> int:
    """Parse `argv` with the module of the command it names (all of dcuav's for `--help` or
    an unknown command), run the one chosen and return its exit code (2 for a bad argument,
    130 when interrupted)."""
    # One BLAS thread (unless the user chose): dcuav's matrices are far too small to share,
    # and OpenBLAS starting a thread per core costs ~0.06 s of CPU at numpy's import.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    words = sys.argv[1:] if argv is None else argv
    command = words[0] if words else None  # dcuav has no option before the command
    modules = (_COMMANDS[command],) if command in _COMMANDS else _COMMAND_MODULES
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


def exit_without_teardown(code: int):
    """End a service process (`python -m common.services|common.logger|common.forkserver`,
    and every child of the fork server) once its command has returned: everything it wrote
    is closed by then (summary, recording, zenoh session), so skip the interpreter's
    teardown, which with numba loaded takes ~0.17 s (README, Runtime: how to measure it) that
    the launcher of a run would wait for."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):  # a closed pipe must not lose the exit code
            stream.flush()
    os._exit(code)


if __name__ == "__main__":  # `python -m common.cli`: run the imported module, whose CliError
    from common.cli import main as _main  # is the class the command modules raise

    sys.exit(_main())
