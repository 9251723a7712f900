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


def flip_map(srgb: np.ndarray, srgb_reference: np.ndarray) -> np.ndarray:
    """Per-pixel LDR-FLIP between display-referred sRGB images in [0, 1], (h, w)."""
    import flip_evaluator

    error_map, _, _ = flip_evaluator.evaluate(np.ascontiguousarray(srgb_reference, np.float32),
                                              np.ascontiguousarray(srgb, np.float32), "LDR", applyMagma=False)
    return np.asarray(error_map, np.float64).reshape(srgb.shape[:2])


def flip(srgb: np.ndarray, srgb_reference: np.ndarray) -> float:
    """Mean LDR-FLIP between display-referred sRGB images in [0, 1]."""
    return float(flip_map(srgb, srgb_reference).mean())


# The cloud's pixels: where the reference's view transmittance shows at least 1% attenuation. Metrics over
# the whole frame average in the black background around a cloud (cumulus covers about a fifth of the
# fig4 frame); the `_cloud` columns are the same metrics over these pixels only.
CLOUD_TRANSMITTANCE = 0.99
# Bands of the reference's view transmittance, from the cloud's core (opaque) to its rims (nearly clear): the
# `bias_BAND` columns are the signed error over the band's pixels relative to their reference radiance,
# sum(image - reference) / sum(reference), so a model that is too bright at the rims and too dark in the
# core shows opposite signs even where their rel-L2 would be the same.
VIEW_TRANSMITTANCE_BANDS = (("core", 0.0, 0.01), ("inner", 0.01, 0.1), ("outer", 0.1, 0.5), ("rim", 0.5, 0.99))
# A view transmittance is in [0, 1]; beyond it by more than float rounding it is wrong (a Monte-Carlo estimate,
# 1 - alpha of a film, can round a few ulps past either end).
TRANSMITTANCE_ROUNDING = 1e-5
# The columns that depend on the image's values, NaN for a row whose output is invalid (`output_counts`).
ERROR_COLUMNS = ("rel_l2", "rmse", "psnr", "delta_e_mean", "delta_e_p95", "flip")
BIAS_COLUMNS = ("mean_ratio", *(f"bias_{name}" for name, _, _ in VIEW_TRANSMITTANCE_BANDS))


def signed_errors(radiance: np.ndarray, ref_radiance: np.ndarray, ref_transmittance: np.ndarray) -> dict:
    """mean_ratio (image mean over reference mean) and the signed error per view-transmittance band (NaN
    where a band has no pixel or no reference light)."""
    per_pixel, ref_pixel = radiance.sum(axis=-1), ref_radiance.sum(axis=-1)
    total = float(ref_pixel.sum())
    out = {"mean_ratio": float(per_pixel.sum()) / total if total > 0 else math.nan}
    t = np.asarray(ref_transmittance)
    for name, lo, hi in VIEW_TRANSMITTANCE_BANDS:
        band = (t >= lo) & (t < hi)
        ref_sum = float(ref_pixel[band].sum())
        out[f"bias_{name}"] = float((per_pixel[band] - ref_pixel[band]).sum()) / ref_sum if ref_sum > 0 else math.nan
    return out


def output_counts(radiance, transmittance) -> dict:
    """What is wrong with a render's output, value by value (an RGB pixel is three values): `nan_count`
    non-finite radiance (NaN or Inf, the column's meaning since it was added), `inf_count` the Inf among them,
    `negative_count` radiance below 0 (-Inf included); the same for the view transmittance with the prefix
    `transmittance_`, where negative and `transmittance_above_one_count` allow TRANSMITTANCE_ROUNDING; and
    `invalid_output`, whether any of them is not zero."""
    radiance = np.asarray(radiance, np.float64)
    transmittance = np.asarray(transmittance, np.float64)
    with np.errstate(invalid="ignore"):
        out = {"nan_count": int(np.count_nonzero(~np.isfinite(radiance))),
               "inf_count": int(np.count_nonzero(np.isinf(radiance))),
               "negative_count": int(np.count_nonzero(radiance < 0)),
               "transmittance_nan_count": int(np.count_nonzero(~np.isfinite(transmittance))),
               "transmittance_inf_count": int(np.count_nonzero(np.isinf(transmittance))),
               "transmittance_negative_count": int(np.count_nonzero(transmittance < -TRANSMITTANCE_ROUNDING)),
               "transmittance_above_one_count": int(np.count_nonzero(transmittance > 1 + TRANSMITTANCE_ROUNDING))}
    return {**out, "invalid_output": any(out.values())}


def describe_counts(counts: dict) -> str:
    """`output_counts` in words: 'radiance 642 NaN, 0 Inf, 66 negative values; transmittance 0 NaN, 141 Inf, ...'."""
    def count(key):  # a row from before a column has it as NaN or not at all
        value = counts.get(key)
        return 0 if value is None or value != value else int(value)

    def part(prefix):
        c = {k: count(f"{prefix}{k}_count") for k in ("nan", "inf", "negative", "above_one")}
        words = [f"{c['nan'] - c['inf']} NaN", f"{c['inf']} Inf", f"{c['negative']} negative"]
        return ", ".join(words + ([f"{c['above_one']} above 1"] if prefix else []))

    return f"radiance {part('')} values; transmittance {part('transmittance_')}"


