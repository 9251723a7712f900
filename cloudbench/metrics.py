"""Image error metrics (docs/design.md §5), in one module so every table computes them alike.

Linear metrics (relative L2, RMSE, PSNR) are on radiance over black. Perceptual ones (CIEDE2000 from
colour-science, FLIP from flip-evaluator) are on display-referred sRGB at the scene's one fixed
exposure, so they are comparable across methods and runs; FLIP is its LDR variant on those sRGB
images, which fixes the exposure instead of letting HDR-FLIP pick a range from the reference (its
automatic choice fails on a black background, where the median luminance is zero).
"""

from __future__ import annotations

import math

import numpy as np


def rel_l2(image: np.ndarray, reference: np.ndarray) -> float:
    """||x - ref|| / ||ref|| over all pixels and channels: the primary error."""
    ref = np.asarray(reference, np.float64)
    norm = np.linalg.norm(ref)
    diff = np.linalg.norm(np.asarray(image, np.float64) - ref)
    return float(diff / norm) if norm > 0 else float(diff)


def rmse(image: np.ndarray, reference: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.asarray(image, np.float64) - reference) ** 2)))


def psnr(image: np.ndarray, reference: np.ndarray) -> float:
    """Peak signal-to-noise ratio in dB, the peak being the reference's maximum radiance."""
    err = rmse(image, reference)
    peak = float(np.max(reference))
    if err == 0:
        return math.inf
    return 20.0 * math.log10(peak / err) if peak > 0 else -math.inf


def delta_e_2000(srgb: np.ndarray, srgb_reference: np.ndarray) -> np.ndarray:
    """Per-pixel CIEDE2000 between two display-referred sRGB images in [0, 1]."""
    import colour

    def lab(img):
        xyz = colour.sRGB_to_XYZ(np.clip(img, 0.0, 1.0))
        return colour.XYZ_to_Lab(xyz)

    return np.asarray(colour.delta_E(lab(srgb), lab(srgb_reference), method="CIE 2000"))


def flip(srgb: np.ndarray, srgb_reference: np.ndarray) -> float:
    """Mean LDR-FLIP between display-referred sRGB images in [0, 1]."""
    import flip_evaluator

    _, mean, _ = flip_evaluator.evaluate(np.ascontiguousarray(srgb_reference, np.float32),
                                         np.ascontiguousarray(srgb, np.float32), "LDR", applyMagma=False)
    return float(mean)


def compare(scene, radiance, transmittance, ref_radiance, ref_transmittance) -> dict:
    """Every error column of a result row, for one image against its reference."""
    radiance = np.asarray(radiance, np.float64)
    return _compare(scene, radiance, transmittance, ref_radiance, ref_transmittance)


@np.errstate(over="ignore", invalid="ignore")  # the paper's Riemann rule on stiff media overflows: reported, not warned
def _compare(scene, radiance, transmittance, ref_radiance, ref_transmittance) -> dict:
    from cloudbench.imageio import preview

    finite = np.isfinite(radiance)
    safe = np.where(finite, radiance, 0.0)
    test_srgb, ref_srgb = preview(scene, safe, transmittance), preview(scene, ref_radiance, ref_transmittance)
    de = delta_e_2000(test_srgb, ref_srgb)
    return {
        "rel_l2": rel_l2(safe, ref_radiance) if finite.all() else math.inf,
        "rmse": rmse(safe, ref_radiance) if finite.all() else math.inf,
        "psnr": psnr(safe, ref_radiance) if finite.all() else -math.inf,
        "delta_e_mean": float(de.mean()),
        "delta_e_p95": float(np.percentile(de, 95)),
        "flip": flip(test_srgb, ref_srgb),
        "transmittance_mae": float(np.abs(np.nan_to_num(transmittance, nan=1e9) - ref_transmittance).mean()),
        "nan_count": int(np.count_nonzero(~finite)),
        "negative_count": int(np.count_nonzero(radiance < 0)),
        "max_radiance": float(np.nanmax(radiance)) if finite.any() else math.nan,
        "reference_max_radiance": float(np.max(ref_radiance)),
    }
