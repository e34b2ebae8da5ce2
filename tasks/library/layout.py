"""Object placement helpers: non-overlapping positions on the table, deterministic given the episode rng."""

from __future__ import annotations

import numpy as np


def place_apart(
    rng: np.random.Generator, count: int, x_range, y_range, min_dist: float, tries: int = 2000, restarts: int = 20
) -> np.ndarray:
    """``count`` xy positions in the box, pairwise at least ``min_dist`` apart (rejection sampling).

    Greedy placement can paint itself into a corner in a tight box (drag_stick's four targets: one of seeds 100-139 left no
    room for the fourth), so after ``tries`` draws it starts over; a layout found in the first round is unchanged."""
    for _ in range(restarts):
        pts: list[np.ndarray] = []
        for _ in range(tries):
            p = np.array([rng.uniform(*x_range), rng.uniform(*y_range)])
            if all(np.linalg.norm(p - q) >= min_dist for q in pts):
                pts.append(p)
                if len(pts) == count:
                    return np.stack(pts)
    raise ValueError(f"place_apart: could not place {count} objects {min_dist} m apart in x {x_range}, y {y_range}")


def rot2(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])
