"""The DC planner lands on the optimum of an independent solver (CasADi + IPOPT,
`dcuav.uav.reference`).

Both solve the same discretised problem (SPEC section 2): forward Euler, N steps of dt,
p_0 = start, p_N = goal (hard), minimise J1. The reference is first checked against the
published figures (SPEC section 6), then the planner against the reference on Case 1 and on
a seeded random set: 20 start/goal pairs for each N in {10, 20, 50} and dt in {1.0, 0.2}.
"""

from __future__ import annotations

import numpy as np
import pytest

from dcuav.common.domain.model import get_params, rollout
from dcuav.uav.planner import NewtonCoordinator, plan
from dcuav.uav.reference import (
    CASE1_GOAL,
    CASE1_J1,
    CASE1_START,
    DEFAULT_TOL,
    box_side_m,
    fatrop_solver,
    random_pair,
    reference_solver,
    solve_reference,
)

# Issue 2: J1 within 1e-6 relative of the reference. ~120 of Case 1's 124.938 is the hover
# thrust every plan pays, so a looser tolerance would hide real errors in the manoeuvre.
J1_RTOL = 1e-6
DYNAMICS_TOL = 1e-8  # issue 2: max-abs p_{k+1} - f(p_k, u_k), k < N-1
TERMINAL_TOL = 1e-6  # issue 2: max-abs f(p_{N-1}, u_{N-1}) - p_d
# Trajectories. At the default tolerances (~1e-10 on the KKT residual for both solvers)
# positions, velocities and thrust agree to ~1e-9, but attitude and torques need not: the
# optimum is nearly flat along yaw with a compensating roll/pitch (the same thrust direction
# for a torque cost ~1e-6), so a residual r leaves the attitude up to ~1e6 r from the optimum
# (measured: 6e-4 rad with the planner at tol 1e-9, 6e-5 rad at 1e-10; a stopping point, not a
# different optimum: both solvers at 1e-12 agree to 2e-7 rad). Hence two checks: the default
# plan on the well-conditioned part, and both solvers at tolerance 1e-12 on everything.
# 1e-6 (m, m/s, rad, rad/s, N, N m) is a margin of >= 5 over the measured worst case and far
# below what a model slip moves (the gyroscopic term alone moves Case 1's attitude by 2e-5 rad
# between the two parameter sets).
TRAJ_ATOL = 1e-6
TIGHT_TOL = 1e-12
TIGHT = NewtonCoordinator(tol=TIGHT_TOL, max_iter=200)
WELL_CONDITIONED = np.r_[0:6]  # positions and velocities

SEEDS = range(20)
GRID = [(N, dt) for dt in (1.0, 0.2) for N in (10, 20, 50)]


def grid_id(case) -> str:
    N, dt = case
    return f"N{N}-dt{dt:g}"


# ---------------------------------------------------------------------------------------------
# The reference itself, against SPEC section 6
@pytest.fixture(scope="module")
def case1_reference():
    return solve_reference(CASE1_START, CASE1_GOAL, steps=10, dt=1.0, params="paper")


def test_reference_reproduces_the_published_case1_optimum(case1_reference):
    ref = case1_reference
    assert ref.success, ref.status
    # SPEC prints 124.938 (3 decimals): the rounding bound is 5e-4.
    assert abs(ref.J1 - CASE1_J1) <= 5e-4
    # SPEC reports 9 interior-point iterations; a different IPOPT build may take a step or two
    # more or less, many more would mean a different problem or start.
    assert 7 <= ref.iterations <= 11
    # The thrust falls from about 6.07 N to 3.89 N; torques are of order 1e-3 N m.
    thrust = ref.controls[:, 0]
    assert abs(thrust[0] - 6.07) <= 5e-3 and abs(thrust[-1] - 3.89) <= 5e-3
    assert np.all(np.diff(thrust) < 0)
    assert 1e-4 < np.abs(ref.controls[:, 1:]).max() < 1e-2
    np.testing.assert_array_equal(ref.states[0, :3], CASE1_START)
    # p_N is a decision variable held by an equality constraint: met to IPOPT's 1e-10.
    np.testing.assert_allclose(ref.states[-1], np.r_[CASE1_GOAL, np.zeros(9)], rtol=0, atol=1e-10)


def test_reference_is_independent_of_the_k_d_reading(case1_reference):
    """SPEC section 6: the same J1 to 1e-10 with k, d as printed or as 3.74e-5, 1.31e-6."""
    si = solve_reference(CASE1_START, CASE1_GOAL, params="paper-si")
    assert si.success
    assert abs(si.J1 - case1_reference.J1) <= 1e-10 * case1_reference.J1


def test_reference_solution_satisfies_the_numpy_model(case1_reference):
    """The SX transcription and dcuav.common.domain.model agree on the solution's dynamics."""
    ref = case1_reference
    replay = rollout(ref.states[0], ref.controls, ref.dt, ref.params)
    # IPOPT's constraint tolerance (1e-10) amplified by at most N steps of propagation.
    np.testing.assert_allclose(replay, ref.states, rtol=0, atol=1e-8)


