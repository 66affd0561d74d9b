"""Figures of a finished run, in the paper's style (`dcuav report DIR`).

Reads what a run wrote (`dcuav.gcu.sim.write_outputs`, either runtime): ``summary.json``,
``run.json`` (the resolved scenario and every approved plan's convergence history) and
``flown.csv`` (the full state, the controls flown and the rotor speeds at every sample), and
draws PNG files (matplotlib, the Agg canvas, no pyplot state):

==========================  ========================================================  =========
file                        what                                                      paper
==========================  ========================================================  =========
``path_3d.png``             the flown paths in 3D, starts, goals, intermediate goals,  4, 5, 8
                            the obstacles at their time of closest approach
``path_top.png``            the same from above (x, y), with the obstacles' tracks     4, 8
``controls_{uav}.png``      thrust u1 and torques u2..u4 flown over time               6, 9-11
``rotors_{uav}.png``        the four signed rotor speeds over time                     7, 12-14
``convergence_{uav}.png``   KKT residual and coordination step lambda per DC           15
                            iteration, one series per approved plan
``clearance_{uav}.png``     clearance to every obstacle, the other UAVs and the        --
                            world bounds over time, against the safety radius
==========================  ========================================================  =========

Clearance is computed here from the flown samples, not read from the summary: between two
samples the UAV moves on the straight segment at constant speed (forward Euler, the motion
model of `dcuav.gcu.world`), sampled `SUBSTEPS` times per step; each obstacle's centre at
those times is its motion in the resolved scenario (`dcuav.gcu.world.World.positions`); the
distance from the UAV's centre to an obstacle's surface is this module's own (a sphere:
|p - c| - R; a yawed box: the signed distance in its frame), to another UAV its distance less
the safety radius (a sphere of that radius about the other's flown path, as the GCU counts
it), to the world the nearest bound face. The summary's exact minimum is printed beside it.

`build_figures` returns the figures (each data line has a ``gid`` naming what it shows, so
tests read the data back); `draw_report` saves them.
"""

from __future__ import annotations

import csv
import json
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib import rc_context
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon
from matplotlib.ticker import (
    FixedLocator,
    FormatStrFormatter,
    LogLocator,
    MaxNLocator,
    NullFormatter,
    NullLocator,
)
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from dcuav.common.domain.model import CONTROL_NAMES, ROTOR_NAMES, get_params
from dcuav.common.domain.scenario import Scenario, ScenarioError
from dcuav.gcu.sim import FLOWN_COLUMNS
from dcuav.gcu.world import World

SUBSTEPS = 50  # clearance samples per step of dt_s (the UAV moves on straight segments)
DPI = 110
CROWD_UAVS = 8  # beyond this many UAVs the path figures name none (`_crowded`)
_STYLE = {
    "font.size": 9.5,
    "axes.titlesize": 10.5,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "legend.fontsize": 8.5,
    "legend.framealpha": 0.85,
    "axes.spines.top": False,
    "axes.spines.right": False,
}
# Distinct colours: the UAVs (and the series of one figure: controls, rotors, plans) from one
# palette, the obstacles from another.
_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e",
            "#17becf", "#e377c2", "#8c564b", "#bcbd22", "#7f7f7f")  # fmt: skip
_OBSTACLE_COLOURS = ("#f28e2b", "#59a14f", "#b07aa1", "#76b7b2",
                     "#edc948", "#ff9da7", "#9c755f", "#bab0ac")  # fmt: skip


class ReportError(ValueError):
    """A run folder that cannot be drawn: the message names the file and the problem."""


@dataclass(frozen=True)
class RunData:
    """A finished run as read from its folder: `summary` and `run` (the JSON files),
    `scenario` (resolved, from run.json), `flown` per UAV: flown.csv's columns as arrays
    (S,) (plan_id as ints)."""

    run_dir: Path
    summary: dict
    run: dict
    scenario: Scenario
    flown: dict[str, dict[str, np.ndarray]]

    @property
    def uav_ids(self) -> list[str]:
        return list(self.summary["uavs"])


