"""The bench of the paper's table 13: DNN-based RAC against two RAC baselines, by step-response metrics.

Six per-wheel controllers on the simulated robot (:class:`SimRobot`), one terrain per call, all fed the
same filtered measurement: the four of the tracking bench (:mod:`services.actuator.bench`: ``ff_fb`` the
paper's DNN-based RAC, ``ff_only``, ``fb_only``, ``pi``) and the two baselines of
:mod:`services.actuator.baselines` (``bs_apft``, backstepping adaptive prescribed finite-time control after
Zuo and Wang 2022; ``mb_rtovc``, model-based robust torque-observed valve control after Shahna et al.
2025).

Fair tuning (the PI's procedure, applied to every tuned controller): a 7 x 9 grid of the controller's two
gains, every (gain pair, terrain) a robot of one :class:`BatchRobot`, scored by the side RMSE averaged over
asphalt and soft soil along the *tuning* profile (planner-like, seed 2, 90 s); one gain set for both
terrains. The reported step and the evaluation profile (seed 1) are never seen by the tuning. The paper's
RAC gains are the paper's (eps = 1, gamma = 0.01, delta = 0.2), not tuned here.

Step (the evaluation reference of table 13): all wheels from rest to 0.35 m/s, the reference ramped at the
planner's 0.1 m/s^2 from t = 1 s, 16 s in all (the tracking bench's step). Response y = mean rim speed of the
four wheels (noise-free), final value y_f = the final reference. The paper does not define its metrics, so
(decision, textbook definitions, e.g. Ogata):

- peak time: time from the step start to the maximum of y;
- maximum overshoot: max y - y_f, >= 0, m/s (the paper reports it in m/s);
- settling time: time from the step start until y enters and stays within +-2 % of y_f (the 5 % band is
  reported beside it); null when it never settles within the run;
- steady-state error: mean |y - y_f| over the last 3 s.

Each controller runs the step with the sensor-noise seeds SEED .. SEED + repeats - 1 (default 8) and the
table gives the mean and standard deviation over them: with overshoots no larger than the noise ripple, one
seed's peak time can land anywhere in the hold.

On the evaluation profile the bench also reports the side RMSE and table 12's steady-state error of every
controller, so a reader sees whether a step result carries over to planner-like references.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from services.actuator.baselines import BacksteppingApft, ModelBasedRtovc
from services.actuator.bench import (
    EVAL_SEED,
    PI_GRID_KI,
    PI_GRID_KP,
    TUNE_SEED,
    BenchError,
    PiController,
    Profile,
    Run,
    _filter_a,
    planner_profile,
    profile_metrics,
    run_controller,
    step_profile,
)
from services.actuator.core import wheel_references
from services.actuator.ffmap import FeedforwardMap
from services.actuator.progress import Progress
from services.robot.core import BatchRobot, SimRobot
from shared.messages import LEFT_WHEELS, N_WHEELS, RIGHT_WHEELS
from shared.params import Params
from shared.settings import TERRAINS

log = logging.getLogger(__name__)
Array = npt.NDArray[np.float64]
Controller = Any  # anything with step(measured, v_d) -> u, as PiController

CONTROLLERS = ("ff_fb", "ff_only", "fb_only", "pi", "bs_apft", "mb_rtovc")
LABELS = {
    "ff_fb": "DNN-based RAC (the paper's: DNN FF + adaptive FB)",
    "ff_only": "DNN feedforward only",
    "fb_only": "adaptive feedback only",
    "pi": "tuned PI",
    "bs_apft": "backstepping RAC (adaptive prescribed finite-time, Zuo and Wang 2022)",
    "mb_rtovc": "model-based RAC (robust torque-observed, Shahna et al. 2025)",
}
TUNED = ("pi", "bs_apft", "mb_rtovc")
SETTLE_BAND = 0.02
SETTLE_BAND_WIDE = 0.05
TAIL_S = 3.0
# Seeds per step: sensor noise alone moves the peak time by seconds when the overshoot is no larger than the
# noise ripple (measured: PI's peak time 8.0 +- 3.7 s over seeds 1-8), so the step metrics are means.
REPEATS = 8
# The grids: 7 x 9 pairs each, as the PI's. The backstepping gain is scaled by the prescribed-time gain's
# final ratio so that its held gain k_p / b_f spans the PI's Kp grid; the model-based law's k enters as
# k / 2 (as the paper's eps does), so its grid is twice the PI's. The backstepping adaptation rate first
# had the PI's Ki values (0.5-12): the best score sat on the grid's lowest edge (0.5) and fell toward it,
# so the grid was moved down once, to this one, whose optimum (0.1-0.2) is inside (measured, README).
GRIDS: dict[str, tuple[tuple[str, tuple[float, ...]], tuple[str, tuple[float, ...]]]] = {
    "pi": (("kp", PI_GRID_KP), ("ki", PI_GRID_KI)),
    "bs_apft": (
        ("kp", tuple(k * BacksteppingApft.B_F for k in PI_GRID_KP)),
        ("gamma", (0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0, 2.0)),
    ),
    "mb_rtovc": (
        ("k", tuple(2.0 * k for k in PI_GRID_KP)),
        ("tau_q_s", (0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0)),
    ),
}

# The paper's table 13 (its field trials): peak time s, maximum overshoot m/s, settling time s,
# steady-state error m/s. Rows of ours that correspond: ff_fb, bs_apft, mb_rtovc.
PAPER_TABLE13: dict[str, dict[str, tuple[float, float, float, float]]] = {
    "asphalt": {
        "ff_fb": (4.100, 0.028, 4.850, 0.009),
        "bs_apft": (5.200, 0.051, 4.800, 0.019),
        "mb_rtovc": (4.850, 0.075, 8.850, 0.025),
    },
    "soft": {
        "ff_fb": (3.800, 0.047, 4.620, 0.007),
        "bs_apft": (4.750, 0.048, 4.610, 0.011),
        "mb_rtovc": (4.100, 0.051, 7.400, 0.014),
    },
}
METRICS = ("peak_time_s", "max_overshoot_mps", "settling_time_s", "steady_state_error_mps")


# -- metrics ---------------------------------------------------------------------------------------


def settling_time(t_s: Array, y: Array, final: float, start_s: float, band: float) -> float | None:
    """Time from ``start_s`` until ``y`` stays within +-band*|final| of ``final``; None if it never does."""
    after = t_s >= start_s
    outside = np.flatnonzero(after & (np.abs(y - final) > band * abs(final)))
    if len(outside) == 0:
        first = np.flatnonzero(after)
        return float(t_s[first[0]] - start_s) if len(first) else None
    if outside[-1] == len(y) - 1:
        return None
    return float(t_s[outside[-1] + 1] - start_s)


def step_response_metrics(
    t_s: Array, y: Array, final: float, start_s: float, tail_s: float = TAIL_S
) -> dict[str, float | None]:
    """The paper's four step metrics (module docstring) of a response ``y`` sampled at ``t_s``."""
    t_s, y = np.asarray(t_s, dtype=float), np.asarray(y, dtype=float)
    if t_s.shape != y.shape or t_s.ndim != 1 or len(t_s) == 0:
        raise BenchError(f"need two equal 1-D arrays, got shapes {t_s.shape} and {y.shape}")
    after = t_s >= start_s
    if not after.any():
        raise BenchError(f"no sample at or after the step start {start_s} s")
    k_peak = int(np.argmax(np.where(after, y, -np.inf)))
    tail = t_s >= t_s[-1] - tail_s
    return {
        "peak_time_s": float(t_s[k_peak] - start_s),
        "max_overshoot_mps": max(0.0, float(y[k_peak] - final)),
        "settling_time_s": settling_time(t_s, y, final, start_s, SETTLE_BAND),
        "settling_time_5pct_s": settling_time(t_s, y, final, start_s, SETTLE_BAND_WIDE),
        "steady_state_error_mps": float(np.mean(np.abs(y[tail] - final))),
    }


