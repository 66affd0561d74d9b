"""Recording a run in Rerun: what is logged where, and the default layout (issue 5).

A `Recorder` wraps a ready `rr.RecordingStream` that the caller opened (never a global) and
turns the run's data into Rerun entities. It is not thread-safe: Rerun's `set_time` is sticky
per thread, so exactly one thread owns the recorder (the logger's main thread records what
its node has queued, `dcuav.common.runtime.logger`).

Timelines
    ``sim_time``      simulated time (a duration timeline, seconds); everything in the world.
    ``dc_iteration``  the decomposition-coordination iterations of every plan of one UAV,
                      counted on from plan to plan (paper Fig. 15). Only convergence data lives
                      on it; it is written with `send_columns` and never made sticky.

Entity paths (``{uav}`` and ``{obstacle}`` are the scenario ids, escaped)::

    /world                                  ViewCoordinates RIGHT_HAND_Z_UP           static
    /world/bounds                           Boxes3D wireframe of the world bounds      static
    /world/obstacles/{obstacle}             Ellipsoids3D (sphere) | Boxes3D (yawed box)
                                            at each step; static if it never moves
    /world/uavs/{uav}/body                  Transform3D (position, attitude) per step; the
                                            body drawing and the safety sphere are static
    /world/uavs/{uav}/flown                 Points3D + LineStrips3D: the point reached and
                                            the segment flown, one row per step (the view
                                            shows their history: the file grows linearly)
    /world/uavs/{uav}/plan                  LineStrips3D + Points3D: the approved plan,
                                            one row per approval (latest = current plan)
    /world/uavs/{uav}/rejected              LineStrips3D: one row per rejected plan, shown
                                            until the UAV's next state (then an empty row)
    /world/uavs/{uav}/start, .../goal       Points3D                                   static
    /world/uavs/{uav}/intermediate_goals    Points3D, one row per intermediate goal
    /uavs/{uav}/controls/u1_N               Scalars: thrust applied from each step (Fig. 6)
    /uavs/{uav}/controls/u2_u4_Nm           Scalars (3 series): the torques u2, u3, u4
    /uavs/{uav}/rotors/w1_w4_radps          Scalars (4 series): rotor speeds (Fig. 7; NaN,
                                            a gap, where the command is infeasible)
    /uavs/{uav}/convergence/log10_residual  Scalars on dc_iteration: max-abs KKT residual
    /uavs/{uav}/convergence/lambda          Scalars on dc_iteration: coordination step
    /uavs/{uav}/planner/iterations          Scalars on sim_time: iterations of each plan
    /uavs/{uav}/planner/log10_max_residual  Scalars on sim_time: final residual of each proposal
    /events                                 TextLog: GCU verdicts and run events
    /scenario                               TextDocument: the resolved scenario (JSON)   static

Names carry units where a quantity leaves the numerics (`dcuav.common.domain.model` names the
controls and
rotor speeds once; they are reused here).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from dcuav.common.domain.model import ANG, CONTROL_NAMES, POS, ROTOR_NAMES, Params, rotor_speeds

SIM_TIME = "sim_time"
DC_ITERATION = "dc_iteration"
EVENTS = "/events"
SCENARIO = "/scenario"

# Drawing scale of the quadrotor body: the real arm is 0.2 m, invisible in a 50 m world.
BODY_ARM_DRAWN_M = 1.0

# The time series of one UAV (paper Figs. 6, 7): entity (under /uavs/{uav}) -> series names.
# Thrust and torques differ by three orders of magnitude, hence two plots; one entity carries
# several series so that a step costs one log call per plot.
THRUST = ("controls", CONTROL_NAMES[0])
TORQUES = ("controls", "u2_u4_Nm")
ROTORS = ("rotors", "w1_w4_radps")
SERIES = {THRUST: CONTROL_NAMES[:1], TORQUES: CONTROL_NAMES[1:], ROTORS: ROTOR_NAMES}

_PALETTE = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)  # fmt: skip
_OBSTACLE_COLOR = (200, 60, 60, 150)
_REJECTED_COLOR = (230, 40, 40)
_LEVELS = ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL")

# Per-step rows held back (see `Recorder`): `for_scenario` sends them every this much wall
# time, a live viewer lagging by as much at most, and at the latest once this many are held.
FLUSH_EVERY_S = 0.5
MAX_PENDING_ROWS = 4096


class RecordingError(ValueError):
    """Data the recorder cannot draw (a wrong shape, an unknown obstacle shape)."""


def _rgba(*colors: tuple[int, ...]) -> np.ndarray:
    """Colours (r, g, b[, a]) 0-255 packed as rerun stores them (0xRRGGBBAA, alpha 255 by
    default): rerun takes these as they are, while it converts tuples one call at a time
    (~0.07 ms each, measured)."""
    out = np.empty(len(colors), dtype=np.uint32)
    for i, c in enumerate(colors):
        r, g, b, a = (*c, 255) if len(c) == 3 else c
        out[i] = (r << 24) | (g << 16) | (b << 8) | a
    return out


def _part(name: str) -> str:
    return rr.escape_entity_path_part(str(name))


def world_path(kind: str, name: str, *rest: str) -> str:
    """Entity path ``/world/{kind}/{name}/...`` with `name` escaped."""
    return "/".join(("/world", kind, _part(name), *rest))


def uav_path(uav_id: str, *rest: str) -> str:
    """Entity path ``/uavs/{uav}/...`` (the non-spatial data of one UAV)."""
    return "/".join(("/uavs", _part(uav_id), *rest))


def _vec3(value, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise RecordingError(f"{name} must be 3 finite numbers, got {value!r}")
    return arr


def _states_xyz(states, name: str) -> np.ndarray:
    arr = np.asarray(states, dtype=float)
    if arr.ndim != 2 or arr.shape[0] < 2 or arr.shape[1] not in (3, 12):
        raise RecordingError(f"{name} must be (N+1, 12) or (N+1, 3), got shape {arr.shape}")
    return arr[:, POS] if arr.shape[1] == 12 else arr


def euler_to_quaternion_xyzw(phi: float, theta: float, psi: float) -> list[float]:
    """Quaternion (x, y, z, w) of R = Rz(psi) Ry(theta) Rx(phi), the model's body-to-earth map."""
    cr, sr = math.cos(phi / 2), math.sin(phi / 2)
    cp, sp = math.cos(theta / 2), math.sin(theta / 2)
    cy, sy = math.cos(psi / 2), math.sin(psi / 2)
    return [
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ]


