"""Offline tabular Q-learning of the planner (paper section 2, eqs. 10-12, table 2).

:func:`train` runs many episodes at once in numpy (:class:`~services.planner.env.BatchEnv`): each step picks
epsilon-greedy actions for every environment, steps them all, and applies the TD update of eq. 10-11

    Q(s_t, a_t) <- Q(s_t, a_t) + alpha (r_t + gamma max_a' Q(s_{t+1}, a') - Q(s_t, a_t))

with ``max_a' Q(s_{t+1}, a') = 0`` when s_{t+1} is terminal (reached, workspace failure or timeout): the
target is built from the true terminal state before the environment is reset, never from the next
episode's start.

Duplicate updates. When several environments update the same (s, a) in one vectorized step, the update
is :func:`batched_q_update`: the n targets are averaged and applied as n sequential updates toward that mean,
Q <- Q + (1 - (1 - alpha)^n) (mean target - Q). It equals n plain updates when the targets agree, it is
independent of the environments' order, and it gives a crowded (s, a) as much weight as n separate visits
(plain fancy-index assignment would keep one of the n updates, np.add.at would overshoot by summing them).

Exploration: epsilon decays exponentially over the episode index from eps0 to eps_final (eq. 12); argmax ties
are broken at random with the seeded generator (a zero-initialized table would otherwise always pick action
0). :func:`train_plain` is the same algorithm written as a plain per-step, per-environment Python loop; it is
the benchmark baseline for the vectorized trainer.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from services.planner.env import (
    ALL_TERMS,
    REACHED,
    RUNNING,
    BatchEnv,
    PlannerError,
    Variant,
    ZeroLock,
    admissible_actions,
    apply_policy_side,
    make_actions,
    make_bins,
    training_starts,
    variant,
)
from shared.params import Params

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
Progress = Callable[[int, int, float], None]


def epsilon_schedule(episodes: int, eps0: float, eps_final: float) -> FloatArray:
    """epsilon_k = eps0 (eps_final / eps0)^(k / (K - 1)) for episodes k = 0 .. K - 1."""
    if episodes == 1:
        return np.array([eps0])
    k = np.arange(episodes) / (episodes - 1)
    if eps0 == 0.0:
        return np.zeros(episodes)
    return np.asarray(eps0 * (eps_final / eps0) ** k, dtype=np.float64)


def greedy_actions(
    q: FloatArray, s: IntArray, rng: np.random.Generator | None, mask: BoolArray | None = None
) -> IntArray:
    """argmax_a Q(s, a) per row, ties broken uniformly at random (or by the lowest index when rng is None).

    With ``mask`` (the governors' admissible actions), the argmax runs over the admissible actions only.
    """
    rows = q[s]
    if mask is not None:
        rows = np.where(mask, rows, -np.inf)
    if rng is None:
        return np.asarray(rows.argmax(axis=1), dtype=np.int64)
    best = rows.max(axis=1, keepdims=True)
    # Among the tied maxima, pick the one with the largest random key: a uniform choice among the ties.
    keys = rng.random(rows.shape) * (rows == best)
    return np.asarray(keys.argmax(axis=1), dtype=np.int64)


def batched_q_update(q: FloatArray, s: IntArray, a: IntArray, target: FloatArray, alpha: float) -> None:
    """Apply the TD updates of one vectorized step in place (duplicate semantics: see the module doc)."""
    n_actions = q.shape[1]
    flat = s * n_actions + a
    keys, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    mean = np.bincount(inverse, weights=target, minlength=len(keys)) / counts
    qf = q.reshape(-1)
    step = 1.0 - (1.0 - alpha) ** counts
    qf[keys] += step * (mean - qf[keys])


def td_targets(
    q: FloatArray,
    reward: FloatArray,
    next_state: IntArray,
    terminal: npt.NDArray[np.bool_],
    gamma: float,
    next_mask: BoolArray | None = None,
) -> FloatArray:
    """r_t + gamma max_a' Q(s_{t+1}, a'), with no bootstrap from a terminal s_{t+1} (eq. 11).

    With ``next_mask`` the max runs over the actions admissible in s_{t+1} (the governors' constraint).
    """
    rows = q[next_state]
    if next_mask is not None:
        rows = np.where(next_mask, rows, -np.inf)
    return np.asarray(reward + gamma * np.where(terminal, 0.0, rows.max(axis=1)), dtype=np.float64)


def random_admissible(rng: np.random.Generator, mask: BoolArray) -> IntArray:
    """A uniformly random admissible action per row (exploration under the governors)."""
    return np.asarray((rng.random(mask.shape) * mask).argmax(axis=1), dtype=np.int64)


@dataclass
class TrainResult:
    """A trained table and its learning curve (per episode, in episode order)."""

    q: FloatArray
    returns: FloatArray
    outcomes: npt.NDArray[np.int8]
    steps: IntArray
    wall_s: float
    env_steps: int
    variant: str
    seed: int
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def episodes(self) -> int:
        return len(self.returns)

    @property
    def episodes_per_s(self) -> float:
        return self.episodes / self.wall_s if self.wall_s > 0 else math.inf

    def success_rate(self, last: int | None = None) -> float:
        out = self.outcomes if last is None else self.outcomes[-last:]
        return float(np.mean(out == REACHED)) if len(out) else 0.0


def train(
    params: Params,
    episodes: int | None = None,
    seed: int = 0,
    *,
    n_envs: int = 1024,
    variant_name: str = "Full",
    progress: Progress | None = None,
    progress_every_s: float = 2.0,
) -> TrainResult:
    """Vectorized epsilon-greedy Q-learning over ``episodes`` episodes, ``n_envs`` of them at a time."""
    p = params.planner
    episodes = p.episodes if episodes is None else episodes
    if episodes <= 0 or n_envs <= 0:
        raise PlannerError("episodes and n_envs must be positive")
    var: Variant = variant(variant_name)
    rng = np.random.default_rng(seed)
    env = BatchEnv(params, var.training_side(p), var.terms)
    q = np.zeros((env.bins.n_states, env.actions.n))
    eps = epsilon_schedule(episodes, p.eps0, p.eps_final)
    returns = np.zeros(episodes)
    outcomes = np.zeros(episodes, dtype=np.int8)
    steps = np.zeros(episodes, dtype=np.int64)

    n = min(n_envs, episodes)
    s = env.reset(training_starts(rng, n, p))
    episode = np.arange(n)
    next_episode = n
    ret = np.zeros(n)
    done_count = 0
    env_steps = 0
    started = time.perf_counter()
    last_report = started
    n_actions = env.actions.n
    while len(episode):
        explore = rng.random(len(episode)) < eps[episode]
        mask = admissible_actions(env.d, env.e, env.v, env.w, p, env.side)
        a = greedy_actions(q, s, rng, mask)
        if mask is None:
            a = np.where(explore, rng.integers(0, n_actions, len(episode)), a)
        else:
            a = np.where(explore, random_admissible(rng, mask), a)
        out = env.step(a)
        terminal = out.outcome != RUNNING
        next_mask = admissible_actions(env.d, env.e, env.v, env.w, p, env.side)
        target = td_targets(q, out.reward, out.state, terminal, p.gamma, next_mask)
        batched_q_update(q, s, a, target, p.alpha)
        ret += out.reward
        env_steps += len(episode)
        s = out.state
        if terminal.any():
            idx = np.flatnonzero(terminal)
            finished = episode[idx]
            returns[finished] = ret[idx]
            outcomes[finished] = out.outcome[idx]
            steps[finished] = env.t[idx]
            done_count += len(idx)
            n_new = min(len(idx), episodes - next_episode)
            if n_new:
                restart = idx[:n_new]
                s[restart] = env.reset(training_starts(rng, n_new, p), restart)
                episode[restart] = np.arange(next_episode, next_episode + n_new)
                ret[restart] = 0.0
                next_episode += n_new
            if n_new < len(idx):
                keep = np.ones(len(episode), dtype=bool)
                keep[idx[n_new:]] = False
                env.keep(keep)
                s, episode, ret = s[keep], episode[keep], ret[keep]
        now = time.perf_counter()
        if progress is not None and now - last_report >= progress_every_s:
            progress(done_count, episodes, now - started)
            last_report = now
    wall = time.perf_counter() - started
    if progress is not None:
        progress(done_count, episodes, wall)
    return TrainResult(q, returns, outcomes, steps, wall, env_steps, var.name, seed)


# --- the plain per-step baseline ------------------------------------------------------------------


def train_plain(
    params: Params,
    episodes: int,
    seed: int = 0,
    *,
    variant_name: str = "Full",
    time_budget_s: float | None = None,
) -> TrainResult:
    """The same algorithm as :func:`train`, one environment and one step at a time in plain Python.

    It draws its episodes from the same distributions and uses the same update rule (with n = 1 the
    batched rule is the textbook update), but scalar ``math`` instead of arrays. It is the speed baseline;
    with ``time_budget_s`` it stops early and reports the episodes it finished.
    """
    p = params.planner
    k = params.reward
    var = variant(variant_name)
    terms = var.terms
    side = var.training_side(p)
    bins = make_bins(p)
    actions = make_actions(p)
    d_edges = [float(x) for x in bins.d_edges]
    e_edges = [float(x) for x in bins.e_edges]
    v_edges = [float(x) for x in bins.v_edges]
    w_edges = [float(x) for x in bins.w_edges]
    _, n_e, n_v, n_w = bins.shape
    a_v_levels = [float(x) for x in actions.a_v]
    a_w_levels = [float(x) for x in actions.a_w]
    n_aw = len(a_w_levels)
    n_actions = actions.n
    q = [[0.0] * n_actions for _ in range(bins.n_states)]
    rng = np.random.default_rng(seed)
    eps = epsilon_schedule(episodes, p.eps0, p.eps_final)
    dt = p.dt_s
    timeout_steps = round(p.episode_timeout_s / dt)
    two_pi = 2.0 * math.pi
    on = {name: name in terms for name in ALL_TERMS}
    use_rest = on["rest"] and k.k_rest != 0.0
    lock_on = side.zero_lock.value != "off"

    def wrap(a: float) -> float:
        r = (a + math.pi) % two_pi - math.pi
        return -math.pi if r >= math.pi else r

    def bin_of(edges: list[float], value: float) -> int:
        i = 0
        for edge in edges:
            if value >= edge:
                i += 1
            else:
                break
        return i

    def state(d: float, e: float, v: float, w: float) -> int:
        return ((bin_of(d_edges, d) * n_e + bin_of(e_edges, e)) * n_v + bin_of(v_edges, v)) * n_w + bin_of(
            w_edges, w
        )

    governed = side.stop_governor or side.turn_governor
    governors_only = replace(side, hysteresis=False, zero_lock=ZeroLock.OFF)

    def admissible(d: float, e: float, v: float, w: float) -> list[bool] | None:
        if not governed:
            return None
        mask = admissible_actions(np.array([d]), np.array([e]), np.array([v]), np.array([w]), p, side)
        return None if mask is None else [bool(x) for x in mask[0]]

    returns: list[float] = []
    outcomes: list[int] = []
    steps_list: list[int] = []
    env_steps = 0
    started = time.perf_counter()
    for ep in range(episodes):
        if time_budget_s is not None and time.perf_counter() - started > time_budget_s:
            break
        st = training_starts(rng, 1, p)
        x, y, th, v, w = float(st.x[0]), float(st.y[0]), float(st.theta[0]), float(st.v[0]), float(st.w[0])
        gx, gy = float(st.gx[0]), float(st.gy[0])
        d = math.hypot(gx - x, gy - y)
        e = wrap(math.atan2(gy - y, gx - x) - th)
        s0 = (e > 0) - (e < 0)
        s = state(d, e, v, w)
        ok = admissible(d, e, v, w)
        total = 0.0
        t = 0
        outcome = RUNNING
        while outcome == RUNNING:
            row = q[s]
            allowed = range(n_actions) if ok is None else [i for i in range(n_actions) if ok[i]]
            if rng.random() < eps[ep]:
                a = (
                    int(rng.integers(0, n_actions))
                    if ok is None
                    else allowed[int(rng.integers(0, len(allowed)))]
                )
            else:
                best = max(row[i] for i in allowed)
                ties = [i for i in allowed if row[i] == best]
                a = ties[int(rng.integers(0, len(ties)))] if len(ties) > 1 else ties[0]
            a_v = a_v_levels[a // n_aw]
            a_w = a_w_levels[a % n_aw]
            if side.hysteresis and abs(e) < p.e_db_rad and abs(w) < p.omega_db_radps:
                a_w = 0.0
            if governed:
                # the same enforcement as the vectorized environment (the exact line-hold braking)
                enforced = apply_policy_side(
                    np.array([a_w]), np.array([d]), np.array([e]), np.array([w]), p, governors_only,
                    a_v=np.array([a_v]), v=np.array([v]),
                )  # fmt: skip
                a_v, a_w = float(enforced.a_v[0]), float(enforced.a_w[0])
            if lock_on and abs(e) <= p.e_lock_rad and d <= p.d_lock_m:
                a_w = -min(max(w / dt, p.a_omega_min_radps2), p.a_omega_max_radps2)
            v1 = min(max(v + a_v * dt, p.v_min_mps), p.v_max_mps)
            w1 = min(max(w + a_w * dt, p.omega_min_radps), p.omega_max_radps)
            x1 = x + v1 * math.cos(th) * dt
            y1 = y + v1 * math.sin(th) * dt
            th1 = wrap(th + w1 * dt)
            d1 = math.hypot(gx - x1, gy - y1)
            e1 = wrap(math.atan2(gy - y1, gx - x1) - th1)
            t += 1
            reached = d1 <= p.goal_tol_m
            failed = not reached and (abs(x1) > p.workspace_bound_m or abs(y1) > p.workspace_bound_m)
            timed_out = not reached and not failed and t >= timeout_steps
            r = _plain_reward(p, k, on, d, e, w, d1, e1, v1, w1, a_v, a_w, s0, timed_out, reached)
            if use_rest and reached:
                r -= k.k_rest * _plain_rest_distance(p, x1, y1, th1, v1, w1, gx, gy)
            s1 = state(d1, e1, v1, w1)
            if reached:
                outcome = REACHED
            elif failed or timed_out:
                outcome = 2 if failed else 3
            ok1 = admissible(d1, e1, v1, w1)
            if outcome != RUNNING:
                target = r
            elif ok1 is None:
                target = r + p.gamma * max(q[s1])
            else:
                target = r + p.gamma * max(q[s1][i] for i in range(n_actions) if ok1[i])
            row[a] += p.alpha * (target - row[a])
            total += r
            x, y, th, v, w, d, e, s, ok = x1, y1, th1, v1, w1, d1, e1, s1, ok1
        env_steps += t
        returns.append(total)
        outcomes.append(outcome)
        steps_list.append(t)
    wall = time.perf_counter() - started
    return TrainResult(
        np.array(q),
        np.array(returns),
        np.array(outcomes, dtype=np.int8),
        np.array(steps_list, dtype=np.int64),
        wall,
        env_steps,
        var.name,
        seed,
    )


def _plain_reward(
    p: Any,
    k: Any,
    on: dict[str, bool],
    d: float,
    e: float,
    w: float,
    d1: float,
    e1: float,
    v1: float,
    w1: float,
    a_v: float,
    a_w: float,
    s0: int,
    timed_out: bool,
    reached: bool,
) -> float:
    """The reward of one transition term by term in scalar arithmetic (the terms of env.reward_terms)."""
    r = 0.0
    ae, ae1 = abs(e), abs(e1)
    align = 0.5 * (1.0 + math.cos(ae1))
    if on["step"]:
        r -= k.k_step
    if on["progress"]:
        r += k.k_d * (d - d1)
    if on["timeout"] and timed_out:
        r -= k.k_timeout * d1
    if on["theta"]:
        r += k.k_theta * (ae - ae1)
    if on["omega"]:
        r -= k.k_omega * align * w1 * w1
    if on["v_par"]:
        c = max(0.0, math.cos(e1))
        r += k.k_v * v1 * c * c
    if on["v_perp"]:
        sn = math.sin(e1)
        r -= k.k_lat * v1 * v1 * sn * sn
    if on["accel"]:
        r -= k.k_av * a_v * a_v + k.k_aomega * (0.5 + 0.5 * align) * a_w * a_w
    if on["hyst"] and ae1 < p.e_db_rad:
        spin = max(0.0, abs(w1) - p.omega_db_radps)
        r -= p.k_ws * spin * spin
    if on["goal"] and d1 <= p.goal_tol_m:
        r += k.k_d * d
    if on["flip"] and w * w1 < 0.0 and ae1 < p.e_db_rad:
        r -= k.k_omega_flip
    if on["inc"]:
        r -= k.k_head_inc * max(0.0, ae1 - ae)
    if on["stall"] and abs(ae1 - ae) < k.de_head_rad and ae1 > 0.0:
        r -= k.k_head_stall * ae1
    if on["stop"]:
        excess = max(0.0, w1 * w1 / (2.0 * p.a_omega_brake_radps2) - (ae1 + k.e_pad_rad))
        r -= k.k_omega_stop * excess * excess
    if on["sign"]:
        wrong = max(0.0, -s0 * w1 - p.omega_db_radps)
        r -= k.k_omega_sign * wrong * wrong
    return r


def _plain_rest_distance(
    p: Any, x: float, y: float, th: float, v: float, w: float, gx: float, gy: float
) -> float:
    dv = -p.a_v_min_mps2 * p.dt_s
    dw = p.a_omega_max_radps2 * p.dt_s
    while v != 0.0 or w != 0.0:
        v = math.copysign(max(abs(v) - dv, 0.0), v)
        w = w - min(max(w, -dw), dw)
        x += v * math.cos(th) * p.dt_s
        y += v * math.sin(th) * p.dt_s
        th += w * p.dt_s
    return math.hypot(gx - x, gy - y)
