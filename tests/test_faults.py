"""Where the UAVs really are, and a runtime that tells slow from dead (issue 14, items 1-2).

The supervisor's part is tested with constructed reports (fast, exact): reports no vehicle
could fly are refused, a UAV off its plan is a conflict for everyone near it, an approval a
UAV never confirmed leaves both flights in the others' checks, a lost UAV stays traffic where
it was last seen and the run ends when the others are done. The runtime's part runs real
`dcuav run` processes and stops (SIGSTOP) one of them for longer than the former 1 s lease.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from test_supervisor import assert_flown_safe, scene, tick0

from dcuav.common.domain.messages import UavState
from dcuav.common.domain.scenario import Scenario
from dcuav.gcu.supervisor import DEVIATION_TOLERANCE_M, MAX_ACCEL_MPS2, Supervisor
from dcuav.uav.agent import UavAgent

TWO = [
    {"id": "uav1", "start_m": [5, 5, 5], "goal_m": [25, 25, 10]},
    {"id": "uav2", "start_m": [35, 5, 5], "goal_m": [35, 30, 5]},
]


def _approve(sup: Supervisor, agent: UavAgent) -> int:
    """Negotiate `agent`'s plan to approval (the turn answered: confirmed); its plan id."""
    msg = agent.propose()
    while msg is not None:
        verdict = sup.review(msg)
        msg = agent.on_verdict(verdict)
        if verdict.decision == "approved":
            sup.confirm(agent.uav_id, verdict.plan_id)
    return agent.approved.plan_id


def _kinds(sup: Supervisor, uav: str) -> list[str]:
    return [e["kind"] for e in sup.events if e["uav"] == uav]


# ---------------------------------------------------------------------------------------------
# Reports that no vehicle could fly.
def test_a_forged_jump_to_the_goal_is_refused_and_reaches_nothing():
    """A state 28 m from the start 1 s later, at rest at the goal (the forged report of the
    issue): refused, not recorded, the goal not reached."""
    sc = scene()
    sup, _ = tick0(sc)
    at_goal = np.r_[sc.uav("uav1").goal_m, np.zeros(9)]
    with pytest.raises(ValueError, match=r"moved 2\d.\d m in 1 s .* more than"):
        sup.on_state(UavState("uav1", 1.0, at_goal))
    assert sup.flown_times("uav1") == [0.0]
    assert not sup.summary()["uavs"]["uav1"]["reached"]


@pytest.mark.parametrize("over", [-1e-6, 1e-6])
def test_the_physical_bound_is_the_reach_from_rest(over):
    """From rest, in 1 s, a vehicle gets at most a dt^2 / 2 away (+ the tolerance): a report
    just inside is recorded, just outside refused."""
    sc = scene()
    sup, _ = tick0(sc)
    reach = 0.5 * MAX_ACCEL_MPS2 * 1.0**2 + DEVIATION_TOLERANCE_M
    state = np.zeros(12)
    state[0:3] = np.array(sc.uav("uav1").start_m) + [0.0, 0.0, reach + over]
    if over > 0:
        with pytest.raises(ValueError, match="more than its speed"):
            sup.on_state(UavState("uav1", 1.0, state))
        assert sup.flown_times("uav1") == [0.0]
    else:
        sup.on_state(UavState("uav1", 1.0, state))
        assert sup.flown_times("uav1") == [0.0, 1.0]


# ---------------------------------------------------------------------------------------------
# A UAV off its plan.
@pytest.mark.parametrize("off", [DEVIATION_TOLERANCE_M - 1e-6, DEVIATION_TOLERANCE_M + 1e-6])
def test_a_uav_off_its_plan_is_a_conflict_for_everyone_near_it(off):
    """uav1 reports a state `off` metres beside its approved plan at t = 1 s. Within the
    tolerance nothing happens; beyond it: a deviation event, the others' checks also see it
    held where it was seen, and monitoring asks it to plan again from there; the new plan,
    from the reported state, is approved and the deviation is over."""
    sc = scene(uavs=TWO)
    sup, agents = tick0(sc)
    a = agents["uav1"]
    pid = _approve(sup, a)
    a.advance(1.0)
    a.state = a.state + np.r_[0.0, 0.0, off, np.zeros(9)]  # pushed up: a gust, a bad tracker
    sup.on_state(a.state_report(1.0))
    sup.on_state(agents["uav2"].state_report(0.0))
    held = "uav:uav1:held" in sup._world_for("uav2").ids
    verdicts = {v.uav_id: v for v in sup.monitor(1.0)}
    if off < DEVIATION_TOLERANCE_M:
        assert "deviation" not in _kinds(sup, "uav1") and not held and "uav1" not in verdicts
        return
    assert "deviation" in _kinds(sup, "uav1") and held
    v = verdicts["uav1"]
    assert v.decision == "hold" and v.plan_id == pid  # no goal left on the way: to its goal
    np.testing.assert_array_equal(v.hold_target_m, sc.uav("uav1").goal_m)
    assert "deviation" in v.reason and f"off plan {pid}" in v.reason
    msg = a.on_verdict(v)
    assert np.array_equal(msg.states[0], a.state)  # planned from where it really is
    while msg is not None:
        verdict = sup.review(msg)
        msg = a.on_verdict(verdict)
    assert verdict.decision == "approved" and a.approved.plan_id != pid
    sup.confirm("uav1", a.approved.plan_id)
    assert "uav:uav1:held" not in sup._world_for("uav2").ids
    assert [v.uav_id for v in sup.monitor(1.0)] == []


