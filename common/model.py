"""The quadrotor model of the paper (SPEC section 1), written once for every user.

The planner (`uav.planner`), the simulator and the GCU all import this module. Everything is
vectorised over leading axes: `x` is `(..., 12)`, `u` is `(..., 4)`.

State layout (earth frame, SI units, angles in rad)::

    index  0  1  2  3   4   5   6    7      8    9     10      11
    name   x  y  z  vx  vy  vz  phi  theta  psi  dphi  dtheta  dpsi

Control layout: ``u = [u1, u2, u3, u4]`` = thrust (N), roll, pitch and yaw torque (N m).

Equations (SPEC section 1, the paper's misprints corrected)::

    x_ddot     = u1 (S_th C_ph C_ps + S_ph S_ps) / m
    y_ddot     = u1 (S_th C_ph S_ps - S_ph C_ps) / m
    z_ddot     = u1 C_th C_ph / m - g
    phi_ddot   = ((Iy - Iz) dtheta dpsi - Ir dtheta Omega + u2) / Ix
    theta_ddot = ((Iz - Ix) dphi dpsi   + Ir dphi Omega   + u3) / Iy
    psi_ddot   = ((Ix - Iy) dphi dtheta                   + u4) / Iz
    Omega      = w2 + w3 - w1 - w4   (signed rotor speeds from `rotor_speeds`)

Euler-angle rates are taken equal to body rates (the paper's small-angle assumption).
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass

import numpy as np

# ---------------------------------------------------------------------------------------------
# Layout: the only place where the 12 states and 4 controls are named.
STATE_NAMES = (
    "x_m", "y_m", "z_m", "vx_mps", "vy_mps", "vz_mps",
    "phi_rad", "theta_rad", "psi_rad", "dphi_radps", "dtheta_radps", "dpsi_radps",
)  # fmt: skip
CONTROL_NAMES = ("u1_N", "u2_Nm", "u3_Nm", "u4_Nm")
ROTOR_NAMES = ("w1_radps", "w2_radps", "w3_radps", "w4_radps")
NX = len(STATE_NAMES)
NU = len(CONTROL_NAMES)
POS = slice(0, 3)
VEL = slice(3, 6)
ANG = slice(6, 9)
RATE = slice(9, 12)
PHI, THETA, PSI = 6, 7, 8  # single components where a formula needs one
DPHI, DTHETA, DPSI = 9, 10, 11
VZ = 5


@dataclass(frozen=True)
class Params:
    """Physical parameters of the quadrotor (Table 1 of the paper).

    m: mass (kg); g: gravity (m/s^2); l: arm length (m); Ix, Iy, Iz: body inertias (kg m^2);
    Ir: rotor inertia (kg m^2); k: lift constant; d: drag constant (u1 = k sum w_i^2,
    u4 = d (w4^2 + w2^2 - w3^2 - w1^2)).
    """

    name: str
    m: float
    g: float
    l: float  # noqa: E741 - the paper's symbol for the arm length
    Ix: float
    Iy: float
    Iz: float
    Ir: float
    k: float
    d: float

    def __post_init__(self) -> None:
        for field in ("m", "g", "l", "Ix", "Iy", "Iz", "k", "d"):
            value = getattr(self, field)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"parameter {field} must be finite and > 0, got {value!r}")
        if not (np.isfinite(self.Ir) and self.Ir >= 0):
            raise ValueError(f"parameter Ir must be finite and >= 0, got {self.Ir!r}")

    @property
    def hover_thrust_N(self) -> float:
        return self.m * self.g

    def values(self) -> dict[str, float]:
        """The numeric values, as they go into JSON output and recordings."""
        out = asdict(self)
        out.pop("name")
        return out


# Named parameter sets. Each ambiguous reading of Table 1 is decided here, once.
PARAM_SETS: dict[str, Params] = {
    # Table 1 as printed, with the one correction the extraction forces: the inertia exponents
    # lost their minus sign (2e3 kg m^2 for a 0.5 kg vehicle is impossible), so 2e-3, 2.9e-3,
    # 4.8e-3 and 2.02e-5. k and d are taken literally (3.74 and 1.31, decimal commas read as
    # points): the paper gives them no exponent and no unit. With them the rotor speeds of
    # Fig. 7 are of order 0.6 rad/s.
    "paper": Params("paper", m=0.5, g=9.8, l=0.2, Ix=2e-3, Iy=2.9e-3, Iz=4.8e-3, Ir=2.02e-5,
                    k=3.74, d=1.31),
    # The same inertias with k and d read as having lost an exponent as well (3.74e-5 N s^2,
    # 1.31e-6 N m s^2, typical of a small quadrotor): rotor speeds of order 180 rad/s. The
    # optimal J1 of Case 1 is the same to 1e-10 (SPEC section 6): Omega enters only through Ir.
    "paper-si": Params("paper-si", m=0.5, g=9.8, l=0.2, Ix=2e-3, Iy=2.9e-3, Iz=4.8e-3,
                       Ir=2.02e-5, k=3.74e-5, d=1.31e-6),
}  # fmt: skip


def get_params(name: str | Params) -> Params:
    """Resolve a parameter-set name (or pass a `Params` through)."""
    if isinstance(name, Params):
        return name
    try:
        return PARAM_SETS[name]
    except KeyError:
        known = ", ".join(sorted(PARAM_SETS))
        raise ValueError(f"unknown parameter set {name!r} (known: {known})") from None


# ---------------------------------------------------------------------------------------------
# Rotor speeds. a_i = G_i . u are the squared rotor speeds (SPEC section 1).
@functools.lru_cache(maxsize=32)
def _rotor_matrix(p: Params) -> np.ndarray:
    """G (4, 4) with w_i^2 = (G @ u)_i (cached per parameter set; read-only)."""
    lk = p.l * p.k
    G = 0.25 * np.array(
        [
            [1 / p.k, 0.0, -2 / lk, -1 / p.d],
            [1 / p.k, -2 / lk, 0.0, 1 / p.d],
            [1 / p.k, 0.0, 2 / lk, -1 / p.d],
            [1 / p.k, 2 / lk, 0.0, 1 / p.d],
        ]
    )
    G.setflags(write=False)
    return G


ROTOR_SIGNS = np.array([1.0, -1.0, 1.0, -1.0])  # rotors 1, 3 counter-clockwise (positive)
# Omega = w2 + w3 - w1 - w4 with signed speeds = sum_i OMEGA_SIGNS_i * |w_i|
_OMEGA_SIGNS = np.array([-1.0, -1.0, 1.0, 1.0])


class InfeasibleCommand(ValueError):
    """A control that the rotors cannot produce (a negative squared rotor speed)."""


def rotor_speeds_squared(u: np.ndarray, p: Params) -> np.ndarray:
    """w_i^2 (..., 4) for controls u (..., 4); negative entries mark infeasible commands."""
    return np.asarray(u, dtype=float) @ _rotor_matrix(p).T


def rotor_speeds(u: np.ndarray, p: Params, *, strict: bool = True) -> np.ndarray:
    """Signed rotor speeds w (..., 4) in rad/s from controls u (..., 4).

    A negative value under a root means the rotors cannot produce the command. With
    `strict` (default) that raises `InfeasibleCommand` naming the step and rotor; with
    ``strict=False`` those entries are NaN (never clipped) so the caller can report them.
    """
    a = rotor_speeds_squared(u, p)
    bad = a < 0
    if strict and np.any(bad):
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        step, rotor = idx[:-1], idx[-1]
        raise InfeasibleCommand(
            f"control {np.asarray(u)[step].tolist()} at index {step} needs "
            f"w{rotor + 1}^2 = {a[idx]:.6g} < 0: the rotors cannot produce it"
        )
    with np.errstate(invalid="ignore"):
        return ROTOR_SIGNS * np.sqrt(np.where(bad, np.nan, a))


def controls_from_rotor_speeds(w: np.ndarray, p: Params) -> np.ndarray:
    """Controls u (..., 4) from rotor speeds w (..., 4) (SPEC section 1, the forward map)."""
    s = np.asarray(w, dtype=float) ** 2
    u1 = p.k * s.sum(axis=-1)
    u2 = p.l * p.k * (s[..., 3] - s[..., 1])
    u3 = p.l * p.k * (s[..., 2] - s[..., 0])
    u4 = p.d * (s[..., 3] + s[..., 1] - s[..., 2] - s[..., 0])
    return np.stack([u1, u2, u3, u4], axis=-1)


def _omega_terms(u: np.ndarray, p: Params, order: int):
    """Omega(u) and, up to `order`, its gradient (..., 4) and Hessian (..., 4, 4).

    Omega = sum_i s_i sqrt(a_i), a = G u. Where a_i < 0 the command is infeasible and Omega
    is NaN (the planner treats a NaN as a rejected step; nothing is clipped).
    """
    G = _rotor_matrix(p)
    a = u @ G.T
    if np.any(a <= 0):  # rare: infeasible (NaN) or zero-speed (infinite slope) rotors
        with np.errstate(invalid="ignore", divide="ignore"):
            return _omega_from(np.where(a < 0, np.nan, a), G, p, order)
    return _omega_from(a, G, p, order)


def _omega_from(a, G, p: Params, order: int):
    r = np.sqrt(a)
    omega = r @ _OMEGA_SIGNS
    if order == 0:
        return omega, None, None
    grad = (_OMEGA_SIGNS / (2.0 * r)) @ G  # d sqrt(a_i)/d a_i = 1 / (2 sqrt(a_i))
    if order == 1:
        return omega, grad, None
    c2 = -_OMEGA_SIGNS / (4.0 * r**3)
    hess = (c2 @ _rotor_outer(p)).reshape(c2.shape[:-1] + (4, 4))
    return omega, grad, hess


@functools.lru_cache(maxsize=32)
def _rotor_outer(p: Params) -> np.ndarray:
    """(4, 16): row i is G_i G_i^T flattened."""
    G = _rotor_matrix(p)
    out = (G[:, :, None] * G[:, None, :]).reshape(4, 16)
    out.setflags(write=False)
    return out


# ---------------------------------------------------------------------------------------------
# Dynamics
def dynamics(x: np.ndarray, u: np.ndarray, p: Params) -> np.ndarray:
    """Continuous-time state derivative x_dot (..., 12) = f(x, u) (equations above)."""
    return _terms(x, u, p, None, 0)[0]


def euler_step(x: np.ndarray, u: np.ndarray, dt: float, p: Params) -> np.ndarray:
    """One forward-Euler step p_{k+1} = p_k + dt f(p_k, u_k) (SPEC section 2)."""
    return np.asarray(x, dtype=float) + dt * dynamics(x, u, p)


def rollout(x0: np.ndarray, controls: np.ndarray, dt: float, p: Params) -> np.ndarray:
    """States (N+1, 12) from x0 (12,) under controls (N, 4)."""
    states = np.empty((len(controls) + 1, NX))
    states[0] = x0
    for k, uk in enumerate(controls):
        states[k + 1] = euler_step(states[k], uk, dt, p)
    return states


def jacobians(x: np.ndarray, u: np.ndarray, p: Params) -> tuple[np.ndarray, np.ndarray]:
    """Analytic Jacobians of the continuous dynamics: df/dx (..., 12, 12), df/du (..., 12, 4)."""
    _, fx, fu, _ = _terms(x, u, p, None, 1)
    return fx, fu


def discrete_derivatives(x, u, lam, dt: float, p: Params, order: int = 2):
    """Derivatives of the Euler step F(x, u) = x + dt f(x, u), batched over stages.

    Returns ``(Fx (..., 12, 12), Fu (..., 12, 4), hess)`` where, for ``order == 2``, `hess` is
    the Hessian of ``lam . F`` as the blocks ``(Hxx (..., 12, 12), Hux (..., 4, 12),
    Huu (..., 4, 4))``; lam is (..., 12). This is what the planner's Newton steps need.
    """
    return euler_terms(x, u, lam, dt, p, order)[1:]


def euler_terms(x, u, lam, dt: float, p: Params, order: int = 2):
    """The Euler step F(x, u) (..., 12) and its derivatives (see `discrete_derivatives`),
    from one evaluation of the trigonometric terms: what a Newton iteration needs."""
    xd, fx, fu, hess = _terms(x, u, p, lam, order)
    xd *= dt
    xd += x
    fx *= dt
    fx += _EYE12
    fu *= dt
    if hess is not None:
        hess = tuple(h * dt for h in hess)
    return xd, fx, fu, hess


_EYE12 = np.eye(NX)
_FX_BASE = np.zeros((NX, NX))
_FX_BASE[POS, VEL] = np.eye(3)
_FX_BASE[ANG, RATE] = np.eye(3)
# (i, j) angle pairs of the second derivatives, and where each goes in the 12 x 12 Hessian.
_HXX_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
_HXX_FLAT = np.array([NX * (6 + i) + 6 + j for i, j in _HXX_PAIRS]
                     + [NX * (6 + j) + 6 + i for i, j in _HXX_PAIRS[3:]])  # fmt: skip
_HXX_SRC = np.array([0, 1, 2, 3, 4, 5, 3, 4, 5])


def _thrust_direction_terms(s: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The unit thrust direction t = R(phi, theta, psi) e3 and its angle derivatives.

    s, c: (..., 3) sines and cosines of (phi, theta, psi). Returns (..., 30): t (3), then
    dt_r/d(phi, theta, psi) for r = x, y, z (9, row-major), then the second derivatives of
    each t_r in the order of _HXX_PAIRS (18, r-major). These are the formulas; `_terms`
    evaluates them through `_THRUST_BASIS` (below), an exact re-expression.
    """
    sph, sth, sps = s[..., 0], s[..., 1], s[..., 2]
    cph, cth, cps = c[..., 0], c[..., 1], c[..., 2]
    a = sth * cph * cps + sph * sps
    b = sth * cph * sps - sph * cps
    cc = cth * cph
    zero = np.zeros_like(a)
    return np.stack(
        [
            a, b, cc,
            -sth * sph * cps + cph * sps, cth * cph * cps, -sth * cph * sps + sph * cps,
            -sth * sph * sps - cph * cps, cth * cph * sps, sth * cph * cps + sph * sps,
            -cth * sph, -sth * cph, zero,
            # d2a: pp, tt, ss, pt, ps, ts
            -a, -sth * cph * cps, -a, -cth * sph * cps, sth * sph * sps + cph * cps,
            -cth * cph * sps,
            # d2b
            -b, -sth * cph * sps, -b, -cth * sph * sps, -sth * sph * cps + cph * sps,
            cth * cph * cps,
            # d2c
            -cc, -cc, zero, sth * sph, zero, zero,
        ],
        axis=-1,
    )  # fmt: skip


