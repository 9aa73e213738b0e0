"""Tracking bench of the paper's tables 12 and 13: four wheel controllers on the simulated robot, no bus.

Controllers (same measurement pipeline: measured rim speed through the same first-order low-pass):

- ``ff_only``: u = u_FF(v_d), the frozen DNN maps alone;
- ``fb_only``: u = u_f, the RAC feedback law alone (paper gains eps = 1, gamma = 0.01, delta = 0.2);
- ``ff_fb``: u = u_FF + u_f, the paper's DNN-based RAC;
- ``pi``: a per-wheel PI, u = -Kp e - Ki int(e) dt with clamping anti-windup, tuned here by a grid search of
  (Kp, Ki) that minimizes the side RMSE averaged over both terrains on a *tuning* profile (another seed of the
  same generator than the evaluation profile). One set of gains for both terrains, like the RAC.

References (the same for every controller): a planner-like body profile, generated at the planner's 20 Hz by
a goal-reaching heuristic within the planner's limits (v in [0, 0.25] m/s, |omega| <= 0.15 rad/s,
|dv/dt| <= 0.1 m/s^2, |domega/dt| <= 0.02 rad/s^2: turn toward the goal, drive, stop, next goal), and a
wheel-speed step: all four wheels from rest to 0.35 m/s, the reference ramped at the 0.1 m/s^2 limit.

The RAC's barrier needs E and O; the bench uses a fixed safety circle with E / O = 0.5 (E = 2.5 m, O = 5 m).

Metrics, on the noise-free rim speeds (the sensor noise still enters through the controllers):
side speed = mean of a side's two rim speeds; body v = (v_R + v_L) / 2, omega = (v_R - v_L) / B (nominal B).

Table 12 (on the profile): side RMSE (both sides pooled), linear RMSE, angular RMSE, max |side error|,
overshoot (largest overrun of the reference, in the direction of the preceding ramp, over the holds that
follow a ramp), steady-state error (mean |side error| where the side reference has been constant >= 2 s).

Table 13 (on the step, side speeds averaged over both sides): peak time (time of the maximum, from the step
start), maximum overshoot (max speed minus the final reference, >= 0), settling time (from the step start
until the speed stays within +-0.01 m/s of the final reference; null if it never does), steady-state error
(mean |error| over the last 3 s of the hold).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from services.actuator.core import MODES, ActuatorCore, Mode, wheel_references
from services.actuator.ffmap import FeedforwardMap
from services.robot.core import BatchRobot, SimRobot
from shared.messages import LEFT_WHEELS, N_WHEELS, RIGHT_WHEELS
from shared.params import Params
from shared.settings import TERRAINS

Array = npt.NDArray[np.float64]
CONTROLLERS = ("ff_only", "fb_only", "ff_fb", "pi")
E_BENCH_M, O_BENCH_M = 2.5, 5.0
SETTLE_BAND_MPS = 0.01
STEP_MPS = 0.35
EVAL_SEED, TUNE_SEED = 1, 2
PI_GRID_KP = (0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0)
PI_GRID_KI = (0.5, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 12.0)


class BenchError(ValueError):
    """A bench request that cannot be run (unknown terrain or controller)."""


@dataclass(frozen=True)
class Profile:
    """A body reference at the control rate (held between planner samples)."""

    name: str
    v_mps: Array  # (ticks,)
    omega_radps: Array  # (ticks,)
    step_start_s: float | None = None


def planner_profile(seed: int, seconds: float, params: Params, dt_s: float = 0.01) -> Profile:
    """Planner-like (v, omega): a kinematic goal-reaching heuristic on the planner's action limits."""
    pl = params.planner
    rng = np.random.default_rng(seed)
    planner_dt_s = params.planner.dt_s  # the planner's period (table 3), not a copy of it
    n_plan = round(seconds / planner_dt_s)
    v_plan, w_plan = np.zeros(n_plan), np.zeros(n_plan)
    x = y = th = 0.0
    v = w = 0.0
    dv, dw = pl.a_v_max_mps2 * planner_dt_s, pl.a_omega_max_radps2 * planner_dt_s

    def new_goal(x: float, y: float) -> tuple[float, float]:
        r, a = rng.uniform(2.0, 6.0), rng.uniform(-math.pi, math.pi)
        return x + r * math.cos(a), y + r * math.sin(a)

    gx, gy = new_goal(x, y)
    wait = 0
    for k in range(n_plan):
        d = math.hypot(gx - x, gy - y)
        e = (math.atan2(gy - y, gx - x) - th + math.pi) % (2 * math.pi) - math.pi
        if wait > 0:
            v_t = w_t = 0.0
            wait -= 1
            if wait == 0:
                gx, gy = new_goal(x, y)
        elif d < pl.goal_tol_m:
            v_t = w_t = 0.0
            if v == 0.0 and w == 0.0:
                wait = round(rng.uniform(1.0, 3.0) / planner_dt_s)
        elif abs(e) > 0.35:
            # Turn in place toward the goal; stop turning early enough to brake at the limit.
            v_t = 0.0
            w_t = (
                math.copysign(pl.omega_max_radps, e) if abs(e) > w * w / (2 * pl.a_omega_max_radps2) else 0.0
            )
        else:
            v_stop = math.sqrt(2 * pl.a_v_max_mps2 * max(d - pl.goal_tol_m / 2, 0.0))
            v_t = min(pl.v_max_mps, 0.8 * v_stop)
            w_t = float(np.clip(0.8 * e, pl.omega_min_radps, pl.omega_max_radps))
        v = v + float(np.clip(v_t - v, -dv, dv))
        w = w + float(np.clip(w_t - w, -dw, dw))
        v = max(v, 0.0)
        x += v * math.cos(th) * planner_dt_s
        y += v * math.sin(th) * planner_dt_s
        th += w * planner_dt_s
        v_plan[k], w_plan[k] = v, w
    hold = round(planner_dt_s / dt_s)
    return Profile(f"planner_seed{seed}", np.repeat(v_plan, hold), np.repeat(w_plan, hold))


