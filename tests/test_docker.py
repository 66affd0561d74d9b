"""The compose stack on a real Docker engine (issue 18): built locally, flown, killed, cut off.

Runs where a Docker engine answers (``docker info``) and a compose tool is installed (the
``docker compose`` plugin, else ``docker-compose``); elsewhere every test here is skipped with
one line saying which is missing. No registry is needed: the session builds the base image
with debootstrap (docker/build-base.sh; once per engine, it stays cached as
``dcuav-base:bookworm``), the wheelhouse from this environment (``make wheels``) and the project
image ``dcuav:0.1.0`` (cached too: the suite leaves both images, and nothing else).

Every stack runs under a compose project of its own, ``dcuav-test-<random>``, with its runs and
credentials in the test's tmp_path (DCUAV_RUNS, DCUAV_SECRETS), as the invoking user
(DCUAV_UID/DCUAV_GID); its teardown removes every container, network and volume labelled
with that project, whatever happened, and the last test checks that none is left. Every wait
is bounded (STACK_TIMEOUT_S, STOP_S) and every loop counts its rounds.

Checked: case2 through docker/compose.sh (what ``make compose`` runs: the README's ``up
--build --exit-code-from gcu``) and crossing (profile multi): exit code 0, summary.json ok, the
recording verified by ``rerun rrd verify`` and matching the summary, every file owned by the
invoking user; a UAV container killed mid-run (``docker kill``): the others reach their goals,
the GCU exits 1 and the summary names it lost; a UAV container cut off the network for
CUT_S seconds (``docker network disconnect`` then ``connect``): it holds (lockstep: the clock
waits for it, so it flies nothing meanwhile), the run is ok and flies exactly the undisturbed
run; ``docker compose stop`` and Ctrl-C stop every container within STOP_S with clean exit
codes; a container on the stack's network without credentials cannot open a session with
the router (so cannot publish), while the same script with a role's credentials can.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import test_compose as tc

ROOT = Path(__file__).resolve().parents[1]
IMAGE = "dcuav-flight:0.1.0"  # the intruder's (zenoh, no credentials)
BASE_IMAGE = "dcuav-base:bookworm"
PROJECT_PREFIX = "dcuav-test-"
STACK_TIMEOUT_S = 300.0  # one stack from `up` to the GCU's exit, 2 busy cores
BUILD_TIMEOUT_S = 1800.0  # debootstrap + the image, cold
STOP_S = 10.0  # compose's default grace period: every container stopped within it
CUT_S = 3.0  # how long the UAV is cut off (less than the 10 s lease: slow, not dead)
CROSSING = {"COMPOSE_PROFILES": "multi", "DCUAV_SCENARIO": "crossing"}
CROSSING |= {f"DCUAV_UAV{i}_ID": u for i, u in enumerate(["east", "north", "west", "south"], 1)}
CASE2 = {"COMPOSE_PROFILES": "", "DCUAV_SCENARIO": "case2", "DCUAV_UAV1_ID": "uav1"}


def _run(cmd, timeout: float, env=None, check=True, cwd=ROOT) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout, check=False
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, cmd))}: exit {proc.returncode}\n"
                             f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")  # fmt: skip
    return proc


def _engine() -> tuple[list[str] | None, str]:
    """The compose command, or None and why the tests cannot run here."""
    if shutil.which("docker") is None:
        return None, "no docker command on PATH"
    try:
        info = subprocess.run(["docker", "info", "--format", "{{.ServerVersion}}"],
                              capture_output=True, text=True, timeout=30)  # fmt: skip
    except subprocess.TimeoutExpired:
        return None, "no Docker engine answered `docker info` within 30 s"
    if info.returncode != 0 or not info.stdout.strip():
        return None, f"no Docker engine answers `docker info`: {info.stderr.strip()[:200]}"
    for cmd in (["docker", "compose"], ["docker-compose"]):
        with contextlib.suppress(OSError, subprocess.TimeoutExpired):
            if subprocess.run([*cmd, "version"], capture_output=True, timeout=30).returncode == 0:
                return cmd, ""
    return None, "a Docker engine answers but neither `docker compose` nor docker-compose runs"


COMPOSE, WHY_NOT = _engine()
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(COMPOSE is None, reason=f"Docker tests skipped: {WHY_NOT}"),
]


def _build_env() -> dict[str, str]:
    return {**os.environ, "DCUAV_BASE_IMAGE": BASE_IMAGE,
            "DCUAV_PIP_INSTALL_ARGS": "--no-index --find-links /wheels"}  # fmt: skip


@pytest.fixture(scope="session")
def image() -> str:
    """The project image, built as `make image` does (cached layers make a rebuild quick)."""
    t0 = time.monotonic()
    bin_dir = Path(sys.executable).parent
    _run(["make", "wheels", f"BIN={bin_dir}"], BUILD_TIMEOUT_S)
    _run(["docker/build-base.sh", BASE_IMAGE], BUILD_TIMEOUT_S)
    project = PROJECT_PREFIX + "build-" + secrets.token_hex(3)
    _run([*COMPOSE, "-p", project, "build"], BUILD_TIMEOUT_S, env=_build_env())
    print(f"\nimages ready in {time.monotonic() - t0:.0f} s", file=sys.stderr)
    return IMAGE


def _labelled(kind: str, project: str) -> list[str]:
    """Ids of the containers (kind "ps"), networks or volumes of compose project `project`."""
    cmd = {"ps": ["docker", "ps", "-aq"], "network": ["docker", "network", "ls", "-q"],
           "volume": ["docker", "volume", "ls", "-q"]}[kind]  # fmt: skip
    out = _run([*cmd, "--filter", f"label=com.docker.compose.project={project}"], 60).stdout
    return out.split()


class Stack:
    """One compose project of the stack: `env` (scenario settings), `override` (a compose
    file merged over docker-compose.yml, as JSON), its runs and secrets in `tmp`."""

    def __init__(self, tmp: Path, settings: dict[str, str], override: dict | None = None):
        from dcuav.common.domain.scenario import Scenario
        from dcuav.common.net import auth

        self.project = PROJECT_PREFIX + secrets.token_hex(4)
        self.scenario = Scenario.load(settings["DCUAV_SCENARIO"])
        self.runs, self.secrets = tmp / "runs", tmp / "secrets"
        self.runs.mkdir()
        auth.write(self.secrets / self.scenario.name, self.scenario.uav_ids)
        self.env = {**_build_env(), **settings, "COMPOSE_PROJECT_NAME": self.project,
                    "DCUAV_RUNS": str(self.runs), "DCUAV_SECRETS": str(self.secrets),
                    "DCUAV_UID": str(os.getuid()), "DCUAV_GID": str(os.getgid())}  # fmt: skip
        self.files = ["-f", str(ROOT / "docker-compose.yml")]
        if override is not None:
            path = tmp / "override.yml"  # JSON is YAML
            path.write_text(json.dumps({"services": override}))
            self.files += ["-f", str(path)]
        self.out = self.runs / self.scenario.name

    def compose(self, *args, timeout: float = 120.0, check: bool = True):
        return _run([*COMPOSE, *self.files, *args], timeout, env=self.env, check=check)

    def popen(self, *args) -> subprocess.Popen:
        return subprocess.Popen([*COMPOSE, *self.files, *args], cwd=ROOT, env=self.env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                start_new_session=True)  # fmt: skip

    def container(self, service: str) -> str:
        ids = self.compose("ps", "-q", service).stdout.split()
        assert len(ids) == 1, f"{service}: containers {ids}"
        return ids[0]

    def network(self) -> str:
        (net,) = _labelled("network", self.project)
        fmt = ["--format", "{{.Name}}"]
        return _run(["docker", "network", "inspect", *fmt, net], 60).stdout.strip()

    def logs(self) -> str:
        return self.compose("logs", "--no-color", check=False).stdout[-8000:]

    def teardown(self) -> None:
        """Remove every container, network and volume of the project (even after a failure)."""
        self.compose("down", "--volumes", "--remove-orphans", "--timeout", "5",
                     timeout=120, check=False)  # fmt: skip
        for kind, rm in (("ps", ["docker", "rm", "-f"]), ("network", ["docker", "network", "rm"]),
                         ("volume", ["docker", "volume", "rm", "-f"])):  # fmt: skip
            left = _labelled(kind, self.project)
            if left:
                _run([*rm, *left], 120, check=False)

    def summary(self) -> dict:
        return json.loads((self.out / "summary.json").read_text())


@pytest.fixture
def stacks(image, tmp_path):
    """Make stacks (``stacks(settings, override)``); all torn down at the end of the test."""
    made: list[Stack] = []

    def make(settings: dict[str, str], override: dict | None = None) -> Stack:
        sub = tmp_path / f"stack{len(made)}"
        sub.mkdir()
        made.append(Stack(sub, settings, override))
        return made[-1]

    yield make
    for stack in made:
        stack.teardown()


def _with_gcu_flags(settings: dict[str, str], *flags: str) -> dict:
    """An override of the gcu service: its command with `flags` added."""
    services = tc.resolve(tc.compose_file()["services"], {**tc.default_env(), **settings})
    return {"gcu": {"command": [*services["gcu"]["command"], *flags]}}


class StatusFollower:
    """The GCU container's ``@dcuav`` status lines (``docker logs -f``), on a thread."""

    def __init__(self, container: str):
        self.progress: list[dict] = []
        self._proc = subprocess.Popen(["docker", "logs", "-f", container], stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True)  # fmt: skip
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        from dcuav.common.runtime.process import parse_status

        for line in self._proc.stdout:
            status = parse_status(line.strip())
            if status and status["event"] == "progress":
                self.progress.append(status)

    def wait_step(self, step: int, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.progress and self.progress[-1]["step"] >= step:
                return self.progress[-1]
            time.sleep(0.02)
        raise AssertionError(f"the GCU did not reach step {step} within {timeout_s} s "
                             f"({self.progress[-1:] or 'no progress'})")  # fmt: skip

    def close(self) -> None:
        self._proc.kill()
        self._proc.wait(timeout=30)


def _wait_exit(container: str, timeout_s: float = STACK_TIMEOUT_S) -> int:
    proc = _run(["docker", "wait", container], timeout_s)
    return int(proc.stdout.strip())


def _check_outputs(stack: Stack, *, ok: bool = True) -> dict:
    """summary.json as expected, the recording verified and matching it, files owned by us."""
    summary = stack.summary()
    assert summary["ok"] is ok and summary["scenario"] == stack.scenario.name, summary
    assert sorted(summary["uavs"]) == sorted(stack.scenario.uav_ids)
    rrd = stack.out / "recording.rrd"
    rerun = shutil.which("rerun", path=str(Path(sys.executable).parent))
    assert rerun, "no rerun CLI in this environment"
    verify = _run([rerun, "rrd", "verify", str(rrd)], 300, check=False)
    assert verify.returncode == 0, verify.stdout[-2000:] + verify.stderr[-2000:]
    flown, texts = tc.recorded_flown(rrd)
    for uav, u in summary["uavs"].items():
        np.testing.assert_allclose(flown[uav], u["flown"], atol=tc.POS_ATOL_M, err_msg=uav)
    assert any(t.startswith("run ended") for t in texts), "the logger recorded the end"
    for path in [stack.out, *stack.out.iterdir()]:
        st = path.stat()
        assert (st.st_uid, st.st_gid) == (os.getuid(), os.getgid()), f"{path}: owner {st.st_uid}"
    return summary


def _reference(tmp_path: Path, scenario: str) -> dict:
    """The in-process run's summary (lockstep runs give the same summary in every runtime)."""
    dcuav = shutil.which("dcuav", path=str(Path(sys.executable).parent))
    out = tmp_path / f"reference-{scenario}"
    _run([dcuav, "run", scenario, "--in-process", "--no-record", "--out", str(out)], 300,
         check=False)  # fmt: skip
    return json.loads((out / "summary.json").read_text())


# ---------------------------------------------------------------------------------------------
def test_make_compose_flies_case2(image, tmp_path):
    """docker/compose.sh, what `make compose` runs: credentials, `up --build --exit-code-from
    gcu`, down; its exit code is the GCU's."""
    project = PROJECT_PREFIX + secrets.token_hex(4)
    runs, creds = tmp_path / "runs", tmp_path / "secrets"
    env = {**os.environ, "COMPOSE_PROJECT_NAME": project, "DCUAV_RUNS": str(runs),
           "DCUAV_SECRETS": str(creds), "PYTHON": sys.executable}  # fmt: skip
    t0 = time.monotonic()
    try:
        proc = _run(["docker/compose.sh", "case2"], STACK_TIMEOUT_S, env=env, check=False)
        took = time.monotonic() - t0
        assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
        print(f"\nmake compose case2 (warm): {took:.1f} s", file=sys.stderr)
        assert not _labelled("ps", project), "compose.sh leaves no container"
        stack = Stack.__new__(Stack)
        from dcuav.common.domain.scenario import Scenario

        stack.scenario, stack.out = Scenario.load("case2"), runs / "case2"
        _check_outputs(stack)
        for path in (creds / "case2").iterdir():
            assert path.stat().st_mode & 0o077 == 0, f"{path} readable by others"
    finally:
        for kind, rm in (("ps", ["docker", "rm", "-f"]), ("network", ["docker", "network", "rm"])):
            left = _labelled(kind, project)
            if left:
                _run([*rm, *left], 120, check=False)


def test_make_compose_with_tls_flies_case2(image, tmp_path):
    """`DCUAV_TLS=1 make compose`: mutual TLS between the containers (docker/compose.tls.yml)."""
    project = PROJECT_PREFIX + secrets.token_hex(4)
    runs, creds = tmp_path / "runs", tmp_path / "secrets"
    env = {**os.environ, "COMPOSE_PROJECT_NAME": project, "DCUAV_RUNS": str(runs),
           "DCUAV_SECRETS": str(creds), "PYTHON": sys.executable, "DCUAV_TLS": "1"}  # fmt: skip
    try:
        proc = _run(["docker/compose.sh", "case2"], STACK_TIMEOUT_S, env=env, check=False)
        assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
        assert "listening on tls/[::]:7447" in proc.stdout, proc.stdout[-3000:]
        summary = json.loads((runs / "case2" / "summary.json").read_text())
        assert summary["ok"] is True, summary
        assert (creds / "case2" / "tls" / "router.pem").is_file()
    finally:
        for kind, rm in (("ps", ["docker", "rm", "-f"]), ("network", ["docker", "network", "rm"])):
            left = _labelled(kind, project)
            if left:
                _run([*rm, *left], 120, check=False)


def test_crossing_in_containers(stacks, tmp_path):
    stack = stacks(CROSSING)
    t0 = time.monotonic()
    proc = stack.compose("up", "--exit-code-from", "gcu", timeout=STACK_TIMEOUT_S, check=False)
    print(f"\ncrossing stack up..exit: {time.monotonic() - t0:.1f} s", file=sys.stderr)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    summary = _check_outputs(stack)
    assert all(u["reached"] for u in summary["uavs"].values()), summary
    reference = _reference(tmp_path, "crossing")
    for uav, u in summary["uavs"].items():
        np.testing.assert_allclose(u["flown"], reference["uavs"][uav]["flown"], atol=1e-9)


def test_a_killed_uav_container_is_lost_and_the_others_finish(stacks):
    """In real time at 2 Hz (lockstep crossing is over in ~3 s: too fast to kill mid-run)."""
    stack = stacks(CROSSING, _with_gcu_flags(CROSSING, "--status", "--rate", "2"))
    stack.compose("up", "--detach", "--no-build", timeout=STACK_TIMEOUT_S)
    gcu, east = stack.container("gcu"), stack.container("uav1")
    follower = StatusFollower(gcu)
    try:
        at = follower.wait_step(3, STACK_TIMEOUT_S)
        _run(["docker", "kill", east], 60)
        code = _wait_exit(gcu)
    finally:
        follower.close()
    assert at["step"] < 15 and at["reached"] == 0, at  # killed before the end
    assert code == 1, f"GCU exit {code}\n{stack.logs()}"
    summary = _check_outputs(stack, ok=False)
    east = summary["uavs"]["east"]
    assert not east["reached"] and east.get("lost"), east
    assert all(u["reached"] for n, u in summary["uavs"].items() if n != "east"), summary
    run = json.loads((stack.out / "run.json").read_text())
    assert sorted(run["lost"]) == ["east"], run["lost"]
    print(f"\nkilled east at step {at['step']}: {east['lost']}", file=sys.stderr)


# Lockstep crossing is over in ~3 s, less than a `docker network disconnect` can take on a
# loaded machine: the GCU's clock ticks are delayed by 0.4 s each (`--faults`, delay only: the
# order and the outcome of a lockstep run are unchanged), so the cut lands mid-run.
SLOW_TICKS = ("--faults", "delay_ms=400,keys=clock")


def test_a_uav_cut_off_the_network_holds_and_the_run_says_so(stacks, tmp_path):
    stack = stacks(CROSSING, _with_gcu_flags(CROSSING, "--status", *SLOW_TICKS))
    stack.compose("up", "--detach", "--no-build", timeout=STACK_TIMEOUT_S)
    gcu, uav = stack.container("gcu"), stack.container("uav2")  # north
    net = stack.network()
    follower = StatusFollower(gcu)
    try:
        follower.wait_step(2, STACK_TIMEOUT_S)
        _run(["docker", "network", "disconnect", net, uav], 60)
        cut_at = follower.progress[-1]
        assert cut_at["reached"] == 0, cut_at  # cut off before the end
        time.sleep(CUT_S)
        during = follower.progress[-1]
        _run(["docker", "network", "connect", net, uav], 60)
        code = _wait_exit(gcu)
    finally:
        follower.close()
    # Lockstep: the clock waited for the cut-off UAV, so nobody flew on meanwhile.
    assert during["step"] <= cut_at["step"] + 1, (cut_at, during)
    assert code == 0, f"GCU exit {code}\n{stack.logs()}"
    summary = _check_outputs(stack)
    reference = _reference(tmp_path, "crossing")
    for name, u in summary["uavs"].items():
        np.testing.assert_allclose(u["flown"], reference["uavs"][name]["flown"], atol=1e-9)
    run = json.loads((stack.out / "run.json").read_text())
    assert run["wall_time_s"] >= CUT_S and not run["lost"], run["wall_time_s"]
    print(f"\ncut north at step {cut_at['step']} for {CUT_S} s: run ok in "
          f"{run['wall_time_s']:.1f} s", file=sys.stderr)  # fmt: skip


def _running(stack: Stack) -> list[str]:
    label = f"label=com.docker.compose.project={stack.project}"
    return _run(["docker", "ps", "-q", "--filter", label], 60).stdout.split()


def _exit_codes(stack: Stack) -> dict[str, int]:
    out = {}
    for cid in _labelled("ps", stack.project):
        fmt = '{{index .Config.Labels "com.docker.compose.service"}} {{.State.ExitCode}}'
        name, code = _run(["docker", "inspect", "--format", fmt, cid], 60).stdout.split()
        out[name] = int(code)
    return out


# A run that lasts: real time at 0.5 Hz (crossing takes ~20 ticks: ~40 s).
SLOW = ("--rate", "0.5")


def test_compose_stop_stops_every_container_within_the_grace_period(stacks):
    stack = stacks(CROSSING, _with_gcu_flags(CROSSING, "--status", *SLOW))
    stack.compose("up", "--detach", "--no-build", timeout=STACK_TIMEOUT_S)
    follower = StatusFollower(stack.container("gcu"))
    try:
        follower.wait_step(1, STACK_TIMEOUT_S)
    finally:
        follower.close()
    # Every service reports healthy (`dcuav health`, the image's HEALTHCHECK, every 10 s).
    ids = _labelled("ps", stack.project)
    health: dict[str, str] = {}
    for _ in range(60):
        fmt = '{{index .Config.Labels "com.docker.compose.service"}} {{.State.Health.Status}}'
        health = dict(_run(["docker", "inspect", "--format", fmt, *ids], 60).stdout.split("\n")
                      [i].split() for i in range(len(ids)))  # fmt: skip
        if set(health.values()) == {"healthy"}:
            break
        time.sleep(1)
    assert set(health.values()) == {"healthy"} and len(health) == 7, health
    t0 = time.monotonic()
    stack.compose("stop", "--timeout", str(int(STOP_S)), timeout=60)
    took = time.monotonic() - t0
    assert not _running(stack)
    codes = _exit_codes(stack)
    assert took < STOP_S, f"stop took {took:.1f} s: {codes}"
    assert set(codes.values()) <= {0, 130}, codes  # 137: killed after the grace period
    print(f"\ncompose stop: {took:.1f} s, exit codes {codes}", file=sys.stderr)
    t0 = time.monotonic()
    stack.compose("down", "--timeout", str(int(STOP_S)), timeout=60)
    assert not _labelled("ps", stack.project) and time.monotonic() - t0 < STOP_S


def test_ctrl_c_stops_every_container_within_the_grace_period(stacks):
    stack = stacks(CROSSING, _with_gcu_flags(CROSSING, "--status", *SLOW))
    proc = stack.popen("up", "--no-build", "--exit-code-from", "gcu")
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + STACK_TIMEOUT_S
        while time.monotonic() < deadline and not any('"progress"' in ln for ln in lines):
            assert proc.poll() is None, "".join(lines[-50:])
            time.sleep(0.1)
        assert any('"progress"' in ln for ln in lines), "no progress: " + "".join(lines[-50:])
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)  # what Ctrl-C in the terminal sends to compose
        code = proc.wait(timeout=STOP_S + 20)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
    reader.join(timeout=10)
    assert not _running(stack), "".join(lines[-50:])
    codes = _exit_codes(stack)
    assert took < STOP_S, f"Ctrl-C to every container stopped: {took:.1f} s, {codes}"
    assert set(codes.values()) <= {0, 130}, codes
    print(f"\nCtrl-C: compose exit {code} in {took:.1f} s, exit codes {codes}", file=sys.stderr)


