"""Images on disk: linear EXR (OpenEXR, so GL-only runs need no Mitsuba) and display-referred PNG."""

from __future__ import annotations

import os

import numpy as np


def write_exr(path: str | os.PathLike, image: np.ndarray) -> None:
    """float32 EXR: (h, w, 3) as RGB, (h, w) as a single Y channel."""
    import OpenEXR

    image = np.ascontiguousarray(image, dtype=np.float32)
    channels = {"RGB": image} if image.ndim == 3 else {"Y": image}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, channels) as f:
        f.write(str(path))


def read_exr(path: str | os.PathLike) -> np.ndarray:
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        channels = f.channels()
        key = "RGB" if "RGB" in channels else next(iter(channels))
        return np.array(channels[key].pixels, dtype=np.float32)


def display_srgb(radiance: np.ndarray, exposure: float = 0.0, transmittance=None, background=None) -> np.ndarray:
    """Display-referred sRGB in [0, 1]: background composited with the view transmittance, the scene's
    fixed exposure (stops) applied, clipped, then the sRGB transfer function (colour-science)."""
    import colour

    rgb = np.asarray(radiance, np.float64)
    if background is not None and transmittance is not None:
        rgb = rgb + transmittance[..., None] * np.asarray(background)[None, None, :]
    rgb = np.clip(rgb * 2.0**exposure, 0.0, 1.0)
    return np.clip(colour.cctf_encoding(rgb, function="sRGB"), 0.0, 1.0)


def write_png(path: str | os.PathLike, srgb: np.ndarray) -> None:
    import matplotlib.image

    matplotlib.image.imsave(str(path), np.clip(srgb, 0.0, 1.0), format="png")


def preview(scene, radiance, transmittance) -> np.ndarray:
    return display_srgb(radiance, scene.exposure, transmittance, scene.background)
