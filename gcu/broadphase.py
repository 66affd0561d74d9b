"""A broad phase before the GCU's exact checks (issue 17): which obstacles can come near a
path at all, so that the exact continuous-time check (`dcuav.gcu.world`) runs on those only,
with results identical to the check against the whole world.

What it holds. The columns of a supervisor's check are the obstacles the GCU knows (a `World`)
followed by the traffic: every other UAV's entries (its approved plan, where else it may be),
spheres on piecewise-linear paths, in the order the supervisor lists them. `BroadPhase` keeps
them between checks and is told when they change (`set_world`, `set_entries`): nothing is
rebuilt per check. It keeps two things:

- a spatial hash: cubic cells of side `cell_m`; each obstacle whose motion stays in a bounded
  region for all time (a waypoint path held before its first and after its last waypoint:
  every traffic entry, a patrol) is listed in every cell that meets one of its swept boxes,
  the axis-aligned box of each straight piece of its centre's path grown by its extent e (a
  sphere's radius, a box's half diagonal). The others (moving at constant velocity for ever,
  accelerating, or grown by a sensed envelope) are listed nowhere and kept in every check
  ("always");
- the knot times of every obstacle and entry (a multiset: a time, how many motions have it),
  since the exact check splits a path's steps at the knots of every obstacle of its world
  (far ones too): the check on fewer columns is given the same knots, so its grid, and every
  number it computes for a column, is the one of the whole world.

The query and why it is conservative. A check of paths u(t) (straight pieces between their
samples) at radius R keeps the "always" obstacles and every hashed one listed in a cell that
meets a swept box of u grown by R; the rest are dropped. Claim: a dropped obstacle has
clearance > R from u at every time. Suppose its clearance at some time t is <= R. Then some
point x of the obstacle (its nearest point to u(t); u(t) itself when u(t) is inside it)
is within R of u(t) (clearance = distance to the surface, negative inside, and the body lies
within e of the centre c(t)). u(t) lies in the swept box of u's piece containing t, so x lies
in that box grown by R: in one of the query's cells. c(t) lies on one straight piece of the
obstacle's path (or at a held end, which is the first or the last point of the path: in the
box of the first or last piece), so x, within e of c(t), lies in that piece's box grown by e:
in one of the cells the obstacle is listed in. The cell that contains x is in both lists, so
the obstacle was kept. Contradiction. (Cells are half-open, [i c, (i + 1) c), a point in
exactly one; a box [lo, hi] meets the cells floor(lo / c) .. floor(hi / c) on each axis.)

So the check on the kept columns, with the knots of all, finds the same conflicts and the
same values for every kept column as the check against the whole world (the exact
computation is elementwise per column; the accelerating and inflated columns, whose
subdivision depends on all of them together, are always kept). It reports the minimum
clearance of the whole world exactly when that minimum is <= R: every column below it is
kept. `View.check` with exact_min (the default) widens R to the minimum it found when that
is larger (a second query; at most the distance to the nearest world bound, which is always
a column) and checks again: then min_clearance_m and closest_id are the whole world's too.
Monitoring needs only `safe` and the conflict (exact_min=False): one query at the required
clearance.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from dcuav.gcu.world import BatchCheck, Obstacle, PathCheck, World

DEFAULT_CELL_M = 16.0  # a few planner steps of a UAV at cruise: a path meets a few cells


# ---------------------------------------------------------------------------------------------
def extent_m(o: Obstacle) -> float:
    """How far the obstacle's body reaches from its centre (a sphere's radius, a box's half
    diagonal, whatever its yaw)."""
    if o.shape == "sphere":
        return float(o.radius_m)
    return float(np.linalg.norm(o.half_size_m))


def hashable(o: Obstacle) -> bool:
    """The obstacle stays in the swept boxes of its waypoint path for all time: held at its
    ends, no acceleration, no envelope."""
    m = o.motion
    return (
        o.inflation is None
        and (m.accelerations_mps2 is None or not np.any(m.accelerations_mps2))
        and not np.any(m.velocity_before_mps)
        and not np.any(m.velocity_after_mps)
    )


def swept_boxes(points_m: np.ndarray, grow_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The boxes (lo, hi, each (P, 3)) of the straight pieces between consecutive points
    (P+1, 3) (one point: itself), grown by grow_m."""
    p = np.asarray(points_m, dtype=float).reshape(-1, 3)
    if len(p) == 1:
        return p - grow_m, p + grow_m
    a, b = p[:-1], p[1:]
    return np.minimum(a, b) - grow_m, np.maximum(a, b) + grow_m


