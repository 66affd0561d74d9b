"""Decomposition-coordination (DC) trajectory planner: public entry point `plan`.

(Interface stub: the solver is being written; fields and signature are final.)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.model import Params


@dataclass(frozen=True)
class PlanResult:
    """The outcome of one planning problem (SPEC sections 2-3).

    states: (N+1, 12) array, p_0 .. p_N; controls: (N, 4) array, u_0 .. u_{N-1};
    rotor_speeds: (N, 4) array (rad/s, signed; NaN where the command is infeasible).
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
    residuals: dict[str, float]  # max-abs: dynamics, coupling, terminal (and stationarity)
    residual_history: np.ndarray  # (iterations+1,) max-abs KKT residual per coordination step
    lambda_history: np.ndarray  # (iterations,) coordination step length per iteration
    solve_time_s: float
    dt: float
    params: Params
    coordinator: str
    terminal: str
    goal: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(12))

    @property
    def steps(self) -> int:
        return len(self.controls)


def plan(start, goal, *, steps=10, dt=1.0, params="paper", coordinator=None) -> PlanResult:
    raise NotImplementedError
