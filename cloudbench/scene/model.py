"""The scene model: the one description of a cloud, its light and its camera that every method reads
the same way (docs/design.md §2)."""

from __future__ import annotations

import functools
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# the phase functions every method renders (common.glsl's PHASE, by index)
PHASES = ("isotropic", "hg", "two_hg", "mie")


def henyey_greenstein(cos_theta, g: float):
    """Henyey-Greenstein's phase function [1/sr]: normalised over the sphere, mean cosine g."""
    return (1.0 - g * g) / (4.0 * math.pi * (1.0 + g * g - 2.0 * g * np.asarray(cos_theta, np.float64)) ** 1.5)


@dataclass(frozen=True)
class Medium:
    extinction: float  # sigma_t per world unit at density 1
    albedo: np.ndarray  # single-scattering albedo, RGB
    phase: str  # one of PHASES
    hg_g: float = 0.0  # Henyey-Greenstein asymmetry (phase "hg"), the first lobe's (phase "two_hg")
    hg_g2: float = 0.0  # phase "two_hg": the second lobe's asymmetry
    hg_weight: float = 1.0  # phase "two_hg": the first lobe's weight, the second's 1 - hg_weight
    mie_effective_radius: float = 10.0  # phase "mie": the droplets' effective radius [um] (cloudbench/scene/mie.py)
    mie_effective_variance: float = 0.1  # phase "mie": their effective variance

    def __post_init__(self):
        if self.phase not in PHASES:  # every method branches on it: an unknown name would render as two lobes
            raise ValueError(f"Medium.phase = {self.phase!r}: must be one of {', '.join(PHASES)}")

    @property
    def mie_table(self):
        """phase "mie": the droplets' phase table (computed once per distribution, cached on disk)."""
        from cloudbench.scene import mie

        return mie.table(float(self.mie_effective_radius), float(self.mie_effective_variance))

    def phase_value(self, cos_theta, scale: float = 1.0):
        """Phase function [1/sr] for cos(theta) = w . l (theta = 0: looking straight at the sun). `scale`
        multiplies every lobe's asymmetry (a light model's per-order scaling, docs/design.md §10; 0 is
        isotropic)."""
        cos_theta = np.asarray(cos_theta, dtype=np.float64)
        if self.phase == "isotropic":
            return np.full_like(cos_theta, 1.0 / (4.0 * math.pi))
        if self.phase == "mie":  # no lobes to scale: blended toward isotropic, which scales every moment alike
            from cloudbench.scene import mie

            return scale * mie.interpolate(self.mie_table.values, cos_theta) + (1.0 - scale) / (4.0 * math.pi)
        first = henyey_greenstein(cos_theta, self.hg_g * scale)
        if self.phase == "hg":
            return first
        return self.hg_weight * first + (1.0 - self.hg_weight) * henyey_greenstein(cos_theta, self.hg_g2 * scale)

    def phase_max(self, scale: float = 1.0) -> float:
        """The phase function's largest value: at cos = 1 or -1, since each HG lobe is convex in cos theta; a
        table's largest entry."""
        if self.phase == "mie":
            return float(scale * self.mie_table.values.max() + (1.0 - scale) / (4.0 * math.pi))
        return float(np.max(self.phase_value(np.array([-1.0, 1.0]), scale)))

    @property
    def mean_cosine(self) -> float:
        """g, the phase function's mean cosine (its first Legendre moment): what a P1 closure and the transport
        coefficient sigma_tr = sigma_a + sigma_s (1 - g) read of it."""
        if self.phase == "isotropic":
            return 0.0
        if self.phase == "hg":
            return float(self.hg_g)
        if self.phase == "mie":
            return float(self.mie_table.mean_cosine)
        return float(self.hg_weight * self.hg_g + (1.0 - self.hg_weight) * self.hg_g2)

    def phase_fields(self) -> dict:
        """The scene file's fields of the phase function (what `scene_to_dict` writes and `needs` names)."""
        if self.phase == "hg":
            return {"hg_g": float(self.hg_g)}
        if self.phase == "two_hg":
            return {"hg_g": float(self.hg_g), "hg_g2": float(self.hg_g2), "hg_weight": float(self.hg_weight)}
        if self.phase == "mie":
            return {"mie_effective_radius": float(self.mie_effective_radius),
                    "mie_effective_variance": float(self.mie_effective_variance)}
        return {}


@dataclass(frozen=True)
class Sun:
    direction: np.ndarray  # unit vector from the scene toward the sun
    irradiance: np.ndarray  # RGB, on a plane perpendicular to the rays


