"""The GCU's prediction of the path the UAV's planner will fly to a given goal.

The GCU does not run the DC planner (that is the UAV's job); to rank candidate intermediate
goals before asking the UAV to plan one, it predicts the planner's answer with the
linear-quadratic approximation of the same problem at hover:

    min  sum_k 1/2 ||u_k||^2  (= 1/2 ||u_h + du_k||^2)  +  sum_k 1/2 (m g)^2 (phi_k^2 + theta_k^2)
    s.t. x_{k+1} = A x_k + B du_k,   x_0 = start,   x_N = goal at rest,

A = I + dt df/dx, B = dt df/du at hover (u_h = [m g, 0, 0, 0]; `hover_jacobians`, closed
form, so the GCU never loads the compiled model). The tilt term is the second-order part of
the Lagrangian at hover: tilting by theta needs thrust m g / cos(theta), so it costs about
1/2 (m g)^2 theta^2 more; without it horizontal motion would look free. The solution is affine
in (start, goal), so it is precomputed once and evaluated for a whole batch of candidates with
a matrix product. It is only used to rank candidates: every plan the UAV
proposes is checked exactly (`dcuav.gcu.world`).
"""

from __future__ import annotations

import numpy as np

from dcuav.common.domain.model import NX, PHI, POS, THETA, Params, get_params, hover_jacobians


class ResponseModel:
    """Predicted planner paths for `steps` steps of `dt_s` with the parameter set `params`."""

    def __init__(self, steps: int, dt_s: float, params: str | Params = "paper"):
        p = get_params(params)
        self.steps = int(steps)
        self.dt_s = float(dt_s)
        n, nu = self.steps, 4
        u_h = np.array([p.m * p.g, 0.0, 0.0, 0.0])
        fx, fu = hover_jacobians(p)
        A = np.eye(NX) + self.dt_s * fx
        B = self.dt_s * fu
        # x_k = Phi_k x0 + G_k du, du = (du_0, ..., du_{N-1}) stacked (4N,).
        Phi = np.zeros((n + 1, NX, NX))
        G = np.zeros((n + 1, NX, nu * n))
        Phi[0] = np.eye(NX)
        for k in range(n):
            Phi[k + 1] = A @ Phi[k]
            G[k + 1] = A @ G[k]
            G[k + 1][:, nu * k : nu * (k + 1)] += B
        tilt = np.zeros(NX)
        tilt[PHI] = tilt[THETA] = (p.m * p.g) ** 2
        W = np.diag(tilt)
        H = np.eye(nu * n) + sum(G[k].T @ W @ G[k] for k in range(n))
        F = sum(G[k].T @ W @ Phi[k] for k in range(n))  # gradient term per unit x0
        u_vec = np.tile(u_h, n)
        C = G[n]
        kkt = np.block([[H, C.T], [C, np.zeros((NX, NX))]])
        kinv = np.linalg.inv(kkt)
        # [du; nu] = kinv @ [-(u_vec + F x0); xg - Phi_N x0]
        top = kinv[: nu * n]
        Mx = -top[:, : nu * n] @ F - top[:, nu * n :] @ Phi[n]  # (4N, 12) per x0
        Mg = top[:, nu * n :]  # (4N, 12) per goal state
        m0 = -top[:, : nu * n] @ u_vec
        # States: X_k = Phi_k x0 + G_k du  ->  affine in (x0, xg).
        self._Sx = Phi + np.einsum("kij,jl->kil", G, Mx)  # (N+1, 12, 12)
        self._Sg = np.einsum("kij,jl->kil", G, Mg)
        self._s0 = np.einsum("kij,j->ki", G, m0)

    def leg(self, start: np.ndarray, goal_m: np.ndarray) -> np.ndarray:
        """Predicted states (..., N+1, 12) from full states `start` (..., 12) to `goal_m`
        (..., 3) at rest."""
        start = np.asarray(start, dtype=float)
        goal = np.zeros(np.broadcast_shapes(start.shape[:-1], np.shape(goal_m)[:-1]) + (NX,))
        goal[..., POS] = goal_m
        return (
            np.einsum("kij,...j->...ki", self._Sx, start)
            + np.einsum("kij,...j->...ki", self._Sg, goal)
            + self._s0
        )

    def chain(self, start: np.ndarray, waypoints_m: np.ndarray, goal_m: np.ndarray) -> np.ndarray:
        """Predicted positions (B, (K+1) N + 1, 3) of legs start -> waypoints (B, K, 3) -> goal.

        Every leg after the first starts at rest at the previous waypoint (as the planner's
        hard terminal constraint leaves it).
        """
        wp = np.asarray(waypoints_m, dtype=float)
        b, k = wp.shape[0], wp.shape[1]
        ends = np.concatenate([wp, np.broadcast_to(np.asarray(goal_m, float), (b, 1, 3))], axis=1)
        x0 = np.broadcast_to(np.asarray(start, dtype=float), (b, NX)).copy()
        parts = []
        for j in range(k + 1):
            states = self.leg(x0, ends[:, j])
            parts.append(states[:, (0 if j == 0 else 1) :, POS])
            x0 = np.zeros((b, NX))
            x0[:, POS] = ends[:, j]
        return np.concatenate(parts, axis=1)
