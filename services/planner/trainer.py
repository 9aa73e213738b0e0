"""Offline tabular Q-learning of the planner (paper section 2, eqs. 12-14, table 3).

:func:`train` runs many episodes at once in numpy (:class:`~services.planner.episodes.BatchEnv`): each step
picks epsilon-greedy actions (eq. 14) for every environment, steps them all, and applies the TD update of
eq. 12-13

    Q(s_t, a_t) <- Q(s_t, a_t) + alpha (r_t + gamma max_a' Q(s_{t+1}, a') - Q(s_t, a_t))

with ``max_a' Q(s_{t+1}, a') = 0`` when s_{t+1} is terminal (reached, workspace failure or timeout): the
target is built from the true terminal state before the environment is reset, never from the next
episode's start.

Duplicate updates. When several environments update the same (s, a) in one vectorized step, the update
is :func:`batched_q_update`: the n targets are averaged and applied as n sequential updates toward that mean,
Q <- Q + (1 - (1 - alpha)^n) (mean target - Q). It equals n plain updates when the targets agree, it is
independent of the environments' order, and it gives a crowded (s, a) as much weight as n separate visits
(plain fancy-index assignment would keep one of the n updates, np.add.at would overshoot by summing them).

Exploration: epsilon decays exponentially over the episode index from eps0 to eps_final (eq. 14); argmax ties
are broken at random with the seeded generator (a zero-initialized table would otherwise always pick action
0). Under the governors (ours) the choice, the exploration and the max of the target run over the
admissible actions only. :func:`train_plain` is the same algorithm as a plain per-step, per-environment
Python loop over the same transition (:func:`~services.planner.episodes.transition` on the SCALAR backend);
it is the benchmark baseline for the vectorized trainer.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from services.planner.episodes import REACHED, RUNNING, BatchEnv, EpisodeState, training_starts, transition
from services.planner.errors import PlannerError
from services.planner.features import make_actions, make_bins
from services.planner.governors import admissible, admissible_actions
from services.planner.ops import SCALAR, VECTOR
from services.planner.variants import Variant, variant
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
        adm = admissible(VECTOR, env.d, env.e, env.v, env.w, p, env.side)
        mask = None if adm is None else adm.mask
        a = greedy_actions(q, s, rng, mask)
        if mask is None:
            a = np.where(explore, rng.integers(0, n_actions, len(episode)), a)
        else:
            a = np.where(explore, random_admissible(rng, mask), a)
        out = env.step(a, adm)
        terminal = out.outcome != RUNNING
        next_mask = admissible_actions(VECTOR, env.d, env.e, env.v, env.w, p, env.side)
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

    It draws its episodes from the same distributions, steps them with the same
    :func:`~services.planner.episodes.transition` and chooses among the same admissible actions, on the
    SCALAR backend, with a Q-table of Python lists and the textbook update (the batched rule with n = 1).
    It is the speed baseline; with ``time_budget_s`` it stops early and reports the episodes it finished.
    """
    p = params.planner
    var = variant(variant_name)
    side = var.training_side(p)
    bins = make_bins(p)
    actions = make_actions(p)
    n_actions = actions.n
    every = list(range(n_actions))
    q = [[0.0] * n_actions for _ in range(bins.n_states)]
    rng = np.random.default_rng(seed)
    eps = epsilon_schedule(episodes, p.eps0, p.eps_final)

    def allowed(st: EpisodeState) -> list[int]:
        mask = admissible_actions(SCALAR, st.d, st.e, st.v, st.w, p, side)
        return every if mask is None else [i for i in every if mask[i]]

    returns: list[float] = []
    outcomes: list[int] = []
    steps_list: list[int] = []
    env_steps = 0
    started = time.perf_counter()
    for ep in range(episodes):
        if time_budget_s is not None and time.perf_counter() - started > time_budget_s:
            break
        start = training_starts(rng, 1, p)
        st = EpisodeState.start(
            SCALAR, *(float(getattr(start, f)[0]) for f in ("x", "y", "theta", "v", "w", "gx", "gy"))
        )
        s = bins.index(SCALAR, st.d, st.e, st.v, st.w)
        ok = allowed(st)
        total = 0.0
        outcome = RUNNING
        while outcome == RUNNING:
            row = q[s]
            if rng.random() < eps[ep]:
                a = ok[int(rng.integers(0, len(ok)))]
            else:
                best = max(row[i] for i in ok)
                ties = [i for i in ok if row[i] == best]
                a = ties[int(rng.integers(0, len(ties)))] if len(ties) > 1 else ties[0]
            a_v, a_w = actions.accelerations(SCALAR, a)
            tr = transition(SCALAR, st, a_v, a_w, params, side, var.terms)
            st = EpisodeState(tr.x, tr.y, tr.theta, tr.v, tr.w, st.gx, st.gy, tr.d, tr.e, st.s0, tr.t)
            s1 = bins.index(SCALAR, tr.d, tr.e, tr.v, tr.w)
            outcome = tr.outcome
            target = tr.reward
            if outcome == RUNNING:
                ok = allowed(st)
                target += p.gamma * max(q[s1][i] for i in ok)
            row[a] += p.alpha * (target - row[a])
            total += tr.reward
            s = s1
        env_steps += st.t
        returns.append(total)
        outcomes.append(outcome)
        steps_list.append(st.t)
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
