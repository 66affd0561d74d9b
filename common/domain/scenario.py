"""Scenarios: TOML files describing a world, its UAVs and its moving obstacles.

One constructor reads a file, `Scenario.from_file(path)`; `Scenario.load(name_or_path)` also
finds the scenarios shipped in ``scenarios/`` by name (`shipped()` lists them). The resolved
scenario goes back to a plain dict with `Scenario.to_dict()` (the same layout as the TOML, every
default filled in), and `Scenario.from_dict(data)` builds it again through the same validation,
so a run records exactly what it ran and a process can be handed it over the wire:
``Scenario.from_dict(s.to_dict()) == s``.

Schema (SI units, the unit in every name; `[gcu]` and every key marked optional may be left out)::

    [scenario]
    name = "case2"              # [A-Za-z0-9_-]{1,64}
    description = "..."         # optional
    seed = 0                    # optional, int >= 0 (for anything random a run does)
    steps = 10                  # N per (sub-)trajectory, int >= 4
    dt_s = 1.0                  # planner step
    params = "paper"            # a parameter set of dcuav.common.domain.model.PARAM_SETS
    duration_s = 120            # bound on simulated time
    safety_radius_m = 0.5       # required clearance: UAV centre to every obstacle surface

    [world]
    bounds_min_m = [0, 0, 0]    # the UAV centre keeps safety_radius_m inside these bounds
    bounds_max_m = [30, 50, 60]

    [gcu]                       # optional: the supervisor's settings (defaults shown)
    enabled = true              # false: every plan is approved unchecked (a baseline)
    margin_m = 0.5              # extra distance of intermediate goals beyond the safety radius
    max_attempts = 8            # proposals reviewed per negotiation before falling back
    max_hold_attempts = 4       # hold / retreat proposals reviewed before the best is taken
    max_intermediate_goals = 3  # intermediate goals in one plan at most
    hold_horizon_s = 10         # hover after a plan's end, checked too (default: steps x dt_s)
    reaction_s = 5              # a conflict nearer than this in time is handled at once (hold)

    [[uav]]                     # one or more
    id = "uav1"                 # [A-Za-z0-9_-]{1,64}, unique
    start_m = [5, 7, 2]         # at rest
    goal_m = [10, 33, 45]       # to be reached at rest

    [[obstacle]]                # zero or more
    id = "ball1"                # unique
    shape = "sphere"            # "sphere" with radius_m, or "box" with size_m and yaw_rad
    radius_m = 1.5
    # size_m = [sx, sy, sz]     # box: full edge lengths; yaw_rad (optional, 0): about z
    position_m = [7, 15, 18]    # at t = 0 ...
    velocity_mps = [0, 0.5, 0]  # ... moving at constant velocity (optional: static)
    # waypoints = [[t_s, x, y, z], ...]  instead of position_m/velocity_mps: a piecewise-
    #                           # linear path, held before the first and after the last point
    # accel_mps2 = [[t_s, ax, ay, az], ...]  optional, not with waypoints: piecewise-constant
    #                           # acceleration from each t_s on (the first row at t_s = 0),
    #                           # from position_m and velocity_mps at t = 0
    # max_accel_mps2 = 2.0      # optional, not with waypoints (they turn at once): a declared
    #                           # bound on |acceleration|; accel_mps2 rows above it are refused
    # known_from_s = 0          # optional: the GCU learns of this obstacle at this time only
    #                           # (a pop-up obstacle; it exists all along)

    [sensing]                   # optional: the GCU observes the obstacles (gcu/sensing.py)
    rate_hz = 10                # observations per second of every obstacle in range
    position_noise_m = 0.05     # standard deviation of each coordinate of an observed position
    latency_s = 0.1             # age of an observation when it reaches the supervisor
    max_accel_mps2 = 0.5        # the bound the GCU may assume (an obstacle's own overrides it)
    range_m = 50                # optional: obstacles further than this from every UAV unseen
    horizon_s = 3               # optional (3): the envelopes grow for this long past their
    #                           # observation, then keep their size (gcu/sensing.py)
    seed = 0                    # optional (the scenario's seed): the noise's

    [plant]                     # optional: how a UAV flies (dcuav.common.domain.plant_spec)
    model = "rigid_body"        # "kinematic" (default: replays its plan's states, no wind) or
    #                           # "rigid_body": the 12-state model integrated by RK4 under a
    #                           # tracking controller (dcuav.uav.plant)
    rate_hz = 100               # optional (100): RK4 and control rate, >= 50; rate_hz x dt_s
    #                           # a whole multiple of ceil(10 x dt_s) (the 10 Hz samples)
    mass_error = 0.1            # optional (0): true mass = (1 + mass_error) x the planner's
    inertia_error = 0.1         # optional (0): the same for Ix, Iy, Iz
    drag_n_per_mps = 0.1        # optional (0): linear drag on the air-relative velocity
    max_thrust_to_weight = 2.0  # optional (2): the rotors' top thrust over the planner's weight
    tube_m = 0.5                # optional (0.5 for rigid_body, 0 for kinematic): the GCU's
    #                           # tracking tube, added to the safety radius in every check
    #                           # (and in the placement of starts and goals, below)

    [wind]                      # optional, only with model = "rigid_body"
    mean_mps = [1.0, -0.5, 0.0] # optional (0): the mean wind, earth frame
    gust_std_mps = 0.6          # optional (0): stationary std of each gust component, a
    gust_time_s = 2.0           # first-order Gauss-Markov process of this correlation time
    seed = 7                    # optional (the scenario's seed); each UAV's gusts are seeded
    #                           # from it and the UAV's index (independent per UAV)

With ``[sensing]``, every obstacle's true motion must keep within its bound (its own
``max_accel_mps2``, else the table's): ``accel_mps2`` rows above it are refused, and so are
waypoint paths of more than one waypoint (they turn at once: unbounded acceleration) and
``known_from_s`` (what the GCU knows comes from its sensors).

Seeds. A scenario is one scene: its world, UAVs and obstacles are what the file says, whatever
the seed. The seed drives only the run's random numbers: the sensors' noise (``[sensing]``)
and the wind's gusts (``[wind]``), each from its own seed, which is the scenario's unless the
table gives one. `Scenario.with_seed(s)` is the run of seed s (``dcuav batch --seeds``): the
scenario's seed and both tables' seeds set to s (the two streams stay independent: the sensors
draw from ``[s, 0x5E5]``, each UAV's gusts from ``[s, its index]``); `seeded_parts` says what a
seed changes (nothing: every seed flies the same run).

Every problem raises `ScenarioError` naming the file, the key and what is wrong, e.g.
``scenarios/case2.toml: obstacle[1] ("ball1").radius_m: must be > 0, got -1.0``, on one line
(a value is shown in at most 80 characters).

Bounds. Every value is finite and bounded, most of them relative to the world, so that what
loads also runs (no overflow, no run that goes on for hours) and means what it says.
L is the world's largest edge, D its diagonal:

- the world: each bound within +-`MAX_COORD_M` (float64 resolves 1e-10 m there), each edge at
  most `MAX_WORLD_EDGE_M` wide;
- time: ``duration_s`` at most `MAX_DURATION_S` and `MAX_TICKS` steps of ``dt_s`` (every loop
  of a run is bounded by its ticks), ``dt_s`` at most ``duration_s`` (one step at least);
  ``known_from_s``, ``hold_horizon_s``, ``reaction_s`` and waypoint times within
  +-MAX_DURATION_S, ``accel_mps2`` times within 0 .. MAX_DURATION_S; ``steps`` at most
  `MAX_STEPS`;
- counts: at most `MAX_UAVS` UAVs, `MAX_OBSTACLES` obstacles, `MAX_WAYPOINTS` waypoints and
  `MAX_ACCEL_ROWS` ``accel_mps2`` rows per obstacle; ``[gcu]`` at most `MAX_ATTEMPTS`
  attempts of each kind and `MAX_INTERMEDIATE_GOALS` intermediate goals (so the longest plan,
  (K + 1) x steps, fits in one wire payload many times over), ``margin_m`` at most L;
- obstacles: a sphere's diameter and each edge of a box at most D (anything bigger fills the
  world along that line); ``yaw_rad`` within +-2 pi; positions (at t = 0 and every waypoint)
  within the world grown by `OUTSIDE_WORLDS` x L on every side (room to start outside and fly
  in: fast.toml's sled starts 43 m beyond a 40 m world); speeds (``velocity_mps``, between
  waypoints, and of an accelerating obstacle at the end of each ``accel_mps2`` row's piece up
  to ``duration_s``: its velocity is piecewise linear, so the largest speed of the run is at
  one of these or at t = 0) at most min(`MAX_SPEED_MPS`, L / dt_s): beyond L / dt_s an obstacle
  crosses the whole world within one planner step (the GCU keeps intermediate goals |v| dt_s
  from it); accelerations (each ``accel_mps2`` row's |a|, and ``max_accel_mps2``) at most
  `MAX_ACCEL_MPS2`, and an obstacle's rows at most its own ``max_accel_mps2``.

Placement (UAV centres; clearance as `dcuav.gcu.world` measures it: centre to obstacle surface,
negative inside). Refused: a start with clearance < ``safety_radius_m`` to any obstacle where
it is at t = 0 (a waypoint obstacle held at its first waypoint before its first time; pop-up
obstacles too: they exist all along), since the run would begin in a collision. Two starts, or
two goals, closer than 2 x ``safety_radius_m``: the GCU keeps UAV centres that far apart (each
UAV is a sphere of ``safety_radius_m`` for the others), so two such starts are in conflict at
t = 0 and two such goals can never both be reached. A goal is not checked against obstacles,
moving or static: an obstacle that blocks a goal, for a while or for good (a static one on
it), is a situation the GCU handles (it holds the UAV clear of it, and the run reports the
goal not reached: ``tests/test_supervisor.py`` builds such scenes on purpose), not a broken
file.
"""

