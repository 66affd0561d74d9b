"""Warm starts for replanning (`dcuav.uav.planner.WarmStart`, the agent's choice of guess):
they change where the Newton coordination starts, never the optimum it lands on. Checked
against the cold (straight-line) solve of the same problem and against IPOPT, on the replans
the UAV agents actually make in scenario runs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dcuav.common.bench.avoidance import random_scene
from dcuav.common.domain.scenario import Scenario
from dcuav.gcu.sim import run_scenario
from dcuav.uav.planner import NewtonCoordinator, WarmStart, plan
from dcuav.uav.reference import reference_solver

CASE1 = ([5.0, 7.0, 2.0], [10.0, 33.0, 45.0])
# J1 of a warm and a cold solve of one problem: both stop at a max-abs KKT residual <= 1e-10,
# and J1 is stationary at the optimum (its first-order change along the constraints vanishes),
# so they agree to far below this (1.3e-14 measured on these runs); 1e-8 still separates a
# different local optimum, whose J1 differs in the leading digits.
J1_RTOL_COLD = 1e-8
J1_RTOL_IPOPT = 1e-6  # tests/test_planner_reference.py's J1_RTOL against IPOPT
# Controls and positions of a warm and a cold plan: the argument of
# test_the_tail_of_an_optimal_plan_is_optimal_from_its_state (1e-7 on the controls; the yaw
# torque is the ill-conditioned direction, 6.8e-9 measured here); positions inherit it
# through the dynamics over N = 10 steps of 1 s.
CONTROLS_ATOL = 1e-7
POSITIONS_ATOL_M = 1e-6


def test_a_converged_plan_as_its_own_warm_start_is_accepted_at_once():
    cold = plan(*CASE1)
    warm = plan(*CASE1, warm_start=WarmStart.of(cold))
    assert (warm.initial_guess, warm.iterations, warm.converged) == ("warm", 0, True)
    np.testing.assert_array_equal(warm.states, cold.states)
    np.testing.assert_array_equal(warm.controls, cold.controls)


def test_moved_and_shifted_guesses_have_the_new_end_points():
    r = plan(*CASE1)
    goal = np.r_[12.0, 30.0, 40.0, np.zeros(9)]
    moved = WarmStart.of(r).moved(r.states[3], goal)
    np.testing.assert_allclose(moved.states[0], r.states[3], atol=1e-12)
    np.testing.assert_allclose(moved.states[-1], goal, atol=1e-12)
    shifted = WarmStart.shifted(r, 4)
    np.testing.assert_array_equal(shifted.states[:7], r.states[4:])
    np.testing.assert_array_equal(shifted.states[7:], np.repeat(r.states[-1:], 4, axis=0))
    assert shifted.controls[-1, 0] == pytest.approx(r.params.hover_thrust_N)
    # The padding is at rest under hover thrust: the Euler dynamics keep it exactly.
    assert np.max(np.abs(r.states[-1] - shifted.states[-1])) == 0.0


def test_a_guess_further_from_the_optimum_than_the_straight_line_is_not_used():
    cold = plan(*CASE1)
    X = cold.states.copy()
    X[1:-1, 6] = 3.0  # rolled upside down all the way: a larger KKT residual
    got = plan(*CASE1, warm_start=WarmStart(X, cold.controls, compare=True))
    assert got.converged and got.initial_guess == "straight_line_by_residual"
    np.testing.assert_array_equal(got.states, cold.states)  # the very cold solve
    # Without `compare` the guess is used, wherever it starts.
    assert plan(*CASE1, warm_start=WarmStart(X, cold.controls)).initial_guess != (
        "straight_line_by_residual"
    )


def test_a_warm_start_that_fails_falls_back_to_the_straight_line():
    one_step = NewtonCoordinator(max_iter=1)  # too few steps from either guess
    cold = plan(*CASE1, coordinator=one_step)
    best = plan(*CASE1)
    X = best.states.copy()
    X[1:-1, :3] += 0.05  # near the optimum: a smaller residual than the straight line's
    got = plan(*CASE1, coordinator=one_step, warm_start=WarmStart(X, best.controls))
    assert got.initial_guess == "warm_then_straight_line" and not got.converged
    assert got.iterations == 2  # the warm attempt's step counts too
    np.testing.assert_array_equal(got.states, cold.states)  # then the very cold solve


def test_soft_terminal_warm_start_lands_on_the_same_minimax_point():
    cold = plan(*CASE1, terminal="soft")
    warm = plan(*CASE1, terminal="soft", warm_start=WarmStart.of(plan(*CASE1)))
    assert warm.converged and warm.initial_guess == "warm"
    assert warm.E == pytest.approx(cold.E, rel=J1_RTOL_COLD)


@pytest.mark.parametrize(
    "warm, message",
    [
        (lambda r: WarmStart(r.states[:-1], r.controls), r"states must be \(11, 12\)"),
        (lambda r: WarmStart(r.states, r.controls[:, :3]), r"controls must be \(N, 4\)"),
        (lambda r: WarmStart(r.states, r.controls, r.multipliers[:, :3]), "multipliers"),
        (lambda r: WarmStart(r.states * np.nan, r.controls), "finite"),
        (lambda r: WarmStart.shifted(r, 11), "index must be an integer in 0..10"),
    ],
)
def test_bad_warm_starts_are_refused_naming_the_field(warm, message):
    r = plan(*CASE1)
    with pytest.raises(ValueError, match=message):
        warm(r)


def test_a_warm_start_for_another_horizon_is_refused():
    r = plan(*CASE1)
    with pytest.raises(ValueError, match="warm_start has N = 10, the problem 12"):
        plan(*CASE1, steps=12, warm_start=WarmStart.of(r))
    with pytest.raises(ValueError, match="warm_start must be a WarmStart"):
        plan(*CASE1, warm_start=r)


def _checking_planner(log):
    """A planner that solves every warm-started call cold as well, and logs both."""

    def planner(x, g, *, warm_start=None, **kw):
        r = plan(x, g, warm_start=warm_start, **kw)
        if warm_start is not None:
            log.append((warm_start.source, r, plan(x, g, **kw), np.array(x), kw))
        return r

    return planner


def test_warm_starts_land_on_the_cold_optimum_on_the_replans_of_real_runs():
    log = []
    scenes = [Scenario.load(name) for name in ("case2", "crossing", "grid10")]
    scenes += [random_scene(0, i, maneuvering=m) for i in range(2) for m in (False, True)]
    for sc in scenes:
        run_scenario(sc, planner=_checking_planner(log))
    kinds = {source for source, r, *_ in log if r.initial_guess == "warm"}
    assert {"moved", "shifted"} <= kinds, kinds  # both kinds of guess were used
    ipopt = reference_solver(10, 1.0, "paper")
    for source, warm, cold, x, _ in log:
        assert warm.converged and cold.converged, source
        # None needed the cold fallback (some started cold: the smaller residual).
        assert warm.initial_guess in ("warm", "straight_line_by_residual"), source
        assert warm.J1 == pytest.approx(cold.J1, rel=J1_RTOL_COLD), source
        np.testing.assert_allclose(warm.controls, cold.controls, atol=CONTROLS_ATOL)
        np.testing.assert_allclose(warm.states[:, :3], cold.states[:, :3], atol=POSITIONS_ATOL_M)
        ref = ipopt.solve(x, warm.goal)
        assert ref.success
        assert warm.J1 == pytest.approx(ref.J1, rel=J1_RTOL_IPOPT), source
    # Not a timing: the iterations are deterministic. Warm starts save Newton steps in all.
    assert sum(w.iterations for _, w, *_ in log) < sum(c.iterations for _, _, c, *_ in log)


@pytest.mark.parametrize("name", ["case2", "crossing", "grid10"])
def test_warm_starts_keep_what_a_run_does(name, monkeypatch):
    """Events, replans, goals reached and intermediate goals are those of cold starts; the
    flown states differ only by the planner's round-off."""
    from dcuav.uav import agent

    sc = Scenario.load(name)
    init = agent.UavAgent.__init__
    agents = []

    def spy(self, *args, **kwargs):
        init(self, *args, **kwargs)
        agents.append(self)

    monkeypatch.setattr(agent.UavAgent, "__init__", spy)
    warm = run_scenario(sc)
    guesses = [g for a in agents for g in a.guesses]
    assert set(guesses) - {"cold"}, guesses  # this run does warm-start some legs

    def cold_init(self, *args, **kwargs):
        init(self, *args, **kwargs, warm_starts=False)

    monkeypatch.setattr(agent.UavAgent, "__init__", cold_init)
    cold = run_scenario(sc)
    assert [e["kind"] for e in warm.events] == [e["kind"] for e in cold.events]
    for uid, u in cold.summary["uavs"].items():
        w = warm.summary["uavs"][uid]
        for key in ("reached", "collisions", "replans", "intermediate_goals_m"):
            assert json.dumps(w[key]) == json.dumps(u[key]), (uid, key)
        np.testing.assert_allclose(w["flown"], u["flown"], atol=POSITIONS_ATOL_M)
        assert w["min_clearance_m"] == pytest.approx(u["min_clearance_m"], abs=POSITIONS_ATOL_M)
    assert warm.summary["ok"] and cold.summary["ok"]