@dataclass(frozen=True)
class Camera:
    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray
    fov: float  # vertical field of view, degrees
    width: int
    height: int

    @property
    def resolution(self) -> tuple[int, int]:
        """(width, height) in pixels: the file's camera.resolution."""
        return self.width, self.height

    @property
    def forward(self) -> np.ndarray:
        f = self.look_at - self.position
        return f / np.linalg.norm(f)

    @property
    def right(self) -> np.ndarray:
        r = np.cross(self.forward, self.up)
        return r / np.linalg.norm(r)

    @property
    def true_up(self) -> np.ndarray:
        return np.cross(self.right, self.forward)

    @property
    def view_vector(self) -> np.ndarray:
        """`v` of docs/design.md §3: from the scene toward the eye, minus the camera's forward axis."""
        return -self.forward

    def pixel_directions(self, subsamples: int = 1) -> np.ndarray:
        """Unit ray directions, (height, width, 3) through pixel centres; row 0 is the top of the image.
        With `subsamples` = n > 1, (height, width, n * n, 3) on a stratified n x n grid inside each pixel,
        whose mean is the box-filtered pixel that a path tracer estimates."""
        n = int(subsamples)
        offsets = (np.arange(n) + 0.5) / n  # sub-pixel positions in [0, 1)
        tan_half = math.tan(math.radians(self.fov) / 2.0)
        aspect = self.width / self.height
        px = (np.arange(self.width)[:, None] + offsets[None, :]).ravel()  # (w * n)
        py = (np.arange(self.height)[:, None] + offsets[None, :]).ravel()
        sx = (px / self.width * 2.0 - 1.0) * tan_half * aspect
        sy = (1.0 - py / self.height * 2.0) * tan_half
        d = (self.forward[None, None, :] + sx[None, :, None] * self.right[None, None, :]
             + sy[:, None, None] * self.true_up[None, None, :])
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        if n == 1:
            return d
        d = d.reshape(self.height, n, self.width, n, 3).transpose(0, 2, 1, 3, 4)
        return d.reshape(self.height, self.width, n * n, 3)


@dataclass(frozen=True)
class Volume:
    """The [volume] table as the scene resolved it (a view of the Scene's own arrays, `Scene.volume`)."""

    density: np.ndarray  # float32 [x, y, z] at cell centres: what volume.generator or volume.file gave
    box_min: np.ndarray
    box_max: np.ndarray

    @property
    def resolution(self) -> tuple[int, int, int]:
        """Voxels per axis: the file's volume.resolution (of a generator; a file's grid has its own)."""
        return tuple(int(n) for n in self.density.shape)


