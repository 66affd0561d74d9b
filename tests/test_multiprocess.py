"""`dcuav run` as real OS processes (tier 2 of the messaging tests): exit codes, summaries equal
to the in-process loop's, determinism, 10+ UAVs, and no process left behind after Ctrl-C.

Every subprocess has a timeout; readiness is waited on by reading the launcher's output with a
deadline, never by sleeping.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from dcuav.common.domain.scenario import Scenario, shipped

RUN_TIMEOUT_S = 300  # one whole `dcuav run`, generous for 2 shared cores
DCUAV = [sys.executable, "-m", "dcuav.common.cli"]
ROOT = Path(__file__).resolve().parent.parent


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DCUAV_")}
    env["PYTHONUNBUFFERED"] = "1"
    return env


def dcuav(*args: str, timeout: float = RUN_TIMEOUT_S, env=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*DCUAV, *args], cwd=ROOT, env=env or _env(), capture_output=True, text=True,
        timeout=timeout,
    )  # fmt: skip


def in_process_summary(scenario: str) -> dict:
    from dcuav.gcu.sim import run_scenario

    return run_scenario(Scenario.load(scenario)).summary


def grid_toml(path: Path, per_side: int = 5) -> Path:
    """A scene of 2 x per_side UAVs flying a crossing grid at one altitude (deconfliction)."""
    from dcuav.common.bench.runtime import grid_scenario_toml

    path.write_text(grid_scenario_toml(per_side))
    return path


# ---------------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("name", shipped())
def test_every_shipped_scenario_runs_multiprocess_like_in_process(name, tmp_path):
    from dcuav.gcu.sim import run_scenario, write_outputs

    res = dcuav("run", name, "--out", str(tmp_path), "--no-record", "--quiet")
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert res.returncode == (0 if summary["ok"] else 1), res.stderr
    write_outputs(run_scenario(Scenario.load(name)), tmp_path / "in-process")
    for written in ("summary.json", "flown.csv"):  # the same bytes, both runtimes
        assert (tmp_path / written).read_bytes() == (
            tmp_path / "in-process" / written
        ).read_bytes(), written
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["runtime"] == "zenoh-lockstep"
    assert run["dropped_messages"]["dropped"] == 0
    assert f"scenario {name}: " in res.stdout
    # The wind the rigid-body UAVs reported came over the wire intact (float64 as sent).
    alone = json.loads((tmp_path / "in-process" / "run.json").read_text())
    assert run.get("wind") == alone.get("wind")
    assert ("wind" in run) == (Scenario.load(name).plant.model == "rigid_body")


def test_processes_started_fresh_give_the_same_summary(tmp_path):
    """The benchmarks' baseline (`fork=False`: no fork server, every process a fresh
    interpreter) is a valid run too (with the logger: tests/test_recording.py)."""
    from dcuav.common.runtime.launch import run_multiprocess

    summary = run_multiprocess("case2", tmp_path, record=False, progress=False, fork=False)
    assert summary == in_process_summary("case2")


@pytest.mark.slow
def test_ten_uavs(tmp_path):
    scene = grid_toml(tmp_path / "grid10.toml")
    res = dcuav("run", str(scene), "--out", str(tmp_path / "out"), "--no-record")
    assert res.returncode == 0, res.stderr
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["ok"] and len(summary["uavs"]) == 10
    assert summary == in_process_summary(str(scene))
    assert sum(u["replans"] for u in summary["uavs"].values()) > 0  # they had to deconflict
    assert "10 UAV process(es)" in res.stderr


@pytest.mark.slow
def test_two_lockstep_runs_give_identical_summaries(tmp_path):
    for i in (1, 2):
        res = dcuav("run", "crossing", "--out", str(tmp_path / f"run{i}"), "--no-record", "--quiet")
        assert res.returncode == 0, res.stderr
    first = (tmp_path / "run1" / "summary.json").read_bytes()
    assert first == (tmp_path / "run2" / "summary.json").read_bytes()


@pytest.mark.slow
def test_run_with_the_logger(tmp_path):
    pytest.importorskip("rerun")
    res = dcuav("run", "case2", "--out", str(tmp_path), "--quiet")
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "recording.rrd").stat().st_size > 0
    assert json.loads((tmp_path / "summary.json").read_text())["ok"]


def test_the_gcu_process_never_loads_the_compiled_model():
    # Importing numba and loading the kernels costs ~0.6 s of CPU at start; the GCU needs only
    # the hover linearisation (closed form). Here it reviews Case 2's straight plan (from its
    # own response model: it conflicts with ball1, so the intermediate-goal search runs too).
    code = """
