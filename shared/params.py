"""The paper's parameter tables as typed defaults, grouped by layer (BRIEF section 6).

The defaults below are the paper's values; ``shared/profiles/paper.toml`` writes the same values out and a
test checks that the two agree. A profile file overrides any subset; an improvement of ours is a separate
named profile, measured side by side with ``paper``. Values the paper does not give are marked
*decision* and explained in the README.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

PROFILE_DIR = Path(__file__).resolve().parent / "profiles"


class ParamsError(ValueError):
    """A profile that cannot be found, parsed or validated."""


class _Group(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class PlannerParams(_Group):
    """Table 3: constraints and parameters of the Q-learning planner."""

    dt_s: float = Field(0.05, gt=0)
    episodes: int = Field(30000, gt=0)
    eval_episodes: int = Field(1000, gt=0)
    goal_tol_m: float = Field(0.10, gt=0)
    start_min_dist_m: float = Field(0.20, ge=0)
    workspace_bound_m: float = Field(25.0, gt=0, description="workspace is [-b, b] x [-b, b]")
    grid_res_m: float = Field(1.0, gt=0)
    n_theta: int = Field(24, gt=0)
    n_v: int = Field(4, gt=0)
    n_omega: int = Field(5, gt=0)
    v_min_mps: float = 0.0
    v_max_mps: float = 0.25
    omega_min_radps: float = -0.15
    omega_max_radps: float = 0.15
    a_v_min_mps2: float = -0.10
    a_v_max_mps2: float = 0.10
    a_omega_min_radps2: float = -0.02
    a_omega_max_radps2: float = 0.02
    da_v_mps2: float = Field(0.10, gt=0)
    da_omega_radps2: float = Field(0.02, gt=0)
    e_db_rad: float = 0.01
    omega_db_radps: float = 0.001
    k_ws: float = 1.2
    e_lock_rad: float = 0.03
    d_lock_m: float = 0.30
    alpha: float = Field(0.10, gt=0, le=1)
    gamma: float = Field(0.95, gt=0, lt=1)
    eps0: float = Field(1.0, ge=0, le=1)
    eps_final: float = Field(1.0e-3, ge=0, le=1)
    # --- decisions (the paper is silent; reasons in services/planner/README.md) ---
    # Distance bins: the paper gives a 1.0 m grid and +/-25 m bounds but no N_d. Bins are d_fine_res_m wide
    # below d_fine_m (the robot must judge its stopping distance there), then grid_res_m wide up to d_max_m;
    # farther distances share the last bin.
    d_fine_m: float = Field(1.0, gt=0)
    d_fine_res_m: float = Field(0.1, gt=0)
    d_max_m: float = Field(20.0, gt=0)
    # Heading, speed and angular-speed bins: the interior edges of the positive half (mirrored about 0; for
    # an even count 0 itself is an edge) for e and omega, all interior edges for v. Empty = uniform bins over
    # the range. The counts stay the paper's n_theta, N_v, N_omega. Heading bins grow geometrically from
    # 0.02 rad to pi (12 per side) so that the robot can aim within a few centimetres at several metres;
    # omega bins are [-0.15, -0.08, -0.02, 0.02, 0.08, 0.15] rad/s.
    e_edges_rad: tuple[float, ...] = (
        0.02, 0.0317, 0.0502, 0.0796, 0.126, 0.2, 0.317, 0.502, 0.796, 1.26, 1.99,
    )  # fmt: skip
    v_edges_mps: tuple[float, ...] = ()
    omega_edges_radps: tuple[float, ...] = (0.02, 0.08)
    # The paper names a timeout but not its length.
    episode_timeout_s: float = Field(150.0, gt=0)
    # The angular braking bound a_omega^B of the predictive stopping term (the angular-acceleration limit).
    a_omega_brake_radps2: float = Field(0.02, gt=0)
    # Training starts: goal distance log-uniform in [start_min_dist_m, train_d_max_m].
    train_d_max_m: float = Field(20.0, gt=0)
    # Share of training episodes that start at rest (the others start at random reachable v and omega).
    train_rest_fraction: float = Field(1.0, ge=0, le=1)
    # Goals lie at least this far inside the workspace bounds (training and evaluation).
    goal_margin_m: float = Field(1.0, ge=0)
    # Evaluation goal set: distance uniform in [eval_d_min_m, eval_d_max_m], start at rest.
    eval_d_min_m: float = Field(2.0, gt=0)
    eval_d_max_m: float = Field(12.0, gt=0)
    # Radius of the near-goal window of the oscillation index.
    near_goal_m: float = Field(1.0, gt=0)
    # --- ours (off in the paper profile): policy-side governors, like hysteresis and zero-lock ---
    # Stopping governor: while the heading line passes within goalTol of the goal, only linear accelerations
    # whose predicted rest point (braking at a_v_min from v_{t+1}) stays stop_margin_m short of the goal's
    # foot along the heading are admissible.
    stop_governor: bool = False
    stop_margin_m: float = Field(0.0, ge=0)
    # Turn governor: omega_{t+1} turns toward the goal no faster than it can still be braked to zero with
    # turn_pad_rad of heading error left (the paper's stopping angle r_stop as a constraint), and never turns
    # away from the goal.
    turn_governor: bool = False
    turn_pad_rad: float = Field(0.0, ge=0)
    # Final approach (0 = none): the disk of approach_radius_m around the goal is entered on a straight line
    # only. The stopping governor keeps the rest point outside it while the heading line misses the goal by
    # more than approach_lateral_m; inside it, while the line passes within approach_lateral_m, the turn
    # governor holds the line (omega brakes to zero): zero-lock stated as a lateral miss, which stays
    # constant along a straight line, instead of as a heading error, which grows on it.
    approach_radius_m: float = Field(0.0, ge=0)
    approach_lateral_m: float = Field(0.0, ge=0)
    # Smallest turn rate the drives realize (0 = none): below it a robot "turning" in place does not move
    # (the feedforward tapers into the valve deadband under the standstill speed, 2 v_s / B = 0.011 rad/s,
    # measured in services/planner/README.md "Governors"). The stopping governor's idle rule counts
    # v = 0, |omega| <= omega_move_radps as at rest, and holding or lowering such a turn as idling.
    omega_move_radps: float = Field(0.0, ge=0)


class RewardWeights(_Group):
    """Section 4: weights and thresholds of the task and shaping reward terms."""

    k_d: float = 5.0
    k_theta: float = 6.0
    k_v: float = 0.08
    k_lat: float = 0.9
    k_omega: float = 0.28
    k_av: float = 0.10
    k_aomega: float = 0.10
    k_step: float = 0.04
    k_timeout: float = 3.0
    k_omega_flip: float = 0.85
    k_head_inc: float = 0.25
    k_head_stall: float = 0.03
    de_head_rad: float = 0.02
    k_omega_stop: float = 1.5
    e_pad_rad: float = 0.01
    k_omega_sign: float = 0.8
    # decision (ours, 0 = the paper's reward): -k_rest * distance from the goal where the robot comes to rest,
    # on the step that reaches the goal.
    k_rest: float = Field(0.0, ge=0)


class DnnParams(_Group):
    """Table 4: feedforward network and its SCG training (MATLAB ``trainscg`` semantics)."""

    hidden_sizes: tuple[int, ...] = (320, 210, 105)
    train_ratio: float = Field(0.34, gt=0, lt=1)
    val_ratio: float = Field(0.33, gt=0, lt=1)
    test_ratio: float = Field(0.33, gt=0, lt=1)
    goal: float = Field(1.0e-6, ge=0)
    min_grad: float = Field(1.0e-10, ge=0)
    max_epochs: int = Field(500, gt=0)
    # trainscg defaults the paper keeps (REFERENCES section 1)
    max_fail: int = Field(6, gt=0)
    sigma: float = Field(5.0e-5, gt=0)
    lambda_: float = Field(5.0e-7, gt=0)

    @model_validator(mode="after")
    def _ratios(self) -> DnnParams:
        if abs(self.train_ratio + self.val_ratio + self.test_ratio - 1.0) > 1e-9:
            raise ValueError("train, validation and test ratios must sum to 1")
        return self


class RacParams(_Group):
    """Section 4: gains of the robust adaptive feedback law."""

    epsilon: float = Field(1.0, gt=0)
    gamma: float = Field(0.01, gt=0)
    delta: float = Field(0.2, gt=0)
    # decision: the paper only requires chi_hat(0) > 0.
    chi_hat0: float = Field(1.0, gt=0)
    rate_hz: float = Field(100.0, gt=0)
    # decision: the paper low-pass filters the hydraulic-motor speed measurements (section 4.1) but gives
    # no time constant; the feedback uses the filtered wheel speed, first order, this time constant.
    speed_filter_tau_s: float = Field(0.05, ge=0)
    # decision: the barrier log^2(O/(O-E)) is evaluated with E/O capped at this ratio; at or above it the
    # term is saturated (about 47.7 at 0.999) and flagged, so E >= O never gives NaN or inf.
    barrier_ratio_max: float = Field(0.999, gt=0, lt=1)


class SupervisorParams(_Group):
    """Table 11: safety-supervisor parameters."""

    T_s: float = Field(0.05, gt=0)
    eps_s_m: float = Field(0.10, gt=0)
    rho_warn: float = Field(0.85, gt=0, lt=1)
    a_v_b_mps2: float = Field(0.10, gt=0)
    a_omega_b_radps2: float = Field(0.02, gt=0)
    dp_max_m: float = Field(0.10, gt=0)
    dtheta_max_rad: float = Field(0.10, gt=0)
    T_lost_s: float = Field(0.50, gt=0)
    d_s_m: float = Field(0.10, gt=0)
    # decision: the paper gives no safety offset zeta; 2.0 m keeps the start of every segment of both
    # field sequences (safe-return leg included) below rho_warn.
    zeta_m: float = Field(2.0, gt=0)
    # decision: bound on the measured pose rate for the guard-band check eps_s > zeta_msr * T_s.
    zeta_msr_mps: float = Field(0.5, gt=0)
    # decision: Warning scales the reference linearly from 1 at rho_warn down to this at E = O - eps_s.
    warn_scale_min: float = Field(0.3, gt=0, le=1)
    # decision (issue 11): an announced localization correction (loop closure, relocalization, map merge)
    # up to these sizes re-plans without a brake; a larger one brakes (``correction_too_large``). 1 m is
    # ten times dp_max and several times the drift the field runs accumulate between loops (README "SLAM").
    correction_max_m: float = Field(1.0, gt=0)
    correction_max_rad: float = Field(0.2, gt=0)
    # decision (issue 12): the time budget of a goal, robot seconds: factor x (segment length / v_max +
    # a half turn at omega_max) + margin. Past it the goal ends in the mission's failure policy
    # (``goal_timeout``); the paper's planner needs well under 2x on the field sequences.
    goal_time_factor: float = Field(3.0, ge=1)
    goal_time_margin_s: float = Field(30.0, ge=0)
    # The safe return re-approaches the site this many times when the robot rests outside d_s (or its
    # budget runs out), then brakes and latches ``safe_return_failed``.
    safe_return_attempts: int = Field(3, ge=1, le=100)
    # decision (issue 11): a safe site with a parking heading is reached only when the pose's heading is
    # within this of it (the heading's d_s; the supervisor sends it to the planner with the site, as it sends
    # d_s, so the two judge "parked" alike). 0.05 rad (2.9 degrees): a tenth of the 30 degrees within which
    # the SLAM evaluation counts a revisit as a possible loop, 50 times the stand-in's heading noise, and
    # above the 0.0225 rad the planner's parking turn carries on while it brakes from its slowest rate
    # (services/planner/kinematics.py, PARK_OMEGA_MIN_RADPS).
    heading_tol_rad: float = Field(0.05, gt=0, le=math.pi)
    # decision (issue 14): the actuator applies a supervisor command for this many periods T_s of robot
    # time after its stamp; older, it brakes with the bounded deceleration (README "Fail safe"). One
    # missed frame is jitter, three are a supervisor that is gone. The bound also caps the pose-to-command
    # delay the links may add: from the robot's stamp to the actuator a frame crosses the compute links
    # six times (README "Impaired links"), so links slower than about 20 ms one way need a larger bound, at
    # the price of driving longer on an old command (at 1 m/s, 5 cm per period). Sized per deployment in a
    # profile, not in code.
    command_fresh_periods: int = Field(3, ge=1, le=20)


class CollectionParams(_Group):
    """Section 4.1: the data-collection envelope of the actuator dataset."""

    samples: int = Field(1_000_000, gt=0)
    v_max_mps: float = Field(0.35, gt=0)
    omega_max_radps: float = Field(0.15, gt=0)
    a_v_max_mps2: float = Field(0.10, gt=0)
    a_omega_max_radps2: float = Field(0.02, gt=0)
    asphalt_fraction: float = Field(0.5, ge=0, le=1)
    # decision: the paper low-pass filters every sensor-derived signal but gives no time constant.
    lowpass_tau_s: float = Field(0.05, gt=0)
    # decision: one robot's contiguous recording (the batch robot drives many at once), s.
    segment_s: float = Field(50.0, gt=0)
    # decision: below this filtered rim speed a wheel is at standstill inside the valve overlap, where
    # any command in the deadband gives v = 0; such samples say nothing about u = f(v) and are dropped.
    standstill_mps: float = Field(0.01, ge=0)
    # decision: a wheel that stood still less than this long ago (two drive lags) is still taking its
    # spool through the overlap; its pairs describe that transient, not the static map, and are dropped.
    settle_after_standstill_s: float = Field(0.5, ge=0)
    # decision: spike removal (Hampel identifier on the raw speed): window half-width and threshold in
    # robust standard deviations (1.4826 MAD).
    spike_half_window: int = Field(10, gt=0)
    spike_threshold: float = Field(8.0, gt=0)
    # decision: the command-to-speed alignment shift is searched in [0, this], s.
    max_align_s: float = Field(0.6, ge=0)
    # decision: gains of the per-wheel PI loop that realizes the body sweeps during collection
    # (command units per m/s, and per m).
    collect_kp: float = Field(0.5, ge=0)
    collect_ki: float = Field(2.0, ge=0)


class LocalizationParams(_Group):
    """The pose stand-in: SLAM-like error model (decisions) and the paper's first-order low-pass filter."""

    rate_hz: float = Field(20.0, gt=0)
    position_noise_m: float = Field(0.002, ge=0)
    heading_noise_rad: float = Field(0.001, ge=0)
    drift_mps: float = Field(0.0002, ge=0, description="random-walk drift speed of the SLAM frame")
    lowpass_tau_s: float = Field(0.05, gt=0)


