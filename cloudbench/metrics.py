"""Image error metrics on linear radiance (DESIGN 5). One module, so every table computes them alike."""

from __future__ import annotations

import numpy as np


def rel_l2(image: np.ndarray, reference: np.ndarray) -> float:
    """||x - ref|| / ||ref|| over all pixels and channels: the primary error."""
    ref = np.asarray(reference, np.float64)
    norm = np.linalg.norm(ref)
    diff = np.linalg.norm(np.asarray(image, np.float64) - ref)
    return float(diff / norm) if norm > 0 else float(diff)


def rmse(image: np.ndarray, reference: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.asarray(image, np.float64) - reference) ** 2)))
