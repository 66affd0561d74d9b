"""Independent reference solver: CasADi + IPOPT on the planner's discretised problem.

This is the check the decomposition-coordination planner is measured against (SPEC section
6). It solves the same discretised optimal control problem (SPEC section 2) in one piece::

    minimise    J1 = 1/2 sum_{k=0}^{N-1} ||u_k||^2
    subject to  p_{k+1} = p_k + dt f(p_k, u_k),  k = 0..N-1   (forward Euler)
                p_0 = start,  p_N = goal                       (hard terminal constraint)

with a full-space (multiple-shooting) transcription: every p_1..p_N and u_0..u_{N-1} is a
decision variable, start and goal are NLP parameters, so one solver serves every start/goal
pair and is built once per (N, dt, params, objective) (`reference_solver` caches it).

The model f is transcribed again here as CasADi SX expressions straight from SPEC section 1,
deliberately *not* from `dcuav.common.domain.model` (only the `Params` values are shared): two
independent transcriptions that agree are the point (`tests/test_model.py` compares them).

Variants of the objective, for cross-checking the planner's other modes:

- ``"hard"``: J1 with p_N = goal (the problem of SPEC section 6);
- ``"soft"``: ``alpha w1 J1 + (1 - alpha) w2 J2`` with J2 = 1/2 ||p_N - goal||^2, p_N free;
- ``"minimax"``: the paper's SOP ``max(w1 J1, w2 J2)`` with p_N free, in epigraph form
  (minimise t subject to t >= w1 J1, t >= w2 J2).

Cold start, always: states linearly interpolated between start and goal (all 12
components), controls at hover (u1 = m g, torques 0).

A second reference for the hard problem, `FatropSolver`: CasADi's FATROP, an interior-point
method that exploits the stage structure of optimal control problems (a Riccati recursion,
BLASFEO kernels), on the same problem, the same model expressions and the same guess. FATROP
detects the stages itself (``structure_detection: "auto"``) when the decision variables are
ordered stage by stage, ``[x_0 u_0 x_1 u_1 ... x_N]``, and the gaps are written
``x_{k+1} - F(x_k, u_k)`` (the other sign defeats the detection); x_0 is then a decision
variable held by the constraint ``x_0 = start``. It is the strongest reference here: built once
per (N, dt, params) as the IPOPT solver is (`fatrop_solver` caches it).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from dcuav.common.domain.model import Params, get_params

_NX = 12  # state and control sizes, restated from SPEC section 1 (independent transcription)
_NU = 4
TERMINALS = ("hard", "soft", "minimax")

# IPOPT's convergence tolerance on its scaled overall NLP error (dual infeasibility, primal
# infeasibility, complementarity). 1e-10 is far below what the planner tests ask (1e-6 relative
# on J1, 1e-8 on the dynamics residual) yet still reached in a handful of Newton-like steps.
# The constraint and dual tolerances are tied to it so "converged" means the same on every
# part of the KKT system; "acceptable" early exits are disabled by setting them equal.
DEFAULT_TOL = 1e-10


# ---------------------------------------------------------------------------------------------
# The problems the planner is checked and timed on (tests and `dcuav bench planner` share them).
CASE1_START = (5.0, 7.0, 2.0)  # SPEC section 5, Case 1 (positions, at rest)
CASE1_GOAL = (10.0, 33.0, 45.0)
CASE1_J1 = 124.938  # SPEC section 6: IPOPT's optimum for N = 10, dt = 1 s (3 decimals printed)
BOX_SIDE_M = 50.0  # the random set: start and goal drawn in a 50 m box ...
BOX_HORIZON_S = 10.0  # ... for horizons N dt of 10 s and more


def box_side_m(horizon_s: float) -> float:
    """Side (m) of the box random start/goal pairs are drawn in, for a horizon N dt (s).

    50 m for horizons >= 10 s (Case 1 flies ~47 m in 10 s). Shorter horizons shrink it with
    the square of the horizon: a rest-to-rest flight over a distance L in time T needs an
    acceleration ~ 4 L / T^2, so this keeps the demand of a 50 m / 10 s flight (~2 m/s^2, tilt
    ~0.2 rad), within the model's small-angle assumption (SPEC section 1). Without it, 50 m in
    2 s (N = 10, dt = 0.2) asks for ~5 g: IPOPT itself fails on 7 of 20 such pairs.
    """
    if not (np.isfinite(horizon_s) and horizon_s > 0):
        raise ValueError(f"horizon_s must be finite and > 0, got {horizon_s!r}")
    return BOX_SIDE_M * min(1.0, (horizon_s / BOX_HORIZON_S) ** 2)


def random_pair(seed: int, horizon_s: float = BOX_HORIZON_S) -> tuple[np.ndarray, np.ndarray]:
    """Seeded start and goal positions (3,) each, uniform in the box of `box_side_m`.

    The same seed gives the same pair up to the box scale, whatever the horizon.
    """
    unit = np.random.default_rng(seed).uniform(0.0, 1.0, size=(2, 3))
    side = box_side_m(horizon_s)
    return side * unit[0], side * unit[1]


# ---------------------------------------------------------------------------------------------
# The model, transcribed independently
def dynamics_sx(x: ca.SX, u: ca.SX, p: Params) -> ca.SX:
    """Continuous dynamics x_dot (12,) of SPEC section 1 as SX, from x (12,) and u (4,).

    Written from the SPEC equations (misprints corrected there), not from
    `dcuav.common.domain.model`.
    """
    m, g, l, k, d = p.m, p.g, p.l, p.k, p.d  # noqa: E741 - the paper's symbol (arm length)
    Ix, Iy, Iz, Ir = p.Ix, p.Iy, p.Iz, p.Ir
    phi, theta, psi = x[6], x[7], x[8]
    dphi, dtheta, dpsi = x[9], x[10], x[11]
    u1, u2, u3, u4 = u[0], u[1], u[2], u[3]
    # Signed rotor speeds (SPEC section 1, paper section 6): rotors 1 and 3 counter-clockwise
    # (positive), 2 and 4 clockwise (negative).
    w1 = ca.sqrt((u1 / k - 2 * u3 / (l * k) - u4 / d) / 4)
    w2 = -ca.sqrt((u1 / k - 2 * u2 / (l * k) + u4 / d) / 4)
    w3 = ca.sqrt((u1 / k + 2 * u3 / (l * k) - u4 / d) / 4)
    w4 = -ca.sqrt((u1 / k + 2 * u2 / (l * k) + u4 / d) / 4)
    Omega = w2 + w3 - w1 - w4
    S, C = ca.sin, ca.cos
    x_dd = u1 * (S(theta) * C(phi) * C(psi) + S(phi) * S(psi)) / m
    y_dd = u1 * (S(theta) * C(phi) * S(psi) - S(phi) * C(psi)) / m
    z_dd = u1 * C(theta) * C(phi) / m - g
    phi_dd = ((Iy - Iz) * dtheta * dpsi - Ir * dtheta * Omega + u2) / Ix
    theta_dd = ((Iz - Ix) * dphi * dpsi + Ir * dphi * Omega + u3) / Iy
    psi_dd = ((Ix - Iy) * dphi * dtheta + u4) / Iz
    return ca.vertcat(
        x[3], x[4], x[5], x_dd, y_dd, z_dd, dphi, dtheta, dpsi, phi_dd, theta_dd, psi_dd
    )


def dynamics_function(params: str | Params = "paper") -> ca.Function:
    """CasADi Function ``f(x (12,), u (4,)) -> x_dot (12,)`` of `dynamics_sx`."""
    p = get_params(params)
    x = ca.SX.sym("x", _NX)
    u = ca.SX.sym("u", _NU)
    return ca.Function("f", [x, u], [dynamics_sx(x, u, p)], ["x", "u"], ["xdot"])


# ---------------------------------------------------------------------------------------------
# The solver
@dataclass(frozen=True)
class ReferenceResult:
    """What one IPOPT (or FATROP) solve gives.

    states: (N+1, 12) array, p_0 .. p_N; controls: (N, 4) array. J1 and J2 are recomputed in
    numpy from them; `objective` is IPOPT's value of the objective it minimised. `iterations`
    are IPOPT iterations, `solve_time_s` the wall time of the solver call alone.
    """

    states: np.ndarray
    controls: np.ndarray
    J1: float
    J2: float
    objective: float
    iterations: int
    solve_time_s: float
    success: bool
    status: str
    terminal: str
    dt: float
    params: Params

    @property
    def steps(self) -> int:
        return len(self.controls)

    @classmethod
    def of(cls, states, controls, goal, sol, stats, elapsed_s, terminal, dt, params):
        """The result of a CasADi solve (`sol`, the solver's `stats()`) and its trajectory."""
        return cls(
            states=states,
            controls=controls,
            J1=0.5 * float(np.sum(controls**2)),
            J2=0.5 * float(np.sum((states[-1] - goal) ** 2)),
            objective=float(sol["f"]),
            iterations=int(stats["iter_count"]),
            solve_time_s=elapsed_s,
            success=bool(stats["success"]),
            status=str(stats["return_status"]),
            terminal=terminal,
            dt=dt,
            params=params,
        )


def _full_state(v, what: str) -> np.ndarray:
    """A 3-vector (position, at rest) or a 12-vector as a finite (12,) state."""
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape not in ((3,), (_NX,)):
        raise ValueError(f"{what} must have 3 or {_NX} components, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be finite, got {a.tolist()}")
    if a.size == 3:
        a = np.concatenate([a, np.zeros(_NX - 3)])
    return a


class ReferenceSolver:
    """IPOPT on the discretised problem for fixed (steps, dt, params, terminal); reusable.

    Build it once (`reference_solver` caches instances) and call `solve(start, goal)` as often
    as needed: start and goal are NLP parameters, nothing is rebuilt.
    """

    def __init__(
        self,
        steps: int,
        dt: float,
        params: str | Params = "paper",
        *,
        terminal: str = "hard",
        weights: tuple[float, float] = (0.5, 0.5),
        alpha: float = 0.5,
        tol: float = DEFAULT_TOL,
        max_iter: int = 500,
    ) -> None:
        if int(steps) != steps or steps < 1:
            raise ValueError(f"steps must be a positive integer, got {steps!r}")
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be finite and > 0, got {dt!r}")
        if terminal not in TERMINALS:
            raise ValueError(f"terminal must be one of {TERMINALS}, got {terminal!r}")
        w1, w2 = (float(w) for w in weights)
        if not (w1 >= 0 and w2 >= 0 and abs(w1 + w2 - 1) <= 1e-12):
            raise ValueError(f"weights must be >= 0 and sum to 1, got {weights!r}")
        if not (np.isfinite(tol) and tol > 0):
            raise ValueError(f"tol must be finite and > 0, got {tol!r}")
        if not 0 <= alpha <= 1:
            raise ValueError(f"alpha must be in [0, 1], got {alpha!r}")
        self.steps = N = int(steps)
        self.dt = float(dt)
        self.params = p = get_params(params)
        self.terminal = terminal

        start = ca.SX.sym("start", _NX)
        goal = ca.SX.sym("goal", _NX)
        X = ca.SX.sym("X", _NX, N)  # p_1 .. p_N (p_0 = start is a parameter)
        U = ca.SX.sym("U", _NU, N)  # u_0 .. u_{N-1}
        states = ca.horzcat(start, X)
        g = [states[:, kk + 1] - (states[:, kk] + dt * dynamics_sx(states[:, kk], U[:, kk], p))
             for kk in range(N)]  # fmt: skip
        lbg = [0.0] * (_NX * N)
        ubg = [0.0] * (_NX * N)
        J1 = 0.5 * ca.sumsqr(U)
        J2 = 0.5 * ca.sumsqr(X[:, N - 1] - goal)
        decision = [ca.vec(X), ca.vec(U)]
        if terminal == "hard":
            g.append(X[:, N - 1] - goal)
            lbg += [0.0] * _NX
            ubg += [0.0] * _NX
            f = J1
        elif terminal == "soft":
            f = alpha * w1 * J1 + (1 - alpha) * w2 * J2
        else:  # minimax, epigraph form: t >= w_i J_i
            t = ca.SX.sym("t")
            decision.append(t)
            g += [t - w1 * J1, t - w2 * J2]
            lbg += [0.0, 0.0]
            ubg += [ca.inf, ca.inf]
            f = t
        nlp = {"x": ca.vertcat(*decision), "p": ca.vertcat(start, goal), "f": f}
        nlp["g"] = ca.vertcat(*g)
        opts = {
            "print_time": False,
            # A trial step may leave the rotor-feasible set (a negative w_i^2 makes Omega NaN);
            # IPOPT then cuts the step back by itself. Do not print a warning for each one.
            "show_eval_warnings": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",  # no banner
            "ipopt.tol": tol,
            "ipopt.constr_viol_tol": tol,
            "ipopt.dual_inf_tol": tol,
            "ipopt.compl_inf_tol": tol,
            "ipopt.acceptable_tol": tol,
            "ipopt.acceptable_iter": 0,
            "ipopt.max_iter": int(max_iter),
        }
        self._solver = ca.nlpsol("reference", "ipopt", nlp, opts)
        self._lbg = np.array(lbg)
        self._ubg = np.array(ubg)
        self._weights = (w1, w2)
        self._alpha = alpha

    def initial_guess(self, start: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The straight-line guess: states (N+1, 12) interpolated, controls (N, 4) at hover."""
        s = np.linspace(0.0, 1.0, self.steps + 1)[:, None]
        states = (1 - s) * start + s * goal
        controls = np.zeros((self.steps, _NU))
        controls[:, 0] = self.params.m * self.params.g
        return states, controls

    def solve(self, start, goal) -> ReferenceResult:
        """Solve from the straight-line cold start; start, goal: 3- or 12-vectors."""
        start = _full_state(start, "start")
        goal = _full_state(goal, "goal")
        N = self.steps
        states0, controls0 = self.initial_guess(start, goal)
        x0 = [states0[1:].ravel(), controls0.ravel()]  # column-major vec of (12, N) == rows
        if self.terminal == "minimax":
            w1, w2 = self._weights
            j1 = 0.5 * float(np.sum(controls0**2))
            j2 = 0.5 * float(np.sum((states0[-1] - goal) ** 2))
            x0.append([max(w1 * j1, w2 * j2)])
        t0 = time.perf_counter()
        sol = self._solver(
            x0=np.concatenate(x0), p=np.concatenate([start, goal]), lbg=self._lbg, ubg=self._ubg
        )
        elapsed = time.perf_counter() - t0
        stats = self._solver.stats()
        w = np.asarray(sol["x"]).ravel()
        states = np.vstack([start, w[: _NX * N].reshape(N, _NX)])
        controls = w[_NX * N : _NX * N + _NU * N].reshape(N, _NU)
        return ReferenceResult.of(states, controls, goal, sol, stats, elapsed, self.terminal,
                                  self.dt, self.params)  # fmt: skip


class FatropSolver:
    """FATROP on the hard-terminal problem (minimise J1, p_0 = start, p_N = goal) for fixed
    (steps, dt, params); reusable like `ReferenceSolver`, whose straight-line guess it starts
    from and whose `ReferenceResult` it returns.

    tol is FATROP's own tolerance on its scaled KKT error (like IPOPT's ``tol``); its other
    options keep their defaults. With them FATROP sometimes stops short of ``tol`` (return
    status 1, ``success`` False) at a point whose J1 is within ~1e-11 of IPOPT's: the callers
    report such solves, they do not hide them (`dcuav bench planner`). Setting its acceptable
    tolerance to ``tol`` as well (as `ReferenceSolver` does for IPOPT) turned those stops into
    runs of 100-1000 iterations (measured: 7 of the 20 random pairs at N = 10, dt = 1 s).
    """

    def __init__(
        self,
        steps: int,
        dt: float,
        params: str | Params = "paper",
        *,
        tol: float = DEFAULT_TOL,
        max_iter: int = 1000,
    ) -> None:
        if int(steps) != steps or steps < 1:
            raise ValueError(f"steps must be a positive integer, got {steps!r}")
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be finite and > 0, got {dt!r}")
        if not (np.isfinite(tol) and tol > 0):
            raise ValueError(f"tol must be finite and > 0, got {tol!r}")
        self.steps = N = int(steps)
        self.dt = float(dt)
        self.params = p = get_params(params)
        self.terminal = "hard"
        start = ca.SX.sym("start", _NX)
        goal = ca.SX.sym("goal", _NX)
        xs = [ca.SX.sym(f"x{kk}", _NX) for kk in range(N + 1)]
        us = [ca.SX.sym(f"u{kk}", _NU) for kk in range(N)]
        w, g = [], [xs[0] - start]
        for kk in range(N):  # stage kk: its variables, then its gap
            w += [xs[kk], us[kk]]
            g.append(xs[kk + 1] - (xs[kk] + dt * dynamics_sx(xs[kk], us[kk], p)))
        w.append(xs[N])
        g.append(xs[N] - goal)
        nlp = {"x": ca.vertcat(*w), "p": ca.vertcat(start, goal), "g": ca.vertcat(*g)}
        nlp["f"] = 0.5 * sum(ca.sumsqr(u) for u in us)
        ng = int(nlp["g"].shape[0])
        opts = {
            "print_time": False,
            "show_eval_warnings": False,
            "structure_detection": "auto",
            "equality": [True] * ng,
            "fatrop": {"print_level": 0, "tol": float(tol), "max_iter": int(max_iter)},
        }
        self._solver = ca.nlpsol("reference_fatrop", "fatrop", nlp, opts)
        self._ng = ng
        self._guess = ReferenceSolver.initial_guess

    def initial_guess(self, start: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The straight-line guess of `ReferenceSolver.initial_guess`."""
        return self._guess(self, start, goal)

    def solve(self, start, goal, guess=None) -> ReferenceResult:
        """Solve from the straight-line cold start, or from `guess` = (states (N+1, 12),
        controls (N, 4)) (a primal warm start, as `dcuav bench planner` gives the DC planner's
        replans: FATROP starts its multipliers as usual); start, goal: 3- or 12-vectors."""
        start = _full_state(start, "start")
        goal = _full_state(goal, "goal")
        N = self.steps
        if guess is None:
            states0, controls0 = self.initial_guess(start, goal)
        else:
            states0 = np.array(guess[0], dtype=float).reshape(N + 1, _NX)
            controls0 = np.array(guess[1], dtype=float).reshape(N, _NU)
        x0 = np.concatenate([np.hstack([states0[:-1], controls0]).ravel(), states0[-1]])
        zeros = np.zeros(self._ng)
        t0 = time.perf_counter()
        sol = self._solver(x0=x0, p=np.concatenate([start, goal]), lbg=zeros, ubg=zeros)
        elapsed = time.perf_counter() - t0
        stats = self._solver.stats()
        w = np.asarray(sol["x"]).ravel()
        stage = w[: (_NX + _NU) * N].reshape(N, _NX + _NU)
        states = np.vstack([stage[:, :_NX], w[(_NX + _NU) * N :]])
        controls = stage[:, _NX:]
        return ReferenceResult.of(states, controls, goal, sol, stats, elapsed, "hard", self.dt,
                                  self.params)  # fmt: skip


@functools.lru_cache(maxsize=16)
def _cached_fatrop(steps: int, dt: float, params: Params, tol: float) -> FatropSolver:
    return FatropSolver(steps, dt, params, tol=tol)


def fatrop_solver(
    steps: int, dt: float, params: str | Params = "paper", tol: float = DEFAULT_TOL
) -> FatropSolver:
    """The cached `FatropSolver` for these settings (built on first use, then reused)."""
    return _cached_fatrop(int(steps), float(dt), get_params(params), float(tol))


def reference_solver(
    steps: int,
    dt: float,
    params: str | Params = "paper",
    terminal: str = "hard",
    weights: tuple[float, float] = (0.5, 0.5),
    alpha: float = 0.5,
    tol: float = DEFAULT_TOL,
) -> ReferenceSolver:
    """The cached `ReferenceSolver` for these settings (built on first use, then reused)."""
    key = (int(steps), float(dt), get_params(params), terminal, tuple(map(float, weights)))
    return _cached_solver(*key, float(alpha), float(tol))


@functools.lru_cache(maxsize=64)
def _cached_solver(steps, dt, params, terminal, weights, alpha, tol) -> ReferenceSolver:
    return ReferenceSolver(
        steps, dt, params, terminal=terminal, weights=weights, alpha=alpha, tol=tol
    )


def solve_reference(
    start,
    goal,
    *,
    steps: int = 10,
    dt: float = 1.0,
    params: str | Params = "paper",
    terminal: str = "hard",
    weights: tuple[float, float] = (0.5, 0.5),
    alpha: float = 0.5,
    tol: float = DEFAULT_TOL,
) -> ReferenceResult:
    """Solve one problem with the cached reference solver (same signature style as `plan`)."""
    solver = reference_solver(steps, dt, params, terminal, weights, alpha, tol)
    return solver.solve(start, goal)