def test_a_plan_the_gcu_never_approved_is_a_deviation():
    sc = scene()
    sup, agents = tick0(sc)
    report = agents["uav1"].state_report(0.0)
    sup.on_state(UavState("uav1", 1.0, report.state, plan_id=7))
    assert sup.events[-1]["kind"] == "deviation"
    assert "plan 7, which the GCU never approved" in sup.events[-1]["text"]


def test_a_uav_deviating_at_its_goal_has_not_reached_it():
    """Reached needs a report on its plan: a UAV that flies something else to its goal is not
    done (here: it reports plan 0 while the GCU approved none)."""
    sc = scene(uavs=[{"id": "uav1", "start_m": [5, 5, 5], "goal_m": [5, 5, 6]}])
    sup, _ = tick0(sc)
    at_goal = np.r_[[5, 5, 6], np.zeros(9)]
    sup.on_state(UavState("uav1", 1.0, at_goal, plan_id=0))
    assert not sup.summary()["uavs"]["uav1"]["reached"]
    sup.on_state(UavState("uav1", 2.0, at_goal, plan_id=-1))  # on no plan, at rest: reached
    assert sup.summary()["uavs"]["uav1"]["reached"]


# ---------------------------------------------------------------------------------------------
# Approvals a UAV never confirmed.
def test_an_unconfirmed_approval_leaves_both_flights_to_the_others():
    sc = scene(uavs=TWO)
    sup, agents = tick0(sc)
    a = agents["uav1"]
    msg = a.propose()
    verdict = sup.review(msg)
    assert verdict.decision == "approved"
    assert "uav:uav1:former" in sup._world_for("uav2").ids  # it may still hover at its start
    sup.confirm("uav1", verdict.plan_id)
    assert "uav:uav1:former" not in sup._world_for("uav2").ids


def test_an_approval_not_taken_leaves_the_former_plan_in_force():
    """The approving turn never reached uav1 (it goes on hovering: plan -1): its next report
    says so, the approval is withdrawn and the others see it where it is."""
    sc = scene(uavs=TWO)
    sup, agents = tick0(sc)
    a = agents["uav1"]
    assert sup.review(a.propose()).decision == "approved"  # the agent never hears of it
    a.advance(1.0)
    sup.on_state(a.state_report(1.0))
    assert sup.events[-1]["kind"] == "not_taken"
    assert sup._uav("uav1").approved is None
    world = sup._world_for("uav2")
    assert "uav:uav1:former" not in world.ids
    start = np.array(sc.uav("uav1").start_m)
    np.testing.assert_allclose(world.obstacle("uav:uav1").motion.position(30.0), start)


# ---------------------------------------------------------------------------------------------
# Lost UAVs.
def test_a_lost_uav_stays_traffic_where_it_was_seen_and_the_run_ends_without_it():
    sc = scene(uavs=TWO)
    sup, agents = tick0(sc)
    _approve(sup, agents["uav1"])
    _approve(sup, agents["uav2"])
    sup.retire("uav2", "its liveliness token disappeared")
    ids = sup._world_for("uav1").ids
    assert "uav:uav2" in ids and "uav:uav2:held" in ids  # on its plan, or held at its start
    a = agents["uav1"]
    t = 0.0
    for k in range(1, 60):  # bounded: uav1 reaches its goal in ~10 s
        t = float(k)
        a.advance(t)
        sup.on_state(a.state_report(t))
        if sup.done(t):
            break
        sup.monitor(t)
    assert sup.done(t) and t < sc.duration_s
    summary = sup.summary()
    assert summary["uavs"]["uav2"]["lost"] == "its liveliness token disappeared"
    assert "lost" not in summary["uavs"]["uav1"] and not summary["ok"]