def step_profile(params: Params, seconds: float = 16.0, start_s: float = 1.0, dt_s: float = 0.01) -> Profile:
    """All wheels from rest to STEP_MPS, the reference ramped at the planner's acceleration limit."""
    n = round(seconds / dt_s)
    t = np.arange(n) * dt_s
    v = np.clip((t - start_s) * params.planner.a_v_max_mps2, 0.0, STEP_MPS)
    return Profile("step", v, np.zeros(n), step_start_s=start_s)


# -- running ---------------------------------------------------------------------------------------


@dataclass
class Run:
    controller: str
    terrain: str
    t_s: Array
    v_ref: Array  # (ticks,) body reference
    omega_ref: Array
    wheel_ref: Array  # (ticks, 4)
    rim: Array  # (ticks, 4) noise-free rim speeds after the tick
    u: Array  # (ticks, 4)


class PiController:
    """Per-wheel PI on the filtered speed, with clamping anti-windup (no integration while saturated)."""

    def __init__(
        self, kp: Array | float, ki: Array | float, dt_s: float, filter_a: float, shape: tuple[int, ...]
    ):
        self.kp = np.asarray(kp, dtype=float)
        self.ki = np.asarray(ki, dtype=float)
        self.dt = dt_s
        self.a = filter_a
        self.integ = np.zeros(shape)
        self.v_filt: Array | None = None

    def step(self, measured: Array, v_d: Array) -> Array:
        self.v_filt = (
            measured.copy() if self.v_filt is None else self.v_filt + self.a * (measured - self.v_filt)
        )
        e = self.v_filt - v_d
        integ = self.integ + e * self.dt
        u = -self.kp * e - self.ki * integ
        saturated = np.abs(u) > 1.0
        self.integ = np.where(saturated, self.integ, integ)
        return np.clip(-self.kp * e - self.ki * self.integ, -1.0, 1.0)


def _filter_a(params: Params) -> float:
    tau, dt = params.rac.speed_filter_tau_s, 1.0 / params.rac.rate_hz
    return 1.0 if tau <= 0 else 1.0 - math.exp(-dt / tau)


