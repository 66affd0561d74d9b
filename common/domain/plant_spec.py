"""The plant a scenario flies (issue 16's [plant] and [wind] tables), as plain settings, and
what both sides of a run need to know of it: the UAV (`dcuav.uav.agent`, which flies it with
`dcuav.uav.plant`) and the GCU (`dcuav.gcu.supervisor`, which accounts for its tracking error).

Pure data and closed forms, no numerics of the plant itself (that is `dcuav.uav.plant`, a layer
up): `PlantSpec` / `WindSpec` (frozen, validated), the plant-dependent goal tolerance and at-rest
speed (`goal_tolerance_m`, `rest_speed_mps`), the 10 Hz samples of the flown path a rigid-body
UAV reports (`samples_per_tick`), and the corner-rounding bound of a plan (`rounding_bound_m`)
that the GCU's tracking tube must contain.

The tube. With the rigid body, the vehicle flies the plan's straight segments (what the GCU
checks) with each corner rounded over +-`SMOOTHING_S` (`dcuav.uav.plant.build_reference`): at
most `rounding_bound_m(plan)` from them by construction, plus the controller's own error (in
issue 16's wind with +10 % model error: at most 1.4 cm above the bound over 52 flights,
docs/tracking.md). The GCU takes a scenario-level tube, `PlantSpec.tube_m` (default
`DEFAULT_TUBE_M` = 0.5 m for the rigid body; 0 for the kinematic replay): approvals demand
clearance >= safety radius + tube (and every other UAV is a sphere of safety radius + tube for
them), a report further than the tube from its plan is a deviation, and a plan whose corners
need more than the tube (rounding bound + `TRACKING_SHARE_M`, the controller's share with a
7 x margin over what was measured) is refused. One constant rather than a tube per plan: the
others' checks need a UAV's tube before its next plan exists (as traffic, and for the
intermediate-goal predictions), and 0.5 m covers the largest rounding bound seen in 52 random
plans (0.42 m) less the share only just, so a plan with sharper corners is refused rather than
flown outside what was checked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

PLANT_MODELS = ("kinematic", "rigid_body")
MIN_RATE_HZ = 50.0
# A rigid-body UAV is "at rest" at most this fast: gusts of 0.6 m/s keep it moving by a few cm/s
# (the planner's legs end at 0 m/s; `dcuav.common.domain.messages.REST_SPEED_MPS` is 1e-6 for the
# kinematic replay).
RIGID_REST_SPEED_MPS = 0.1
RIGID_GOAL_TOLERANCE_M = 0.3  # issue 16: at most 0.3 m for the rigid body in its wind


def _finite(obj, name: str, value, low: float | None = None, strict: bool = False) -> float:
    where = f"{type(obj).__name__}.{name}"
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{where} must be a number, got {value!r}")
    value = float(value)
    if not np.isfinite(value):
        raise ValueError(f"{where} must be finite, got {value!r}")
    if low is not None and (value <= low if strict else value < low):
        raise ValueError(f"{where} must be {'>' if strict else '>='} {low:g}, got {value!r}")
    return value


@dataclass(frozen=True)
class WindSpec:
    """The wind (issue 16's [wind] table): mean_mps (3,) earth frame, m/s; gusts a first-order
    Gauss-Markov process per axis with stationary standard deviation gust_std_mps (m/s) and
    correlation time gust_time_s (s); seed of its random numbers (the same seed, the same wind).
    """

    mean_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std_mps: float = 0.0
    gust_time_s: float = 2.0
    seed: int = 0

    def __post_init__(self) -> None:
        mean = np.asarray(self.mean_mps, dtype=float) if _numeric_seq(self.mean_mps) else None
        if mean is None or mean.shape != (3,) or not np.all(np.isfinite(mean)):
            raise ValueError(f"WindSpec.mean_mps must be 3 finite numbers, got {self.mean_mps!r}")
        object.__setattr__(self, "mean_mps", tuple(float(v) for v in mean))
        object.__setattr__(
            self, "gust_std_mps", _finite(self, "gust_std_mps", self.gust_std_mps, 0.0)
        )
        object.__setattr__(
            self, "gust_time_s", _finite(self, "gust_time_s", self.gust_time_s, 0.0, strict=True)
        )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer):
            raise ValueError(f"WindSpec.seed must be an integer, got {self.seed!r}")
        if self.seed < 0:
            raise ValueError(f"WindSpec.seed must be >= 0, got {self.seed!r}")


def _numeric_seq(value) -> bool:
    try:
        return all(
            not isinstance(v, bool) and isinstance(v, int | float | np.integer | np.floating)
            for v in value
        )
    except TypeError:
        return False


@dataclass(frozen=True)
class PlantSpec:
    """The plant (issue 16's [plant] table).

    model: "kinematic" (replays the plan, today's behaviour) or "rigid_body". rate_hz: RK4 and
    control rate, >= 50. mass_error, inertia_error: the true mass (Ix, Iy, Iz) is (1 + error) x
    the planner's, error > -1. drag_n_per_mps: linear drag on the air-relative velocity, N per
    m/s, >= 0. max_thrust_to_weight: the rotors' total thrust at top speed over the planner's
    weight m g (> 1; inf: no top speed; not in the issue's table). wind: `WindSpec`.
    tube_m: the GCU's tracking tube (module docstring; >= 0, not in the issue's table).
    """

    model: str = "kinematic"
    rate_hz: float = 100.0
    mass_error: float = 0.0
    inertia_error: float = 0.0
    drag_n_per_mps: float = 0.0
    max_thrust_to_weight: float = 2.0
    wind: WindSpec = field(default_factory=WindSpec)
    tube_m: float = 0.0

    def __post_init__(self) -> None:
        if self.model not in PLANT_MODELS:
            raise ValueError(f"PlantSpec.model must be one of {PLANT_MODELS}, got {self.model!r}")
        object.__setattr__(self, "rate_hz", _finite(self, "rate_hz", self.rate_hz, MIN_RATE_HZ))
        for name in ("mass_error", "inertia_error"):
            object.__setattr__(self, name, _finite(self, name, getattr(self, name), -1.0, True))
        object.__setattr__(
            self, "drag_n_per_mps", _finite(self, "drag_n_per_mps", self.drag_n_per_mps, 0.0)
        )
        ttw = self.max_thrust_to_weight
        if not (isinstance(ttw, int | float) and not isinstance(ttw, bool) and ttw > 1):
            raise ValueError(f"PlantSpec.max_thrust_to_weight must be > 1, got {ttw!r}")
        object.__setattr__(self, "tube_m", _finite(self, "tube_m", self.tube_m, 0.0))
        if not isinstance(self.wind, WindSpec):
            raise ValueError(f"PlantSpec.wind must be a WindSpec, got {self.wind!r}")

    @property
    def step_s(self) -> float:
        return 1.0 / self.rate_hz


# The tube of the module docstring.
DEFAULT_TUBE_M = 0.5
TRACKING_SHARE_M = 0.1  # the controller's share of the tube beyond the rounding bound
SMOOTHING_S = 0.5  # half-width of the corner rounding of the reference (dcuav.uav.plant)
FLOWN_RATE_HZ = 10.0  # a rigid-body UAV reports its path at (at least) this rate


def goal_tolerance_m(spec: PlantSpec) -> float:
    """How close to its goal (at rest) a UAV must come to have reached it: 0.1 m for the
    kinematic replay (`dcuav.common.domain.messages.GOAL_TOLERANCE_M`), 0.3 m for the rigid
    body (issue 16: at most 0.3 m in its wind; the bench's worst goal error is 1.6 cm)."""
    from dcuav.common.domain.messages import GOAL_TOLERANCE_M

    return RIGID_GOAL_TOLERANCE_M if spec.model == "rigid_body" else GOAL_TOLERANCE_M


def rest_speed_mps(spec: PlantSpec) -> float:
    """A UAV at most this fast is at rest: 1e-6 m/s for the replay (its plans end at 0 m/s),
    `RIGID_REST_SPEED_MPS` (0.1 m/s) for the rigid body, which gusts keep moving."""
    from dcuav.common.domain.messages import REST_SPEED_MPS

    return RIGID_REST_SPEED_MPS if spec.model == "rigid_body" else REST_SPEED_MPS


def samples_per_tick(dt_s: float) -> int:
    """How many samples of its path a rigid-body UAV reports per tick of dt_s (the last one is
    the tick's own state): FLOWN_RATE_HZ or more."""
    return max(1, math.ceil(FLOWN_RATE_HZ * dt_s - 1e-9))


def rounding_bound_m(states, dt_s: float, smoothing_s: float = SMOOTHING_S) -> float:
    """The largest distance between a plan's straight segments (states (N+1, 12), step dt_s)
    and the reference with its corners rounded over +-smoothing_s: max_k |D_k| smoothing_s / 6,
    D_k the jump of the segments' velocity at knot k (from the first state's velocity before,
    to rest after the end). The closed form of `dcuav.uav.plant.build_reference`."""
    X = np.asarray(states, dtype=float)
    chords = np.diff(X[:, 0:3], axis=0) / dt_s
    jumps = np.diff(np.vstack([X[0, 3:6], chords, np.zeros(3)]), axis=0)
    tau = min(float(smoothing_s), dt_s / 2)
    return float(np.max(np.linalg.norm(jumps, axis=1))) * tau / 6.0
