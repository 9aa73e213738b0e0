"""Drift on sharp turns: `goalreach eval slam-turns` (issue 11 item 5, the KITTI turn sequences' proxy).

The issue asks for under 1.5 % end-point drift with the local map on KITTI stereo sequences with sharp turns,
where frame-to-frame odometry drifts about 4 %. Those sequences are not on this machine (only a straight
KITTI excerpt is), so this measures the same quantity on rendered drives we did not tune on: a seeded random
path of straight legs joined by sharp turns, inside the free area of the camera's world (the keep-out
rectangle of :mod:`services.camera.world`, inset so that the camera never faces a structure closer than
its margin), rendered frame by frame, and run through the SLAM and the frame-to-keyframe odometry on the
same frames (:func:`services.localization.slam_eval.evaluate`).

Drift is the KITTI-style end-point error over the path length: ``end_error_m / path_length_m``, unaligned,
in the camera frame both start from. The path: legs of 3-8 m at ``v_mps``, turns of 60-135 degrees either
way on an arc at ``yaw_rate_radps`` (at 1 m/s and 0.6 rad/s, a 1.7 m radius, 1.7 degrees a frame at 20 Hz:
about what a car's turn at an intersection is per KITTI frame); a leg that would leave the area is drawn
again, so every seed gives a different path and the same seed the same one.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import random
from pathlib import Path
from typing import Any

import numpy as np

from services.camera.world import KeepOut, default_keep_out
from shared.settings import TERRAINS

log = logging.getLogger("goalreach.localization.turns")

DT_S = 0.05  # 20 Hz, the camera's rate
INSET_M = 2.0  # the path keeps this far inside the free area
DEFAULT_OUT = Path("runs/eval-slam-turns")
TURN_DEG = (60.0, 135.0)
LEG_M = (3.0, 8.0)


def turns_path(
    seed: int,
    length_m: float = 80.0,
    v_mps: float = 1.0,
    yaw_rate_radps: float = 0.6,
    area: KeepOut | None = None,
) -> tuple[np.ndarray, dict[str, float]]:
    """A seeded drive (N, 3: x_m, y_m, theta_rad at 20 Hz) from the origin, heading +y, and its summary."""
    if length_m <= 0 or v_mps <= 0 or yaw_rate_radps <= 0:
        raise ValueError("length, speed and yaw rate must be positive")
    free = area or default_keep_out()
    box = (free.x_min + INSET_M, free.x_max - INSET_M, free.y_min + INSET_M, free.y_max - INSET_M)
    if not (box[0] < 0.0 < box[1] and box[2] < 0.0 < box[3]):
        raise ValueError(f"the origin is not inside the inset area {box}")
    rng = random.Random(seed)
    x, y, th = 0.0, 0.0, math.pi / 2
    out: list[tuple[float, float, float]] = [(x, y, th)]
    step = v_mps * DT_S
    turned = 0.0
    turns = 0

    def inside(px: float, py: float) -> bool:
        return box[0] <= px <= box[1] and box[2] <= py <= box[3]

    def drive(n: int, w: float, ahead: float = 1.0) -> None:
        nonlocal x, y, th
        for _ in range(n):
            th += w * DT_S
            x += ahead * step * math.cos(th)
            y += ahead * step * math.sin(th)
            out.append((x, y, th))

    def arc_end(turn: float, leg: float, room_ahead: bool = True) -> tuple[float, float] | None:
        """Where a turn then a leg ends, or None when any point of them leaves the area."""
        px, py, pth = x, y, th
        w = math.copysign(yaw_rate_radps, turn)
        for _ in range(max(1, round(abs(turn) / yaw_rate_radps / DT_S))):
            pth += w * DT_S
            px += step * math.cos(pth)
            py += step * math.sin(pth)
            if not inside(px, py):
                return None
        for _ in range(max(1, round(leg / step))):
            px += step * math.cos(pth)
            py += step * math.sin(pth)
            if not inside(px, py):
                return None
        # The next turn needs room whichever way it goes: an arc of up to 180 degrees reaches one radius
        # ahead and one to the side, so end the leg a radius inside the area.
        room = v_mps / yaw_rate_radps if room_ahead else 0.0
        if not (box[0] + room <= px <= box[1] - room and box[2] + room <= py <= box[3] - room):
            return None
        return px, py

    first = min(LEG_M[1], box[3] - 0.5)
    drive(round(first / step), 0.0)
    travelled = first
    while travelled < length_m:
        for attempt in range(400):
            # Near a corner no 60-135 degree turn fits: after 200 draws the turn may reach 180 degrees
            # and the leg shorten to 1.5 m (still a sharp turn, drawn from the same generator).
            wide = attempt >= 200
            turn = math.radians(rng.uniform(TURN_DEG[0], 180.0 if wide else TURN_DEG[1]))
            turn *= rng.choice((-1.0, 1.0))
            leg = rng.uniform(1.5 if wide else LEG_M[0], LEG_M[1])
            if arc_end(turn, leg) is not None:
                break
        else:
            # Boxed in (near a corner, heading out): turn in place towards the area's centre, as a
            # skid-steered robot does, then drive towards it.
            cx, cy = (box[0] + box[1]) / 2.0, (box[2] + box[3]) / 2.0
            turn = math.atan2(cy - y, cx - x) - th
            turn = math.atan2(math.sin(turn), math.cos(turn))
            n_turn = max(1, math.ceil(abs(turn) / yaw_rate_radps / DT_S))
            drive(n_turn, turn / (n_turn * DT_S), ahead=0.0)
            leg = min(LEG_M[1], max(1.5, 0.5 * math.hypot(cx - x, cy - y)))
            drive(max(1, round(leg / step)), 0.0)
            travelled += leg
            turned += abs(turn)
            turns += 1
            continue
        n_turn = max(1, round(abs(turn) / yaw_rate_radps / DT_S))
        drive(n_turn, math.copysign(yaw_rate_radps, turn))
        drive(max(1, round(leg / step)), 0.0)
        travelled += n_turn * step + leg
        turned += abs(turn)
        turns += 1
    path = np.array(out)
    summary = {"turns": float(turns), "turned_rad": turned, "frames": float(len(path))}
    return path, summary


def drift_pct(end_error_m: float, path_length_m: float) -> float:
    """End-point error as a percentage of the distance driven (KITTI's end-point drift)."""
    if path_length_m <= 0:
        raise ValueError("the path has no length")
    return 100.0 * end_error_m / path_length_m


def run(
    terrains: list[str], seeds: list[int], length_m: float, out: Path, *, plot: bool = True
) -> dict[str, Any]:
    """Every (terrain, seed): the SLAM and the odometry on the same rendered sharp-turn drive."""
    from services.localization.slam_eval import evaluate_rendered

    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for terrain in terrains:
        for seed in seeds:
            path, summary = turns_path(seed, length_m)
            log.info(
                "%s seed %d: %d frames, %d turns (%.0f deg in all); rendering and tracking",
                terrain,
                seed,
                len(path),
                int(summary["turns"]),
                math.degrees(summary["turned_rad"]),
            )
            res = evaluate_rendered(terrain, path, seed=seed)
            traj = res.pop("_trajectories")
            row = {
                "terrain": terrain,
                "seed": seed,
                "frames": res["frames"],
                "path_length_m": res["path_length_m"],
                "turns": int(summary["turns"]),
                "turned_deg": math.degrees(summary["turned_rad"]),
                "slam_drift_pct": drift_pct(res["end_error_m"], res["path_length_m"]),
                "vo_drift_pct": drift_pct(res["vo"]["end_error_m"], res["path_length_m"]),
                "slam_end_error_m": res["end_error_m"],
                "vo_end_error_m": res["vo"]["end_error_m"],
                "slam_keyframe_ape_m": res["keyframe_ape_m"],
                "slam_odometry_ape_m": res["odometry_ape_m"],
                "vo_odometry_ape_m": res["vo"]["odometry_ape_m"],
                "keyframes": res["keyframes"],
                "loops_closed": res["loops_closed"],
                "loop_events_possible": res["loop_events_possible"],
                "false_loops": res["false_loops"],
                "tracking_losses": res["tracking_losses"],
                "process_ms_median": res["process_ms_median"],
            }
            rows.append(row)
            log.info(
                "%s seed %d: drift SLAM %.2f %%, odometry %.2f %% over %.1f m",
                terrain,
                seed,
                row["slam_drift_pct"],
                row["vo_drift_pct"],
                row["path_length_m"],
            )
            if plot:
                from services.localization.slam_cli import _plot

                _plot(
                    out / f"turns_{terrain}_seed{seed}.png",
                    traj,
                    f"sharp turns, {terrain}, seed {seed}: SLAM {row['slam_drift_pct']:.2f} % / "
                    f"odometry {row['vo_drift_pct']:.2f} % end drift (rendered, stereo SLAM vs VO)",
                )
    result = {
        "what": "end-point drift on rendered sharp-turn drives (localization: stereo SLAM and odometry)",
        "length_m": length_m,
        "rows": rows,
        "slam_drift_pct_median": float(np.median([r["slam_drift_pct"] for r in rows])),
        "vo_drift_pct_median": float(np.median([r["vo_drift_pct"] for r in rows])),
        "slam_drift_pct_max": float(max(r["slam_drift_pct"] for r in rows)),
        "vo_drift_pct_max": float(max(r["vo_drift_pct"] for r in rows)),
    }
    (out / "result.json").write_text(json.dumps(result, indent=2))
    return result


def table(result: dict[str, Any]) -> str:
    head = (
        "| terrain | seed | path m | turns (deg) | SLAM drift % | odometry drift % | SLAM kf APE m "
        "| SLAM APE m | odometry APE m | loops closed / possible, false | losses |"
    )
    lines = [head, "|" + "---|" * 11]
    for r in result["rows"]:
        lines.append(
            f"| {r['terrain']} | {r['seed']} | {r['path_length_m']:.1f} | {r['turns']} "
            f"({r['turned_deg']:.0f}) | {r['slam_drift_pct']:.2f} | {r['vo_drift_pct']:.2f} "
            f"| {r['slam_keyframe_ape_m']:.3f} | {r['slam_odometry_ape_m']:.3f} "
            f"| {r['vo_odometry_ape_m']:.3f} | {r['loops_closed']} / {r['loop_events_possible']}, "
            f"{r['false_loops']} | {r['tracking_losses']} |"
        )
    lines.append(
        f"median drift: SLAM {result['slam_drift_pct_median']:.2f} %, odometry "
        f"{result['vo_drift_pct_median']:.2f} % (max {result['slam_drift_pct_max']:.2f} / "
        f"{result['vo_drift_pct_max']:.2f} %)"
    )
    return "\n".join(lines)


def _ints(text: str) -> list[int]:
    try:
        values = [int(s) for s in text.split(",") if s.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from exc
    if not values:
        raise argparse.ArgumentTypeError("no seed given")
    return values


def _terrains(text: str) -> list[str]:
    values = [s.strip() for s in text.split(",") if s.strip()]
    bad = [v for v in values if v not in TERRAINS]
    if bad or not values:
        raise argparse.ArgumentTypeError(f"terrains must be of {', '.join(TERRAINS)}, got {text!r}")
    return values


def register(groups: dict[str, Any]) -> None:
    p = groups["eval"].add_parser(
        "slam-turns",
        help="end-point drift of the SLAM and the odometry on rendered sharp-turn drives (seeded)",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--terrain", type=_terrains, default=["asphalt"], help="comma-separated worlds")
    p.add_argument("--seeds", type=_ints, default=[0, 1, 2], help="path and rendering seeds (default 0,1,2)")
    p.add_argument("--length", type=float, default=80.0, help="metres of path per drive (default 80)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"plots, result.json ({DEFAULT_OUT})")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    from services.cli import emit

    if args.length <= 0:
        raise SystemExit("goalreach eval slam-turns: --length must be positive")
    result = run(args.terrain, args.seeds, args.length, args.out)
    emit(result, args.json, table(result))
    return 0
