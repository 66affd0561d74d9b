"""Draw docs/intermediate-goals.svg: the GCU's intermediate-goal rule (dcuav.gcu.supervisor).

The points are computed by the project's own code (`candidate_goals`, `ResponseModel`), so
the picture shows the rule as implemented. Run (numpy only; writes the SVG beside this file):
``.venv/bin/python docs/intermediate_goals_figure.py``
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dcuav.common.domain.messages import Conflict
from dcuav.gcu.response import ResponseModel
from dcuav.gcu.supervisor import candidate_goals
from dcuav.gcu.world import Motion, Obstacle

S, MARGIN, DT = 0.5, 0.5, 1.0
RULE = dict(
    safety_radius_m=S,
    margin_m=MARGIN,
    dt_s=DT,
    bounds_min_m=np.full(3, -100.0),
    bounds_max_m=np.full(3, 100.0),
)
W, H = 1200, 470
PANEL = 380  # panel width in px


class Svg:
    def __init__(self) -> None:
        self.items: list[str] = []

    def add(self, text: str) -> None:
        self.items.append(text)

    def line(self, a, b, color="#333", width=1.5, dash=None, marker=False):
        d = f' stroke-dasharray="{dash}"' if dash else ""
        m = ' marker-end="url(#arrow)"' if marker else ""
        self.add(
            f'<line x1="{a[0]:.1f}" y1="{a[1]:.1f}" x2="{b[0]:.1f}" y2="{b[1]:.1f}" '
            f'stroke="{color}" stroke-width="{width}"{d}{m}/>'
        )

    def circle(self, c, r, fill="none", stroke="#333", width=1.5, opacity=1.0, dash=None):
        d = f' stroke-dasharray="{dash}"' if dash else ""
        self.add(
            f'<circle cx="{c[0]:.1f}" cy="{c[1]:.1f}" r="{r:.1f}" fill="{fill}" stroke="{stroke}" '
            f'stroke-width="{width}" opacity="{opacity}"{d}/>'
        )

    def poly(self, pts, color="#333", width=1.5, dash=None, fill="none"):
        d = f' stroke-dasharray="{dash}"' if dash else ""
        p = " ".join(f"{x:.1f},{y:.1f}" for x, y in pts)
        self.add(
            f'<polyline points="{p}" fill="{fill}" stroke="{color}" stroke-width="{width}"{d}/>'
        )

    def text(self, p, s, size=13, color="#222", anchor="start", weight="normal"):
        self.add(
            f'<text x="{p[0]:.1f}" y="{p[1]:.1f}" font-size="{size}" fill="{color}" '
            f'text-anchor="{anchor}" font-weight="{weight}" font-family="sans-serif">{s}</text>'
        )

    def write(self, path: Path) -> None:
        head = (
            f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" '
            f'viewBox="0 0 {W} {H}">\n<defs><marker id="arrow" viewBox="0 0 10 10" refX="9" '
            'refY="5" markerWidth="7" markerHeight="7" orient="auto-start-reverse">'
            '<path d="M 0 0 L 10 5 L 0 10 z" fill="#333"/></marker></defs>\n'
            f'<rect width="{W}" height="{H}" fill="white"/>\n'
        )
        path.write_text(head + "\n".join(self.items) + "\n</svg>\n")


def frame(x0, scale, cx, cy):
    """World (a, b) in metres -> panel px, centred at (cx, cy) metres."""
    return lambda a, b: (x0 + PANEL / 2 + scale * (a - cx), 250 - scale * (b - cy))


def panel_top_view(svg: Svg) -> None:
    """Top view: a ball crossing the UAV's straight plan; the goal behind it; the new route."""
    x0, scale = 10, 11.0
    rm = ResponseModel(10, DT)
    start, goal = np.array([0.0, 0.0, 5.0]), np.array([30.0, 0.0, 5.0])
    straight = rm.leg(np.r_[start, np.zeros(9)], goal)[:, 0:3]
    t_c = 5.0
    p_c = straight[5]
    v_o = np.array([0.0, 2.0, 0.0])
    c = p_c + np.array([0.0, 0.6, 0.0])
    ball = Obstacle.sphere("ball", 1.5, Motion.constant_velocity(c - v_o * t_c, v_o))
    u_vel = (straight[6] - straight[5]) / DT
    conflict = Conflict(t_c, 5, "ball", -0.9, p_c, u_vel, c, v_o)
    first = candidate_goals(conflict, ball, **RULE)[0]
    route = rm.chain(np.r_[start, np.zeros(9)], first.point_m[None, None], goal)[0]
    P = frame(x0, scale, 15.0, -1.5)
    svg.text((x0 + 10, 30), "1. Top view: conflict, goal behind", 15, weight="bold")
    for k in range(0, 11, 2):  # the obstacle's track
        q = ball.motion.position(float(k))
        svg.circle(P(q[0], q[1]), 1.5 * scale, stroke="#c44", opacity=0.25)
    svg.circle(P(c[0], c[1]), 1.5 * scale, fill="#f3c4c4", stroke="#c44")
    svg.circle(P(c[0], c[1]), (1.5 + S) * scale, stroke="#c44", dash="4 3", width=1)
    svg.line(P(c[0], c[1]), P(c[0], c[1] + 3.5), color="#c44", marker=True)
    svg.text(P(c[0] + 0.4, c[1] + 3.0), "v (obstacle)", 12, "#c44")
    svg.poly([P(x, y) for x, y, _ in straight], color="#999", dash="6 4")
    for x, y, _ in straight:
        svg.circle(P(x, y), 2.5, fill="#999", stroke="#999")
    svg.text(P(22, 1.2), "T0 (straight plan)", 12, "#777")
    svg.poly([P(x, y) for x, y, _ in route], color="#2a6fdb", width=2)
    svg.text(P(17, -6.8), "T1 = [p_i -> g -> p_d] (predicted)", 12, "#2a6fdb")
    svg.circle(P(p_c[0], p_c[1]), 4, fill="#c44", stroke="#c44")
    svg.text(P(p_c[0] + 0.5, p_c[1] - 1.3), "conflict at t_c", 12, "#c44")
    g = first.point_m
    svg.circle(P(g[0], g[1]), 6, fill="#2a6fdb", stroke="#2a6fdb")
    svg.text(P(g[0] + 0.7, g[1] - 0.4), "g: behind", 12, "#2a6fdb", weight="bold")
    svg.line(P(c[0] - 0.6, c[1]), P(c[0] - 0.6, g[1]), color="#2a6fdb", width=1, dash="3 2")
    svg.text(P(c[0] - 0.9, (c[1] + g[1]) / 2), "h(e)+s+m", 11, "#2a6fdb", anchor="end")
    svg.circle(P(start[0], start[1]), 4, fill="#222")
    svg.text(P(start[0] - 0.5, start[1] + 1.0), "p_i", 12)
    svg.circle(P(goal[0], goal[1]), 4, fill="#222")
    svg.text(P(goal[0] - 1.0, goal[1] + 1.0), "p_d", 12)
    svg.text((x0 + 10, 405), "s: safety radius; m = margin + |v| dt", 12, "#555")
    svg.text((x0 + 10, 421), "(m: the obstacle's travel in one step)", 12, "#555")


