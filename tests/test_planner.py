"""The DC planner's own behaviour: closed-form cases, the minimax variant, the coordinators,
bad input and the `dcuav plan` command. (Agreement with IPOPT on Case 1 and the random set is
in test_planner_reference.py.)"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from dcuav.common.domain.model import PARAM_SETS, euler_step
from dcuav.uav.planner import GradientCoordinator, NewtonCoordinator, plan
from dcuav.uav.reference import reference_solver

P = PARAM_SETS["paper"]
CASE1 = ([5.0, 7.0, 2.0], [10.0, 33.0, 45.0])


@pytest.mark.parametrize("steps, dt", [(10, 1.0), (7, 0.3), (50, 0.2)])
def test_hover_in_place_is_optimal_with_its_closed_form_cost(steps, dt):
    # Start = goal: the vertical impulse must cancel, sum u1 dt / m = N g dt, so by
    # Cauchy-Schwarz J1 >= N (m g)^2 / 2 with equality for u1 = m g at every stage.
    r = plan([3.0, 4.0, 5.0], [3.0, 4.0, 5.0], steps=steps, dt=dt)
    assert r.converged
    np.testing.assert_allclose(r.controls[:, 0], P.m * P.g, rtol=1e-12)
    np.testing.assert_allclose(r.controls[:, 1:], 0.0, atol=1e-12)
    assert r.J1 == pytest.approx(steps * (P.m * P.g) ** 2 / 2, rel=1e-12)


@pytest.mark.parametrize("rise_m, steps, dt", [(12.0, 10, 1.0), (-8.0, 20, 0.5), (3.0, 6, 0.4)])
def test_vertical_flight_matches_the_least_norm_solution(rise_m, steps, dt):
    # A purely vertical flight keeps the angles at zero (by symmetry), so the problem is
    # linear in u1: min 1/2 sum u1^2 subject to the Euler double integrator reaching
    # (z_goal, vz = 0). Its solution is a least-norm solve written here independently.
    r = plan([1.0, 2.0, 20.0], [1.0, 2.0, 20.0 + rise_m], steps=steps, dt=dt)
    assert r.converged
    # z_N = z_0 + dt sum_k vz_k, vz_k = dt sum_{j<k} (u_j / m - g):
    # vz_N = dt/m sum u - N g dt = 0 and z_N - z_0 = dt^2 sum_j (N-1-j) (u_j/m - g) = rise.
    j = np.arange(steps)
    C = np.vstack([np.full(steps, dt / P.m), dt**2 * (steps - 1 - j) / P.m])
    d = np.array([steps * P.g * dt, rise_m + dt**2 * P.g * np.sum(steps - 1 - j)])
    u1 = C.T @ np.linalg.solve(C @ C.T, d)
    # rtol: both are exact solutions of the same KKT system; 1e-9 leaves room for the
    # planner's 1e-10 stopping tolerance amplified by the conditioning of C C^T.
    np.testing.assert_allclose(r.controls[:, 0], u1, rtol=1e-9)
    np.testing.assert_allclose(r.states[:, 6:], 0.0, atol=1e-9)


def test_the_tail_of_an_optimal_plan_is_optimal_from_its_state():
    # Bellman's principle: re-planning from the state reached at stage k (a full 12-state, in
    # motion) to the same goal over the remaining N-k stages gives the remaining controls.
    full = plan(*CASE1)
    k = 3
    tail = plan(full.states[k], CASE1[1], steps=10 - k)
    assert tail.converged
    # 1e-7 absolute: both solves stop at a KKT residual below 1e-10; the controls inherit it
    # through the (well-conditioned in thrust, ill-conditioned in yaw torque) KKT matrix.
    np.testing.assert_allclose(tail.controls, full.controls[k:], atol=1e-7)


def test_states_are_the_euler_rollout_of_the_controls():
    r = plan(*CASE1, steps=20, dt=0.5)
    x = r.states[0]
    for k, u in enumerate(r.controls):
        x = euler_step(x, u, r.dt, r.params)
        np.testing.assert_allclose(x, r.states[k + 1], atol=1e-9 * (k + 1))
    np.testing.assert_allclose(r.states[-1][:3], CASE1[1], atol=1e-9)


def test_soft_terminal_minimax_balances_the_objectives_and_matches_ipopt_epigraph():
    r = plan(*CASE1, terminal="soft", weights=(0.5, 0.5))
    assert r.converged
    assert r.J1 == pytest.approx(r.J2, rel=1e-8)  # minimax: w1 J1 = w2 J2 at the optimum
    ref = reference_solver(steps=10, dt=1.0, params="paper", terminal="minimax").solve(*CASE1)
    # The epigraph form (min t, w_i J_i <= t) is a different formulation solved by a different
    # method: agreement on E to 1e-6 relative says both found the same minimax point.
    assert ref.success
    assert r.E == pytest.approx(max(0.5 * ref.J1, 0.5 * ref.J2), rel=1e-6)
    np.testing.assert_allclose(r.states[-1], ref.states[-1], atol=1e-4)


def test_soft_terminal_with_unequal_weights_moves_the_balance():
    heavy_goal = plan(*CASE1, terminal="soft", weights=(0.2, 0.8))
    even = plan(*CASE1, terminal="soft", weights=(0.5, 0.5))
    assert heavy_goal.J2 < even.J2  # more weight on the goal error: closer to the goal
    assert 0.2 * heavy_goal.J1 == pytest.approx(0.8 * heavy_goal.J2, rel=1e-8)


def test_the_papers_gradient_coordination_is_bounded_and_reports_honestly():
    settings = GradientCoordinator(max_iter=300)
    r = plan(*CASE1, coordinator=settings)
    assert r.coordinator == "gradient"
    assert r.iterations <= 300
    assert len(r.residual_history) == r.iterations + 1
    assert np.all(r.lambda_history > 0) and np.all(r.lambda_history <= settings.lam_max)
    assert not r.converged and r.stop_reason == "max_iterations"


def test_the_gradient_coordination_reports_divergence_with_large_steps():
    r = plan(*CASE1, coordinator=GradientCoordinator(lam_p=1e-2, lam_mu=1e-2, max_iter=3000))
    assert r.stop_reason == "diverged" and not r.converged


def test_an_impossible_climb_is_reported_not_clipped():
    # 9.5 m up and back to rest within 2 s needs negative thrust on the way: no rotor speeds.
    r = plan([46.4, 48.4, 0.7], [45.7, 48.5, 10.2], steps=10, dt=0.2)
    assert not r.converged
    assert r.stop_reason == "infeasible_rotor_command"


def test_newton_settings_are_validated():
    with pytest.raises(ValueError, match="tol"):
        NewtonCoordinator(tol=0)
    with pytest.raises(ValueError, match="safety"):
        GradientCoordinator(safety=1.5)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"start": [1, 2]}, "start must have 3 or 12"),
        ({"goal": [1, 2, np.nan]}, "goal must be finite"),
        ({"steps": 0}, "steps"),
        ({"dt": 0.0}, "dt"),
        ({"dt": float("inf")}, "dt"),
        ({"params": "nope"}, "unknown parameter set 'nope'"),
        ({"coordinator": "nope"}, "unknown coordinator 'nope'"),
        ({"terminal": "free"}, "terminal"),
        ({"weights": (0.7, 0.7)}, "weights"),
    ],
)
def test_bad_arguments_raise_errors_that_name_them(kwargs, message):
    args = {"start": CASE1[0], "goal": CASE1[1], **kwargs}
    start, goal = args.pop("start"), args.pop("goal")
    with pytest.raises(ValueError, match=message):
        plan(start, goal, **args)


def _dcuav(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "dcuav.common.cli", *args],
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_plan_command_json_carries_the_documented_fields():
    out = _dcuav("plan", "--start", "5,7,2", "--goal", "10,33,45", "--json")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    for key in ("states", "controls", "rotor_speeds", "cost", "converged", "iterations",
                "solve_time_s", "residuals", "params"):  # fmt: skip
        assert key in doc
    assert np.shape(doc["states"]) == (11, 12) and np.shape(doc["controls"]) == (10, 4)
    assert set(doc["cost"]) == {"J1", "J2", "E"}
    assert {"dynamics", "coupling", "terminal"} <= set(doc["residuals"])
    assert set(doc["params"]) == {"m", "g", "l", "Ix", "Iy", "Iz", "Ir", "k", "d"}
    assert doc["params"]["Ix"] == P.Ix and doc["converged"] is True
    assert doc["cost"]["J1"] == pytest.approx(124.938, abs=5e-4)  # SPEC section 6


def test_plan_command_prints_a_readable_table():
    out = _dcuav("plan", "--start", "5,7,2", "--goal", "10,33,45", "--steps", "5", "--dt", "2")
    assert out.returncode == 0, out.stderr
    assert "J1 =" in out.stdout and "converged" in out.stdout and "u1_N" in out.stdout


@pytest.mark.parametrize(
    "args, names",
    [
        (["--start", "5,7", "--goal", "1,2,3"], "--start"),
        (["--start", "5,7,2", "--goal", "1,2,nan"], "--goal"),
        (["--start", "5,7,2", "--goal", "1,2,x"], "--goal"),
        (["--start", "5,7,2", "--goal", "1,2,3", "--dt", "0"], "--dt"),
        (["--start", "5,7,2", "--goal", "1,2,3", "--dt", "-1"], "--dt"),
        (["--start", "5,7,2", "--goal", "1,2,3", "--params", "foo"], "--params"),
        (["--start", "5,7,2", "--goal", "1,2,3", "--steps", "0"], "--steps"),
        (["--start", "5,7,2", "--goal", "1,2,3", "--coordinator", "foo"], "--coordinator"),
    ],
)
def test_plan_command_bad_arguments_give_one_line_and_exit_2(args, names):
    out = _dcuav("plan", *args)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and names in lines[0], out.stderr


@pytest.mark.parametrize("terminal_weight", [None, 0.3])
def test_the_newton_coordination_step_solves_the_linearised_kkt_system(terminal_weight):
    # The step the two levels compute together (stage condensation, banded upper level, back
    # substitution) must satisfy J d = -r for the Jacobian J of the whole KKT residual map.
    # J d is taken by central differences of the residual along d, at a generic point (random
    # states, controls and multipliers, so no structural zero hides an assembly error, and
    # nothing in the band storage may be dropped).
    from dcuav.uav.planner import _NewtonSolver, _Problem

    rng = np.random.default_rng(3)
    prob = _Problem(
        np.r_[CASE1[0], np.zeros(9)], np.r_[CASE1[1], np.zeros(9)], 6, 0.8, P,
        cu=0.7, cT=terminal_weight,
    )  # fmt: skip
    solver = _NewtonSolver(prob)
    X, U = prob.straight_line()
    X = X + rng.normal(size=X.shape) * 0.2
    X[0], U = prob.x0, U + rng.normal(size=U.shape) * 1e-2
    if not prob.soft:
        X[-1] = prob.goal
    Lam = rng.normal(size=(prob.steps, 12))
    dX, dU, dLam = solver.step(solver.residual(X, U, Lam))

    def r(t):
        D, ru, rx, rN, *_ = solver.residual(X + t * dX, U + t * dU, Lam + t * dLam)
        return np.concatenate([D.ravel(), ru.ravel(), rx.ravel(), [] if rN is None else rN])

    h = 1e-6
    jd = (r(h) - r(-h)) / (2 * h)
    # Central differences: truncation ~h^2 |r'''|, round-off ~eps |r| / h: both far below
    # 1e-6 of the residual's size here.
    assert np.max(np.abs(jd + r(0.0))) <= 1e-6 * np.max(np.abs(r(0.0)))


def test_stage_solve_pivots_and_reports_singular_systems():
    # The per-stage 4 x 4 solve of the compiled lower level against LAPACK (numpy): random
    # systems, systems whose leading entry is zero (only partial pivoting solves them), and a
    # singular one, which must be reported, not divided through. Tolerance: a backward-stable
    # LU on well-conditioned 4 x 4 systems agrees with LAPACK to ~1e-14 relative.
    from dcuav.uav.planner_kernel import _solve4

    rng = np.random.default_rng(11)
    for i in range(50):
        R = rng.normal(size=(4, 4)) + 4 * np.eye(4)
        if i % 2:
            R[0, 0] = 0.0
            R[[0, 3]] = R[[3, 0]] if i % 4 == 1 else R[[0, 3]]
        rhs = rng.normal(size=(4, 25))
        out = rhs.copy()
        assert _solve4(R, out)
        expected = np.linalg.solve(R, rhs)
        assert np.max(np.abs(out - expected)) <= 1e-12 * max(1.0, np.max(np.abs(expected)))
    singular = np.ones((4, 4))
    assert not _solve4(singular, np.ones((4, 3)))


def test_every_kernel_is_compiled_for_one_signature_only():
    # Inputs of every kind (read-only, non-contiguous, integer, single states, batches, soft and
    # hard terminals) must reach the compiled kernels as one type each: a second signature
    # would mean a ~seconds compilation in the middle of some caller's run.
    from dcuav.common.domain import model, model_kernel
    from dcuav.uav import planner_kernel

    p = PARAM_SETS["paper"]
    x = np.zeros((3, 12))
    x.setflags(write=False)
    u = np.tile([5, 0, 0, 0], (3, 1))  # integers
    model.dynamics(x, u, p)
    model.dynamics(x[0], u[0].astype(float), p)
    model.jacobians(np.zeros((12, 3)).T, u, p)  # non-contiguous
    model.discrete_derivatives(x, u, x, 0.5, p)
    model.euler_step(x[:, :], u, 1, p)
    start = np.array([5.0, 7.0, 2.0])
    start.setflags(write=False)
    plan(start, (10, 33, 45), steps=3)
    plan(list(start) + [0] * 9, np.array([1, 2, 3]), steps=3, terminal="soft")
    plan(start, (10, 33, 45), steps=3, coordinator=GradientCoordinator(max_iter=5))
    kernels = [model_kernel.batch_terms, planner_kernel.kkt_residual, planner_kernel.newton_step]
    for kernel in kernels:
        assert len(kernel.signatures) == 1, (kernel.__name__, kernel.signatures)


@pytest.mark.parametrize("n, kl, ku", [(1, 0, 0), (7, 2, 1), (60, 5, 5), (228, 17, 17)])
def test_band_solve_matches_a_dense_solve(n, kl, ku):
    # The compiled banded elimination against numpy's dense LAPACK solve of the same matrix,
    # with zero diagonals that only row pivoting gets past. Tolerance: both are backward
    # stable, so each is within ~cond(A) eps of the exact solution; 100 cond(A) eps bounds
    # their difference with room for the growth factor of partial pivoting.
    from dcuav.uav.planner_kernel import band_solve

    rng = np.random.default_rng(n)
    for trial in range(5):
        dense = np.zeros((n, n))
        for i in range(n):
            lo, hi = max(0, i - kl), min(n, i + ku + 1)
            dense[i, lo:hi] = rng.normal(size=hi - lo)
        dense += 3 * np.eye(n) * (trial % 2)  # every other matrix without a dominant diagonal
        if trial == 4 and n > 1:
            dense[0, 0] = dense[1, 1] = 0.0
        ab = np.zeros((2 * kl + ku + 1, n), order="F")
        for i in range(n):
            for j in range(max(0, i - kl), min(n, i + ku + 1)):
                ab[kl + ku + i - j, j] = dense[i, j]
        b = rng.normal(size=n)
        x = b.copy()
        assert band_solve(ab, x, kl, ku)
        expected = np.linalg.solve(dense, b)
        scale = np.linalg.cond(dense) * np.finfo(float).eps * 100
        assert np.max(np.abs(x - expected)) <= scale * max(1.0, np.max(np.abs(expected)))


def test_band_solve_reports_a_singular_matrix():
    from dcuav.uav.planner_kernel import band_solve

    ab = np.zeros((4, 5), order="F")  # kl = ku = 1: the diagonal is row kl + ku = 2
    ab[2, :] = 1.0
    ab[2, 2] = 0.0  # A = diag(1, 1, 0, 1, 1)
    assert not band_solve(ab, np.ones(5), 1, 1)