def test_reference_solver_is_built_once_and_reusable(case1_reference):
    solver = reference_solver(10, 1.0, get_params("paper"))
    # The same settings spelled differently share the solver that solve_reference built.
    assert reference_solver(10, 1, "paper", tol=DEFAULT_TOL) is solver
    again = solver.solve(CASE1_START, CASE1_GOAL)
    # A cold start from the same guess is deterministic: the same iterates, the same answer.
    assert again.iterations == case1_reference.iterations
    np.testing.assert_array_equal(again.controls, case1_reference.controls)
    other = solver.solve(*random_pair(0))
    assert other.success and abs(other.J1 - case1_reference.J1) > 1e-3


def test_reference_soft_variants_trade_effort_for_the_goal(case1_reference):
    soft = solve_reference(CASE1_START, CASE1_GOAL, terminal="soft", alpha=0.5)
    assert soft.success and soft.J2 > 0 and soft.J1 < case1_reference.J1
    # Stationarity of 1/4 J1 + 1/4 J2 gives the weighted optimum: the IPOPT objective is it.
    assert abs(soft.objective - 0.25 * (soft.J1 + soft.J2)) <= 1e-9 * soft.objective
    mm = solve_reference(CASE1_START, CASE1_GOAL, terminal="minimax", weights=(0.5, 0.5))
    # The minimax of two competing objectives lies where they are equal.
    assert mm.success and abs(mm.J1 - mm.J2) <= 1e-8 * mm.J1
    assert abs(mm.objective - 0.5 * mm.J1) <= 1e-8 * mm.J1


@pytest.mark.parametrize(("steps", "dt", "seed"), [(10, 1.0, None), (50, 1.0, 2), (200, 0.05, 2)])
def test_fatrop_reference_lands_on_ipopts_optimum(steps, dt, seed):
    """The second reference (FATROP, stage-wise transcription) against the first (IPOPT)."""
    start, goal = (CASE1_START, CASE1_GOAL) if seed is None else random_pair(seed, steps * dt)
    fatrop = fatrop_solver(steps, dt, "paper")
    assert fatrop_solver(steps, float(dt), get_params("paper")) is fatrop  # built once
    res = fatrop.solve(start, goal)
    ref = solve_reference(start, goal, steps=steps, dt=dt)
    # These three converge (status 0); others stop at status 1 (dcuav.uav.reference.FatropSolver).
    assert res.success and ref.success, (res.status, ref.status)
    # Both solved to 1e-10 on their scaled KKT errors: J1 agrees far below the planner's 1e-6.
    assert abs(res.J1 - ref.J1) <= 1e-9 * ref.J1
    assert res.states.shape == (steps + 1, 12) and res.controls.shape == (steps, 4)
    np.testing.assert_array_equal(res.states[0, :3], start)  # x_0 = start, an equality
    np.testing.assert_allclose(res.states[-1, :3], goal, rtol=0, atol=1e-10)
    replay = rollout(res.states[0], res.controls, dt, get_params("paper"))
    np.testing.assert_allclose(replay, res.states, rtol=0, atol=1e-8)  # as the IPOPT check


def test_random_pairs_are_seeded_and_scaled_with_the_horizon():
    a, b = random_pair(3, 10.0)
    np.testing.assert_array_equal(random_pair(3, 10.0)[0], a)
    assert box_side_m(10.0) == box_side_m(50.0) == 50.0
    assert box_side_m(2.0) == pytest.approx(2.0)  # 50 m x (2 s / 10 s)^2
    np.testing.assert_allclose(random_pair(3, 2.0)[1], b * 2.0 / 50.0, rtol=1e-15)
    assert np.all((a >= 0) & (a <= 50)) and not np.array_equal(a, random_pair(4, 10.0)[0])


# ---------------------------------------------------------------------------------------------
# The planner against the reference
def assert_same_optimum(res, ref) -> None:
    """The default plan against the default reference: cost, residuals, the translation."""
    assert ref.success, f"reference failed: {ref.status}"
    assert res.converged, f"planner stopped: {res.stop_reason} after {res.iterations} iterations"
    assert res.residuals["dynamics"] <= DYNAMICS_TOL
    assert res.residuals["terminal"] <= TERMINAL_TOL
    assert abs(res.J1 - ref.J1) <= J1_RTOL * ref.J1, (res.J1, ref.J1)
    states_close(res.states[:, WELL_CONDITIONED], ref.states[:, WELL_CONDITIONED])
    states_close(res.controls[:, 0], ref.controls[:, 0])


def assert_same_trajectory(res, ref) -> None:
    """Both solved to TIGHT_TOL: every state and control."""
    assert ref.success and res.converged, (ref.status, res.stop_reason)
    states_close(res.states, ref.states)
    states_close(res.controls, ref.controls)


def states_close(actual, desired) -> None:
    np.testing.assert_allclose(actual, desired, rtol=0, atol=TRAJ_ATOL)