def panel_plane(svg: Svg, x0: float, title: str, obstacle: Obstacle, conflict: Conflict, notes):
    """The escape plane seen along the UAV's travel d = +x: axes y (right) and z (up)."""
    scale = 14.0
    P = frame(x0, scale, 0.0, 0.0)
    svg.text((x0 + 10, 30), title, 15, weight="bold")
    cands = candidate_goals(conflict, obstacle, **RULE)
    if obstacle.shape == "sphere":
        svg.circle(P(0, 0), obstacle.radius_m * scale, fill="#f3c4c4", stroke="#c44")
    else:
        hy, hz = obstacle.half_size_m[1], obstacle.half_size_m[2]
        svg.poly(
            [P(-hy, -hz), P(hy, -hz), P(hy, hz), P(-hy, hz), P(-hy, -hz)],
            color="#c44",
            fill="#f3c4c4",
        )
    v = conflict.obstacle_velocity_mps
    if np.linalg.norm(v) > 0:
        svg.line(P(0, 0), P(v[1] * 1.2, v[2] * 1.2), color="#c44", marker=True)
        svg.text(P(v[1] * 1.2 + 0.3, v[2] * 1.2), "v", 12, "#c44")
    shown = [c for c in cands if not c.label.startswith("yield")]  # yields lie along -d
    for n, cand in enumerate(shown):
        y, z = cand.point_m[1], cand.point_m[2]
        first = n == 0
        svg.circle(
            P(y, z), 9 if n < 8 else 7, fill="#2a6fdb" if first else "white", stroke="#2a6fdb"
        )
        color = "white" if first else "#2a6fdb"
        svg.text((P(y, z)[0], P(y, z)[1] + 4), str(n + 1), 10, color, anchor="middle")
    e1 = cands[0].point_m
    svg.line(P(0, 0), P(e1[1] * 0.55, e1[2] * 0.55), color="#2a6fdb", width=1.2, marker=True)
    svg.text(P(e1[1] * 0.55 + 0.3, e1[2] * 0.55 + 0.4), "e1", 12, "#2a6fdb")
    for i, note in enumerate(notes):
        svg.text((x0 + 10, 405 + 16 * i), note, 12, "#555")


def main() -> Path:
    svg = Svg()
    panel_top_view(svg)
    ball = Obstacle.sphere("ball", 1.5, Motion.path([0.0], [np.zeros(3)]))
    cross = Conflict(
        5.0,
        5,
        "ball",
        -1.0,
        np.array([0, -0.4, 0.3]),
        np.array([4.0, 0, 0]),
        np.zeros(3),
        np.array([0, 2.0, 1.0]),
    )
    panel_plane(
        svg,
        410,
        "2. Escape plane (seen along d): speed, size",
        ball,
        cross,
        (
            "crossing: e1 = -v_perp (behind), then +-45, +-90,",
            "+-135, 180 deg at r = R + s + m, then at 2r",
        ),
    )
    wall = Obstacle.box("wall", [0.5, 12.0, 3.0], Motion.path([0.0], [np.zeros(3)]))
    head_on = Conflict(
        5.0, 5, "wall", -1.0, np.zeros(3), np.array([4.0, 0, 0]), np.zeros(3), np.zeros(3)
    )
    panel_plane(
        svg,
        810,
        "3. Escape plane: orientation (a box)",
        wall,
        head_on,
        ("static, head-on: e1 = the thinnest way round;", "r = h(e) + s + m follows the yawed box"),
    )
    svg.text(
        (20, 462),
        "Numbers: the rule's order of preference (plus 2 'yield' goals along -d). Each candidate "
        "route is predicted (ResponseModel) and checked exactly; predicted-safe ones go first.",
        12,
        "#333",
    )
    out = Path(__file__).resolve().parent / "intermediate-goals.svg"
    svg.write(out)
    return out


if __name__ == "__main__":
    print(main())
