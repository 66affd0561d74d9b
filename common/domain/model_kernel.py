"""The model's equations and their derivatives, compiled (numba), one stage at a time.

`dcuav.common.domain.model` is the model's public face (layout, parameters, `dynamics`,
`euler_step`, `jacobians`, ...); every one of them evaluates the equations here, and the planner's
Newton iteration (`dcuav.uav.planner_kernel`) calls `stage_terms` straight from its own compiled
loop, so the equations exist once. Why compiled: the planner evaluates them for 10-50 stages some
ten times per plan, and as numpy array expressions that costs ~60 calls of a few microseconds each
per evaluation, whatever the stage count; compiled scalar code does one stage in well under a
microsecond. Compiled functions are cached on disk (numba ``cache=True``) so a new process loads
them instead of compiling them again.

A negative squared rotor speed gives NaN in Omega and in every term that involves it (never
clipped), a zero one an infinite slope (``error_model="numpy"``: no exception on division by
zero); the planner rejects such a step.

`consts` is the float64 vector of `model_constants` (below); the formulas are those of the
`dcuav.common.domain.model` docstring, with c1 = (Iy - Iz)/Ix, c2 = (Iz - Ix)/Iy, c3 = (Ix - Iy)/Iz.
"""

from __future__ import annotations

import numpy as np
from numba import njit, types

# Layout of the constants vector (see `dcuav.common.domain.model.model_constants`).
C_M, C_G, C_C1, C_C2, C_C3, C_IIX, C_IIY, C_IIZ, C_GYRO_X, C_GYRO_Y = range(10)
C_ROTOR = 10  # 16 entries: G (4, 4) row-major, w_i^2 = (G @ u)_i
N_CONSTS = C_ROTOR + 16
OMEGA_SIGNS = (-1.0, -1.0, 1.0, 1.0)  # Omega = w2 + w3 - w1 - w4 over the rotor speeds

_JIT = {"cache": True, "error_model": "numpy", "nogil": True}
# The one signature `batch_terms` is called with: fresh writable C arrays (`dcuav.common.domain.
# model._terms`, the planner's residual), the constants read-only (`model_constants`).
_C2 = types.Array(types.float64, 2, "C")
BATCH_SIGNATURE = (_C2, _C2, _C2, types.float64, types.boolean, types.int64,
                   types.Array(types.float64, 1, "C", readonly=True))  # fmt: skip


@njit(**_JIT)
def _omega(u, consts, order, domega, ddomega):
    """Omega(u) = sum_i s_i sqrt(a_i), a = G u; fills its gradient (order >= 1) and Hessian
    (order >= 2) into the given (4,) and (4, 4) arrays."""
    omega = 0.0
    for i in range(4):
        a = 0.0
        for j in range(4):
            a += consts[C_ROTOR + 4 * i + j] * u[j]
        r = np.sqrt(a) if a >= 0 else np.nan
        s = OMEGA_SIGNS[i]
        omega += s * r
        if order >= 1:
            g1 = s / (2.0 * r)  # d sqrt(a)/da
            for j in range(4):
                domega[j] += g1 * consts[C_ROTOR + 4 * i + j]
        if order >= 2:
            g2 = -s / (4.0 * r * r * r)
            for j in range(4):
                gj = consts[C_ROTOR + 4 * i + j]
                for k in range(4):
                    ddomega[j, k] += g2 * gj * consts[C_ROTOR + 4 * i + k]
    return omega