from __future__ import annotations

import functools
import json
import math
import os
import re
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from dcuav.common.domain.model import PARAM_SETS
from dcuav.common.domain.plant_spec import (
    DEFAULT_TUBE_M,
    MIN_RATE_HZ,
    PLANT_MODELS,
    PlantSpec,
    WindSpec,
    samples_per_tick,
)

SCENARIO_DIR = Path(__file__).resolve().parents[2] / "scenarios"  # dcuav.scenarios
NAME_PATTERN = "[A-Za-z0-9_-]{1,64}"  # scenario, UAV and run names: one Zenoh key chunk each
NAME_RE = re.compile(NAME_PATTERN)
Vec3 = tuple[float, float, float]

# The bounds of the module docstring, each with its reason.
MAX_COORD_M = 1e6  # float64 keeps 1e-10 m resolution here, far below every tolerance (1e-6 m)
MAX_WORLD_EDGE_M = 10_000.0  # a mission area; the paper's world is 30 x 50 x 60 m
MAX_DURATION_S = 86_400.0  # one day of simulated time
MAX_TICKS = 100_000  # duration_s / dt_s: the steps of a run (a day at 1 s steps is 86 400)
MAX_STEPS = 1000  # planner steps N per leg (the paper: 10; the planner bench: up to 50)
MAX_UAVS = 1000  # in-process (dcuav bench fleet flies 1000); multiprocess: one process each
MAX_OBSTACLES = 1000  # all in one ObstacleStates: 2 k wire values, wire.MAX_ITEMS is 65 536
MAX_WAYPOINTS = 1000  # per obstacle (fast.toml: 15)
MAX_ATTEMPTS = 100  # proposals reviewed per negotiation, each one planner solve (default 8)
MAX_INTERMEDIATE_GOALS = 16  # a plan of 17 legs of MAX_STEPS is 2.2 MB, a payload is 16 MiB
# 360 km/h: nothing sharing the air with these UAVs is faster (fast.toml's obstacles: 9 m/s,
# the paper's UAV cruises at ~3.5 m/s); issue 14's velocity_mps = [1, 0, -1e308] crashed a run
MAX_SPEED_MPS = 100.0
MAX_ACCEL_ROWS = 1000  # accel_mps2 rows per obstacle, as MAX_WAYPOINTS (a maneuver a second)
# 10 g: above what anything sharing the air sustains (a racing quadrotor pulls a few g); the
# GCU's check splits each second of it into 354 parts (gcu/world.py, ACCEL_TOL_M)
MAX_ACCEL_MPS2 = 100.0
MAX_SENSING_RATE_HZ = 1000.0  # [sensing] rate_hz: a fast radar or a motion-capture system
MAX_OBSERVATIONS_PER_STEP = 1000  # rate_hz x dt_s: a tick's batch per obstacle stays small
OUTSIDE_WORLDS = 10.0  # how far outside the world an obstacle may be, in world edges L
MAX_PLANT_RATE_HZ = 10_000.0  # [plant] rate_hz: plant steps per simulated second (bounded work)
MAX_MODEL_ERROR = 1.0  # [plant] mass_error, inertia_error within (-1, 1]: up to twice the model
MAX_DRAG_N_PER_MPS = 100.0  # [plant] drag_n_per_mps
MAX_WIND_MPS = 50.0  # [wind] each mean component and the gusts' std: a storm


class ScenarioError(ValueError):
    """A scenario that cannot be used: names the source, the key and the problem (one line)."""

    def __init__(self, source: str, key: str, problem: str):
        self.source = source
        self.key = key
        self.problem = problem
        text = f"{source}: {key}: {problem}"
        super().__init__(text.replace("\r", "\\r").replace("\n", "\\n"))  # one line, always


def _shown(value: Any, limit: int = 80) -> str:
    """``repr(value)`` in at most `limit` characters (a file may hold megabytes in one key)."""
    try:
        text = repr(value[:limit] if isinstance(value, list | tuple | str) else value)
    except ValueError:  # an int beyond Python's conversion limit (4300 digits)
        text = f"an int of {value.bit_length()} bits"
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class UavSpec:
    """One UAV: `id`, `start_m` (at rest) and `goal_m` (to be reached at rest)."""

    id: str
    start_m: Vec3
    goal_m: Vec3


