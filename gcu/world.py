"""The GCU's world: moving obstacles, world bounds, and continuous-time clearance, exact or (for
accelerating obstacles) a proven lower bound within `ACCEL_TOL_M`.

Motion model. Between two planner steps the UAV moves on a straight segment at constant speed
(forward Euler: p_{k+1} = p_k + dt v_k). Every obstacle moves on a piecewise-linear path
(`Motion`: waypoints, extrapolated at constant velocity before the first and after the last;
a constant-velocity obstacle is one waypoint with that velocity both ways), or on a
piecewise-quadratic one (`Motion.accelerating`: piecewise-constant acceleration a_j from each
knot time t_j on, the last for ever after; constant velocity before the first). On the union
of the UAV's step times and every obstacle's knot times (waypoints, acceleration changes),
the UAV and every obstacle that does not accelerate move linearly, so the relative position
on each interval is ``r(s) = r0 + s dr`` for s in [0, 1] and the minimum clearance over the
interval has a closed form:

- sphere (radius R): ``min |r(s)| - R`` at ``s* = clip(-r0.dr / |dr|^2, 0, 1)``;
- box (half sizes h, yaw psi about z, orientation fixed): in the box frame q(s) = R(-psi) r(s)
  is again linear, and the signed distance ``sd(q) = |max(|q| - h, 0)| + min(max_i(|q_i| -
  h_i), 0)`` is convex along a line, so its minimum is at an interval end, at a root of the
  derivative of the outside distance (piecewise linear between the six crossings
  q_i = +-h_i, found exactly), or at a kink of the inside part (the 15 pairwise crossings of
  the six linear functions +-q_i - h_i). `sd` is evaluated at all of them and the least taken;
- world bounds: six half-spaces, clearance linear in s, minimum at an interval end.

Accelerating obstacles: conservative, within ACCEL_TOL_M. On an interval [g0, g1] of length
h inside one piece of acceleration a, the centre is c(t) = l(t) + e(t), l the chord through
c(g0) and c(g1) and e(t) = a (t - g0)(t - g1) / 2 = lambda a with lambda in [-h^2 / 8, 0].
Take the chord shifted to the middle of that range, l' = l - a h^2 / 16: |c(t) - l'(t)| <=
delta = |a| h^2 / 16. The clearance f (|r| - R, or sd in the box frame: a rotation, then a
signed distance) is 1-Lipschitz in r, so with r' = u - l' (linear: the closed forms above)
f(r(t)) >= f(r'(t)) - delta >= min f(r') - delta =: m for every t, and m is reported: a lower
bound of the true minimum. It is at most 2 delta below it, since the true minimum is at most
f(r(t*)) <= f(r'(t*)) + delta = m + 2 delta (t* the minimiser of f(r')). Each accelerating
obstacle is computed on a grid of its own: every interval split into the n equal parts that
make 2 delta = |a| (h / n)^2 / 8 <= ACCEL_TOL_M (n at most `MAX_SUBDIVISIONS`; beyond, the
bound stays sound with the delta of the parts used, only looser), the least part taken. So m
lies in [true minimum - ACCEL_TOL_M, true minimum]. The other columns, and every world
without accelerating obstacles, are computed as before, exactly.

Envelopes (a sensed obstacle, `Inflation`): conservative, within INFLATION_TOL_M. The shape is
grown by rho(t), non-decreasing in t: the clearance to the envelope is f(r(t)) - rho(t), f the
clearance to the shape (whose centre moves on the prediction: linear). On a part [t0, t1] the
value reported is min f(r) - rho(t1) <= f(r(t)) - rho(t) for every t in it: a lower bound. It
is at most rho(t1) - rho(t0) below the true minimum (at its minimiser t*, f(r(t*)) - rho(t*)
<= min f(r) - rho(t0)), and every interval is split into parts on which rho grows by at most
INFLATION_TOL_M (width x the largest rate of growth on the interval <= INFLATION_TOL_M, at
most `MAX_SUBDIVISIONS` parts; beyond, sound and looser), the same grid
as for accelerations (an obstacle both accelerating and inflated gets both terms).

Everything is vectorised over (batch of paths) x intervals x obstacles. Clearance is measured
from the UAV centre to the obstacle surface (negative inside); a path is safe when it is at
least the required clearance (the safety radius) from every obstacle and every bound.
Another UAV's trajectory is a sphere obstacle of radius safety_radius_m, so clearance >= the
safety radius means centres at least 2 x safety_radius_m apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from dcuav.common.domain.messages import Conflict, ObstacleStates
from dcuav.common.domain.scenario import ObstacleSpec, Scenario

BOUND_FACES = (
    "bounds:x_min",
    "bounds:y_min",
    "bounds:z_min",
    "bounds:x_max",
    "bounds:y_max",
    "bounds:z_max",
)
_PAIRS = np.array([(a, b) for a in range(6) for b in range(a + 1, 6)])  # (15, 2)
ACCEL_TOL_M = 1e-4  # accelerating obstacles: the reported clearance is at most this low
INFLATION_TOL_M = 0.05  # growing envelopes (sensing): at most this low (module doc)
MAX_SUBDIVISIONS = 1024  # parts per interval at most (|a| = 100 m/s^2 over 1 s needs 354)


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Motion:
    """Piecewise-linear motion: positions_m (K, 3) at strictly increasing times_s (K,),
    extrapolated with velocity_before_mps before times_s[0] and velocity_after_mps after
    times_s[-1].

    With accelerations_mps2 (K, 3), piecewise quadratic: acceleration a_j from times_s[j] to
    times_s[j + 1], so c(t) = the chord + a_j (t - t_j)(t - t_{j+1}) / 2 between the knots, and
    c(t) = positions_m[-1] + velocity_after_mps tau + a_{K-1} tau^2 / 2 (tau = t - times_s[-1])
    after the last (before the first: constant velocity_before_mps, as without)."""

    times_s: np.ndarray
    positions_m: np.ndarray
    velocity_before_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    velocity_after_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accelerations_mps2: np.ndarray | None = None

    def __post_init__(self) -> None:
        t = np.array(self.times_s, dtype=float).reshape(-1)
        p = np.array(self.positions_m, dtype=float).reshape(-1, 3)
        if len(t) < 1 or len(p) != len(t):
            raise ValueError(
                f"Motion needs K >= 1 times and (K, 3) positions, got {t.shape}, {p.shape}"
            )
        if np.any(np.diff(t) <= 0):
            raise ValueError(f"Motion times must increase strictly, got {t.tolist()}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            raise ValueError("Motion times and positions must be finite")
        for name, arr in (("times_s", t), ("positions_m", p)):
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)
        for name in ("velocity_before_mps", "velocity_after_mps"):
            v = np.array(getattr(self, name), dtype=float).reshape(3)
            v.flags.writeable = False
            object.__setattr__(self, name, v)
        if self.accelerations_mps2 is not None:
            a = np.array(self.accelerations_mps2, dtype=float)
            if a.shape != p.shape or not np.all(np.isfinite(a)):
                raise ValueError(f"Motion accelerations must be finite {p.shape}, got {a.shape}")
            a.flags.writeable = False
            object.__setattr__(self, "accelerations_mps2", a)

    @classmethod
    def constant_velocity(cls, position_m, velocity_mps, t0_s: float = 0.0) -> Motion:
        """At `position_m` at time t0_s, moving at `velocity_mps` at all times."""
        return cls([t0_s], [position_m], velocity_mps, velocity_mps)

    @classmethod
    def path(cls, times_s, positions_m) -> Motion:
        """Through the waypoints, held still before the first and after the last."""
        return cls(times_s, positions_m)

    @classmethod
    def accelerating(cls, position_m, velocity_mps, rows) -> Motion:
        """At `position_m` moving at `velocity_mps` at rows[0][0], then piecewise-constant
        acceleration: rows (K, 4) [t_s, ax, ay, az], each from its t_s on (constant velocity
        before rows[0][0])."""
        r = np.array(rows, dtype=float).reshape(-1, 4)
        t, a = r[:, 0], r[:, 1:]
        p = np.zeros((len(r), 3))
        v = np.zeros((len(r), 3))
        p[0], v[0] = position_m, velocity_mps
        for j in range(len(r) - 1):  # bounded: one pass over the pieces
            h = t[j + 1] - t[j]
            p[j + 1] = p[j] + v[j] * h + 0.5 * a[j] * h * h
            v[j + 1] = v[j] + a[j] * h
        return cls(t, p, v[0], v[-1], a)

    def position(self, t_s) -> np.ndarray:
        """Position (..., 3) at times t_s (...)."""
        return _positions(_pack([self]), np.asarray(t_s, dtype=float))[0]

    def velocity(self, t_s) -> np.ndarray:
        """Velocity (..., 3) at times t_s (...) (the right derivative at a waypoint)."""
        return _velocities(_pack([self]), np.asarray(t_s, dtype=float))[0]


@dataclass(frozen=True)
class Inflation:
    """How far a sensed obstacle may be from its prediction (`dcuav.gcu.sensing`): the shape
    grown by rho(t) = position_m + velocity_mps tau + accel_mps2 tau^2 / 2, tau = t - t_s
    clipped to [0, horizon_s] (constant before t_s and after t_s + horizon_s)."""

    t_s: float
    position_m: float
    velocity_mps: float
    accel_mps2: float
    horizon_s: float

    def __post_init__(self) -> None:
        for name in ("t_s", "position_m", "velocity_mps", "accel_mps2", "horizon_s"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and (name == "t_s" or v >= 0)):
                raise ValueError(f"Inflation.{name} must be finite (and >= 0), got {v!r}")

    def max_rate(self, t0_s, t1_s) -> np.ndarray:
        """The largest growth rate d rho / dt on each [t0_s, t1_s] (...): rho is convex
        where it grows, so its rate is largest at the end of the growing part."""
        t0, t1 = np.asarray(t0_s, dtype=float), np.asarray(t1_s, dtype=float)
        hi = np.minimum(t1, self.t_s + self.horizon_s)
        grows = hi > np.maximum(t0, self.t_s)
        return np.where(grows, self.velocity_mps + self.accel_mps2 * (hi - self.t_s), 0.0)

    def at(self, t_s) -> np.ndarray:
        """rho at times t_s (...): non-decreasing in t."""
        tau = np.clip(np.asarray(t_s, dtype=float) - self.t_s, 0.0, self.horizon_s)
        return self.position_m + tau * (self.velocity_mps + 0.5 * self.accel_mps2 * tau)


@dataclass(frozen=True)
class Obstacle:
    """A sphere (radius_m) or a box (half_size_m (3,), yaw_rad about z) moving by `motion`,
    grown by `inflation` (a sensed obstacle's envelope) when given.

    known_from_s: the GCU knows of it from this time on (it exists all along)."""

    id: str
    shape: str
    motion: Motion
    radius_m: float = 0.0
    half_size_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0
    known_from_s: float = 0.0
    inflation: Inflation | None = None

    def __post_init__(self) -> None:
        if self.shape == "sphere":
            if not self.radius_m > 0:
                raise ValueError(f"obstacle {self.id}: sphere radius_m must be > 0")
        elif self.shape == "box":
            if not all(h > 0 for h in self.half_size_m):
                raise ValueError(f"obstacle {self.id}: box half_size_m must be > 0")
        else:
            raise ValueError(f"obstacle {self.id}: unknown shape {self.shape!r}")

    @classmethod
    def from_spec(cls, spec: ObstacleSpec) -> Obstacle:
        if spec.waypoints is not None:
            w = np.asarray(spec.waypoints, dtype=float)
            motion = Motion.path(w[:, 0], w[:, 1:4])
        elif spec.accel_mps2 is not None:
            motion = Motion.accelerating(spec.position_m, spec.velocity_mps, spec.accel_mps2)
        else:
            motion = Motion.constant_velocity(spec.position_m, spec.velocity_mps)
        if spec.shape == "sphere":
            return cls(
                spec.id, "sphere", motion, radius_m=spec.radius_m, known_from_s=spec.known_from_s
            )
        half = tuple(0.5 * s for s in spec.size_m)
        return cls(
            spec.id,
            "box",
            motion,
            half_size_m=half,
            yaw_rad=spec.yaw_rad,
            known_from_s=spec.known_from_s,
        )

    @classmethod
    def sphere(
        cls, id: str, radius_m: float, motion: Motion, known_from_s: float = 0.0
    ) -> Obstacle:  # noqa: A002
        return cls(id, "sphere", motion, radius_m=radius_m, known_from_s=known_from_s)

    @classmethod
    def box(
        cls, id: str, size_m, motion: Motion, yaw_rad: float = 0.0, known_from_s: float = 0.0
    ) -> Obstacle:  # noqa: A002
        half = tuple(0.5 * float(s) for s in size_m)
        return cls(id, "box", motion, half_size_m=half, yaw_rad=yaw_rad, known_from_s=known_from_s)

    def support_m(self, directions: np.ndarray) -> np.ndarray:
        """Extent of the obstacle from its centre along unit `directions` (..., 3): R for a
        sphere, sum_i h_i |e . a_i| for a box with axes a_i."""
        d = np.asarray(directions, dtype=float)
        if self.shape == "sphere":
            return np.full(d.shape[:-1], self.radius_m)
        q = _rotate_z(d, -self.yaw_rad)
        return np.abs(q) @ np.asarray(self.half_size_m)


# ---------------------------------------------------------------------------------------------
class _Packed:
    """Motions padded to one (M, K) array for vectorised evaluation."""

    __slots__ = ("times", "pos", "vb", "va", "count", "acc")

    def __init__(self, times, pos, vb, va, count, acc):
        self.times, self.pos, self.vb, self.va, self.count = times, pos, vb, va, count
        self.acc = acc  # (M, K, 3) accelerations per piece, None when no motion accelerates


def _pack(motions) -> _Packed:
    m = len(motions)
    k = max((len(mo.times_s) for mo in motions), default=1)
    times = np.full((m, k), np.inf)
    pos = np.zeros((m, k, 3))
    vb = np.zeros((m, 3))
    va = np.zeros((m, 3))
    count = np.zeros(m, dtype=int)
    acc = None
    for i, mo in enumerate(motions):
        n = len(mo.times_s)
        times[i, :n] = mo.times_s
        pos[i, :n] = mo.positions_m
        pos[i, n:] = mo.positions_m[-1]
        vb[i] = mo.velocity_before_mps
        va[i] = mo.velocity_after_mps
        count[i] = n
        if mo.accelerations_mps2 is not None and np.any(mo.accelerations_mps2):
            if acc is None:
                acc = np.zeros((m, k, 3))
            acc[i, :n] = mo.accelerations_mps2
    return _Packed(times, pos, vb, va, count, acc)


def _segment_index(pk: _Packed, t: np.ndarray):
    """For times t (...,): index j (M, ...) of the last waypoint at or before t (-1: before)."""
    flat = t.reshape(-1)
    j = (flat[None, :, None] >= pk.times[:, None, :]).sum(-1) - 1  # (M, G)
    return j.reshape((len(pk.times),) + t.shape)


def _segments(pk: _Packed, t: np.ndarray):
    """For times t (...): (j, rows, last, jc, jn), each (M, ...): the waypoint index at or
    before t (-1 before the first), the motion index, the last waypoint, and the segment's
    two ends clipped to the waypoints."""
    m = len(pk.times)
    j = _segment_index(pk, t)
    rows = np.arange(m).reshape((m,) + (1,) * t.ndim)
    last = (pk.count - 1).reshape((m,) + (1,) * t.ndim)
    jc = np.clip(j, 0, last)
    return j, rows, last, jc, np.minimum(jc + 1, last)


def _positions(pk: _Packed, t: np.ndarray) -> np.ndarray:
    """Positions (M, ..., 3) of every motion at times t (...)."""
    if len(pk.times) == 0:
        return np.zeros((0,) + t.shape + (3,))
    j, rows, last, jc, jn = _segments(pk, t)
    t0 = pk.times[rows, jc]
    t1 = pk.times[rows, jn]
    p0 = pk.pos[rows, jc]
    p1 = pk.pos[rows, jn]
    tt = np.broadcast_to(t, j.shape)
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(jn > jc, (tt - t0) / np.where(jn > jc, t1 - t0, 1.0), 0.0)
    inside = p0 + frac[..., None] * (p1 - p0)
    before = pk.pos[rows, 0] + (tt - pk.times[rows, 0])[..., None] * pk.vb[rows]
    tau = (tt - pk.times[rows, last])[..., None]
    after = pk.pos[rows, last] + tau * pk.va[rows]
    if pk.acc is not None:  # the quadratic terms (Motion)
        bow = np.where(jn > jc, (tt - t0) * (tt - t1), 0.0)
        inside = inside + 0.5 * bow[..., None] * pk.acc[rows, jc]
        after = after + 0.5 * tau * tau * pk.acc[rows, last]
    out = np.where((j < 0)[..., None], before, inside)
    return np.where((j >= last)[..., None], after, out)


def _velocities(pk: _Packed, t: np.ndarray) -> np.ndarray:
    """Right-derivative velocities (M, ..., 3) at times t (...)."""
    if len(pk.times) == 0:
        return np.zeros((0,) + t.shape + (3,))
    j, rows, last, jc, jn = _segments(pk, t)
    dt = pk.times[rows, jn] - pk.times[rows, jc]
    with np.errstate(invalid="ignore", divide="ignore"):
        inside = (pk.pos[rows, jn] - pk.pos[rows, jc]) / np.where(jn > jc, dt, 1.0)[..., None]
    after = pk.va[rows]
    if pk.acc is not None:  # the chord's velocity + a (t - the piece's midpoint)
        tt = np.broadcast_to(t, j.shape)
        mid = np.where(jn > jc, tt - 0.5 * (pk.times[rows, jc] + pk.times[rows, jn]), 0.0)
        inside = inside + mid[..., None] * pk.acc[rows, jc]
        after = after + (tt - pk.times[rows, last])[..., None] * pk.acc[rows, last]
    out = np.where((j < 0)[..., None], pk.vb[rows], inside)
    return np.where((j >= last)[..., None], after, out)


def _path_at(times: np.ndarray, pos: np.ndarray, grid: np.ndarray):
    """UAV positions (..., G, 3) at `grid` (inside times[0] .. times[-1]) on the straight
    segments between the samples pos (..., S+1, 3), and each grid time's segment (G,)."""
    seg = np.clip(np.searchsorted(times, grid, side="right") - 1, 0, len(times) - 2)
    frac = (grid - times[seg]) / (times[seg + 1] - times[seg])
    upos = pos[..., seg, :] + frac[:, None] * (pos[..., seg + 1, :] - pos[..., seg, :])
    return upos, seg


def _rotate_z(v: np.ndarray, angle) -> np.ndarray:
    """Rotate vectors (..., 3) about z by `angle` (broadcast over the leading axes)."""
    c, s = np.cos(angle), np.sin(angle)
    x, y = v[..., 0], v[..., 1]
    return np.stack([c * x - s * y, s * x + c * y, v[..., 2]], axis=-1)


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class World:
    """Obstacles (ordered) inside axis-aligned bounds."""

    obstacles: tuple[Obstacle, ...]
    bounds_min_m: np.ndarray
    bounds_max_m: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        lo = np.array(self.bounds_min_m, dtype=float).reshape(3)
        hi = np.array(self.bounds_max_m, dtype=float).reshape(3)
        if np.any(hi <= lo):
            raise ValueError(f"bounds_max_m {hi.tolist()} must exceed bounds_min_m {lo.tolist()}")
        object.__setattr__(self, "bounds_min_m", lo)
        object.__setattr__(self, "bounds_max_m", hi)
        ids = [o.id for o in self.obstacles]
        if len(set(ids)) != len(ids):
            raise ValueError(f"obstacle ids must be unique, got {ids}")
        obs = self.obstacles
        sph = np.array([o.shape == "sphere" for o in obs], dtype=bool)
        object.__setattr__(self, "_packed", _pack([o.motion for o in obs]))
        object.__setattr__(self, "_sphere", sph)
        object.__setattr__(self, "_radius", np.array([o.radius_m for o in obs], dtype=float))
        object.__setattr__(
            self, "_half", np.array([o.half_size_m for o in obs], dtype=float).reshape(-1, 3)
        )
        object.__setattr__(self, "_yaw", np.array([o.yaw_rad for o in obs], dtype=float))
        acc = self._packed.acc
        moving = np.zeros(len(obs), bool) if acc is None else np.any(acc != 0, axis=(1, 2))
        moving |= np.array([o.inflation is not None for o in obs], dtype=bool)
        object.__setattr__(self, "_accel", moving)  # columns computed on a finer grid
        if np.any(moving):
            fine = [obs[j] for j in np.flatnonzero(moving)]
            object.__setattr__(self, "_accel_packed", _pack([o.motion for o in fine]))
            object.__setattr__(self, "_inflations", tuple(o.inflation for o in fine))

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> World:
        return cls(
            tuple(Obstacle.from_spec(o) for o in scenario.obstacles),
            scenario.bounds_min_m,
            scenario.bounds_max_m,
        )

    @property
    def ids(self) -> tuple[str, ...]:
        """Obstacle ids followed by the six bound faces: the columns of every clearance."""
        return tuple(o.id for o in self.obstacles) + BOUND_FACES

    def obstacle(self, obstacle_id: str) -> Obstacle | None:
        for o in self.obstacles:
            if o.id == obstacle_id:
                return o
        return None

    def with_obstacles(self, extra) -> World:
        """This world plus `extra` obstacles (e.g. other UAVs' trajectories)."""
        return World(self.obstacles + tuple(extra), self.bounds_min_m, self.bounds_max_m)

    def known_at(self, t_s: float) -> World:
        """What the GCU knows at time t_s: the obstacles with known_from_s <= t_s."""
        kept = tuple(o for o in self.obstacles if o.known_from_s <= t_s)
        if len(kept) == len(self.obstacles):
            return self
        return World(kept, self.bounds_min_m, self.bounds_max_m)

    def positions(self, t_s) -> np.ndarray:
        """Centres (M, ..., 3) of every obstacle at times t_s (...)."""
        return _positions(self._packed, np.asarray(t_s, dtype=float))

    def velocities(self, t_s) -> np.ndarray:
        """Velocities (M, ..., 3) of every obstacle at times t_s (...)."""
        return _velocities(self._packed, np.asarray(t_s, dtype=float))

    def breakpoints(self, t0_s: float, t1_s: float, knots_s=None) -> np.ndarray:
        """Knot times (waypoints, acceleration changes) of any obstacle inside (t0_s, t1_s),
        and of `knots_s` (those of obstacles a broad phase left out: `dcuav.gcu.broadphase`)."""
        t = self._packed.times
        inside = t[(t > t0_s) & (t < t1_s)]
        if knots_s is not None:
            k = np.asarray(knots_s, dtype=float).reshape(-1)
            inside = np.concatenate([inside, k[(k > t0_s) & (k < t1_s)]])
        return np.unique(inside)

    def snapshot(self, t_s: float) -> ObstacleStates:
        """The known obstacles at t_s, as a message."""
        w = self.known_at(t_s)
        m = len(w.obstacles)
        half = np.where(w._sphere[:, None], w._radius[:, None], w._half) if m else np.zeros((0, 3))
        return ObstacleStates(
            sim_time_s=float(t_s),
            ids=tuple(o.id for o in w.obstacles),
            shapes=tuple(o.shape for o in w.obstacles),
            positions_m=w.positions(float(t_s)).reshape(m, 3),
            velocities_mps=w.velocities(float(t_s)).reshape(m, 3),
            half_sizes_m=half,
            yaw_rad=w._yaw,
        )

    # -- clearance ---------------------------------------------------------------------------
    def interval_clearance(self, times_s, positions_m, knots_s=None) -> IntervalClearance:
        """Minimum clearance of UAV paths to every obstacle on every interval: exact, or for an
        accelerating obstacle a lower bound within ACCEL_TOL_M (module doc).

        times_s: (S+1,) strictly increasing; positions_m: (..., S+1, 3), straight constant-speed
        segments between consecutive samples. The intervals are the segments split at every
        obstacle knot time inside them (and, where an obstacle accelerates, into equal parts),
        and at `knots_s` (the knots of obstacles a broad phase left out, so that the grid is
        that of the whole world).
        """
        times = np.asarray(times_s, dtype=float)
        pos = np.asarray(positions_m, dtype=float)
        if times.ndim != 1 or len(times) < 2 or np.any(np.diff(times) <= 0):
            raise ValueError("times_s must be (S+1,) strictly increasing with S >= 1")
        if pos.shape[-2:] != (len(times), 3):
            raise ValueError(f"positions_m must be (..., {len(times)}, 3), got {pos.shape}")
        grid = np.union1d(times, self.breakpoints(times[0], times[-1], knots_s))
        upos, seg = _path_at(times, pos, grid)  # (..., G, 3)
        step = seg[:-1]  # interval i lies in segment step[i]
        u0, u1 = upos[..., :-1, None, :], upos[..., 1:, None, :]  # (..., I, 1, 3)
        dt = np.diff(grid)  # (I,)

        m = len(self.obstacles)
        opos = (
            np.moveaxis(self.positions(grid), 0, 1) if m else np.zeros((len(grid), 0, 3))
        )  # (G, M, 3)
        r0 = u0 - opos[:-1]
        dr = (u1 - opos[1:]) - r0  # (..., I, M, 3)
        clear = np.empty(r0.shape[:-1])
        s_min = np.empty(r0.shape[:-1])
        acc = self._accel  # the accelerating obstacles: on a finer grid of their own
        sph = self._sphere & ~acc
        if np.any(sph):
            c, s = _sphere_min(r0[..., sph, :], dr[..., sph, :], self._radius[sph])
            clear[..., sph], s_min[..., sph] = c, s
        if np.any(~self._sphere & ~acc):
            box = ~self._sphere & ~acc
            yaw = -self._yaw[box][:, None]
            q0 = _rotate_z(r0[..., box, :], yaw[:, 0])
            dq = _rotate_z(dr[..., box, :], yaw[:, 0])
            c, s = _box_min(q0, dq, self._half[box])
            clear[..., box], s_min[..., box] = c, s
        if np.any(acc):
            clear[..., acc], s_min[..., acc] = self._accelerating_minima(times, pos, grid)

        # Bounds: clearance to each face, linear in s, so its minimum is at an end.
        lo, hi = self.bounds_min_m, self.bounds_max_m
        b0 = np.concatenate([u0[..., 0, :] - lo, hi - u0[..., 0, :]], axis=-1)  # (..., I, 6)
        b1 = np.concatenate([u1[..., 0, :] - lo, hi - u1[..., 0, :]], axis=-1)
        bclear = np.minimum(b0, b1)
        bs = np.where(b1 < b0, 1.0, 0.0)
        clear = np.concatenate([clear, bclear], axis=-1)
        s_min = np.concatenate([s_min, bs], axis=-1)
        return IntervalClearance(
            grid_s=grid,
            step=step,
            clearance_m=clear,
            t_min_s=grid[:-1, None] + s_min * dt[:, None],
            ids=self.ids,
        )

    def _rho(self, t: np.ndarray) -> np.ndarray:
        """The inflations (..., A) of the finely computed obstacles at times t (...)."""
        t = np.asarray(t, dtype=float)
        cols = [np.zeros(t.shape) if f is None else f.at(t) for f in self._inflations]
        return np.stack(cols, axis=-1)

    def _rho_rate(self, t0: np.ndarray, t1: np.ndarray) -> np.ndarray:
        """The largest growth rate (I,) of any inflation on each interval [t0, t1]."""
        rates = [f.max_rate(t0, t1) for f in self._inflations if f is not None]
        return np.max(rates, axis=0) if rates else np.zeros(np.shape(t0))

    def _accelerating_minima(self, times, pos, grid):
        """Clearance lower bounds (module doc) and their s (..., I, A) to the A accelerating
        or inflated obstacles on each interval of `grid`: each interval split into n equal
        parts with |a| h^2 / 8 <= ACCEL_TOL_M and a growth of the inflation of at most
        INFLATION_TOL_M (the worst of them), the least part taken."""
        pk = self._accel_packed
        mid = 0.5 * (grid[:-1] + grid[1:])
        j, rows, _, jc, _ = _segments(pk, mid)  # one piece per interval: grid holds the knots
        if pk.acc is None:
            a = np.zeros((len(mid), len(pk.times), 3))
        else:
            a = np.where((j >= 0)[..., None], pk.acc[rows, jc], 0.0).transpose(1, 0, 2)
        width = np.diff(grid)
        worst = np.linalg.norm(a, axis=-1).max(axis=-1)  # (I,)
        need = width * np.sqrt(worst / (8.0 * ACCEL_TOL_M))
        # rho grows by at most INFLATION_TOL_M on a part: its largest rate x the part's width
        need = np.maximum(need, width * self._rho_rate(grid[:-1], grid[1:]) / INFLATION_TOL_M)
        parts = np.clip(np.ceil(need), 1, MAX_SUBDIVISIONS).astype(int)
        first = np.cumsum(parts) - parts  # each interval's first part
        k = np.arange(parts.sum()) - np.repeat(first, parts)
        h = np.repeat(width / parts, parts)  # (F,)
        fine = np.append(np.repeat(grid[:-1], parts) + k * h, grid[-1])
        upos, _ = _path_at(times, pos, fine)
        opos = np.moveaxis(_positions(pk, fine), 0, 1)  # (F+1, A, 3)
        af = np.repeat(a, parts, axis=0)  # (F, A, 3)
        # Against the chord shifted by the middle of the bow, a h^2 / 16 off (module doc).
        r0 = upos[..., :-1, None, :] - opos[:-1] + af * (h * h / 16.0)[:, None, None]
        dr = (upos[..., 1:, None, :] - opos[1:]) - (upos[..., :-1, None, :] - opos[:-1])
        clear, s = np.empty(r0.shape[:-1]), np.empty(r0.shape[:-1])
        sph = self._sphere[self._accel]
        if np.any(sph):
            radius = self._radius[self._accel][sph]
            clear[..., sph], s[..., sph] = _sphere_min(r0[..., sph, :], dr[..., sph, :], radius)
        if np.any(~sph):
            yaw = -self._yaw[self._accel][~sph]
            q0, dq = _rotate_z(r0[..., ~sph, :], yaw), _rotate_z(dr[..., ~sph, :], yaw)
            half = self._half[self._accel][~sph]
            clear[..., ~sph], s[..., ~sph] = _box_min(q0, dq, half)
        clear -= np.linalg.norm(af, axis=-1) * (h * h / 16.0)[:, None]
        clear -= self._rho(fine[1:])  # the most the inflation reaches on the part: its end
        t = fine[:-1, None] + s * h[:, None]
        least = np.minimum.reduceat(clear, first, axis=-2)  # (..., I, A)
        where = np.arange(len(h))[:, None]
        hit = np.where(clear == np.repeat(least, parts, axis=-2), where, len(h))
        at = np.take_along_axis(t, np.minimum.reduceat(hit, first, axis=-2), axis=-2)
        return least, (at - grid[:-1, None]) / width[:, None]

    def check(self, times_s, positions_m, required_m: float, knots_s=None) -> PathCheck:
        """Check one path (times_s (S+1,), positions_m (S+1, 3)) against `required_m`
        (knots_s: as `interval_clearance`)."""
        pos = np.asarray(positions_m, dtype=float)
        if pos.ndim != 2:
            raise ValueError(f"check takes one path (S+1, 3), got {pos.shape}; use check_batch")
        ic = self.interval_clearance(times_s, pos, knots_s)
        times = np.asarray(times_s, dtype=float)
        per_step = ic.per_step(len(times) - 1)
        imin = np.unravel_index(np.argmin(ic.clearance_m), ic.clearance_m.shape)
        conflict = None
        bad = ic.clearance_m < required_m  # (I, M)
        rows = np.flatnonzero(bad.any(axis=1))
        if len(rows):
            i = rows[0]
            cols = np.flatnonzero(bad[i])
            j = cols[np.lexsort((ic.clearance_m[i, cols], ic.t_min_s[i, cols]))[0]]
            conflict = self._conflict(times, pos, ic, i, j)
        return PathCheck(
            safe=conflict is None,
            min_clearance_m=float(ic.clearance_m[imin]),
            closest_id=ic.ids[imin[1]],
            step_clearance_m=per_step,
            conflict=conflict,
            ids=ic.ids,
        )

    def check_batch(self, times_s, positions_m, required_m: float, knots_s=None) -> BatchCheck:
        """Check a batch of paths (B, S+1, 3) at once: first conflict time and min clearance
        (knots_s: as `interval_clearance`)."""
        ic = self.interval_clearance(times_s, positions_m, knots_s)
        c = ic.clearance_m  # (B, I, M)
        bad = c < required_m
        t = np.where(bad, ic.t_min_s, np.inf)
        first = t.min(axis=(-1, -2))
        return BatchCheck(first_conflict_s=first, min_clearance_m=c.min(axis=(-1, -2)))

    def _conflict(self, times, pos, ic: IntervalClearance, i: int, j: int) -> Conflict:
        t = float(ic.t_min_s[i, j])
        k = int(ic.step[i])
        v = (pos[k + 1] - pos[k]) / (times[k + 1] - times[k])
        p = pos[k] + (t - times[k]) * v
        m = len(self.obstacles)
        if j < m:
            op = self.positions(t)[j]
            ov = self.velocities(t)[j]
        else:  # a bound face: the nearest point on it
            face = j - m
            axis = face % 3
            op = p.copy()
            op[axis] = (self.bounds_min_m if face < 3 else self.bounds_max_m)[axis]
            ov = np.zeros(3)
        return Conflict(
            sim_time_s=t,
            step=k,
            obstacle_id=ic.ids[j],
            clearance_m=float(ic.clearance_m[i, j]),
            uav_position_m=p,
            uav_velocity_mps=v,
            obstacle_position_m=op,
            obstacle_velocity_mps=ov,
        )


@dataclass(frozen=True)
class IntervalClearance:
    """Minimum clearance per interval and obstacle.

    grid_s: (I+1,) interval ends; step: (I,) the path segment of each interval;
    clearance_m, t_min_s: (..., I, M+6) minimum clearance and its time, columns as `ids`.
    """

    grid_s: np.ndarray
    step: np.ndarray
    clearance_m: np.ndarray
    t_min_s: np.ndarray
    ids: tuple[str, ...]

    def per_step(self, steps: int) -> np.ndarray:
        """Minimum clearance (..., S, M+6) per path segment."""
        starts = np.searchsorted(self.step, np.arange(steps))
        return np.minimum.reduceat(self.clearance_m, starts, axis=-2)


@dataclass(frozen=True)
class PathCheck:
    """The check of one path: safe, its minimum clearance (and to what), the first conflict.

    step_clearance_m: (S, M+6) minimum clearance per segment, columns as `ids`.
    """

    safe: bool
    min_clearance_m: float
    closest_id: str
    step_clearance_m: np.ndarray
    conflict: Conflict | None
    ids: tuple[str, ...]


@dataclass(frozen=True)
class BatchCheck:
    """first_conflict_s: (B,) time of the first conflict (inf: none); min_clearance_m: (B,)."""

    first_conflict_s: np.ndarray
    min_clearance_m: np.ndarray


# ---------------------------------------------------------------------------------------------
# Closed-form minima over s in [0, 1] of r(s) = r0 + s dr.
def _sphere_min(r0: np.ndarray, dr: np.ndarray, radius: np.ndarray):
    """Minimum |r(s)| - R over s in [0, 1] and its s; r0, dr (..., 3), radius broadcast."""
    a = np.einsum("...i,...i->...", dr, dr)
    b = np.einsum("...i,...i->...", r0, dr)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(a > 0, np.clip(-b / np.where(a > 0, a, 1.0), 0.0, 1.0), 0.0)
    d = np.linalg.norm(r0 + s[..., None] * dr, axis=-1)
    return d - radius, s


def box_signed_distance(q: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Signed distance (...) of points q (..., 3) in the box frame to a box of half sizes."""
    e = np.abs(q) - half
    outside = np.linalg.norm(np.maximum(e, 0.0), axis=-1)
    return outside + np.minimum(e.max(axis=-1), 0.0)


def _box_min(q0: np.ndarray, dq: np.ndarray, half: np.ndarray):
    """Minimum signed distance of q(s) = q0 + s dq (..., 3) to a box (half sizes broadcast)."""
    half = np.broadcast_to(half, q0.shape)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        # Crossings q_i(s) = +h_i and -h_i.
        lin_a = np.concatenate([q0 - half, -q0 - half], axis=-1)  # (..., 6) the six lines
        lin_b = np.concatenate([dq, -dq], axis=-1)
        cross = -lin_a / lin_b  # l_a(s) = 0  <=>  |q_i| = h_i
        cross = np.where(np.isfinite(cross), np.clip(cross, 0.0, 1.0), 0.0)
        # Root of the derivative of the squared outside distance (piecewise linear, monotone).
        bp = np.sort(
            np.concatenate(
                [np.zeros(q0.shape[:-1] + (1,)), np.ones(q0.shape[:-1] + (1,)), cross], -1
            ),
            -1,
        )
        qb = q0[..., None, :] + bp[..., :, None] * dq[..., None, :]  # (..., 8, 3)
        ex = np.maximum(np.abs(qb) - half[..., None, :], 0.0)
        g = np.sum(ex * np.sign(qb) * dq[..., None, :], axis=-1)  # (..., 8)
        k = np.argmax(g >= 0, axis=-1)  # first breakpoint where g >= 0
        none = ~np.any(g >= 0, axis=-1)
        kp = np.maximum(k - 1, 0)
        g0 = np.take_along_axis(g, kp[..., None], -1)[..., 0]
        g1 = np.take_along_axis(g, k[..., None], -1)[..., 0]
        s0 = np.take_along_axis(bp, kp[..., None], -1)[..., 0]
        s1 = np.take_along_axis(bp, k[..., None], -1)[..., 0]
        denom = g1 - g0
        root = np.where(denom > 0, s0 - g0 * (s1 - s0) / np.where(denom > 0, denom, 1.0), s1)
        root = np.where(k == 0, 0.0, root)
        root = np.where(none, 1.0, np.clip(root, 0.0, 1.0))
        # Kinks of the inside part: pairwise crossings of the six lines.
        la, lb = lin_a[..., _PAIRS[:, 0]], lin_a[..., _PAIRS[:, 1]]
        ka, kb = lin_b[..., _PAIRS[:, 0]], lin_b[..., _PAIRS[:, 1]]
        kink = (lb - la) / (ka - kb)
        kink = np.where(np.isfinite(kink), np.clip(kink, 0.0, 1.0), 0.0)
    cand = np.concatenate([bp, root[..., None], kink], axis=-1)  # (..., 24)
    qc = q0[..., None, :] + cand[..., :, None] * dq[..., None, :]
    sd = box_signed_distance(qc, half[..., None, :])
    best = np.argmin(sd, axis=-1)
    return (
        np.take_along_axis(sd, best[..., None], -1)[..., 0],
        np.take_along_axis(cand, best[..., None], -1)[..., 0],
    )