def aggregate(per_seed: Sequence[dict[str, float | None]]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Mean and standard deviation of each metric over seeds; None where any seed gives None (never)."""
    mean: dict[str, Any] = {}
    std: dict[str, Any] = {}
    for key in per_seed[0]:
        values = [m[key] for m in per_seed]
        if any(v is None for v in values):
            mean[key] = std[key] = None
        else:
            arr = np.array(values, dtype=float)
            mean[key], std[key] = float(arr.mean()), float(arr.std())
    return mean, std


def run_step_metrics(run: Run, start_s: float) -> dict[str, float | None]:
    """Step metrics of a bench run: y = mean noise-free rim speed of the four wheels."""
    return step_response_metrics(run.t_s, run.rim.mean(axis=1), float(run.wheel_ref[-1].mean()), start_s)


def breakaway_overrun(run: Run, start_s: float, window_s: float = 1.0) -> float:
    """Largest excess of y over the (mean) reference in the first ``window_s`` after the step start.

    Not one of the paper's metrics: overshoot against the final value cannot see a wheel that jumps ahead
    of a still-small reference when it breaks away from the valve overlap (an integrator or an observer
    wound up while the wheel stood still).
    """
    t = run.t_s
    inside = (t >= start_s) & (t <= start_s + window_s)
    excess = run.rim.mean(axis=1) - run.wheel_ref.mean(axis=1)
    return max(0.0, float(excess[inside].max())) if inside.any() else 0.0


# -- controllers -----------------------------------------------------------------------------------


def make_controller(name: str, gains: dict[str, Any], params: Params, shape: tuple[int, ...]) -> Controller:
    """A tuned controller (``pi``, ``bs_apft``, ``mb_rtovc``) with ``gains`` (scalars or (N, 1) arrays)."""
    dt = 1.0 / params.rac.rate_hz
    a = _filter_a(params)
    if name == "pi":
        return PiController(gains["kp"], gains["ki"], dt, a, shape)
    if name == "bs_apft":
        return BacksteppingApft(gains["kp"], gains["gamma"], dt, a, shape)
    if name == "mb_rtovc":
        return ModelBasedRtovc(
            gains["k"], gains["tau_q_s"], dt, a, shape, speed_filter_tau_s=params.rac.speed_filter_tau_s
        )
    raise BenchError(f"no tunable controller {name!r}; expected one of {', '.join(TUNED)}")


def run_policy(
    name: str, controller: Controller, terrain: str, profile: Profile, params: Params, seed: int
) -> Run:
    """One controller object along one profile on :class:`SimRobot` (the loop of the tracking bench)."""
    robot = SimRobot(terrain=terrain)
    obs, _ = robot.reset(seed=seed)
    n = len(profile.v_mps)
    rim, u_log, refs = np.empty((n, N_WHEELS)), np.empty((n, N_WHEELS)), np.empty((n, N_WHEELS))
    meas = np.array(obs.wheel_speed_mps)
    track = params.vehicle.track_m
    for k in range(n):
        v_d = wheel_references(float(profile.v_mps[k]), float(profile.omega_radps[k]), track)
        u = controller.step(meas, v_d)
        obs, _ = robot.step(u.tolist())
        meas = np.array(obs.wheel_speed_mps)
        rim[k], u_log[k], refs[k] = robot.rim_speeds(), u, v_d
    t_s = np.arange(1, n + 1, dtype=np.float64) * robot.params.control_dt_s
    return Run(name, terrain, t_s, profile.v_mps, profile.omega_radps, refs, rim, u_log)


def run_named(
    name: str,
    terrain: str,
    profile: Profile,
    params: Params,
    maps: Sequence[FeedforwardMap] | None,
    gains: dict[str, dict[str, float]],
    seed: int,
) -> Run:
    """Any of :data:`CONTROLLERS`; the tracking bench's four run through its own runner (same numbers)."""
    if name in ("ff_fb", "ff_only", "fb_only"):
        return run_controller(name, terrain, profile, params, maps, seed=seed)
    if name == "pi":
        g = gains["pi"]
        return run_controller("pi", terrain, profile, params, maps, (g["kp"], g["ki"]), seed=seed)
    if name in TUNED:
        return run_policy(
            name, make_controller(name, gains[name], params, (N_WHEELS,)), terrain, profile, params, seed
        )
    raise BenchError(f"unknown controller {name!r}; expected one of {', '.join(CONTROLLERS)}")


# -- tuning ----------------------------------------------------------------------------------------


def tune(
    name: str, params: Params, seconds: float, seed: int = TUNE_SEED, progress: bool = True
) -> dict[str, Any]:
    """Grid search of ``name``'s two gains: the procedure of :func:`services.actuator.bench.tune_pi`.

    Minimum side RMSE averaged over both terrains on the planner-like profile of ``seed``; all
    (pair, terrain) robots of one :class:`BatchRobot`, sensor noise seeded by ``seed``.
    """
    if name not in GRIDS:
        raise BenchError(f"no tunable controller {name!r}; expected one of {', '.join(TUNED)}")
    (n1, g1), (n2, g2) = GRIDS[name]
    profile = planner_profile(seed, seconds, params)
    grid = [(a, b) for a in g1 for b in g2]
    terrains = [t for t in TERRAINS for _ in grid]
    batch = BatchRobot(len(terrains), terrains)
    meas, _ = batch.reset(seed=seed)
    col1 = np.array([a for a, _ in grid] * len(TERRAINS))[:, None]
    col2 = np.array([b for _, b in grid] * len(TERRAINS))[:, None]
    ctrl = make_controller(name, {n1: col1, n2: col2}, params, (len(terrains), N_WHEELS))
    track = params.vehicle.track_m
    n = len(profile.v_mps)
    sq = np.zeros(len(terrains))
    bar = Progress(f"tuning {name}", n, enabled=progress)
    with np.errstate(over="ignore", invalid="ignore"):
        # An unstable gain pair may overflow; it scores inf (non-finite RMSE) and is never picked.
        for k in range(n):
            v_d = wheel_references(float(profile.v_mps[k]), float(profile.omega_radps[k]), track)
            u = ctrl.step(meas, v_d[None, :])
            meas, _ = batch.step(u)
            rim = batch.rim_speeds()
            left = rim[:, list(LEFT_WHEELS)].mean(axis=1) - v_d[0]
            right = rim[:, list(RIGHT_WHEELS)].mean(axis=1) - v_d[1]
            sq += 0.5 * (left**2 + right**2)
            if k % 100 == 0 or k == n - 1:
                bar.update(k + 1)
    bar.close()
    rmse = np.sqrt(sq / n)
    per_terrain = rmse.reshape(len(TERRAINS), len(grid))
    score = np.where(np.isfinite(per_terrain).all(axis=0), per_terrain.mean(axis=0), np.inf)
    best = int(np.argmin(score))
    return {
        n1: grid[best][0],
        n2: grid[best][1],
        "criterion": "side RMSE averaged over asphalt and soft soil on the tuning profile",
        "tuning_profile": profile.name,
        "tuning_seconds": seconds,
        f"grid_{n1}": list(g1),
        f"grid_{n2}": list(g2),
        "best_side_rmse_mps": float(score[best]),
        # Rows follow the first gain, columns the second: shows whether the optimum is inside the grid.
        "side_rmse_grid_mps": score.reshape(len(g1), len(g2)).tolist(),
        "side_rmse_by_terrain": {t: float(per_terrain[j, best]) for j, t in enumerate(TERRAINS)},
    }


# -- the bench -------------------------------------------------------------------------------------


def bench_rac(
    terrain: str,
    params: Params,
    maps: Sequence[FeedforwardMap],
    seed: int = EVAL_SEED,
    tune_seconds: float = 90.0,
    profile_seconds: float = 90.0,
    gains: dict[str, dict[str, float]] | None = None,
    plots: Path | None = None,
    progress: bool = True,
    tune_seed: int = TUNE_SEED,
    repeats: int = REPEATS,
) -> dict[str, Any]:
    """Table 13 on ``terrain`` for :data:`CONTROLLERS`; tunes what ``gains`` does not give."""
    if terrain not in TERRAINS:
        raise BenchError(f"unknown terrain {terrain!r}; expected one of {', '.join(TERRAINS)}")
    if repeats < 1:
        raise BenchError(f"need at least one repeat, got {repeats}")
    tuning: dict[str, dict[str, Any]] = {}
    given = dict(gains or {})
    for name in TUNED:
        if name in given:
            tuning[name] = {**given[name], "criterion": "given"}
        else:
            log.info(
                "tuning %s: 63 gain pairs x 2 terrains, %.0f s profile (seed %d)",
                name,
                tune_seconds,
                tune_seed,
            )
            tuning[name] = tune(name, params, tune_seconds, seed=tune_seed, progress=progress)
    used = {name: {k: float(tuning[name][k]) for k, _ in GRIDS[name]} for name in TUNED}
    step = step_profile(params)
    assert step.step_start_s is not None  # step_profile always sets it
    prof = planner_profile(seed, profile_seconds, params) if profile_seconds > 0 else None
    track = params.vehicle.track_m
    result: dict[str, Any] = {
        "terrain": terrain,
        "seed": seed,
        "step_seeds": list(range(seed, seed + repeats)),
        "step": {
            "target_mps": float(step.v_mps[-1]),
            "ramp_mps2": params.planner.a_v_max_mps2,
            "start_s": step.step_start_s,
            "seconds": len(step.v_mps) / params.rac.rate_hz,
            "settle_band": SETTLE_BAND,
            "settle_band_wide": SETTLE_BAND_WIDE,
            "steady_state_tail_s": TAIL_S,
        },
        "profile": None if prof is None else {"name": prof.name, "seconds": profile_seconds},
        "tuning": tuning,
        "gains": used,
        "controllers": {},
        "paper": {k: dict(zip(METRICS, v, strict=True)) for k, v in PAPER_TABLE13[terrain].items()},
    }
    steps: dict[str, Run] = {}
    seeds = list(range(seed, seed + repeats))
    for i, name in enumerate(CONTROLLERS):
        log.info("running %s on %s (%d/%d), seeds %s", name, terrain, i + 1, len(CONTROLLERS), seeds)
        per_seed = []
        for s in seeds:
            r_step = run_named(name, terrain, step, params, maps, used, s)
            per_seed.append(
                {
                    **run_step_metrics(r_step, step.step_start_s),
                    "max_abs_command": float(np.max(np.abs(r_step.u))),
                    "breakaway_overrun_mps": breakaway_overrun(r_step, step.step_start_s),
                }
            )
            steps.setdefault(name, r_step)  # the plot shows the first seed
        mean, std = aggregate(per_seed)
        entry: dict[str, Any] = {
            "label": LABELS[name],
            "step": mean,
            "step_std": std,
            "step_per_seed": per_seed,
        }
        if prof is not None:
            m = profile_metrics(run_named(name, terrain, prof, params, maps, used, seed), track)
            entry["profile"] = {k: m[k] for k in ("side_rmse_mps", "steady_state_error_mps", "overshoot_mps")}
        result["controllers"][name] = entry
    if plots is not None:
        result["plots"] = [str(plot_steps(steps, terrain, step.step_start_s, Path(plots)))]
    return result


def plot_steps(runs: dict[str, Run], terrain: str, start_s: float, out: Path) -> Path:
    """The step responses of every controller (Agg backend), with the 2 % band, as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(2, 1, figsize=(10, 8), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    first = next(iter(runs.values()))
    ref = first.wheel_ref.mean(axis=1)
    final = float(ref[-1])
    t = first.t_s - start_s
    axes[0].plot(t, ref, "k--", lw=1.2, label="reference")
    axes[0].axhspan(final * (1 - SETTLE_BAND), final * (1 + SETTLE_BAND), color="0.85", label="2 % band")
    for name, r in runs.items():
        y = r.rim.mean(axis=1)
        axes[0].plot(r.t_s - start_s, y, lw=1.0, label=name)
        axes[1].plot(r.t_s - start_s, y - r.wheel_ref.mean(axis=1), lw=0.9, label=name)
    axes[0].set_ylabel("mean wheel speed (m/s)")
    axes[1].set_ylabel("error (m/s)")
    axes[1].set_ylim(-0.06, 0.06)
    axes[1].set_xlabel("t from step start (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(loc="lower right", fontsize=8)
    axes[0].set_title(f"Wheel-speed step (0 -> {final:.2f} m/s, ramped) on {terrain}: table 13 controllers")
    fig.tight_layout()
    path = out / f"rac_step_{terrain}.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def table13_rows(result: dict[str, Any]) -> list[list[Any]]:
    """Rows for the readable table: ours beside the paper's where the paper has the controller."""
    rows: list[list[Any]] = []
    paper = result["paper"]

    def cell(v: float | None) -> Any:
        return "never" if v is None else v

    for name, entry in result["controllers"].items():
        s, sd = entry["step"], entry["step_std"]
        p = paper.get(name)
        row: list[Any] = [name]
        for key in METRICS:
            ours = (
                cell(s[key])
                if s[key] is None or len(result["step_seeds"]) == 1
                else f"{s[key]:.4g} ± {sd[key]:.2g}"
            )
            row += [ours, "" if p is None else p[key]]
        if "profile" in entry:
            row.append(entry["profile"]["side_rmse_mps"])
        rows.append(row)
    return rows


TABLE13_HEADERS = [
    "controller",
    "peak time s",
    "paper",
    "max overshoot m/s",
    "paper",
    "settling (2 %) s",
    "paper",
    "steady-state err m/s",
    "paper",
]


def table13_text(
    result: dict[str, Any], markdown_table: Callable[[Sequence[str], Sequence[Sequence[Any]]], str]
) -> str:
    """The readable output of ``goalreach bench rac``."""
    headers = list(TABLE13_HEADERS)
    if result["profile"] is not None:
        headers.append("profile side RMSE m/s")
    lines = [markdown_table(headers, table13_rows(result)), ""]
    g = result["gains"]
    lines.append(
        f"terrain {result['terrain']}; PI Kp {g['pi']['kp']}, Ki {g['pi']['ki']}; "
        f"backstepping k_p {g['bs_apft']['kp']}, gamma {g['bs_apft']['gamma']}; "
        f"model-based k {g['mb_rtovc']['k']}, tau_q {g['mb_rtovc']['tau_q_s']} s"
    )
    seeds = result["step_seeds"]
    lines.append(
        f"step metrics: mean ± std over seeds {seeds[0]}-{seeds[-1]}; profile: seed {result['seed']}"
    )
    lines.append(
        "paper columns: table 13 (field trials; DNN-based RAC = ff_fb, backstepping RAC = bs_apft, "
        "model-based RAC = mb_rtovc)"
    )
    if "plots" in result:
        lines.append("plot: " + ", ".join(result["plots"]))
    return "\n".join(lines)


__all__ = [
    "CONTROLLERS",
    "PAPER_TABLE13",
    "bench_rac",
    "make_controller",
    "run_named",
    "settling_time",
    "step_response_metrics",
    "tune",
]
