"""Decomposition-coordination (DC) trajectory planner (SPEC sections 2-3).

The problem: forward-Euler dynamics p_{k+1} = f(p_k, u_k) over N stages, p_0 = start, and
either the hard terminal constraint p_N = p_d (the paper's; then E = w1 J1) or a soft
terminal (minimax E = max(w1 J1, w2 J2)). J1 = 1/2 sum ||u_k||^2, J2 = 1/2 ||p_N - p_d||^2.

How the paper's structure maps onto the code. The coordination variables are the paper's
(z_k, beta_k): z_k is the predicted output state of stage k (the state p_{k+1} it hands to
stage k+1) and beta_{k+1} = -mu_k is the price of that coupling. With them fixed, the N stage
sub-problems are independent: stage k owns its control u_k (and, in the paper's gradient
form, its own copies p_k, mu_k). The two coordinators differ in how the levels are solved:

* ``NewtonCoordinator`` (the default). Lower level: every stage takes a Newton step on its
  own stationarity condition dL/du_k = 0 for the current coordination values (a 4 x 4 solve
  per stage) and condenses its local Newton system into its sensitivity to the coordination
  variables; the stages are independent and run in one compiled loop (`dcuav.uav.planner_kernel`,
  numba: at N = 10 numpy's per-call overhead was most of the time). Upper level: one Newton
  step on the coordination conditions (state coupling p_{k+1} = f(p_k, u_k), costate
  coupling beta_k = -A_k^T mu_k and the terminal condition), whose Jacobian is
  block-tridiagonal in (z, beta): solved by a forward Riccati recursion over the stages
  (`riccati_solve`), whose residual is checked (an inexact Newton step with forcing term
  min(`FORCING_MAX`, ||r||)), and, when the check fails, in band storage by Gaussian
  elimination with partial pivoting (LAPACK's banded algorithm, compiled with the stages);
  then each stage back-substitutes its own control update.
  A backtracking line search on the squared KKT residual (the first full step also accepted
  when it reduces the dynamics defects) makes it converge from the straight-line guess; near
  the solution plain, full Newton steps give quadratic convergence (the yaw proximal term of
  `NewtonCoordinator` is dropped below a residual of 1e-3). The fixed
  point is the KKT point of the whole problem, so it is the optimum an independent solver
  finds (tests compare with CasADi + IPOPT).
* ``GradientCoordinator``: the paper's gradient flows (eqs. 36-43) with the adaptive
  coefficient lambda bounded by the Lyapunov condition 0 < lambda < |B/A|. B needs the unknown
  solution; it is estimated from the change of the coordination-gradient energy observed over
  the previous step (see `GradientCoordinator`). Kept to reproduce the paper; it is slow.

Split of the objective across stages: stage k carries w1/2 ||u_k||^2 (they sum to w1 J1; the
paper's E_k / N with E_k = N w1/2 ||u_k||^2) and, for the soft terminal, the last stage also
carries the terminal term. The soft minimax is solved as min a w1 J1 + (1 - a) w2 J2 with the
scalar a in (0, 1) found by bracketing so that w1 J1 = w2 J2 (the minimax point of two
objectives lies where they are equal on the Pareto front).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dcuav.common.domain.model import (
    ANG,
    DPSI,
    NX,
    PSI,
    VZ,
    Params,
    discrete_derivatives,
    euler_step,
    get_params,
    model_constants,
    rotor_speeds,
    rotor_speeds_squared,
)
from dcuav.uav.planner_kernel import kkt_residual, load_kernels, newton_step, stderr_line

TERMINAL_MODES = ("hard", "soft")


@dataclass(frozen=True)
class PlanResult:
    """The outcome of one planning problem.

    states: (N+1, 12) array, p_0 .. p_N; controls: (N, 4) array, u_0 .. u_{N-1};
    rotor_speeds: (N, 4) array in rad/s, signed (NaN where a command is infeasible).
    residuals (max-abs): ``dynamics`` p_{k+1} - f(p_k, u_k) for k < N-1; ``terminal``
    f(p_{N-1}, u_{N-1}) - p_d (hard) or the last stage's defect (soft); ``coupling`` the
    coordination conditions (costate coupling between stages); ``stationarity`` the stage
    conditions dL/du_k.
    """

    states: np.ndarray
    controls: np.ndarray
    rotor_speeds: np.ndarray
    J1: float
    J2: float
    E: float
    converged: bool
    stop_reason: str
    iterations: int
    residuals: dict[str, float]
    residual_history: np.ndarray  # (iterations + 1,) max-abs KKT residual per step
    lambda_history: np.ndarray  # (iterations,) coordination step length per step
    solve_time_s: float
    dt: float
    params: Params
    coordinator: str
    terminal: str
    goal: np.ndarray = field(repr=False)
    weights: tuple[float, float] = (0.5, 0.5)
    multipliers: np.ndarray | None = field(default=None, repr=False)  # (N, 12) mu_k
    # Where the iteration started: "straight_line" (cold), "warm" (a `WarmStart`),
    # "straight_line_by_residual" (a warm start was given, but the straight line had the
    # smaller KKT residual), or "warm_then_straight_line" (the warm solve did not converge;
    # iterations, histories and time count both solves, the result is the cold one's).
    initial_guess: str = "straight_line"

    @property
    def steps(self) -> int:
        return len(self.controls)

    @property
    def rotors_feasible(self) -> bool:
        return bool(np.all(np.isfinite(self.rotor_speeds)))

    def times_s(self, t0_s: float = 0.0) -> np.ndarray:
        """(N+1,) simulated times of the states."""
        return t0_s + self.dt * np.arange(self.steps + 1)


@dataclass(frozen=True)
class WarmStart:
    """An initial guess for `plan` instead of the straight line: replanning starts from the
    previous plan (`WarmStart.shifted`) rather than from scratch.

    states: (N+1, 12), controls: (N, 4), multipliers: (N, 12) mu_k or None (then the hover
    multipliers of the straight-line start). `plan` overwrites states[0] with its start and,
    for the hard terminal, states[N] with its goal, so a guess for a neighbouring problem is
    accepted as it is. With `compare` (the default of `moved`), `plan` starts from it only
    when its KKT residual is smaller than the straight line's (a guess moved to far-away end
    points can be worse than the straight line: on the agents' replans in avoidance scenes, 46 %
    of the moved guesses took more iterations than the straight line, 17 % fewer); a shifted
    guess, whose residual is large where its rest is joined to the padding, is used as it is
    (it never took more iterations there). `plan` solves again from the straight line if the
    warm solve does not converge. The
    guess changes where the Newton iteration starts, not what it solves: it stops on the same
    KKT test (`NewtonCoordinator.tol`). source: a label for reports.
    """

    states: np.ndarray
    controls: np.ndarray
    multipliers: np.ndarray | None = None
    source: str = "given"
    compare: bool = False  # start from it only if its KKT residual is below the straight line's

    def __post_init__(self) -> None:
        X = np.asarray(self.states, dtype=float)
        U = np.asarray(self.controls, dtype=float)
        n = U.shape[0] if U.ndim == 2 else -1
        if U.ndim != 2 or U.shape[1] != 4 or n < 1:
            raise ValueError(f"WarmStart.controls must be (N, 4), got shape {U.shape}")
        if X.shape != (n + 1, NX):
            raise ValueError(f"WarmStart.states must be ({n + 1}, {NX}), got shape {X.shape}")
        arrays = [X, U]
        if self.multipliers is not None:
            L = np.asarray(self.multipliers, dtype=float)
            if L.shape != (n, NX):
                raise ValueError(
                    f"WarmStart.multipliers must be ({n}, {NX}) or None, got shape {L.shape}"
                )
            arrays.append(L)
        if not all(np.all(np.isfinite(a)) for a in arrays):
            raise ValueError("WarmStart: states, controls and multipliers must be finite")

    @property
    def steps(self) -> int:
        return len(self.controls)

    @classmethod
    def of(cls, result: PlanResult, source: str = "plan") -> WarmStart:
        """The plan itself (its states, controls and multipliers) as a guess."""
        return cls(result.states, result.controls, result.multipliers, source)

    @classmethod
    def shifted(cls, result: PlanResult, index: int, source: str = "shifted") -> WarmStart:
        """A replan from state `index` of `result` (its time index_k dt later) to the same goal
        with the same N: the rest of the plan, states index..N, then `index` steps at rest at
        its end (hover thrust, which the Euler dynamics keep exactly, and the hover
        multipliers). The rest of a converged plan is feasible and optimal for its own shorter
        horizon (`tests/test_planner.py`: the tail of an optimal plan is optimal), so the
        guess satisfies the dynamics and starts near the new optimum."""
        N = result.steps
        if not (isinstance(index, int | np.integer) and 0 <= index <= N):
            raise ValueError(f"index must be an integer in 0..{N}, got {index!r}")
        index = int(index)
        p = result.params
        end = np.asarray(result.states[-1], dtype=float)
        X = np.vstack([result.states[index:], np.repeat(end[None], index, axis=0)])
        hover = np.zeros((index, 4))
        hover[:, 0] = p.hover_thrust_N
        U = np.vstack([result.controls[index:], hover])
        L = None
        if result.multipliers is not None:
            tail = np.zeros((index, NX))
            tail[:, VZ] = -(p.m**2) * p.g / result.dt  # `_Problem.hover_multipliers` (cu = 1)
            L = np.vstack([result.multipliers[index:], tail])
        return cls(X, U, L, source)

    def moved(self, start, goal, source: str | None = None, *, compare: bool = True) -> WarmStart:
        """This guess for a problem with other end points: every state moved by the ramp
        (1 - s_k) (start - states[0]) + s_k (goal - states[N]), s_k = k / N (the difference of
        the two problems' straight-line guesses), controls and multipliers kept. A route the GCU
        changes (another intermediate goal from the same state, the next candidate route) is
        planned from the previous plan's shape instead of from the straight line."""
        x0 = as_state(start, "start")
        xg = as_state(goal, "goal")
        s = np.linspace(0.0, 1.0, self.steps + 1)[:, None]
        X = self.states + (1.0 - s) * (x0 - self.states[0]) + s * (xg - self.states[-1])
        return WarmStart(X, self.controls, self.multipliers, source or self.source, compare)


# ---------------------------------------------------------------------------------------------
# Coordinators (settings are frozen dataclasses, validated on construction).
@dataclass(frozen=True)
class NewtonCoordinator:
    """Newton coordination of exact stage Newton steps (the default).

    tol: stop when the max-abs KKT residual is below it. max_iter: bound on coordination
    steps. max_angle_step_rad: a step moves no Euler angle by more than this (the
    linearisation of the thrust direction is trusted that far). yaw_regularisation: the
    objective is almost flat along yaw (yaw torque costs ~1e-6 of J1 and yaw turns the thrust
    only through the tilt), which makes the KKT matrix nearly singular; a proximal term
    c * r on the yaw states, r the current max-abs KKT residual, keeps the steps there short
    and vanishes at the solution (the fixed point is unchanged, the convergence stays
    superlinear, as with Levenberg-Marquardt's mu ~ ||r||). yaw_regularisation_above: the
    proximal term is applied only while r is above it, plain Newton steps below (near the
    solution the term, small as it is, is not small against the yaw curvature: at N = 200,
    dt = 0.05 s it shortened the yaw steps and kept the residual zig-zagging between 1e-3 and
    1e-7 for 6-10 iterations, docs/benchmarks.md); once a plain step had to be shortened by
    the line search, the term is applied for the rest of the solve (without that, Case 1 at
    N = 4 cycled). nonmonotone: the line search accepts a step that decreases the squared
    KKT residual below the largest of the last `nonmonotone` values
    (Grippo-Lampariello-Lucidi). first_step_by_defects: the first iteration also accepts the
    full Newton step (step length 1: the angle bound did not shorten it) when it decreases
    the dynamics defects (squared 2-norm), as a filter line search accepts a step that
    reduces the infeasibility (FATROP and IPOPT take that first step): from the straight
    line with the hover multipliers the stage conditions hold exactly, and the first step
    trades a larger stationarity residual for near-feasibility, which the KKT merit alone
    rejects. min_step: smallest step tried.
    """

    tol: float = 1e-10  # max-abs KKT residual, unscaled: at least as strict as IPOPT at 1e-10
    max_iter: int = 80
    max_angle_step_rad: float = 0.5
    yaw_regularisation: float = 0.1
    yaw_regularisation_above: float = 1e-3
    # 8, not 4: on 40 random pairs at N = 200, dt = 0.05 s, 464 Newton iterations in all
    # instead of 624 (median 11 instead of 12, the longest 30 instead of 55); at N = 10, dt = 1 s
    # 329 instead of 367 (2 of 40 pairs changed); at N = 20, 50 and N = 10, dt = 0.2 s the same.
    nonmonotone: int = 8
    first_step_by_defects: bool = True
    min_step: float = 1e-6
    name: str = "newton"

    def __post_init__(self) -> None:
        _check_positive(self, "tol", "max_iter", "max_angle_step_rad", "nonmonotone")
        _check_positive(self, "min_step")
        if not (np.isfinite(self.yaw_regularisation) and self.yaw_regularisation >= 0):
            raise ValueError(f"yaw_regularisation must be >= 0, got {self.yaw_regularisation}")
        above = self.yaw_regularisation_above
        if not (np.isfinite(above) and above >= 0):
            raise ValueError(f"yaw_regularisation_above must be >= 0, got {above}")


@dataclass(frozen=True)
class GradientCoordinator:
    """The paper's gradient coordination (eqs. 36-43) with its adaptive coefficient.

    Each iteration runs `inner_steps` gradient steps of every stage sub-problem (batched:
    p_k, u_k descend, mu_k ascends with steps lam_p, lam_u, lam_mu), then one upper-level step
    z <- z - lam grad_z L, beta <- beta + lam grad_beta L. lam adapts: with
    Phi = 1/2 sum(||S_k||^2 + ||R_k||^2) the coordination-gradient energy (S, R the
    upper-level gradients, A = Phi), the observed change of Phi over the last step gives
    B_hat = (dPhi - A lam^2) / lam, and the next lam = safety * |B_hat / A|, which keeps
    0 < lam < |B/A| (the Lyapunov condition) whenever B_hat is exact.
    """

    tol: float = 1e-8
    max_iter: int = 20_000
    inner_steps: int = 1
    lam_p: float = 1e-4  # on Case 1, 1e-3 drifts away and 1e-2 diverges (residual -> inf)
    lam_u: float = 1e-6  # torques act through 1/Ix = 500: larger steps diverge
    lam_mu: float = 1e-4
    lam0: float = 1e-2
    lam_max: float = 1.0
    safety: float = 0.5
    name: str = "gradient"

    def __post_init__(self) -> None:
        _check_positive(self, "tol", "max_iter", "inner_steps", "lam_p", "lam_u", "lam_mu")
        _check_positive(self, "lam0", "lam_max", "safety")
        if self.safety >= 1:
            raise ValueError(f"safety must be < 1 (lam < |B/A|), got {self.safety}")


COORDINATORS = {"newton": NewtonCoordinator, "gradient": GradientCoordinator}


def _check_positive(obj, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{type(obj).__name__}.{name} must be > 0, got {value!r}")


def get_coordinator(coordinator=None):
    """Resolve None (default), a name or a coordinator settings object."""
    if coordinator is None:
        return NewtonCoordinator()
    if isinstance(coordinator, str):
        try:
            return COORDINATORS[coordinator]()
        except KeyError:
            known = ", ".join(sorted(COORDINATORS))
            raise ValueError(f"unknown coordinator {coordinator!r} (known: {known})") from None
    if isinstance(coordinator, NewtonCoordinator | GradientCoordinator):
        return coordinator
    raise ValueError(f"coordinator must be a name or settings object, got {coordinator!r}")


def as_state(value, name: str) -> np.ndarray:
    """A 3-vector (position at rest) or a 12-vector (full state) -> (12,) state."""
    try:
        arr = np.array(value, dtype=float).reshape(-1)  # a copy: writable, the kernels' type
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a vector of 3 or 12 numbers, got {value!r}") from None
    if arr.size not in (3, NX):
        raise ValueError(f"{name} must have 3 or 12 components, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    if arr.size == 3:
        arr = np.concatenate([arr, np.zeros(NX - 3)])
    return arr


# ---------------------------------------------------------------------------------------------
@dataclass
class _Problem:
    """One discretised OCP: stage weights cu (effort) and cT (soft terminal, None = hard)."""

    x0: np.ndarray
    goal: np.ndarray
    steps: int
    dt: float
    p: Params
    cu: float = 1.0
    cT: float | None = None

    @property
    def soft(self) -> bool:
        return self.cT is not None

    def straight_line(self) -> tuple[np.ndarray, np.ndarray]:
        """Initial guess: states interpolated between start and goal, controls at hover."""
        s = np.linspace(0.0, 1.0, self.steps + 1)[:, None]
        X = self.x0 + s * (self.goal - self.x0)
        U = np.zeros((self.steps, 4))
        U[:, 0] = self.p.hover_thrust_N
        return X, U

    def hover_multipliers(self) -> np.ndarray:
        """(N, 12) multipliers that make every stage condition exact at the straight-line
        guess: at zero angles the thrust acts on vz alone, so cu u1 + (dt / m) mu_vz = 0 with
        u1 = m g, and a constant mu_vz satisfies the costate coupling (mu_z = 0). Starting
        from them instead of zeros saves about one Newton iteration."""
        Lam = np.zeros((self.steps, NX))
        Lam[:, VZ] = -self.cu * self.p.m**2 * self.p.g / self.dt
        return Lam

    def defects(self, X, U) -> np.ndarray:
        """(N, 12): f(p_k, u_k) - p_{k+1} (p_N = goal for the hard terminal)."""
        return euler_step(X[:-1], U, self.dt, self.p) - X[1:]


def _coupling_reach() -> int:
    """max(r - c) over the structural nonzeros (r, c) of Ahat = A - B R^-1 S.

    The upper-level matrix is block-tridiagonal, and its off-diagonal blocks are Ahat (and its
    transpose) beside -I, so its band half-width is 12 + this reach (at least 12 for the -I
    blocks) rather than the 23 of dense blocks: 17 for this model, which almost halves the
    banded LU's work. The pattern comes from the model's derivatives at generic (random)
    arguments, so a change of the model cannot silently fall outside the band.
    """
    from dcuav.common.domain.model import PARAM_SETS

    rng = np.random.default_rng(7)
    x, lam = rng.uniform(-1, 1, (2, 3, NX))
    u = np.array([5.0, 1e-3, -1e-3, 1e-4]) + rng.uniform(-1e-4, 1e-4, (3, 4))
    A, B, (_, S, _) = discrete_derivatives(x, u, lam, 0.7, PARAM_SETS["paper"])
    # R^-1 couples all four controls, so every row that a control moves meets every column
    # that moves a control's stationarity.
    pattern = (A != 0).any(0) | np.outer((B != 0).any(0).any(1), (S != 0).any(0).any(0))
    r, c = np.nonzero(pattern)
    return int(np.max(r - c))


_KL = NX + max(0, _coupling_reach())  # band half-width of the upper-level matrix (kl = ku)


def _hessian_block_start() -> int:
    """The first state index qlo such that Qhat = Q - S^T R^-1 S (and the yaw shift) is
    structurally zero outside the states qlo..11: the Riccati recursion applies
    (I + Qhat W)^-1 through a (12 - qlo)-square matrix (`riccati_solve`). 6 for this model
    (the attitude and the rates); from the model's derivatives at generic arguments, like
    `_coupling_reach`."""
    from dcuav.common.domain.model import PARAM_SETS

    rng = np.random.default_rng(7)
    x, lam = rng.uniform(-1, 1, (2, 3, NX))
    u = np.array([5.0, 1e-3, -1e-3, 1e-4]) + rng.uniform(-1e-4, 1e-4, (3, 4))
    _, _, (Q, S, _) = discrete_derivatives(x, u, lam, 0.7, PARAM_SETS["paper"])
    used = (Q != 0).any(0).any(0) | (Q != 0).any(0).any(1) | (S != 0).any(0).any(0)
    used[[PSI, DPSI]] = True
    return int(np.argmax(used))


_QLO = _hessian_block_start()
# The largest relative residual accepted from the Riccati recursion (`newton_step`'s forcing
# term, min(FORCING_MAX, max-abs KKT residual)).
FORCING_MAX = 1e-6


class _NewtonSolver:
    """Newton coordination: the iteration and its line search, around the compiled stage and
    band kernels of `dcuav.uav.planner_kernel`."""

    def __init__(self, prob: _Problem):
        self.prob = prob
        self.consts = model_constants(prob.p)
        self.cT = float(prob.cT) if prob.soft else 0.0
        self.banded = 0  # steps the band LU computed (the recursion's check failed)

    def residual(self, X, U, Lam):
        """The KKT residual of the whole problem and its derivatives at (X, U, Lam):
        (D, ru, rx, rN, Fx, Fu, Hxx, Hux, Huu, phi, rmax), see `kkt_residual`; rN is None for
        the hard terminal. Lam (N, 12): lam_{k+1} = mu_k."""
        prob = self.prob
        out = kkt_residual(X, U, Lam, prob.goal, prob.dt, self.consts, prob.cu, self.cT, prob.soft)
        return out if prob.soft else out[:3] + (None,) + out[4:]

    def step(self, res, yaw_shift: float = 0.0):
        """One Newton step (dX, dU, dLam) from the residual `res` at the current point, None if
        the coordination system is singular. Lower level: every stage condenses its own Newton
        system into its sensitivities; upper level: the banded system in (dlam, dx); then
        every stage back-substitutes its control update."""
        prob = self.prob
        D, ru, rx, rN, A, B, Q, S, Huu = res[:9]
        if rN is None:
            rN = np.zeros(NX)
        forcing = min(FORCING_MAX, res[10])  # inexact Newton: eta_k ~ ||r_k||, quadratic
        dX, dU, dLam, ok, banded = newton_step(
            D, ru, rx, rN, A, B, Q, S, Huu, prob.cu, self.cT, prob.soft, yaw_shift, _KL, _QLO,
            forcing,
        )  # fmt: skip
        self.banded += banded
        return (dX, dU, dLam) if ok else None

    def solve(self, X, U, Lam, settings: NewtonCoordinator, res=None):
        """Iterate from (X, U, Lam); res: their `residual` if the caller has it already."""
        if res is None:
            res = self.residual(X, U, Lam)
        phi, rmax = res[9], res[10]
        residuals, lambdas, merits = [rmax], [], [phi]
        reason = "converged" if rmax <= settings.tol else "max_iterations"
        shift_back = False
        for _ in range(settings.max_iter if reason != "converged" else 0):
            if not np.isfinite(phi):
                reason = "nonfinite"
                break
            shift = settings.yaw_regularisation * min(rmax, 1.0)
            plain = rmax <= settings.yaw_regularisation_above and not shift_back
            step = self.step(res, 0.0 if plain else shift)
            if step is None:
                reason = "singular_coordination"
                break
            dX, dU, dLam = step
            dang = np.max(np.abs(dX[:, ANG]))
            alpha = min(1.0, settings.max_angle_step_rad / dang) if dang > 0 else 1.0
            reference = max(merits[-settings.nonmonotone :])
            # The first iteration's full step is also accepted if it reduces the defects.
            defects = (
                float(np.sum(res[0] ** 2))
                if settings.first_step_by_defects and len(merits) == 1 and alpha == 1.0
                else None
            )
            rejected_nonfinite = False
            while alpha >= settings.min_step:
                Xt, Ut, Lt = X + alpha * dX, U + alpha * dU, Lam + alpha * dLam
                trial = self.residual(Xt, Ut, Lt)
                phi_t, rmax_t = trial[9], trial[10]
                if phi_t <= (1.0 - 1e-4 * alpha) * reference:
                    break
                if (
                    defects is not None
                    and alpha == 1.0
                    and np.isfinite(phi_t)
                    and float(np.sum(trial[0] ** 2)) <= (1.0 - 1e-4) * defects
                ):
                    break
                rejected_nonfinite = not np.isfinite(phi_t)
                alpha *= 0.5
            else:
                infeasible = rejected_nonfinite and np.any(
                    rotor_speeds_squared(U + 2 * alpha * dU, self.prob.p) < 0
                )
                reason = "infeasible_rotor_command" if infeasible else "line_search_failed"
                break
            if plain and alpha < 1.0:
                shift_back = True
            X, U, Lam, res = Xt, Ut, Lt, trial
            phi, rmax = phi_t, rmax_t
            residuals.append(rmax)
            lambdas.append(alpha)
            merits.append(phi)
            if rmax <= settings.tol:
                reason = "converged"
                break
        return X, U, Lam, reason, np.array(residuals), np.array(lambdas), res[:3]


# ---------------------------------------------------------------------------------------------
class _GradientSolver:
    """The paper's two-level gradient scheme, all stages updated together."""

    def __init__(self, prob: _Problem):
        if prob.soft:
            raise ValueError("the gradient coordinator implements the hard terminal only")
        self.prob = prob

    def solve(self, X, U, settings: GradientCoordinator):
        prob = self.prob
        N, dt, p = prob.steps, prob.dt, prob.p
        P = X[:-1].copy()  # stage copies p_k (p_0 stays fixed)
        Z = X[1:].copy()  # z_k, k = 0..N-1 (z_{N-1} = p_d stays fixed)
        Mu = np.zeros((N, NX))
        Beta = np.zeros((N, NX))  # beta_k, k = 1..N-1 (row 0 unused)
        lam = settings.lam0
        residuals, lambdas = [], []

        def coordination_gradients():
            Sz = -Mu[:-1] - Beta[1:]  # dL/dz_k, k = 0..N-2
            Rb = P[1:] - Z[:-1]  # dL/dbeta_k, k = 1..N-1
            return Sz, Rb

        def kkt_max():
            F, Fu, _ = discrete_derivatives(P, U, None, dt, p, 1)
            ru = prob.cu * U + (Mu[:, None, :] @ Fu)[:, 0, :]
            rp = (Mu[1:, None, :] @ F[1:])[:, 0, :] + Beta[1:]
            dmu = euler_step(P, U, dt, p) - Z
            parts = (ru, rp, dmu, *coordination_gradients())
            r = np.concatenate([part.ravel() for part in parts])
            return float(np.max(np.abs(r))) if np.all(np.isfinite(r)) else np.inf

        residuals.append(kkt_max())
        Sz, Rb = coordination_gradients()
        energy = 0.5 * (np.sum(Sz**2) + np.sum(Rb**2))
        reason = "max_iterations"
        for _ in range(settings.max_iter):
            for _ in range(settings.inner_steps):
                A_, B_, _ = discrete_derivatives(P, U, None, dt, p, 1)
                gu = prob.cu * U + (Mu[:, None, :] @ B_)[:, 0, :]
                gp = (Mu[:, None, :] @ A_)[:, 0, :] + Beta
                gmu = euler_step(P, U, dt, p) - Z
                U = U - settings.lam_u * gu
                P[1:] = P[1:] - settings.lam_p * gp[1:]
                Mu = Mu + settings.lam_mu * gmu
            Sz, Rb = coordination_gradients()
            Z[:-1] = Z[:-1] - lam * Sz
            Beta[1:] = Beta[1:] + lam * Rb
            Sz, Rb = coordination_gradients()
            new_energy = 0.5 * (np.sum(Sz**2) + np.sum(Rb**2))
            lambdas.append(lam)
            r = kkt_max()
            residuals.append(r)
            if not np.isfinite(r):
                reason = "diverged"
                break
            if r <= settings.tol:
                reason = "converged"
                break
            # Adaptive coefficient: dPhi = A lam^2 + B lam, A = Phi (see the class docstring).
            A_coef = max(energy, 1e-300)
            B_hat = (new_energy - energy - A_coef * lam**2) / lam
            lam = float(np.clip(settings.safety * abs(B_hat / A_coef), 1e-12, settings.lam_max))
            energy = new_energy
        X = np.vstack([P, prob.goal[None, :]])
        kkt = _NewtonSolver(prob).residual(X, U, Mu)[:3]
        return X, U, Mu, reason, np.array(residuals), np.array(lambdas), kkt


# ---------------------------------------------------------------------------------------------
def plan(
    start,
    goal,
    *,
    steps: int = 10,
    dt: float = 1.0,
    params: str | Params = "paper",
    coordinator=None,
    terminal: str = "hard",
    weights: tuple[float, float] = (0.5, 0.5),
    warm_start: WarmStart | None = None,
) -> PlanResult:
    """Plan an optimal trajectory from `start` to `goal` with the DC method.

    start, goal: 3-vectors (positions at rest) or 12-vectors (full states). steps: N;
    dt: step in s; params: a parameter-set name of `dcuav.common.domain.model.PARAM_SETS` or
    `Params`; coordinator: None (the default Newton coordination), "newton", "gradient" or a
    settings object; terminal: "hard" (p_N = p_d, the paper's) or "soft" (minimax of w1 J1 and w2
    J2);
    weights: (w1, w2), w_i >= 0, summing to 1; warm_start: a `WarmStart` with N = steps to start
    the Newton coordination from instead of the straight line (replanning; with its `compare`,
    only when its KKT residual is the smaller of the two; the soft terminal starts its first
    inner solve from it). If the warm solve does not converge, the problem is solved again
    from the straight line (`PlanResult.initial_guess` says which start gave the result).
    The gradient coordinator ignores it (the paper's starts from zero multipliers).
    """
    t_start = time.perf_counter()
    x0 = as_state(start, "start")
    xg = as_state(goal, "goal")
    if isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 1:
        raise ValueError(f"steps must be an integer >= 1, got {steps!r}")
    if not (isinstance(dt, int | float) and np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a finite number > 0, got {dt!r}")
    p = get_params(params)
    settings = get_coordinator(coordinator)
    if terminal not in TERMINAL_MODES:
        raise ValueError(f"terminal must be one of {TERMINAL_MODES}, got {terminal!r}")
    w = np.asarray(weights, dtype=float)
    if w.shape != (2,) or np.any(w < 0) or not np.isclose(w.sum(), 1.0):
        raise ValueError(f"weights must be two numbers >= 0 summing to 1, got {weights!r}")

    if warm_start is not None:
        if not isinstance(warm_start, WarmStart):
            raise ValueError(f"warm_start must be a WarmStart or None, got {warm_start!r}")
        if warm_start.steps != steps:
            raise ValueError(f"warm_start has N = {warm_start.steps}, the problem {steps}")
        if isinstance(settings, GradientCoordinator):
            warm_start = None
    guess = "straight_line" if warm_start is None else "warm"
    if terminal == "hard":
        prob = _Problem(x0, xg, int(steps), float(dt), p)
        out = None
        cold = (*prob.straight_line(), prob.hover_multipliers())
        if warm_start is not None:
            # With `compare`, start from whichever guess has the smaller KKT residual (squared
            # 2-norm): a guess moved to other end points can start further from the optimum
            # than the straight line (`WarmStart` docstring); each residual is computed once.
            solver = _NewtonSolver(prob)
            warm = _warm_guess(prob, warm_start)
            res_w = solver.residual(*warm)
            res_c = solver.residual(*cold) if warm_start.compare else None
            if res_c is None or res_w[9] <= res_c[9]:
                out = solver.solve(*warm, settings, res=res_w)
                if out[3] != "converged":
                    first, out, guess = out, None, "warm_then_straight_line"
            else:
                out, guess = solver.solve(*cold, settings, res=res_c), "straight_line_by_residual"
        if out is None:
            out = _solve(prob, settings, *cold)
            if guess == "warm_then_straight_line":  # the warm attempt's work counts too
                out = (*out[:4], np.concatenate([first[4], out[4]]),
                       np.concatenate([first[5], out[5]]), out[6])  # fmt: skip
    else:
        soft = _Problem(x0, xg, int(steps), float(dt), p, cT=1.0)  # X[N] left free
        warm = None if warm_start is None else _warm_guess(soft, warm_start)
        prob, out = _solve_minimax(x0, xg, int(steps), float(dt), p, w, settings, warm=warm)
    X, U, Lam, reason, hist, lams, (D, ru, rx) = out

    J1 = 0.5 * float(np.sum(U**2))
    J2 = 0.5 * float(np.sum((X[-1] - xg) ** 2))
    E = max(w[0] * J1, w[1] * J2)
    # Residuals of the returned trajectory (the solver evaluated them at its last point).
    residuals = {
        "dynamics": float(np.max(np.abs(D[:-1]), initial=0.0)),
        "terminal": float(np.max(np.abs(D[-1]))),
        "coupling": float(np.max(np.abs(rx), initial=0.0)),
        "stationarity": float(np.max(np.abs(ru))),
    }
    return PlanResult(
        states=X,
        controls=U,
        rotor_speeds=rotor_speeds(U, p, strict=False),
        J1=J1,
        J2=J2,
        E=E,
        converged=reason == "converged",
        stop_reason=reason,
        iterations=len(lams),
        residuals=residuals,
        residual_history=hist,
        lambda_history=lams,
        solve_time_s=time.perf_counter() - t_start,
        dt=float(dt),
        params=p,
        coordinator=settings.name,
        terminal=terminal,
        goal=xg,
        weights=(float(w[0]), float(w[1])),
        multipliers=Lam,
        initial_guess=guess,
    )


def _warm_guess(prob: _Problem, warm: WarmStart):
    """(X, U, Lam) of a warm start for `prob`: copies, X[0] = start, X[N] = goal when hard."""
    X = np.array(warm.states, dtype=float)
    U = np.array(warm.controls, dtype=float)
    X[0] = prob.x0
    if not prob.soft:
        X[-1] = prob.goal
    if warm.multipliers is None:
        Lam = prob.hover_multipliers()
    else:
        Lam = np.array(warm.multipliers, dtype=float)
    return X, U, Lam


def _solve(prob: _Problem, settings, X, U, Lam=None):
    """Run one coordinator on one problem from a guess.

    Returns (X, U, Lam, reason, residual history, step history, (D, ru, rx)), the last being
    the KKT residual blocks at the returned point."""
    if isinstance(settings, GradientCoordinator):  # the paper's: its multipliers start at 0
        return _GradientSolver(prob).solve(X.copy(), U.copy(), settings)
    if Lam is None:
        Lam = np.zeros((prob.steps, NX))
    return _NewtonSolver(prob).solve(X, U, Lam, settings)


def _solve_minimax(x0, xg, steps, dt, p, w, settings, max_outer: int = 80, warm=None):
    """Soft terminal: min max(w1 J1, w2 J2) via the scalarisation a w1 J1 + (1 - a) w2 J2.

    h(a) = w1 J1(a) - w2 J2(a) decreases with a (more weight on effort, less on the goal):
    h > 0 as a -> 0 (the goal is reached at any effort) and h < 0 as a -> 1 (no effort, the
    goal missed). The minimax point is its root, found by bisection on the log-odds of a in
    [-15, 15]; every inner solve is warm-started from the last converged one (and retried
    from the straight-line guess if that fails). Returns the final problem and solver output,
    with the residual and step histories of all inner solves.
    """
    if isinstance(settings, GradientCoordinator):
        raise ValueError("the soft-terminal minimax needs the newton coordinator")
    if w[0] == 0 or w[1] == 0:
        raise ValueError(f"the soft-terminal minimax needs both weights > 0, got {w.tolist()}")
    straight = _Problem(x0, xg, steps, dt, p).straight_line()
    warm = (*straight, None) if warm is None else warm
    hist, lams = [], []
    lo, hi = -15.0, 15.0
    prob = out = None
    for _ in range(max_outer):
        s_mid = 0.5 * (lo + hi)
        a = 1.0 / (1.0 + np.exp(-s_mid))
        prob = _Problem(x0, xg, steps, dt, p, cu=a * w[0], cT=(1 - a) * w[1])
        out = _solve(prob, settings, *warm)
        if out[3] != "converged":
            out = _solve(prob, settings, *straight)
        hist.extend(out[4])
        lams.extend(out[5])
        if out[3] != "converged":
            break
        X, U, Lam = out[:3]
        warm = (X, U, Lam)
        wJ1, wJ2 = w[0] * 0.5 * np.sum(U**2), w[1] * 0.5 * np.sum((X[-1] - xg) ** 2)
        if abs(wJ1 - wJ2) <= 1e-9 * max(wJ1, wJ2, 1e-12) or hi - lo < 1e-12:
            break
        if wJ1 > wJ2:
            lo = s_mid
        else:
            hi = s_mid
    X, U, Lam, reason = out[:4]
    return prob, (X, U, Lam, reason, np.array(hist), np.array(lams), out[6])


# ---------------------------------------------------------------------------------------------
def compile_kernels(progress: Callable[[str], None] | None = stderr_line) -> float:
    """Make every kernel of the model and the planner ready: loaded from numba's on-disk cache
    (~0.4 s, mostly numba's own start), or compiled and cached (15-20 s, announced through
    `progress`, default stderr: `dcuav.uav.planner_kernel.load_kernels`), then checked by
    evaluating the model and planning two small problems (hard and soft terminal); once per
    process (later calls return at once). Returns the seconds it took. `make` and the Dockerfile
    compile them after installing (``python -m dcuav.uav.planner_kernel``), the test suite at
    its start, and the commands that plan before they plan, so that no process pays the
    compilation in the middle of a run. The import of this module evaluates the model: callers
    call `load_kernels` before it, so that a compilation is announced from its start."""
    t0 = time.perf_counter()
    load_kernels(progress)
    _warm_up()
    return time.perf_counter() - t0


@functools.cache
def _warm_up() -> None:
    from dcuav.common.domain.model import PARAM_SETS, discrete_derivatives, dynamics, jacobians

    p = PARAM_SETS["paper"]
    x, u = np.zeros(NX), np.array([p.hover_thrust_N, 0.0, 0.0, 0.0])
    dynamics(x, u, p)
    jacobians(x, u, p)
    discrete_derivatives(x, u, x, 0.1, p, 2)
    plan([0, 0, 0], [1, 1, 1], steps=2)
    plan([0, 0, 0], [1, 1, 1], steps=2, terminal="soft")