@dataclass(frozen=True)
class Clearance:
    """One UAV's clearance over time: `times_s` (T,), `positions_m` (T, 3) on the flown
    segments, `to` series name -> (T,) clearance in m (obstacle ids, ``uav:<id>``,
    ``world bounds``)."""

    times_s: np.ndarray
    positions_m: np.ndarray
    to: dict[str, np.ndarray]

    def minimum(self) -> tuple[str, float, float]:
        """(series, time, clearance) of the smallest clearance."""
        name = min(self.to, key=lambda k: float(np.min(self.to[k])))
        i = int(np.argmin(self.to[name]))
        return name, float(self.times_s[i]), float(self.to[name][i])


# ---------------------------------------------------------------------------------------------
# Reading a run
def _read_json(path: Path, need: tuple[str, ...]) -> dict:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ReportError(f"{path}: not found (not the folder of a finished run?)") from None
    except OSError as exc:
        raise ReportError(f"{path}: cannot be read ({exc.strerror})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ReportError(
            f"{path}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})"
        ) from None
    if not isinstance(data, dict):
        raise ReportError(f"{path}: expected a JSON object, got {type(data).__name__}")
    missing = [k for k in need if k not in data]
    if missing:
        raise ReportError(f"{path}: missing {', '.join(missing)} (written by another version?)")
    return data


def _read_flown(path: Path, uav_ids: list[str]) -> dict[str, dict[str, np.ndarray]]:
    try:
        f = open(path, newline="")  # noqa: SIM115 - closed below, errors named first
    except FileNotFoundError:
        raise ReportError(f"{path}: not found (not the folder of a finished run?)") from None
    except OSError as exc:
        raise ReportError(f"{path}: cannot be read ({exc.strerror})") from None
    rows: dict[str, list[list[float]]] = {}
    with f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            raise ReportError(f"{path}: empty (no header)")
        missing = [c for c in FLOWN_COLUMNS if c not in header]
        if missing:
            raise ReportError(f"{path}: missing columns {', '.join(missing)}")
        at = [header.index(c) for c in FLOWN_COLUMNS]
        for line, row in enumerate(reader, start=2):
            if len(row) != len(header):
                raise ReportError(f"{path}: line {line}: {len(row)} fields, expected {len(header)}")
            values = [row[i] for i in at]
            try:
                numbers = [float(v) for v in values[1:]]
            except ValueError:
                bad = next(
                    c
                    for c, v in zip(FLOWN_COLUMNS[1:], values[1:], strict=True)
                    if not _is_number(v)
                )
                raise ReportError(f"{path}: line {line}: {bad} is not a number") from None
            rows.setdefault(values[0], []).append(numbers)
    if sorted(rows) != sorted(uav_ids):
        raise ReportError(
            f"{path}: UAVs {sorted(rows)} do not match the summary's {sorted(uav_ids)}"
        )
    out = {}
    for uid, numbers in rows.items():
        a = np.array(numbers)
        cols = {c: a[:, j] for j, c in enumerate(FLOWN_COLUMNS[1:])}
        cols["plan_id"] = cols["plan_id"].astype(int)
        if np.any(np.diff(cols["t_s"]) <= 0):
            raise ReportError(f"{path}: {uid}'s t_s must increase")
        out[uid] = cols
    return out


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def load_run(run_dir: str | Path) -> RunData:
    """Read a finished run's folder; `ReportError` naming the file for anything missing or
    broken."""
    d = Path(run_dir)
    if not d.is_dir():
        raise ReportError(f"{d}: not a directory")
    summary = _read_json(d / "summary.json", ("scenario", "uavs"))
    if not isinstance(summary["uavs"], dict) or not summary["uavs"]:
        raise ReportError(f"{d / 'summary.json'}: 'uavs' must be an object with one entry per UAV")
    run = _read_json(d / "run.json", ("scenario", "plans"))
    try:
        scenario = Scenario.from_dict(run["scenario"], source=str(d / "run.json"))
    except ScenarioError as exc:
        raise ReportError(str(exc)) from None
    if sorted(scenario.uav_ids) != sorted(summary["uavs"]):
        raise ReportError(f"{d / 'run.json'}: its UAVs differ from summary.json's")
    flown = _read_flown(d / "flown.csv", list(summary["uavs"]))
    return RunData(d, summary, run, scenario, flown)