def cells(lo: np.ndarray, hi: np.ndarray, cell_m: float) -> set[tuple[int, int, int]]:
    """Every cell (integer triple) that meets one of the boxes lo..hi ((B, 3) each)."""
    i0 = np.floor(np.asarray(lo) / cell_m).astype(np.int64).reshape(-1, 3)
    i1 = np.floor(np.asarray(hi) / cell_m).astype(np.int64).reshape(-1, 3)
    span = i1 - i0 + 1
    out: set[tuple[int, int, int]] = set()
    small = np.all(span == 1, axis=1)
    out.update(map(tuple, i0[small].tolist()))
    for a, b in zip(i0[~small].tolist(), i1[~small].tolist(), strict=True):
        for x in range(a[0], b[0] + 1):  # bounded: the box's cells
            for y in range(a[1], b[1] + 1):
                for z in range(a[2], b[2] + 1):
                    out.add((x, y, z))
    return out


class KnotSet:
    """A multiset of knot times: sorted distinct values and how many motions have each."""

    def __init__(self) -> None:
        self.values = np.zeros(0)
        self.counts = np.zeros(0, dtype=np.int64)

    def add(self, times_s: np.ndarray, sign: int = 1) -> None:
        """Add (sign -1: remove) one motion's knot times (distinct: a motion's times increase)."""
        t = np.asarray(times_s, dtype=float).reshape(-1)
        if len(t) == 0:
            return
        idx = np.searchsorted(self.values, t)
        found = idx < len(self.values)
        found[found] = self.values[idx[found]] == t[found]
        if sign < 0:
            if not np.all(found):
                raise ValueError("removing knot times that were never added")
            np.subtract.at(self.counts, idx, 1)
            return
        np.add.at(self.counts, idx[found], 1)
        if not np.all(found):
            new = t[~found]
            values = np.concatenate([self.values, new])
            counts = np.concatenate([self.counts, np.ones(len(new), dtype=np.int64)])
            order = np.argsort(values, kind="stable")
            self.values, self.counts = values[order], counts[order]
        if np.count_nonzero(self.counts == 0) > len(self.counts) // 2:  # compact now and then
            keep = self.counts > 0
            self.values, self.counts = self.values[keep], self.counts[keep]

    def inside(self, t0_s: float, t1_s: float, minus: list[np.ndarray] = ()) -> np.ndarray:
        """The distinct knots strictly inside (t0_s, t1_s), the motions `minus` (their knot
        times, each added once before) left out."""
        lo = int(np.searchsorted(self.values, t0_s, side="right"))
        hi = int(np.searchsorted(self.values, t1_s, side="left"))
        if hi <= lo:
            return np.zeros(0)
        v, c = self.values[lo:hi], self.counts[lo:hi].copy()
        for t in minus:
            t = t[(t > t0_s) & (t < t1_s)]
            np.subtract.at(c, np.searchsorted(v, t), 1)
        return v[c > 0]


# ---------------------------------------------------------------------------------------------
@dataclass
class _WorldPart:
    """A known world, hashed: its obstacles (columns 0..M-1), those always kept, the cells."""

    world: World
    always: list[int]
    grid: dict
    knots: np.ndarray
    boxes: np.ndarray  # (M, 2, 3) each obstacle's whole swept box (the always: infinite)


@dataclass
class _Entry:
    """One owner's traffic entries (its rank: where its columns go), their cells and knots."""

    rank: int
    obstacles: tuple[Obstacle, ...]
    cells: tuple[set, ...]
    knots: tuple[np.ndarray, ...]
    boxes: np.ndarray  # (E, 2, 3) each entry's whole swept box


