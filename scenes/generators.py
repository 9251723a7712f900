"""Procedural density grids.

Each generator is a function of the grid resolution, a seed and its own
options; it samples a continuous field at cell centres, so the same seed at
another resolution gives the same cloud, sampled more or less finely. Fields
are defined in a frame whose extents follow the resolution's aspect (cubic
voxels): the longest axis spans [-1, 1].
"""

from __future__ import annotations

import copy

import numpy as np

from cloudbench.errors import SceneError
from cloudbench.scene import Generator


def _cell_centres(resolution) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    res = np.asarray(resolution, dtype=np.float64)
    half = res / res.max()  # half-extent of the frame along each axis
    axes = [((np.arange(n) + 0.5) / n * 2.0 - 1.0) * h for n, h in zip(resolution, half)]
    return np.meshgrid(*[a.astype(np.float32) for a in axes], indexing="ij")


def _value_noise(x, y, z, frequency: float, rng: np.random.Generator) -> np.ndarray:
    """Smooth value noise in [0, 1] on a periodic lattice of `frequency` cells across [-1, 1]. x, y, z broadcast
    against each other. Given as axes ((n, 1, 1), (1, m, 1), (1, 1, k)), the trilinear blend runs one axis at a
    time (along x on the lattice, then y, then z), each blend the same arithmetic on the same operands as the
    per-voxel one, so the values are identical (the cumulus at 256x256x128: 12.3 s -> 2.7 s)."""
    n = max(int(np.ceil(frequency * 2)) + 1, 2)
    lattice = rng.random((n, n, n), dtype=np.float32)
    coords = []
    for c in (x, y, z):
        u = (c + 1.0) * frequency
        i = np.floor(u).astype(np.int64)
        f = u - i
        coords.append((i % n, (i + 1) % n, f * f * (3.0 - 2.0 * f)))  # C1 smoothstep weights
    (x0, x1, fx), (y0, y1, fy), (z0, z1, fz) = coords
    def lerp(a, b, t):
        return a + (b - a) * t
    if np.shape(x)[1:] == (1, 1) and np.shape(y)[::2] == (1, 1) and np.shape(z)[:2] == (1, 1):
        along_x = lerp(lattice[x0[:, 0, 0]], lattice[x1[:, 0, 0]], fx)  # (nx, n, n)
        along_y = lerp(along_x[:, y0[0, :, 0]], along_x[:, y1[0, :, 0]], fy)  # (nx, ny, n)
        return lerp(along_y[:, :, z0[0, 0, :]], along_y[:, :, z1[0, 0, :]], fz)
    c00 = lerp(lattice[x0, y0, z0], lattice[x1, y0, z0], fx)
    c10 = lerp(lattice[x0, y1, z0], lattice[x1, y1, z0], fx)
    c01 = lerp(lattice[x0, y0, z1], lattice[x1, y0, z1], fx)
    c11 = lerp(lattice[x0, y1, z1], lattice[x1, y1, z1], fx)
    return lerp(lerp(c00, c10, fy), lerp(c01, c11, fy), fz)


def _fbm(x, y, z, base_frequency: float, octaves: int, rng: np.random.Generator) -> np.ndarray:
    """Fractal sum of value noise, normalised to about [-0.5, 0.5], of the broadcast shape of x, y, z."""
    total = np.zeros(np.broadcast_shapes(np.shape(x), np.shape(y), np.shape(z)), dtype=x.dtype)
    amplitude, norm = 1.0, 0.0
    for k in range(octaves):
        total += amplitude * (_value_noise(x, y, z, base_frequency * 2.0**k, rng) - 0.5)
        norm += amplitude
        amplitude *= 0.5
    return total / norm


# How the cumulus evolves with its `time` option (frame units per unit time, the frame's longest axis spanning
# [-1, 1]): the erosion and interior noise drift with a slow wind, and the billows rise as they grow.
WIND = (0.12, 0.04, 0.02)
BILLOW_RISE = 0.03
BILLOW_GROWTH = 0.04  # relative growth of each billow's radius per unit time