# ---------------------------------------------------------------------------------------------
# Real processes stopped for seconds.
ROOT = Path(__file__).resolve().parent.parent
RUN_TIMEOUT_S = 300.0


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DCUAV_")}
    return {**env, "PYTHONUNBUFFERED": "1", **extra}


def _role_pid(launcher: int, role: str) -> int | None:
    from dcuav.common.bench.faults import role_pid
    from dcuav.common.bench.runtime import descendants

    return role_pid(descendants(launcher), role)


def _run_with_a_stall(scenario: str, role: str, stall_s: float | None, *args: str, env=None):
    """`dcuav run scenario` with `role`'s process stopped for `stall_s` once it flies (the
    first progress line), or killed (SIGKILL) if `stall_s` is None; (exit code, summary or
    None, stderr)."""
    out = Path(tempfile.mkdtemp(prefix="dcuav-stall-")) / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "dcuav.common.cli", "run", scenario, "--out", str(out), *args],
        cwd=ROOT, env=env or _env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    lines, stalled = [], False
    deadline = time.monotonic() + RUN_TIMEOUT_S
    try:
        for line in proc.stderr:  # ends when the launcher exits (bounded by the kill below)
            lines.append(line)
            if time.monotonic() > deadline:
                proc.kill()
            if not stalled and "step" in line and (pid := _role_pid(proc.pid, role)):
                if stall_s is None:
                    os.kill(pid, signal.SIGKILL)
                else:
                    os.kill(pid, signal.SIGSTOP)
                    time.sleep(stall_s)
                    os.kill(pid, signal.SIGCONT)
                stalled = True
        code = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert stalled, "".join(lines[-20:])
    path = out / "summary.json"
    summary = json.loads(path.read_text()) if path.exists() else None
    return code, summary, "".join(lines)


@pytest.mark.slow
@pytest.mark.parametrize("role", ["west", "gcu"])
def test_a_process_stopped_for_seconds_is_slow_not_dead(role):
    """Lockstep: a UAV or the GCU stopped for 3 s (the former 1 s lease lost every UAV of
    crossing when the GCU stalled for 1.1 s, and the stalled UAV at 2.5 s) is waited for:
    nothing is lost and the run is the in-process run, exactly."""
    from dcuav.gcu.sim import run_scenario

    code, summary, err = _run_with_a_stall("crossing", role, 3.0)
    assert code == 0, err[-2000:]
    assert "lost" not in err
    assert summary == run_scenario(Scenario.load("crossing")).summary


@pytest.mark.slow
def test_a_uav_stopped_beyond_the_lease_is_lost_and_the_others_finish():
    """With a 1.5 s lease (--lease-ms), west stopped for 5 s is lost: the run ends when the
    three others have reached their goals (not at duration_s), exit 1, the summary names west
    as lost and why, and the others stayed clear of where it was."""
    code, summary, err = _run_with_a_stall("crossing", "west", 5.0, "--lease-ms", "1500")
    assert code == 1, err[-2000:]
    sc = Scenario.load("crossing")
    assert summary is not None and summary["sim_time_s"] < sc.duration_s
    lost = {u: v.get("lost") for u, v in summary["uavs"].items()}
    assert lost.pop("west") == "its liveliness token disappeared", err[-2000:]
    assert set(lost.values()) == {None}
    assert all(summary["uavs"][u]["reached"] for u in lost)
    assert_flown_safe(summary, sc)


@pytest.mark.slow
def test_a_uav_stopped_in_real_time_collides_with_nobody():
    """--rate 5: west stopped for 3 s misses ticks; the GCU goes on without it and records its
    late reports; every UAV's flown path stays clear (the independent oracle)."""
    code, summary, err = _run_with_a_stall("crossing", "west", 3.0, "--rate", "5")
    assert summary is not None, err[-2000:]
    assert code in (0, 1)
    assert_flown_safe(summary, Scenario.load("crossing"))