class VehicleParams(_Group):
    """The controllers' nominal description of the machine (not from the paper: the robot's data sheet).

    The actuator converts body (v, omega) to side speeds with ``track_m`` (BRIEF section 6); the simulated
    robot's true kinematics add an ICR expansion the controllers do not know.
    """

    track_m: float = Field(1.80, gt=0)
    wheel_radius_m: float = Field(0.60, gt=0)


class Params(_Group):
    """Every parameter group; one instance is one profile."""

    name: str = "paper"
    vehicle: VehicleParams = VehicleParams()
    planner: PlannerParams = PlannerParams()
    reward: RewardWeights = RewardWeights()
    dnn: DnnParams = DnnParams()
    rac: RacParams = RacParams()
    supervisor: SupervisorParams = SupervisorParams()
    collection: CollectionParams = CollectionParams()
    localization: LocalizationParams = LocalizationParams()


def profile_path(profile: str) -> Path:
    """The file of a named profile, or ``profile`` itself when it is a path to a TOML file."""
    as_path = Path(profile)
    if as_path.suffix == ".toml":
        return as_path
    return PROFILE_DIR / f"{profile}.toml"


def load_params(profile: str = "paper") -> Params:
    """Load a profile (a name under ``shared/profiles`` or a TOML path) over the paper's defaults."""
    path = profile_path(profile)
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in PROFILE_DIR.glob("*.toml")))
        raise ParamsError(f"profile {profile!r} not found (known profiles: {known})")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ParamsError(f"profile {path}: {exc}") from exc
    data.setdefault("name", path.stem)
    try:
        return Params.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ()))
        raise ParamsError(f"profile {path}: {where}: {first.get('msg')}") from exc
