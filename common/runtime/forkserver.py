"""A fork server for the processes of a run: the runtime is loaded once, not once per process.

A fresh service process spends ~0.15 s of CPU importing Zenoh, numpy and the dcuav services,
and a UAV process another ~0.35 s importing numba and loading the compiled planner
(`dcuav.uav.planner_kernel`); ten UAVs, the GCU and the logger on two cores cost seconds before the
first tick. The fork server is one process (``python -m dcuav.common.runtime.forkserver FD``,
started by `ForkServer.start`) that loads in two stages and forks one child per request:

1. at its start, the runtime every service shares (Zenoh, the services, the GCU node, the
   logger's module without rerun): the GCU and the logger are forked from it;
2. before the first ``uav`` child, the UAV service and the planner's kernels: every UAV is
   forked from it. The GCU and the logger, forked before, start meanwhile.

Before each ``gcu``, ``uav`` or ``record`` child it also parses the child's scenario
(`_parse_scenario`: memoised by `Scenario.from_file`), so a fleet's UAVs do not each parse it.

A child runs ``dcuav ARGS`` (`dcuav.common.cli.main`: ``gcu ...``, ``record ...``, ``uav ...``)
like a freshly started process and shares the loaded code with the server and its siblings
(copy on write).

Rules that keep a forked child equal to a fresh process:

- The server never opens a Zenoh session (a session must never be forked,
  ``../shared/NOTES-deps.md``) and has no thread of its own when it forks.
- Each child gets the launcher's pipes as its stdin (EOF: the launcher is gone) and stdout
  (status lines), passed over a unix socket with SCM_RIGHTS; stderr is the launcher's, like
  every child's. It runs in a session of its own (a terminal's Ctrl-C reaches only the
  launcher), with default signal dispositions, and ends without the interpreter's teardown.
- The server reaps its children and reports each exit code; the launcher signals a child
  through a pidfd the server sends along (never by a pid that may have been reused).
- If the server dies (killed, crashed), its children run on (they are not its session's) and
  the launcher still sees each one end, from its pidfd, but not with what code: nobody is left
  to reap it for the launcher. Such a child has ``exit_known`` False (and `UNKNOWN_EXIT` as
  its code) and `ForkServer.died` gives the server's own code, so the launcher reports the
  server's death, not a child that was fine.

Protocol (SOCK_SEQPACKET, one JSON object per packet): the launcher sends
``{"name", "args"}`` with the child's stdin and stdout descriptors; the server answers
``{"spawned": name, "pid"}`` (with a pidfd when the platform has them) or ``{"failed": name,
"error"}``, and later ``{"exited": pid, "code"}`` (negative: killed by that signal). When the
launcher closes the socket, the server waits for its children (once the launcher has closed
their stdin too, or died, they stop), kills what is left after a grace period and exits.
A forked child keeps the server's command line (``ps -f``: ``python -m
dcuav.common.runtime.forkserver``)
but is named ``dcuav-NAME`` (``ps``, ``top``, ``pgrep -l dcuav``: the thread name, 15 bytes).
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import IO

MAX_PACKET = 1 << 16
READY_TIMEOUT_S = 60.0  # a stage of the server's loading (kernels from the cache: ~0.35 s)
PLANNER_COMMAND = "uav"  # the command whose children need the planner (stage 2)
SCENARIO_COMMANDS = ("gcu", "uav", "record")  # their first argument is a scenario
GRACE_S = 5.0


class ForkServerError(RuntimeError):
    """The fork server could not start, or could not fork a child."""


# ---------------------------------------------------------------------------------------------
# The launcher's side
# The code of a child that ended after its server died (nobody could report its real code:
# `ForkedProcess.exit_known` is then False, and the launcher blames the server, not the child).
UNKNOWN_EXIT = -signal.SIGKILL


def exit_text(code: int) -> str:
    """How a process ended, from its exit code (negative: the signal that killed it)."""
    if code >= 0:
        return f"exited with code {code}"
    try:
        name = f" ({signal.Signals(-code).name})"
    except ValueError:
        name = ""
    return f"was killed by signal {-code}{name}"


class ForkedProcess:
    """A child of the fork server, with the parts of `subprocess.Popen` the launcher uses."""

    def __init__(self, name: str, pid: int, pidfd: int | None, stdin: IO, stdout: IO) -> None:
        self.name = name
        self.pid = pid
        self.stdin = stdin
        self.stdout = stdout
        self.returncode: int | None = None
        self.exit_known = True  # False: it ended after its server died (`UNKNOWN_EXIT`)
        self._pidfd = pidfd
        self._lock = threading.Lock()  # the pidfd is closed by one thread, used by another
        self._exited = threading.Event()
        self._server_lost = False

    def _set_exit(self, code: int, *, known: bool = True) -> None:
        with self._lock:
            if self.returncode is None:
                self.returncode = code
                self.exit_known = known
            if self._pidfd is not None:
                with contextlib.suppress(OSError):
                    os.close(self._pidfd)
                self._pidfd = None
        self._exited.set()

    def _ended_unreported(self, timeout: float) -> bool:
        """With no server to report it (it died): whether the process has ended, from its
        pidfd (waiting up to `timeout`); its exit code is then unknown (`UNKNOWN_EXIT`)."""
        if not self._server_lost:
            return False
        ended = False
        with self._lock:
            pidfd = self._pidfd
            if pidfd is None:  # no pidfds on this platform: whether the pid is still there
                try:
                    os.kill(self.pid, 0)
                except ProcessLookupError:
                    ended = True
                except OSError:
                    pass
            else:
                with contextlib.suppress(OSError, ValueError):
                    ended = bool(select.select([pidfd], [], [], timeout)[0])
        if ended:
            self._set_exit(UNKNOWN_EXIT, known=False)
        return ended

    def poll(self) -> int | None:
        if self.returncode is None:
            self._ended_unreported(0.0)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._exited.is_set() and not self._ended_unreported(0.0):
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise subprocess.TimeoutExpired(self.name, timeout)
            step = 0.05 if self._server_lost else 0.5
            self._exited.wait(step if left is None else min(step, left))
        return self.returncode

    def send_signal(self, sig: int) -> None:
        with self._lock:
            if self.returncode is not None:
                return  # reaped: its pid may belong to another process by now
            if self._pidfd is not None:
                with contextlib.suppress(OSError):
                    signal.pidfd_send_signal(self._pidfd, sig)
                return
        with contextlib.suppress(ProcessLookupError):  # no pidfds on this platform
            os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class ForkServer:
    """The launcher's handle on one fork server process (`start`, `spawn`, `close`)."""

    def __init__(self, python: str, env: dict[str, str]) -> None:
        self.python = python
        # No BLAS threads in the server: it must have no thread of its own when it forks.
        self.env = {**env, "OPENBLAS_NUM_THREADS": "1"}
        self.proc: subprocess.Popen | None = None
        self._sock: socket.socket | None = None
        self._children: dict[int, ForkedProcess] = {}  # by pid
        self._early_exits: dict[int, int] = {}  # reported before `spawn` registered them
        self._replies: dict[str, dict] = {}
        self._abandoned: set[str] = set()  # spawns given up on: a late reply is dropped
        self._cond = threading.Condition()
        self._reader: threading.Thread | None = None
        self._lost = ""
        self._closing = False

    def start(self) -> subprocess.Popen:
        """Start the server process (it loads the runtime meanwhile; `spawn` waits for it)."""
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self.proc = subprocess.Popen(
                [self.python, "-m", "dcuav.common.runtime.forkserver", str(theirs.fileno())],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                pass_fds=(theirs.fileno(),),
                env=self.env,
                start_new_session=True,
            )
        finally:
            theirs.close()
        self._sock = ours
        self._reader = threading.Thread(target=self._read, name="forkserver", daemon=True)
        self._reader.start()
        return self.proc

    def _read(self) -> None:
        try:
            while True:
                msg, fds, _flags, _addr = socket.recv_fds(self._sock, MAX_PACKET, 1)
                for fd in fds:
                    os.set_inheritable(fd, False)
                if not msg:
                    break
                reply = json.loads(msg)
                with self._cond:
                    if "exited" in reply:
                        pid, code = int(reply["exited"]), int(reply["code"])
                        child = self._children.get(pid)
                        if child is not None:
                            child._set_exit(code)
                        else:
                            self._early_exits[pid] = code
                    else:
                        name = reply.get("spawned") or reply.get("failed")
                        if name in self._abandoned:  # too late: its child sees EOF and ends
                            self._abandoned.discard(name)
                            for fd in fds:
                                os.close(fd)
                        else:
                            reply["pidfd"] = fds[0] if fds else None
                            self._replies[name] = reply
                    self._cond.notify_all()
        except (OSError, ValueError) as exc:
            self._lost = str(exc)
        with self._cond:
            self._lost = self._lost or "the fork server exited"
            for child in self._children.values():
                child._server_lost = True  # no more reports: its pidfd tells when it ends
            self._cond.notify_all()

    def spawn(self, name: str, args: list[str], timeout_s: float = READY_TIMEOUT_S):
        """Fork a child running ``dcuav ARGS``; a `ForkedProcess` with text stdin and stdout.
        Raises `ForkServerError` if the server cannot fork it."""
        stdin_r, stdin_w = os.pipe()
        stdout_r, stdout_w = os.pipe()
        ours = [stdin_w, stdout_r]
        try:
            try:
                request = json.dumps({"name": name, "args": list(args)}).encode()
                socket.send_fds(self._sock, [request], [stdin_r, stdout_w])
            except OSError as exc:
                raise ForkServerError(f"cannot reach the fork server: {exc}") from None
            finally:
                for fd in (stdin_r, stdout_w):  # the server has its own copies now
                    with contextlib.suppress(OSError):
                        os.close(fd)
            reply = self._reply(name, timeout_s)
            with self._cond:
                pid = int(reply["pid"])
                child = ForkedProcess(
                    name,
                    pid,
                    reply["pidfd"],
                    os.fdopen(stdin_w, "w"),
                    os.fdopen(stdout_r, "r", buffering=1),
                )
                ours = []
                self._children[pid] = child
                child._server_lost = bool(self._lost)
                if pid in self._early_exits:
                    child._set_exit(self._early_exits.pop(pid))
            return child
        finally:
            for fd in ours:  # not handed over to a ForkedProcess: failed or interrupted
                with contextlib.suppress(OSError):
                    os.close(fd)

    def died(self) -> int | None:
        """The server's exit code if it ended before `close` (killed, crashed: its children's
        exit codes are then lost), else None."""
        if self.proc is None or self._closing:
            return None
        return self.proc.poll()

    def _reply(self, name: str, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while name not in self._replies and not self._lost:
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    break
                self._cond.wait(min(left, 0.5))
            reply = self._replies.pop(name, None)
            if reply is None:
                self._abandoned.add(name)
            code = self.proc.poll()
        if reply is None and self._lost and code is None:
            # Its socket closed: the server has ended or is ending; say how, if it does soon.
            with contextlib.suppress(subprocess.TimeoutExpired):
                code = self.proc.wait(timeout=1.0)
        if reply is None or "spawned" not in reply:
            gone = f"the fork server {exit_text(code)}" if code is not None else ""
            why = (
                (reply or {}).get("error") or gone or self._lost or f"no answer in {timeout_s:g} s"
            )
            raise ForkServerError(f"cannot fork {name}: {why}")
        return reply

    def close(self, grace_s: float = GRACE_S) -> None:
        """Close the socket (the server then waits up to its `GRACE_S` for its children, kills
        what is left, and exits) and reap the server."""
        self._closing = True
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.shutdown(socket.SHUT_RDWR)
            self._sock.close()
            self._sock = None
        if self.proc is not None:
            try:
                self.proc.wait(timeout=GRACE_S + grace_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=grace_s)
        if self._reader is not None:
            self._reader.join(timeout=grace_s)


# ---------------------------------------------------------------------------------------------
# The server's side
def serve(sock_fd: int) -> int:
    """The fork server's loop (see the module docstring); returns its exit code."""
    import zenoh  # noqa: F401 - imported, never opened: the children open their sessions

    from dcuav.common.runtime import logger, services  # noqa: F401 - stage 1: for every child
    from dcuav.gcu import node  # noqa: F401

    planner: str | None = None  # stage 2: "" once loaded, the error if it could not be
    sock = socket.socket(fileno=sock_fd)
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda signum, frame: None)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the launcher decides when its children stop
    children: dict[int, str] = {}

    def send(reply: dict, fds=()) -> bool:
        try:
            socket.send_fds(sock, [json.dumps(reply).encode()], list(fds))
            return True
        except OSError:
            return False  # the launcher is gone

    def reap(block: bool = False) -> None:
        while children:
            try:
                pid, status = os.waitpid(-1, 0 if block else os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            if children.pop(pid, None) is not None:
                send({"exited": pid, "code": os.waitstatus_to_exitcode(status)})

    try:
        while True:
            ready, _, _ = select.select([sock, wake_r], [], [], 1.0)
            if wake_r in ready:
                with contextlib.suppress(BlockingIOError):
                    os.read(wake_r, 4096)
            reap()
            if sock not in ready:
                continue
            try:
                msg, fds, _flags, _addr = socket.recv_fds(sock, MAX_PACKET, 2)
            except OSError:
                break
            if not msg:
                break  # the launcher is done (or gone)
            name = "?"
            try:
                req = json.loads(msg)
                name, args = str(req["name"]), [str(a) for a in req["args"]]
                if len(fds) != 2:
                    raise ValueError(f"expected 2 descriptors, got {len(fds)}")
                if args[:1] == [PLANNER_COMMAND]:
                    if planner is None:  # stage 2, once: the children forked before start
                        planner = _load_planner()
                    if planner:
                        raise RuntimeError(planner)
                _parse_scenario(args)
                threads = len(os.listdir("/proc/self/task")) if os.path.isdir("/proc") else 1
                if threads != 1:
                    raise RuntimeError(f"the server has {threads} threads: it cannot fork")
                sys.stdout.flush()
                sys.stderr.flush()
                pid = os.fork()
            except (ValueError, KeyError, TypeError, RuntimeError, OSError) as exc:
                for fd in fds:
                    os.close(fd)
                if not send({"failed": name, "error": f"{type(exc).__name__}: {exc}"}):
                    break
                continue
            if pid == 0:
                _child(name, args, fds, (sock.fileno(), wake_r, wake_w))  # never returns
            for fd in fds:
                os.close(fd)
            children[pid] = name
            pidfds = []
            with contextlib.suppress(AttributeError, OSError):
                pidfds.append(os.pidfd_open(pid))
            sent = send({"spawned": name, "pid": pid}, pidfds)
            for fd in pidfds:
                os.close(fd)
            if not sent:
                break
    finally:
        # The launcher is done or gone: the children see their stdin close (the launcher's
        # end of it) and stop; what is left after the grace period is killed. All reaped.
        deadline = time.monotonic() + GRACE_S
        while children and time.monotonic() < deadline:
            reap()
            time.sleep(0.02)
        for pid in children:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        reap(block=True)
    return 0


def _parse_scenario(args: list[str]) -> None:
    """Parse the scenario a service child is given (``gcu``, ``uav``, ``record`` SCENARIO
    ...) here, before forking it: `Scenario.from_file` memoises what it parsed, so every
    child forked after finds it parsed (a fleet's UAV processes each spent ~35 ms of CPU on a
    200-obstacle file, 3.5 s for 100 of them). A scenario that does not load is left to the
    child, which reports it as it would have."""
    if len(args) < 2 or args[0] not in SCENARIO_COMMANDS or args[1].startswith("-"):
        return
    from dcuav.common.domain.scenario import Scenario, ScenarioError

    with contextlib.suppress(ScenarioError):
        Scenario.load(args[1])


def _load_planner() -> str:
    """Stage 2: the UAV service and the planner's compiled kernels (from numba's cache); ""
    once loaded, else what went wrong (the server goes on: its other children run on, and
    every UAV request is refused with that error). The kernels come first, before the
    planner's import evaluates the model: on a cold cache their compilation (15-20 s) is
    announced on stderr, the launcher's. SIGCHLD waits meanwhile: a child that ends must not
    interrupt numba's compiler."""
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGCHLD})
    try:
        from dcuav.uav.planner_kernel import load_kernels

        load_kernels()
        from dcuav.uav import node  # noqa: F401
        from dcuav.uav.planner import compile_kernels

        compile_kernels()
        return ""
    except Exception as exc:  # noqa: BLE001 - any error of the UAV code or numba's
        return f"cannot load the planner: {type(exc).__name__}: {exc}"
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGCHLD})