@pytest.mark.slow
def test_a_killed_uav_is_the_only_one_lost():
    """grid10, lockstep, e0 killed (SIGKILL) once the run flies: e0 alone is lost (on
    d716f0c 5 of 7 such runs lost others too), the nine others reach their goals, the run ends
    then (not at duration_s), exit 1, and nobody came near where e0 was."""
    from dcuav.common.bench.runtime import grid_scenario_toml

    path = Path(tempfile.mkdtemp(prefix="dcuav-grid-")) / "grid10.toml"
    path.write_text(grid_scenario_toml(5))
    code, summary, err = _run_with_a_stall(str(path), "e0", None)
    assert code == 1, err[-2000:]
    sc = Scenario.load(path)
    lost = {u: v.get("lost") for u, v in summary["uavs"].items() if v.get("lost")}
    assert lost == {"e0": "its liveliness token disappeared"}, err[-2000:]
    assert all(v["reached"] for u, v in summary["uavs"].items() if u != "e0")
    assert summary["sim_time_s"] < sc.duration_s
    assert_flown_safe(summary, sc)


# ---------------------------------------------------------------------------------------------
# Faults injected at the bus layer (dcuav.common.net.faults).
def test_a_fault_spec_parses_and_names_what_is_wrong():
    from dcuav.common.net.faults import FaultError, FaultSpec

    spec = FaultSpec.parse("drop=0.05,delay_ms=20,jitter_ms=10,dup=0.01,keys=uav/*/state|clock")
    assert (spec.drop, spec.delay_ms, spec.jitter_ms, spec.dup) == (0.05, 20.0, 10.0, 0.01)
    assert spec.keys == ("uav/*/state", "clock") and spec.active
    assert FaultSpec.parse(str(spec)) == spec
    assert FaultSpec.parse("") is None
    for bad, words in [
        ("drop=1.5", "drop must be a probability"),
        ("delay_ms=-1", "delay_ms must be in"),
        ("loss=0.1", "unknown item 'loss'"),
        ("drop", "is not name=value"),
        ("drop=x", "drop='x' is not a number"),
        ("drop=0.1,drop=0.2", "drop given twice"),
        ("keys=/abs", "must be relative"),
    ]:
        with pytest.raises(FaultError, match=words):
            FaultSpec.parse(bad)


def test_injected_loss_duplication_and_delay_are_what_the_spec_says():
    """10 000 puts through an injector with 5 % loss and 1 % duplication: the counts within
    4 standard deviations of the binomial's mean (a seeded draw: the test is deterministic,
    the bound only says the draw is the spec's); a key outside `keys` untouched; delayed
    messages all arrive, none before its delay, and jitter reorders some."""
    from dcuav.common.net.faults import FaultInjector, FaultSpec

    spec = FaultSpec.parse("drop=0.05,dup=0.01,keys=uav/*/state,seed=3")
    inj = FaultInjector(spec, role="uav1", root="dcuav/r")
    got: list[bytes] = []
    n = 10_000
    for i in range(n):
        inj.send("dcuav/r/uav/uav1/state", got.append, i.to_bytes(4, "little"))
    for mean, value in ((0.05 * n, inj.stats["dropped"]), (0.0095 * n, inj.stats["duplicated"])):
        assert abs(value - mean) < 4 * math.sqrt(mean), (value, mean)
    assert len(got) == n - inj.stats["dropped"] + inj.stats["duplicated"]
    inj.send("dcuav/r/clock", got.append, b"tick")  # not a key of the spec
    assert got[-1] == b"tick" and inj.stats["dropped"] < n
    inj.close()

    spec = FaultSpec.parse("delay_ms=30,jitter_ms=20,seed=1")
    inj = FaultInjector(spec, role="gcu", root="dcuav/r")
    arrived: list[tuple[int, float]] = []
    sent_at = time.monotonic()
    for i in range(50):
        inj.send("dcuav/r/clock", lambda p: arrived.append((p[0], time.monotonic())), bytes([i]))
    deadline = time.monotonic() + 5.0
    while len(arrived) < 50 and time.monotonic() < deadline:  # bounded: 5 s
        time.sleep(0.01)
    inj.close()
    assert sorted(i for i, _ in arrived) == list(range(50))
    assert min(t for _, t in arrived) >= sent_at + 0.030 - 1e-3  # never before its delay
    assert [i for i, _ in arrived] != list(range(50))  # reordered by the jitter