INTRUDER = """
import json, sys, zenoh
cfg = {"mode": "client", "connect": {"endpoints": ["tcp/router:7447"], "timeout_ms": 5000},
       "scouting": {"multicast": {"enabled": False}}}
if len(sys.argv) > 1:
    creds = json.load(open(sys.argv[1]))
    cfg["transport"] = {"auth": {"usrpwd": {"user": creds["user"], "password": creds["password"]}}}
try:
    s = zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))
except zenoh.ZError as exc:
    print("refused:", " ".join(str(exc).split())[:160]); sys.exit(3)
s.put("dcuav/case2/clock", b"forged")
s.close()
print("published"); sys.exit(0)
"""


def test_an_unauthenticated_container_cannot_publish(stacks):
    stack = stacks(CASE2)
    stack.compose("up", "--detach", "--no-build", "router", timeout=STACK_TIMEOUT_S)
    net = stack.network()
    creds = stack.secrets / "case2" / "gcu.json"

    def intruder(*args: str, mounts: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
        name = f"{stack.project}-intruder-{secrets.token_hex(2)}"
        cmd = ["docker", "run", "--rm", "--name", name, "--network", net,
               "--label", f"com.docker.compose.project={stack.project}",
               "--user", f"{os.getuid()}:{os.getgid()}", *mounts,
               "--entrypoint", "python", IMAGE, "-c", INTRUDER, *args]  # fmt: skip
        return _run(cmd, 120, check=False)

    # The router up: wait (bounded) until it accepts the GCU's own credentials.
    mount = ("-v", f"{creds}:/creds.json:ro")
    for _ in range(30):
        allowed = intruder("/creds.json", mounts=mount)
        if allowed.returncode == 0:
            break
        time.sleep(1)
    assert allowed.stdout.strip() == "published", allowed.stdout + allowed.stderr
    denied = intruder()
    assert denied.returncode == 3 and denied.stdout.startswith("refused"), (
        denied.stdout + denied.stderr
    )
    wrong = stack.secrets / "wrong.json"
    wrong.write_text(json.dumps({"user": "gcu", "password": "not-the-password"}))
    wrong.chmod(0o600)
    forged = intruder("/creds.json", mounts=("-v", f"{wrong}:/creds.json:ro"))
    assert forged.returncode == 3, forged.stdout + forged.stderr
    print(f"\nno credentials: {denied.stdout.strip()}", file=sys.stderr)


def test_no_project_object_is_left(image):
    """Runs last (file order): no container, network or volume of a dcuav-test-* project."""
    for kind in ("ps", "network", "volume"):
        cmd = {"ps": ["docker", "ps", "-a"], "network": ["docker", "network", "ls"],
               "volume": ["docker", "volume", "ls"]}[kind]  # fmt: skip
        fmt = '{{.Label "com.docker.compose.project"}}' if kind == "ps" else "{{.Name}}"
        out = _run([*cmd, "--format", fmt], 60).stdout.split()
        assert not [n for n in out if n.startswith(PROJECT_PREFIX)], (kind, out)