import sys
import numpy as np
from dcuav.common.domain.messages import PlanProposal, UavState
from dcuav.common.runtime.services import load_scenario
from dcuav.gcu.node import GcuNode
from dcuav.gcu.supervisor import Supervisor

sc = load_scenario("case2")
u = sc.uav("uav1")
sup = Supervisor(sc)
start = np.r_[u.start_m, np.zeros(9)]
sup.on_state(UavState(uav_id="uav1", sim_time_s=0.0, state=start))
sup.monitor(0.0)
states = sup.response.leg(start, u.goal_m)
plan = PlanProposal(
    uav_id="uav1", plan_id=0, sim_time_s=0.0, dt_s=sc.dt_s, purpose="goal",
    target_m=u.goal_m, intermediate_goals_m=np.zeros((0, 3)), leg_ends=(sc.steps,),
    states=states, controls=np.zeros((sc.steps, 4)),
)
verdict = sup.review(plan)
assert verdict.decision == "intermediate_goals", verdict
sup.summary()
print(sorted(m for m in ("numba", "llvmlite", "dcuav.uav.planner") if m in sys.modules))
"""
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=_env(), capture_output=True, text=True,
        timeout=60,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


@pytest.mark.slow
def test_a_failed_logger_fails_the_run(tmp_path):
    """A recorder that cannot write its file exits non-zero: `dcuav run` must fail (exit 2,
    naming the logger), not exit 0 with no recording."""
    pytest.importorskip("rerun")
    (tmp_path / "recording.rrd").mkdir()  # the logger's --out is a folder: rerun cannot write it
    res = dcuav("run", "case2", "--out", str(tmp_path), "--quiet")
    assert res.returncode == 2, res.stderr
    assert "recorder" in res.stderr and "recording" in res.stderr, res.stderr


# ---------------------------------------------------------------------------------------------
# Stopping: Ctrl-C (SIGINT) or SIGTERM leaves no process behind.
def descendants(pid: int) -> set[int]:
    from dcuav.common.bench.runtime import descendants as tree

    return set(tree(pid))


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_stopped_run_leaves_no_process_behind(sig, tmp_path):
    # Real time at 1 step/s: the run would last ~36 s after its first progress line, and the
    # signal follows that line within milliseconds, so it always lands mid-run (at --rate 4,
    # ~9 s, a loaded machine once let the run finish first: exit 0).
    # As from a terminal: SIGINT at its default, whatever this process inherited (a shell
    # starting a job in the background without job control makes it ignore SIGINT, and a
    # Python started so keeps ignoring it: the run would then rightly fly on to the end).
    proc = subprocess.Popen(
        [*DCUAV, "run", "case2", "--out", str(tmp_path), "--rate", "1"],
        cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    lines: queue.Queue = queue.Queue()
    reader = threading.Thread(target=lambda: [lines.put(x) for x in proc.stderr], daemon=True)
    reader.start()
    seen: set[int] = set()
    try:
        deadline = time.monotonic() + 60
        while True:  # wait for the first progress line: every process is up and running
            assert time.monotonic() < deadline, "no progress within 60 s"
            try:
                line = lines.get(timeout=1.0)
            except queue.Empty:
                assert proc.poll() is None, "dcuav run ended before it was stopped"
                continue
            seen |= descendants(proc.pid)
            if "step" in line:
                break
        seen |= descendants(proc.pid)
        assert len(seen) >= 3, seen  # GCU, UAV, logger
        proc.send_signal(sig)
        assert proc.wait(timeout=60) == 130
        left = [pid for pid in seen if alive(pid)]
        assert not left, f"processes left behind: {left}"
        assert not (tmp_path / "summary.json").exists()  # stopped runs write no summary
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        for pid in seen:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


# ---------------------------------------------------------------------------------------------
# The service commands for deployment, configured by environment variables over TCP loopback.
READY_TIMEOUT_S = 60.0  # a GCU's start-up to its "ready" line, on 2 shared cores


def _free_port() -> int:
    """A port free a moment ago: another process may take it before the GCU binds it, so
    `_start_listening_gcu` retries on a bind failure."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _line_reader(stream) -> queue.Queue:
    """Lines of `stream` on a queue (None at EOF), read by a thread: `get(timeout=...)`."""
    lines: queue.Queue = queue.Queue()

    def read():
        for line in stream:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=read, daemon=True).start()
    return lines