@njit(**_JIT)
def stage_terms(x, u, lam, dt, euler, order, consts, xd, fx, fu, hxx, hux, huu):
    """One stage: x_dot (12,) into `xd` and, up to `order`, df/dx into `fx` (12, 12), df/du
    into `fu` (12, 4) and the Hessian blocks of lam . f into `hxx` (12, 12), `hux` (4, 12),
    `huu` (4, 4). With `euler` these are of the Euler step F = x + dt f instead.

    The output arrays must hold zeros on entry (only the structural nonzeros are written).
    """
    m, g = consts[C_M], consts[C_G]
    c1, c2, c3 = consts[C_C1], consts[C_C2], consts[C_C3]
    gx, gy = consts[C_GYRO_X], consts[C_GYRO_Y]
    sph, cph = np.sin(x[6]), np.cos(x[6])
    sth, cth = np.sin(x[7]), np.cos(x[7])
    sps, cps = np.sin(x[8]), np.cos(x[8])
    r0, r1, r2 = x[9], x[10], x[11]  # dphi, dtheta, dpsi
    u1m = u[0] / m
    domega = np.zeros(4)
    ddomega = np.zeros((4, 4))
    omega = _omega(u, consts, order, domega, ddomega)
    # Thrust direction t = R(phi, theta, psi) e3 = (a, b, cc).
    a = sth * cph * cps + sph * sps
    b = sth * cph * sps - sph * cps
    cc = cth * cph
    for i in range(3):
        xd[i] = x[3 + i]
        xd[6 + i] = x[9 + i]
    xd[3] = u1m * a
    xd[4] = u1m * b
    xd[5] = u1m * cc - g
    xd[9] = c1 * r1 * r2 + gx * r1 * omega + u[1] * consts[C_IIX]
    xd[10] = c2 * r0 * r2 + gy * r0 * omega + u[2] * consts[C_IIY]
    xd[11] = c3 * r0 * r1 + u[3] * consts[C_IIZ]
    h = dt if euler else 1.0
    if euler:
        for i in range(12):
            xd[i] = x[i] + dt * xd[i]
    if order < 1:
        return
    # d t / d(phi, theta, psi), rows a, b, cc.
    da0, da1, da2 = -sth * sph * cps + cph * sps, cth * cph * cps, -sth * cph * sps + sph * cps
    db0, db1, db2 = -sth * sph * sps - cph * cps, cth * cph * sps, sth * cph * cps + sph * sps
    dc0, dc1 = -cth * sph, -sth * cph
    for i in range(3):
        fx[i, 3 + i] = h
        fx[6 + i, 9 + i] = h
    fx[3, 6], fx[3, 7], fx[3, 8] = h * u1m * da0, h * u1m * da1, h * u1m * da2
    fx[4, 6], fx[4, 7], fx[4, 8] = h * u1m * db0, h * u1m * db1, h * u1m * db2
    fx[5, 6], fx[5, 7] = h * u1m * dc0, h * u1m * dc1
    fx[9, 10], fx[9, 11] = h * (c1 * r2 + gx * omega), h * c1 * r1
    fx[10, 9], fx[10, 11] = h * (c2 * r2 + gy * omega), h * c2 * r0
    fx[11, 9], fx[11, 10] = h * c3 * r1, h * c3 * r0
    if euler:
        for i in range(12):
            fx[i, i] += 1.0
    fu[3, 0], fu[4, 0], fu[5, 0] = h * a / m, h * b / m, h * cc / m
    for j in range(4):
        fu[9, j] = h * gx * r1 * domega[j]
        fu[10, j] = h * gy * r0 * domega[j]
    fu[9, 1] += h * consts[C_IIX]
    fu[10, 2] += h * consts[C_IIY]
    fu[11, 3] += h * consts[C_IIZ]
    if order < 2:
        return
    lv0, lv1, lv2 = lam[3] / m, lam[4] / m, lam[5] / m
    lr0, lr1, lr2 = lam[9], lam[10], lam[11]
    # Second angle derivatives of t (pp, tt, ss, pt, ps, ts) weighted by u1 lam_v / m.
    w_pp = -lv0 * a - lv1 * b - lv2 * cc
    w_tt = -(lv0 * cps + lv1 * sps) * sth * cph - lv2 * cc
    w_ss = -lv0 * a - lv1 * b
    w_pt = -(lv0 * cps + lv1 * sps) * cth * sph + lv2 * sth * sph
    w_ps = lv0 * (sth * sph * sps + cph * cps) + lv1 * (-sth * sph * cps + cph * sps)
    w_ts = (-lv0 * sps + lv1 * cps) * cth * cph
    hu = h * u[0]
    hxx[6, 6], hxx[7, 7], hxx[8, 8] = hu * w_pp, hu * w_tt, hu * w_ss
    hxx[6, 7] = hxx[7, 6] = hu * w_pt
    hxx[6, 8] = hxx[8, 6] = hu * w_ps
    hxx[7, 8] = hxx[8, 7] = hu * w_ts
    # Bilinear rate products of the rotational rows.
    hxx[10, 11] = hxx[11, 10] = h * lr0 * c1
    hxx[9, 11] = hxx[11, 9] = h * lr1 * c2
    hxx[9, 10] = hxx[10, 9] = h * lr2 * c3
    # u1 with the angles (through t), and the gyroscopic Omega(u) with the rates.
    hux[0, 6] = h * (lv0 * da0 + lv1 * db0 + lv2 * dc0)
    hux[0, 7] = h * (lv0 * da1 + lv1 * db1 + lv2 * dc1)
    hux[0, 8] = h * (lv0 * da2 + lv1 * db2)
    for j in range(4):
        hux[j, 10] = h * lr0 * gx * domega[j]
        hux[j, 9] = h * lr1 * gy * domega[j]
    wg = h * (lr0 * gx * r1 + lr1 * gy * r0)
    for j in range(4):
        for k in range(4):
            huu[j, k] = wg * ddomega[j, k]


@njit(**_JIT)
def batch_terms(x, u, lam, dt, euler, order, consts):
    """`stage_terms` over a batch: x (n, 12), u (n, 4), lam (n, 12) (unused below order 2).

    Returns (xd (n, 12), fx, fu, hxx, hux, huu); arrays beyond `order` have length 0.
    """
    n = x.shape[0]
    nd = n if order >= 1 else 0
    nh = n if order >= 2 else 0
    xd = np.zeros((n, 12))
    fx, fu = np.zeros((nd, 12, 12)), np.zeros((nd, 12, 4))
    hxx, hux, huu = np.zeros((nh, 12, 12)), np.zeros((nh, 4, 12)), np.zeros((nh, 4, 4))
    d12, d4, h4, hh = np.zeros((12, 12)), np.zeros((12, 4)), np.zeros((4, 12)), np.zeros((4, 4))
    for i in range(n):
        if order >= 2:
            stage_terms(x[i], u[i], lam[i], dt, euler, order, consts, xd[i], fx[i], fu[i],
                        hxx[i], hux[i], huu[i])  # fmt: skip
        elif order == 1:
            stage_terms(x[i], u[i], lam[i], dt, euler, order, consts, xd[i], fx[i], fu[i],
                        d12, h4, hh)  # fmt: skip
        else:
            stage_terms(x[i], u[i], lam[i], dt, euler, order, consts, xd[i], d12, d4, d12, h4, hh)
    return xd, fx, fu, hxx, hux, huu
