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


def occupied_box(density: np.ndarray, box_min: np.ndarray, box_max: np.ndarray):
    """The smallest world box outside which the trilinearly filtered density is exactly zero.

    A voxel's value reaches one cell-centre spacing around its centre; at a face of the grid the
    clamped filter holds the face voxels' value out to the box face. Returns None for an empty grid."""
    nonzero = np.argwhere(density > 0)
    if nonzero.size == 0:
        return None
    res = np.asarray(density.shape, dtype=np.float64)
    lo_idx, hi_idx = nonzero.min(axis=0), nonzero.max(axis=0)
    # reach of voxel i in cell units: centres at i + 0.5, support (i - 0.5, i + 1.5)
    lo = np.where(lo_idx == 0, 0.0, lo_idx - 0.5)
    hi = np.where(hi_idx == res - 1, res, hi_idx + 1.5)
    cell = (box_max - box_min) / res
    return box_min + lo * cell, box_min + hi * cell