def _trig_monomials(s: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(..., 27): every product f(phi) g(theta) h(psi) with f, g, h in {1, sin, cos}."""
    t = np.stack([np.ones_like(s), s, c], axis=-1)  # (..., 3 angles, 3)
    m = t[..., 0, :, None, None] * t[..., 1, None, :, None] * t[..., 2, None, None, :]
    return m.reshape(m.shape[:-3] + (27,))


def _thrust_terms_at(angles: np.ndarray) -> np.ndarray:
    return _thrust_direction_terms(np.sin(angles), np.cos(angles))


def _fit_thrust_basis() -> np.ndarray:
    """Coefficients C (27, 30) with _thrust_direction_terms = _trig_monomials @ C.

    Every term is a signed sum of trigonometric monomials, so the least-squares fit on a few
    random angles is exact (checked to 1e-12 on fresh angles): one matrix product then
    evaluates all 30 terms for all stages at once.
    """
    rng = np.random.default_rng(12345)
    fit, check = rng.uniform(-np.pi, np.pi, (2, 200, 3))
    basis, target = _trig_monomials(np.sin(fit), np.cos(fit)), _thrust_terms_at(fit)
    C = np.linalg.lstsq(basis, target, rcond=None)[0]
    C[np.abs(C) < 1e-12] = 0.0
    C = np.round(C)  # the coefficients are integers (0, +-1): make them exactly so
    err = np.abs(_trig_monomials(np.sin(check), np.cos(check)) @ C - _thrust_terms_at(check)).max()
    if err > 1e-12:
        raise AssertionError(f"thrust-direction basis is not exact (error {err:.1e})")
    C.setflags(write=False)
    return C


_THRUST_BASIS = _fit_thrust_basis()


@functools.lru_cache(maxsize=32)
def _rotation_constants(p: Params):
    """Constants of the rotational rows, per parameter set (read-only arrays).

    c: (Iy-Iz)/Ix, (Iz-Ix)/Iy, (Ix-Iy)/Iz; inv_inertia: 1/Ix, 1/Iy, 1/Iz; gyro: the factors
    of Omega, (-Ir/Ix, Ir/Iy, 0), which multiply (dtheta, dphi, -); K (4, 9): the rotational
    Jacobian block d(rate_dot)/d(rates), row-major, is [dphi, dtheta, dpsi, Omega] @ K.
    """
    c = np.array([(p.Iy - p.Iz) / p.Ix, (p.Iz - p.Ix) / p.Iy, (p.Ix - p.Iy) / p.Iz])
    inv_inertia = np.array([1 / p.Ix, 1 / p.Iy, 1 / p.Iz])
    gyro = np.array([-p.Ir / p.Ix, p.Ir / p.Iy, 0.0])
    K = np.zeros((4, 3, 3))
    K[2, 0, 1], K[3, 0, 1] = c[0], gyro[0]  # d(phi_ddot)/d(dtheta) = c1 dpsi - Ir/Ix Omega
    K[1, 0, 2] = c[0]  # d(phi_ddot)/d(dpsi) = c1 dtheta
    K[2, 1, 0], K[3, 1, 0] = c[1], gyro[1]  # d(theta_ddot)/d(dphi) = c2 dpsi + Ir/Iy Omega
    K[0, 1, 2] = c[1]  # d(theta_ddot)/d(dpsi) = c2 dphi
    K[1, 2, 0] = c[2]  # d(psi_ddot)/d(dphi) = c3 dtheta
    K[0, 2, 1] = c[2]  # d(psi_ddot)/d(dtheta) = c3 dphi
    out = (c, inv_inertia, gyro, K.reshape(4, 9))
    for arr in out:
        arr.setflags(write=False)
    return out


_PAIR_A, _PAIR_B = [1, 0, 0], [2, 2, 1]  # rate products (dtheta dpsi, dphi dpsi, dphi dtheta)
_GYRO_RATE = [1, 0, 0]  # the rate Omega multiplies in each row (dtheta, dphi, -)
_HXX_RATE_FLAT = np.array([NX * 10 + 11, NX * 9 + 11, NX * 9 + 10,
                           NX * 11 + 10, NX * 11 + 9, NX * 10 + 9])  # fmt: skip


def _terms(x, u, p: Params, lam, order: int):
    """(x_dot, df/dx, df/du, Hessian blocks of lam . f) up to `order` (None beyond it)."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    batch = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    ang = x[..., ANG]
    u1m = u[..., 0] / p.m
    omega, domega, ddomega = _omega_terms(u, p, order)
    # Thrust direction t (3), its angle Jacobian (3 x 3) and second derivatives (3 x 6).
    basis = _THRUST_BASIS if order >= 2 else _THRUST_BASIS[:, : 3 if order == 0 else 12]
    terms = _trig_monomials(np.sin(ang), np.cos(ang)) @ basis

    xd = np.empty(batch + (NX,))
    xd[..., POS] = x[..., VEL]
    xd[..., VEL] = u1m[..., None] * terms[..., 0:3]
    xd[..., 5] -= p.g
    xd[..., ANG] = x[..., RATE]
    # Rotational rows: c_i (rate products) + gyro_i (rate) Omega + torque_i / I_i.
    c_rot, inv_inertia, gyro, K_rot = _rotation_constants(p)
    rates = x[..., RATE]
    gyro_rate = rates[..., _GYRO_RATE] * gyro  # (-Ir/Ix dtheta, Ir/Iy dphi, 0)
    xd[..., RATE] = (
        c_rot * rates[..., _PAIR_A] * rates[..., _PAIR_B]
        + gyro_rate * omega[..., None]
        + u[..., 1:] * inv_inertia
    )
    if order < 1:
        return xd, None, None, None
    dirs = terms[..., 3:12].reshape(batch + (3, 3))
    fx = np.broadcast_to(_FX_BASE, batch + (NX, NX)).copy()
    fu = np.zeros(batch + (NX, NU))
    fx[..., VEL, ANG] = u1m[..., None, None] * dirs
    fu[..., VEL, 0] = terms[..., 0:3] / p.m
    # Rotational rows.
    v = np.concatenate([rates, omega[..., None]], axis=-1)
    fx[..., RATE, RATE] = (v @ K_rot).reshape(batch + (3, 3))
    fu[..., RATE, :] = gyro_rate[..., :, None] * domega[..., None, :]
    fu[..., RATE, 1:] += np.diag(inv_inertia)
    if order < 2:
        return xd, fx, fu, None

    lam = np.asarray(lam, dtype=float)
    lv = lam[..., VEL] / p.m
    lr = lam[..., RATE]
    # lam_v . u1 t(angles) / m: angle-angle block, and the u1-angle cross terms.
    second = terms[..., 12:30].reshape(batch + (3, 6))
    w = (lv[..., None, :] @ second)[..., 0, :] * u[..., 0, None]
    hxx = np.zeros(batch + (NX * NX,))
    hxx[..., _HXX_FLAT] = w[..., _HXX_SRC]
    hxx = hxx.reshape(batch + (NX, NX))
    # Bilinear rate terms of the rotational rows: lam_i c_i at (dtheta, dpsi), (dphi, dpsi),
    # (dphi, dtheta) and their mirrors.
    w_rate = lr * c_rot
    hxx.reshape(batch + (NX * NX,))[..., _HXX_RATE_FLAT] = w_rate[..., [0, 1, 2, 0, 1, 2]]
    hux = np.zeros(batch + (NU, NX))
    hux[..., 0, ANG] = (lv[..., None, :] @ dirs)[..., 0, :]
    # Gyroscopic terms: lam . gyro_rate Omega(u), gyro_rate linear in (dphi, dtheta).
    hux[..., :, 10] = (lr[..., 0] * gyro[0])[..., None] * domega
    hux[..., :, 9] = (lr[..., 1] * gyro[1])[..., None] * domega
    huu = np.sum(lr * gyro_rate, axis=-1)[..., None, None] * ddomega
    return xd, fx, fu, (hxx, hux, huu)