def _start_listening_gcu(tmp_path: Path, env: dict[str, str], attempts: int = 3):
    """A `dcuav gcu` on a free TCP loopback port, once its "ready" line arrived (within
    `READY_TIMEOUT_S`): (process, its stdout lines, endpoint). A port taken between the probe
    and the bind is retried with another one."""
    for attempt in range(attempts):
        endpoint = f"tcp/127.0.0.1:{_free_port()}"
        err_path = tmp_path / f"gcu-{attempt}.err"
        with err_path.open("w") as err:
            gcu = subprocess.Popen(
                [*DCUAV, "gcu", "case2", "--run", "svc", "--out", str(tmp_path), "--status"],
                cwd=ROOT, env={**env, "DCUAV_ZENOH_MODE": "peer", "DCUAV_ZENOH_LISTEN": endpoint},
                stdout=subprocess.PIPE, stderr=err, text=True,
            )  # fmt: skip
        lines = _line_reader(gcu.stdout)
        try:
            first = lines.get(timeout=READY_TIMEOUT_S)
        except queue.Empty:
            gcu.kill()
            gcu.wait(10)
            pytest.fail(f"the GCU did not say ready within {READY_TIMEOUT_S:g} s")
        if first is not None and first.startswith('@dcuav {"event": "ready"'):
            return gcu, lines, endpoint
        gcu.wait(30)
        text = err_path.read_text()
        if "in use" not in text.lower() and "bind" not in text.lower():
            pytest.fail(f"the GCU did not start: {first!r}\n{text}")
    pytest.fail(f"no free port after {attempts} attempts")


def _rest(lines: queue.Queue, timeout_s: float) -> str:
    out = []
    deadline = time.monotonic() + timeout_s
    while (line := lines.get(timeout=max(0.0, deadline - time.monotonic()))) is not None:
        out.append(line)
    return "".join(out)