def cumulus(resolution, seed: int = 7, time: float = 0.0) -> np.ndarray:
    """A fair-weather cumulus: a union of billows stacked into a dome, with smaller billows on the
    upper surface of larger ones (cauliflower tops), a flat base, and soft, noise-eroded edges. At `time` t the
    noise has drifted by WIND t and each billow risen by BILLOW_RISE t and grown by BILLOW_GROWTH t: the same
    cloud at t = 0 (bit for bit), continuous in t, and deterministic for every t."""
    rng = np.random.default_rng(seed)
    x, y, z = _cell_centres(resolution)
    z_half = float(z.max() + (z.max() - z.min()) / (2 * max(resolution[2] - 1, 1)))
    base = -0.55 * z_half  # cloud base height in the frame: the condensation level

    # Primary billows: a ring around a central tower, bigger and higher towards the middle.
    spheres = [(0.0, 0.0, base + 0.22, 0.30), (0.06, 0.03, base + 0.42, 0.22)]  # the central tower
    for k in range(7):
        ang = 2 * np.pi * k / 7 + rng.uniform(-0.3, 0.3)
        dist = rng.uniform(0.32, 0.58)
        r = rng.uniform(0.19, 0.26) * (1.2 - 0.6 * dist)
        spheres.append((dist * np.cos(ang), dist * 0.8 * np.sin(ang), base + 0.5 * r + rng.uniform(0.0, 0.06), r))
    # Smaller billows on the upper hemisphere of the larger ones, twice over (cauliflower tops).
    for scale, count in ((0.5, 8), (0.45, 3)):
        for cx, cy, cz, r in list(spheres):
            if r < 0.06:
                continue
            for _ in range(count):
                phi = rng.uniform(0, 2 * np.pi)
                cos_t = rng.uniform(0.2, 1.0)  # upper hemisphere only: tops bulge, the base stays flat
                sin_t = np.sqrt(1 - cos_t**2)
                rr = r * scale * rng.uniform(0.75, 1.15)
                d = r * 0.9
                spheres.append((cx + d * sin_t * np.cos(phi), cy + d * sin_t * np.sin(phi), cz + d * cos_t, rr))
    if time:
        spheres = [(cx, cy, cz + BILLOW_RISE * time, r * (1.0 + BILLOW_GROWTH * time)) for cx, cy, cz, r in spheres]
    # the noise is sampled where the wind has carried it from, given as axes (see _value_noise)
    ax, ay, az = x[:, :1, :1], y[:1, :, :1], z[:1, :1, :]
    nx, ny, nz = (ax - WIND[0] * time, ay - WIND[1] * time, az - WIND[2] * time) if time else (ax, ay, az)

    # Smooth union of sphere distances (log-sum-exp), evaluated only near each sphere.
    k_smooth = 0.02
    acc = np.zeros_like(x)
    for cx, cy, cz, r in spheres:
        reach = r + 8 * k_smooth
        sl = tuple(_axis_slice(c, reach, a) for c, a in zip((cx, cy, cz), (x[:, 0, 0], y[0, :, 0], z[0, 0, :])))
        d = np.sqrt((x[sl] - cx) ** 2 + (y[sl] - cy) ** 2 + (z[sl] - cz) ** 2) - r
        acc[sl] += np.exp(-d / k_smooth)
    sdf = -k_smooth * np.log(acc + 1e-30)

    # Billowy erosion: fractal displacement, weak at the base, strong on top.
    height = np.clip((z - base) / 0.6, 0.0, 1.0)
    sdf = sdf + (0.03 + 0.05 * height) * _fbm(nx, ny, nz, 4.0, 4, rng)
    # Flat base: a soft cut at the condensation level.
    sdf = np.maximum(sdf, (base - z) * 1.0)

    edge = 0.04  # width of the soft edge, frame units
    t = np.clip(-sdf / edge, 0.0, 1.0)
    density = t * t * (3.0 - 2.0 * t)
    density *= 0.8 + 0.4 * (_fbm(nx, ny, nz, 6.0, 3, rng) + 0.5)  # interior variation, mean about 1
    return np.clip(density, 0.0, None).astype(np.float32)


def _axis_slice(centre: float, reach: float, coords: np.ndarray) -> slice:
    lo = int(np.searchsorted(coords, centre - reach, side="left"))
    hi = int(np.searchsorted(coords, centre + reach, side="right"))
    return slice(lo, max(hi, lo))