def compare(scene, radiance, transmittance, ref_radiance, ref_transmittance) -> dict:
    """Every error column of a result row, for one image against its reference: over the frame and, with
    the suffix `_cloud`, over the cloud's pixels. Invalid output (any non-finite or negative radiance, any
    non-finite transmittance or one outside [0, 1]: `output_counts`, which says what it had) gets NaN in every
    error column: nothing is cleaned before measuring, so no metric can hide it."""
    from cloudbench.imageio import preview

    radiance = np.asarray(radiance, np.float64)
    transmittance = np.asarray(transmittance, np.float64)
    ref_radiance = np.asarray(ref_radiance, np.float64)
    counts = output_counts(radiance, transmittance)
    valid = not counts["invalid_output"]
    cloud = np.asarray(ref_transmittance) < CLOUD_TRANSMITTANCE
    ref_display = ref_radiance * 2.0**scene.exposure
    out = {
        **counts,
        "max_radiance": float(np.nanmax(radiance)) if not np.isnan(radiance).all() else math.nan,  # +Inf shows
        "reference_max_radiance": float(np.max(ref_radiance)),
        "cloud_fraction": float(cloud.mean()),
        # share of the reference's pixels whose display value (before the background) saturates at 1:
        # perceptual metrics cannot see errors there
        "reference_clipped_fraction": float((ref_display.max(axis=-1) > 1.0).mean()),
        "transmittance_mae": float(np.abs(transmittance - ref_transmittance).mean()) if valid else math.nan,
    }
    if not valid:
        return {**out, **{name: math.nan for name in (*ERROR_COLUMNS, *BIAS_COLUMNS)},
                **{f"{name}_cloud": math.nan for name in ERROR_COLUMNS}}
    out.update(signed_errors(radiance, ref_radiance, ref_transmittance))
    test_srgb, ref_srgb = preview(scene, radiance, transmittance), preview(scene, ref_radiance, ref_transmittance)
    de, fl = delta_e_2000(test_srgb, ref_srgb), flip_map(test_srgb, ref_srgb)
    for suffix, mask in (("", np.ones_like(cloud)), ("_cloud", cloud)):
        if not mask.any():  # no cloud in the frame: nothing to measure there
            out.update({f"{name}{suffix}": math.nan for name in ERROR_COLUMNS})
            continue
        img, ref = radiance[mask], ref_radiance[mask]
        out.update({f"rel_l2{suffix}": rel_l2(img, ref), f"rmse{suffix}": rmse(img, ref),
                    f"psnr{suffix}": psnr(img, ref), f"delta_e_mean{suffix}": float(de[mask].mean()),
                    f"delta_e_p95{suffix}": float(np.percentile(de[mask], 95)),
                    f"flip{suffix}": float(fl[mask].mean())})
    return out


def temporal_errors(images, references) -> dict:
    """The temporal metrics of a sequence (docs/design.md §16), images and references (N, height, width, 3) or
    lists of frames. With D_f = (I_f - I_{f-1}) - (R_f - R_{f-1}), the part of the frame-to-frame change that the
    reference does not have (flicker, popping):

        temporal_error = sqrt(sum_f ||D_f||^2) / sqrt(sum_f ||R_f||^2)       f = 1 .. N-1
        largest_jump   = max_f ||D_f|| / ||R_f||, at frame largest_jump_frame

    normalised by the image, not by the reference's change, so flicker in a still scene counts too; per frame
    rel-L2 against the reference's frame (`frame_rel_l2`) and each frame's jump ||D_f|| / ||R_f|| (`frame_jump`,
    NaN at frame 0). A bias the same in every frame is not temporal error.
    One frame has no change to measure: NaN. An invalid frame (NaN, Inf, negative) makes every number NaN."""
    img = np.asarray(images, np.float64)
    ref = np.asarray(references, np.float64)
    if img.shape != ref.shape or img.ndim != 4:
        raise ValueError(f"temporal_errors: images {img.shape} and references {ref.shape}: expected the same "
                         f"(frames, height, width, 3)")
    if not np.isfinite(ref).all():
        raise ValueError("temporal_errors: the references are not finite")
    frames = img.shape[0]
    per_frame = [rel_l2(i, r) for i, r in zip(img, ref)]
    out = {"frame_rel_l2": per_frame, "temporal_error": math.nan, "largest_jump": math.nan,
           "largest_jump_frame": None, "frame_jump": [math.nan] * frames}
    if not np.isfinite(img).all() or (img < 0).any():
        out["frame_rel_l2"] = [math.nan] * frames
        return out
    if frames < 2:
        return out
    change = np.diff(img, axis=0) - np.diff(ref, axis=0)  # D_f for f = 1 .. N-1
    d_norm = np.sqrt((change**2).reshape(frames - 1, -1).sum(axis=1))
    r_norm = np.sqrt((ref[1:] ** 2).reshape(frames - 1, -1).sum(axis=1))
    out["temporal_error"] = float(np.sqrt((d_norm**2).sum()) / np.sqrt((r_norm**2).sum()))
    # a black reference frame: any change the reference does not have there is an infinite jump, none is 0
    with np.errstate(divide="ignore", invalid="ignore"):
        jumps = np.where(r_norm > 0, d_norm / np.where(r_norm > 0, r_norm, 1.0), np.where(d_norm > 0, np.inf, 0.0))
    worst = int(np.argmax(jumps))
    out["largest_jump"], out["largest_jump_frame"] = float(jumps[worst]), worst + 1
    out["frame_jump"] = [math.nan, *map(float, jumps)]  # ||D_f|| / ||R_f|| per frame (none at the first)
    return out