def _child(name: str, args: list[str], fds: list[int], close: tuple[int, ...]) -> None:
    """In the forked child: become a fresh ``dcuav`` service process and run `args`; never
    returns (whatever happens, it ends in `process.exit_without_teardown`)."""
    from dcuav.common.runtime import process  # loaded by the server already

    code = process.EXIT_CRASHED
    try:
        with contextlib.suppress(OSError), open("/proc/self/comm", "w") as comm:
            comm.write(f"dcuav-{name}"[:15])  # what ps and top show (Linux; 15 bytes at most)
        signal.set_wakeup_fd(-1)
        for sig in (signal.SIGCHLD, signal.SIGTERM):
            signal.signal(sig, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)  # as a fresh interpreter
        for fd in close:
            os.close(fd)
        os.setsid()
        os.dup2(fds[0], 0)
        os.dup2(fds[1], 1)
        for fd in fds:
            os.close(fd)
        code = process.main(args)
    except SystemExit as exc:  # argparse, as `sys.exit` would end a fresh interpreter
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:  # noqa: BLE001 - reported, then the crash code
        import traceback

        traceback.print_exc()
    finally:
        # No signal may interrupt the exit and return this child into the server's loop.
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        process.exit_without_teardown(code)


if __name__ == "__main__":
    from dcuav.common.runtime import process

    process.exit_without_teardown(serve(int(sys.argv[1])))