@pytest.mark.slow
def test_a_lossy_bus_changes_nothing_in_lockstep():
    """`dcuav run case2 --faults ...`: with 10 % of the GCU's and the UAV's messages lost,
    20 ms delays with jitter (reordering) and duplicates, lockstep resends what was lost and
    ignores the copies: the in-process summary, exactly; the GCU says what it injected."""
    from dcuav.gcu.sim import run_scenario

    out = Path(tempfile.mkdtemp(prefix="dcuav-lossy-")) / "run"
    spec = "drop=0.1,delay_ms=20,jitter_ms=20,dup=0.05,seed=2"
    res = subprocess.run(
        [sys.executable, "-m", "dcuav.common.cli", "run", "case2", "--out", str(out),
         "--no-record", "--quiet", "--faults", spec],
        cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=RUN_TIMEOUT_S,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary == run_scenario(Scenario.load("case2")).summary
    injected = json.loads((out / "run.json").read_text())["injected_faults"]
    assert injected["dropped"] > 0 and injected["delayed"] > 0, injected


def test_a_bad_fault_spec_is_refused_before_anything_starts(tmp_path):
    res = subprocess.run(
        [sys.executable, "-m", "dcuav.common.cli", "run", "case2", "--out", str(tmp_path),
         "--faults", "drop=2"],
        cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode == 2
    assert "--faults: faults: drop must be a probability in [0, 1], got 2.0" in res.stderr
    assert not (tmp_path / "summary.json").exists()


def test_the_physical_bound_runs_from_the_previous_report_not_from_the_start():
    """Reports at t = 1 s (moving at 2 m/s) then t = 2 s: the bound is |v| dt + a dt^2 / 2
    over that one second from the t = 1 s position, not over 2 s from the start."""
    sc = scene()
    sup, _ = tick0(sc)
    start = np.array(sc.uav("uav1").start_m)
    first = np.zeros(12)
    first[0:3], first[3] = start + [1.0, 0, 0], 2.0  # 1 m on, at 2 m/s: within reach
    sup.on_state(UavState("uav1", 1.0, first))
    reach = 2.0 * 1.0 + 0.5 * MAX_ACCEL_MPS2 + DEVIATION_TOLERANCE_M
    beyond = first.copy()
    beyond[0] += reach + 1e-6
    with pytest.raises(ValueError, match="more than its speed"):
        sup.on_state(UavState("uav1", 2.0, beyond))
    within = first.copy()
    within[0] += reach - 1e-6
    sup.on_state(UavState("uav1", 2.0, within))
    assert sup.flown_times("uav1") == [0.0, 1.0, 2.0]


def test_a_report_at_the_first_state_of_its_plan_is_on_it():
    """At the plan's own start time (its first state, index 0) a report on it is no deviation;
    a report from before its start naming it is one (the plan says nothing of that time)."""
    sc = scene()
    sup, agents = tick0(sc)
    a = agents["uav1"]
    a.advance(1.0)  # hovering at its start: plans from t = 1 s
    sup.on_state(a.state_report(1.0))
    pid = _approve(sup, a)
    sup.on_state(UavState("uav1", 1.0, a.state, plan_id=pid))  # index 0 of the plan
    assert "deviation" not in _kinds(sup, "uav1")
    sup.on_state(UavState("uav1", 0.0, a.state, plan_id=pid))  # index -1: before it begins
    assert sup.events[-1]["kind"] == "deviation"
    assert sup.events[-1]["text"] == f"0 m off plan {pid} at t = 0 s"


def test_a_report_is_compared_with_the_plan_state_of_its_time_at_any_dt():
    """dt_s = 0.5 s: the report at t = 3 s is compared with the plan's state 6 (t / dt), so a
    UAV on its plan is no deviation there; the same state reported at t = 3.5 s (state 7
    expected) is one. (State 6 is far from states 2 and 7, where a wrong index would look.)"""
    sc = Scenario.from_dict(
        {
            "scenario": {"name": "t", "steps": 10, "dt_s": 0.5, "params": "paper",
                         "duration_s": 30.0, "safety_radius_m": 0.5},
            "world": {"bounds_min_m": [0, 0, 0], "bounds_max_m": [40, 40, 25]},
            "uav": [{"id": "uav1", "start_m": [5, 5, 5], "goal_m": [25, 25, 10]}],
        }
    )  # fmt: skip
    sup, agents = tick0(sc)
    a = agents["uav1"]
    pid = _approve(sup, a)
    plan = a.approved
    for k in range(1, 7):  # bounded: six steps of 0.5 s
        a.advance(0.5 * k)
    assert np.array_equal(a.state, plan.states[6])
    for other in (2, 7):
        assert np.linalg.norm(plan.states[other, 0:3] - a.state[0:3]) > DEVIATION_TOLERANCE_M
    sup.on_state(a.state_report(3.0))
    assert "deviation" not in _kinds(sup, "uav1")
    sup.on_state(UavState("uav1", 3.5, plan.states[6], plan_id=pid))
    assert sup.events[-1]["kind"] == "deviation"
    assert sup.events[-1]["text"].endswith(f"m off plan {pid} at t = 3.5 s")