def run_controller(
    controller: str,
    terrain: str,
    profile: Profile,
    params: Params,
    maps: Sequence[FeedforwardMap] | None,
    pi_gains: tuple[float, float] = (1.0, 3.0),
    seed: int = 0,
) -> Run:
    """One controller on one terrain along one profile, on :class:`SimRobot` (seeded sensor noise)."""
    if controller not in CONTROLLERS:
        raise BenchError(f"unknown controller {controller!r}; expected one of {', '.join(CONTROLLERS)}")
    robot = SimRobot(terrain=terrain)
    obs, _ = robot.reset(seed=seed)
    n = len(profile.v_mps)
    dt = robot.params.control_dt_s
    track = params.vehicle.track_m
    rim = np.empty((n, N_WHEELS))
    u_log = np.empty((n, N_WHEELS))
    refs = np.empty((n, N_WHEELS))
    core = None
    pi = None
    if controller == "pi":
        pi = PiController(pi_gains[0], pi_gains[1], dt, _filter_a(params), (N_WHEELS,))
    else:
        mode: Mode = controller  # type: ignore[assignment]
        core = ActuatorCore(params, maps, mode=mode)
    meas = np.array(obs.wheel_speed_mps)
    for k in range(n):
        v, w = float(profile.v_mps[k]), float(profile.omega_radps[k])
        if core is not None:
            core.set_command(v, w, E_BENCH_M, O_BENCH_M)
            out = core.step(meas)
            u, v_d = out.u, out.v_d
        else:
            assert pi is not None
            v_d = wheel_references(v, w, track)
            u = pi.step(meas, v_d)
        obs, _ = robot.step(u.tolist())
        meas = np.array(obs.wheel_speed_mps)
        rim[k] = robot.rim_speeds()
        u_log[k] = u
        refs[k] = v_d
    t_s = np.arange(1, n + 1, dtype=np.float64) * dt
    return Run(controller, terrain, t_s, profile.v_mps, profile.omega_radps, refs, rim, u_log)


def tune_pi(params: Params, seconds: float, seed: int = TUNE_SEED) -> dict[str, Any]:
    """Grid search of (Kp, Ki): minimum side RMSE averaged over both terrains on the tuning profile.

    Every (gain, terrain) pair is one robot of a :class:`BatchRobot` (the same equations as
    :class:`SimRobot`), so the whole grid runs in one pass.
    """
    profile = planner_profile(seed, seconds, params)
    grid = [(kp, ki) for kp in PI_GRID_KP for ki in PI_GRID_KI]
    g = len(grid)
    terrains = [t for t in TERRAINS for _ in grid]
    batch = BatchRobot(len(terrains), terrains)
    meas, _ = batch.reset(seed=seed)
    kp = np.array([kp for kp, _ in grid] * len(TERRAINS))[:, None]
    ki = np.array([ki for _, ki in grid] * len(TERRAINS))[:, None]
    dt = batch.params.control_dt_s
    pi = PiController(kp, ki, dt, _filter_a(params), (len(terrains), N_WHEELS))
    sq = np.zeros(len(terrains))
    track = params.vehicle.track_m
    n = len(profile.v_mps)
    for k in range(n):
        v_d = wheel_references(float(profile.v_mps[k]), float(profile.omega_radps[k]), track)
        u = pi.step(meas, v_d[None, :])
        meas, _ = batch.step(u)
        rim = batch.rim_speeds()
        left = rim[:, list(LEFT_WHEELS)].mean(axis=1) - v_d[0]
        right = rim[:, list(RIGHT_WHEELS)].mean(axis=1) - v_d[1]
        sq += 0.5 * (left**2 + right**2)
    rmse = np.sqrt(sq / n)
    per_terrain = rmse.reshape(len(TERRAINS), g)
    score = np.where(np.isfinite(per_terrain).all(axis=0), per_terrain.mean(axis=0), np.inf)
    best = int(np.argmin(score))
    return {
        "kp": grid[best][0],
        "ki": grid[best][1],
        "criterion": "side RMSE averaged over asphalt and soft soil on the tuning profile",
        "tuning_profile": profile.name,
        "tuning_seconds": seconds,
        "grid_kp": list(PI_GRID_KP),
        "grid_ki": list(PI_GRID_KI),
        "best_side_rmse_mps": float(score[best]),
        "side_rmse_by_terrain": {t: float(per_terrain[j, best]) for j, t in enumerate(TERRAINS)},
    }


