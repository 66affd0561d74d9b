"""The DC planner's own behaviour: closed-form cases, the minimax variant, the coordinators,
bad input and the `dcuav plan` command. (Agreement with IPOPT on Case 1 and the random set is
in test_planner_reference.py.)"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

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
    with pytest.raises(ValueError, match="yaw_regularisation_above"):
        NewtonCoordinator(yaw_regularisation_above=-1e-3)
    with pytest.raises(ValueError, match="safety"):
        GradientCoordinator(safety=1.5)


def test_plain_newton_steps_near_the_solution_reach_the_same_optimum_sooner():
    # N = 200, dt = 0.05 s: with the yaw proximal term on down to the solution and the first
    # full step judged by the KKT merit alone, the residual zig-zagged (seed 0: 14 iterations,
    # seed 3: 16); plain Newton steps below 1e-3 and the first step judged by the defects
    # take 9 for either. The same KKT point (the stopping test is unchanged).
    from dcuav.uav.reference import random_pair

    before = NewtonCoordinator(yaw_regularisation_above=0.0, first_step_by_defects=False)
    for seed in (0, 3):
        start, goal = random_pair(seed, 10.0)
        new = plan(start, goal, steps=200, dt=0.05)
        old = plan(start, goal, steps=200, dt=0.05, coordinator=before)
        assert new.converged and old.converged
        assert new.iterations <= 9 < old.iterations, (new.iterations, old.iterations)
        assert abs(new.J1 - old.J1) <= 1e-9 * old.J1
        assert np.max(np.abs(new.controls - old.controls)) <= 1e-6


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


def _dcuav(*args: str, env=None, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "dcuav.common.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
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


# The --json object's keys: other tools read them (extend this list, never rename one).
PLAN_JSON_KEYS = {
    "states", "controls", "rotor_speeds", "cost", "converged", "stop_reason", "iterations",
    "solve_time_s", "residuals", "params", "params_name", "steps", "dt_s", "coordinator",
    "terminal", "weights", "residual_history", "lambda_history", "layout", "kernels_load_s",
}  # fmt: skip


def test_plan_command_json_keeps_every_field_name():
    out = _dcuav("plan", "--start", "5,7,2", "--goal", "10,33,45", "--json", "--steps", "4")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert set(doc) == PLAN_JSON_KEYS
    assert doc["layout"]["rotor_speeds"] == ["w1_radps", "w2_radps", "w3_radps", "w4_radps"]


def test_plan_command_prints_a_readable_table():
    from dcuav.common.cli.plan import TABLE_WIDTH
    from dcuav.common.domain.model import CONTROL_NAMES, ROTOR_NAMES, STATE_NAMES

    # Case 1; one far from the origin (wide numbers, and it does not converge in 80
    # iterations: exit 1; with 12 steps it converges since the plain Newton steps near the
    # solution); a soft terminal.
    cases = [
        (0, "--start", "5,7,2", "--goal", "10,33,45", "--steps", "5", "--dt", "2"),
        (1, "--start=-950,-7,2", "--goal", "990,-330,450", "--steps", "11"),
        (0, "--start", "0,0,0", "--goal", "3,4,5", "--terminal", "soft"),
    ]
    for code, *args in cases:
        out = _dcuav("plan", *args)
        assert out.returncode == code, out.stderr
        lines = out.stdout.splitlines()
        assert max(map(len, lines)) <= TABLE_WIDTH, max(lines, key=len)
        # Every column is named with its unit: the layout's names (x_m, vx_mps, u1_N, ...).
        headers = [line.split() for line in lines if line.split()[:2] == ["k", "t_s"]]
        assert [h[2:] for h in headers] == [list(STATE_NAMES[:9]), [*CONTROL_NAMES, *ROTOR_NAMES]]
        assert all(name.rsplit("_", 1)[-1] in {"s", "m", "mps", "rad", "N", "Nm", "radps"}
                   for h in headers for name in h[1:])  # fmt: skip
        assert "J1 =" in out.stdout and "converged (converged)" not in out.stdout
        outcome = "converged in" if code == 0 else "NOT converged (max_iterations) after"
        assert outcome in out.stdout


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
    kernels = [model_kernel.batch_terms, planner_kernel.kkt_blocks, planner_kernel.newton_step]
    for kernel in kernels:
        assert len(kernel.signatures) == 1, (kernel.__name__, kernel.signatures)
        # ... and that one is the signature `load_kernels` compiles ahead of use.
        assert kernel.signatures[0] == planner_kernel.SIGNATURES[kernel.__name__]


@pytest.mark.slow
def test_the_first_plan_says_that_it_compiles_the_kernels(tmp_path):
    # A cold cache of its own (NUMBA_CACHE_DIR): the first `dcuav plan` compiles every
    # kernel and says so on stderr from the start, kernel by kernel; the second loads them
    # from the cache and says nothing.
    from dcuav.uav.planner_kernel import FIRST_USE, SIGNATURES

    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    args = ["plan", "--start", "5,7,2", "--goal", "10,33,45", "--json"]
    first = _dcuav(*args, env=env, timeout=600)
    assert first.returncode == 0, first.stderr
    lines = first.stderr.splitlines()
    assert lines[0] == FIRST_USE, first.stderr
    for name in SIGNATURES:
        assert [line for line in lines if f"({name}" in line and line.endswith(" s")], lines
    assert lines[-1].startswith("dcuav: kernels ready in"), lines
    assert json.loads(first.stdout)["converged"] is True
    second = _dcuav(*args, env=env)
    assert second.returncode == 0 and second.stderr == ""
    assert json.loads(second.stdout)["states"] == json.loads(first.stdout)["states"]


_LOAD = """
import sys
from dcuav.uav import planner_kernel as k
if sys.argv[1] == "broken":  # a helper that fails at once: this process must compile instead
    import subprocess
    k._start_helper = lambda: subprocess.Popen(
        [sys.executable, "-c", "import sys; sys.exit('the helper broke (a test)')"],
        stderr=subprocess.PIPE, text=True)
