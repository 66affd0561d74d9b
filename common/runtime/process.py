"""What every dcuav process shares: its exit codes, `CliError`, the command dispatcher, the
status lines the launcher reads, the check of an output directory (`check_out_dir`) and the
fast exit of a service process.

The commands register themselves (``register(subparsers)``, see `dcuav.common.cli`);
`dispatch` parses a command line with the module of the command it names only, runs it and
turns its errors into exit codes, the same for ``dcuav ...`` and for a child of the fork
server (`dcuav.common.runtime.forkserver`), which runs the service commands in
`SERVICE_COMMANDS`.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

EXIT_OK, EXIT_NOT_OK, EXIT_BAD_ARGUMENT, EXIT_FAILED, EXIT_CRASHED, EXIT_STOPPED = (
    0,
    1,
    2,
    3,
    4,
    130,
)


# The commands a run's processes execute (the fork server's children, ``python -m`` of this
# module): each module exposes ``register(subparsers)``. `dcuav.common.cli` adds the rest.
SERVICE_COMMANDS = {
    "gcu": "dcuav.common.runtime.services",
    "uav": "dcuav.common.runtime.services",
    "record": "dcuav.common.runtime.logger",  # the Rerun logger service
}


STATUS_PREFIX = "@dcuav "  # a status line for the launcher (`dcuav.common.runtime.launch`)


def status_line(event: str, **fields: Any) -> str:
    """One machine-readable status line (what the services print for the launcher)."""
    return STATUS_PREFIX + json.dumps({"event": event, **fields}, sort_keys=True)


def parse_status(line: str) -> dict[str, Any] | None:
    """The status in `line`, or None for ordinary output."""
    if not line.startswith(STATUS_PREFIX):
        return None
    try:
        status = json.loads(line[len(STATUS_PREFIX) :])
    except json.JSONDecodeError:
        return None
    return status if isinstance(status, dict) and isinstance(status.get("event"), str) else None


class CliError(Exception):
    """A bad argument: printed as one line naming it, exit code 2."""


def check_out_dir(path: str | Path, flag: str = "--out") -> Path:
    """`path` as a directory this process can write files in, created (with its parents) if
    need be; else `CliError`, one line naming the path and the problem. Runs call it before
    anything starts, so a bad ``--out`` fails at once, not when the flight is over. Writing a
    file is the test (as root, permission bits alone would pass a read-only mount or an
    immutable directory)."""
    import tempfile

    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise CliError(f"{flag} {out}: exists and is not a directory") from None
    except NotADirectoryError:
        blocker = next((p for p in out.parents if p.exists() and not p.is_dir()), out.parent)
        raise CliError(f"{flag} {out}: {blocker} is not a directory") from None
    except OSError as exc:
        raise CliError(f"{flag} {out}: cannot create the directory ({exc.strerror})") from None
    try:
        fd, probe = tempfile.mkstemp(prefix=".dcuav-write-test-", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise CliError(f"{flag} {out}: cannot write in this directory ({exc.strerror})") from None
    return out


class _Parser(argparse.ArgumentParser):
    """Bad arguments give one line naming the argument (and exit code 2), not a usage dump."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser(modules) -> argparse.ArgumentParser:
    """The ``dcuav`` parser with the sub-commands of `modules` (each ``register(sub)``)."""
    parser = _Parser(
        prog="dcuav",
        description="Safe UAV trajectory planning with the decomposition-coordination method.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in modules:
        importlib.import_module(name).register(sub)
    return parser


def dispatch(argv: list[str] | None, commands: Mapping[str, str]) -> int:
    """Parse `argv` with the module of the command it names (all of `commands`' modules for
    ``--help`` or an unknown command), run the one chosen and return its exit code (2 for a
    bad argument, 130 when interrupted)."""
    # One BLAS thread (unless the user chose): dcuav's matrices are far too small to share,
    # and OpenBLAS starting a thread per core costs ~0.06 s of CPU at numpy's import.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    words = sys.argv[1:] if argv is None else argv
    command = words[0] if words else None  # dcuav has no option before the command
    every = tuple(dict.fromkeys(commands.values()))
    parser = build_parser((commands[command],) if command in commands else every)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CliError as exc:
        print(f"dcuav {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_ARGUMENT
    except BrokenPipeError:  # the reader went away (`dcuav plan --json | head`)
        sys.stderr.close()
        return EXIT_OK
    except KeyboardInterrupt:
        print(f"dcuav {args.command}: interrupted", file=sys.stderr)
        return EXIT_STOPPED


def main(argv: list[str] | None = None) -> int:
    """One service command (`SERVICE_COMMANDS`), as ``dcuav gcu|uav|record ...`` would run it."""
    return dispatch(argv, SERVICE_COMMANDS)


def exit_without_teardown(code: int):
    """End a service process (``python -m`` of this module, of `dcuav.common.runtime.logger`
    or `dcuav.common.runtime.forkserver`, and every child of the fork server) once its
    command has returned: everything it wrote is closed by then (summary, recording, zenoh
    session), so skip the interpreter's teardown, which with numba loaded takes ~0.17 s that
    the launcher of a run would wait for."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):  # a closed pipe must not lose the exit code
            stream.flush()
    os._exit(code)
