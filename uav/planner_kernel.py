"""The compiled inner loops of the Newton coordination (`dcuav.uav.planner`), per stage, and
how they are made ready (`load_kernels`).

The kernels below, called from `dcuav.uav.planner._NewtonSolver`, which keeps the iteration logic
and the line search in Python:

* `kkt_residual`: every stage's Euler step and derivatives (the model's own compiled batch,
  `dcuav.common.domain.model_kernel.batch_terms`), then `kkt_blocks`: the residual blocks of
  the KKT conditions and the merit values.
* `condense`: the lower level. Each stage solves its own Newton system for its control
  (R_k du_k = -(ru_k + S_k dx_k + B_k^T dlam_k), R_k = Huu_k + cu I, a 4 x 4 LU with partial
  pivoting) and hands its sensitivities up as the blocks of the upper-level matrix, written
  straight into LAPACK's band storage with the right-hand side.
* `condense_stages`: the same stage solves, handing up the blocks themselves (Ahat_k, the
  6 x 6 block of Qhat_k, P_k) for
* `riccati_solve`: the upper level by a forward (dual) Riccati recursion over the stages, a
  block elimination that uses the block-tridiagonal structure (`riccati_factor`, the matrix
  part, then `riccati_apply` for a right-hand side); `riccati_defects` checks its solution.
  When the check fails (it pivots within blocks only and loses digits on badly conditioned
  steps), up to `REFINEMENTS` corrections of iterative refinement are solved with the same
  factors (vector work only); if it still fails, the step is computed again by `condense` and
* `band_solve`: the upper level in band storage, by banded Gaussian elimination with partial
  pivoting (LAPACK's dgbtf2 + dgbtrs algorithm).
* `back_substitute`: each stage recovers its control update from the coordination update.

Python calls two of them per iteration: `kkt_residual` (also per line-search trial) and
`newton_step`, which runs the others.

The recursion against the band LU (dcuav bench planner's sets, 2026-12-17, load 5-6 on the two
cores): the Newton step at N = 200 in about half the time, the whole plan at N = 200 in
0.73-0.75 x the band-only planner's time (two interleaved runs, 10 pairs); no change beyond the
noise at N = 10 and 50, where 15-40 % of the steps failed the check and were computed twice.
With iterative refinement (two corrections at most) the band LU computed 2 of 80 steps at
N = 10 (10 random pairs; 32 before) and none of 151 at N = 200, dt = 0.05 s (33 before); the
iterates and iteration counts are unchanged (the same forcing test accepts the steps).

The stages are independent in `condense` and `back_substitute` (the decomposition of the
method); they run one after another here because, compiled, a stage takes well under a
microsecond and threads would cost more than they save.

Compilation. numba compiles each kernel at its first use in a process unless its on-disk cache
(``cache=True``: ``__pycache__`` beside the source, or ``$NUMBA_CACHE_DIR``) holds it; from the
cache all of them load in ~0.4 s, mostly numba's own start. Compiling them took 30 s of CPU
(numba 0.68; per kernel, medians of three cold caches: `batch_terms` 5.5 s, the old
`kkt_residual` 5.5 s, `newton_step` 18.6 s) and takes 16 s now (4.2, `kkt_blocks` 1.6, 10.0 s):

* A slice assignment of arrays (``RinvS[k] = local[:, :NX]``) makes numba compile the formatting
  of its shape-mismatch message, ~7 s of `newton_step`'s 18.6 s. The kernels copy with loops.
* numba keys a cached function by its own file's modification time and size only. The old
  `kkt_residual` called `stage_terms`, so it carried its own copy of the model's equations: compiled
  a second time, and stale when ``model_kernel.py`` alone changed (the planner kept the old
  model's machine code). So `kkt_residual` is Python calling two kernels, the model's batch
  and `kkt_blocks`, and no kernel calls another file's (``tests/test_planner.py`` checks both).
  The second dispatch did not show in the plans' times (the two forms alternated in one
  process: +2 %, -11 %, -3 % at N = 10 and 50 with the hard terminal, N = 10 soft).
* Each kernel is compiled for the one signature its callers pass (`SIGNATURES`): a second one
  would be a second compilation in the middle of a run.
* `load_kernels` says on stderr that it compiles (first use), with each kernel's time, and
  compiles `newton_step` (13 s of CPU with its interpreter's start) in a helper process while
  this one compiles the rest (8 s) when a CPU is idle (`helper_wanted`): ~13 s instead of ~18
  on two idle cores (the parts' CPU times; these cores were never idle to time it, and with
  the load at 5 the helper made it slower, 32 s against 26 s, so it stays off then).
* Not used: numba's ahead-of-time compiler (``numba.pycc``: pending deprecation in 0.68, no
  replacement yet; it needs a C compiler at installation and makes the wheel platform-specific);
  shipping the cache (numba keys it by the source files' modification times, which an
  installation does not keep, and by the CPU's name and features); explicit signatures in the
  decorators (they compile at import, the same work); inlining the helpers into
  `newton_step` (``inline="always"``: no faster); a lower LLVM optimisation level
  (``NUMBA_OPT=0`` saved a third of the time and made plans ~15 times slower: most of the time
  is numba's own typing and lowering).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np
from numba import njit, types
from numba.core import config as numba_config
from numba.core import event

from dcuav.common.domain.model import DPSI, NU, NX, PSI
from dcuav.common.domain.model_kernel import BATCH_SIGNATURE, batch_terms

_JIT = {"cache": True, "error_model": "numpy", "nogil": True}
# Corrections of iterative refinement `newton_step` tries on a Riccati step that fails its
# check, before the band LU (each one a residual and a solve with the stored factors).
REFINEMENTS = 2


def kkt_residual(X, U, Lam, goal, dt, consts, cu, cT, soft):
    """KKT residual blocks at (X (N+1, 12), U (N, 4), Lam (N, 12)), lam_{k+1} = Lam[k].

    Returns (D (N, 12) = F(x_k, u_k) - x_{k+1}, ru (N, 4) = cu u_k + Fu_k^T lam_{k+1},
    rx (N-1, 12) = Fx_k^T lam_{k+1} - lam_k for k = 1..N-1, rN (12,) the soft terminal
    condition cT (x_N - goal) - lam_N (zeros when hard), Fx, Fu, Hxx, Hux, Huu (the
    derivatives of F and of lam_{k+1} . F), phi (squared 2-norm of all residuals), rmax
    (their max-abs)); phi = rmax = inf if anything is not finite.
    """
    F, Fx, Fu, Hxx, Hux, Huu = batch_terms(X[:-1], U, Lam, dt, True, 2, consts)
    D, ru, rx, rN, phi, rmax = kkt_blocks(X, U, Lam, goal, F, Fx, Fu, cu, cT, soft)
    return D, ru, rx, rN, Fx, Fu, Hxx, Hux, Huu, phi, rmax


@njit(**_JIT)
def kkt_blocks(X, U, Lam, goal, F, Fx, Fu, cu, cT, soft):
    """The residual blocks of `kkt_residual` from the stages' Euler steps F (N, 12) and
    their derivatives Fx (N, 12, 12), Fu (N, 12, 4): (D, ru, rx, rN, phi, rmax)."""
    N = U.shape[0]
    D = np.empty((N, NX))
    ru = np.empty((N, NU))
    rx = np.empty((max(N - 1, 0), NX))
    rN = np.zeros(NX)
    for k in range(N):
        for i in range(NX):
            D[k, i] = F[k, i] - X[k + 1, i]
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
    return D, ru, rx, rN, phi, rmax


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
        for r in range(NU):  # element loops: a slice assignment compiles a shape check
            for c in range(NX):
                RinvS[k, r, c] = local[r, c]
                RinvBT[k, r, c] = local[r, NX + c]
            Rru[k, r] = local[r, 2 * NX]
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
def _lu(M, piv):
    """LU with partial pivoting of the square M in place (L unit lower, U upper, the row swaps
    in piv); False if a pivot is exactly zero or not finite."""
    n = M.shape[0]
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(M[r, c]) > abs(M[p, c]):
                p = r
        piv[c] = p
        if not (M[p, c] != 0.0 and np.isfinite(M[p, c])):
            return False
        if p != c:
            for j in range(n):
                M[c, j], M[p, j] = M[p, j], M[c, j]
        inv = 1.0 / M[c, c]
        for r in range(c + 1, n):
            f = M[r, c] * inv
            M[r, c] = f
            if f != 0.0:
                for j in range(c + 1, n):
                    M[r, j] -= f * M[c, j]
    return True


@njit(**_JIT)
def _lu_solve(LU, piv, b):
    """Solve with the factors of `_lu` in place: b (n,) or (n, m) becomes the solution."""
    n = LU.shape[0]
    b2 = b.reshape((n, 1)) if b.ndim == 1 else b
    m = b2.shape[1]
    for c in range(n):  # the row swaps first: `_lu` swapped whole rows, multipliers included
        p = piv[c]
        if p != c:
            for j in range(m):
                b2[c, j], b2[p, j] = b2[p, j], b2[c, j]
    for c in range(n):
        for r in range(c + 1, n):
            f = LU[r, c]
            if f != 0.0:
                for j in range(m):
                    b2[r, j] -= f * b2[c, j]
    for c in range(n - 1, -1, -1):
        inv = 1.0 / LU[c, c]
        for j in range(m):
            s = b2[c, j]
            for k in range(c + 1, n):
                s -= LU[c, k] * b2[k, j]
            b2[c, j] = s * inv


@njit(**_JIT)
def riccati_solve(Ah, Qs, P, rd, rc, rN, cT, soft, qlo):
    """The upper-level system of `condense`, solved by a forward (dual) Riccati recursion: a
    block elimination in stage order that uses the block-tridiagonal structure instead of a
    band LU.

    The system (k = stage; dx_0 = 0, and dx_N = 0 for the hard terminal)::

        defect_k   (k = 0..N-1):  Ahat_k dx_k - P_k dlam_{k+1} - dx_{k+1} = rd_k
        costate_k  (k = 1..N-1):  -dlam_k + Qhat_k dx_k + Ahat_k^T dlam_{k+1} = rc_k
        soft terminal:            -dlam_N + cT dx_N = -rN

    Ah (N, 12, 12): Ahat_k (row 0 unused); Qs (N, nq, nq): the block of Qhat_k on the states
    qlo..11, outside which Qhat_k is structurally zero (row 0 unused); P (N, 12, 12):
    B R^-1 B^T; rd (N, 12), rc (N, 12) (row 0 unused), rN (12,).

    Forward: dx_k = -W_k dlam_k + c_k, with W_1 = P_0, c_1 = -rd_0 and, eliminating dlam_k
    through costate_k (M_k = I + Qhat_k W_k),
    W_{k+1} = P_k + Ahat_k W_k M_k^-1 Ahat_k^T and c_{k+1} = Ahat_k (c_k - W_k g_k) - rd_k,
    g_k = M_k^-1 (Qhat_k c_k - rc_k). As Qhat_k lives on nq states, M_k^-1 is applied through
    the nq x nq matrix Z_k = I + Qs_k W_k[qlo:, qlo:] (Woodbury):
    M_k^-1 v = v - E Z_k^-1 Qs_k (W_k v)[qlo:]. Terminal: W_N dlam_N = c_N (hard) or
    (I + cT W_N) dlam_N = cT c_N + rN (soft). Backward: dlam_k = M_k^-1 Ahat_k^T dlam_{k+1}
    + g_k, dx_k = -W_k dlam_k + c_k. Pivoting happens inside each block (Z_k, the terminal
    block), not across stages: `newton_step` falls back to the band LU when a block is
    singular (ok False).

    Returns (dLam (N, 12), dX (N+1, 12) with dx_0 = 0 and dx_N = 0 when hard, ok).
    """
    N = rd.shape[0]
    W, Z, zpiv, Mt, tpiv, ok = riccati_factor(Ah, Qs, P, cT, soft, qlo)
    if not ok:
        return np.zeros((N, NX)), np.zeros((N + 1, NX)), False
    return riccati_apply(Ah, Qs, W, Z, zpiv, Mt, tpiv, rd, rc, rN, cT, soft, qlo)


@njit(**_JIT)
def riccati_factor(Ah, Qs, P, cT, soft, qlo):
    """The matrix part of `riccati_solve`'s forward sweep: W_k (N+1, 12, 12), the LU factors
    of Z_k (N, nq, nq) with their pivots, and of the terminal block (W_N, or I + cT W_N when
    soft); ok False if a block is singular. Independent of the right-hand side: a second
    right-hand side (`riccati_apply`) costs only vector work, which iterative refinement uses."""
    N = P.shape[0]
    nq = NX - qlo
    W = np.empty((N + 1, NX, NX))
    Z = np.empty((N, nq, nq))
    zpiv = np.zeros((N, nq), np.int64)
    T = np.empty((nq, NX))
    Y = np.empty((NX, NX))
    AY = np.empty((NX, NX))
    Mt = np.empty((NX, NX))
    tpiv = np.zeros(NX, np.int64)
    cols = np.zeros((NX, NX), np.int64)  # per row of Ahat_k, its nonzero columns
    ncol = np.zeros(NX, np.int64)
    for r in range(NX):
        for j in range(NX):
            W[1, r, j] = P[0, r, j]
    for k in range(1, N):
        Wk = W[k]
        # Z_k = I + Qs W[qlo:, qlo:], factored; T = Z^-1 Qs W[qlo:, :]; Y = W - W[:, qlo:] T.
        Zk = Z[k]
        for r in range(nq):
            for j in range(nq):
                s = 1.0 if r == j else 0.0
                for t in range(nq):
                    s += Qs[k, r, t] * Wk[qlo + t, qlo + j]
                Zk[r, j] = s
        for r in range(nq):
            for j in range(NX):
                s = 0.0
                for t in range(nq):
                    s += Qs[k, r, t] * Wk[qlo + t, j]
                T[r, j] = s
        if not _lu(Zk, zpiv[k]):
            return W, Z, zpiv, Mt, tpiv, False
        _lu_solve(Zk, zpiv[k], T)
        for r in range(NX):
            for j in range(NX):
                s = Wk[r, j]
                for t in range(nq):
                    s -= Wk[r, qlo + t] * T[t, j]
                Y[r, j] = s
        # W_{k+1} = P_k + Ahat Y Ahat^T (Ahat is sparse: its nonzeros listed per row once, in
        # column order, so the sums are those of skipping the zeros), symmetrised.
        for r in range(NX):
            n = 0
            for t in range(NX):
                if Ah[k, r, t] != 0.0:
                    cols[r, n] = t
                    n += 1
            ncol[r] = n
        for r in range(NX):
            for j in range(NX):
                AY[r, j] = 0.0
            for q in range(ncol[r]):
                t = cols[r, q]
                a = Ah[k, r, t]
                for j in range(NX):
                    AY[r, j] += a * Y[t, j]
        Wn = W[k + 1]
        for r in range(NX):
            for j in range(r + 1):
                s = P[k, r, j]
                for q in range(ncol[j]):
                    t = cols[j, q]
                    s += AY[r, t] * Ah[k, j, t]
                Wn[r, j] = s
        for r in range(NX):
            for j in range(r + 1, NX):
                Wn[r, j] = Wn[j, r]
    for r in range(NX):
        for j in range(NX):
            if soft:
                Mt[r, j] = (1.0 if r == j else 0.0) + cT * W[N, r, j]
            else:
                Mt[r, j] = W[N, r, j]
    ok = _lu(Mt, tpiv)
    return W, Z, zpiv, Mt, tpiv, ok


@njit(**_JIT)
def riccati_apply(Ah, Qs, W, Z, zpiv, Mt, tpiv, rd, rc, rN, cT, soft, qlo):
    """`riccati_solve` for one right-hand side (rd, rc, rN) with the factors of
    `riccati_factor`: the forward sweep's vectors c_k, g_k, the terminal block, the backward
    sweep. Returns (dLam (N, 12), dX (N+1, 12), ok: every entry finite)."""
    N = rd.shape[0]
    nq = NX - qlo
    c = np.empty((N + 1, NX))
    g = np.empty((N, NX))
    v = np.empty(NX)
    e = np.empty(NX)
    wq = np.empty(nq)
    dLam = np.zeros((N, NX))
    dX = np.zeros((N + 1, NX))
    for r in range(NX):
        c[1, r] = -rd[0, r]
    for k in range(1, N):
        Wk = W[k]
        # h = Qhat c_k - rc_k, g = M^-1 h, e = c_k - W g, c_{k+1} = Ahat e - rd_k.
        for r in range(NX):
            v[r] = -rc[k, r]
        for r in range(nq):
            s = 0.0
            for t in range(nq):
                s += Qs[k, r, t] * c[k, qlo + t]
            v[qlo + r] += s
        _apply_minv(Wk, Z[k], zpiv[k], Qs[k], qlo, v, wq)
        for r in range(NX):
            g[k, r] = v[r]
        for r in range(NX):
            s = c[k, r]
            for j in range(NX):
                s -= Wk[r, j] * v[j]
            e[r] = s
        for r in range(NX):
            s = -rd[k, r]
            for j in range(NX):
                a = Ah[k, r, j]
                if a != 0.0:
                    s += a * e[j]
            c[k + 1, r] = s
    lam = np.empty(NX)
    for r in range(NX):
        lam[r] = cT * c[N, r] + rN[r] if soft else c[N, r]
    _lu_solve(Mt, tpiv, lam)
    for r in range(NX):
        dLam[N - 1, r] = lam[r]
    if soft:
        for r in range(NX):
            s = c[N, r]
            for j in range(NX):
                s -= W[N, r, j] * lam[j]
            dX[N, r] = s
    for k in range(N - 1, 0, -1):
        for r in range(NX):  # v = Ahat_k^T dlam_{k+1}
            s = 0.0
            for j in range(NX):
                a = Ah[k, j, r]
                if a != 0.0:
                    s += a * dLam[k, j]
            v[r] = s
        _apply_minv(W[k], Z[k], zpiv[k], Qs[k], qlo, v, wq)
        for r in range(NX):
            dLam[k - 1, r] = v[r] + g[k, r]
        for r in range(NX):
            s = c[k, r]
            for j in range(NX):
                s -= W[k, r, j] * dLam[k - 1, j]
            dX[k, r] = s
    ok = True
    for k in range(N):
        for r in range(NX):
            if not (np.isfinite(dLam[k, r]) and np.isfinite(dX[k + 1, r])):
                ok = False
    return dLam, dX, ok


@njit(**_JIT)
def riccati_residual(Ah, Qs, P, rd, rc, rN, cT, soft, qlo, dLam, dX):
    """(max-abs residual of the system of `riccati_solve` at (dLam, dX), max-abs of its
    right-hand side): the a-posteriori check of a step."""
    _, _, _, worst, scale = riccati_defects(Ah, Qs, P, rd, rc, rN, cT, soft, qlo, dLam, dX)
    return worst, scale


@njit(**_JIT)
def riccati_defects(Ah, Qs, P, rd, rc, rN, cT, soft, qlo, dLam, dX):
    """The residual of the system of `riccati_solve` at (dLam, dX), left-hand side minus
    right-hand side, by block: (Rd (N, 12), Rc (N, 12), RN (12,), its max-abs, the right-hand
    side's max-abs). The correction of iterative refinement solves the system with the
    right-hand side (-Rd, -Rc, RN) (the soft row is written -dlam_N + cT dx_N = -rN)."""
    N = rd.shape[0]
    nq = NX - qlo
    Rd = np.zeros((N, NX))
    Rc = np.zeros((N, NX))
    RN = np.zeros(NX)
    worst, scale = 0.0, 0.0
    for k in range(N):
        for r in range(NX):  # defect_k
            s = -rd[k, r] - dX[k + 1, r]
            for j in range(NX):
                s -= P[k, r, j] * dLam[k, j]
                if k > 0:
                    s += Ah[k, r, j] * dX[k, j]
            Rd[k, r] = s
            worst = max(worst, abs(s))
            scale = max(scale, abs(rd[k, r]))
        if k == 0:
            continue
        for r in range(NX):  # costate_k
            s = -rc[k, r] - dLam[k - 1, r]
            for j in range(NX):
                s += Ah[k, j, r] * dLam[k, j]
            if r >= qlo:
                for t in range(nq):
                    s += Qs[k, r - qlo, t] * dX[k, qlo + t]
            Rc[k, r] = s
            worst = max(worst, abs(s))
            scale = max(scale, abs(rc[k, r]))
    if soft:
        for r in range(NX):
            s = rN[r] - dLam[N - 1, r] + cT * dX[N, r]
            RN[r] = s
            worst = max(worst, abs(s))
            scale = max(scale, abs(rN[r]))
    if not np.isfinite(worst):
        worst = np.inf
    return Rd, Rc, RN, worst, scale


@njit(**_JIT)
def _apply_minv(Wk, Zlu, zpiv, Qs, qlo, v, wq):
    """v <- M^-1 v for M = I + E Qs E^T W (Woodbury): v - E Z^-1 Qs (W v)[qlo:]."""
    nq = NX - qlo
    y = np.empty(nq)
    for r in range(nq):
        s = 0.0
        for j in range(NX):
            s += Wk[qlo + r, j] * v[j]
        y[r] = s
    for r in range(nq):
        s = 0.0
        for t in range(nq):
            s += Qs[r, t] * y[t]
        wq[r] = s
    _lu_solve(Zlu, zpiv, wq)
    for r in range(nq):
        v[qlo + r] -= wq[r]


@njit(**_JIT)
def condense_stages(D, ru, rx, A, B, Q, S, Huu, cu, yaw_shift, qlo):
    """The lower level for `riccati_solve`: every stage's 4 x 4 solve (as in `condense`) and its
    blocks Ahat_k, Qs_k (the qlo..11 block of Qhat_k, yaw shift included), P_k and the
    right-hand sides rd_k, rc_k. Returns (Ah, Qs, P, rd, rc, RinvS, RinvBT, Rru, ok)."""
    N = ru.shape[0]
    nq = NX - qlo
    Ah = np.zeros((N, NX, NX))
    Qs = np.zeros((N, nq, nq))
    P = np.empty((N, NX, NX))
    rd = np.empty((N, NX))
    rc = np.zeros((N, NX))
    RinvS, RinvBT, Rru = np.empty((N, NU, NX)), np.empty((N, NU, NX)), np.empty((N, NU))
    R = np.empty((NU, NU))
    local = np.empty((NU, 2 * NX + 1))
    for k in range(N):
        for r in range(NU):
            for cc in range(NU):
                R[r, cc] = Huu[k, r, cc] + (cu if r == cc else 0.0)
            for cc in range(NX):
                local[r, cc] = S[k, r, cc]
                local[r, NX + cc] = B[k, cc, r]
            local[r, 2 * NX] = ru[k, r]
        if not _solve4(R, local):
            return Ah, Qs, P, rd, rc, RinvS, RinvBT, Rru, False
        for r in range(NU):
            for cc in range(NX):
                RinvS[k, r, cc] = local[r, cc]
                RinvBT[k, r, cc] = local[r, NX + cc]
            Rru[k, r] = local[r, 2 * NX]
        for r in range(NX):
            s = -D[k, r]
            for j in range(NU):
                s += B[k, r, j] * Rru[k, j]
            rd[k, r] = s
            for cc in range(NX):
                v = 0.0
                for j in range(NU):
                    v += B[k, r, j] * RinvBT[k, j, cc]
                P[k, r, cc] = v
        if k == 0:
            continue
        for r in range(NX):
            for cc in range(NX):
                v = A[k, r, cc]
                for j in range(NU):
                    v -= B[k, r, j] * RinvS[k, j, cc]
                Ah[k, r, cc] = v
            s = -rx[k - 1, r]
            for j in range(NU):
                s += S[k, j, r] * Rru[k, j]
            rc[k, r] = s
        for r in range(nq):
            for cc in range(nq):
                v = Q[k, qlo + r, qlo + cc]
                for j in range(NU):
                    v -= S[k, j, qlo + r] * RinvS[k, j, qlo + cc]
                Qs[k, r, cc] = v
        Qs[k, PSI - qlo, PSI - qlo] += yaw_shift
        Qs[k, DPSI - qlo, DPSI - qlo] += yaw_shift
    return Ah, Qs, P, rd, rc, RinvS, RinvBT, Rru, True


@njit(**_JIT)
def newton_step(D, ru, rx, rN, A, B, Q, S, Huu, cu, cT, soft, yaw_shift, kl, qlo, forcing):
    """The whole Newton step: `condense_stages`, `riccati_solve`, `back_substitute`, then a check
    of the upper-level solution: it is kept if its residual is at most `forcing` times the
    right-hand side's (max-abs; an inexact Newton step, quadratic convergence kept when the
    caller's forcing term shrinks with the KKT residual). Otherwise (a singular block, or a
    recursion that lost too many digits: it pivots within blocks only) the step is computed
    again by `condense`, `band_solve` (partial pivoting across stages) and `back_substitute`.
    Returns (dX (N+1, 12), dU (N, 4), dLam (N, 12), ok, banded); ok is False when a stage's
    R_k or the upper-level matrix is singular, banded True when the band LU gave the step."""
    N = ru.shape[0]
    Ah, Qs, P, rd, rc, RinvS, RinvBT, Rru, ok = condense_stages(
        D, ru, rx, A, B, Q, S, Huu, cu, yaw_shift, qlo
    )
    if not ok:
        return np.zeros((N + 1, NX)), np.zeros((N, NU)), np.zeros((N, NX)), False, False
    W, Z, zpiv, Mt, tpiv, ok = riccati_factor(Ah, Qs, P, cT, soft, qlo)
    dLam, dX = np.zeros((N, NX)), np.zeros((N + 1, NX))
    if ok:
        dLam, dX, ok = riccati_apply(Ah, Qs, W, Z, zpiv, Mt, tpiv, rd, rc, rN, cT, soft, qlo)
    for refinement in range(REFINEMENTS + 1):
        if not ok:
            break
        Rd, Rc, RN, worst, scale = riccati_defects(Ah, Qs, P, rd, rc, rN, cT, soft, qlo, dLam, dX)
        if worst <= forcing * scale:
            dU = _controls(dX, dLam, RinvS, RinvBT, Rru)
            return dX, dU, dLam, True, False
        if refinement == REFINEMENTS or not worst < np.inf:
            break
        for k in range(N):  # iterative refinement: the correction from the same factors
            for r in range(NX):
                Rd[k, r] = -Rd[k, r]
                Rc[k, r] = -Rc[k, r]
        eLam, eX, ok = riccati_apply(Ah, Qs, W, Z, zpiv, Mt, tpiv, Rd, Rc, RN, cT, soft, qlo)
        for k in range(N):
            for r in range(NX):
                dLam[k, r] += eLam[k, r]
                dX[k + 1, r] += eX[k + 1, r]
    ab, rhs, RinvS, RinvBT, Rru, ok = condense(
        D, ru, rx, rN, A, B, Q, S, Huu, cu, cT, soft, yaw_shift, kl
    )
    if ok:
        ok = band_solve(ab, rhs, kl, kl)
    if not ok:  # nothing to back-substitute from: zeros, flagged
        return np.zeros((N + 1, NX)), np.zeros((N, NU)), np.zeros((N, NX)), False, True
    dX, dU, dLam = back_substitute(rhs, RinvS, RinvBT, Rru)
    return dX, dU, dLam, True, True


@njit(**_JIT)
def _controls(dX, dLam, RinvS, RinvBT, Rru):
    """du_k = -(R^-1 ru_k + R^-1 S_k dx_k + R^-1 B_k^T dlam_{k+1}), every stage."""
    N = Rru.shape[0]
    dU = np.empty((N, NU))
    for k in range(N):
        for r in range(NU):
            s = Rru[k, r]
            for cc in range(NX):
                s += RinvS[k, r, cc] * dX[k, cc] + RinvBT[k, r, cc] * dLam[k, cc]
            dU[k, r] = -s
    return dU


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
        for i in range(NX):
            dLam[k, i] = sol[NX * 2 * k + i]
    for j in range(1, N + 1):
        if 2 * j - 1 < nb:
            for i in range(NX):
                dX[j, i] = sol[NX * (2 * j - 1) + i]
    dU = np.empty((N, NU))
    for k in range(N):
        for r in range(NU):
            s = Rru[k, r]
            for c in range(NX):
                s += RinvS[k, r, c] * dX[k, c] + RinvBT[k, r, c] * dLam[k, c]
            dU[k, r] = -s
    return dX, dU, dLam


# ---------------------------------------------------------------------------------------------
# Making the kernels ready: from numba's cache, or compiled (announced, in parallel).
_F8 = types.float64
_A1, _A2, _A3 = (types.Array(_F8, ndim, "C") for ndim in (1, 2, 3))
_STEP_ARRAYS = (_A2, _A2, _A2, _A1, *(_A3,) * 5)  # newton_step's D, ru, rx, rN, A, B, Q, S, Huu
# The one signature each kernel is called with: fresh, writable C arrays of float64 (the model's
# constants read-only), Python floats, bools and ints (`dcuav.uav.planner._NewtonSolver`).
SIGNATURES = {
    "batch_terms": BATCH_SIGNATURE,
    "kkt_blocks": (_A2, _A2, _A2, _A1, _A2, _A3, _A3, _F8, _F8, types.boolean),
    "newton_step": (*_STEP_ARRAYS, _F8, _F8, types.boolean, _F8, types.int64, types.int64, _F8),
}
_KERNELS = {"batch_terms": batch_terms, "kkt_blocks": kkt_blocks, "newton_step": newton_step}
_WHAT = {
    "batch_terms": "the model's equations",
    "kkt_blocks": "the KKT residual",
    "newton_step": "the Newton step",
}
HELPED = "newton_step"  # compiled in a helper process while this one compiles the others
FIRST_USE = "dcuav: compiling the planner's kernels (first use, about 20 s; cached afterwards)..."
HELPER_TIMEOUT_S = 600.0


def stderr_line(text: str) -> None:
    """The default progress of `load_kernels`: one line on stderr."""
    print(text, file=sys.stderr, flush=True)


class _Compiling(event.Listener):
    """numba's ``numba:compile`` events while `load_kernels` runs (a compilation starts only on
    a cache miss): announces the first one, starts the helper process, times each kernel."""

    def __init__(self, progress: Callable[[str], None] | None, helper: bool) -> None:
        self.progress = progress or (lambda text: None)
        self.helper_allowed = helper
        self.helper: subprocess.Popen | None = None
        self.helper_started = 0.0
        self.compiled = False  # some kernel was compiled (not loaded from the cache)
        self._depth = 0
        self._started = 0.0

    def on_start(self, ev) -> None:
        self._depth += 1
        if self._depth > 1:
            return  # a callee or one of numba's own implementations: part of the kernel
        self._started = time.perf_counter()
        if not self.compiled:
            self.compiled = True
            self.progress(FIRST_USE)
            if self.helper_allowed:
                self.helper = _start_helper()
                self.helper_started = time.perf_counter()

    def on_end(self, ev) -> None:
        self._depth -= 1
        if self._depth == 0:
            name = ev.data["dispatcher"].py_func.__name__
            seconds = time.perf_counter() - self._started
            self.progress(f"dcuav:   {_WHAT.get(name, name)} ({name}): {seconds:.1f} s")

    def wait_helper(self) -> None:
        """Until the helper has compiled its kernel into the cache (or failed: then this
        process compiles it, announced as any other)."""
        helper, self.helper = self.helper, None
        if helper is None:
            return
        try:
            _, err = helper.communicate(timeout=HELPER_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            helper.kill()
            _, err = helper.communicate()
            err = f"no result after {HELPER_TIMEOUT_S:g} s"
        except BaseException:
            helper.kill()
            helper.wait()
            raise
        seconds = time.perf_counter() - self.helper_started
        if helper.returncode == 0:
            what = _WHAT[HELPED]
            self.progress(f"dcuav:   {what} ({HELPED}, in a helper process): {seconds:.1f} s")
        else:
            tail = err.strip().splitlines()[-1:] or ["no message"]
            self.progress(f"dcuav:   the helper process failed ({tail[0]}): compiling here")


def _start_helper() -> subprocess.Popen:
    """``python -m dcuav.uav.planner_kernel --only newton_step``: compiles it into numba's
    cache (the same one: the environment is inherited) and exits."""
    return subprocess.Popen(
        [sys.executable, "-m", "dcuav.uav.planner_kernel", "--only", HELPED],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def helper_wanted(cpus: int | None = None, load: float | None = None) -> bool:
    """Whether a helper process would shorten a compilation: two CPUs or more for this
    process (`cpus`, default its affinity) with one of them idle (`load`, default the
    1-minute load average). On two cores busy with other work (load 5), the helper made the
    compilation slower (a second interpreter to start, no CPU to run it on)."""
    if cpus is None:
        try:
            cpus = len(os.sched_getaffinity(0))
        except AttributeError:  # not Linux
            cpus = os.cpu_count() or 1
    if load is None:
        try:
            load = os.getloadavg()[0]
        except OSError:  # unknown: assume idle
            load = 0.0
    return cpus >= 2 and load <= cpus - 1


def load_kernels(
    progress: Callable[[str], None] | None = stderr_line, *, helper: bool | None = None
) -> float:
    """Make every kernel of the model and the planner ready for the signatures they are called
    with (`SIGNATURES`): loaded from numba's on-disk cache (~0.4 s in all, mostly numba's own
    start), or compiled and cached (15-20 s); returns the seconds it took. Calls after the
    first return at once. Call it before importing `dcuav.uav.planner` (whose import
    evaluates the model).

    progress: called with each line to show when something is compiled (default: stderr):
    first `FIRST_USE`, then each kernel and its time. helper: compile `newton_step` in a helper
    process meanwhile (default: `helper_wanted`)."""
    t0 = time.perf_counter()
    if helper is None:
        helper = helper_wanted()
    listener = _Compiling(progress, helper)
    with event.install_listener("numba:compile", listener):
        try:
            for name, kernel in _KERNELS.items():
                if name == HELPED:
                    listener.wait_helper()
                    listener.helper_allowed = False  # from here on, this process compiles it
                kernel.compile(SIGNATURES[name])
        finally:
            if listener.helper is not None:  # interrupted: do not leave it behind
                listener.helper.kill()
                listener.helper.wait()
    seconds = time.perf_counter() - t0
    if listener.compiled:
        where = numba_config.CACHE_DIR or "__pycache__ beside the sources"
        listener.progress(f"dcuav: kernels ready in {seconds:.1f} s (cached in {where})")
    return seconds


def main(argv: list[str] | None = None) -> int:
    """``python -m dcuav.uav.planner_kernel [--only NAME]``: make the kernels ready (all, or
    the one named: the helper of `load_kernels`)."""
    args = sys.argv[1:] if argv is None else argv
    if args[:1] == ["--only"] and len(args) == 2 and args[1] in _KERNELS:
        _KERNELS[args[1]].compile(SIGNATURES[args[1]])
        return 0
    if args:
        print(f"usage: python -m dcuav.uav.planner_kernel [--only {'|'.join(_KERNELS)}]",
              file=sys.stderr)  # fmt: skip
        return 2
    load_kernels()
    return 0


if __name__ == "__main__":
    # Run as a script, this file is the module ``__main__``, not `dcuav.uav.planner_kernel`:
    # the kernels compiled and cached must be the package's own (the same cache entries every
    # process loads), so the work is done by the imported module.
    from dcuav.uav import planner_kernel

    sys.exit(planner_kernel.main())