@dataclass
class _UavTrack:
    color: tuple[int, int, int]
    last_point: np.ndarray | None = None
    dc_iterations: int = 0  # next free index on the dc_iteration timeline
    plans: int = 0
    rejected: int = 0
    rejected_shown_at: float | None = None  # time of the rejected plans on display


class _Columns:
    """Rows of one archetype on one entity, waiting to go out in one `send_columns` call.

    Per-step data (poses, flown points, controls, obstacle motion) is most of a recording;
    sending it a few steps at a time costs one call per entity instead of one per row
    (a call costs 0.2-0.4 ms of Python, a row 3-25 us, measured). Values of a field that
    are arrays (or lists of numbers) of one shape go to rerun as one stacked array, which it
    converts at once (a list of strips is converted strip by strip).
    """

    __slots__ = ("archetype", "times", "fields", "widths")

    def __init__(self, archetype: type, widths: dict[str, int] | None = None) -> None:
        self.archetype = archetype
        self.times: list[float] = []
        self.fields: dict[str, list] = {}
        self.widths = widths or {}  # field -> values per row, for flat multi-value fields

    def add(self, t_s: float, **values) -> None:
        self.times.append(t_s)
        for name, value in values.items():
            self.fields.setdefault(name, []).append(value)

    def send(self, rec: rr.RecordingStream, entity: str) -> None:
        if not self.times:
            return
        n = len(self.times)
        kwargs = {}
        for name, values in self.fields.items():
            if len(values) != n:
                raise RecordingError(f"{entity}: {name} has {len(values)} rows for {n} times")
            if name in self.widths:
                kwargs[name] = np.concatenate(values)
            elif isinstance(values[0], (np.ndarray, list)):
                try:
                    kwargs[name] = np.asarray(values, dtype=np.float64)
                except ValueError:  # of several shapes: as they are
                    kwargs[name] = values
            else:
                kwargs[name] = values
        columns = self.archetype.columns(**kwargs)
        if self.widths:
            (width,) = set(self.widths.values())
            columns = columns.partition([width] * n)
        # Nanoseconds rounded as `set_time` rounds them (rerun truncates float arrays), given
        # as one array rather than converted one time at a time.
        ns = np.round(np.asarray(self.times) * 1e9).astype(np.int64).astype("timedelta64[ns]")
        rec.send_columns(entity, indexes=[rr.TimeColumn(SIM_TIME, duration=ns)], columns=columns)
        self.times = []
        self.fields = {}