# -- metrics ---------------------------------------------------------------------------------------


def sides(x: Array) -> Array:
    """(ticks, 4) wheel values -> (ticks, 2) left and right side means."""
    return np.stack([x[:, list(LEFT_WHEELS)].mean(axis=1), x[:, list(RIGHT_WHEELS)].mean(axis=1)], axis=1)


def _constant_for(ref: Array, dt_s: float) -> Array:
    """For each sample of a 1-D reference, how long (s) it has been constant up to and including now."""
    out = np.zeros(len(ref))
    for k in range(1, len(ref)):
        out[k] = out[k - 1] + dt_s if abs(ref[k] - ref[k - 1]) < 1e-12 else 0.0
    return out


def profile_metrics(run: Run, track_m: float, dt_s: float = 0.01) -> dict[str, float]:
    """Table 12's metrics of one run along the planner-like profile."""
    side = sides(run.rim)
    side_ref = sides(run.wheel_ref)
    err = side - side_ref
    v_meas = side.mean(axis=1)
    w_meas = (side[:, 1] - side[:, 0]) / track_m
    overshoot = 0.0
    steady: list[float] = []
    for j in range(2):
        ref = side_ref[:, j]
        held = _constant_for(ref, dt_s)
        steady.extend(np.abs(err[held >= 2.0, j]).tolist())
        # Holds that follow a ramp: overrun in the ramp's direction.
        k = 1
        n = len(ref)
        while k < n:
            if held[k] > 0 and held[k - 1] == 0 and k >= 2:
                direction = np.sign(ref[k - 1] - ref[k - 2])
                end = k
                while end < n and held[end] > 0:
                    end += 1
                if direction != 0 and (end - k) * dt_s >= 1.0:
                    overshoot = max(overshoot, float(np.max(direction * err[k:end, j])))
                k = end
            else:
                k += 1
    return {
        "side_rmse_mps": float(np.sqrt(np.mean(err**2))),
        "linear_rmse_mps": float(np.sqrt(np.mean((v_meas - run.v_ref) ** 2))),
        "angular_rmse_radps": float(np.sqrt(np.mean((w_meas - run.omega_ref) ** 2))),
        "max_side_error_mps": float(np.max(np.abs(err))),
        "overshoot_mps": max(overshoot, 0.0),
        "steady_state_error_mps": float(np.mean(steady)) if steady else float("nan"),
    }


def step_metrics(run: Run, start_s: float, dt_s: float = 0.01) -> dict[str, float | None]:
    """Table 13's metrics of one run along the step profile."""
    speed = sides(run.rim).mean(axis=1)
    final = float(run.wheel_ref[-1].mean())
    t = run.t_s - start_s
    after = t >= 0
    k_peak = int(np.argmax(np.where(after, speed, -np.inf)))
    outside = np.flatnonzero(after & (np.abs(speed - final) > SETTLE_BAND_MPS))
    if len(outside) == 0:
        settling: float | None = 0.0
    elif outside[-1] == len(speed) - 1:
        settling = None
    else:
        settling = float(t[outside[-1] + 1])
    tail = run.t_s >= run.t_s[-1] - 3.0
    return {
        "peak_time_s": float(t[k_peak]),
        "max_overshoot_mps": max(0.0, float(speed[k_peak] - final)),
        "settling_time_s": settling,
        "steady_state_error_mps": float(np.mean(np.abs(speed[tail] - final))),
    }


# -- the bench -------------------------------------------------------------------------------------