@pytest.mark.slow
def test_services_from_environment_over_tcp(tmp_path):
    """A deployment on TCP: credentials from `dcuav auth`, found by every service through
    DCUAV_AUTH_DIR, and the rest of the settings from DCUAV_ZENOH_*."""
    creds = tmp_path / "auth"
    made = dcuav("auth", "case2", "--out", str(creds), "--run", "svc", timeout=60)
    assert made.returncode == 0, made.stderr
    env = {**_env(), "DCUAV_AUTH_DIR": str(creds)}
    gcu, lines, endpoint = _start_listening_gcu(tmp_path, env)
    uav_env = {**env, "DCUAV_ZENOH_MODE": "client", "DCUAV_ZENOH_CONNECT": endpoint}
    uav = None
    try:
        uav = subprocess.Popen(
            [*DCUAV, "uav", "case2", "--id", "uav1", "--run", "svc"],
            cwd=ROOT, env=uav_env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        code = gcu.wait(timeout=RUN_TIMEOUT_S)
        out = _rest(lines, 30.0)
        assert code == 0, out + "".join(p.read_text() for p in tmp_path.glob("gcu-*.err"))
        assert '"event": "done"' in out
        assert uav.wait(timeout=30) == 0
        assert json.loads((tmp_path / "summary.json").read_text()) == in_process_summary("case2")
    finally:
        for p in (gcu, uav):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(10)


def test_line_reader_has_a_deadline():
    """A child that says nothing (a GCU hanging before "ready") cannot hang the suite."""
    proc = subprocess.Popen(
        [sys.executable, "-c", "import time; time.sleep(30)"], stdout=subprocess.PIPE, text=True
    )
    try:
        started = time.monotonic()
        with pytest.raises(queue.Empty):
            _line_reader(proc.stdout).get(timeout=0.5)
        assert time.monotonic() - started < 5.0
    finally:
        proc.kill()
        proc.wait(10)


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["gcu", "nosuch"], "no shipped scenario"),
        (["uav", "case2", "--id", "nobody"], "is not a UAV of case2"),
        (["uav", "case2", "--id", "uav1", "--connect", "tcp/10.1.2.3:7447"], "not a loopback"),
        (["gcu", "case2", "--listen", "tcp/0.0.0.0:7447"], "not a loopback"),
        (["gcu", "case2", "--rate", "0"], "--rate must be > 0"),
        (["gcu", "case2", "--run", "a/b"], "--run"),
    ],
)
@pytest.mark.parametrize("entry", ["dcuav.common.cli", "dcuav.common.runtime.services"])
def test_bad_service_arguments_exit_2(args, words, entry):
    # `python -m dcuav.common.runtime.services` is what the launcher starts with `fork=False`: it
    # ends
    # without the interpreter's teardown, so its error must still be flushed out first.
    res = subprocess.run(
        [sys.executable, "-m", entry, *args], cwd=ROOT, env=_env(), capture_output=True,
        text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode == 2, res.stderr
    assert words in res.stderr


# ---------------------------------------------------------------------------------------------
# The fork server (`dcuav.common.runtime.forkserver`): a run's processes forked from one that
# loaded the runtime.
def _fork_server(env: dict[str, str] | None = None):
    from dcuav.common.runtime.forkserver import ForkServer

    server = ForkServer(sys.executable, env or _env())
    server.start()
    return server


def _uav_args(endpoint: str) -> list[str]:
    return ["uav", "case2", "--id", "uav1", "--run", "forked", "--mode", "client",
            "--connect", endpoint, "--status", "--parent-watch"]  # fmt: skip


def _ready(child, name: str) -> None:
    """`child`'s first status line (read within 60 s) says it is ready."""
    from dcuav.common.runtime.process import parse_status

    line = _line_reader(child.stdout).get(timeout=60)
    assert line is not None and parse_status(line)["event"] == "ready", (name, line)


@contextlib.contextmanager
def _forked_uav(tmp_path):
    """A fork server and a UAV forked from it that has joined a hub session of the test's
    (its ``ready`` line read); the server is closed, and the UAV killed if alive, at the end."""
    from dcuav.common.net import bus

    endpoint = f"unixsock-stream/{tmp_path}/hub.sock"
    hub, _ = bus.hub_and_client(endpoint)
    server = _fork_server()
    child = None
    try:
        with bus.open_session(hub):
            child = server.spawn("uav1", _uav_args(endpoint))
            _ready(child, "uav1")
            yield server, child
    finally:
        server.close()
        if child is not None and alive(child.pid):
            os.kill(child.pid, signal.SIGKILL)


def test_a_forked_uav_is_a_process_of_its_own(tmp_path):
    """It joins the bus, says so on its own stdout, runs in its own session, stops when its
    stdin closes (the launcher gone) with the service's exit code, and nothing outlives the
    server's close."""
    from dcuav.common.runtime.process import EXIT_STOPPED

    with _forked_uav(tmp_path) as (server, child):
        assert child.pid != server.proc.pid
        assert os.getsid(child.pid) == child.pid
        child.stdin.close()
        assert child.wait(timeout=60) == EXIT_STOPPED
    assert server.proc.returncode == 0
    assert not alive(child.pid)


def _maps(pid: int, library: str) -> bool:
    """Whether process `pid` has `library` (a shared object's file name part) mapped."""
    return library in Path(f"/proc/{pid}/maps").read_text()


def test_the_fork_server_loads_the_planner_for_uavs_only(tmp_path):
    """Stage 1 (the services) serves the GCU and the logger, forked first as `dcuav run`
    does: neither maps numba's LLVM; stage 2 (the planner) is loaded before the first UAV,
    which has it when it starts. Every child is named after its role in ps. The GCU of grid10
    waits for its ten UAVs, so nothing flies before the children are stopped."""
    from dcuav.common.runtime.process import EXIT_STOPPED

    endpoint = f"unixsock-stream/{tmp_path}/gcu.sock"
    client = ["--run", "forked", "--mode", "client", "--connect", endpoint, "--status",
              "--parent-watch"]  # fmt: skip
    roles = {
        "gcu": ["gcu", "grid10", "--run", "forked", "--mode", "peer", "--listen", endpoint,
                "--status", "--parent-watch", "--expect-recorder"],
        "recorder": ["record", "grid10", "--out", str(tmp_path / "r.rrd"), *client],
        "e0": ["uav", "grid10", "--id", "e0", *client],
    }  # fmt: skip
    server = _fork_server()
    children = {}
    try:
        for role, args in roles.items():
            children[role] = server.spawn(role, args)
            _ready(children[role], role)
            planner = role == "e0"  # the server loads it for the UAV, before forking it
            assert _maps(server.proc.pid, "libllvmlite") == planner
            assert _maps(children[role].pid, "libllvmlite") == planner
            comm = Path(f"/proc/{children[role].pid}/comm").read_text().strip()
            assert comm == f"dcuav-{role}"
        for child in reversed(children.values()):
            child.stdin.close()
            assert child.wait(timeout=60) == EXIT_STOPPED
    finally:
        server.close()
        for child in children.values():
            if alive(child.pid):
                os.kill(child.pid, signal.SIGKILL)


def test_a_planner_that_cannot_load_refuses_the_uavs_not_the_others(tmp_path):
    """Stage 2 failing (here numba raises a plain Exception at its import, from a shim first
    on the path) refuses every UAV with the error, at once, while the GCU forked before runs
    on and the server serves on; the server tries to load the planner once."""
    from dcuav.common.runtime.forkserver import ForkServerError
    from dcuav.common.runtime.process import EXIT_STOPPED

    shim = tmp_path / "shim" / "numba"
    shim.mkdir(parents=True)
    attempts = tmp_path / "attempts"  # a line per import of the shim
    (shim / "__init__.py").write_text(
        f"open({str(attempts)!r}, 'a').write('import\\n')\n"
        "raise Exception('no numba here (a test shim)')\n"
    )
    env = _env()
    env["PYTHONPATH"] = os.pathsep.join([str(shim.parent), str(ROOT)])
    endpoint = f"unixsock-stream/{tmp_path}/gcu.sock"
    server = _fork_server(env)
    gcu = None
    try:
        gcu = server.spawn("gcu", ["gcu", "case2", "--run", "forked", "--mode", "peer",
                                   "--listen", endpoint, "--status", "--parent-watch"])  # fmt: skip
        _ready(gcu, "gcu")
        for _ in range(2):  # the second is refused without another attempt to load
            with pytest.raises(ForkServerError, match="cannot load the planner.*a test shim"):
                server.spawn("uav1", _uav_args(endpoint), timeout_s=60)
        assert attempts.read_text().splitlines() == ["import"]
        assert gcu.poll() is None and server.proc.poll() is None
        gcu.stdin.close()
        assert gcu.wait(timeout=60) == EXIT_STOPPED
    finally:
        server.close()
        if gcu is not None and alive(gcu.pid):
            os.kill(gcu.pid, signal.SIGKILL)


def test_a_forked_child_reports_a_bad_argument_like_a_fresh_one(capfd):
    server = _fork_server()
    try:
        child = server.spawn("nobody", ["uav", "case2", "--id", "nobody"])
        try:
            assert child.wait(timeout=60) == 2
        finally:
            child.stdin.close()
            child.stdout.close()
    finally:
        server.close()
    assert "is not a UAV of case2" in capfd.readouterr().err


def test_a_forked_child_outlives_a_killed_server_and_can_still_be_stopped(tmp_path):
    """Signals go through the child's pidfd, and its end is seen without the server's report."""
    from dcuav.common.runtime.forkserver import UNKNOWN_EXIT

    with _forked_uav(tmp_path) as (server, child):
        server.proc.kill()
        server.proc.wait(timeout=30)
        assert child.poll() is None and alive(child.pid)
        child.send_signal(signal.SIGTERM)
        assert child.wait(timeout=60) == UNKNOWN_EXIT  # nobody left to report its code
        assert not child.exit_known and server.died() == -signal.SIGKILL  # the server to blame
        assert not alive(child.pid)


@pytest.mark.slow
def test_a_killed_fork_server_is_named_not_the_gcu(tmp_path):
    """SIGKILL of the fork server mid-run (issue 14): its children fly on (they are not its
    session's), but their exit codes die with it. `dcuav run` must say the fork server was
    killed (exit 2), not that the GCU, which finished the run, "exited with code -9"; and
    nothing is left behind."""
    import re

    proc = subprocess.Popen(
        [*DCUAV, "run", "case2", "--out", str(tmp_path), "--rate", "4", "--no-record"],
        cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    lines: queue.Queue = queue.Queue()
    said: list[str] = []

    def read() -> None:
        for line in proc.stderr:
            said.append(line)
            lines.put(line)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    seen: set[int] = set()
    try:
        deadline = time.monotonic() + 120
        while True:  # the first progress line: every child is forked and flying
            assert time.monotonic() < deadline, "no progress within 120 s"
            assert proc.poll() is None, f"the run ended before the kill: {''.join(said)}"
            try:
                line = lines.get(timeout=1.0)
            except queue.Empty:
                continue
            seen |= descendants(proc.pid)
            if re.search(r"\bt=\d+\.\d/", line):
                break
        seen |= descendants(proc.pid)
        servers = [
            pid for pid in seen
            if "dcuav.common.runtime.forkserver" in _cmdline(pid)
            and not Path(f"/proc/{pid}/comm").read_text().startswith("dcuav-")
        ]  # fmt: skip
        assert len(servers) == 1, {pid: _cmdline(pid) for pid in seen}
        os.kill(servers[0], signal.SIGKILL)
        assert proc.wait(timeout=RUN_TIMEOUT_S) == 2
        reader.join(timeout=30)
        text = "".join(said)
        assert f"the fork server (pid {servers[0]}) was killed by signal 9 (SIGKILL)" in text, text
        assert "the exit codes of gcu, uav1 are unknown" in text, text
        assert "exited with code -9" not in text, text
        assert json.loads((tmp_path / "summary.json").read_text())["ok"]  # the GCU was fine
        left = [pid for pid in seen if alive(pid)]
        assert not left, f"processes left behind: {left}"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        for pid in seen:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_text().replace("\0", " ")
    except OSError:
        return ""


def test_forked_siblings_share_no_pipes_and_a_quick_exit_is_not_lost(tmp_path):
    """A child that fails at once (a bad argument) while a sibling runs: its exit code is
    reported however soon it comes, and its stdout ends (no sibling holds the pipe open)."""
    with _forked_uav(tmp_path) as (server, running):
        quick = server.spawn("nobody", ["uav", "case2", "--id", "nobody", "--status"])
        quick_lines = _line_reader(quick.stdout)
        assert quick.wait(timeout=60) == 2
        for line in _rest(quick_lines, 30.0).splitlines():  # bounded: EOF, or Empty raised
            assert line.startswith("@dcuav ")
        assert running.poll() is None
        running.stdin.close()
        running.wait(timeout=60)


def test_an_exit_reported_before_the_spawn_reply_is_kept():
    """A child that fails at once can be reaped, and reported, before `spawn` has registered
    it: its code must not be lost. A stand-in server on a socket pair sends the exit first."""
    import json

    from dcuav.common.runtime.forkserver import ForkServer

    class _Running:  # the stand-in server's process, as `spawn` polls it
        def poll(self):
            return None

    server = ForkServer(sys.executable, _env())
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    server._sock, server.proc = ours, _Running()
    server._reader = threading.Thread(target=server._read, daemon=True)
    server._reader.start()
    pid = 1 << 23  # above Linux's largest pid_max default: no such process

    def stand_in() -> None:
        _msg, fds, _flags, _addr = socket.recv_fds(theirs, 1 << 16, 2)
        for fd in fds:
            os.close(fd)
        theirs.send(json.dumps({"exited": pid, "code": 3}).encode())
        theirs.send(json.dumps({"spawned": "quick", "pid": pid}).encode())

    answer = threading.Thread(target=stand_in, daemon=True)
    answer.start()
    try:
        child = server.spawn("quick", ["uav"], timeout_s=30)
        assert child.pid == pid
        assert child.wait(timeout=10) == 3
    finally:
        answer.join(timeout=10)
        theirs.close()
        ours.close()
        server._reader.join(timeout=10)
