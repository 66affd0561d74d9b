"""The messages between the UAV agents and the GCU supervisor, as plain frozen dataclasses.

Both sides import this module. The in-process loop (`dcuav.gcu.sim`) hands these objects from one
side to the other; the Zenoh runtime encodes the same objects (`dcuav.common.net.wire`), so the two
give the same outcome. Fields are only str, int, float, bool, None, float64 numpy arrays (shape in
each field's ``metadata["wire"]["shape"]``, None = any length), tuples of those, Literal
strings, or another message dataclass. Every message validates itself on construction
(`__post_init__`) and raises `MessageError` (a ValueError) naming the field and the value:
a receiver builds the dataclass from what arrived and so decodes at the edge.

Exchange (one UAV, lockstep, within one tick at sim time t)::

    UAV --UavState-->      GCU    (every tick: full state, the approved plan it flies)
    GCU --Verdict-->       UAV    (monitoring found a conflict ahead: intermediate goals/hold)
    UAV --PlanProposal-->  GCU    (a plan from its current full state)
    GCU --Verdict-->       UAV    approved | intermediate_goals | hold | continue
    ...                           (bounded: the GCU ends every negotiation with approved
                                   or continue within its attempt limits)
    GCU --ObstacleStates--> all   (the world at t, for loggers and displays)
    GCU --Observations-->   all   (with [sensing]: what its sensors saw, as the supervisor got it)
    GCU --Envelopes-->      all   (with [sensing]: what the supervisor believes at t)

Schema (version `SCHEMA_VERSION`); times are simulated seconds, every array float64:

- `Conflict`: sim_time_s, step, obstacle_id, clearance_m, uav_position_m (3,),
  uav_velocity_mps (3,), obstacle_position_m (3,), obstacle_velocity_mps (3,).
- `UavState`: uav_id, sim_time_s, state (12,) [layout of `dcuav.common.domain.model`], plan_id (the
  approved plan being flown, -1: none), reached, track (M, 13) or None: with a rigid-body
  plant, the samples [t_s, state (12,)] of the path flown since the previous report (after it,
  before sim_time_s, in time order; `dcuav.common.domain.plant_spec.samples_per_tick` - 1 per
  tick, and the state at each tick flown through without a report), all true states; None
  with the kinematic replay. wind_mps (M, 3) or None: with a rigid-body plant, the true
  wind (earth frame, m/s; mean plus gusts, as the plant simulates it) at each sample of
  track, the wind the plant holds over its step from that sample on; None with the
  kinematic replay (which has no wind). Added after the others: omissible on the wire
  (`dcuav.common.net.wire`, "Envelope"), each component within +-`WIND_LIMIT_MPS`.
- `PlanProposal`: uav_id, plan_id (per-UAV counter), sim_time_s (time of states[0]), dt_s,
  purpose ("goal" | "hold"), target_m (3,) (the end of the last leg), intermediate_goals_m (K, 3),
  leg_ends (K+1 ints: index in `states` where each leg ends), states (S+1, 12), controls (S, 4),
  converged, feasible (every rotor speed real), max_residual (planner residual, max over legs),
  solve_time_s (wall time of planning, informative only), residual_history (I+1,) and
  lambda_history (I,) (the planner's, concatenated over the legs; entry 0 of the residual
  history of every leg after the first dropped).
- `Verdict`: uav_id, plan_id (the proposal answered, or the approved plan monitored),
  sim_time_s, decision, intermediate_goals_m (K, 3) (for "intermediate_goals": plan through
  these, then to the goal), hold_target_m (3,) or None (for "hold": plan to this point at
  rest), safe (the approved plan passed every check), min_clearance_m (of the checked plan,
  inf when nothing was checked), conflict (the first conflict found, or None), attempt,
  reason (human-readable).
- `ObstacleStates`: sim_time_s, ids (M str), shapes (M of "sphere" | "box"), positions_m (M, 3),
  velocities_mps (M, 3), half_sizes_m (M, 3) (a sphere: its radius thrice), yaw_rad (M,).
- `Observations` (with ``[sensing]``): sim_time_s (when they reach the supervisor), times_s (K,)
  (when each was taken), ids, shapes, half_sizes_m (K, 3), yaw_rad (K,), positions_m (K, 3)
  (observed: noisy).
- `Envelopes` (with ``[sensing]``): sim_time_s, ids, shapes, positions_m (M, 3) and
  velocities_mps (M, 3) (estimated, predicted to sim_time_s), half_sizes_m, yaw_rad,
  inflation_m (M,) (the envelope: the shape grown by this), observed_s (M,) (the estimate's
  newest observation).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any, Literal

import numpy as np

SCHEMA_VERSION = 1
# What "reached" and "at rest" mean, the same for the UAV (`dcuav.uav.agent`) and the GCU
# (`dcuav.gcu.supervisor`): at rest within GOAL_TOLERANCE_M of the goal.
GOAL_TOLERANCE_M = 0.1  # a UAV within this of its goal (at rest) has reached it
REST_SPEED_MPS = 1e-6  # a UAV at most this fast is at rest (the planner ends legs at 0 m/s)
# The largest wind component a UavState may report: beyond any weather and beyond anything a
# scenario can make (its [wind] allows a mean and a gust std of 50 m/s each: this is 19 std
# out), so a receiver's statistics of it can neither overflow nor leave float32 (Rerun).
WIND_LIMIT_MPS = 1000.0
DECISIONS = ("approved", "intermediate_goals", "hold", "continue")
PURPOSES = ("goal", "hold")


class MessageError(ValueError):
    """A message field with a wrong value: names the field and the value."""

    def __init__(self, message: str, field_name: str, problem: str, value: Any = None):
        self.field = f"{message}.{field_name}"
        self.problem = problem
        super().__init__(f"{self.field}: {problem} (got {_short(value)})")


def _short(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"array shape={value.shape} dtype={value.dtype}"
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _shape(*dims: int | None) -> dict[str, Any]:
    return {"wire": {"shape": dims}}


def _added(*dims: int | None) -> dict[str, Any]:
    """An optional array field added after its message was first sent: None by default,
    omissible on the wire (`dcuav.common.net.wire.spec(omissible=True)`)."""
    return {"wire": {"shape": dims, "omissible": True}, "optional": True}


@functools.cache
def _array_fields(cls: type) -> tuple[tuple[str, tuple, bool, bool], ...]:
    """The array fields of a message class: name, declared shape, optional, finite."""
    return tuple(
        (f.name, shape, bool(f.metadata.get("optional")), bool(f.metadata.get("finite", True)))
        for f in fields(cls)
        if (shape := f.metadata.get("wire", {}).get("shape")) is not None
    )


def _validate(msg: Any) -> None:
    """Coerce array fields to float64 of their declared shape, read-only, finite unless
    declared otherwise."""
    name = type(msg).__name__
    for fname, shape, optional, finite in _array_fields(type(msg)):
        value = getattr(msg, fname)
        if value is None and optional:
            continue
        try:
            arr = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise MessageError(name, fname, "must be a float array", value) from None
        ok = arr.ndim == len(shape) and all(
            want is None or want == got for want, got in zip(shape, arr.shape, strict=False)
        )
        if not ok:
            dims = ", ".join("N" if s is None else str(s) for s in shape)
            shown = f"({dims},)" if len(shape) == 1 else f"({dims})"  # (12,), (N, 3)
            raise MessageError(name, fname, f"must have shape {shown}", arr)
        if finite and not np.isfinite(arr).all():
            raise MessageError(name, fname, "must be finite", arr)
        arr.flags.writeable = False
        object.__setattr__(msg, fname, arr)


def _check_str(msg: str, name: str, value: Any, allowed: tuple[str, ...] | None = None) -> None:
    if not isinstance(value, str) or not value:
        raise MessageError(msg, name, "must be a non-empty string", value)
    if allowed is not None and value not in allowed:
        raise MessageError(msg, name, f"must be one of {list(allowed)}", value)


def _check_number(msg: str, name: str, value: Any, *, ge: float | None = None, finite=True):
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise MessageError(msg, name, "must be a number", value)
    if math.isnan(value) or (finite and not math.isfinite(value)):
        raise MessageError(msg, name, "must be finite" if finite else "must not be NaN", value)
    if ge is not None and not value >= ge:
        raise MessageError(msg, name, f"must be >= {ge}", value)


def _check_int(msg: str, name: str, value: Any, *, ge: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < ge:
        raise MessageError(msg, name, f"must be an integer >= {ge}", value)


def _check_bool(msg: str, name: str, value: Any) -> None:
    if not isinstance(value, bool | np.bool_):
        raise MessageError(msg, name, "must be a bool", value)


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Conflict:
    """The first moment a trajectory comes closer than the safety radius to something.

    sim_time_s: time of closest approach within the first violating interval; step: index of
    the trajectory segment (states[step] -> states[step + 1]); obstacle_id: an obstacle id,
    ``uav:<id>`` for another UAV, or ``bounds:<face>`` for a world bound; clearance_m: the
    minimum clearance there (negative: inside).
    """

    sim_time_s: float
    step: int
    obstacle_id: str
    clearance_m: float
    uav_position_m: np.ndarray = field(metadata=_shape(3))
    uav_velocity_mps: np.ndarray = field(metadata=_shape(3))
    obstacle_position_m: np.ndarray = field(metadata=_shape(3))
    obstacle_velocity_mps: np.ndarray = field(metadata=_shape(3))

    def __post_init__(self) -> None:
        n = "Conflict"
        _check_number(n, "sim_time_s", self.sim_time_s)
        _check_int(n, "step", self.step, ge=0)
        _check_str(n, "obstacle_id", self.obstacle_id)
        _check_number(n, "clearance_m", self.clearance_m)
        _validate(self)


@dataclass(frozen=True)
class UavState:
    """UAV -> GCU every tick: its full state and the approved plan it flies (-1: none); with a
    rigid-body plant its path since the last report (`track`) and the wind at each of its
    samples (`wind_mps`, one row per row of track)."""

    uav_id: str
    sim_time_s: float
    state: np.ndarray = field(metadata=_shape(12))
    plan_id: int = -1
    reached: bool = False
    track: np.ndarray | None = field(default=None, metadata=_shape(None, 13) | {"optional": True})
    wind_mps: np.ndarray | None = field(default=None, metadata=_added(None, 3))

    def __post_init__(self) -> None:
        n = "UavState"
        _check_str(n, "uav_id", self.uav_id)
        _check_number(n, "sim_time_s", self.sim_time_s, ge=0)
        _check_int(n, "plan_id", self.plan_id, ge=-1)
        _check_bool(n, "reached", self.reached)
        _validate(self)
        if self.track is not None and len(self.track):
            t = self.track[:, 0]
            if np.any(np.diff(t) <= 0) or t[-1] >= self.sim_time_s:
                raise MessageError(
                    n, "track", "sample times must increase and precede sim_time_s", t
                )
        if self.wind_mps is not None:
            if self.track is None:
                raise MessageError(
                    n, "wind_mps", "needs a track (one row per sample)", self.wind_mps
                )
            if len(self.track) != len(self.wind_mps):
                rows = len(self.track)
                raise MessageError(
                    n, "wind_mps", f"must have one row per row of track ({rows})", self.wind_mps
                )
            if not np.all(np.abs(self.wind_mps) <= WIND_LIMIT_MPS):
                raise MessageError(
                    n, "wind_mps", f"must be within +-{WIND_LIMIT_MPS:g} m/s", self.wind_mps
                )

    @property
    def position_m(self) -> np.ndarray:
        return self.state[0:3]


@dataclass(frozen=True)
class PlanProposal:
    """UAV -> GCU: a trajectory planned from the UAV's current full state.

    states: (S+1, 12) at times sim_time_s + k dt_s; controls: (S, 4); the legs end at the
    state indices `leg_ends` (the last one is S), at `intermediate_goals_m` (K, 3) in order
    and finally at `target_m` (the goal, or the hold point of a "hold" proposal).
    """

    uav_id: str
    plan_id: int
    sim_time_s: float
    dt_s: float
    purpose: Literal["goal", "hold"]
    target_m: np.ndarray = field(metadata=_shape(3))
    intermediate_goals_m: np.ndarray = field(metadata=_shape(None, 3))
    leg_ends: tuple[int, ...]
    states: np.ndarray = field(metadata=_shape(None, 12))
    controls: np.ndarray = field(metadata=_shape(None, 4))
    converged: bool = True
    feasible: bool = True
    max_residual: float = 0.0
    solve_time_s: float = 0.0
    residual_history: np.ndarray = field(default_factory=lambda: np.zeros(0), metadata=_shape(None))
    lambda_history: np.ndarray = field(default_factory=lambda: np.zeros(0), metadata=_shape(None))

    def __post_init__(self) -> None:
        n = "PlanProposal"
        _check_str(n, "uav_id", self.uav_id)
        _check_int(n, "plan_id", self.plan_id, ge=0)
        _check_number(n, "sim_time_s", self.sim_time_s, ge=0)
        _check_number(n, "dt_s", self.dt_s)
        if not self.dt_s > 0:
            raise MessageError(n, "dt_s", "must be > 0", self.dt_s)
        _check_str(n, "purpose", self.purpose, PURPOSES)
        _check_bool(n, "converged", self.converged)
        _check_bool(n, "feasible", self.feasible)
        _check_number(n, "max_residual", self.max_residual, ge=0, finite=False)
        _check_number(n, "solve_time_s", self.solve_time_s, ge=0)
        _validate(self)
        steps = len(self.controls)
        if steps < 1 or len(self.states) != steps + 1:
            raise MessageError(
                n, "states", f"must have len(controls) + 1 = {steps + 1} rows", self.states
            )
        ends = tuple(self.leg_ends)
        if (
            len(ends) != len(self.intermediate_goals_m) + 1
            or any(isinstance(e, bool) or not isinstance(e, int | np.integer) for e in ends)
            or any(b <= a for a, b in zip(ends, ends[1:], strict=False))
            or ends[0] < 1
            or ends[-1] != steps
        ):
            raise MessageError(
                n, "leg_ends", f"must be K+1 increasing ints ending at {steps}", self.leg_ends
            )
        object.__setattr__(self, "leg_ends", tuple(int(e) for e in ends))

    @property
    def steps(self) -> int:
        return len(self.controls)

    @property
    def times_s(self) -> np.ndarray:
        """(S+1,) simulated time of every state."""
        return self.sim_time_s + self.dt_s * np.arange(self.steps + 1)

    @property
    def positions_m(self) -> np.ndarray:
        """(S+1, 3) positions."""
        return self.states[:, 0:3]

    @property
    def end_time_s(self) -> float:
        return self.sim_time_s + self.dt_s * self.steps


@dataclass(frozen=True)
class Verdict:
    """GCU -> UAV: the answer to a proposal, or an intervention found by monitoring.

    decision: "approved" (fly proposal `plan_id`), "intermediate_goals" (plan through
    `intermediate_goals_m` then to the goal and propose), "hold" (plan to `hold_target_m` at
    rest and propose), "continue" (keep flying the approved plan `plan_id`).
    """

    uav_id: str
    plan_id: int
    sim_time_s: float
    decision: Literal["approved", "intermediate_goals", "hold", "continue"]
    intermediate_goals_m: np.ndarray = field(
        default_factory=lambda: np.zeros((0, 3)), metadata=_shape(None, 3)
    )
    hold_target_m: np.ndarray | None = field(default=None, metadata=_shape(3) | {"optional": True})
    safe: bool = True
    min_clearance_m: float = math.inf
    conflict: Conflict | None = None
    attempt: int = 0
    reason: str = ""

    def __post_init__(self) -> None:
        n = "Verdict"
        _check_str(n, "uav_id", self.uav_id)
        _check_int(n, "plan_id", self.plan_id, ge=-1)
        _check_number(n, "sim_time_s", self.sim_time_s, ge=0)
        _check_str(n, "decision", self.decision, DECISIONS)
        _check_bool(n, "safe", self.safe)
        _check_number(n, "min_clearance_m", self.min_clearance_m, finite=False)
        _check_int(n, "attempt", self.attempt, ge=0)
        if not isinstance(self.reason, str):
            raise MessageError(n, "reason", "must be a string", self.reason)
        if self.conflict is not None and not isinstance(self.conflict, Conflict):
            raise MessageError(n, "conflict", "must be a Conflict or None", self.conflict)
        _validate(self)
        if self.decision == "hold" and self.hold_target_m is None:
            raise MessageError(n, "hold_target_m", "required for a hold", None)
        if self.decision == "intermediate_goals" and len(self.intermediate_goals_m) == 0:
            raise MessageError(
                n,
                "intermediate_goals_m",
                "required for intermediate_goals",
                self.intermediate_goals_m,
            )


def _check_rows(n: str, msg, names: tuple[str, ...]) -> None:
    """ids and shapes validated and kept as tuples, the arrays validated, every field of
    `names` one row per id."""
    for i, s in enumerate(msg.ids):
        _check_str(n, f"ids[{i}]", s)
    for i, s in enumerate(msg.shapes):
        _check_str(n, f"shapes[{i}]", s, ("sphere", "box"))
    object.__setattr__(msg, "ids", tuple(msg.ids))
    object.__setattr__(msg, "shapes", tuple(msg.shapes))
    _validate(msg)
    m = len(msg.ids)
    for name in names:
        if len(getattr(msg, name)) != m:
            raise MessageError(n, name, f"must have {m} rows (one per id)", getattr(msg, name))


def _check_sizes(n: str, half: np.ndarray) -> None:
    if not np.all(half > 0):
        raise MessageError(n, "half_sizes_m", "must be > 0", half)


@dataclass(frozen=True)
class ObstacleStates:
    """GCU -> all: every obstacle the GCU knows of at `sim_time_s`."""

    sim_time_s: float
    ids: tuple[str, ...]
    shapes: tuple[str, ...]
    positions_m: np.ndarray = field(metadata=_shape(None, 3))
    velocities_mps: np.ndarray = field(metadata=_shape(None, 3))
    half_sizes_m: np.ndarray = field(metadata=_shape(None, 3))
    yaw_rad: np.ndarray = field(metadata=_shape(None))

    def __post_init__(self) -> None:
        n = "ObstacleStates"
        _check_number(n, "sim_time_s", self.sim_time_s, ge=0)
        _check_rows(n, self, ("shapes", "positions_m", "velocities_mps", "half_sizes_m", "yaw_rad"))


@dataclass(frozen=True)
class Observations:
    """Sensors -> GCU (with ``[sensing]``): what reaches the supervisor at `sim_time_s`, each
    row an observation of one obstacle taken at ``times_s[i]`` (<= sim_time_s): its id, shape,
    size (a sphere: its radius thrice) and yaw, and its observed, noisy centre."""

    sim_time_s: float
    times_s: np.ndarray = field(metadata=_shape(None))
    ids: tuple[str, ...]
    shapes: tuple[str, ...]
    half_sizes_m: np.ndarray = field(metadata=_shape(None, 3))
    yaw_rad: np.ndarray = field(metadata=_shape(None))
    positions_m: np.ndarray = field(metadata=_shape(None, 3))

    def __post_init__(self) -> None:
        n = "Observations"
        _check_number(n, "sim_time_s", self.sim_time_s, ge=0)
        _check_rows(n, self, ("times_s", "shapes", "half_sizes_m", "yaw_rad", "positions_m"))
        _check_sizes(n, self.half_sizes_m)
        if len(self.times_s) and not np.all(self.times_s <= self.sim_time_s):
            raise MessageError(n, "times_s", "an observation cannot come from the future",
                               self.times_s)  # fmt: skip


@dataclass(frozen=True)
class Envelopes:
    """GCU -> all (with ``[sensing]``): what the supervisor believes at `sim_time_s`: per
    obstacle its estimated centre and velocity now, its shape and size, and `inflation_m`, how
    far the true obstacle may be from that shape now (the envelope: the shape grown by it);
    `observed_s`: the time of the estimate (its newest observation)."""

    sim_time_s: float
    ids: tuple[str, ...]
    shapes: tuple[str, ...]
    positions_m: np.ndarray = field(metadata=_shape(None, 3))
    velocities_mps: np.ndarray = field(metadata=_shape(None, 3))
    half_sizes_m: np.ndarray = field(metadata=_shape(None, 3))
    yaw_rad: np.ndarray = field(metadata=_shape(None))
    inflation_m: np.ndarray = field(metadata=_shape(None))
    observed_s: np.ndarray = field(metadata=_shape(None))

    def __post_init__(self) -> None:
        n = "Envelopes"
        _check_number(n, "sim_time_s", self.sim_time_s, ge=0)
        _check_rows(
            n, self,
            ("shapes", "positions_m", "velocities_mps", "half_sizes_m", "yaw_rad",
             "inflation_m", "observed_s"),
        )  # fmt: skip
        _check_sizes(n, self.half_sizes_m)
        if not np.all(self.inflation_m >= 0):
            raise MessageError(n, "inflation_m", "must be >= 0", self.inflation_m)


MESSAGE_TYPES = (
    Conflict, UavState, PlanProposal, Verdict, ObstacleStates, Observations, Envelopes,
)  # fmt: skip


def to_plain(value: Any) -> Any:
    """A message (or anything holding messages) as JSON-ready data: arrays become lists,
    a dataclass becomes ``{"type": name, **fields}``."""
    if is_dataclass(value) and not isinstance(value, type):
        out = {"type": type(value).__name__}
        out.update({f.name: to_plain(getattr(value, f.name)) for f in fields(value)})
        return out
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, dict):
        return {str(k): to_plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value
