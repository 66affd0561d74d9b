"""Recording a run in Rerun: what is logged where, and the default layout (issues 5, 12).

A `Recorder` wraps a ready `rr.RecordingStream` that the caller opened (never a global) and
turns the run's data into Rerun entities. It is not thread-safe: Rerun's `set_time` is sticky
per thread, so exactly one thread owns the recorder (the logger's main thread records what
its node has queued, `dcuav.common.runtime.logger`). It turns the stream's wall-clock
``log_time`` timeline off: a run is read on its simulated time, and a third timeline would
show the 3D view with half its data.

Timelines
    ``sim_time``      simulated time (a duration timeline, seconds); everything in the world.
    ``dc_iteration``  the decomposition-coordination iterations of every plan of one UAV,
                      counted on from plan to plan (paper Fig. 15): the convergence series,
                      and in the 3D view each UAV where it planned and the path it proposed
                      (at the plan's first iteration). Obstacles that move are on sim_time
                      only (the counters of two UAVs are not one clock), so on dc_iteration
                      the 3D view shows the fixed world: bounds, starts, goals and the
                      obstacles the scenario never moves. Written with `send_columns`, never
                      made sticky.

Entity paths (``{uav}`` and ``{obstacle}`` are the scenario ids, escaped)::

    /world                                  ViewCoordinates RIGHT_HAND_Z_UP           static
    /world/bounds                           Boxes3D wireframe of the world bounds      static
    /world/obstacles/{obstacle}             Ellipsoids3D (sphere) | Boxes3D (yawed box)
                                            at each step; static if it never moves (and is
                                            known from the start)
    /world/observed/{obstacle}              Points3D ([sensing]): each observation the GCU's
                                            supervisor got, at the time it was taken (noisy)
    /world/envelopes/{obstacle}             Ellipsoids3D | Boxes3D ([sensing]), translucent:
                                            what the supervisor believes at each step, the
                                            shape on its prediction grown by its envelope
    /world/uavs/{uav}/body                  Transform3D (position, attitude) per step, and
                                            per plan on dc_iteration; the body drawn to the
                                            scale of the world (Boxes3D arms and hub,
                                            Ellipsoids3D rotors, Arrows3D thrust axis,
                                            Points3D: the id above it) with the first pose
    /world/uavs/{uav}/body/safety           Ellipsoids3D wireframe: the safety sphere
    /world/uavs/{uav}/body/tube             Ellipsoids3D wireframe, fainter (rigid-body
                                            plant only): safety radius + tracking tube,
                                            the sphere the GCU's checks keep clear
    /world/wind                             Arrows3D (rigid-body plant with [wind]) static:
                                            the mean wind, 1 m per m/s, from the world's
                                            centre, labelled with its speed and gusts
    /world/wind/{uav}                       Arrows3D (rigid-body plant), one row per 10 Hz
                                            sample the UAV reports (`UavState.wind_mps`):
                                            the true wind there, mean plus gusts, 1 m per m/s,
                                            from the UAV's position then; the mean's colour
    /world/uavs/{uav}/flown                 Points3D + LineStrips3D: the point reached and
                                            the segment flown, one row per step (the view
                                            shows their history: the file grows linearly);
                                            solid, in the UAV's colour
    /world/uavs/{uav}/plan                  LineStrips3D + Points3D: the approved plan,
                                            one row per approval (latest = current plan);
                                            thin, in a light tint of the UAV's colour
    /world/uavs/{uav}/rejected              LineStrips3D: one row per rejected plan, shown
                                            until the UAV's next state (then an empty row)
    /world/uavs/{uav}/proposal              LineStrips3D on dc_iteration only: the path of
                                            each proposal, at its first iteration
    /world/uavs/{uav}/start, .../goal       Points3D                                   static
    /world/uavs/{uav}/intermediate_goals    Points3D, one row per intermediate goal, labelled
                                            "{uav} IG{n} t={t} s" (n counts the UAV's goals)
    /uavs/{uav}/controls/u1_N               Scalars: thrust applied from each step (Fig. 6)
    /uavs/{uav}/controls/u2_u4_Nm           Scalars (3 series): the torques u2, u3, u4
    /uavs/{uav}/rotors/w1_w4_radps          Scalars (4 series): rotor speed magnitudes |w_i|
                                            in rad/s (Fig. 7; NaN, a gap, where the command
                                            is infeasible)
    /uavs/{uav}/wind/wind_mps               Scalars (3 series, rigid-body plant): the same
                                            wind's x, y, z components over time
    /uavs/{uav}/convergence/log10_residual  Scalars on dc_iteration: max-abs KKT residual
    /uavs/{uav}/convergence/lambda          Scalars on dc_iteration: coordination step
    /uavs/{uav}/planner/iterations          Scalars on sim_time: iterations of each plan
    /uavs/{uav}/planner/log10_max_residual  Scalars on sim_time: final residual of each proposal
    /events                                 TextLog: one line per GCU decision, run events
    /scenario                               TextDocument: the resolved scenario (JSON)   static

Every series is styled once (static `SeriesLines` / `SeriesPoints`, never both: two styles
make two legend entries): one name and one colour per series, the same colours for every UAV
(`SERIES_COLORS`; the thrust in the UAV's own colour, that of its flown path). The entity
paths carry the model's names with units (`dcuav.common.domain.model` names the controls
once), the legends readable names with units (`SERIES_LABELS`). The default layout
(`default_blueprint`) gives each UAV its plots, in a tab of their own when there are several
(with the rigid-body plant, its wind among them). The wind's entities are styled when its
first sample arrives: a recording of the kinematic replay (no wind) holds none of them.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from dcuav.common.domain.model import ANG, CONTROL_NAMES, POS, Params, rotor_speeds

SIM_TIME = "sim_time"
DC_ITERATION = "dc_iteration"
EVENTS = "/events"
SCENARIO = "/scenario"

# The quadrotor body is drawn with arms this fraction of the world's largest side (at least
# its real arm): the real 0.2 m arm is invisible in a 50 m world.
BODY_SCALE = 0.04
BODY_ARM_DEFAULT_M = 1.0  # without world bounds

# The time series of one UAV (paper Figs. 6, 7, 15), entities under /uavs/{uav}. Thrust and
# torques differ by three orders of magnitude, hence two plots; one entity carries several
# series (u2..u4, w1..w4) so that a step costs one log call per plot.
THRUST = ("controls", CONTROL_NAMES[0])
TORQUES = ("controls", "u2_u4_Nm")
ROTORS = ("rotors", "w1_w4_radps")
RESIDUAL = ("convergence", "log10_residual")
LAMBDA = ("convergence", "lambda")
ITERATIONS = ("planner", "iterations")
MAX_RESIDUAL = ("planner", "log10_max_residual")
# What the legends say (after the UAV's id), with units.
SERIES_LABELS = {
    THRUST: ("u1 thrust (N)",),
    TORQUES: ("u2 roll torque (N m)", "u3 pitch torque (N m)", "u4 yaw torque (N m)"),
    ROTORS: tuple(f"|w{i}| rotor speed (rad/s)" for i in range(1, 5)),
    RESIDUAL: ("log10 residual (per iteration)",),
    LAMBDA: ("lambda step (per iteration)",),
    ITERATIONS: ("iterations (per plan)",),
    MAX_RESIDUAL: ("log10 final residual (per plan)",),
}
# One colour per series, the same for every UAV (Okabe-Ito: told apart with colour-blindness
# too); None: the UAV's own colour (thrust, one series per UAV, as in the 3D view).
_VERMILION, _GREEN, _SKY, _ORANGE = (213, 94, 0), (0, 158, 115), (86, 180, 233), (230, 159, 0)
_BLUE, _PURPLE = (0, 114, 178), (204, 121, 167)
SERIES_COLORS = {
    THRUST: (None,),
    TORQUES: (_VERMILION, _GREEN, _SKY),
    ROTORS: (_ORANGE, _BLUE, _GREEN, _PURPLE),
    RESIDUAL: (_BLUE,),
    LAMBDA: (_ORANGE,),
    ITERATIONS: (_GREEN,),
    MAX_RESIDUAL: (_BLUE,),
}
# The wind a rigid-body UAV reports (`log_wind`): one plot of its three components, outside
# SERIES_LABELS (styled at its first sample, not for every UAV: the kinematic replay has none).
WIND = ("wind", "wind_mps")
WIND_LABELS = ("wind x (m/s)", "wind y (m/s)", "wind z (m/s)")
WIND_SERIES_COLORS = (_VERMILION, _GREEN, _BLUE)
_WIND_COLOR = (90, 140, 200)  # the arrows of the wind, the mean's and each UAV's
# Line widths (UI points). The four rotor speeds nearly coincide (the torques are ~1e-4 of
# the thrust): drawn from widest (w1) to thinnest (w4), each stays visible inside the last.
SERIES_WIDTHS = {ROTORS: [5.0, 3.5, 2.0, 0.75]}

_PALETTE = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)  # fmt: skip
_OBSTACLE_COLOR = (200, 60, 60, 150)
_OBSERVED_COLOR = (250, 170, 40, 255)  # the sensors' points: amber
_ENVELOPE_COLOR = (250, 170, 40, 45)  # the envelopes: the same, nearly transparent
_REJECTED_COLOR = (230, 40, 40)
_LEVELS = ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL")
# Line and point sizes in UI points (the same on screen at any zoom and world size).
_FLOWN_LINE, _FLOWN_POINT = rr.components.Radius.ui_points(2.5), rr.components.Radius.ui_points(3)
_PLAN_LINE, _PLAN_POINT = rr.components.Radius.ui_points(1.0), rr.components.Radius.ui_points(2)
_REJECTED_LINE = rr.components.Radius.ui_points(1.5)
_MARKER = rr.components.Radius.ui_points(6)  # start, goal, intermediate goals

# Kinds of the GCU's own run events (`dcuav.gcu.supervisor` events) that tell of a decision:
# the recorder logs each decision once, from its `Verdict` (which every runtime carries and
# which says more), and leaves these out of the event log.
GCU_DECISION_KINDS = frozenset(
    ("approved", "rejected", "intermediate_goals", "hold", "continue", "conflict")
)

# Per-step rows held back (see `Recorder`): `for_scenario` sends them every this much wall
# time, a live viewer lagging by as much at most, and at the latest once this many are held.
FLUSH_EVERY_S = 0.5
MAX_PENDING_ROWS = 4096
# A recorder given a `checkpoint` (the logger's file save, `dcuav.common.runtime.logger`) calls
# it, everything sent first, at most this long after the last call, at the next message or
# `checkpoint_if_due`.
CHECKPOINT_EVERY_S = 1.0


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


def _tint(color: tuple[int, int, int], white: float) -> tuple[int, int, int]:
    """`color` mixed with a fraction `white` of white (0: itself, 1: white)."""
    return tuple(round(c + (255 - c) * white) for c in color)


def _duration_ns(times_s) -> np.ndarray:
    """Seconds as the nanoseconds of a duration timeline, rounded as `set_time` rounds them
    (rerun truncates float arrays), as one array rather than converted one time at a time."""
    return (
        np.round(np.asarray(times_s, dtype=float) * 1e9).astype(np.int64).astype("timedelta64[ns]")
    )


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


def _attitude(state: np.ndarray) -> list[float]:
    """The quaternion of a (12,) state's attitude; level for a (3,) position."""
    return euler_to_quaternion_xyzw(*state[ANG]) if state.shape == (12,) else [0.0, 0.0, 0.0, 1.0]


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
    arm_m: float  # drawn arm length of the body
    safety_radius_m: float = 0.0
    tube_m: float = 0.0  # the GCU's tracking tube (rigid-body plant), drawn around the body
    last_point: np.ndarray | None = None
    dc_iterations: int = 0  # next free index on the dc_iteration timeline
    plans: int = 0
    rejected: int = 0
    rejected_shown_at: float | None = None  # time of the rejected plans on display
    body_drawn_on: set[str] = field(default_factory=set)  # timelines holding the drawing
    goals: dict[tuple[float, ...], int] = field(default_factory=dict)  # goal -> its number
    wind_styled: bool = False  # the styles of its wind entities are logged (`log_wind`)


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
        index = rr.TimeColumn(SIM_TIME, duration=_duration_ns(self.times))
        rec.send_columns(entity, indexes=[index], columns=columns)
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

    checkpoint: called with everything sent (`flush` first), at the first message `record`
    is given and then whenever a message comes `checkpoint_every_s` or more after the last
    call, or the owner calls `checkpoint_if_due` (the logger does while the bus is quiet):
    the logger saves its file there. `sim_time_s` is the latest simulated time anything was
    logged at (None before), what such a save holds the run up to.
    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        *,
        params: Params | None = None,
        flush_every_s: float | None = None,
        max_rows: int = MAX_PENDING_ROWS,
        checkpoint: Callable[[], None] | None = None,
        checkpoint_every_s: float = CHECKPOINT_EVERY_S,
    ) -> None:
        if not (math.isfinite(checkpoint_every_s) and checkpoint_every_s >= 0):
            raise RecordingError(
                f"checkpoint_every_s must be finite and >= 0, got {checkpoint_every_s!r}"
            )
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
        self.checkpoint = checkpoint
        self.checkpoint_every_s = checkpoint_every_s
        self._checkpointed_at = -math.inf  # (its end) the first check calls it at once
        self.sim_time_s: float | None = None  # the latest simulated time logged at
        self._uavs: dict[str, _UavTrack] = {}
        self._obstacle_kind: dict[str, type] = {}
        self._styled_obstacles: set[str] = set()
        # State of `record` (messages): proposals awaiting a verdict, the plan each UAV flies.
        self._proposals: dict[tuple[str, int], object] = {}
        self._approved: dict[str, object] = {}
        self._last_obstacle: dict[str, tuple] = {}
        # Obstacles drawn static (`for_scenario`): id -> (center, half sizes, yaw).
        self._fixed_obstacles: dict[str, np.ndarray] = {}
        self._seen_states: set[tuple[str, float]] = set()
        self._seen_verdicts: set[tuple] = set()
        self._decided: set[tuple[str, int]] = set()
        self._early_verdicts: dict[tuple[str, int], object] = {}
        self._unplanned: dict[tuple[str, int], list[float]] = {}  # (uav, plan) -> state times
        self._arm_m = BODY_ARM_DEFAULT_M
        self.rec.set_log_time_enabled(False)  # simulated time only (module docstring)
        self.rec.log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    # -- set-up --------------------------------------------------------------------------------
    def log_world(self, bounds_min_m, bounds_max_m) -> None:
        """The world box (static)."""
        lo = _vec3(bounds_min_m, "bounds_min_m")
        hi = _vec3(bounds_max_m, "bounds_max_m")
        if np.any(hi <= lo):
            raise RecordingError(f"bounds_max_m {hi.tolist()} must exceed bounds_min_m")
        real_arm = self.params.l if self.params is not None else 0.0
        self._arm_m = max(BODY_SCALE * float(np.max(hi - lo)), real_arm)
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

    def add_uav(
        self, uav_id: str, start_m, goal_m, *, safety_radius_m: float = 0.0, tube_m: float = 0.0
    ) -> None:
        """Register a UAV: its colour, start, goal, the styles of its body, paths and series
        (tube_m > 0: the sphere of safety_radius_m + tube_m around it too).

        The body is drawn with arms `BODY_SCALE` of the world's largest side (`log_world`
        first) and shown with its first pose (`log_uav_state`), never without one.
        """
        color = _PALETTE[len(self._uavs) % len(_PALETTE)]
        self._uavs[uav_id] = _UavTrack(
            color=color, arm_m=self._arm_m, safety_radius_m=float(safety_radius_m),
            tube_m=float(tube_m),
        )  # fmt: skip
        rgba, light, dark = _rgba(color), _tint(color, 0.55), tuple(c * 3 // 5 for c in color)
        start, goal = _vec3(start_m, "start_m"), _vec3(goal_m, "goal_m")
        log = self.rec.log
        log(
            world_path("uavs", uav_id, "start"),
            rr.Points3D([start], radii=[_MARKER], colors=rgba, labels=[f"{uav_id} start"]),
            static=True,
        )
        log(
            world_path("uavs", uav_id, "goal"),
            rr.Points3D([goal], radii=[_MARKER], colors=rgba, labels=[f"{uav_id} goal"]),
            static=True,
        )
        # The body's style; its geometry goes with its first pose on each timeline (a static
        # drawing would sit at the origin wherever its transform has no row).
        log(
            world_path("uavs", uav_id, "body"),
            rr.Boxes3D.from_fields(colors=_rgba(dark), fill_mode="Solid"),
            rr.Ellipsoids3D.from_fields(  # rotor 1 (+x, the front) dark, the others lighter
                colors=_rgba(dark, *[(*color, 210)] * 3), fill_mode="Solid"
            ),
            rr.Arrows3D.from_fields(colors=_rgba(dark)),
            rr.Points3D.from_fields(  # the name, above the body
                colors=_rgba(dark), radii=[0.0], labels=[uav_id], show_labels=True
            ),
            static=True,
        )
        if safety_radius_m > 0:
            log(
                world_path("uavs", uav_id, "body", "safety"),
                rr.Ellipsoids3D.from_fields(colors=_rgba((*color, 60)), fill_mode="MajorWireframe"),
                static=True,
            )
        if tube_m > 0:
            log(
                world_path("uavs", uav_id, "body", "tube"),
                rr.Ellipsoids3D.from_fields(colors=_rgba((*color, 25)), fill_mode="MajorWireframe"),
                static=True,
            )
        log(
            world_path("uavs", uav_id, "flown"),
            rr.Points3D.from_fields(radii=[_FLOWN_POINT], colors=rgba),
            rr.LineStrips3D.from_fields(radii=[_FLOWN_LINE], colors=rgba),
            static=True,
        )
        log(
            world_path("uavs", uav_id, "plan"),
            rr.LineStrips3D.from_fields(colors=_rgba(light), radii=[_PLAN_LINE]),
            rr.Points3D.from_fields(colors=_rgba(light), radii=[_PLAN_POINT]),
            static=True,
        )
        log(
            world_path("uavs", uav_id, "proposal"),
            rr.LineStrips3D.from_fields(colors=_rgba(light), radii=[_PLAN_LINE]),
            static=True,
        )
        log(
            world_path("uavs", uav_id, "rejected"),
            rr.LineStrips3D.from_fields(colors=_rgba(_REJECTED_COLOR), radii=[_REJECTED_LINE]),
            static=True,
        )
        log(
            world_path("uavs", uav_id, "intermediate_goals"),
            rr.Points3D.from_fields(colors=_rgba((*color, 160)), radii=[_MARKER]),
            static=True,
        )
        for entity, labels in SERIES_LABELS.items():
            colors = _rgba(*(color if c is None else c for c in SERIES_COLORS[entity]))
            names = [f"{uav_id} {label}" for label in labels]
            if entity in (ITERATIONS, MAX_RESIDUAL):  # one point per plan
                marker = "circle" if entity == ITERATIONS else "cross"
                style = rr.SeriesPoints(
                    colors=colors, names=names, markers=[marker], marker_sizes=[5.0]
                )
            else:
                style = rr.SeriesLines(
                    colors=colors, names=names, widths=SERIES_WIDTHS.get(entity, [1.5])
                )
            log(uav_path(uav_id, *entity), style, static=True)

    @property
    def uav_ids(self) -> list[str]:
        return list(self._uavs)

    # -- the world over time -------------------------------------------------------------------
    def _at(self, t_s: float) -> None:
        if not math.isfinite(t_s):
            raise RecordingError(f"sim time must be finite, got {t_s!r}")
        self._seen_time(t_s)
        self.rec.set_time(SIM_TIME, duration=float(t_s))

    def _seen_time(self, t_s: float) -> None:
        if self.sim_time_s is None or t_s > self.sim_time_s:
            self.sim_time_s = float(t_s)

    def _row(self, entity: str, archetype: type, t_s: float, widths=None, **values) -> None:
        """Queue one per-step row: sent by `flush`, which runs when `max_rows` rows are held or
        `flush_every_s` has passed since the last one."""
        if not math.isfinite(t_s):
            raise RecordingError(f"sim time must be finite, got {t_s!r}")
        self._seen_time(t_s)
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

    def checkpoint_if_due(self) -> bool:
        """Call `checkpoint` (after `flush`) if there is one and its last call is
        `checkpoint_every_s` old; True if it was called."""
        if self.checkpoint is None:
            return False
        if time.monotonic() - self._checkpointed_at < self.checkpoint_every_s:
            return False
        self.flush()
        self.checkpoint()
        self._checkpointed_at = time.monotonic()
        return True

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
        quat = _attitude(x)
        self._row(world_path("uavs", uav_id, "body"), rr.Transform3D, t_s,
                  translation=pos, quaternion=quat)  # fmt: skip
        if SIM_TIME not in track.body_drawn_on:
            # The first pose goes out before the drawing: a viewer never draws the body
            # without it (at the origin), neither live nor while it loads the file.
            self.flush()
            self._draw_body(uav_id, track, rr.TimeColumn(SIM_TIME, duration=_duration_ns([t_s])))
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

    def log_wind(self, uav_id: str, t_s: float, position_m, wind_mps) -> None:
        """The wind (3,) m/s a UAV met at `t_s` where it was then (`position_m`): an arrow of
        1 m per m/s from there (as the mean wind's) and its components as three series."""
        track = self._track(uav_id)
        pos = _vec3(position_m, f"{uav_id} wind position_m")
        w = _vec3(wind_mps, f"{uav_id} wind_mps")
        if not track.wind_styled:
            track.wind_styled = True
            self.rec.log(
                world_path("wind", uav_id),
                rr.Arrows3D.from_fields(colors=_rgba(_WIND_COLOR)),
                static=True,
            )
            self.rec.log(
                uav_path(uav_id, *WIND),
                rr.SeriesLines(
                    colors=_rgba(*WIND_SERIES_COLORS),
                    names=[f"{uav_id} {label}" for label in WIND_LABELS],
                    widths=[1.5],
                ),
                static=True,
            )
        self._row(world_path("wind", uav_id), rr.Arrows3D, t_s, origins=pos, vectors=w)
        self._row(uav_path(uav_id, *WIND), rr.Scalars, t_s, {"scalars": 3}, scalars=w)

    def _draw_body(self, uav_id: str, track: _UavTrack, index: rr.TimeColumn) -> None:
        """The geometry of the body (styled in `add_uav`) and of its safety sphere, in the
        body frame, at one time of one timeline: with the first pose there."""
        a = track.arm_m
        arms = [[a, 0.06 * a, 0.04 * a], [0.06 * a, a, 0.04 * a], [0.22 * a, 0.22 * a, 0.1 * a]]
        # Rotors 1..4 at +x, -y, -x, +y: u2 = l k (w4^2 - w2^2) rolls about +x, u3 = l k
        # (w3^2 - w1^2) pitches about +y (dcuav.common.domain.model).
        hubs = [[a, 0, 0.06 * a], [0, -a, 0.06 * a], [-a, 0, 0.06 * a], [0, a, 0.06 * a]]
        columns = [
            *rr.Boxes3D.columns(half_sizes=arms, centers=np.zeros((3, 3))).partition([3]),
            *rr.Ellipsoids3D.columns(
                half_sizes=[[0.35 * a, 0.35 * a, 0.02 * a]] * 4, centers=hubs
            ).partition([4]),
            *rr.Arrows3D.columns(vectors=[[0, 0, 1.2 * a]], origins=[[0, 0, 0]]).partition([1]),
            *rr.Points3D.columns(positions=[[0, 0, 1.6 * a]]).partition([1]),
        ]
        body = world_path("uavs", uav_id, "body")
        self.rec.send_columns(body, indexes=[index], columns=columns)
        if track.safety_radius_m > 0:
            self.rec.send_columns(
                world_path("uavs", uav_id, "body", "safety"),
                indexes=[index],
                columns=rr.Ellipsoids3D.columns(half_sizes=[[track.safety_radius_m] * 3]),
            )
        if track.tube_m > 0:
            self.rec.send_columns(
                world_path("uavs", uav_id, "body", "tube"),
                indexes=[index],
                columns=rr.Ellipsoids3D.columns(
                    half_sizes=[[track.safety_radius_m + track.tube_m] * 3]
                ),
            )
        track.body_drawn_on.add(index.timeline_name())

    def log_controls(self, uav_id: str, t_s: float, controls, rotor_speeds=None) -> None:
        """Controls u1..u4 applied from `t_s` on, and the rotor speeds w1..w4 (rad/s, signed
        as `dcuav.common.domain.model.rotor_speeds` gives them): their magnitudes are plotted
        (the signs only tell the spin, and two of four would sit below zero)."""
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
            self._row(uav_path(uav_id, *ROTORS), rr.Scalars, t_s, {"scalars": 4}, scalars=np.abs(w))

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
                rr.Points3D(xyz),
            )
        else:
            track.rejected += 1
            track.rejected_shown_at = float(t_s)
            self.rec.log(
                world_path("uavs", uav_id, "rejected"),
                rr.LineStrips3D([xyz], labels=[label] if label else None),
            )

    def log_intermediate_goal(self, uav_id: str, t_s: float, point_m) -> str:
        """An intermediate goal p_{k,n} the GCU sent to `uav_id` at `t_s`, labelled
        "{uav} IG{n} t={t} s" (n counts this UAV's goals from 1); its name (``IG{n}``)."""
        track = self._track(uav_id)
        p = _vec3(point_m, f"{uav_id} intermediate goal")
        n = track.goals[tuple(p.tolist())] = len(track.goals) + 1
        self._at(t_s)
        self.rec.log(
            world_path("uavs", uav_id, "intermediate_goals"),
            rr.Points3D([p], labels=[f"{uav_id} IG{n} t={t_s:g} s"]),
        )
        return f"IG{n}"

    def log_event(self, t_s: float, text: str, *, level: str = "INFO") -> None:
        """A line in the event log (GCU verdicts, interventions, the end of the run)."""
        level = level.upper()
        if level not in _LEVELS:
            raise RecordingError(f"unknown log level {level!r} (known: {', '.join(_LEVELS)})")
        self._at(t_s)
        self.rec.log(EVENTS, rr.TextLog(text, level=level))

    def log_convergence(
        self,
        uav_id: str,
        t_s: float,
        residual_history,
        lambda_history,
        *,
        label: str = "",
        states=None,
    ) -> None:
        """The coordination residuals and step lengths of one plan (paper Fig. 15).

        residual_history: (iterations+1,) max-abs residual after each coordination step (entry
        0 is the initial guess); lambda_history: (iterations,) step length of each step. Both
        go on the `dc_iteration` timeline, continuing where this UAV's previous plan ended;
        the number of iterations also goes on sim_time at `t_s` (one point per plan).
        states: the plan's (N+1, 12) or (N+1, 3) states, or None: when given, the 3D view on
        dc_iteration shows the UAV at states[0] and the proposed path, from the plan's first
        iteration on.
        """
        track = self._track(uav_id)
        res = np.asarray(residual_history, dtype=float).reshape(-1)
        lam = np.asarray(lambda_history, dtype=float).reshape(-1)
        if len(res) == 0 or len(lam) not in (len(res) - 1, len(res)):
            raise RecordingError(
                f"{uav_id}: residual_history ({len(res)}) and lambda_history ({len(lam)}) must "
                "have n+1 and n entries"
            )
        xyz = None if states is None else _states_xyz(states, f"{uav_id} plan states")
        start = track.dc_iterations
        idx = np.arange(start, start + len(res))
        with np.errstate(divide="ignore"):
            log_res = np.log10(np.maximum(np.abs(res), 1e-300))
        self.rec.send_columns(
            uav_path(uav_id, *RESIDUAL),
            indexes=[rr.TimeColumn(DC_ITERATION, sequence=idx)],
            columns=rr.Scalars.columns(scalars=log_res),
        )
        if len(lam):
            self.rec.send_columns(
                uav_path(uav_id, *LAMBDA),
                indexes=[rr.TimeColumn(DC_ITERATION, sequence=idx[len(res) - len(lam) :])],
                columns=rr.Scalars.columns(scalars=lam),
            )
        if xyz is not None:
            self._log_proposal_pose(uav_id, track, start, np.asarray(states, float), xyz, label)
        what = f" ({label})" if label else ""
        self.log_event(
            t_s,
            f"{uav_id}: planned{what} in {len(lam)} iterations, final residual "
            f"{res[-1]:.2g} ({DC_ITERATION} {start}..{start + len(res) - 1})",
            level="DEBUG",
        )
        self._at(t_s)
        self.rec.log(uav_path(uav_id, *ITERATIONS), rr.Scalars(float(len(lam))))
        track.dc_iterations = start + len(res)

    def _log_proposal_pose(self, uav_id, track, index: int, states, xyz, label: str) -> None:
        """On dc_iteration at `index`: the UAV's pose at states[0] and the proposed path."""
        at = rr.TimeColumn(DC_ITERATION, sequence=[index])
        if DC_ITERATION not in track.body_drawn_on:
            self._draw_body(uav_id, track, at)
        self.rec.send_columns(
            world_path("uavs", uav_id, "body"),
            indexes=[at],
            columns=rr.Transform3D.columns(translation=[xyz[0]], quaternion=[_attitude(states[0])]),
        )
        self.rec.send_columns(
            world_path("uavs", uav_id, "proposal"),
            indexes=[at],
            columns=rr.LineStrips3D.columns(
                strips=[xyz], labels=[f"{label} proposed" if label else "proposed"]
            ).partition([1]),
        )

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
        cls,
        rec: rr.RecordingStream,
        scenario,
        *,
        flush_every_s: float = FLUSH_EVERY_S,
        checkpoint: Callable[[], None] | None = None,
        checkpoint_every_s: float = CHECKPOINT_EVERY_S,
    ) -> Recorder:
        """A recorder with the world, the UAVs and the rotor model of a
        `dcuav.common.domain.scenario.Scenario` already logged (what both the in-process run and the
        logger process start with);
        per-step data goes out every `flush_every_s` of wall time (and on `flush`); `checkpoint`
        and `checkpoint_every_s` as in `Recorder`."""
        from dcuav.common.domain.model import get_params

        recorder = cls(
            rec,
            params=get_params(scenario.params),
            flush_every_s=flush_every_s,
            checkpoint=checkpoint,
            checkpoint_every_s=checkpoint_every_s,
        )
        recorder.log_world(scenario.bounds_min_m, scenario.bounds_max_m)
        for uav in scenario.uavs:
            recorder.add_uav(
                uav.id, uav.start_m, uav.goal_m, safety_radius_m=scenario.safety_radius_m,
                tube_m=scenario.plant.tube_m,
            )  # fmt: skip
        wind = scenario.plant.wind
        if scenario.plant.model == "rigid_body" and any(wind.mean_mps):
            centre = (np.asarray(scenario.bounds_min_m) + np.asarray(scenario.bounds_max_m)) / 2
            speed = float(np.linalg.norm(wind.mean_mps))
            rec.log(
                "/world/wind",
                rr.Arrows3D(
                    vectors=[wind.mean_mps], origins=[centre], colors=_rgba(_WIND_COLOR),
                    labels=[f"wind {speed:.2g} m/s, gusts {wind.gust_std_mps:g} m/s"],
                ),
                static=True,
            )  # fmt: skip
        for ob in scenario.obstacles:
            # Obstacles that never move and are known from the start: static, so the 3D view
            # shows them on every timeline (their states in the messages are then checked).
            still = not any(ob.velocity_mps) and ob.accel_mps2 is None
            if ob.waypoints is None and ob.known_from_s <= 0 and still:
                sphere = ob.shape == "sphere"
                recorder.log_obstacle(
                    None, ob.id, ob.shape, ob.position_m, radius_m=ob.radius_m,
                    size_m=ob.size_m, yaw_rad=ob.yaw_rad,
                )  # fmt: skip
                half = [ob.radius_m] * 3 if sphere else np.asarray(ob.size_m, float) / 2
                recorder._fixed_obstacles[ob.id] = np.array(
                    [*ob.position_m, *half, 0.0 if sphere else ob.yaw_rad]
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
        runtime messages of `dcuav.common.net.wire`), whatever carried it: the in-process loop calls
        this with the objects it exchanges, the logger process with what it decoded.

        Dispatch is on the class name; a message that wraps others (a dataclass with message
        fields) is recorded through its parts. Repeats (one plan seen on two keys, a state
        reported in several rounds of a tick) are recorded once.

        With a `checkpoint`, what was recorded before this message is saved first if the last
        save is `checkpoint_every_s` old.
        """
        self.checkpoint_if_due()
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
        moved = []
        for i, oid in enumerate(msg.ids):
            shape = msg.shapes[i]
            center = msg.positions_m[i]
            half = msg.half_sizes_m[i]
            yaw = float(msg.yaw_rad[i]) if shape == "box" else 0.0
            fixed = self._fixed_obstacles.get(oid)
            if fixed is not None:  # drawn static: only checked
                if not np.allclose(fixed, [*center, *half, yaw], rtol=0, atol=1e-9):
                    moved.append(f"{oid} at {center.tolist()}")
                continue
            key = (shape, *center.tolist(), *half.tolist(), yaw)
            if self._last_obstacle.get(oid) == key:
                continue  # unchanged (a static obstacle): the viewer keeps showing the last row
            self._last_obstacle[oid] = key
            if shape == "sphere":
                self.log_obstacle(msg.sim_time_s, oid, shape, center, radius_m=float(half[0]))
            else:
                self.log_obstacle(msg.sim_time_s, oid, shape, center, size_m=2 * half, yaw_rad=yaw)
        if moved:
            raise RecordingError(
                f"obstacles the scenario never moves were reported elsewhere at "
                f"t={msg.sim_time_s:g} s: {', '.join(moved)} (a recording of another scenario?)"
            )

    def _on_Observations(self, msg) -> None:  # noqa: N802
        for i, oid in enumerate(msg.ids):
            t = float(msg.times_s[i])
            if t < 0:  # the sensors' warm-up before the run (gcu/sensing.py, PRE_RUN_S)
                continue
            path = world_path("observed", oid)
            if path not in self._styled_obstacles:
                self._styled_obstacles.add(path)
                self.rec.log(path, rr.Points3D.from_fields(colors=_rgba(_OBSERVED_COLOR),
                                                           radii=[0.06]), static=True)  # fmt: skip
            self._row(path, rr.Points3D, t, positions=msg.positions_m[i])

    def _on_Envelopes(self, msg) -> None:  # noqa: N802
        t = float(msg.sim_time_s)
        for i, oid in enumerate(msg.ids):
            path = world_path("envelopes", oid)
            half = msg.half_sizes_m[i] + msg.inflation_m[i]
            sphere = msg.shapes[i] == "sphere"
            kind = rr.Ellipsoids3D if sphere else rr.Boxes3D
            if path not in self._styled_obstacles:
                self._styled_obstacles.add(path)
                self.rec.log(path, kind.from_fields(colors=_rgba(_ENVELOPE_COLOR),
                                                    fill_mode="Solid",
                                                    labels=[f"{oid} (envelope)"]),
                             static=True)  # fmt: skip
            geometry = {"half_sizes": half}
            if not sphere:
                rot = rr.RotationAxisAngle(axis=[0, 0, 1], radians=float(msg.yaw_rad[i]))
                geometry["rotation_axis_angles"] = rot
            self._row(path, kind, t, centers=msg.positions_m[i], **geometry)

    def _on_UavState(self, msg) -> None:  # noqa: N802
        key = (msg.uav_id, float(msg.sim_time_s))
        if key in self._seen_states:
            return
        self._seen_states.add(key)
        if msg.track is not None:  # a rigid-body UAV's samples since its previous report
            wind = msg.wind_mps  # ... and the wind at each of them
            for i, row in enumerate(msg.track):
                self.log_uav_state(msg.uav_id, float(row[0]), row[1:])
                if wind is not None:
                    self.log_wind(msg.uav_id, float(row[0]), row[1:4], wind[i])
        self.log_uav_state(msg.uav_id, msg.sim_time_s, msg.state)
        plan = self._approved.get(msg.uav_id)
        if plan is None or plan.plan_id != msg.plan_id:
            # Flown on a plan not yet seen approved (its proposal or verdict comes later, or
            # from the GCU's archive at the end): its controls are drawn when it is.
            if msg.plan_id >= 0:
                self._unplanned.setdefault((msg.uav_id, msg.plan_id), []).append(msg.sim_time_s)
            return
        self._log_plan_controls(plan, msg.sim_time_s)

    def _log_plan_controls(self, plan, t: float) -> None:
        """The controls `plan` (approved) holds at `t`, and its rotor speeds, if it has a step
        there."""
        k = int(round((t - plan.sim_time_s) / plan.dt_s))
        if 0 <= k < len(plan.controls) and math.isclose(
            plan.sim_time_s + k * plan.dt_s, t, abs_tol=1e-6
        ):
            u = plan.controls[k]
            w = None if self.params is None else rotor_speeds(u, self.params, strict=False)
            self.log_controls(plan.uav_id, t, u, w)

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
                states=msg.states,
            )
        self._at(msg.sim_time_s)
        self.rec.log(
            uav_path(msg.uav_id, *MAX_RESIDUAL),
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
            for t in self._unplanned.pop((proposal.uav_id, proposal.plan_id), ()):
                self._log_plan_controls(proposal, t)

    def _on_Verdict(self, msg) -> None:  # noqa: N802
        t, uav, decision = msg.sim_time_s, msg.uav_id, msg.decision
        key = (uav, msg.plan_id, float(t), decision, msg.attempt)
        if key in self._seen_verdicts:
            return
        self._seen_verdicts.add(key)
        track = self._track(uav)
        flown = self._approved.get(uav)
        # A verdict on the plan being flown comes from monitoring (or keeps that plan).
        on_flown = flown is not None and flown.plan_id == msg.plan_id and decision != "approved"
        if decision == "continue":
            # The GCU found no safe route and keeps the plan being flown: every proposal of
            # this UAV still under negotiation was refused.
            for pkey, proposal in list(self._proposals.items()):
                if pkey[0] == uav and pkey not in self._decided and pkey[1] != msg.plan_id:
                    self._decide(proposal, msg)
        else:
            plan_key = (uav, msg.plan_id)
            if plan_key not in self._decided:
                proposal = self._proposals.get(plan_key)
                if proposal is not None:
                    self._decide(proposal, msg)
                elif msg.plan_id >= 0:
                    self._early_verdicts[plan_key] = msg
        names = []
        for goal in msg.intermediate_goals_m:
            point = tuple(float(x) for x in goal)
            if point in track.goals:  # a route keeps the goals it still has to pass: drawn once
                names.append(f"IG{track.goals[point]}")
            else:
                names.append(self.log_intermediate_goal(uav, t, goal))
        self.log_event(
            t,
            _verdict_text(msg, names, on_flown),
            level="INFO" if decision == "approved" and msg.safe else "WARN",
        )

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
        if kind in GCU_DECISION_KINDS:
            return  # logged from its Verdict, once
        level = (
            "ERROR"
            if any(w in kind for w in ("error", "collision", "lost", "fail"))
            else "WARN"
            if any(w in kind for w in ("warn", "conflict", "hold", "intervene"))
            else "INFO"
        )
        self.log_event(msg.sim_time_s, f"[{msg.source}] {msg.kind}: {msg.text}", level=level)

    def log_summary(self, summary: dict, *, reason: str = "") -> None:
        """The end of the run in the event log (why it ended, when given): the outcome per UAV
        (issue 3's summary)."""
        t = float(summary.get("sim_time_s", 0.0))
        ok = bool(summary.get("ok"))
        why = f" ({reason})" if reason else ""
        self.log_event(
            t, f"run ended{why}: {'ok' if ok else 'NOT ok'}", level="INFO" if ok else "ERROR"
        )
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
            self.log_summary(summary, reason=msg.reason)
            return
        self.log_event(
            msg.sim_time_s,
            f"run ended ({msg.reason}): {'ok' if msg.ok else 'NOT ok'}",
            level="INFO" if msg.ok else "ERROR",
        )


def _verdict_text(msg, goal_names: Sequence[str], on_flown: bool) -> str:
    """One event-log line for a GCU decision: what was decided on which plan, and why.

    goal_names: the names (``IG{n}``) of the verdict's intermediate goals, in order.
    on_flown: the verdict is about the plan being flown (monitoring), not a proposal.
    """
    plan = f"plan {msg.plan_id}"
    c = msg.conflict
    conflict = (
        ""
        if c is None
        else f"conflict with {c.obstacle_id} at t={c.sim_time_s:.1f} s "
        f"(clearance {c.clearance_m:.2f} m)"
    )
    why = msg.reason or conflict  # the GCU's reason describes the conflict when there is one
    if msg.decision == "approved":
        clearance = (
            f", min clearance {msg.min_clearance_m:.2f} m"
            if math.isfinite(msg.min_clearance_m)
            else ""
        )
        return f"{msg.uav_id}: {plan} approved{clearance}" + (f" ({why})" if why else "")
    if msg.decision == "continue":
        what = f"keeps flying {plan}" if msg.plan_id >= 0 else "has no plan to keep flying"
        return f"{msg.uav_id}: {what}" + (f": {why}" if why else "")
    if msg.decision == "hold":
        what = f"hold at {np.round(msg.hold_target_m, 2).tolist()}"
    else:
        goals = np.round(msg.intermediate_goals_m, 2).tolist()
        what = "intermediate goals " + ", ".join(
            f"{n} {g}" for n, g in zip(goal_names, goals, strict=True)
        )
    subject = f"flown {plan} in conflict" if on_flown else f"{plan} refused"
    return f"{msg.uav_id}: {subject} -> {what}" + (f": {why}" if why else "")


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


def default_blueprint(
    uav_ids: Sequence[str], *, bounds_m=None, params_name: str | None = None, wind: bool = False
) -> rrb.Blueprint:
    """The layout a recording opens with: the 3D world with its history, per UAV its controls
    and rotor speeds (paper Figs. 6, 7) and its convergence (Fig. 15), and the event log.
    With several UAVs, each UAV's plots are a tab of their own. wind: each UAV's wind too
    (the rigid-body plant: `log_wind`).

    bounds_m: (bounds_min_m, bounds_max_m) of the world, to place the 3D camera outside it.
    params_name: the parameter set of the model, named in the rotor plot (the set "paper"
    takes k and d as printed, which gives rotor speeds of ~0.6 rad/s).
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
            position=center + np.array([1.1, -0.95, 0.4]) * span.max(),
            look_target=center,
            eye_up=[0.0, 0.0, 1.0],
        )
    world = _Spatial3DViewWithEntityRanges(
        name="World", origin="/world", entity_ranges=entity_ranges, eye_controls=eye
    )
    params = f", params '{params_name}'" if params_name else ""
    # The whole run on the x axis, also where a view holds only a few points (one per plan).
    whole_run = rrb.TimeAxis(
        view_range=rrb.TimeRange(
            start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite()
        )
    )

    def plots(uav: str) -> rrb.Container:
        def view(name: str, *entities: tuple[str, str], **kwargs) -> rrb.TimeSeriesView:
            return rrb.TimeSeriesView(
                name=name,
                origin=uav_path(uav),
                contents=[f"+ {uav_path(uav, *e)}" for e in entities],
                **kwargs,
            )

        return rrb.Vertical(
            rrb.Horizontal(
                view(f"{uav} thrust u1 (N)", THRUST),
                view(f"{uav} torques u2, u3, u4 (N m)", TORQUES),
            ),
            view(f"{uav} rotor speeds |w1|..|w4| (rad/s{params})", ROTORS),
            *([view(f"{uav} wind it met, x y z (m/s)", WIND)] if wind else []),
            view(
                f"{uav} planner: per plan on {SIM_TIME}, per iteration on {DC_ITERATION}",
                ITERATIONS,
                MAX_RESIDUAL,
                RESIDUAL,
                LAMBDA,
                axis_x=whole_run,
                plot_legend=rrb.PlotLegend(corner="RightTop"),
            ),
            name=uav,
        )

    per_uav = [plots(u) for u in uav_ids]
    events = rrb.TextLogView(
        name="Events",
        origin=EVENTS,
        columns=rrb.TextLogColumns(
            text_log_columns=[
                rrb.encodings.TextLogColumn(kind, visible=kind != "EntityPath")
                for kind in ("EntityPath", "LogLevel", "Body")
            ]
        ),
    )
    uav_plots = per_uav[0] if len(per_uav) == 1 else rrb.Tabs(*per_uav)
    return rrb.Blueprint(
        rrb.Horizontal(
            world, rrb.Vertical(uav_plots, events, row_shares=[3, 1]), column_shares=[3, 2]
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=SIM_TIME, state="collapsed"),
    )


def blueprint_for_scenario(scenario) -> rrb.Blueprint:
    """`default_blueprint` for a `dcuav.common.domain.scenario.Scenario`."""
    return default_blueprint(
        [u.id for u in scenario.uavs],
        bounds_m=(scenario.bounds_min_m, scenario.bounds_max_m),
        params_name=scenario.params if isinstance(scenario.params, str) else None,
        wind=scenario.plant.model == "rigid_body",
    )
