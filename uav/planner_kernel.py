"""The compiled inner loops of the Newton coordination (`dcuav.uav.planner`), per stage.

The kernels below, called from `dcuav.uav.planner._NewtonSolver`, which keeps the iteration logic
and the line search in Python:

* `kkt_residual`: every stage's Euler step and derivatives (`dcuav.common.domain.model_kernel`), the
  residual blocks of the KKT conditions and the merit values.
* `condense`: the lower level. Each stage solves its own Newton system for its control
  (R_k du_k = -(ru_k + S_k dx_k + B_k^T dlam_k), R_k = Huu_k + cu I, a 4 x 4 LU with partial
  pivoting) and hands its sensitivities up as the blocks of the upper-level matrix, written
  straight into LAPACK's band storage with the right-hand side.
* `band_solve`: the upper level, the block-tridiagonal system in band storage, by banded
  Gaussian elimination with partial pivoting (LAPACK's dgbtf2 + dgbtrs algorithm).
* `back_substitute`: each stage recovers its control update from the coordination update.

Python calls two of them per iteration: `kkt_residual` (also per line-search trial) and
`newton_step`, which runs the other three in a row.

The stages are independent in `condense` and `back_substitute` (the decomposition of the
method); they run one after another here because, compiled, a stage takes well under a
microsecond and threads would cost more than they save.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from dcuav.common.domain.model import DPSI, NU, NX, PSI
from dcuav.common.domain.model_kernel import stage_terms

_JIT = {"cache": True, "error_model": "numpy", "nogil": True}


@njit(**_JIT)
def kkt_residual(X, U, Lam, goal, dt, consts, cu, cT, soft):
    """KKT residual blocks at (X (N+1, 12), U (N, 4), Lam (N, 12)), lam_{k+1} = Lam[k].

    Returns (D (N, 12) = F(x_k, u_k) - x_{k+1}, ru (N, 4) = cu u_k + Fu_k^T lam_{k+1},
    rx (N-1, 12) = Fx_k^T lam_{k+1} - lam_k for k = 1..N-1, rN (12,) the soft terminal
    condition cT (x_N - goal) - lam_N (zeros when hard), Fx, Fu, Hxx, Hux, Huu (the
    derivatives of F and of lam_{k+1} . F), phi (squared 2-norm of all residuals), rmax
    (their max-abs)); phi = rmax = inf if anything is not finite.
    """
    N = U.shape[0]
    F = np.zeros((N, NX))
    Fx, Fu = np.zeros((N, NX, NX)), np.zeros((N, NX, NU))
    Hxx, Hux, Huu = np.zeros((N, NX, NX)), np.zeros((N, NU, NX)), np.zeros((N, NU, NU))
    for k in range(N):
        stage_terms(X[k], U[k], Lam[k], dt, True, 2, consts, F[k], Fx[k], Fu[k],
                    Hxx[k], Hux[k], Huu[k])  # fmt: skip
    D = F - X[1:]
    ru = np.empty((N, NU))
    rx = np.empty((max(N - 1, 0), NX))
    rN = np.zeros(NX)
    for k in range(N):
        for j in range(NU):
            s = cu * U[k, j]
            for i in range(NX):
                s += Fu[k, i, j] * Lam[k, i]
            ru[k, j] = s
    for k in range(1, N):
        for j in range(NX):
            s = -Lam[k - 1, j]
            for i in range(NX):
                s += Fx[k, i, j] * Lam[k, i]
            rx[k - 1, j] = s
    if soft:
        for i in range(NX):
            rN[i] = cT * (X[N, i] - goal[i]) - Lam[N - 1, i]
    phi, rmax = 0.0, 0.0
    for block in (D.ravel(), ru.ravel(), rx.ravel(), rN):
        for v in block:
            phi += v * v
            a = abs(v)
            if a > rmax:
                rmax = a
    if not np.isfinite(phi):
        phi, rmax = np.inf, np.inf
    return D, ru, rx, rN, Fx, Fu, Hxx, Hux, Huu, phi, rmax


@njit(**_JIT)
def _solve4(R, rhs):
    """Solve R Y = rhs in place (R (4, 4) copied, rhs (4, m) overwritten); False if singular."""
    A = R.copy()
    m = rhs.shape[1]
    for c in range(NU):
        p = c
        for r in range(c + 1, NU):
            if abs(A[r, c]) > abs(A[p, c]):
                p = r
        if A[p, c] == 0.0:
            return False
        if p != c:
            for j in range(NU):
                A[c, j], A[p, j] = A[p, j], A[c, j]
            for j in range(m):
                rhs[c, j], rhs[p, j] = rhs[p, j], rhs[c, j]
        for r in range(c + 1, NU):
            f = A[r, c] / A[c, c]
            for j in range(c, NU):
                A[r, j] -= f * A[c, j]
            for j in range(m):
                rhs[r, j] -= f * rhs[c, j]
    for c in range(NU - 1, -1, -1):
        for j in range(m):
            s = rhs[c, j]
            for k in range(c + 1, NU):
                s -= A[c, k] * rhs[k, j]
            rhs[c, j] = s / A[c, c]
    return True


@njit(**_JIT)
def _put(ab, kl, i0, j0, Mat, sign):
    """Block (i0, j0) of the band matrix += sign * Mat, the entries inside the band only."""
    off = 2 * kl  # kl + ku, with ku = kl
    for r in range(NX):
        for c in range(NX):
            row, col = NX * i0 + r, NX * j0 + c
            if abs(row - col) <= kl:
                ab[off + row - col, col] += sign * Mat[r, c]


@njit(**_JIT)
def _put_eye(ab, kl, i0, j0, value):
    """Block (i0, j0) of the band matrix += value * I."""
    for r in range(NX):
        ab[2 * kl + NX * (i0 - j0), NX * j0 + r] += value


@njit(**_JIT)
def condense(D, ru, rx, rN, A, B, Q, S, Huu, cu, cT, soft, yaw_shift, kl):
    """Stage condensation and the upper-level band system.

    Unknown blocks: dlam_j at 2j-2 (j = 1..N), dx_j at 2j-1 (j = 1..N-1, and N when soft).
    Equation blocks: defect_k at 2k = [Ahat_k (x_k) | -P_k (lam_{k+1}) | -I (x_{k+1})],
    costate_k at 2k-1 = [-I (lam_k) | Qhat_k (x_k) | Ahat_k^T (lam_{k+1})], and for the soft
    terminal [-I (lam_N) | cT I (x_N)]; Ahat = A - B R^-1 S, Qhat = Q - S^T R^-1 S (with
    `yaw_shift` added on the psi and dpsi diagonal of Q), P = B R^-1 B^T.

    Returns (ab (3 kl + 1, n), LAPACK's Fortran-ordered band storage with ku = kl, rhs (n,),
    RinvS (N, 4, 12), RinvBT (N, 4, 12), Rru (N, 4), ok); ok is False when some R_k is
    singular. Entries outside the band are structurally zero (`dcuav.uav.planner._coupling_reach`)
    and skipped.
    """
    N = ru.shape[0]
    nb = 2 * N if soft else 2 * N - 1
    n = NX * nb
    rows = 3 * kl + 1  # LAPACK's 2 kl + ku + 1, with ku = kl
    ab = np.zeros((n, rows)).T
    rhs = np.empty(n)
    RinvS, RinvBT, Rru = np.empty((N, NU, NX)), np.empty((N, NU, NX)), np.empty((N, NU))
    R = np.empty((NU, NU))
    local = np.empty((NU, 2 * NX + 1))
    Ahat = np.empty((NX, NX))
    M = np.empty((NX, NX))

    for k in range(N):
        for r in range(NU):
            for c in range(NU):
                R[r, c] = Huu[k, r, c] + (cu if r == c else 0.0)
            for c in range(NX):
                local[r, c] = S[k, r, c]
                local[r, NX + c] = B[k, c, r]
            local[r, 2 * NX] = ru[k, r]
        if not _solve4(R, local):
            return ab, rhs, RinvS, RinvBT, Rru, False
        RinvS[k] = local[:, :NX]
        RinvBT[k] = local[:, NX : 2 * NX]
        Rru[k] = local[:, 2 * NX]
        # Defect row block 2k: -P_k at lam_{k+1}; rhs -D_k + B_k R^-1 ru_k.
        for r in range(NX):
            s = -D[k, r]
            for j in range(NU):
                s += B[k, r, j] * Rru[k, j]
            rhs[NX * 2 * k + r] = s
            for c in range(NX):
                v = 0.0
                for j in range(NU):
                    v += B[k, r, j] * RinvBT[k, j, c]
                M[r, c] = v
        _put(ab, kl, 2 * k, 2 * k, M, -1.0)
        if k + 1 < N or soft:
            _put_eye(ab, kl, 2 * k, 2 * k + 1, -1.0)  # -I at x_{k+1}
        if k == 0:
            continue
        # Ahat_k at x_k in the defect row, its transpose at lam_{k+1} in costate_k.
        for r in range(NX):
            for c in range(NX):
                v = A[k, r, c]
                for j in range(NU):
                    v -= B[k, r, j] * RinvS[k, j, c]
                Ahat[r, c] = v
        _put(ab, kl, 2 * k, 2 * k - 1, Ahat, 1.0)
        _put(ab, kl, 2 * k - 1, 2 * k, Ahat.T, 1.0)
        # Costate row block 2k-1: -I at lam_k, Qhat_k at x_k; rhs -rx + S_k^T R^-1 ru_k.
        for r in range(NX):
            s = -rx[k - 1, r]
            for j in range(NU):
                s += S[k, j, r] * Rru[k, j]
            rhs[NX * (2 * k - 1) + r] = s
            for c in range(NX):
                v = Q[k, r, c]
                for j in range(NU):
                    v -= S[k, j, r] * RinvS[k, j, c]
                M[r, c] = v
        M[PSI, PSI] += yaw_shift
        M[DPSI, DPSI] += yaw_shift
        _put(ab, kl, 2 * k - 1, 2 * k - 1, M, 1.0)
        _put_eye(ab, kl, 2 * k - 1, 2 * k - 2, -1.0)
    if soft:
        e = 2 * N - 1
        _put_eye(ab, kl, e, e - 1, -1.0)
        _put_eye(ab, kl, e, e, cT)
        for r in range(NX):
            rhs[NX * e + r] = -rN[r]
    return ab, rhs, RinvS, RinvBT, Rru, True


@njit(**_JIT)
def band_solve(ab, b, kl, ku):
    """Solve A x = b in place (b becomes x) for the band matrix A in LAPACK's band storage
    `ab` (2 kl + ku + 1, n), A[i, j] at ab[kl + ku + i - j, j], the top kl rows free for the
    fill-in: Gaussian elimination with partial pivoting, the algorithm of LAPACK's
    dgbtf2 + dgbtrs (here because, compiled in the same pass as the stages, it saves both a
    call into LAPACK and importing scipy in every planning process). `ab` is overwritten by
    the factors. Returns False if A is singular (an exactly zero pivot), as dgbsv's info > 0.
    """
    n = ab.shape[1]
    kv = kl + ku
    ipiv = np.empty(n, np.int64)
    col = np.empty(kl + 1)
    ju = 0  # the last column the factorisation has reached so far
    for j in range(n):
        km = min(kl, n - 1 - j)
        jp, best = 0, abs(ab[kv, j])
        for t in range(1, km + 1):
            if abs(ab[kv + t, j]) > best:
                jp, best = t, abs(ab[kv + t, j])
        ipiv[j] = j + jp
        if best == 0.0:
            return False
        ju = max(ju, min(j + ku + jp, n - 1))
        if jp != 0:  # swap rows j and j + jp over columns j..ju
            for c in range(j, ju + 1):
                i1, i2 = kv + j + jp - c, kv + j - c
                ab[i1, c], ab[i2, c] = ab[i2, c], ab[i1, c]
        inv = 1.0 / ab[kv, j]
        for t in range(1, km + 1):
            ab[kv + t, j] *= inv
            col[t] = ab[kv + t, j]  # a separate copy of the multipliers lets the loop vectorise
        for c in range(j + 1, ju + 1):  # rank-1 update of the trailing block
            u = ab[kv + j - c, c]
            if u != 0.0:
                base = kv + j - c
                for t in range(1, km + 1):
                    ab[base + t, c] -= col[t] * u
    for j in range(n - 1):  # L^-1 P b
        lm = min(kl, n - 1 - j)
        piv = ipiv[j]
        if piv != j:
            b[piv], b[j] = b[j], b[piv]
        for t in range(1, lm + 1):
            b[j + t] -= ab[kv + t, j] * b[j]
    for j in range(n - 1, -1, -1):  # U^-1, U with kl + ku superdiagonals
        b[j] /= ab[kv, j]
        for i in range(max(0, j - kv), j):
            b[i] -= ab[kv + i - j, j] * b[j]
    return True


@njit(**_JIT)
def newton_step(D, ru, rx, rN, A, B, Q, S, Huu, cu, cT, soft, yaw_shift, kl):
    """The whole Newton step: `condense`, `band_solve`, `back_substitute`. Returns
    (dX (N+1, 12), dU (N, 4), dLam (N, 12), ok); ok is False when a stage's R_k or the
    upper-level matrix is singular."""
    ab, rhs, RinvS, RinvBT, Rru, ok = condense(
        D, ru, rx, rN, A, B, Q, S, Huu, cu, cT, soft, yaw_shift, kl
    )
    if ok:
        ok = band_solve(ab, rhs, kl, kl)
    if not ok:  # nothing to back-substitute from: zeros, flagged
        N = ru.shape[0]
        return np.zeros((N + 1, NX)), np.zeros((N, NU)), np.zeros((N, NX)), False
    dX, dU, dLam = back_substitute(rhs, RinvS, RinvBT, Rru)
    return dX, dU, dLam, True


@njit(**_JIT)
def back_substitute(sol, RinvS, RinvBT, Rru):
    """(dX (N+1, 12), dU (N, 4), dLam (N, 12)) from the upper-level solution sol (n,):
    du_k = -(R^-1 ru_k + R^-1 S_k dx_k + R^-1 B_k^T dlam_{k+1}); dx_0 = 0, and dx_N = 0 for
    the hard terminal."""
    N = Rru.shape[0]
    nb = sol.shape[0] // NX
    dX = np.zeros((N + 1, NX))
    dLam = np.empty((N, NX))
    for k in range(N):
        dLam[k] = sol[NX * 2 * k : NX * (2 * k + 1)]
    for j in range(1, N + 1):
        if 2 * j - 1 < nb:
            dX[j] = sol[NX * (2 * j - 1) : NX * 2 * j]
    dU = np.empty((N, NU))
    for k in range(N):
        for r in range(NU):
            s = Rru[k, r]
            for c in range(NX):
                s += RinvS[k, r, c] * dX[k, c] + RinvBT[k, r, c] * dLam[k, c]
            dU[k, r] = -s
    return dX, dU, dLam