@dataclass(frozen=True)
class ObstacleSpec:
    """One obstacle: a sphere (`radius_m`) or a box (`size_m` edge lengths, `yaw_rad` about z).

    Motion: `waypoints` ((t_s, x, y, z) tuples, piecewise linear, held outside their time span)
    when given, otherwise `position_m` at t = 0 moving at `velocity_mps`: constantly, or with
    `accel_mps2` ((t_s, ax, ay, az) tuples, the first at t_s = 0) piecewise-constant
    acceleration from each t_s on. `max_accel_mps2`: a declared bound on |acceleration|.
    `known_from_s`: the GCU knows of the obstacle from this time on (0: from the start).
    """

    id: str
    shape: str
    radius_m: float | None = None
    size_m: Vec3 | None = None
    yaw_rad: float = 0.0
    position_m: Vec3 | None = None
    velocity_mps: Vec3 = (0.0, 0.0, 0.0)
    waypoints: tuple[tuple[float, float, float, float], ...] | None = None
    known_from_s: float = 0.0
    accel_mps2: tuple[tuple[float, float, float, float], ...] | None = None
    max_accel_mps2: float | None = None


@dataclass(frozen=True)
class SensingSpec:
    """The GCU's sensors (module docstring, ``[sensing]``); None in a scenario: the oracle."""

    rate_hz: float
    position_noise_m: float
    latency_s: float
    max_accel_mps2: float
    range_m: float | None = None
    horizon_s: float = 3.0
    seed: int = 0

    def bound_for(self, o: ObstacleSpec) -> float:
        """The acceleration bound the GCU may assume for obstacle `o`."""
        return self.max_accel_mps2 if o.max_accel_mps2 is None else o.max_accel_mps2


@dataclass(frozen=True)
class GcuSpec:
    """The supervisor's settings (see the module docstring for each key)."""

    enabled: bool = True
    margin_m: float = 0.5
    max_attempts: int = 8
    max_hold_attempts: int = 4
    max_intermediate_goals: int = 3
    hold_horizon_s: float = 10.0  # when left out of a file: steps x dt_s
    reaction_s: float = 5.0


@dataclass(frozen=True)
class Scenario:
    """A fully resolved scenario (every default filled in). Build it with `from_file`,
    `load` or `from_dict`; `to_dict` gives it back as plain data."""

    name: str
    steps: int
    dt_s: float
    params: str
    duration_s: float
    safety_radius_m: float
    bounds_min_m: Vec3
    bounds_max_m: Vec3
    uavs: tuple[UavSpec, ...]
    obstacles: tuple[ObstacleSpec, ...] = ()
    gcu: GcuSpec = field(default_factory=GcuSpec)
    seed: int = 0
    description: str = ""
    source: str = field(default="<dict>", compare=False)
    sensing: SensingSpec | None = None
    plant: PlantSpec = field(default_factory=PlantSpec)

    # -- constructors ------------------------------------------------------------------------
    @classmethod
    def from_file(cls, path: str | Path) -> Scenario:
        """Read and validate a TOML scenario file. The same bytes from the same path give the
        same (immutable) object without being parsed again (`_parse`: a fork server's
        children inherit what it parsed, `dcuav.common.runtime.forkserver`)."""
        path = Path(path)
        source = str(path)
        try:
            with path.open("rb") as fh:
                raw = fh.read()
        except FileNotFoundError:
            raise ScenarioError(source, "file", "no such file") from None
        except IsADirectoryError:
            raise ScenarioError(source, "file", "is a directory, not a TOML file") from None
        except OSError as exc:
            raise ScenarioError(source, "file", f"cannot read ({exc.strerror or exc})") from None
        return _parse(source, raw)

    @classmethod
    def load(cls, name_or_path: str | Path) -> Scenario:
        """A shipped scenario by name (``case2``) or a TOML file by path.

        The argument is a path when it ends in ``.toml`` or contains a path separator; a bare
        name is always a shipped scenario, so a file or folder ``case2`` in the working
        directory does not hide ``case2`` (use ``./case2`` to mean the file).
        """
        text = str(name_or_path)
        path = Path(text)
        separators = {"/", os.sep} | ({os.altsep} if os.altsep else set())
        if isinstance(name_or_path, Path) or path.suffix == ".toml" or separators & set(text):
            return cls.from_file(path)
        if not NAME_RE.fullmatch(text):
            raise ScenarioError(text, "name", "not a scenario name or a .toml path")
        candidate = SCENARIO_DIR / f"{text}.toml"
        if not candidate.is_file():
            known = ", ".join(shipped()) or "none"
            raise ScenarioError(text, "name", f"no shipped scenario of that name (known: {known})")
        return cls.from_file(candidate)

    @classmethod
    def from_dict(cls, data: Any, *, source: str = "<dict>") -> Scenario:
        """Validate plain data in the TOML layout (what `to_dict` returns)."""
        return _Reader(source).scenario(data)

    # -- plain data --------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The resolved scenario in the TOML layout: only str, int, float, bool, lists, dicts."""
        head = {
            "name": self.name,
            "description": self.description,
            "seed": self.seed,
            "steps": self.steps,
            "dt_s": self.dt_s,
            "params": self.params,
            "duration_s": self.duration_s,
            "safety_radius_m": self.safety_radius_m,
        }
        gcu = {f.name: getattr(self.gcu, f.name) for f in fields(GcuSpec)}
        out: dict[str, Any] = {
            "scenario": head,
            "world": {
                "bounds_min_m": list(self.bounds_min_m),
                "bounds_max_m": list(self.bounds_max_m),
            },
            "gcu": gcu,
            "uav": [
                {"id": u.id, "start_m": list(u.start_m), "goal_m": list(u.goal_m)}
                for u in self.uavs
            ],
            "obstacle": [_obstacle_dict(o) for o in self.obstacles],
        }
        if self.sensing is not None:
            sensing = {f.name: getattr(self.sensing, f.name) for f in fields(SensingSpec)}
            out["sensing"] = {k: v for k, v in sensing.items() if v is not None}
        if self.plant != PlantSpec():  # left out at the default: run.json as before [plant]
            pl = self.plant
            out["plant"] = {k: getattr(pl, k) for k in sorted(_PLANT_KEYS)}
            if pl.wind != WindSpec():
                w = pl.wind
                out["wind"] = {
                    "mean_mps": list(w.mean_mps), "gust_std_mps": w.gust_std_mps,
                    "gust_time_s": w.gust_time_s, "seed": w.seed,
                }  # fmt: skip
        return out

    # -- conveniences ------------------------------------------------------------------------
    @property
    def uav_ids(self) -> tuple[str, ...]:
        return tuple(u.id for u in self.uavs)

    def uav(self, uav_id: str) -> UavSpec:
        for u in self.uavs:
            if u.id == uav_id:
                return u
        raise KeyError(f"scenario {self.name!r} has no UAV {uav_id!r} (has {list(self.uav_ids)})")

    def replace(self, **changes: Any) -> Scenario:
        """A copy with some top-level fields or `gcu` settings changed, validated again.

        Keys of `GcuSpec` (``enabled=False``) go to `[gcu]`, others to `[scenario]`.
        """
        data = self.to_dict()
        gcu_keys = {f.name for f in fields(GcuSpec)}
        for key, value in changes.items():
            section = "gcu" if key in gcu_keys else "scenario"
            data[section][key] = value
        return Scenario.from_dict(data, source=f"{self.source} (modified)")

    def with_seed(self, seed: int) -> Scenario:
        """The run of `seed` (module docstring, Seeds): [scenario].seed, [sensing].seed and
        [wind].seed (where the scenario has them) all `seed`; the scene itself unchanged."""
        data = self.to_dict()
        data["scenario"]["seed"] = seed
        for table in ("sensing", "wind"):
            if table in data:
                data[table]["seed"] = seed
        return Scenario.from_dict(data, source=f"{self.source} (seed {seed})")

    @property
    def seeded_parts(self) -> tuple[str, ...]:
        """What a seed changes in a run of this scenario: "sensing noise" (with [sensing] and a
        position noise), "wind gusts" (the rigid-body plant with gusts); () when nothing."""
        parts = []
        if self.sensing is not None and self.sensing.position_noise_m > 0:
            parts.append("sensing noise")
        if self.plant.model == "rigid_body" and self.plant.wind.gust_std_mps > 0:
            parts.append("wind gusts")
        return tuple(parts)