# ---------------------------------------------------------------------------------------------
# Clearance (module docstring)
def _rotate_z(v: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    out = np.array(v, dtype=float)
    out[..., 0] = c * v[..., 0] - s * v[..., 1]
    out[..., 1] = s * v[..., 0] + c * v[..., 1]
    return out


def _surface_distance(p: np.ndarray, centre: np.ndarray, spec) -> np.ndarray:
    """Distance (T,) from points p (T, 3) to the surface of obstacle `spec` centred at
    `centre` (T, 3); negative inside."""
    r = p - centre
    if spec.shape == "sphere":
        return np.linalg.norm(r, axis=-1) - spec.radius_m
    q = np.abs(_rotate_z(r, -spec.yaw_rad)) - 0.5 * np.asarray(spec.size_m, float)
    return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)


def _dense(times: np.ndarray, values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """values (S, 3) at times (S,) linearly interpolated to grid (T,), held at the ends."""
    return np.column_stack([np.interp(grid, times, values[:, i]) for i in range(3)])


def clearances(data: RunData) -> dict[str, Clearance]:
    """Every UAV's clearance over its flight (module docstring)."""
    sc = data.scenario
    world = World.from_scenario(sc)
    lo, hi = np.asarray(sc.bounds_min_m, float), np.asarray(sc.bounds_max_m, float)
    s = sc.safety_radius_m
    paths = {
        u: (f["t_s"], np.column_stack([f["x_m"], f["y_m"], f["z_m"]]))
        for u, f in data.flown.items()
    }
    out = {}
    for uid in data.uav_ids:
        t, pos = paths[uid]
        if len(t) > 1:
            frac = np.arange(SUBSTEPS) / SUBSTEPS
            grid = np.append((t[:-1, None] + np.diff(t)[:, None] * frac).ravel(), t[-1])
        else:
            grid = t.copy()
        p = _dense(t, pos, grid)
        to = {}
        if sc.obstacles:
            centres = world.positions(grid)  # (M, T, 3)
            for spec, c in zip(sc.obstacles, centres, strict=True):
                to[spec.id] = _surface_distance(p, c, spec)
        for other, (t2, pos2) in paths.items():
            if other != uid:
                to[f"uav:{other}"] = np.linalg.norm(p - _dense(t2, pos2, grid), axis=1) - s
        to["world bounds"] = np.minimum(p - lo, hi - p).min(axis=1)
        out[uid] = Clearance(grid, p, to)
    return out


@dataclass(frozen=True)
class Approach:
    """An obstacle's closest approach to any UAV: when, to which UAV, the clearance, where
    the UAV and the obstacle's centre were (3,)."""

    t_s: float
    uav_id: str
    clearance_m: float
    uav_position_m: np.ndarray
    centre_m: np.ndarray


def closest_approaches(data: RunData, clear: dict[str, Clearance]) -> dict[str, Approach]:
    """Per obstacle id, its closest approach to any UAV (where the path figures draw it)."""
    world = World.from_scenario(data.scenario)
    out = {}
    for m, spec in enumerate(data.scenario.obstacles):
        best = None
        for uid, c in clear.items():
            i = int(np.argmin(c.to[spec.id]))
            if best is None or c.to[spec.id][i] < best[2]:
                best = (float(c.times_s[i]), uid, float(c.to[spec.id][i]), c.positions_m[i])
        t, uid, value, p = best
        out[spec.id] = Approach(t, uid, value, p, world.positions(t)[m])
    return out


# ---------------------------------------------------------------------------------------------
# Figures
def _new_figure(w: float, h: float) -> Figure:
    fig = Figure(figsize=(w, h), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _heading(data: RunData, what: str) -> str:
    sc = data.scenario
    return f"{sc.name}: {what}\nparameter set '{sc.params}', N = {sc.steps}, dt = {sc.dt_s:g} s"


def _colours(data: RunData) -> tuple[dict, dict]:
    uavs = {u: _COLOURS[i % len(_COLOURS)] for i, u in enumerate(data.uav_ids)}
    obs = {
        o.id: _OBSTACLE_COLOURS[i % len(_OBSTACLE_COLOURS)]
        for i, o in enumerate(data.scenario.obstacles)
    }
    return uavs, obs


def _obstacle_label(spec, at: Approach) -> str:
    if spec.shape == "sphere":
        shape = f"sphere R {spec.radius_m:g} m"
    else:
        shape = "box " + " x ".join(f"{v:g}" for v in spec.size_m) + " m"
    known = f", known from {spec.known_from_s:g} s" if spec.known_from_s > 0 else ""
    return f"{spec.id} ({shape}{known})\n  at t = {at.t_s:.1f} s, centre z = {at.centre_m[2]:.1f} m"


def _box_corners(spec, centre: np.ndarray) -> np.ndarray:
    """The 8 corners (8, 3) of a yawed box, index bits (x, y, z), 0: -, 1: +."""
    h = 0.5 * np.asarray(spec.size_m, float)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    return centre + _rotate_z(signs * h, spec.yaw_rad)


_APPROACH_NOTE = "; obstacles at their closest approach\n(dotted: the UAV then)"
_BOX_FACES = ((0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5))


def _goals(data: RunData, uid: str) -> np.ndarray:
    goals = data.summary["uavs"][uid].get("intermediate_goals_m", [])
    return np.asarray(goals, float).reshape(-1, 3)


def _crowded(data: RunData) -> bool:
    """More UAVs than `CROWD_UAVS`: the path figures name no UAV (one legend entry for all
    the paths, no time marks or p_d labels), else they would be unreadable (a fleet)."""
    return len(data.uav_ids) > CROWD_UAVS


def _path_label(data: RunData, uid: str) -> str:
    if not _crowded(data):
        return f"{uid} flown"
    n = len(data.uav_ids)
    return f"{n} UAVs flown (one colour each)" if uid == data.uav_ids[0] else "_nolegend_"


def _path_markers(ax, data: RunData, uid: str, colour, dims: int) -> None:
    """A UAV's start, goal and intermediate goals (labelled p_d1, p_d2, ... unless crowded)."""
    spec = data.scenario.uav(uid)
    start, goal = np.array(spec.start_m)[:dims], np.array(spec.goal_m)[:dims]
    ax.plot(*start[:, None], "o", color=colour, ms=7, mec="k", gid=f"start:{uid}")
    ax.plot(*goal[:, None], "*", color=colour, ms=15, mec="k", gid=f"goal:{uid}")
    g = _goals(data, uid)
    if not len(g):
        return
    ax.plot(
        *g[:, :dims].T,
        "D",
        color=colour,
        ms=7,
        mec="k",
        ls="none",
        label="_nolegend_" if _crowded(data) else f"{uid} intermediate goals",
        gid=f"goals:{uid}",
    )
    if _crowded(data):
        return
    for j, q in enumerate(g, start=1):
        if dims == 3:
            ax.text(*q, f"   $p_{{d{j}}}$", fontsize=10)
        else:
            ax.annotate(
                f"$p_{{d{j}}}$", q[:2], xytext=(7, -12), textcoords="offset points", fontsize=10
            )


def _legend_proxies(ax) -> None:
    ax.plot([], [], "o", color="0.6", mec="k", label="start")
    ax.plot([], [], "*", color="0.6", mec="k", ms=13, label="goal")


def path_3d(data: RunData, at: dict[str, Approach]) -> Figure:
    """The flown paths in 3D with the obstacles at their closest approach (Figs. 4, 5, 8),
    each joined by a dotted line to where the UAV was at that moment."""
    sc = data.scenario
    cu, co = _colours(data)
    fig = _new_figure(10.0, 7.0)
    ax = fig.add_subplot(projection="3d")
    points = []
    for uid in data.uav_ids:
        f = data.flown[uid]
        ax.plot(
            f["x_m"],
            f["y_m"],
            f["z_m"],
            color=cu[uid],
            lw=2.0,
            marker=".",
            ms=4,
            label=_path_label(data, uid),
            gid=f"path:{uid}",
        )
        _path_markers(ax, data, uid, cu[uid], 3)
        points.append(np.column_stack([f["x_m"], f["y_m"], f["z_m"]]))
        points.append(np.array([sc.uav(uid).goal_m]))
    _legend_proxies(ax)
    for spec in sc.obstacles:
        a, colour = at[spec.id], co[spec.id]
        c = a.centre_m
        if spec.shape == "sphere":
            uu, vv = np.meshgrid(np.linspace(0, 2 * np.pi, 36), np.linspace(0, np.pi, 18))
            r = spec.radius_m
            xyz = (
                c[0] + r * np.cos(uu) * np.sin(vv),
                c[1] + r * np.sin(uu) * np.sin(vv),
                c[2] + r * np.cos(vv),
            )
            ax.plot_surface(
                *xyz, color=colour, alpha=0.5, lw=0, shade=True, gid=f"obstacle:{spec.id}"
            )
            points.append(c + np.array([[-r] * 3, [r] * 3]))
        else:
            k = _box_corners(spec, c)
            ax.add_collection3d(
                Poly3DCollection(
                    [k[list(face)] for face in _BOX_FACES],
                    facecolor=colour,
                    edgecolor="0.3",
                    alpha=0.5,
                    lw=0.5,
                    gid=f"obstacle:{spec.id}",
                )
            )
            points.append(k)
        ax.plot(
            *np.stack([a.uav_position_m, c]).T, ":", color=colour, lw=1.3, gid=f"approach:{spec.id}"
        )
        ax.plot(
            [], [], "s", color=colour, alpha=0.7, ms=10, label=_obstacle_label(spec, at[spec.id])
        )
    # Equal scale on the three axes (spheres look round), each axis at least half the longest.
    pts = np.vstack(points)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    span = np.maximum(hi - lo, 0.5 * float(np.max(hi - lo))) * 1.08 + 1e-9
    mid = 0.5 * (lo + hi)
    ax.set_xlim(mid[0] - span[0] / 2, mid[0] + span[0] / 2)
    ax.set_ylim(mid[1] - span[1] / 2, mid[1] + span[1] / 2)
    ax.set_zlim(mid[2] - span[2] / 2, mid[2] + span[2] / 2)
    ax.set_box_aspect(span, zoom=0.9)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.view_init(elev=20, azim=-60)
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(6))
    fig.legend(loc="outside right upper")
    ax.set_title(_heading(data, "flown paths" + _APPROACH_NOTE * bool(sc.obstacles)))
    return fig


def path_top(data: RunData, at: dict[str, Approach]) -> Figure:
    """The flown paths from above (x, y), the obstacles at their closest approach (joined by
    a dotted line to where the UAV was then) and their tracks over the run (Figs. 4, 8)."""
    sc = data.scenario
    world = World.from_scenario(sc)
    cu, co = _colours(data)
    fig = _new_figure(10.0, 7.0)
    ax = fig.add_subplot()
    end = max(float(f["t_s"][-1]) for f in data.flown.values())
    track_t = np.linspace(0.0, end, 200)
    tracks = world.positions(track_t) if sc.obstacles else np.zeros((0, 200, 3))
    moving = False
    for m, spec in enumerate(sc.obstacles):
        a, colour = at[spec.id], co[spec.id]
        style = {"facecolor": colour, "edgecolor": "0.25", "alpha": 0.55}
        label = _obstacle_label(spec, a)
        if spec.shape == "sphere":
            patch = Circle(
                a.centre_m[:2], spec.radius_m, **style, label=label, gid=f"obstacle:{spec.id}"
            )
        else:
            footprint = _box_corners(spec, a.centre_m)[[0, 2, 6, 4], :2]  # z = -h, in order
            patch = Polygon(footprint, closed=True, **style, label=label, gid=f"obstacle:{spec.id}")
        ax.add_patch(patch)
        ax.plot(
            *np.stack([a.uav_position_m, a.centre_m])[:, :2].T,
            ":",
            color=colour,
            lw=1.3,
            gid=f"approach:{spec.id}",
        )
        tr = tracks[m]
        if np.ptp(tr[:, :2], axis=0).max() > 1e-9:
            moving = True
            ax.plot(
                tr[:, 0], tr[:, 1], ls=(0, (4, 3)), color=colour, lw=1.2, gid=f"track:{spec.id}"
            )
            ax.annotate(
                "",
                xy=tr[-1, :2],
                xytext=tr[-2, :2],
                arrowprops={"arrowstyle": "-|>", "color": colour},
            )
    for uid in data.uav_ids:
        f = data.flown[uid]
        ax.plot(
            f["x_m"],
            f["y_m"],
            color=cu[uid],
            lw=2.0,
            marker=".",
            ms=4,
            label=_path_label(data, uid),
            gid=f"path:{uid}",
        )
        _path_markers(ax, data, uid, cu[uid], 2)
        every = max(1, int(round(10.0 / data.scenario.dt_s)))  # a time mark every ~10 s
        for j in range(every, len(f["t_s"]) - 1, every) if not _crowded(data) else ():
            ax.annotate(
                f"{f['t_s'][j]:g} s",
                (f["x_m"][j], f["y_m"][j]),
                xytext=(-6, 4),
                textcoords="offset points",
                fontsize=7.5,
                color="0.3",
                ha="right",
                bbox={"fc": "white", "ec": "none", "alpha": 0.75, "pad": 0.6},
            )
    if moving:
        ax.plot([], [], ls=(0, (4, 3)), color="0.4", label=f"obstacle tracks, t = 0 to {end:g} s")
    if sc.obstacles:
        ax.plot([], [], ":", color="0.4", label="UAV at an obstacle's closest approach")
    _legend_proxies(ax)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    fig.legend(loc="outside right upper")
    ax.set_title(_heading(data, "top view" + _APPROACH_NOTE * bool(sc.obstacles)))
    return fig


def _approvals(ax, data: RunData, uid: str, *, label: bool = True, text: bool = False) -> None:
    """Thin vertical lines at the times plans were approved (replanning), named if `text`."""
    plans = data.run["plans"].get(uid, [])
    for j, p in enumerate(plans):
        t = float(p["sim_time_s"])
        ax.axvline(
            t, color="0.5", lw=0.9, ls=":", label="plan approved" if label and j == 0 else None
        )
        if text:
            ax.annotate(
                f"plan {p['plan_id']}",
                (t, 1.0),
                xycoords=("data", "axes fraction"),
                xytext=(3, -10),
                textcoords="offset points",
                fontsize=7.5,
                color="0.35",
            )


def controls(data: RunData, uid: str) -> Figure:
    """Thrust and torques flown over time (Fig. 6): each held from its sample to the next."""
    f = data.flown[uid]
    p = get_params(data.scenario.params)
    fig = _new_figure(8.5, 5.8)
    top, bottom = fig.subplots(2, 1, sharex=True)
    top.step(
        f["t_s"],
        f[CONTROL_NAMES[0]],
        where="post",
        color=_COLOURS[0],
        lw=1.7,
        label="$u_1$ thrust",
        gid=CONTROL_NAMES[0],
    )
    top.axhline(
        p.hover_thrust_N,
        color="0.4",
        ls="--",
        lw=1.0,
        label=f"hover thrust m g = {p.hover_thrust_N:.3g} N",
    )
    _approvals(top, data, uid, text=True)
    top.set_ylabel("thrust $u_1$ (N)")
    top.legend(loc="best")
    names = ("roll", "pitch", "yaw")
    for j, name in enumerate(CONTROL_NAMES[1:], start=1):
        bottom.step(
            f["t_s"],
            f[name],
            where="post",
            color=_COLOURS[j],
            lw=1.4,
            label=f"$u_{j + 1}$ {names[j - 1]} torque",
            gid=name,
        )
    _approvals(bottom, data, uid, label=False)
    bottom.set_ylabel("torque (N m)")
    bottom.set_xlabel("time (s)")
    bottom.ticklabel_format(axis="y", style="sci", scilimits=(-2, 2))
    bottom.legend(loc="best", ncols=3)
    top.set_title(_heading(data, f"{uid} controls flown (each held for one step)"))
    return fig


def rotors(data: RunData, uid: str) -> Figure:
    """The four signed rotor speeds over time (Fig. 7): rotors 1 and 3 turn counter-clockwise
    (positive), 2 and 4 clockwise (negative); a gap where a command is infeasible (NaN)."""
    f = data.flown[uid]
    fig = _new_figure(8.5, 5.8)
    axes = fig.subplots(2, 2, sharex=True)
    for j, (ax, name) in enumerate(zip(axes.ravel(), ROTOR_NAMES, strict=True)):
        turn = "counter-clockwise" if j % 2 == 0 else "clockwise"
        ax.step(
            f["t_s"],
            f[name],
            where="post",
            color=_COLOURS[j],
            lw=1.5,
            label=f"$\\omega_{j + 1}$ ({turn})",
            gid=name,
        )
        _approvals(ax, data, uid, label=j == 0)
        ax.set_ylabel(f"$\\omega_{j + 1}$ (rad/s)")
        ax.legend(loc="best")
        ax.ticklabel_format(axis="y", useOffset=False)
    for ax in axes[1]:
        ax.set_xlabel("time (s)")
    fig.suptitle(_heading(data, f"{uid} rotor speeds (signed)"), fontsize=10.5)
    return fig


def convergence(data: RunData, uid: str) -> Figure:
    """Per approved plan, the max-abs KKT residual and the coordination step lambda per DC
    iteration (Fig. 15); a plan's legs are planned one after the other, their iterations
    concatenated (a jump of the residual is the start of the next leg)."""
    plans = data.run["plans"].get(uid, [])
    fig = _new_figure(8.5, 5.8)
    top, bottom = fig.subplots(2, 1, sharex=True)
    markers = ("o", "s", "^", "D", "v", "P", "X")
    for j, p in enumerate(plans):
        style = {
            "color": _COLOURS[j % len(_COLOURS)],
            "marker": markers[j % len(markers)],
            "ms": max(4.0, 8.0 - 1.2 * j),  # earlier plans larger: overlaps stay visible
            "mfc": "none",
            "mew": 1.3,
            "lw": 1.2,
            "label": f"plan {p['plan_id']} ({p['purpose']}, approved at t = "
            f"{p['sim_time_s']:g} s, {p['legs']} leg{'s' if p['legs'] != 1 else ''})",
        }
        res = np.asarray(p["residual_history"], float)
        lam = np.asarray(p["lambda_history"], float)
        top.semilogy(np.arange(len(res)), res, **style, gid=f"residual:{p['plan_id']}")
        bottom.plot(np.arange(1, len(lam) + 1), lam, **style, gid=f"lambda:{p['plan_id']}")
    if not plans:
        top.text(0.5, 0.5, "no plan was approved", transform=top.transAxes, ha="center")
    else:
        bottom.legend(loc="lower right")
    top.set_ylabel("max-abs KKT residual")
    bottom.set_ylabel("coordination step $\\lambda$ (1: a full step)")
    bottom.set_xlabel("DC iteration (a plan's legs one after the other)")
    bottom.set_ylim(-0.05, 1.1)
    top.set_title(_heading(data, f"{uid} convergence of the approved plans"))
    return fig


def clearance(data: RunData, uid: str, clear: Clearance) -> Figure:
    """Clearance over time to every obstacle, the other UAVs and the world bounds, against
    the safety radius (module docstring)."""
    sc = data.scenario
    cu, co = _colours(data)
    s = sc.safety_radius_m
    fig = _new_figure(10.0, 5.2)
    ax = fig.add_subplot()
    known = {o.id: o.known_from_s for o in sc.obstacles}
    for name, values in clear.to.items():
        if name in co:
            colour, ls = co[name], "-"
            label = name + (f" (known from {known[name]:g} s)" if known[name] > 0 else "")
        elif name.startswith("uav:"):
            colour, ls, label = cu[name[4:]], "-.", f"{name[4:]} (centre distance less s)"
        else:
            colour, ls, label = "0.35", ":", "world bounds (nearest face)"
        ax.plot(clear.times_s, values, color=colour, ls=ls, lw=1.7, label=label, gid=name)
    ax.axhline(
        s,
        color="#d62728",
        lw=1.6,
        ls=(0, (6, 2)),
        gid="safety_radius",
        label=f"safety radius s = {s:g} m: the least\n  clearance allowed to every obstacle,\n"
        "  the world bounds and the other UAVs",
    )
    name, t, c = clear.minimum()
    exact = data.summary["uavs"][uid]["min_clearance_m"]
    ax.plot(
        [t],
        [c],
        "v",
        color="k",
        ms=8,
        gid="minimum",
        label=f"minimum {c:.3f} m ({name}, t = {t:.1f} s)\n"
        f"  summary's exact minimum: {exact:.3f} m",
    )
    lowest = min(float(np.min(v)) for v in clear.to.values())
    if lowest > 0:  # a log axis shows the approach and the far field at once
        ax.set_yscale("log")
        ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
        ax.yaxis.set_minor_formatter(NullFormatter())
        bottom = 0.5 * min(lowest, s)
        ax.set_ylim(bottom, None)
        ax.axhspan(bottom, s, color="#d62728", alpha=0.08, lw=0)
    else:  # inside something: linear within 1 m of zero, logarithmic beyond
        ax.set_yscale("symlog", linthresh=1.0, linscale=1.5)
        highest = max(float(np.max(v)) for v in clear.to.values())
        nice = np.array([1.0, 2.0, 5.0]) * 10.0 ** np.arange(-1, 5)[:, None]
        ticks = np.concatenate([-nice.ravel(), [0.0], nice.ravel()])
        ticks = ticks[(ticks >= 1.2 * lowest) & (ticks <= 1.2 * highest)]
        ticks = ticks[(np.abs(ticks) >= 0.5) | (ticks == 0)]
        ax.yaxis.set_major_locator(FixedLocator(np.unique(np.append(ticks, s))))
        ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
        ax.yaxis.set_minor_locator(NullLocator())
        ax.axhspan(1.1 * lowest - 0.2, s, color="#d62728", alpha=0.08, lw=0)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("clearance (m): UAV centre to obstacle surface")
    fig.legend(loc="outside right upper")
    ax.set_title(_heading(data, f"{uid} clearance over time (sampled {SUBSTEPS} times per step)"))
    return fig


# ---------------------------------------------------------------------------------------------
def _file_id(uid: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", uid)


def build_figures(data: RunData) -> dict[str, Figure]:
    """The report's figures by file stem (``path_3d``, ``controls_uav1``, ...), in order."""
    with rc_context(_STYLE):
        clear = clearances(data)
        at = closest_approaches(data, clear)
        figs = {"path_3d": path_3d(data, at), "path_top": path_top(data, at)}
        for uid in data.uav_ids:
            u = _file_id(uid)
            figs[f"controls_{u}"] = controls(data, uid)
            figs[f"rotors_{u}"] = rotors(data, uid)
            figs[f"convergence_{u}"] = convergence(data, uid)
            figs[f"clearance_{u}"] = clearance(data, uid, clear[uid])
    return figs


def draw_report(
    run_dir: str | Path,
    out_dir: str | Path | None = None,
    *,
    progress: Callable[[str], None] | None = None,
) -> list[Path]:
    """Draw the finished run in `run_dir` as PNG files in `out_dir` (default run_dir/report);
    the files written, in order. `progress` is called with one line per file. Raises
    `ReportError` (naming the file) for a folder that is not a finished run."""
    data = load_run(run_dir)
    out = Path(out_dir) if out_dir is not None else data.run_dir / "report"
    out.mkdir(parents=True, exist_ok=True)
    written = []
    with rc_context(_STYLE):
        for stem, fig in build_figures(data).items():
            path = out / f"{stem}.png"
            fig.savefig(path, dpi=DPI)
            written.append(path)
            if progress is not None:
                progress(f"wrote {path}")
    return written
