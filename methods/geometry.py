"""Ray and box geometry shared by the methods (numpy, no back end)."""

from __future__ import annotations

import numpy as np


def ray_box(origin: np.ndarray, directions: np.ndarray, box_min: np.ndarray, box_max: np.ndarray):
    """Entry and exit distances of rays origin + t * d through an axis-aligned box, t clipped at 0.
    Returns (t_enter, t_exit); a miss has t_exit <= t_enter."""
    d = np.where(np.abs(directions) < 1e-12, np.copysign(1e-12, directions), directions)
    inv = 1.0 / d
    t_a = (box_min - origin) * inv
    t_b = (box_max - origin) * inv
    t_enter = np.maximum(np.minimum(t_a, t_b).max(axis=-1), 0.0)
    t_exit = np.maximum(t_a, t_b).min(axis=-1)
    return t_enter, t_exit