class BroadPhase:
    """The columns of the supervisor's checks, hashed in space (module doc).

    World obstacles come first, in their order; then the entries of every owner, by rank,
    each owner's in the order given. `view(owner)` checks paths against all of them but the
    owner's own entries, as `World.check` / `World.check_batch` would against the whole.
    """

    def __init__(self, bounds_min_m, bounds_max_m, cell_m: float = DEFAULT_CELL_M) -> None:
        if not cell_m > 0:
            raise ValueError(f"cell_m must be > 0, got {cell_m!r}")
        self.bounds_min_m = np.asarray(bounds_min_m, dtype=float)
        self.bounds_max_m = np.asarray(bounds_max_m, dtype=float)
        self.cell_m = float(cell_m)
        self._parts: list[_WorldPart] = []  # a few known worlds (sensed: monitor, approvals)
        self._part: _WorldPart | None = None
        self._entries: dict[str, _Entry] = {}
        self._grid: dict[tuple, set[str]] = {}  # cell -> owners with an entry there
        self._knots = KnotSet()
        self._always: dict[str, int] = {}  # owners with an unhashable entry (none in practice)
        # The change log: each new traffic obstacle (a sequence number, its owner, its cells),
        # so that a path proven clear can tell whether anything new has come near it since.
        self.seq = 0
        self._log_seq: list[int] = []
        self._log: list[tuple[str, set]] = []

    # -- what it holds -----------------------------------------------------------------------
    def set_world(self, world: World) -> None:
        """The known world of the next views (kept: the same object again costs nothing)."""
        for part in self._parts:
            if part.world is world:
                self._part = part
                return
        grid: dict[tuple, list[int]] = {}
        always = []
        knots = []
        boxes = np.empty((len(world.obstacles), 2, 3))
        boxes[:, 0], boxes[:, 1] = -np.inf, np.inf
        for j, o in enumerate(world.obstacles):
            knots.append(o.motion.times_s)
            if not hashable(o):
                always.append(j)
                continue
            lo, hi = swept_boxes(o.motion.positions_m, extent_m(o))
            boxes[j] = lo.min(axis=0), hi.max(axis=0)
            for c in cells(lo, hi, self.cell_m):
                grid.setdefault(c, []).append(j)
        flat = np.unique(np.concatenate(knots)) if knots else np.zeros(0)
        self._part = _WorldPart(world, always, grid, flat, boxes)
        self._parts = [self._part, *self._parts[:3]]

    def set_entries(self, owner: str, rank: int, obstacles: tuple[Obstacle, ...]) -> None:
        """Replace `owner`'s traffic entries (its columns sort by rank, then in this order)."""
        old = self._entries.pop(owner, None)
        kept = () if old is None else old.obstacles
        if old is not None:
            for cs in old.cells:
                for c in cs:
                    self._grid[c].discard(owner)
            for t in old.knots:
                self._knots.add(t, -1)
            self._always.pop(owner, None)
        if not obstacles:
            return
        all_cells, all_knots = [], []
        boxes = np.empty((len(obstacles), 2, 3))
        boxes[:, 0], boxes[:, 1] = -np.inf, np.inf
        for i, o in enumerate(obstacles):
            t = np.asarray(o.motion.times_s, dtype=float)
            all_knots.append(t)
            self._knots.add(t)
            if not hashable(o):
                self._always[owner] = rank
                all_cells.append(set())
                continue
            lo, hi = swept_boxes(o.motion.positions_m, extent_m(o))
            boxes[i] = lo.min(axis=0), hi.max(axis=0)
            cs = cells(lo, hi, self.cell_m)
            all_cells.append(cs)
            for c in cs:
                self._grid.setdefault(c, set()).add(owner)
            if not any(o is k for k in kept):  # new: it may come near a path proven clear
                self.seq += 1
                self._log_seq.append(self.seq)
                self._log.append((owner, cs))
        self._entries[owner] = _Entry(
            rank, tuple(obstacles), tuple(all_cells), tuple(all_knots), boxes
        )

    def changed_near(self, since: int, owner: str | None, near: set | None) -> bool:
        """Whether an obstacle of another owner than `owner` came in after change `since` in
        one of the cells `near` (None: anywhere; an unhashable one: anywhere)."""
        i = bisect.bisect_right(self._log_seq, since)
        for k, cs in self._log[i:]:
            if k != owner and (near is None or k in self._always or not cs.isdisjoint(near)):
                return True
        return False

    def entries(self, owner: str) -> tuple[Obstacle, ...]:
        e = self._entries.get(owner)
        return () if e is None else e.obstacles

    def view(self, owner: str | None, *, exact_min: bool = True) -> View:
        """Checks against the known world and every owner's entries but `owner`'s (exact_min:
        the default of its checks, `View`)."""
        if self._part is None:
            raise ValueError("BroadPhase.view before set_world")
        return View(self, self._part, owner, exact_min=exact_min)

    # -- queries -----------------------------------------------------------------------------
    def _columns(self, part: _WorldPart, owner, lo, hi) -> tuple[list[Obstacle], set]:
        """The kept columns (in the whole world's order) for query boxes lo..hi, and the
        query's cells."""
        qc = cells(lo, hi, self.cell_m)
        kept_world = set(part.always)
        owners = set(self._always)
        for c in qc:
            js = part.grid.get(c)
            if js:
                kept_world.update(js)
            os_ = self._grid.get(c)
            if os_:
                owners.update(os_)
        owners.discard(owner)
        js = sorted(kept_world)
        obs = [part.world.obstacles[j] for j in js]
        boxes = [part.boxes[js]]
        for k in sorted(owners, key=lambda k: self._entries[k].rank):
            e = self._entries[k]
            obs.extend(e.obstacles)
            boxes.append(e.boxes)
        if not obs:
            return obs, qc
        # Of those, the ones whose whole swept box meets a query box (a finer test of the same
        # kind: a point within R of the path lies in both).
        b = np.concatenate(boxes)  # (C, 2, 3)
        overlap = (lo[:, None, :] <= b[None, :, 1, :]) & (hi[:, None, :] >= b[None, :, 0, :])
        meet = overlap.all(axis=-1).any(axis=0)
        return [o for o, m in zip(obs, meet, strict=True) if m], qc

    def _knots_for(self, part: _WorldPart, owner, t0: float, t1: float) -> np.ndarray:
        own = self._entries.get(owner)
        traffic = self._knots.inside(t0, t1, own.knots if own is not None else ())
        w = part.knots
        w = w[(w > t0) & (w < t1)]
        return np.union1d(w, traffic)


