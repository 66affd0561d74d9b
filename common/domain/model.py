"""The quadrotor model of the paper (SPEC section 1), written once for every user.

The planner (`dcuav.uav.planner`), the simulator and the GCU all import this module. Everything is
vectorised over leading axes: `x` is `(..., 12)`, `u` is `(..., 4)`. The equations below are
evaluated by compiled code, one stage at a time (`dcuav.common.domain.model_kernel`, numba, loaded
on first use so that processes which only need the layout, the parameters or the hover linearisation
never import numba).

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


def hover_jacobians(p: Params) -> tuple[np.ndarray, np.ndarray]:
    """`jacobians` at hover (x = 0, u = [m g, 0, 0, 0]) in closed form, without the compiled
    equations (the GCU's `dcuav.gcu.response` needs only these, and so never loads numba).

    At hover the rotor speeds are equal, so Omega = 0 and every gyroscopic and inertia-coupling
    term vanishes with the rates: the position and angle rows integrate the velocities and the
    rates, tilting by theta (phi) accelerates along +x (-y) by g, u1 moves z by 1/m and u2..u4
    the rates by 1/Ix, 1/Iy, 1/Iz.
    """
    fx = np.zeros((NX, NX))
    fx[POS, VEL] = fx[ANG, RATE] = np.eye(3)
    fx[VEL.start, THETA] = p.g
    fx[VEL.start + 1, PHI] = -p.g
    fu = np.zeros((NX, NU))
    fu[VZ, 0] = 1.0 / p.m
    fu[DPHI, 1], fu[DTHETA, 2], fu[DPSI, 3] = 1.0 / p.Ix, 1.0 / p.Iy, 1.0 / p.Iz
    return fx, fu


def discrete_derivatives(x, u, lam, dt: float, p: Params, order: int = 2):
    """Derivatives of the Euler step F(x, u) = x + dt f(x, u), batched over stages.

    Returns ``(Fx (..., 12, 12), Fu (..., 12, 4), hess)`` where, for ``order == 2``, `hess` is
    the Hessian of ``lam . F`` as the blocks ``(Hxx (..., 12, 12), Hux (..., 4, 12),
    Huu (..., 4, 4))``; lam is (..., 12). This is what the planner's Newton steps need.
    """
    return _terms(x, u, p, lam, order, dt)[1:]


@functools.lru_cache(maxsize=32)
def model_constants(p: Params) -> np.ndarray:
    """The float64 constants vector the compiled equations read
    (`dcuav.common.domain.model_kernel`): m, g, the inertia ratios c1..c3, 1/Ix, 1/Iy, 1/Iz, the
    gyroscopic factors -Ir/Ix and Ir/Iy (of dtheta Omega and dphi Omega), then the rotor matrix G
    (row-major). Read-only."""
    from dcuav.common.domain import model_kernel as mk

    c = np.empty(mk.N_CONSTS)
    c[mk.C_M], c[mk.C_G] = p.m, p.g
    c[mk.C_C1] = (p.Iy - p.Iz) / p.Ix
    c[mk.C_C2] = (p.Iz - p.Ix) / p.Iy
    c[mk.C_C3] = (p.Ix - p.Iy) / p.Iz
    c[mk.C_IIX], c[mk.C_IIY], c[mk.C_IIZ] = 1 / p.Ix, 1 / p.Iy, 1 / p.Iz
    c[mk.C_GYRO_X], c[mk.C_GYRO_Y] = -p.Ir / p.Ix, p.Ir / p.Iy
    c[mk.C_ROTOR :] = _rotor_matrix(p).ravel()
    c.setflags(write=False)
    return c


def _terms(x, u, p: Params, lam, order: int, dt: float | None = None):
    """(x_dot, df/dx, df/du, Hessian blocks of lam . f) up to `order` (None beyond it), of
    the continuous dynamics, or of the Euler step F = x + dt f when `dt` is given. Inputs
    broadcast over leading axes; the compiled kernel sees them flattened to (n, 12)."""
    from dcuav.common.domain.model_kernel import batch_terms  # numba: loaded on first use only

    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    shapes = [x.shape[:-1], u.shape[:-1]]
    if order >= 2:
        if lam is None:
            raise ValueError("second derivatives need the multipliers lam (..., 12), got None")
        lam = np.asarray(lam, dtype=float)
        shapes.append(lam.shape[:-1])
    batch = np.broadcast_shapes(*shapes)
    n = int(np.prod(batch, dtype=int))

    def flat(a, width):  # always a fresh writable C array: one compiled signature for all
        return np.array(np.broadcast_to(a, batch + (width,)).reshape(n, width), order="C")

    xf, uf = flat(x, NX), flat(u, NU)
    lf = flat(lam, NX) if order >= 2 else xf  # lam is checked above (None -> ValueError)
    euler = dt is not None
    out = batch_terms(xf, uf, lf, float(dt) if euler else 1.0, euler, order, model_constants(p))
    xd, fx, fu, hxx, hux, huu = out
    xd = xd.reshape(batch + (NX,))
    if order < 1:
        return xd, None, None, None
    fx, fu = fx.reshape(batch + (NX, NX)), fu.reshape(batch + (NX, NU))
    if order < 2:
        return xd, fx, fu, None
    hess = (hxx.reshape(batch + (NX, NX)), hux.reshape(batch + (NU, NX)),
            huu.reshape(batch + (NU, NU)))  # fmt: skip
    return xd, fx, fu, hess