def bench_tracking(
    terrain: str,
    params: Params,
    maps: Sequence[FeedforwardMap],
    seconds: float = 90.0,
    plots: Path | None = None,
    seed: int = EVAL_SEED,
    pi_gains: tuple[float, float] | None = None,
) -> dict[str, Any]:
    """Tables 12 and 13 for the four controllers on ``terrain``; PNG plots into ``plots`` when given."""
    if terrain not in TERRAINS:
        raise BenchError(f"unknown terrain {terrain!r}; expected one of {', '.join(TERRAINS)}")
    tuning = tune_pi(params, seconds) if pi_gains is None else {"kp": pi_gains[0], "ki": pi_gains[1]}
    gains = (float(tuning["kp"]), float(tuning["ki"]))
    prof = planner_profile(seed, seconds, params)
    step = step_profile(params)
    assert step.step_start_s is not None
    track = params.vehicle.track_m
    result: dict[str, Any] = {
        "terrain": terrain,
        "profile": {"name": prof.name, "seconds": seconds},
        "step": {
            "target_mps": STEP_MPS,
            "ramp_mps2": params.planner.a_v_max_mps2,
            "settle_band_mps": SETTLE_BAND_MPS,
        },
        "barrier": {"E_m": E_BENCH_M, "O_m": O_BENCH_M},
        "pi_tuning": tuning,
        "controllers": {},
    }
    runs: dict[str, tuple[Run, Run]] = {}
    for controller in CONTROLLERS:
        r_prof = run_controller(controller, terrain, prof, params, maps, gains, seed=seed)
        r_step = run_controller(controller, terrain, step, params, maps, gains, seed=seed)
        runs[controller] = (r_prof, r_step)
        result["controllers"][controller] = {
            **profile_metrics(r_prof, track),
            "step": step_metrics(r_step, step.step_start_s),
        }
    ff_fb = result["controllers"]["ff_fb"]["side_rmse_mps"]
    result["ratios"] = {
        "ff_fb_over_ff_only": ff_fb / result["controllers"]["ff_only"]["side_rmse_mps"],
        "ff_fb_over_fb_only": ff_fb / result["controllers"]["fb_only"]["side_rmse_mps"],
        "ff_fb_over_pi": ff_fb / result["controllers"]["pi"]["side_rmse_mps"],
    }
    if plots is not None:
        result["plots"] = [str(p) for p in plot_runs(runs, terrain, track, Path(plots))]
    return result


def plot_runs(runs: dict[str, tuple[Run, Run]], terrain: str, track_m: float, out: Path) -> list[Path]:
    """Tracking plots (Agg backend): body v and omega along the profile, and the step responses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    fig, axes = plt.subplots(3, 1, figsize=(12, 9), sharex=True)
    first = next(iter(runs.values()))[0]
    axes[0].plot(first.t_s, first.v_ref, "k--", lw=1.2, label="reference")
    axes[1].plot(first.t_s, first.omega_ref, "k--", lw=1.2, label="reference")
    for name, (r, _) in runs.items():
        side = sides(r.rim)
        axes[0].plot(r.t_s, side.mean(axis=1), lw=0.9, label=name)
        axes[1].plot(r.t_s, (side[:, 1] - side[:, 0]) / track_m, lw=0.9, label=name)
        axes[2].plot(r.t_s, np.sqrt(0.5 * ((side - sides(r.wheel_ref)) ** 2).sum(axis=1)), lw=0.8, label=name)
    axes[0].set_ylabel("v (m/s)")
    axes[1].set_ylabel("omega (rad/s)")
    axes[2].set_ylabel("side error rms (m/s)")
    axes[2].set_xlabel("t (s)")
    axes[2].set_ylim(0.0, 0.05)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8, ncol=5)
    fig.suptitle(f"Tracking of the planner-like profile on {terrain}")
    fig.tight_layout()
    paths.append(_save(fig, out / f"tracking_profile_{terrain}.png"))
    fig, ax = plt.subplots(figsize=(9, 5))
    step_run = next(iter(runs.values()))[1]
    ax.plot(step_run.t_s, step_run.wheel_ref.mean(axis=1), "k--", lw=1.2, label="reference")
    for name, (_, r) in runs.items():
        ax.plot(r.t_s, sides(r.rim).mean(axis=1), lw=1.0, label=name)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("wheel speed (m/s)")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(f"Wheel-speed step on {terrain}")
    fig.tight_layout()
    paths.append(_save(fig, out / f"tracking_step_{terrain}.png"))
    return paths


__all__ = ["MODES", "bench_tracking", "tune_pi", "planner_profile", "step_profile", "run_controller"]


def _save(fig: Any, path: Path) -> Path:
    """Write one figure as PNG and free it."""
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