def solve_both(start, goal, N, dt, params="paper"):
    """(default plan, default reference, tight plan, tight reference)."""
    return (
        plan(start, goal, steps=N, dt=dt, params=params),
        solve_reference(start, goal, steps=N, dt=dt, params=params),
        plan(start, goal, steps=N, dt=dt, params=params, coordinator=TIGHT),
        solve_reference(start, goal, steps=N, dt=dt, params=params, tol=TIGHT_TOL),
    )


@pytest.mark.parametrize("params", ["paper", "paper-si"])
def test_case1_planner_matches_reference(params):
    res, ref, res_tight, ref_tight = solve_both(CASE1_START, CASE1_GOAL, 10, 1.0, params)
    assert_same_optimum(res, ref)
    assert_same_trajectory(res_tight, ref_tight)
    assert res.coordinator == "newton" and res.terminal == "hard"
    assert res.states.shape == (11, 12) and res.controls.shape == (10, 4)
    assert abs(res.J1 - CASE1_J1) <= 5e-4  # and the published figure (3 decimals)


# Positions at rest. For dt = 0.2 the horizons are 2, 4 and 10 s: a 50 m flight in 2 s asks
# ~5 g (IPOPT itself fails on a third of such pairs), so the box shrinks with the square of
# the horizon below 10 s (dcuav.uav.reference.box_side_m: the same acceleration as 50 m in 10 s).
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("case", GRID, ids=grid_id)
def test_random_pairs_planner_matches_reference(case, seed):
    N, dt = case
    res, ref, res_tight, ref_tight = solve_both(*random_pair(seed, N * dt), N, dt)
    assert_same_optimum(res, ref)
    assert_same_trajectory(res_tight, ref_tight)


def test_soft_terminal_planner_matches_reference_minimax():
    """plan(terminal="soft") is the paper's minimax E = max(w1 J1, w2 J2) with p_N free."""
    res = plan(CASE1_START, CASE1_GOAL, terminal="soft", weights=(0.5, 0.5))
    ref = solve_reference(CASE1_START, CASE1_GOAL, terminal="minimax", weights=(0.5, 0.5))
    assert ref.success
    # Both are solved to ~1e-10; the minimax point is found by bracketing in the planner
    # (w1 J1 = w2 J2 to 1e-10 relative), so E agrees to the same 1e-6 as the hard case.
    assert abs(res.E - ref.objective) <= J1_RTOL * ref.objective, (res.E, ref.objective)
    assert abs(res.J1 - ref.J1) <= J1_RTOL * ref.J1
    assert abs(res.J2 - ref.J2) <= J1_RTOL * ref.J2


# ---------------------------------------------------------------------------------------------
# The benchmark command runs end to end (a smoke run: tiny budget, timings not checked)
def test_bench_planner_smoke(tmp_path, capsys):
    import argparse
    import json

    from dcuav.common.bench.planner import register_bench

    parser = argparse.ArgumentParser()
    register_bench(parser.add_subparsers(dest="benchmark"))
    out = tmp_path / "bench.json"
    argv = ["planner", "--repeats", "2", "--count", "2", "--steps", "10", "--gradient-iter", "3"]
    argv += ["--replan-scenes", "0"]  # the replans of the shipped scenarios only
    args = parser.parse_args([*argv, "--gradient-count", "1", "--json", str(out)])
    assert args.func(args) == 0
    output = capsys.readouterr().out
    table, _, replans = output.partition("Replanning")
    rows = [line for line in table.splitlines() if line.startswith("| ")]
    # header, then {case 1, random} x {newton, gradient, ipopt, fatrop}
    assert len(rows) == 1 + 2 * 4
    assert "| case 1 | 10 | 1 | newton | 1/1 |" in table
    report = json.loads(out.read_text())
    assert {r["method"] for r in report["records"]} == {"newton", "gradient", "ipopt", "fatrop"}
    assert len(report["records"]) == 3 * 4 - 1  # the gradient skips the second random pair
    newton = [r for r in report["records"] if r["method"] == "newton"]
    assert all(r["converged"] and len(r["times_s"]) == 2 for r in newton)
    gradient = [r for r in report["records"] if r["method"] == "gradient"]
    assert all(r["iterations"] == 3 and not r["converged"] for r in gradient)
    assert (
        max(row["J1_rel_diff_max"] for row in report["summary"] if row["method"] == "newton") < 1e-6
    )
    # The replanning table: {scenarios, new goal, retry} x the methods, on the same optimum.
    from dcuav.common.bench.planner import REPLAN_METHODS

    rows = [line for line in replans.splitlines() if line.startswith("| ")]
    assert len(rows) == 1 + 3 * len(REPLAN_METHODS)
    assert "| retry | 10 | 1 | newton warm | 3 | 3/3 |" in replans  # Case 1 and two pairs
    summary = report["replan_summary"]
    assert {r["set"] for r in summary} == {"scenarios", "new goal", "retry"}
    for row in summary:
        assert row["converged"] == row["problems"] or row["method"] == "fatrop cold", row
        if row["method"].startswith("newton"):
            assert row["J1_rel_diff_max"] < 1e-6, row
    warm = [r for r in report["replan_records"] if r["method"] == "newton warm"]
    assert all(len(r["times_s"]) == 2 for r in warm)