@dataclass(frozen=True)
class Scene:
    name: str
    description: str
    density: np.ndarray  # float32 [x, y, z], values at cell centres, filtered trilinearly
    box_min: np.ndarray  # world box the grid fills
    box_max: np.ndarray
    medium: Medium
    sun: Sun | None
    camera: Camera
    background: np.ndarray | None  # RGB radiance behind the volume, None = black
    exposure: float  # stops applied before display encoding (previews, CIEDE2000, FLIP)
    source: dict  # the resolved TOML (overrides applied, defaults filled): what render.json records
    path: Path | None = None
    # of an animated file, which frame this is (its index in the sequence; None: a static scene). Not content: two
    # frames alike render alike, but a path tracer draws each frame's noise from that frame's own seeds.
    frame: int | None = None

    @property
    def volume(self) -> Volume:
        """The scene's [volume] under the file's names: volume.box_min, volume.box_max, volume.resolution."""
        return Volume(self.density, self.box_min, self.box_max)

    @property
    def resolution(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.density.shape)

    @property
    def voxel_size(self) -> np.ndarray:
        return (self.box_max - self.box_min) / np.asarray(self.resolution)

    @property
    def needs(self) -> list[str]:
        """What the scene asks of a method, for `cloudbench scenes` and for leaving out passes."""
        out = ["sun" if self.sun is not None else "no sun"]
        if self.background is not None:
            out.append("background")
        m = self.medium
        if m.phase == "hg":
            out.append(f"hg g={m.hg_g:g}")
        elif m.phase == "two_hg":
            out.append(f"two_hg {m.hg_weight:g} x g={m.hg_g:g} + {1.0 - m.hg_weight:g} x g={m.hg_g2:g}")
        elif m.phase == "mie":
            out.append(f"mie r_eff={m.mie_effective_radius:g}um v_eff={m.mie_effective_variance:g} "
                       f"(g={m.mean_cosine:.3f}, a phase table)")
        return out

    @functools.cached_property  # a frozen scene's content never changes; hashing 128^3 voxels takes ~10 ms
    def _content_hash(self) -> str:
        h = hashlib.sha256()
        physical = {k: v for k, v in self.source.items() if k != "description"}
        h.update(json.dumps(physical, sort_keys=True, default=str).encode())
        h.update(np.ascontiguousarray(self.density).tobytes())
        if self.medium.phase == "mie":  # the table itself (what miepython's version or the quadrature make of it)
            h.update(np.ascontiguousarray(self.medium.mie_table.values).tobytes())
        return h.hexdigest()[:16]

    def content_hash(self) -> str:
        """Key for caches: changes whenever anything that affects an image changes."""
        return self._content_hash

    @functools.cached_property
    def occupied_box(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(lo, hi): the part of the box where the filtered density can be non-zero, or None where the grid is
        all zero. Trilinear filtering reaches half a cell past the centre of the last non-zero voxel's
        neighbour, so the box is the non-zero voxels' index range widened by one cell and a half on each side
        (cell centres at (i + 1/2) h), clamped to the box: methods that slice or march only here leave out
        what the scene does not need (an empty volume costs a clear)."""
        occupied = self.density > 0
        lo_idx, hi_idx = [], []
        for axis in range(3):
            along = np.flatnonzero(occupied.any(axis=tuple(a for a in range(3) if a != axis)))
            if along.size == 0:
                return None
            lo_idx.append(along[0])
            hi_idx.append(along[-1])
        n = np.asarray(self.resolution, np.float64)
        lo_i, hi_i = np.asarray(lo_idx), np.asarray(hi_idx)
        size = self.box_max - self.box_min
        # a face voxel's reach ends at the box face exactly (not at box_min + 1.0 * size, which can round below
        # box_max): whether the medium reaches a face is then a comparison with the box (methods/slice_method.py)
        lo = np.where(lo_i == 0, self.box_min, self.box_min + (lo_i - 0.5) / n * size)
        hi = np.where(hi_i == n - 1, self.box_max, self.box_min + (hi_i + 1.5) / n * size)
        return lo, hi

    def occupancy(self, cell: int) -> np.ndarray:
        """Per coarse cell of `cell`^3 voxels (ceil(resolution / cell) per axis, x, y, z), the largest density
        a trilinear sample anywhere in the cell can read: a point whose texel coordinate lies in [c B, (c + 1) B]
        reads voxels floor(u - 1/2) and the next, so the footprint is voxels c B - 1 .. (c + 1) B, clamped to the
        grid as CLAMP_TO_EDGE clamps. Where it is 0 every sample in the cell is exactly 0. The same maximum as
        the ray marcher's occupancy.comp (a maximum of float32 values rounds nothing), made here separably."""
        cell = int(cell)
        if cell < 1:
            raise ValueError(f"occupancy: cell {cell} is not a positive number of voxels")
        memo = self.__dict__.setdefault("_occupancy", {})
        if cell not in memo:
            grid = np.asarray(self.density, np.float32)
            for axis in range(3):
                n = grid.shape[axis]
                cells = -(-n // cell)
                # voxels -1 .. cells * cell along the axis, the ends repeated (clamped)
                padded = np.take(grid, np.clip(np.arange(-1, cells * cell + 1), 0, n - 1), axis=axis)
                moved = np.moveaxis(padded, axis, 0)
                block = moved[1:-1].reshape(cells, cell, *moved.shape[1:]).max(axis=1)
                block = np.maximum(block, np.maximum(moved[0:-2:cell][:cells], moved[cell + 1::cell][:cells]))
                grid = np.moveaxis(block, 0, axis)
            memo[cell] = grid
        return memo[cell]


# What can differ between two frames of a sequence (docs/design.md §16), in the words a method's caches declare
# their dependencies in: "volume" is the density grid and its box, "medium" the optical properties, "background"
# what lies behind the box. The exposure is display only: no image a method renders depends on it.
CHANGES = ("camera", "sun", "volume", "medium", "background")


def changes(before: Scene, after: Scene) -> frozenset[str]:
    """Which parts of CHANGES differ from `before` to `after` (a subset: empty where the frames render alike)."""
    def same(a, b) -> bool:
        if a is None or b is None:
            return a is b
        return np.array_equal(np.asarray(a), np.asarray(b))

    out = set()
    ca, cb = before.camera, after.camera
    if not all(same(getattr(ca, f), getattr(cb, f)) for f in ("position", "look_at", "up", "fov", "width",
                                                               "height")):
        out.add("camera")
    if (before.sun is None) != (after.sun is None) or (before.sun is not None and not (
            same(before.sun.direction, after.sun.direction) and same(before.sun.irradiance, after.sun.irradiance))):
        out.add("sun")
    if not (before.density is after.density or (before.density.shape == after.density.shape
                                                and np.array_equal(before.density, after.density))) \
            or not same(before.box_min, after.box_min) or not same(before.box_max, after.box_max):
        out.add("volume")
    ma, mb = before.medium, after.medium
    if not (ma.extinction == mb.extinction and same(ma.albedo, mb.albedo) and ma.phase == mb.phase
            and ma.phase_fields() == mb.phase_fields()):
        out.add("medium")
    if not same(before.background, after.background):
        out.add("background")
    return frozenset(out)


def sun_rgb_from_temperature(temperature: float, magnitude: float) -> np.ndarray:
    """Linear sRGB of a Planckian source at `temperature` K, scaled so its luminance Y equals `magnitude`."""
    import colour

    xy = colour.temperature.CCT_to_xy_Kang2002(temperature)
    rgb = colour.XYZ_to_sRGB(colour.xy_to_XYZ(xy), apply_cctf_encoding=False)
    # Very low temperatures fall outside sRGB; clipping the negative lobe keeps irradiance physical.
    rgb = np.clip(np.asarray(rgb, dtype=np.float64), 0.0, None)
    luminance = float(np.dot(colour.RGB_COLOURSPACES["sRGB"].matrix_RGB_to_XYZ[1], rgb))
    return rgb * (magnitude / luminance)
