"""The GCU without an oracle (``[sensing]``): the world simulation and its sensors on one side,
the supervisor's estimates and envelopes on the other.

`WorldSim` is the world simulation of the GCU process: it holds the truth (every obstacle's
true motion, `dcuav.gcu.world.World.from_scenario`), publishes it for loggers
(`snapshot`), and with ``[sensing]`` observes it: every obstacle within ``range_m`` of a UAV,
``rate_hz`` times a second, its centre with Gaussian noise of ``position_noise_m`` per
coordinate, each observation reaching the supervisor ``latency_s`` after it was taken
(`observe` returns the `Observations` message that arrives at a tick). The sensors run from
``PRE_RUN_S`` before t = 0, so the supervisor has a track of every obstacle in range when the
run starts. `WorldSim` also scores the supervisor's beliefs against the truth (`score`: the
position error of every estimate, and whether the true obstacle was inside its envelope), for
run.json. The supervisor never sees any of this: it gets the `Observations` messages only.

`Tracker` is the supervisor's side: from the observations of each obstacle it estimates the
centre p and velocity v at its newest observation time t_L and predicts
c_hat(t) = p + v (t - t_L), inside an envelope that contains every motion the bound allows:

    |c(t) - c_hat(t)| <= rho(t) = e_p + e_v tau + a tau^2 / 2,    tau = t - t_L,

a the obstacle's acceleration bound (its own ``max_accel_mps2``, else ``[sensing]``'s). The
estimator is a least-squares fit of a line to the observations of a window [t_L - W, t_L]
(not a Kalman filter: a Kalman filter's covariance says nothing of the bias a maneuver
causes, and that bias is what the envelope must bound). With the fit's weights w_i (the
estimate is sum_i w_i y_i, exact for a line), the error of the estimate splits in two:

- bias: the true centre is c(t_L) + v(t_L) tau_i + d_i with |d_i| <= a tau_i^2 / 2 (any path
  with |acceleration| <= a), so the bias is sum_i w_i d_i, at most sum_i |w_i| a tau_i^2 / 2
  (for p and v each): a hard bound;
- noise: sum_i w_i n_i is Gaussian, sigma sqrt(sum_i w_i^2) per coordinate; its norm is at
  most `NOISE_SIGMAS` = 5 of those with probability 1 - 1.5e-5 (chi with 3 degrees of
  freedom): a bound with that confidence, no more (a Gaussian has no hard bound).

e_p and e_v are the sums of the two. The window W is chosen per obstacle and estimate from
`WINDOWS_S` (longer: less noise, more bias) as the one with the least rho half-way through
the horizon; each candidate is a valid bound, so the least is too. An obstacle enters the
supervisor's world at its `MIN_OBSERVATIONS`-th observation (before that no velocity is
known: with the sensors running before t = 0, that matters only for an obstacle coming into
range), and leaves it when its newest observation is older than ``horizon_s`` (out of range).

The horizon. rho grows without bound: after long enough, any obstacle may be anywhere, and no
flight is safe for ever against a bound on acceleration alone. The envelope grows for
``horizon_s`` past its observation and then keeps its size (`Inflation`), moving on with the
prediction. So what an approval guarantees is: the plan clears every place each obstacle can
be for the next ``horizon_s - latency_s`` seconds or so (then the prediction), and the GCU
checks every approved flight again at every tick with the new observations (a maneuver that
leaves the prediction makes a new conflict, and a new plan or a hold). Approvals (and the
routes and holds the GCU ranks for them) use envelopes that grow one planner step longer,
``horizon_s + dt_s``, than the ones monitoring checks approved flights against: a plan just
approved then still clears the envelopes of the next tick, whose window reaches one step
further, and a maneuver has to show in the observations before it makes a conflict. An obstacle that
steers at a UAV with more agility than the UAV has can always win; this guarantees only what
the bound and the horizon allow.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from dcuav.common.domain.messages import Envelopes, Observations, ObstacleStates
from dcuav.common.domain.scenario import Scenario, SensingSpec
from dcuav.gcu.world import Inflation, Motion, Obstacle, World

PRE_RUN_S = 2.0  # the sensors run this long before t = 0 (the longest window)
NOISE_SIGMAS = 5.0  # the noise bound: P(chi_3 > 5) = 1.5e-5
WINDOWS_S = (0.3, 0.6, 1.0, 1.5, 2.0)  # candidate fit windows (module doc)
MIN_OBSERVATIONS = 3  # an obstacle is tracked from this observation on


# ---------------------------------------------------------------------------------------------
class WorldSim:
    """The world simulation of the GCU process: the truth, and the sensors that observe it."""

    def __init__(self, scenario: Scenario) -> None:
        self.truth = World.from_scenario(scenario)
        self.sensing = scenario.sensing
        self._index = {o.id: j for j, o in enumerate(self.truth.obstacles)}
        self._errors: dict[str, list[float]] = {o.id: [] for o in self.truth.obstacles}
        self._outside: dict[str, int] = {o.id: 0 for o in self.truth.obstacles}
        self.observations = 0
        if self.sensing is not None:
            s = self.sensing
            self._rng = np.random.default_rng([s.seed, 0x5E5])
            self._next = -math.floor(PRE_RUN_S * s.rate_hz)  # index of the next observation
            fixed = self.truth.snapshot(0.0)  # shapes and sizes (every obstacle known at 0)
            self._shapes, self._half, self._yaw = fixed.shapes, fixed.half_sizes_m, fixed.yaw_rad
            self._extent = np.linalg.norm(self._half, axis=1)

    def snapshot(self, t_s: float) -> ObstacleStates:
        """The true obstacles at t_s, for loggers (with [sensing] every obstacle is known from
        the start, and the supervisor never sees this); without [sensing] also what the oracle
        GCU knows at t_s."""
        return self.truth.snapshot(t_s)

    def observe(self, t_s: float, uav_positions_m) -> Observations | None:
        """The observations that reach the supervisor by t_s (taken up to t_s - latency_s and
        not delivered before), of the obstacles within range of a UAV at `uav_positions_m`
        (U, 3) (where they were last reported); None without [sensing]."""
        s = self.sensing
        if s is None:
            return None
        last = math.floor((t_s - s.latency_s) * s.rate_hz + 1e-9)
        ks = np.arange(self._next, last + 1)
        self._next = max(self._next, last + 1)
        m = len(self.truth.obstacles)
        times = ks / s.rate_hz
        if m == 0 or len(times) == 0:
            return self._message(t_s, np.zeros(0), np.zeros(0, int), np.zeros((0, 3)))
        centres = np.moveaxis(self.truth.positions(times), 0, 1)  # (K, M, 3)
        seen = np.ones(centres.shape[:2], dtype=bool)
        if s.range_m is not None:
            uavs = np.asarray(uav_positions_m, dtype=float).reshape(-1, 3)
            gap = np.linalg.norm(centres[:, :, None, :] - uavs[None, None], axis=-1)
            seen = (gap - self._extent[None, :, None]).min(axis=-1) <= s.range_m
        k_idx, j_idx = np.nonzero(seen)
        noisy = centres[k_idx, j_idx] + self._rng.normal(0.0, 1.0, (len(k_idx), 3)) * (
            s.position_noise_m
        )
        self.observations += len(k_idx)
        return self._message(t_s, times[k_idx], j_idx, noisy)

    def _message(self, t_s, times, j_idx, positions) -> Observations:
        ids = self.truth.ids
        return Observations(
            sim_time_s=float(t_s),
            times_s=times,
            ids=tuple(ids[j] for j in j_idx),
            shapes=tuple(self._shapes[j] for j in j_idx),
            half_sizes_m=self._half[j_idx].reshape(-1, 3),
            yaw_rad=self._yaw[j_idx],
            positions_m=positions,
        )

    def score(self, env: Envelopes) -> None:
        """Score what the supervisor believes at env.sim_time_s against the truth."""
        if len(env.ids) == 0:
            return
        truth = self.truth.positions(env.sim_time_s).reshape(-1, 3)
        for i, oid in enumerate(env.ids):
            j = self._index.get(oid)
            if j is None:
                continue
            err = float(np.linalg.norm(truth[j] - env.positions_m[i]))
            self._errors[oid].append(err)
            if err > env.inflation_m[i] + 1e-9:
                self._outside[oid] += 1

    def report(self) -> dict | None:
        """run.json's ``sensing``: the settings, the observations made, and per obstacle the
        estimates' position errors at the ticks (max, median) and how often the true centre
        was outside its envelope; None without [sensing]."""
        if self.sensing is None:
            return None
        per = {}
        for oid, errs in self._errors.items():
            per[oid] = {
                "estimates": len(errs),
                "max_position_error_m": max(errs) if errs else None,
                "median_position_error_m": float(np.median(errs)) if errs else None,
                "outside_envelope": self._outside[oid],
            }
        return {
            "settings": dataclasses.asdict(self.sensing),
            "observations": self.observations,
            "obstacles": per,
        }


# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass
class _Track:
    shape: str
    half: np.ndarray
    yaw: float
    times: np.ndarray
    points: np.ndarray


@dataclasses.dataclass(frozen=True)
class Estimate:
    """An obstacle's estimate at `t_s` (its newest observation): centre, velocity, and the
    error bounds of each (module doc), with the window it used."""

    t_s: float
    position_m: np.ndarray
    velocity_mps: np.ndarray
    position_error_m: float
    velocity_error_mps: float
    window_s: float
    count: int


def fit(times_s, points_m, t_ref_s: float, sigma_m: float, accel_mps2: float):
    """Least-squares line through `points_m` (K, 3) at `times_s` (K,), at t_ref_s: the centre,
    the velocity, and their error bounds (module doc: bias bound + NOISE_SIGMAS x sigma)."""
    tau = np.asarray(times_s, dtype=float) - t_ref_s
    x = np.column_stack([np.ones_like(tau), tau])
    gram_inv = np.linalg.inv(x.T @ x)
    w = gram_inv @ x.T  # (2, K): the estimate is w @ points
    theta = w @ np.asarray(points_m, dtype=float)
    deviation = 0.5 * accel_mps2 * tau * tau
    bias = np.abs(w) @ deviation  # (2,)
    noise = NOISE_SIGMAS * sigma_m * np.sqrt(np.sum(w * w, axis=1))
    e = bias + noise
    return theta[0], theta[1], float(e[0]), float(e[1])


class Tracker:
    """The supervisor's estimates of the obstacles it observes (module doc)."""

    def __init__(self, spec: SensingSpec, bounds_mps2: dict[str, float]) -> None:
        self.spec = spec
        self._bounds = dict(bounds_mps2)
        self._tracks: dict[str, _Track] = {}
        self._estimates: dict[str, Estimate] = {}

    def bound(self, obstacle_id: str) -> float:
        return self._bounds.get(obstacle_id, self.spec.max_accel_mps2)

    def add(self, msg: Observations) -> None:
        """Take in a batch of observations (an `Observations` message)."""
        if not isinstance(msg, Observations):
            raise TypeError(f"Tracker.add takes Observations, got {type(msg).__name__}")
        keep_s = max(WINDOWS_S)
        if not msg.ids:
            return
        names, which = np.unique(np.array(msg.ids, dtype=object), return_inverse=True)
        order = np.argsort(which, kind="stable")  # the rows of each obstacle, in arrival order
        groups = np.split(order, np.cumsum(np.bincount(which, minlength=len(names)))[:-1])
        for oid, rows in zip(names, groups, strict=True):  # bounded: one pass per obstacle
            times, points = msg.times_s[rows], msg.positions_m[rows]
            last = rows[-1]  # the newest shape and size of it (they do not change in a run)
            tr = self._tracks.get(oid)
            if tr is None:
                tr = self._tracks[oid] = _Track("", np.zeros(3), 0.0, np.zeros(0), np.zeros((0, 3)))
            tr.shape, tr.half = msg.shapes[last], msg.half_sizes_m[last].copy()
            tr.yaw = float(msg.yaw_rad[last])
            t_all = np.concatenate([tr.times, times])
            p_all = np.concatenate([tr.points, points])
            order = np.argsort(t_all, kind="stable")
            t_all, p_all = t_all[order], p_all[order]
            fresh = t_all >= t_all[-1] - keep_s
            tr.times, tr.points = t_all[fresh], p_all[fresh]
            self._estimates.pop(oid, None)  # computed again when asked

    def estimate(self, obstacle_id: str) -> Estimate | None:
        """The obstacle's current estimate (None: fewer than MIN_OBSERVATIONS)."""
        est = self._estimates.get(obstacle_id)
        if est is not None:
            return est
        tr = self._tracks.get(obstacle_id)
        if tr is None or len(np.unique(tr.times)) < MIN_OBSERVATIONS:
            return None
        t_ref = float(tr.times[-1])
        a = self.bound(obstacle_id)
        tau_mid = 0.5 * self.spec.horizon_s
        best = None
        for window in WINDOWS_S:  # bounded: a few candidates
            use = tr.times >= t_ref - window - 1e-9
            if len(np.unique(tr.times[use])) < MIN_OBSERVATIONS:
                continue
            p, v, ep, ev = fit(tr.times[use], tr.points[use], t_ref, self.spec.position_noise_m, a)
            rho = ep + ev * tau_mid + 0.5 * a * tau_mid**2
            if best is None or rho < best[0]:
                best = (rho, Estimate(t_ref, p, v, ep, ev, window, int(use.sum())))
        if best is None:
            return None
        self._estimates[obstacle_id] = best[1]
        return best[1]

    def obstacles(
        self, t_s: float, *, envelopes: bool = True, horizon_s: float | None = None
    ) -> tuple[Obstacle, ...]:
        """The supervisor's world at t_s: every tracked obstacle on its prediction, grown by
        its envelope for horizon_s (default: the spec's; `envelopes=False`: the prediction
        alone, the naive GCU)."""
        horizon = self.spec.horizon_s if horizon_s is None else horizon_s
        out = []
        for oid in sorted(self._tracks):
            tr = self._tracks[oid]
            if t_s - tr.times[-1] > self.spec.horizon_s:  # out of sight for too long
                del self._tracks[oid]
                self._estimates.pop(oid, None)
                continue
            est = self.estimate(oid)
            if est is None:
                continue
            inflation = None
            if envelopes:
                inflation = Inflation(est.t_s, est.position_error_m, est.velocity_error_mps,
                                      self.bound(oid), horizon)  # fmt: skip
            motion = Motion.constant_velocity(est.position_m, est.velocity_mps, est.t_s)
            if tr.shape == "sphere":
                ob = Obstacle(oid, "sphere", motion, radius_m=float(tr.half[0]),
                              inflation=inflation)  # fmt: skip
            else:
                ob = Obstacle(oid, "box", motion, half_size_m=tuple(map(float, tr.half)),
                              yaw_rad=tr.yaw, inflation=inflation)  # fmt: skip
            out.append(ob)
        return tuple(out)


def envelopes_message(world: World, t_s: float) -> Envelopes:
    """The supervisor's belief at t_s as a message: every obstacle of `world` (its sensed
    obstacles, all known from the start) predicted to t_s, with its inflation there."""
    snap = world.snapshot(t_s)
    obs = world.obstacles
    return Envelopes(
        sim_time_s=snap.sim_time_s,
        ids=snap.ids,
        shapes=snap.shapes,
        positions_m=snap.positions_m,
        velocities_mps=snap.velocities_mps,
        half_sizes_m=snap.half_sizes_m,
        yaw_rad=snap.yaw_rad,
        inflation_m=np.array(
            [0.0 if o.inflation is None else float(o.inflation.at(t_s)) for o in obs]
        ),
        observed_s=np.array([float(o.motion.times_s[0]) for o in obs]),
    )