def shipped() -> list[str]:
    """Names of the scenarios shipped in ``scenarios/``."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def _obstacle_dict(o: ObstacleSpec) -> dict[str, Any]:
    d: dict[str, Any] = {"id": o.id, "shape": o.shape}
    if o.shape == "sphere":
        d["radius_m"] = o.radius_m
    else:
        d["size_m"] = list(o.size_m)
        d["yaw_rad"] = o.yaw_rad
    if o.waypoints is not None:
        d["waypoints"] = [list(w) for w in o.waypoints]
    else:
        d["position_m"] = list(o.position_m)
        d["velocity_mps"] = list(o.velocity_mps)
    if o.accel_mps2 is not None:
        d["accel_mps2"] = [list(a) for a in o.accel_mps2]
    if o.max_accel_mps2 is not None:
        d["max_accel_mps2"] = o.max_accel_mps2
    d["known_from_s"] = o.known_from_s
    return d


# ---------------------------------------------------------------------------------------------
# Validation: one reader, every error names source, key and problem.
_SECTIONS = {"scenario", "world", "gcu", "uav", "obstacle", "sensing", "plant", "wind"}
_PLANT_KEYS = {f.name for f in fields(PlantSpec)} - {"wind"}  # [wind] is its own table
_WIND_KEYS = {"mean_mps", "gust_std_mps", "gust_time_s", "seed"}
_SENSING_KEYS = {f.name for f in fields(SensingSpec)}
_SCENARIO_KEYS = {
    "name", "description", "seed", "steps", "dt_s", "params", "duration_s", "safety_radius_m",
}  # fmt: skip
_WORLD_KEYS = {"bounds_min_m", "bounds_max_m"}
_UAV_KEYS = {"id", "start_m", "goal_m"}
_OBSTACLE_KEYS = {
    "id", "shape", "radius_m", "size_m", "yaw_rad", "position_m", "velocity_mps", "waypoints",
    "known_from_s", "accel_mps2", "max_accel_mps2",
}  # fmt: skip


def _item_key(section: str, index: int, item: Any) -> str:
    """``obstacle[2] ("ball1")``: the index, and the id when it is a usable name."""
    uid = item.get("id") if isinstance(item, dict) else None
    if isinstance(uid, str) and NAME_RE.fullmatch(uid):
        return f'{section}[{index}] ("{uid}")'
    return f"{section}[{index}]"


class _Reader:
    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str, problem: str):
        raise ScenarioError(self.source, key, problem)

    # -- primitives --------------------------------------------------------------------------
    def table(self, value: Any, key: str, allowed: set[str], required: set[str]) -> dict:
        if not isinstance(value, dict):
            self.fail(key, f"must be a table, got {type(value).__name__}")
        for k in value:
            if k not in allowed:
                k = k if isinstance(k, str) and len(k) <= 64 else _shown(k, 64)
                self.fail(f"{key}.{k}" if key else k, f"unknown key (allowed: {sorted(allowed)})")
        for k in sorted(required):
            if k not in value:
                self.fail(f"{key}.{k}" if key else k, "missing")
        return value

    def number(self, value: Any, key: str, *, gt=None, ge=None, le=None) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(key, f"must be a number, got {_shown(value)}")
        try:
            value = float(value)
        except OverflowError:  # a TOML integer beyond float64
            self.fail(key, f"must be finite, got {_shown(value)}")
        if not math.isfinite(value):
            self.fail(key, f"must be finite, got {value!r}")
        if gt is not None and not value > gt:
            self.fail(key, f"must be > {gt}, got {value!r}")
        if ge is not None and not value >= ge:
            self.fail(key, f"must be >= {ge}, got {value!r}")
        if le is not None and not value <= le:
            self.fail(key, f"must be <= {le:g}, got {value!r}")
        return value

    def integer(self, value: Any, key: str, *, ge: int, le: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(key, f"must be an integer, got {_shown(value)}")
        if value < ge:
            self.fail(key, f"must be >= {ge}, got {_shown(value)}")
        if le is not None and value > le:
            self.fail(key, f"must be <= {le}, got {_shown(value)}")
        return int(value)

    def boolean(self, value: Any, key: str) -> bool:
        if not isinstance(value, bool):
            self.fail(key, f"must be true or false, got {_shown(value)}")
        return value

    def string(self, value: Any, key: str) -> str:
        if not isinstance(value, str):
            self.fail(key, f"must be a string, got {_shown(value)}")
        return value

    def name(self, value: Any, key: str) -> str:
        value = self.string(value, key)
        if not NAME_RE.fullmatch(value):
            self.fail(key, f"must match {NAME_PATTERN}, got {_shown(value)}")
        return value

    def vector(self, value: Any, key: str, n: int = 3, *, gt=None) -> tuple[float, ...]:
        if not isinstance(value, list | tuple) or len(value) != n:
            self.fail(key, f"must be a list of {n} numbers, got {_shown(value)}")
        return tuple(self.number(v, f"{key}[{i}]", gt=gt) for i, v in enumerate(value))

    # -- sections ----------------------------------------------------------------------------
    def scenario(self, data: Any) -> Scenario:
        top = self.table(data, "", _SECTIONS, {"scenario", "world", "uav"})
        head = self.table(
            top["scenario"],
            "scenario",
            _SCENARIO_KEYS,
            {"name", "steps", "dt_s", "params", "duration_s", "safety_radius_m"},
        )
        name = self.name(head["name"], "scenario.name")
        description = self.string(head.get("description", ""), "scenario.description")
        seed = self.integer(head.get("seed", 0), "scenario.seed", ge=0)
        steps = self.integer(head["steps"], "scenario.steps", ge=4, le=MAX_STEPS)
        dt_s = self.number(head["dt_s"], "scenario.dt_s", gt=0)
        params = self.string(head["params"], "scenario.params")
        if params not in PARAM_SETS:
            self.fail(
                "scenario.params",
                f"unknown parameter set {_shown(params)} (known: {sorted(PARAM_SETS)})",
            )
        duration_s = self.number(head["duration_s"], "scenario.duration_s", gt=0, le=MAX_DURATION_S)
        if not dt_s <= duration_s:
            self.fail("scenario.dt_s", f"must be <= duration_s = {duration_s!r}, got {dt_s!r}")
        if duration_s / dt_s > MAX_TICKS:
            self.fail(
                "scenario.duration_s",
                f"must be at most {MAX_TICKS} steps of dt_s = {dt_s!r} "
                f"({MAX_TICKS * dt_s:g} s), got {duration_s!r}",
            )
        safety = self.number(head["safety_radius_m"], "scenario.safety_radius_m", gt=0)

        world = self.table(top["world"], "world", _WORLD_KEYS, _WORLD_KEYS)
        lo = self.vector(world["bounds_min_m"], "world.bounds_min_m")
        hi = self.vector(world["bounds_max_m"], "world.bounds_max_m")
        for name_, corner in (("bounds_min_m", lo), ("bounds_max_m", hi)):
            for i, x in enumerate(corner):
                if not abs(x) <= MAX_COORD_M:
                    self.fail(f"world.{name_}[{i}]", f"must be within +-{MAX_COORD_M:g}, got {x!r}")
        for i, axis in enumerate("xyz"):
            if not hi[i] - lo[i] > 2 * safety:
                self.fail(
                    "world.bounds_max_m",
                    f"{axis}: the world must be wider than 2 x safety_radius_m "
                    f"({lo[i]} .. {hi[i]})",
                )
            if not hi[i] - lo[i] <= MAX_WORLD_EDGE_M:
                self.fail(
                    "world.bounds_max_m",
                    f"{axis}: the world must be at most {MAX_WORLD_EDGE_M:g} m wide, got "
                    f"{hi[i] - lo[i]!r} m ({lo[i]} .. {hi[i]})",
                )
        frame = _Frame(lo, hi, dt_s, duration_s)

        gcu = self.gcu(top.get("gcu", {}), steps, dt_s, frame)
        uavs = self.uavs(top["uav"], lo, hi, safety)
        obstacles = self.obstacles(top.get("obstacle", []), {u.id for u in uavs}, frame)
        plant = self.plant(top.get("plant"), top.get("wind"), seed, dt_s, frame)
        self.placements(uavs, obstacles, safety, plant.tube_m)
        sensing = None
        if "sensing" in top:
            sensing = self.sensing(top["sensing"], seed, dt_s, frame)
            self.sensed_motions(obstacles, sensing)
        return Scenario(
            name=name,
            description=description,
            seed=seed,
            steps=steps,
            dt_s=dt_s,
            params=params,
            duration_s=duration_s,
            safety_radius_m=safety,
            bounds_min_m=lo,
            bounds_max_m=hi,
            uavs=uavs,
            obstacles=obstacles,
            gcu=gcu,
            source=self.source,
            sensing=sensing,
            plant=plant,
        )

    def plant(self, value: Any, wind: Any, seed: int, dt_s: float, frame: _Frame) -> PlantSpec:
        if value is None and wind is None:
            return PlantSpec()
        t = self.table({} if value is None else value, "plant", _PLANT_KEYS, set())
        model = self.string(t.get("model", "kinematic"), "plant.model")
        if model not in PLANT_MODELS:
            self.fail("plant.model", f"must be one of {list(PLANT_MODELS)}, got {_shown(model)}")
        if wind is not None and model != "rigid_body":
            self.fail("wind", 'needs [plant] model = "rigid_body" (the kinematic replay has none)')
        rate = self.number(
            t.get("rate_hz", 100.0), "plant.rate_hz", ge=MIN_RATE_HZ, le=MAX_PLANT_RATE_HZ
        )
        per_tick, samples = rate * dt_s, samples_per_tick(dt_s)
        whole = round(per_tick)
        if abs(per_tick - whole) > 1e-9 * max(1.0, per_tick) or whole % samples:
            self.fail(
                "plant.rate_hz",
                f"rate_hz x dt_s must be a whole multiple of {samples} (plant steps per tick, "
                f"{samples} samples of the flown path each), got {per_tick!r}",
            )
        errors = {}
        for key in ("mass_error", "inertia_error"):
            errors[key] = self.number(t.get(key, 0.0), f"plant.{key}", le=MAX_MODEL_ERROR)
            if not errors[key] > -1:
                self.fail(f"plant.{key}", f"must be > -1, got {errors[key]!r}")
        drag = self.number(
            t.get("drag_n_per_mps", 0.0), "plant.drag_n_per_mps", ge=0, le=MAX_DRAG_N_PER_MPS
        )
        ttw = self.number(t.get("max_thrust_to_weight", 2.0), "plant.max_thrust_to_weight", gt=1)
        default_tube = DEFAULT_TUBE_M if model == "rigid_body" else 0.0
        tube = self.number(t.get("tube_m", default_tube), "plant.tube_m", ge=0, le=frame.edge_m)
        w = self.table({} if wind is None else wind, "wind", _WIND_KEYS, set())
        mean = self.vector(w.get("mean_mps", [0.0, 0.0, 0.0]), "wind.mean_mps")
        for i, m in enumerate(mean):
            if not abs(m) <= MAX_WIND_MPS:
                self.fail(f"wind.mean_mps[{i}]", f"must be within +-{MAX_WIND_MPS:g}, got {m!r}")
        std = self.number(w.get("gust_std_mps", 0.0), "wind.gust_std_mps", ge=0, le=MAX_WIND_MPS)
        gust_time = self.number(
            w.get("gust_time_s", 2.0), "wind.gust_time_s", gt=0, le=MAX_DURATION_S
        )
        wind_seed = self.integer(w.get("seed", seed), "wind.seed", ge=0)
        try:
            return PlantSpec(
                model=model, rate_hz=rate, mass_error=errors["mass_error"],
                inertia_error=errors["inertia_error"], drag_n_per_mps=drag,
                max_thrust_to_weight=ttw, tube_m=tube,
                wind=WindSpec(mean_mps=mean, gust_std_mps=std, gust_time_s=gust_time,
                              seed=wind_seed),
            )  # fmt: skip
        except ValueError as exc:  # what the reader above let through (it should not)
            self.fail("plant", str(exc))

    def sensing(self, value: Any, seed: int, dt_s: float, frame: _Frame) -> SensingSpec:
        t = self.table(
            value, "sensing", _SENSING_KEYS,
            {"rate_hz", "position_noise_m", "latency_s", "max_accel_mps2"},
        )  # fmt: skip
        rate = self.number(t["rate_hz"], "sensing.rate_hz", gt=0, le=MAX_SENSING_RATE_HZ)
        noise = self.number(
            t["position_noise_m"], "sensing.position_noise_m", ge=0, le=frame.edge_m
        )
        latency = self.number(t["latency_s"], "sensing.latency_s", ge=0, le=MAX_DURATION_S)
        accel = self.number(t["max_accel_mps2"], "sensing.max_accel_mps2", ge=0, le=MAX_ACCEL_MPS2)
        range_m = None
        if "range_m" in t:
            range_m = self.number(t["range_m"], "sensing.range_m", gt=0)
        horizon = self.number(t.get("horizon_s", 3.0), "sensing.horizon_s", gt=0)
        if not horizon <= MAX_DURATION_S:
            self.fail("sensing.horizon_s", f"must be <= {MAX_DURATION_S:g}, got {horizon!r}")
        if not latency + 1.0 / rate < horizon:
            self.fail(
                "sensing.horizon_s",
                f"must exceed latency_s + 1 / rate_hz = {latency + 1.0 / rate:g} s (the age of "
                f"the newest observation), got {horizon!r}",
            )
        if dt_s * rate > MAX_OBSERVATIONS_PER_STEP:
            self.fail(
                "sensing.rate_hz",
                f"at most {MAX_OBSERVATIONS_PER_STEP} observations per dt_s = {dt_s!r}, got "
                f"{rate!r} Hz",
            )
        obs_seed = self.integer(t.get("seed", seed), "sensing.seed", ge=0)
        return SensingSpec(rate, noise, latency, accel, range_m, horizon, obs_seed)

    def sensed_motions(self, obstacles, sensing: SensingSpec) -> None:
        """Every obstacle's true motion within the bound the GCU assumes (module docstring)."""
        for i, o in enumerate(obstacles):
            key = f'obstacle[{i}] ("{o.id}")'
            bound = sensing.bound_for(o)
            if o.waypoints is not None and len(o.waypoints) > 1:
                self.fail(
                    f"{key}.waypoints",
                    "a waypoint path turns at once (unbounded acceleration), which no sensed "
                    "GCU can bound: with [sensing] give position_m, velocity_mps and accel_mps2",
                )
            if o.known_from_s != 0:
                self.fail(
                    f"{key}.known_from_s",
                    "not with [sensing]: the GCU knows what its sensors observe",
                )
            for j, row in enumerate(o.accel_mps2 or ()):
                a = math.hypot(*row[1:])
                if not a <= bound:
                    whose = (
                        "its max_accel_mps2"
                        if o.max_accel_mps2 is not None
                        else ("sensing.max_accel_mps2")
                    )
                    self.fail(
                        f"{key}.accel_mps2[{j}]",
                        f"|a| = {a!r} m/s^2 breaks the bound the GCU assumes ({whose} = "
                        f"{bound!r} m/s^2)",
                    )

    def gcu(self, value: Any, steps: int, dt_s: float, frame: _Frame) -> GcuSpec:
        allowed = {f.name for f in fields(GcuSpec)}
        t = self.table(value, "gcu", allowed, set())
        d = GcuSpec()
        horizon = t.get("hold_horizon_s")
        attempts = {"ge": 1, "le": MAX_ATTEMPTS}
        return GcuSpec(
            enabled=self.boolean(t.get("enabled", d.enabled), "gcu.enabled"),
            margin_m=self.number(
                t.get("margin_m", d.margin_m), "gcu.margin_m", ge=0, le=frame.edge_m
            ),
            max_attempts=self.integer(
                t.get("max_attempts", d.max_attempts), "gcu.max_attempts", **attempts
            ),
            max_hold_attempts=self.integer(
                t.get("max_hold_attempts", d.max_hold_attempts),
                "gcu.max_hold_attempts",
                **attempts,
            ),
            max_intermediate_goals=self.integer(
                t.get("max_intermediate_goals", d.max_intermediate_goals),
                "gcu.max_intermediate_goals",
                ge=1,
                le=MAX_INTERMEDIATE_GOALS,
            ),
            hold_horizon_s=(
                steps * dt_s
                if horizon is None
                else self.number(horizon, "gcu.hold_horizon_s", ge=0, le=MAX_DURATION_S)
            ),
            reaction_s=self.number(
                t.get("reaction_s", d.reaction_s), "gcu.reaction_s", ge=0, le=MAX_DURATION_S
            ),
        )

    def uavs(self, value: Any, lo, hi, safety: float) -> tuple[UavSpec, ...]:
        if not isinstance(value, list) or not value:
            self.fail("uav", "must be a non-empty array of tables ([[uav]])")
        if len(value) > MAX_UAVS:
            self.fail("uav", f"at most {MAX_UAVS} UAVs, got {len(value)}")
        out, seen = [], set()
        for i, item in enumerate(value):
            key = _item_key("uav", i, item)
            t = self.table(item, key, _UAV_KEYS, _UAV_KEYS)
            uid = self.name(t["id"], f"uav[{i}].id")
            if uid in seen:
                self.fail(f"{key}.id", f"duplicate id {uid!r}")
            seen.add(uid)
            start = self.vector(t["start_m"], f"{key}.start_m")
            goal = self.vector(t["goal_m"], f"{key}.goal_m")
            for what, p in (("start_m", start), ("goal_m", goal)):
                for j, axis in enumerate("xyz"):
                    if not (lo[j] + safety <= p[j] <= hi[j] - safety):
                        self.fail(
                            f"{key}.{what}",
                            f"{axis} = {p[j]} is not within the world bounds less "
                            f"safety_radius_m ({lo[j] + safety} .. {hi[j] - safety})",
                        )
            out.append(UavSpec(uid, start, goal))
        return tuple(out)

    def obstacles(self, value: Any, uav_ids: set[str], frame: _Frame) -> tuple[ObstacleSpec, ...]:
        if not isinstance(value, list):
            self.fail("obstacle", "must be an array of tables ([[obstacle]])")
        if len(value) > MAX_OBSTACLES:
            self.fail("obstacle", f"at most {MAX_OBSTACLES} obstacles, got {len(value)}")
        out, seen = [], set()
        for i, item in enumerate(value):
            key = _item_key("obstacle", i, item)
            t = self.table(item, key, _OBSTACLE_KEYS, {"id", "shape"})
            oid = self.name(t["id"], f"obstacle[{i}].id")
            if oid in seen or oid in uav_ids:
                self.fail(f"{key}.id", f"duplicate id {oid!r}")
            seen.add(oid)
            out.append(self.obstacle(t, key, oid, frame))
        return tuple(out)

    def obstacle(self, t: dict, key: str, oid: str, frame: _Frame) -> ObstacleSpec:
        shape = self.string(t["shape"], f"{key}.shape")
        radius = size = None
        yaw = 0.0
        if shape == "sphere":
            for bad in ("size_m", "yaw_rad"):
                if bad in t:
                    self.fail(f"{key}.{bad}", 'only for shape = "box"')
            if "radius_m" not in t:
                self.fail(f"{key}.radius_m", "missing (a sphere needs radius_m)")
            radius = self.number(t["radius_m"], f"{key}.radius_m", gt=0)
            if not 2 * radius <= frame.diagonal_m:
                self.fail(
                    f"{key}.radius_m",
                    f"must be <= {frame.diagonal_m / 2:g} (a diameter at most the world's "
                    f"diagonal), got {radius!r}",
                )
        elif shape == "box":
            if "radius_m" in t:
                self.fail(f"{key}.radius_m", 'only for shape = "sphere"')
            if "size_m" not in t:
                self.fail(f"{key}.size_m", "missing (a box needs size_m = [sx, sy, sz])")
            size = self.vector(t["size_m"], f"{key}.size_m", gt=0)
            for i, edge in enumerate(size):
                if not edge <= frame.diagonal_m:
                    self.fail(
                        f"{key}.size_m[{i}]",
                        f"must be <= {frame.diagonal_m:g} (the world's diagonal), got {edge!r}",
                    )
            yaw = self.number(t.get("yaw_rad", 0.0), f"{key}.yaw_rad", ge=-2 * math.pi)
            if not yaw <= 2 * math.pi:
                self.fail(f"{key}.yaw_rad", f"must be <= 2 pi, got {yaw!r}")
        else:
            self.fail(f"{key}.shape", f'must be "sphere" or "box", got {_shown(shape)}')

        position = waypoints = accel = max_accel = None
        velocity = (0.0, 0.0, 0.0)
        if "waypoints" in t:
            for bad in ("position_m", "velocity_mps"):
                if bad in t:
                    self.fail(f"{key}.{bad}", "give either waypoints or position_m/velocity_mps")
            for bad in ("accel_mps2", "max_accel_mps2"):
                if bad in t:
                    self.fail(
                        f"{key}.{bad}",
                        "not with waypoints (a waypoint path turns at once): give position_m, "
                        "velocity_mps and accel_mps2",
                    )
            waypoints = self.waypoints(t["waypoints"], f"{key}.waypoints", frame)
        else:
            if "position_m" not in t:
                self.fail(f"{key}.position_m", "missing (or give waypoints)")
            position = self.vector(t["position_m"], f"{key}.position_m")
            self.near_world(position, f"{key}.position_m", frame)
            velocity = self.vector(t.get("velocity_mps", [0.0, 0.0, 0.0]), f"{key}.velocity_mps")
            self.speed(math.hypot(*velocity), f"{key}.velocity_mps", frame)
            if "max_accel_mps2" in t:
                max_accel = self.number(
                    t["max_accel_mps2"], f"{key}.max_accel_mps2", ge=0, le=MAX_ACCEL_MPS2
                )
            if "accel_mps2" in t:
                accel = self.accel_rows(t["accel_mps2"], f"{key}.accel_mps2", max_accel)
                self.accel_speeds(accel, velocity, f"{key}.accel_mps2", frame)
        known = self.number(
            t.get("known_from_s", 0.0), f"{key}.known_from_s", ge=0, le=MAX_DURATION_S
        )
        return ObstacleSpec(
            id=oid,
            shape=shape,
            radius_m=radius,
            size_m=size,
            yaw_rad=yaw,
            position_m=position,
            velocity_mps=velocity,
            waypoints=waypoints,
            known_from_s=known,
            accel_mps2=accel,
            max_accel_mps2=max_accel,
        )

    def waypoints(self, value: Any, key: str, frame: _Frame):
        if not isinstance(value, list) or not value:
            self.fail(key, "must be a non-empty list of [t_s, x, y, z]")
        if len(value) > MAX_WAYPOINTS:
            self.fail(key, f"at most {MAX_WAYPOINTS} waypoints, got {len(value)}")
        rows = tuple(self.vector(w, f"{key}[{i}]", 4) for i, w in enumerate(value))
        for i, row in enumerate(rows):
            if not abs(row[0]) <= MAX_DURATION_S:
                self.fail(f"{key}[{i}][0]", f"must be within +-{MAX_DURATION_S:g}, got {row[0]!r}")
            self.near_world(row[1:], f"{key}[{i}]", frame)
        for i in range(1, len(rows)):
            if not rows[i][0] > rows[i - 1][0]:
                self.fail(
                    f"{key}[{i}][0]",
                    f"times must increase strictly, got {rows[i][0]} after {rows[i - 1][0]}",
                )
            step = math.dist(rows[i][1:], rows[i - 1][1:])
            self.speed(step / (rows[i][0] - rows[i - 1][0]), f"{key}[{i}]", frame)
        return rows

    def accel_rows(self, value: Any, key: str, max_accel: float | None):
        if not isinstance(value, list) or not value:
            self.fail(key, "must be a non-empty list of [t_s, ax, ay, az]")
        if len(value) > MAX_ACCEL_ROWS:
            self.fail(key, f"at most {MAX_ACCEL_ROWS} rows, got {len(value)}")
        rows = tuple(self.vector(w, f"{key}[{i}]", 4) for i, w in enumerate(value))
        if rows[0][0] != 0:
            self.fail(f"{key}[0][0]", f"the first row must be at t_s = 0, got {rows[0][0]!r}")
        for i, row in enumerate(rows):
            if i and not row[0] > rows[i - 1][0]:
                self.fail(
                    f"{key}[{i}][0]",
                    f"times must increase strictly, got {row[0]} after {rows[i - 1][0]}",
                )
            if not row[0] <= MAX_DURATION_S:
                self.fail(f"{key}[{i}][0]", f"must be <= {MAX_DURATION_S:g}, got {row[0]!r}")
            a = math.hypot(*row[1:])
            if not a <= MAX_ACCEL_MPS2:
                self.fail(
                    f"{key}[{i}]",
                    f"|a| = {a!r} m/s^2 is above MAX_ACCEL_MPS2 = {MAX_ACCEL_MPS2:g} m/s^2",
                )
            if max_accel is not None and not a <= max_accel:
                self.fail(
                    f"{key}[{i}]",
                    f"|a| = {a!r} m/s^2 is above this obstacle's max_accel_mps2 = {max_accel!r}",
                )
        return rows

    def accel_speeds(self, rows, velocity, key: str, frame: _Frame) -> None:
        """The speed at the end of each row's piece within the run (module docstring)."""
        v = list(velocity)
        for i, row in enumerate(rows):
            if row[0] >= frame.duration_s:
                break
            end = min(rows[i + 1][0] if i + 1 < len(rows) else math.inf, frame.duration_s)
            v = [vj + aj * (end - row[0]) for vj, aj in zip(v, row[1:], strict=True)]
            self.speed(math.hypot(*v), f"{key}[{i}]", frame, at=f" at t = {end:g} s")

    # -- bounds relative to the world (module docstring) ------------------------------------
    def near_world(self, p, key: str, frame: _Frame) -> None:
        """`p` within OUTSIDE_WORLDS x L of the world box."""
        margin = OUTSIDE_WORLDS * frame.edge_m
        for j, axis in enumerate("xyz"):
            lo, hi = frame.lo[j] - margin, frame.hi[j] + margin
            if not lo <= p[j] <= hi:
                self.fail(
                    key,
                    f"{axis} = {p[j]!r} is more than {OUTSIDE_WORLDS:g} x the world's largest "
                    f"edge outside the world ({lo:g} .. {hi:g})",
                )

    def speed(self, speed_mps: float, key: str, frame: _Frame, at: str = "") -> None:
        """A speed at most min(MAX_SPEED_MPS, L / dt_s)."""
        limit = min(MAX_SPEED_MPS, frame.edge_m / frame.dt_s)
        if not speed_mps <= limit:
            self.fail(
                key,
                f"speed {speed_mps!r} m/s{at} is above {limit:g} m/s (the lesser of MAX_SPEED_MPS "
                f"and the world's largest edge per dt_s)",
            )

    def placements(self, uavs, obstacles, safety: float, tube: float = 0.0) -> None:
        """Starts and goals clear of the obstacles and of each other (module docstring). With
        a tracking tube the GCU keeps every UAV safety_radius_m + tube_m from the obstacles
        and 2 x that from the others, so the same holds with that distance."""
        need = safety + tube
        what_m = "safety_radius_m" if tube == 0 else "safety_radius_m + plant.tube_m"
        at_start = [(o, _position_at_zero(o)) for o in obstacles]
        starts = [u.start_m for u in uavs]
        for i, j in _near_pairs(starts, [c for _, c in at_start], [_reach(o) for o in obstacles],
                                need):  # fmt: skip
            u, (o, centre) = uavs[i], at_start[j]
            clearance = _clearance(u.start_m, o, centre)
            if clearance < need:
                self.fail(
                    f'uav[{i}] ("{u.id}").start_m',
                    f"{list(u.start_m)} is {clearance:.6g} m from the surface of "
                    f'obstacle[{j}] ("{o.id}") at t = 0, less than {what_m} = {need!r}',
                )
        for what in ("start_m", "goal_m"):
            points = [getattr(u, what) for u in uavs]
            for i, k in _near_pairs(points, points, [0.0] * len(points), 2 * need, below=True):
                a, b = uavs[i], uavs[k]
                gap = math.dist(getattr(a, what), getattr(b, what))
                if gap < 2 * need:
                    twice = f"2 x {what_m}" if tube == 0 else f"2 x ({what_m})"
                    self.fail(
                        f'uav[{i}] ("{a.id}").{what}',
                        f'{list(getattr(a, what))} is {gap:.6g} m from uav[{k}] ("{b.id}")\'s '
                        f"{what}, less than {twice} = {2 * need!r} (the separation the GCU "
                        f"keeps)",
                    )


