"""The paper's field goal sequences (tables 7 and 8) and goal-list parsing."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class FieldSequence:
    terrain: str
    goals: tuple[tuple[float, float], ...]
    fault_goal: int  # 1-based, as the paper counts
    safe_site: tuple[float, float] = (0.0, 0.0)
    # The robot's heading at the start of the sequence (the simulated robot's default start pose): the
    # parking heading ``--park-heading start`` gives the safe site (issue 11).
    start_heading_rad: float = 0.0
    paper_finals: tuple[tuple[float, float], ...] = ()  # the paper's final positions, safe site last
    paper_rmse_m: float = 0.0


FIELD = {
    # Table 7: asphalt, fault injected at goal 5, then the safe area.
    "asphalt": FieldSequence(
        "asphalt",
        ((-3.0, 6.0), (3.0, 9.0), (-3.0, 12.0), (3.0, 15.0), (-3.0, 18.0)),
        5,
        paper_finals=(
            (-2.977, 5.973),
            (2.971, 8.985),
            (-2.961, 11.989),
            (2.974, 14.987),
            (-2.965, 17.997),
            (0.000, -0.001),
        ),
        paper_rmse_m=0.0317,
    ),
    # Table 8: soft soil, fault injected at goal 6, then the safe area.
    "soft": FieldSequence(
        "soft",
        ((3.0, 3.0), (-3.0, 6.0), (3.0, 9.0), (-3.0, 12.0), (3.0, 15.0), (-3.0, 18.0)),
        6,
        paper_finals=(
            (2.986, 2.981),
            (-2.972, 5.988),
            (2.964, 8.982),
            (-2.959, 11.984),
            (2.979, 14.991),
            (-2.934, 17.985),
            (-0.009, 0.003),
        ),
        paper_rmse_m=0.0382,
    ),
}


PARK_HEADINGS = ("none", "start")


def park_heading(choice: str, start_heading_rad: float = 0.0) -> float | None:
    """The safe site's parking heading for ``--park-heading``: ``none`` (the paper's safe site, no turn) or
    ``start`` (the heading the robot had at the mission's start, where its first views were taken)."""
    if choice == "none":
        return None
    if choice == "start":
        return start_heading_rad
    raise ValueError(f"--park-heading must be one of {', '.join(PARK_HEADINGS)}, not {choice!r}")


def parse_goals(text: str) -> list[tuple[float, float]]:
    """``"x,y;x,y;..."`` -> [(x, y), ...], with a message that says what is wrong."""
    goals = []
    for i, part in enumerate(p for p in text.split(";") if p.strip()):
        fields = part.split(",")
        if len(fields) != 2:
            raise ValueError(f"goal {i + 1} ({part.strip()!r}) must be 'x,y'")
        try:
            x, y = float(fields[0]), float(fields[1])
        except ValueError:
            raise ValueError(f"goal {i + 1} ({part.strip()!r}) has a non-numeric coordinate") from None
        if not (abs(x) <= 1e4 and abs(y) <= 1e4):
            raise ValueError(f"goal {i + 1} ({part.strip()!r}) is out of range")
        goals.append((x, y))
    if not goals:
        raise ValueError("no goals given; expected 'x,y;x,y;...'")
    return goals