class Recorder:
    """Logs one run into a Rerun recording stream that the caller owns.

    Either feed it the run's messages (`for_scenario`, then `record` each message), or call
    the plain-data methods: `log_world` and `add_uav` first, then at each simulated instant
    `log_obstacle`, `log_uav_state` and `log_controls`; `log_plan`, `log_convergence`,
    `log_intermediate_goal` and `log_event` as they happen. Times are simulated seconds.
    Not thread-safe: one thread owns a recorder (and its stream) for its whole life.

    Per-step data is held back and sent in batches: every `flush_every_s` seconds of wall
    time, and at the latest at `max_rows` rows held (without `flush_every_s`: at once). Call
    `flush` at the end (or use the recorder as a context manager), and whenever a live viewer
    should catch up (the logger does when the bus goes quiet). Events, plans and goals are
    sent at once. How rows are batched changes the chunks of the file, not what it holds.
    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        *,
        params: Params | None = None,
        flush_every_s: float | None = None,
        max_rows: int = MAX_PENDING_ROWS,
    ) -> None:
        if flush_every_s is not None and not (math.isfinite(flush_every_s) and flush_every_s > 0):
            raise RecordingError(f"flush_every_s must be finite and > 0, got {flush_every_s!r}")
        if not (isinstance(max_rows, int) and max_rows >= 1):
            raise RecordingError(f"max_rows must be an int >= 1, got {max_rows!r}")
        self.rec = rec
        self.params = params  # for rotor speeds of the controls in messages (None: not drawn)
        self.flush_every_s = flush_every_s
        self.max_rows = max_rows if flush_every_s is not None else 1
        self._pending: dict[tuple[str, str], _Columns] = {}
        self._rows = 0  # rows held back
        self._flushed_at = time.monotonic()
        self._uavs: dict[str, _UavTrack] = {}
        self._obstacle_kind: dict[str, type] = {}
        self._styled_obstacles: set[str] = set()
        # State of `record` (messages): proposals awaiting a verdict, the plan each UAV flies.
        self._proposals: dict[tuple[str, int], object] = {}
        self._approved: dict[str, object] = {}
        self._last_obstacle: dict[str, tuple] = {}
        self._seen_states: set[tuple[str, float]] = set()
        self._seen_verdicts: set[tuple] = set()
        self._decided: set[tuple[str, int]] = set()
        self._early_verdicts: dict[tuple[str, int], object] = {}
        self._goals_sent: dict[str, set[tuple[float, ...]]] = {}
        self.rec.log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    # -- set-up --------------------------------------------------------------------------------
    def log_world(self, bounds_min_m, bounds_max_m) -> None:
        """The world box (static)."""
        lo = _vec3(bounds_min_m, "bounds_min_m")
        hi = _vec3(bounds_max_m, "bounds_max_m")
        if np.any(hi <= lo):
            raise RecordingError(f"bounds_max_m {hi.tolist()} must exceed bounds_min_m")
        self.rec.log(
            "/world/bounds",
            rr.Boxes3D(
                mins=[lo],
                sizes=[hi - lo],
                colors=_rgba((160, 160, 160)),
                radii=[0.05],
                fill_mode="MajorWireframe",
            ),
            static=True,
        )

    def add_uav(self, uav_id: str, start_m, goal_m, *, safety_radius_m: float = 0.0) -> None:
        """Register a UAV: its colour, start, goal, body drawing and the series styles."""
        color = _PALETTE[len(self._uavs) % len(_PALETTE)]
        self._uavs[uav_id] = _UavTrack(color=color)
        rgba = _rgba(color)
        start, goal = _vec3(start_m, "start_m"), _vec3(goal_m, "goal_m")
        log = self.rec.log
        log(
            world_path("uavs", uav_id, "start"),
            rr.Points3D([start], radii=[0.4], colors=rgba, labels=[f"{uav_id} start"]),
            static=True,
        )
        log(
            world_path("uavs", uav_id, "goal"),
            rr.Points3D([goal], radii=[0.6], colors=rgba, labels=[f"{uav_id} goal"]),
            static=True,
        )
        arm = BODY_ARM_DRAWN_M
        log(
            world_path("uavs", uav_id, "body"),
            rr.LineStrips3D(
                [[[-arm, 0, 0], [arm, 0, 0]], [[0, -arm, 0], [0, arm, 0]]],
                colors=rgba,
                radii=[0.08],
            ),
            rr.Arrows3D(vectors=[[0, 0, arm]], colors=rgba),
            static=True,
        )
        if safety_radius_m > 0:
            log(
                world_path("uavs", uav_id, "body", "safety"),
                rr.Ellipsoids3D(
                    half_sizes=[[safety_radius_m] * 3],
                    colors=_rgba((*color, 60)),
                    fill_mode="MajorWireframe",
                ),
                static=True,
            )
        log(
            world_path("uavs", uav_id, "flown"),
            rr.Points3D.from_fields(radii=[0.12], colors=rgba),
            rr.LineStrips3D.from_fields(radii=[0.08], colors=rgba),
            static=True,
        )
        log(
            world_path("uavs", uav_id, "plan"),
            rr.LineStrips3D.from_fields(colors=rgba, radii=[0.06]),
            static=True,
        )
        log(
            world_path("uavs", uav_id, "rejected"),
            rr.LineStrips3D.from_fields(colors=_rgba(_REJECTED_COLOR), radii=[0.05]),
            static=True,
        )
        for entity, names in SERIES.items():
            log(
                uav_path(uav_id, *entity),
                rr.SeriesLines(
                    colors=_rgba(*[color] * len(names)), names=[f"{uav_id} {n}" for n in names]
                ),
                static=True,
            )
        for name in ("log10_residual", "lambda"):
            log(
                uav_path(uav_id, "convergence", name),
                rr.SeriesLines(colors=rgba, names=[f"{uav_id} {name}"]),
                rr.SeriesPoints(colors=rgba, marker_sizes=[2.0]),
                static=True,
            )
        log(
            uav_path(uav_id, "planner", "iterations"),
            rr.SeriesPoints(colors=rgba, names=[f"{uav_id} iterations"]),
            static=True,
        )
        log(
            uav_path(uav_id, "planner", "log10_max_residual"),
            rr.SeriesPoints(colors=rgba, names=[f"{uav_id} log10 max residual"], markers=["cross"]),
            static=True,
        )

    @property
    def uav_ids(self) -> list[str]:
        return list(self._uavs)

    # -- the world over time -------------------------------------------------------------------
    def _at(self, t_s: float) -> None:
        if not math.isfinite(t_s):
            raise RecordingError(f"sim time must be finite, got {t_s!r}")
        self.rec.set_time(SIM_TIME, duration=float(t_s))

    def _row(self, entity: str, archetype: type, t_s: float, widths=None, **values) -> None:
        """Queue one per-step row: sent by `flush`, which runs when `max_rows` rows are held or
        `flush_every_s` has passed since the last one."""
        if not math.isfinite(t_s):
            raise RecordingError(f"sim time must be finite, got {t_s!r}")
        key = (entity, archetype.__name__)
        pending = self._pending.get(key)
        if pending is None:
            pending = self._pending[key] = _Columns(archetype, widths)
        pending.add(float(t_s), **values)
        self._rows += 1
        if self._rows >= self.max_rows:
            self.flush()
        elif self.flush_every_s is not None:
            self.flush_if_older(self.flush_every_s)

    def flush_if_older(self, age_s: float) -> None:
        """Send the queued rows if there are any and the last flush is `age_s` old."""
        if self._rows and time.monotonic() - self._flushed_at >= age_s:
            self.flush()

    def flush(self) -> None:
        """Send every queued per-step row now."""
        for (entity, _), pending in self._pending.items():
            pending.send(self.rec, entity)
        self._rows = 0
        self._flushed_at = time.monotonic()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.flush()

    def log_obstacle(
        self,
        t_s: float | None,
        obstacle_id: str,
        shape: str,
        center_m,
        *,
        radius_m: float | None = None,
        size_m=None,
        yaw_rad: float = 0.0,
    ) -> None:
        """One obstacle with its true shape at time `t_s` (``None``: static, logged once).

        shape "sphere" needs `radius_m`; "box" needs `size_m` (full edge lengths, m) and
        `yaw_rad` (rotation about +z).
        """
        path = world_path("obstacles", obstacle_id)
        center = _vec3(center_m, f"obstacle {obstacle_id} center_m")
        if shape == "sphere":
            if radius_m is None or not radius_m > 0:
                raise RecordingError(f"sphere {obstacle_id} needs radius_m > 0, got {radius_m!r}")
            kind, geometry = rr.Ellipsoids3D, {"half_sizes": [[radius_m] * 3]}
        elif shape == "box":
            size = _vec3(size_m, f"box {obstacle_id} size_m")
            rot = rr.RotationAxisAngle(axis=[0, 0, 1], radians=float(yaw_rad))
            kind, geometry = rr.Boxes3D, {"half_sizes": [size / 2], "rotation_axis_angles": [rot]}
        else:
            raise RecordingError(f"obstacle {obstacle_id}: unknown shape {shape!r}")
        if self._obstacle_kind.setdefault(obstacle_id, kind) is not kind:
            raise RecordingError(f"obstacle {obstacle_id} changed its shape to {shape!r}")
        if t_s is None:
            self.rec.log(
                path,
                kind.from_fields(
                    centers=[center], colors=_rgba(_OBSTACLE_COLOR), fill_mode="Solid",
                    labels=[obstacle_id], **geometry,
                ),
                static=True,
            )  # fmt: skip
            return
        if obstacle_id not in self._styled_obstacles:
            # Style once, static; each step then carries only its geometry (what can change).
            self._styled_obstacles.add(obstacle_id)
            self.rec.log(
                path,
                kind.from_fields(
                    colors=_rgba(_OBSTACLE_COLOR), fill_mode="Solid", labels=[obstacle_id]
                ),
                static=True,
            )
        self._row(path, kind, t_s, centers=center, **{k: v[0] for k, v in geometry.items()})

    def log_uav_state(self, uav_id: str, t_s: float, state) -> None:
        """Position and attitude of one UAV at `t_s`, and the point it reached (flown path).

        state: (12,) full state, or (3,) position only (attitude then left level).
        """
        track = self._track(uav_id)
        x = np.asarray(state, dtype=float)
        if x.shape not in ((12,), (3,)) or not np.all(np.isfinite(x)):
            raise RecordingError(f"{uav_id} state must be 12 (or 3) finite numbers, got {x.shape}")
        pos = x[POS]
        quat = euler_to_quaternion_xyzw(*x[ANG]) if x.shape == (12,) else [0.0, 0.0, 0.0, 1.0]
        self._row(world_path("uavs", uav_id, "body"), rr.Transform3D, t_s,
                  translation=pos, quaternion=quat)  # fmt: skip
        # One point and one segment per step (styles are static, see add_uav).
        flown = world_path("uavs", uav_id, "flown")
        self._row(flown, rr.Points3D, t_s, positions=pos)
        if track.last_point is not None:
            self._row(flown, rr.LineStrips3D, t_s, strips=np.stack([track.last_point, pos]))
        track.last_point = pos.copy()
        if track.rejected_shown_at is not None and t_s > track.rejected_shown_at:
            # Rejected plans stay on screen for the tick they were refused in; an empty row
            # ends them (a range query also shows the row current at its start).
            self._at(t_s)
            self.rec.log(world_path("uavs", uav_id, "rejected"), rr.LineStrips3D([]))
            track.rejected_shown_at = None

    def log_controls(self, uav_id: str, t_s: float, controls, rotor_speeds=None) -> None:
        """Controls u1..u4 applied from `t_s` on, and the rotor speeds w1..w4 (rad/s)."""
        self._track(uav_id)
        u = np.asarray(controls, dtype=float)
        if u.shape != (4,):
            raise RecordingError(f"{uav_id} controls must be 4 numbers, got shape {u.shape}")
        self._row(uav_path(uav_id, *THRUST), rr.Scalars, t_s, {"scalars": 1}, scalars=u[:1])
        self._row(uav_path(uav_id, *TORQUES), rr.Scalars, t_s, {"scalars": 3}, scalars=u[1:])
        if rotor_speeds is not None:
            w = np.asarray(rotor_speeds, dtype=float)
            if w.shape != (4,):
                raise RecordingError(f"{uav_id} rotor speeds must be 4 numbers, got {w.shape}")
            # NaN marks an infeasible command (model.rotor_speeds): a gap in the plot.
            self._row(uav_path(uav_id, *ROTORS), rr.Scalars, t_s, {"scalars": 4}, scalars=w)

    # -- plans and the GCU ---------------------------------------------------------------------
    def log_plan(self, uav_id: str, t_s: float, states, *, approved: bool, label: str = "") -> None:
        """One plan as a 3D line: the current approved plan, or a rejected one.

        states: (N+1, 12) or (N+1, 3) array of the planned states p_0 .. p_N.
        """
        track = self._track(uav_id)
        xyz = _states_xyz(states, f"{uav_id} plan states")
        self._at(t_s)
        if approved:
            track.plans += 1
            self.rec.log(
                world_path("uavs", uav_id, "plan"),
                rr.LineStrips3D([xyz], labels=[label] if label else None),
                rr.Points3D(xyz, radii=[0.1], colors=_rgba(track.color)),
            )
        else:
            track.rejected += 1
            track.rejected_shown_at = float(t_s)
            self.rec.log(
                world_path("uavs", uav_id, "rejected"),
                rr.LineStrips3D([xyz], labels=[label] if label else None),
            )

    def log_intermediate_goal(self, uav_id: str, t_s: float, point_m) -> None:
        """An intermediate goal p_{k,n} the GCU sent to `uav_id` at `t_s`."""
        track = self._track(uav_id)
        p = _vec3(point_m, f"{uav_id} intermediate goal")
        self._at(t_s)
        self.rec.log(
            world_path("uavs", uav_id, "intermediate_goals"),
            rr.Points3D([p], radii=[0.5], colors=_rgba((*track.color, 160))),
        )

    def log_event(self, t_s: float, text: str, *, level: str = "INFO") -> None:
        """A line in the event log (GCU verdicts, interventions, the end of the run)."""
        level = level.upper()
        if level not in _LEVELS:
            raise RecordingError(f"unknown log level {level!r} (known: {', '.join(_LEVELS)})")
        self._at(t_s)
        self.rec.log(EVENTS, rr.TextLog(text, level=level))

    def log_convergence(
        self, uav_id: str, t_s: float, residual_history, lambda_history, *, label: str = ""
    ) -> None:
        """The coordination residuals and step lengths of one plan (paper Fig. 15).

        residual_history: (iterations+1,) max-abs residual after each coordination step (entry
        0 is the initial guess); lambda_history: (iterations,) step length of each step. Both
        go on the `dc_iteration` timeline, continuing where this UAV's previous plan ended.
        """
        track = self._track(uav_id)
        res = np.asarray(residual_history, dtype=float).reshape(-1)
        lam = np.asarray(lambda_history, dtype=float).reshape(-1)
        if len(res) == 0 or len(lam) not in (len(res) - 1, len(res)):
            raise RecordingError(
                f"{uav_id}: residual_history ({len(res)}) and lambda_history ({len(lam)}) must "
                "have n+1 and n entries"
            )
        start = track.dc_iterations
        idx = np.arange(start, start + len(res))
        with np.errstate(divide="ignore"):
            log_res = np.log10(np.maximum(np.abs(res), 1e-300))
        self.rec.send_columns(
            uav_path(uav_id, "convergence", "log10_residual"),
            indexes=[rr.TimeColumn(DC_ITERATION, sequence=idx)],
            columns=rr.Scalars.columns(scalars=log_res),
        )
        if len(lam):
            self.rec.send_columns(
                uav_path(uav_id, "convergence", "lambda"),
                indexes=[rr.TimeColumn(DC_ITERATION, sequence=idx[len(res) - len(lam) :])],
                columns=rr.Scalars.columns(scalars=lam),
            )
        what = f" ({label})" if label else ""
        self.log_event(
            t_s,
            f"{uav_id}: planned{what} in {len(lam)} iterations, final residual "
            f"{res[-1]:.2g} ({DC_ITERATION} {start}..{start + len(res) - 1})",
            level="DEBUG",
        )
        self.rec.log(uav_path(uav_id, "planner", "iterations"), rr.Scalars(float(len(lam))))
        track.dc_iterations = start + len(res)

    # -- helpers -------------------------------------------------------------------------------
    def _track(self, uav_id: str) -> _UavTrack:
        try:
            return self._uavs[uav_id]
        except KeyError:
            raise RecordingError(f"unknown UAV {uav_id!r}: call add_uav first") from None

    def counts(self) -> dict[str, dict[str, int]]:
        """Plans and rejected plans recorded per UAV (what a test compares with a summary)."""
        return {u: {"plans": t.plans, "rejected": t.rejected} for u, t in self._uavs.items()}

    # -- the run's messages --------------------------------------------------------------------
    @classmethod
    def for_scenario(
        cls, rec: rr.RecordingStream, scenario, *, flush_every_s: float = FLUSH_EVERY_S
    ) -> Recorder:
        """A recorder with the world, the UAVs and the rotor model of a
        `dcuav.common.domain.scenario.Scenario`
        already logged (what both the in-process run and the logger process start with);
        per-step data goes out every `flush_every_s` of wall time (and on `flush`)."""
        from dcuav.common.domain.model import get_params

        recorder = cls(rec, params=get_params(scenario.params), flush_every_s=flush_every_s)
        recorder.log_world(scenario.bounds_min_m, scenario.bounds_max_m)
        for uav in scenario.uavs:
            recorder.add_uav(
                uav.id, uav.start_m, uav.goal_m, safety_radius_m=scenario.safety_radius_m
            )
        resolved = json.dumps(scenario.to_dict(), indent=1)
        rec.log(
            SCENARIO,
            rr.TextDocument(
                f"# {scenario.name}\n\n```json\n{resolved}\n```", media_type="text/markdown"
            ),
            static=True,
        )
        return recorder

    def record(self, msg) -> None:
        """Record one message of the run (the objects of `dcuav.common.domain.messages` and the
        runtime
        messages of `dcuav.common.net.wire`), whatever carried it: the in-process loop calls this
        with
        the objects it exchanges, the logger process with what it decoded.

        Dispatch is on the class name; a message that wraps others (a dataclass with message
        fields) is recorded through its parts. Repeats (one plan seen on two keys, a state
        reported in several rounds of a tick) are recorded once.
        """
        handler = getattr(self, f"_on_{type(msg).__name__}", None)
        if handler is not None:
            handler(msg)
            return
        if dataclasses.is_dataclass(msg) and not isinstance(msg, type):
            for f in dataclasses.fields(msg):
                value = getattr(msg, f.name)
                parts = value if isinstance(value, (list, tuple)) else (value,)
                for part in parts:
                    if dataclasses.is_dataclass(part) and not isinstance(part, type):
                        self.record(part)
            return
        raise RecordingError(f"cannot record a {type(msg).__name__}")

    def _on_ObstacleStates(self, msg) -> None:  # noqa: N802 - named after the message class
        for i, oid in enumerate(msg.ids):
            shape = msg.shapes[i]
            center = msg.positions_m[i]
            half = msg.half_sizes_m[i]
            yaw = float(msg.yaw_rad[i])
            key = (shape, *center.tolist(), *half.tolist(), yaw)
            if self._last_obstacle.get(oid) == key:
                continue  # unchanged (a static obstacle): the viewer keeps showing the last row
            self._last_obstacle[oid] = key
            if shape == "sphere":
                self.log_obstacle(msg.sim_time_s, oid, shape, center, radius_m=float(half[0]))
            else:
                self.log_obstacle(msg.sim_time_s, oid, shape, center, size_m=2 * half, yaw_rad=yaw)

    def _on_UavState(self, msg) -> None:  # noqa: N802
        key = (msg.uav_id, float(msg.sim_time_s))
        if key in self._seen_states:
            return
        self._seen_states.add(key)
        self.log_uav_state(msg.uav_id, msg.sim_time_s, msg.state)
        plan = self._approved.get(msg.uav_id)
        if plan is None or plan.plan_id != msg.plan_id:
            return
        k = int(round((msg.sim_time_s - plan.sim_time_s) / plan.dt_s))
        if 0 <= k < len(plan.controls) and math.isclose(
            plan.sim_time_s + k * plan.dt_s, msg.sim_time_s, abs_tol=1e-6
        ):
            u = plan.controls[k]
            w = None if self.params is None else rotor_speeds(u, self.params, strict=False)
            self.log_controls(msg.uav_id, msg.sim_time_s, u, w)

    def _on_PlanProposal(self, msg) -> None:  # noqa: N802
        key = (msg.uav_id, msg.plan_id)
        if key in self._proposals:
            return
        self._track(msg.uav_id)
        self._proposals[key] = msg
        history = getattr(msg, "residual_history", None)
        if history is not None and len(history) > 0:  # empty: no history was sent
            self.log_convergence(
                msg.uav_id,
                msg.sim_time_s,
                history,
                msg.lambda_history,
                label=f"plan {msg.plan_id}",
            )
        self._at(msg.sim_time_s)
        self.rec.log(
            uav_path(msg.uav_id, "planner", "log10_max_residual"),
            rr.Scalars(math.log10(max(float(msg.max_residual), 1e-300))),
        )
        verdict = self._early_verdicts.pop(key, None)
        if verdict is not None:  # the verdict overtook the copy of its proposal on the bus
            self._decide(msg, verdict)

    def _decide(self, proposal, verdict) -> None:
        """Draw a proposal as approved or rejected, once, at the time of its verdict."""
        self._decided.add((proposal.uav_id, proposal.plan_id))
        approved = verdict.decision == "approved"
        label = f"plan {proposal.plan_id}"
        self.log_plan(
            proposal.uav_id, verdict.sim_time_s, proposal.states, approved=approved, label=label
        )
        if approved:
            self._approved[proposal.uav_id] = proposal

    def _on_Verdict(self, msg) -> None:  # noqa: N802
        t, uav, decision = msg.sim_time_s, msg.uav_id, msg.decision
        key = (uav, msg.plan_id, float(t), decision, msg.attempt)
        if key in self._seen_verdicts:
            return
        self._seen_verdicts.add(key)
        self._track(uav)
        if decision == "continue":
            # The GCU found no safe route and keeps the plan being flown: every proposal of
            # this UAV still under negotiation was refused.
            for pkey, proposal in list(self._proposals.items()):
                if pkey[0] == uav and pkey not in self._decided and pkey[1] != msg.plan_id:
                    self._decide(proposal, msg)
            return
        plan_key = (uav, msg.plan_id)
        if plan_key not in self._decided:
            proposal = self._proposals.get(plan_key)
            if proposal is not None:
                self._decide(proposal, msg)
            elif msg.plan_id >= 0:
                self._early_verdicts[plan_key] = msg
        label = f"plan {msg.plan_id}"
        if decision == "approved":
            text = f"{uav}: {label} approved (min clearance {msg.min_clearance_m:.2f} m)"
            self.log_event(t, f"{text} {msg.reason}".rstrip())
            return
        sent = self._goals_sent.setdefault(uav, set())
        for goal in msg.intermediate_goals_m:
            key = tuple(float(x) for x in goal)
            if key not in sent:  # a route keeps the goals it still has to pass: draw each once
                sent.add(key)
                self.log_intermediate_goal(uav, t, goal)
        if decision == "hold":
            what = f"hold at {np.round(msg.hold_target_m, 2).tolist()}"
        else:
            what = f"intermediate goals {np.round(msg.intermediate_goals_m, 2).tolist()}"
        c = msg.conflict
        why = (
            ""
            if c is None
            else f"; conflict with {c.obstacle_id} at t={c.sim_time_s:.1f} s "
            f"(clearance {c.clearance_m:.2f} m)"
        )
        self.log_event(t, f"{uav}: {label} -> {what}{why} {msg.reason}".rstrip(), level="WARN")

    def _on_Conflict(self, msg) -> None:  # noqa: N802
        self.log_event(
            msg.sim_time_s,
            f"conflict with {msg.obstacle_id}: clearance {msg.clearance_m:.2f} m",
            level="WARN",
        )

    def _on_Tick(self, msg) -> None:  # noqa: N802
        return None

    def _on_RunEvent(self, msg) -> None:  # noqa: N802
        kind = msg.kind.lower()
        level = (
            "ERROR"
            if any(w in kind for w in ("error", "collision", "lost", "fail"))
            else "WARN"
            if any(w in kind for w in ("warn", "conflict", "hold", "intervene"))
            else "INFO"
        )
        self.log_event(msg.sim_time_s, f"[{msg.source}] {msg.kind}: {msg.text}", level=level)

    def log_summary(self, summary: dict) -> None:
        """The end of the run in the event log: the outcome per UAV (issue 3's summary)."""
        t = float(summary.get("sim_time_s", 0.0))
        ok = bool(summary.get("ok"))
        self.log_event(t, f"run ended: {'ok' if ok else 'NOT ok'}", level="INFO" if ok else "ERROR")
        for uav, u in summary.get("uavs", {}).items():
            fine = u.get("reached") and not u.get("collisions")
            self.log_event(
                t,
                f"{uav}: {'reached' if u.get('reached') else 'NOT reached'}, min clearance "
                f"{u.get('min_clearance_m', math.nan):.2f} m, collisions {u.get('collisions')}, "
                f"replans {u.get('replans')}",
                level="INFO" if fine else "ERROR",
            )
        self.flush()

    def _on_RunDone(self, msg) -> None:  # noqa: N802
        self.flush()
        try:
            summary = json.loads(msg.summary_json)
        except ValueError:
            summary = None
        if isinstance(summary, dict) and "uavs" in summary:
            self.log_event(msg.sim_time_s, f"run ended ({msg.reason})")
            self.log_summary(summary)
            return
        self.log_event(
            msg.sim_time_s,
            f"run ended ({msg.reason}): {'ok' if msg.ok else 'NOT ok'}",
            level="INFO" if msg.ok else "ERROR",
        )


# ---------------------------------------------------------------------------------------------
# The default layout.
class _Spatial3DViewWithEntityRanges(rrb.Spatial3DView):
    """A 3D view with a visible time range on chosen entities only.

    The Python blueprint API of rerun-sdk 0.41 sets time ranges per view; the viewer also reads
    a per-entity override at the entity's base override path in the view,
    ``view/{id}/ViewContents/overrides/{entity}/visualizers`` (where its selection panel
    writes one; the SDK's `View._blueprint_base_visualizer_path_for_entity` spells it). The
    trails and the rejected plans need history while obstacles and bodies must show only
    their current state.
    """

    def __init__(self, *, entity_ranges: dict[str, rrb.VisibleTimeRange], **kwargs) -> None:
        super().__init__(**kwargs)
        self._entity_ranges = dict(entity_ranges)

    def _log_to_stream(self, stream: rr.RecordingStream) -> None:
        super()._log_to_stream(stream)
        for entity, time_range in self._entity_ranges.items():
            path = self._blueprint_base_visualizer_path_for_entity(entity)
            stream.log(path, rrb.VisibleTimeRanges([time_range]))


def _history(timeline: str = SIM_TIME, window_s: float | None = None) -> rrb.VisibleTimeRange:
    start = (
        rrb.TimeRangeBoundary.infinite()
        if window_s is None
        else rrb.TimeRangeBoundary.cursor_relative(seconds=-window_s)
    )
    return rrb.VisibleTimeRange(timeline, start=start, end=rrb.TimeRangeBoundary.cursor_relative())


def default_blueprint(uav_ids: Sequence[str], *, bounds_m=None) -> rrb.Blueprint:
    """The layout a recording opens with: the 3D world with its history, the controls and
    rotor speeds (paper Figs. 6, 7), the convergence (Fig. 15) and the event log.

    bounds_m: (bounds_min_m, bounds_max_m) of the world, to place the 3D camera outside it.
    """
    entity_ranges: dict[str, rrb.VisibleTimeRange] = {}
    for uav in uav_ids:
        entity_ranges[world_path("uavs", uav, "flown")] = _history()
        entity_ranges[world_path("uavs", uav, "intermediate_goals")] = _history()
        # Every plan refused at the cursor's tick, not only the last one (latest-at).
        entity_ranges[world_path("uavs", uav, "rejected")] = _history(window_s=0.0)
    eye = None
    if bounds_m is not None:
        lo, hi = (np.asarray(b, dtype=float) for b in bounds_m)
        center, span = (lo + hi) / 2, hi - lo
        eye = rrb.EyeControls3D(
            position=center + np.array([1.3, -1.1, 0.5]) * span.max(),
            look_target=center,
            eye_up=[0.0, 0.0, 1.0],
        )
    world = _Spatial3DViewWithEntityRanges(
        name="World", origin="/world", entity_ranges=entity_ranges, eye_controls=eye
    )

    def contents(*parts: Iterable[str]) -> list[str]:
        return [f"+ {uav_path(uav, *p)}" for uav in uav_ids for p in parts]

    thrust = rrb.TimeSeriesView(name="Thrust u1 (N)", origin="/uavs", contents=contents(THRUST))
    torques = rrb.TimeSeriesView(
        name="Torques u2..u4 (N m)", origin="/uavs", contents=contents(TORQUES)
    )
    rotors = rrb.TimeSeriesView(
        name="Rotor speeds w1..w4 (rad/s)", origin="/uavs", contents=contents(ROTORS)
    )
    convergence = rrb.TimeSeriesView(
        name="Convergence (timeline dc_iteration: log10 residual, lambda)",
        origin="/uavs",
        contents=contents(("convergence", "**"), ("planner", "**")),
    )
    events = rrb.TextLogView(name="Events", origin=EVENTS)
    plots = rrb.Vertical(
        rrb.Horizontal(thrust, torques), rotors, convergence, events, row_shares=[1, 1, 1, 1]
    )
    return rrb.Blueprint(
        rrb.Horizontal(world, plots, column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=SIM_TIME, state="collapsed"),
    )


def blueprint_for_scenario(scenario) -> rrb.Blueprint:
    """`default_blueprint` for a `dcuav.common.domain.scenario.Scenario`."""
    return default_blueprint(
        [u.id for u in scenario.uavs],
        bounds_m=(scenario.bounds_min_m, scenario.bounds_max_m),
    )
