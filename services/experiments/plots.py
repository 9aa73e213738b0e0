"""PNG plots of an experiment: the trajectory with goals and safe site, and v / omega tracking."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 - the backend must be chosen first

if TYPE_CHECKING:
    from services.experiments.runner import Record, Spec


def plot_experiment(spec: Spec, record: Record, out_dir: Path) -> list[str]:
    """Write trajectory.png and tracking.png into ``out_dir``; return their paths."""
    paths = []
    fig, ax = plt.subplots(figsize=(6, 8))
    ax.plot([t.x_m for t in record.truths], [t.y_m for t in record.truths], lw=1.5, label="ground truth")
    valid = [p for p in record.poses if p.valid]
    ax.plot([p.x_m for p in valid], [p.y_m for p in valid], lw=0.8, ls="--", label="pose (SLAM frame)")
    for i, (gx, gy) in enumerate(spec.goals):
        ax.plot(gx, gy, "o", color="tab:red", ms=7)
        ax.annotate(str(i + 1), (gx, gy), textcoords="offset points", xytext=(6, 6))
    ax.plot(*spec.safe_site, "s", color="tab:green", ms=9, label="safe site")
    for ev in record.goal_events:
        if ev.status == "reached":
            ax.plot(ev.final.x, ev.final.y, "x", color="k", ms=7)
    brakes = [t for t in record.transitions if t.to_mode.value == "BRAKE"]
    for b in brakes:
        near = [p for p in record.truths if p.stamp_s <= b.stamp_s]
        if near:
            ax.plot(near[-1].x_m, near[-1].y_m, "v", color="tab:orange", ms=10, label=f"brake: {b.reason}")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"{spec.terrain}: goal sequence (seed {spec.seed})")
    path = out_dir / "trajectory.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    paths.append(str(path))

    fig, (av, aw) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    ts = [t.stamp_s for t in record.truths]
    av.plot(
        [r.stamp_s for r in record.references],
        [r.v_mps for r in record.references],
        lw=0.8,
        label="planner v",
    )
    av.plot(
        [c.stamp_s for c in record.commands], [c.v_mps for c in record.commands], lw=1.0, label="command v"
    )
    av.plot(ts, [t.v_mps for t in record.truths], lw=1.0, label="measured v (truth)")
    aw.plot(
        [r.stamp_s for r in record.references],
        [r.omega_radps for r in record.references],
        lw=0.8,
        label="planner omega",
    )
    aw.plot(
        [c.stamp_s for c in record.commands],
        [c.omega_radps for c in record.commands],
        lw=1.0,
        label="command omega",
    )
    aw.plot(ts, [t.omega_radps for t in record.truths], lw=1.0, label="measured omega (truth)")
    for b in brakes:
        for a in (av, aw):
            a.axvline(b.stamp_s, color="tab:orange", ls=":", lw=1)
    av.set_ylabel("v (m/s)")
    aw.set_ylabel("omega (rad/s)")
    aw.set_xlabel("robot time (s)")
    for a in (av, aw):
        a.grid(True, alpha=0.3)
        a.legend(loc="upper right", fontsize=8)
    path = out_dir / "tracking.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    paths.append(str(path))
    return paths
