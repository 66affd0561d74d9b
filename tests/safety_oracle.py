"""An independent safety oracle for the tests: clearance by dense time sampling, with a proven
bound on its error. It shares no code with `dcuav.gcu.world` or `dcuav.gcu.supervisor` (it
imports neither, nor anything they define): the obstacles' motion is evaluated from the
scenario's own data, the distances are written here again, differently where there is a choice.

What it computes. A UAV path is given by samples (t_k, p_k), k = 0..S, and is straight at
constant velocity u_k = (p_{k+1} - p_k) / (t_{k+1} - t_k) between them (the flown path of
summary.json's ``flown`` rows [t, x, y, z], or a plan with its hover tail). Against it:

- obstacles as the scenario describes them (`ObstacleSpec`): a constant velocity,
  c(t) = position_m + t velocity_mps for every t (static: velocity 0), or waypoints
  (t_j, c_j), linear between them and held still before the first and after the last
  (`numpy.interp` per axis, which holds its end values), or piecewise-constant acceleration
  (rows (t_j, a_j), t_0 = 0, each a_j from t_j to t_{j+1}, the last for ever) from
  position_m and velocity_mps at t = 0, summed piece by piece, c(t) = c_0 + v_0 t +
  sum_j [a_j clip(t - t_j, 0, h_j)^2 / 2 + a_j h_j max(t - t_{j+1}, 0)], h_j = t_{j+1} - t_j
  (at constant velocity before t = 0); a sphere of radius R, distance
  |r| - R, or a box of edge lengths size_m yawed by psi about z, distance sd(q), q the
  relative position in the box frame (q_x = cos psi r_x + sin psi r_y, q_y = -sin psi r_x +
  cos psi r_y, q_z = r_z) and sd(q) = |q - clamp(q, -h, h)| outside, -min_i(h_i - |q_i|)
  inside (h = size_m / 2): negative inside;
- the world bounds as six faces, clearance p_i - lo_i and hi_i - p_i;
- other UAVs: their flown paths as moving points (piecewise linear, held before the first and
  after the last sample), each the centre of a sphere of radius safety_radius_m (as the
  summary measures them), so clearance >= safety_radius_m means centres >= 2 x
  safety_radius_m apart.

Every column (obstacle, face, UAV) is sampled on every path segment at n_k equally spaced
times t_k + i h_k, i = 0..n_k - 1, h_k = (t_{k+1} - t_k) / (n_k - 1), both ends included.

The error bound (proof). Fix one column and one segment [a, b] = [t_k, t_{k+1}]; let
d(t) = f(r(t)) be its clearance, r(t) the relative position (p(t) - c(t); for a face, p(t)).

1. f is 1-Lipschitz: |f(x) - f(y)| <= |x - y|.
   Sphere: f(r) = |r| - R, by the triangle inequality. Face: f(p) = +-(p_i - bound), and
   |x_i - y_i| <= |x - y|. Box: f(r) = sd(Q r) with Q a rotation about z (an isometry: it
   preserves |x - y|), sd the signed distance to the box B = [-h, h]: dist(q, B) outside,
   -dist(q, boundary of B) inside (for a box the nearest boundary point lies on the nearest
   face, so that is min_i(h_i - |q_i|), and clamping gives the nearest point of B outside).
   The distance to a set is 1-Lipschitz, so sd is when x and y lie on the same side; when x
   is outside and y inside, the segment [x, y] meets the boundary at some z, and
   |sd(x) - sd(y)| = dist(x, B) + dist(y, boundary) <= |x - z| + |z - y| = |x - y|.
2. r is V_k-Lipschitz on [a, b]: the UAV moves at constant speed |u_k|; an obstacle or
   another UAV is piecewise linear, with speed at most w_k = the largest |c_{j+1} - c_j| /
   (t_{j+1} - t_j) over its pieces that overlap (a, b) (0 while held; |velocity_mps| for a
   constant velocity; 0 for a face). An accelerating obstacle's velocity varies within the
   segment: it is linear in t between the row times, and a norm of a linear function is
   convex, so its largest value over [a, b] is at a, at b or at a row time inside: w_k is the
   largest |c'| there. So |r'(t)| <= V_k = |u_k| + w_k wherever r is
   differentiable (all but finitely many t), and |r(t) - r(s)| <= V_k |t - s|.
3. Hence d is V_k-Lipschitz on [a, b]. Every t in [a, b] is within h_k / 2 of a sample t_i,
   so d(t) >= d(t_i) - V_k h_k / 2 >= m - V_k h_k / 2, with m the least sampled value; and
   the true minimum is <= m, since the samples are points of [a, b]. So

       m - V_k h_k / 2  <=  min over [a, b] of d  <=  m.

   n_k = ceil(V_k (b - a) / (2 eps)) + 1 makes the bound V_k h_k / 2 <= eps (`tol_m`, 1e-3 m
   unless asked otherwise); n_k is capped at `MAX_SAMPLES` per segment (memory), and the
   bound reported is always V_k h_k / 2 of the spacing actually used (per column, with that
   column's own V_k), so it holds with or without the cap.

Floating point adds a relative error of a few 1e-16 to each sampled value (about 1e-13 m at
the coordinates of these worlds), far below eps; callers that compare with the product's
numbers add `FLOAT_M` for it.

Collision episodes, as the summary counts them (`Supervisor.summary`): per column separately
(each obstacle, each bound face, each other UAV), the maximal runs of consecutive path
segments whose minimum clearance is below safety_radius_m (strictly; not below 0). So two dips
within one segment are one episode, and two obstacles violated at once are two. The oracle
knows each segment minimum only within [m - bound, m]: a segment is certainly below when
m < threshold, certainly not when m - bound >= threshold, and undecided in between;
`Clearance.episodes` returns the least and the most episodes over every resolution of the
undecided segments (equal when none is undecided).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

DEFAULT_TOL_M = 1e-3  # eps of the proof: the largest sampling error accepted by default
MAX_SAMPLES = 2_000_000  # samples per segment at most (bounds time and memory)
FLOAT_M = 1e-9  # float round-off allowance (module doc) when comparing with the product
FACES = tuple(f"bounds:{axis}_{end}" for end in ("min", "max") for axis in "xyz")


# ---------------------------------------------------------------------------------------------
# Motions: where a centre is at times t (n,), and how fast it can move over (a, b).
@dataclass(frozen=True)
class Linear:
    """c(t) = position_m + t velocity_mps, for every t (the scenario's position at t = 0)."""

    position_m: np.ndarray
    velocity_mps: np.ndarray

    def at(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return self.position_m[None, :] + t[:, None] * self.velocity_mps[None, :]

    def max_speed(self, a: float, b: float) -> float:
        return math.sqrt(sum(float(v) ** 2 for v in self.velocity_mps))


@dataclass(frozen=True)
class Waypoints:
    """Linear between (times_s[j], points_m[j]), held before the first and after the last."""

    times_s: np.ndarray
    points_m: np.ndarray

    def at(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return np.stack([np.interp(t, self.times_s, self.points_m[:, i]) for i in range(3)], -1)

    def max_speed(self, a: float, b: float) -> float:
        best = 0.0
        for j in range(len(self.times_s) - 1):  # bounded: one pass over the pieces
            t0, t1 = float(self.times_s[j]), float(self.times_s[j + 1])
            if t0 < b and t1 > a:  # the piece overlaps (a, b)
                step = math.dist(self.points_m[j + 1], self.points_m[j])
                best = max(best, step / (t1 - t0))
        return best


@dataclass(frozen=True)
class Accelerating:
    """From position_m and velocity_mps at t = 0, acceleration accels_mps2[j] from times_s[j]
    (times_s[0] = 0) to times_s[j + 1], the last one for ever; constant velocity before 0."""

    position_m: np.ndarray
    velocity_mps: np.ndarray
    times_s: np.ndarray
    accels_mps2: np.ndarray

    def at(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        out = self.position_m[None, :] + t[:, None] * self.velocity_mps[None, :]
        last = max(float(t.max(initial=0.0)), float(self.times_s[-1])) + 1.0  # past every t
        ends = np.append(self.times_s[1:], last)
        for t0, t1, a in zip(self.times_s, ends, self.accels_mps2, strict=True):
            inside = np.clip(t - t0, 0.0, t1 - t0)  # time accelerated in this piece so far
            beyond = np.maximum(t - t1, 0.0)  # time since, at the velocity it gained
            out = out + (0.5 * inside**2 + (t1 - t0) * beyond)[:, None] * a[None, :]
        return out

    def velocity_at(self, t: float) -> np.ndarray:
        ends = np.append(self.times_s[1:], np.inf)
        v = self.velocity_mps.copy()
        for t0, t1, a in zip(self.times_s, ends, self.accels_mps2, strict=True):
            v = v + min(max(t - t0, 0.0), t1 - t0) * a
        return v

    def max_speed(self, a: float, b: float) -> float:
        ts = [a, b] + [float(t) for t in self.times_s if a < t < b]
        return max(math.sqrt(float(self.velocity_at(t) @ self.velocity_at(t))) for t in ts)


def accelerating(position_m, velocity_mps, rows) -> Accelerating:
    r = np.array(rows, dtype=float).reshape(-1, 4)
    if len(r) == 0 or r[0, 0] != 0.0 or np.any(np.diff(r[:, 0]) <= 0):
        raise ValueError("acceleration rows need strictly increasing times from t = 0")
    return Accelerating(
        np.array(position_m, dtype=float), np.array(velocity_mps, dtype=float), r[:, 0], r[:, 1:]
    )


def waypoints(times_s, points_m) -> Waypoints:
    t = np.array(times_s, dtype=float).reshape(-1)
    p = np.array(points_m, dtype=float).reshape(-1, 3)
    if len(t) != len(p) or len(t) == 0 or np.any(np.diff(t) <= 0):
        raise ValueError("waypoints need K >= 1 strictly increasing times and (K, 3) points")
    return Waypoints(t, p)


def linear(position_m, velocity_mps=(0.0, 0.0, 0.0)) -> Linear:
    return Linear(np.array(position_m, dtype=float), np.array(velocity_mps, dtype=float))


# ---------------------------------------------------------------------------------------------
# Shapes: clearance from the relative position r = p - c (n, 3).
@dataclass(frozen=True)
class Sphere:
    radius_m: float

    def clearance(self, r: np.ndarray) -> np.ndarray:
        return np.sqrt(np.sum(r * r, axis=-1)) - self.radius_m


@dataclass(frozen=True)
class Box:
    """Edge lengths size_m, yawed by yaw_rad about z."""

    size_m: tuple[float, float, float]
    yaw_rad: float = 0.0

    def clearance(self, r: np.ndarray) -> np.ndarray:
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        q = np.stack([c * r[:, 0] + s * r[:, 1], -s * r[:, 0] + c * r[:, 1], r[:, 2]], -1)
        h = 0.5 * np.array(self.size_m, dtype=float)
        nearest = np.minimum(np.maximum(q, -h), h)  # the closest point of the box
        outside = np.sqrt(np.sum((q - nearest) ** 2, axis=-1))
        inside = np.all(np.abs(q) <= h, axis=-1)
        depth = np.min(h - np.abs(q), axis=-1)  # to the nearest face, from inside
        return np.where(inside, -depth, outside)


@dataclass(frozen=True)
class Body:
    """Something to keep clear of: a shape whose centre moves by `motion`."""

    id: str
    motion: Linear | Waypoints | Accelerating
    shape: Sphere | Box


@dataclass(frozen=True)
class Scene:
    bodies: tuple[Body, ...]
    bounds_min_m: np.ndarray
    bounds_max_m: np.ndarray

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(b.id for b in self.bodies) + FACES

    def with_bodies(self, extra) -> Scene:
        return Scene(self.bodies + tuple(extra), self.bounds_min_m, self.bounds_max_m)


def body_from_spec(spec) -> Body:
    """A scenario obstacle (`ObstacleSpec`, read by attribute) as a `Body`."""
    if spec.waypoints is not None:
        w = np.array(spec.waypoints, dtype=float)
        motion = waypoints(w[:, 0], w[:, 1:4])
    elif spec.accel_mps2 is not None:
        motion = accelerating(spec.position_m, spec.velocity_mps, spec.accel_mps2)
    else:
        motion = linear(spec.position_m, spec.velocity_mps)
    if spec.shape == "sphere":
        shape = Sphere(float(spec.radius_m))
    elif spec.shape == "box":
        shape = Box(tuple(float(x) for x in spec.size_m), float(spec.yaw_rad))
    else:
        raise ValueError(f"unknown shape {spec.shape!r}")
    return Body(spec.id, motion, shape)


def scene_from_scenario(sc, *, known_at_s: float | None = None) -> Scene:
    """The scenario's obstacles (all of them, or those known at `known_at_s`) and bounds."""
    specs = [o for o in sc.obstacles if known_at_s is None or o.known_from_s <= known_at_s]
    return Scene(
        tuple(body_from_spec(o) for o in specs),
        np.array(sc.bounds_min_m, dtype=float),
        np.array(sc.bounds_max_m, dtype=float),
    )


def uav_body(uav_id: str, times_s, points_m, safety_radius_m: float) -> Body:
    """Another UAV: a sphere of safety_radius_m about its (held) piecewise-linear path."""
    return Body(f"uav:{uav_id}", waypoints(times_s, points_m), Sphere(float(safety_radius_m)))


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Clearance:
    """Per path segment k (S) and column j (M: `ids`): the least sampled clearance
    `sampled_m`, its time `at_s`, and the proven bound `bound_m` (module doc): the true
    segment minimum lies in [sampled_m - bound_m, sampled_m]."""

    ids: tuple[str, ...]
    times_s: np.ndarray
    sampled_m: np.ndarray
    at_s: np.ndarray
    bound_m: np.ndarray

    @property
    def lower_m(self) -> np.ndarray:
        return self.sampled_m - self.bound_m

    @property
    def min_sampled_m(self) -> float:
        return float(self.sampled_m.min())

    @property
    def min_lower_m(self) -> float:
        """A proven lower bound on the minimum clearance over the whole path."""
        return float(self.lower_m.min())

    @property
    def max_bound_m(self) -> float:
        return float(self.bound_m.max())

    @property
    def closest_id(self) -> str:
        return self.ids[int(np.argmin(self.sampled_m.min(axis=0)))]

    def column(self, obstacle_id: str) -> int:
        return self.ids.index(obstacle_id)

    def below(self, threshold_m: float) -> tuple[np.ndarray, np.ndarray]:
        """(certainly, possibly) below threshold, each (S, M) bool, per segment minimum."""
        return self.sampled_m < threshold_m, self.lower_m < threshold_m

    def episodes(self, threshold_m: float) -> tuple[int, int]:
        """Least and most collision episodes (module doc) over the undecided segments."""
        surely, maybe = self.below(threshold_m)
        lo = hi = 0
        for j in range(surely.shape[1]):  # bounded: one column at a time
            a, b = _run_count_range(surely[:, j], maybe[:, j])
            lo, hi = lo + a, hi + b
        return lo, hi


def _run_count_range(surely: np.ndarray, maybe: np.ndarray) -> tuple[int, int]:
    """Least and most runs of True in a bool sequence: True where `surely`, False where not
    `maybe`, free elsewhere (dynamic programming over the previous value)."""
    inf = 1 << 30
    best = {False: (0, 0), True: (inf, -inf)}  # (min, max) runs so far, ending in False/True
    for s, m in zip(surely.tolist(), maybe.tolist(), strict=True):
        allowed = (True,) if s else ((False, True) if m else (False,))
        new = {False: (inf, -inf), True: (inf, -inf)}
        for x in allowed:
            for prev, (lo, hi) in best.items():
                if lo > hi:  # unreachable
                    continue
                add = 1 if (x and not prev) else 0
                cur = new[x]
                new[x] = (min(cur[0], lo + add), max(cur[1], hi + add))
        best = new
    reach = [v for v in best.values() if v[0] <= v[1]]
    return min(v[0] for v in reach), max(v[1] for v in reach)


def clearance(times_s, points_m, scene: Scene, *, tol_m: float = DEFAULT_TOL_M) -> Clearance:
    """Sample the path (times_s (S+1,), points_m (S+1, 3)) against every column of `scene`."""
    t = np.array(times_s, dtype=float).reshape(-1)
    p = np.array(points_m, dtype=float).reshape(-1, 3)
    if len(t) < 2 or len(p) != len(t) or np.any(np.diff(t) <= 0):
        raise ValueError("a path needs S + 1 >= 2 strictly increasing times and (S + 1, 3) points")
    lo, hi = scene.bounds_min_m, scene.bounds_max_m
    m = len(scene.bodies) + 6
    S = len(t) - 1
    sampled, at, bound = np.empty((S, m)), np.empty((S, m)), np.empty((S, m))
    for k in range(S):  # bounded: one segment at a time
        a, b = float(t[k]), float(t[k + 1])
        own = math.dist(p[k + 1], p[k]) / (b - a)
        speeds = [own + body.motion.max_speed(a, b) for body in scene.bodies] + [own] * 6
        need = max(speeds) * (b - a) / (2.0 * tol_m)
        n = int(min(max(math.ceil(need) + 1, 2), MAX_SAMPLES))
        ts = np.linspace(a, b, n)
        frac = (ts - a) / (b - a)
        pos = p[k][None, :] + frac[:, None] * (p[k + 1] - p[k])[None, :]
        cols = [body.shape.clearance(pos - body.motion.at(ts)) for body in scene.bodies]
        cols += [pos[:, i] - lo[i] for i in range(3)] + [hi[i] - pos[:, i] for i in range(3)]
        h = (b - a) / (n - 1)
        for j, c in enumerate(cols):
            i = int(np.argmin(c))
            sampled[k, j], at[k, j] = float(c[i]), float(ts[i])
            bound[k, j] = speeds[j] * h / 2.0
    return Clearance(scene.ids, t, sampled, at, bound)


def clearance_at(t_s: float, position_m, body_or_face, scene: Scene | None = None) -> float:
    """The exact clearance of one point at one time to a `Body`, or to a face (its name in
    `FACES`, with `scene` for the bounds): a point evaluation, no sampling."""
    p = np.array(position_m, dtype=float).reshape(1, 3)
    if isinstance(body_or_face, Body):
        c = body_or_face.motion.at(np.array([float(t_s)]))
        return float(body_or_face.shape.clearance(p - c)[0])
    face = FACES.index(body_or_face)
    axis = face % 3
    if face < 3:
        return float(p[0, axis] - scene.bounds_min_m[axis])
    return float(scene.bounds_max_m[axis] - p[0, axis])


def path_at(times_s, points_m, t_s: float) -> np.ndarray:
    """The piecewise-linear path's position at t_s (inside its time span)."""
    t = np.asarray(times_s, dtype=float)
    p = np.asarray(points_m, dtype=float)
    return np.array([np.interp(t_s, t, p[:, i]) for i in range(3)])


# ---------------------------------------------------------------------------------------------
# Runs: the summary's flown paths.
def flown_paths(summary: dict) -> dict[str, np.ndarray]:
    """Each UAV's flown rows (S+1, 4) [t, x, y, z] as the summary gives them."""
    return {
        uid: np.array(u["flown"], dtype=float).reshape(-1, 4) for uid, u in summary["uavs"].items()
    }


def flown_clearance(
    summary: dict, scenario, uav_id: str, *, tol_m: float = DEFAULT_TOL_M
) -> Clearance:
    """The clearance of one UAV's flown path in a run: to every obstacle of the scenario
    (known to the GCU or not), the bounds, and every other UAV's flown path."""
    s = scenario.safety_radius_m
    paths = flown_paths(summary)
    others = [
        uav_body(oid, f[:, 0], f[:, 1:4], s) for oid, f in sorted(paths.items()) if oid != uav_id
    ]
    own = paths[uav_id]
    if len(own) == 1:  # one sample: the point held over one step (as the summary measures it)
        own = np.vstack([own, own + [scenario.dt_s, 0.0, 0.0, 0.0]])
    scene = scene_from_scenario(scenario).with_bodies(others)
    return clearance(own[:, 0], own[:, 1:4], scene, tol_m=tol_m)


# ---------------------------------------------------------------------------------------------
# Closed forms for constructing test cases.
def nearest_on_polyline(point_m, vertices_m) -> tuple[float, np.ndarray]:
    """Exact distance from a point to a polyline (K, 3), and the nearest point on it: per
    segment, the projection clipped to the segment."""
    c = np.asarray(point_m, dtype=float)
    v = np.asarray(vertices_m, dtype=float).reshape(-1, 3)
    best, where = math.inf, v[0]
    for a, b in zip(v[:-1], v[1:], strict=True):  # bounded: one pass over the segments
        ab = b - a
        den = float(ab @ ab)
        s = 0.0 if den == 0.0 else min(max(float((c - a) @ ab) / den, 0.0), 1.0)
        q = a + s * ab
        d = math.dist(c, q)
        if d < best:
            best, where = d, q
    if len(v) == 1:
        best, where = math.dist(c, v[0]), v[0]
    return best, where