def stratus(resolution, seed: int = 3, coverage: float = 0.9) -> np.ndarray:
    """A stratus deck: one layer filling the frame's width, its top and base heights each displaced by its own
    2D fbm (a lumpy top, a flatter, ragged base), broken by holes where a coarse field falls below its
    1 - `coverage` quantile, and faded out near the sides so that no vertical wall of medium meets the box.
    Heights are fractions of the frame's z half-extent, so the layer fills the same share of the grid's height at
    any resolution."""
    if not 0.0 < coverage <= 1.0:
        raise SceneError(f"volume.coverage = {coverage}: must be in (0, 1], the share of the deck that is cloud")
    rng = np.random.default_rng(seed)
    x, y, z = _cell_centres(resolution)
    x2, y2 = x[:, :1, :1], y[:1, :, :1]  # axes (_fbm broadcasts them): the height fields vary in x and y only
    flat = np.zeros((1, 1, 1), np.float32)
    z_half = float(z.max() + (z.max() - z.min()) / (2 * max(resolution[2] - 1, 1)))
    # the 2D fbm's spread is about 0.13 (measured): the top moves by about a quarter of the half-extent, the
    # base by half that
    top = np.minimum(0.4 + 2.0 * _fbm(x2, y2, flat, 3.0, 5, rng), 0.95) * z_half
    base = np.maximum(-0.45 + 1.0 * _fbm(x2, y2, flat, 4.0, 4, rng), -0.95) * z_half
    # The soft edge as a share of the local thickness: a deck is a few voxels thick, a fixed width would eat it.
    thickness = np.maximum(top - base, 1e-6)
    inside = np.minimum(z - base, top - z) / (0.25 * thickness)
    t = np.clip(inside, 0.0, 1.0)
    density = t * t * (3.0 - 2.0 * t)
    # Holes: a coarse 2D field cut softly below its 1 - `coverage` quantile. The quantile is taken on a fixed
    # 128 x 128 probe of the same field (the same lattices: a copy of the generator's state), not on this grid's
    # samples, so that the threshold, and the cloud, do not move with the resolution.
    probe_rng = copy.deepcopy(rng)
    field = _fbm(x2, y2, flat, 2.0, 4, rng)
    if coverage < 1.0:
        half = np.asarray(resolution[:2], np.float64) / max(resolution)
        px, py = np.meshgrid(*[(((np.arange(128) + 0.5) / 128 * 2.0 - 1.0) * h).astype(np.float32) for h in half],
                             indexing="ij")
        threshold = float(np.quantile(_fbm(px, py, np.zeros_like(px), 2.0, 4, probe_rng), 1.0 - coverage))
    else:
        threshold = -np.inf
    cover = np.clip((field - threshold) / 0.04, 0.0, 1.0)
    density *= cover * cover * (3.0 - 2.0 * cover)
    # The sides: the deck thins out over the outer 8% of each horizontal half-extent.
    for c in (x2, y2):
        half = float(np.abs(c).max())
        s = np.clip((half - np.abs(c)) / (0.08 * half), 0.0, 1.0)
        density *= s * s * (3.0 - 2.0 * s)
    density *= 0.8 + 0.4 * (_fbm(x2, y2, z[:1, :1, :], 8.0, 3, rng) + 0.5)  # interior variation, mean about 1
    return np.clip(density, 0.0, None).astype(np.float32)


def homogeneous(resolution, seed: int = 0, density: float = 1.0) -> np.ndarray:
    """Constant density: with clamped trilinear filtering, constant everywhere inside the box."""
    return np.full(tuple(resolution), density, dtype=np.float32)


GENERATORS: dict[str, Generator] = {
    g.name: g
    for g in (
        Generator("cumulus", cumulus, "procedural cumulus (billowy, cauliflower top, flat base), seeded",
                  {"time": (float, 0.0, "time, >= 0: the cloud evolves continuously (drifting noise, rising and "
                                        "growing billows); 0 = the shipped cloud")}),
        Generator("stratus", stratus, "procedural stratus deck (one wide layer, lumpy top, ragged base, holes), "
                  "seeded", {"coverage": (float, 0.9, "about the share of the deck that is cloud, (0, 1]; the "
                                                     "rest are holes")}),
        Generator("homogeneous", homogeneous, "constant density filling the box (Beer-Lambert box, slab)",
                  {"density": (float, 1.0, "density value, >= 0")}),
    )
}
