"""The paper's 20-colour palette (supplementary, "Task details"), as linear-ish sRGB floats in [0, 1] (RLBench's values)."""

from __future__ import annotations

COLORS: dict[str, tuple[float, float, float]] = {
    "red": (1.0, 0.0, 0.0),
    "maroon": (0.5, 0.0, 0.0),
    "lime": (0.0, 1.0, 0.0),
    "green": (0.0, 0.5, 0.0),
    "blue": (0.0, 0.0, 1.0),
    "navy": (0.0, 0.0, 0.5),
    "yellow": (1.0, 1.0, 0.0),
    "cyan": (0.0, 1.0, 1.0),
    "magenta": (1.0, 0.0, 1.0),
    "silver": (0.75, 0.75, 0.75),
    "gray": (0.5, 0.5, 0.5),
    "orange": (1.0, 0.5, 0.0),
    "olive": (0.5, 0.5, 0.0),
    "purple": (0.5, 0.0, 0.5),
    "teal": (0.0, 0.5, 0.5),
    "azure": (0.0, 0.5, 1.0),
    "violet": (0.5, 0.0, 1.0),
    "rose": (1.0, 0.0, 0.5),
    "black": (0.0, 0.0, 0.0),
    "white": (1.0, 1.0, 1.0),
}
COLOR_NAMES: list[str] = list(COLORS)

# Scene furniture (not part of the palette a task samples from).
TABLE = (0.62, 0.5, 0.38)
CABINET = (0.55, 0.42, 0.3)
GRIPPER = (0.85, 0.85, 0.88)
FINGER = (0.25, 0.25, 0.28)


def color(name: str) -> tuple[float, float, float]:
    if name not in COLORS:
        raise ValueError(f"color: expected one of {COLOR_NAMES}, got {name!r}")
    return COLORS[name]