class View:
    """Checks against one known world and the traffic of every owner but one (module doc).
    Same results as `World.check` / `World.check_batch` against the whole world; exact_min
    False: min_clearance_m and closest_id (and PathCheck.step_clearance_m and ids, always: of
    the kept columns only) are the whole world's only where the path is not safe, else the
    least over the kept columns (at least required_m)."""

    def __init__(
        self, bp: BroadPhase, part: _WorldPart, owner: str | None, *, exact_min: bool = True
    ) -> None:
        self.bp, self.part, self.owner = bp, part, owner
        self.exact_min = exact_min
        self.world = part.world  # the known world it checks against (with the traffic)
        self.seq = bp.seq  # the change log's position when the view was made
        self.cells: set | None = None  # the cells of its first query (at the required radius)

    def _world(self, times, pos, radius_m: float):
        lo, hi = swept_boxes_batch(pos, radius_m)
        obs, qc = self.bp._columns(self.part, self.owner, lo, hi)
        if self.cells is None:
            self.cells = qc
        w = World(tuple(obs), self.bp.bounds_min_m, self.bp.bounds_max_m)
        return w, self.bp._knots_for(self.part, self.owner, float(times[0]), float(times[-1]))

    def kept_ids(self, times_s, positions_m, radius_m: float) -> tuple[str, ...]:
        """The ids of the columns a check at radius_m keeps (every other one is further than
        radius_m from the path at every time: module doc)."""
        world, _ = self._world(np.asarray(times_s, float), np.asarray(positions_m, float), radius_m)
        return tuple(o.id for o in world.obstacles)

    def clear_until(self, times_s, positions_m, required_m: float) -> float:
        """When the path (S+1,) / (S+1, 3) first may come closer than required_m: the start
        of its first interval with a clearance below it (inf: never, on the whole path);
        before that time the path is clear of everything (module doc)."""
        times = np.asarray(times_s, dtype=float)
        pos = np.asarray(positions_m, dtype=float)
        world, knots = self._world(times, pos, required_m)
        ic = world.interval_clearance(times, pos, knots)
        bad = np.flatnonzero((ic.clearance_m < required_m).any(axis=-1))
        return float(ic.grid_s[bad[0]]) if len(bad) else math.inf

    def check(self, times_s, positions_m, required_m: float, *, exact_min=None) -> PathCheck:
        """`World.check` against the whole world (exact_min: None, the view's default)."""
        exact_min = self.exact_min if exact_min is None else exact_min
        times = np.asarray(times_s, dtype=float)
        pos = np.asarray(positions_m, dtype=float)
        world, knots = self._world(times, pos, required_m)
        chk = world.check(times, pos, required_m, knots_s=knots)
        if exact_min and chk.safe and chk.min_clearance_m > required_m:
            wider, extra = self._extra(world, times, pos, chk.min_clearance_m)
            if extra is not None:
                more = extra.check(times, pos, required_m, knots_s=knots)
                if more.min_clearance_m == chk.min_clearance_m:  # a tie: which comes first
                    return wider.check(times, pos, required_m, knots_s=knots)
                if more.min_clearance_m < chk.min_clearance_m:
                    chk = dataclasses.replace(
                        chk, min_clearance_m=more.min_clearance_m, closest_id=more.closest_id
                    )
        return chk

    def _extra(self, world: World, times, pos, radius_m: float):
        """The world a query at radius_m keeps (in the whole world's order), and the world of
        its columns that `world` has not (None: none)."""
        wider, _ = self._world(times, pos, radius_m)
        have = {id(o) for o in world.obstacles}
        extra = tuple(o for o in wider.obstacles if id(o) not in have)
        return wider, (World(extra, world.bounds_min_m, world.bounds_max_m) if extra else None)

    def check_batch(self, times_s, positions_m, required_m: float, *, exact_min=None) -> BatchCheck:
        """`World.check_batch` against the whole world (exact_min: as `check`)."""
        exact_min = self.exact_min if exact_min is None else exact_min
        times = np.asarray(times_s, dtype=float)
        pos = np.asarray(positions_m, dtype=float)
        world, knots = self._world(times, pos, required_m)
        res = world.check_batch(times, pos, required_m, knots_s=knots)
        if exact_min:
            wide = (res.first_conflict_s == math.inf) & (res.min_clearance_m > required_m)
            if np.any(wide):
                r = float(np.max(res.min_clearance_m[wide]))
                _, extra = self._extra(world, times, pos, r)
                if extra is not None:
                    more = extra.check_batch(times, pos, required_m, knots_s=knots)
                    least = np.minimum(res.min_clearance_m, more.min_clearance_m)
                    res = BatchCheck(res.first_conflict_s, least)
        return res


def swept_boxes_batch(positions_m: np.ndarray, grow_m: float):
    """`swept_boxes` of every path of a batch (..., S+1, 3), flattened to (B S, 3) each."""
    p = np.asarray(positions_m, dtype=float)
    if p.ndim == 2:
        return swept_boxes(p, grow_m)
    a, b = p[..., :-1, :], p[..., 1:, :]
    lo = (np.minimum(a, b) - grow_m).reshape(-1, 3)
    hi = (np.maximum(a, b) + grow_m).reshape(-1, 3)
    return lo, hi