@dataclass(frozen=True)
class _Frame:
    """What bounds relative to the world need: its corners, the planner step, the run's end."""

    lo: Vec3
    hi: Vec3
    dt_s: float
    duration_s: float

    @property
    def edge_m(self) -> float:
        """L: the largest edge."""
        return max(h - lo for lo, h in zip(self.lo, self.hi, strict=True))

    @property
    def diagonal_m(self) -> float:
        """D: the diagonal."""
        return math.dist(self.lo, self.hi)


@functools.lru_cache(maxsize=8)
def _parse(source: str, raw: bytes) -> Scenario:
    """The scenario in a file's bytes `raw`, validated (ScenarioError naming `source`);
    memoised on (source, bytes): a Scenario is immutable, and a file is parsed once per
    process however many times it is loaded (each UAV process of a fleet would otherwise
    spend ~35 ms on a 200-obstacle file). A failure is not memoised: it raises again."""
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ScenarioError(source, "toml", f"not valid TOML (not UTF-8: {exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(source, "toml", f"not valid TOML ({exc})") from None
    return Scenario.from_dict(data, source=source)


def _position_at_zero(o: ObstacleSpec) -> Vec3:
    """Where the obstacle is at t = 0 (waypoints: held before the first, after the last)."""
    if o.waypoints is None:
        return o.position_m
    rows = o.waypoints
    if rows[0][0] >= 0:
        return rows[0][1:]
    for a, b in zip(rows, rows[1:], strict=False):
        if a[0] <= 0 <= b[0]:
            f = -a[0] / (b[0] - a[0])
            return tuple(pa + f * (pb - pa) for pa, pb in zip(a[1:], b[1:], strict=True))
    return rows[-1][1:]


def _reach(o: ObstacleSpec) -> float:
    """How far obstacle `o`'s body reaches from its centre (a box: its half diagonal)."""
    if o.shape == "sphere":
        return float(o.radius_m)
    return 0.5 * math.hypot(*o.size_m)


def _near_pairs(points, centres, reach, need: float, *, below: bool = False):
    """The pairs (i, j), in the order of two nested loops over i then j (below: j < i only),
    of points[i] and centres[j] closer than need + reach[j] (+ a round-off allowance): the
    only pairs where a clearance (distance to a body within reach[j] of its centre) below
    `need` is possible; the exact check of each is left to the caller (`placements`)."""
    import numpy as np

    if not len(points) or not len(centres):
        return []
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    c = np.asarray(centres, dtype=float).reshape(-1, 3)
    r = np.asarray(reach, dtype=float)
    d = np.sqrt(((p[:, None, :] - c[None, :, :]) ** 2).sum(axis=-1))
    slack = 1e-9 * (1.0 + float(np.max(np.abs(p))) + float(np.max(np.abs(c))))
    near = d < need + r[None, :] + slack
    if below:
        near &= np.tri(len(p), len(c), -1, dtype=bool)
    return [tuple(ij) for ij in np.argwhere(near).tolist()]


def _clearance(p, o: ObstacleSpec, centre) -> float:
    """From point `p` to the surface of obstacle `o` centred at `centre`, negative inside (as
    `dcuav.gcu.world` measures it: a box is yawed by yaw_rad about z)."""
    d = [a - b for a, b in zip(p, centre, strict=True)]
    if o.shape == "sphere":
        return math.hypot(*d) - o.radius_m
    c, s = math.cos(o.yaw_rad), math.sin(o.yaw_rad)
    q = (c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2])  # into the box frame: R(-yaw) d
    excess = [abs(qi) - 0.5 * si for qi, si in zip(q, o.size_m, strict=True)]
    return math.hypot(*(max(e, 0.0) for e in excess)) + min(max(excess), 0.0)


def to_toml(data: dict[str, Any]) -> str:
    """Scenario data (the layout of `Scenario.to_dict`: tables, arrays of tables, numbers,
    strings, booleans and lists) as the text of a TOML file `Scenario.from_file` reads."""

    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)  # a JSON string is a valid TOML basic string
        if isinstance(v, list | tuple):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    lines = []
    for section, body in data.items():
        for table in body if isinstance(body, list) else [body]:
            lines.append(f"[[{section}]]" if isinstance(body, list) else f"[{section}]")
            lines += [f"{k} = {value(v)}" for k, v in table.items() if v is not None]
            lines.append("")
    return "\n".join(lines)