k.load_kernels(helper=True)
"""


@pytest.mark.slow
def test_the_newton_kernel_compiles_in_a_helper_process_or_here(tmp_path):
    cache = tmp_path / "numba"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}

    def load(how: str) -> list[str]:
        out = subprocess.run([sys.executable, "-c", _LOAD, how], env=env, capture_output=True,
                             text=True, timeout=600)  # fmt: skip
        assert out.returncode == 0, out.stderr
        return out.stderr.splitlines()

    lines = load("helper")
    assert any(line.startswith("dcuav:   the Newton step (newton_step, in a helper process): ")
               for line in lines), lines  # fmt: skip
    assert not any("(newton_step):" in line for line in lines), lines  # not compiled here too
    assert load("helper") == []  # all cached, by both processes
    # Without the residual's and the Newton step's entries (the rest stays cached), and a
    # helper that fails: this process compiles the Newton step itself, and says so.
    for name in ("kkt_blocks", "newton_step"):
        for index in cache.rglob(f"planner_kernel.{name}-*.nbi"):
            index.unlink()
    lines = load("broken")
    assert "dcuav:   the helper process failed (the helper broke (a test)): compiling here" in lines
    assert any(line.startswith("dcuav:   the Newton step (newton_step): ") for line in lines)


_STALE_PROBE = """
import numpy as np
from dcuav.common.domain.model import PARAM_SETS, dynamics, model_constants
from dcuav.uav.planner_kernel import kkt_residual
p = PARAM_SETS["paper"]
X, U = np.zeros((3, 12)), np.tile([p.hover_thrust_N, 0.0, 0.0, 0.0], (2, 1))
D = kkt_residual(X, U, np.zeros((2, 12)), np.zeros(12), 0.5, model_constants(p), 1.0, 0.0, False)[0]
print(dynamics(X[0], U[0], p)[5], D[0, 5])
"""


@pytest.mark.slow
def test_a_change_of_the_model_kernel_alone_reaches_the_planner(tmp_path):
    # A copy of the package with a cache of its own; then its model_kernel.py alone changes
    # (gravity doubled in vz_dot): the planner's residual must follow the model, not keep the
    # machine code cached from the old file (what numba did when a planner kernel called the
    # model's `stage_terms`: the defect stayed 0 while the model said -9.8 m/s^2).
    import shutil

    root = Path(__file__).resolve().parent.parent
    pkg = tmp_path / "site" / "dcuav"
    ignore = shutil.ignore_patterns("__pycache__", "*.rrd")
    pkg.mkdir(parents=True)
    shutil.copy(root / "__init__.py", pkg)
    for part in ("common", "uav", "gcu", "scenarios"):
        shutil.copytree(root / part, pkg / part, ignore=ignore)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba"),
           "PYTHONPATH": str(tmp_path / "site")}  # fmt: skip

    def probe() -> list[float]:
        out = subprocess.run([sys.executable, "-c", _STALE_PROBE], env=env, cwd=tmp_path,
                             capture_output=True, text=True, timeout=600)  # fmt: skip
        assert out.returncode == 0, out.stderr
        return [float(v) for v in out.stdout.split()]

    assert probe() == [0.0, 0.0]  # hover: no vertical acceleration, no defect
    kernel = pkg / "common" / "domain" / "model_kernel.py"
    source = kernel.read_text()
    assert source.count("xd[5] = u1m * cc - g\n") == 1
    kernel.write_text(source.replace("xd[5] = u1m * cc - g\n", "xd[5] = u1m * cc - 2.0 * g\n"))
    vz_dot, defect = probe()
    assert vz_dot == pytest.approx(-P.g) and defect == pytest.approx(0.5 * -P.g)


def test_the_helper_compiles_only_when_a_cpu_is_idle():
    from dcuav.uav.planner_kernel import helper_wanted

    assert helper_wanted(cpus=2, load=0.2) and helper_wanted(cpus=8, load=5.0)
    assert not helper_wanted(cpus=2, load=5.0)  # these two cores, busy: it only slowed down
    assert not helper_wanted(cpus=1, load=0.0)
    assert isinstance(helper_wanted(), bool)


def _foreign_calls(module) -> list[str]:
    """The compiled functions of `module` that call a compiled function of another module."""
    from numba.core.registry import CPUDispatcher

    found = []
    for name, obj in vars(module).items():
        if isinstance(obj, CPUDispatcher) and obj.py_func.__module__ == module.__name__:
            for ref in obj.py_func.__code__.co_names:
                callee = obj.py_func.__globals__.get(ref)
                home = getattr(getattr(callee, "py_func", None), "__module__", module.__name__)
                if isinstance(callee, CPUDispatcher) and home != module.__name__:
                    found.append(f"{name} -> {home}.{ref}")
    return found


def test_no_kernel_carries_another_files_code():
    # numba checks a cached function against its own file only: a kernel that called a kernel
    # of another file would keep that file's old machine code after it changed (stale cache).
    import types

    from dcuav.common.domain import model_kernel
    from dcuav.uav import planner_kernel

    assert _foreign_calls(planner_kernel) == [] and _foreign_calls(model_kernel) == []
    # The check itself: a kernel calling the model's compiled stage is found.
    fake = types.ModuleType("fake_kernels")
    exec(
        "from numba import njit\n"
        "from dcuav.common.domain.model_kernel import stage_terms\n"
        "@njit\n"
        "def stage(x):\n"
        "    return stage_terms(x)\n",
        vars(fake),
    )
    assert _foreign_calls(fake) == ["stage -> dcuav.common.domain.model_kernel.stage_terms"]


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


def _riccati_system(rng, N, soft, qlo=6):
    """A random system of `riccati_solve`'s form (its docstring), assembled densely here from
    the equations, independently of the band storage of `condense`: (blocks, dense M, b, and
    the index maps of dlam_j and dx_j in the dense unknown vector)."""
    nx = 12
    Ah = np.eye(nx) + 0.3 * rng.normal(size=(N, nx, nx)) * (rng.uniform(size=(N, nx, nx)) < 0.4)
    Bm = rng.normal(size=(N, nx, 4)) * (rng.uniform(size=(N, nx, 1)) < 0.5)
    P = Bm @ Bm.transpose(0, 2, 1)  # B R^-1 B^T: symmetric, positive semidefinite, rank 4
    G = rng.normal(size=(N, nx - qlo, nx - qlo))
    Qs = 0.5 * (G + G.transpose(0, 2, 1)) + 3 * np.eye(nx - qlo)  # symmetric, indefinite
    rd, rc, rN = rng.normal(size=(N, nx)), rng.normal(size=(N, nx)), rng.normal(size=nx)
    cT = 0.4
    nxv = N if soft else N - 1

    def lam(j):
        return slice(nx * (j - 1), nx * j)

    def dx(j):
        return slice(nx * (N + j - 1), nx * (N + j))

    n = nx * (N + nxv)
    M, b, row = np.zeros((n, n)), np.zeros(n), 0
    E = np.zeros((nx, nx - qlo))
    E[qlo:] = np.eye(nx - qlo)
    for k in range(N):
        rows = slice(row, row + nx)  # defect_k
        row += nx
        if k > 0:
            M[rows, dx(k)] += Ah[k]
        M[rows, lam(k + 1)] -= P[k]
        if k + 1 < N or soft:
            M[rows, dx(k + 1)] -= np.eye(nx)
        b[rows] = rd[k]
        if k > 0:
            rows = slice(row, row + nx)  # costate_k
            row += nx
            M[rows, lam(k)] -= np.eye(nx)
            M[rows, dx(k)] += E @ Qs[k] @ E.T
            M[rows, lam(k + 1)] += Ah[k].T
            b[rows] = rc[k]
    if soft:
        rows = slice(row, row + nx)
        M[rows, lam(N)] -= np.eye(nx)
        M[rows, dx(N)] += cT * np.eye(nx)
        b[rows] = -rN
        row += nx
    assert row == n
    return (Ah, Qs, P, rd, rc, rN, cT, soft, qlo), M, b, lam, dx


@pytest.mark.parametrize("soft", [False, True])
@pytest.mark.parametrize("N", [3, 8, 40])  # N >= 3: P_k has rank 4, W_N full rank
def test_riccati_solve_matches_a_dense_solve(N, soft):
    # The block recursion of the upper level against numpy's dense LAPACK solve of the same
    # block-tridiagonal system. Tolerance: LAPACK's partial pivoting is backward stable; the
    # recursion pivots within blocks only, so its error is bounded by cond(M) eps times the
    # growth of its W_k, not by cond(M) eps alone. On random systems like these (N up to 100,
    # cond 1e2-1e7) the measured error was at most 30 cond(M) eps; 1e3 cond(M) eps leaves a
    # margin of 30. On the planner's own systems it loses more (cond up to 1e10, digits lost
    # to cancellation in W_k): `newton_step` checks every step's residual and falls back.
    from dcuav.uav.planner_kernel import riccati_residual, riccati_solve

    rng = np.random.default_rng(100 * N + soft)
    for _ in range(3):
        blocks, M, b, lam, dx = _riccati_system(rng, N, soft)
        dLam, dX, ok = riccati_solve(*blocks)
        assert ok
        x = np.zeros_like(b)
        for j in range(1, N + 1):
            x[lam(j)] = dLam[j - 1]
            if j < N or soft:
                x[dx(j)] = dX[j]
        if not soft:
            assert np.all(dX[N] == 0.0)
        assert np.all(dX[0] == 0.0)
        expected = np.linalg.solve(M, b)
        bound = 1e3 * np.linalg.cond(M) * np.finfo(float).eps
        assert np.max(np.abs(x - expected)) <= bound * np.max(np.abs(expected))
        # The a-posteriori check computes the same residual as the dense matrix.
        worst, scale = riccati_residual(*blocks, dLam, dX)
        assert scale == np.max(np.abs(b))
        assert abs(worst - np.max(np.abs(M @ x - b))) <= 1e-12 * np.max(np.abs(M)) * np.max(
            np.abs(x)
        )


def test_iterative_refinement_reuses_the_factors_for_a_second_right_hand_side():
    # `newton_step` corrects a Riccati step that fails its check by solving for its residual
    # with the same factors (`riccati_factor`, `riccati_apply`): the corrections must solve the
    # same system, and `riccati_defects` must be the dense residual, block by block.
    from dcuav.uav.planner_kernel import riccati_apply, riccati_defects, riccati_factor

    rng = np.random.default_rng(11)
    for soft in (False, True):
        N = 8
        blocks, M, b, lam, dx = _riccati_system(rng, N, soft)
        Ah, Qs, P, rd, rc, rN, cT, soft, qlo = blocks
        W, Z, zpiv, Mt, tpiv, ok = riccati_factor(Ah, Qs, P, cT, soft, qlo)
        assert ok
        # A second right-hand side of the same system, through the same factors.
        rd2, rc2, rN2 = rng.normal(size=rd.shape), rng.normal(size=rc.shape), rng.normal(size=12)
        rc2[0] = 0.0  # row 0 unused
        dLam, dX, ok = riccati_apply(Ah, Qs, W, Z, zpiv, Mt, tpiv, rd2, rc2, rN2, cT, soft, qlo)
        blocks2 = (Ah, Qs, P, rd2, rc2, rN2, cT, soft, qlo)
        Rd, Rc, RN, worst, scale = riccati_defects(*blocks2, dLam, dX)
        assert ok and worst <= 1e3 * np.linalg.cond(M) * np.finfo(float).eps * scale
        # The defects are left minus right-hand side: one refinement step from a perturbed
        # solution recovers it to the same accuracy.
        bad_lam, bad_x = dLam + 1e-3, dX.copy()
        bad_x[1 : N if not soft else N + 1] += 1e-3
        Rd, Rc, RN, worst_bad, _ = riccati_defects(*blocks2, bad_lam, bad_x)
        assert worst_bad > 1e-6 * scale
        eLam, eX, ok = riccati_apply(Ah, Qs, W, Z, zpiv, Mt, tpiv, -Rd, -Rc, RN, cT, soft, qlo)
        fixed_lam, fixed_x = bad_lam + eLam, bad_x + eX
        assert riccati_defects(*blocks2, fixed_lam, fixed_x)[3] <= 10 * max(worst, 1e-15 * scale)


def test_riccati_solve_reports_a_singular_terminal_block():
    # P = 0 everywhere: nothing reaches x_N, W_N = 0, the hard terminal block is singular.
    from dcuav.uav.planner_kernel import riccati_solve

    blocks, *_ = _riccati_system(np.random.default_rng(5), 4, False)
    Ah, Qs, P, rd, rc, rN, cT, soft, qlo = blocks
    assert not riccati_solve(Ah, Qs, np.zeros_like(P), rd, rc, rN, cT, soft, qlo)[2]
