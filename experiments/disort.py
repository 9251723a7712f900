"""DISORT's test problem 3 (van de Hulst 1980, table 37; Stamnes et al.'s DISORT test suite), an external check of
multiple scattering with a forward-peaked phase (issue 34): a plane-parallel slab, Henyey-Greenstein g = 0.75,
albedo 1, a beam at mu0 = 1 of flux pi, no ground, optical depth 1 and 8. `TABLE` holds its intensities; the
values are DISORT's own 16-stream answer: at tau = 1, mu = 1 an independent Monte Carlo of the slab gives 0.0390,
1.4% below it (issue 34 says 1.3%, against the rounded 0.0395).

The scene (`slab_scene`): the slab 1 thick and 200 wide (its sides 100 optical depths of tau = 1 away), the sun at
the zenith with irradiance pi (the beam's flux through a horizontal plane), a camera 20 away with a 0.5-degree
field of view, near-orthographic, looking at the middle of the top face (mu > 0: upward intensity) or of the
bottom face (mu < 0: diffuse downward intensity; the sun is a directional light, a delta no camera ray hits, so a
camera below sees only the diffuse light)."""

from __future__ import annotations

import math

import numpy as np

G = 0.75
# (tau, mu): the intensity; mu > 0 upward at the top, mu < 0 diffuse downward at the bottom
TABLE = {(1.0, 0.1): 0.151159, (1.0, 0.5): 0.101103, (1.0, 1.0): 0.0395460,
         (1.0, -1.0): 3.05855, (1.0, -0.5): 0.266648, (1.0, -0.1): 0.213750,
         (8.0, 0.1): 0.379740, (8.0, 0.5): 0.519598, (8.0, 1.0): 0.493302,
         (8.0, -1.0): 0.669581, (8.0, -0.5): 0.422350, (8.0, -0.1): 0.236362}
# the value the table's own accuracy limits: an independent Monte Carlo is 1.4% below DISORT there
LOOSE = {(1.0, 1.0): 0.02}
HALF_WIDTH, DISTANCE, FOV, PIXELS = 100.0, 20.0, 0.5, 8


def slab_scene(tau: float, mu: float, g: float = G, resolution=(1, 1, 1)):
    """The slab and its camera for one value; `resolution`, of a homogeneous grid, matters only to a method that
    solves on the voxels' grid (diffusion: cells of 2 voxels on every axis; a GL method on this slab is not yet
    measured: a grid fine enough across its thickness has cells 100 times wider than thick, and the solve there
    ends above its tolerance)."""
    from cloudbench.scene import scene_from_dict

    face = np.array([0.0, 0.0, 1.0 if mu > 0 else 0.0])
    eye = face + DISTANCE * np.array([math.sqrt(1.0 - mu * mu), 0.0, mu])
    doc = {"description": f"DISORT test problem 3, tau = {tau:g}, mu = {mu:g}",
           "volume": {"generator": "homogeneous", "resolution": list(resolution),
                      "box_min": [-HALF_WIDTH, -HALF_WIDTH, 0.0], "box_max": [HALF_WIDTH, HALF_WIDTH, 1.0]},
           "medium": {"extinction": tau, "albedo": 1.0, "phase": "hg", "hg_g": g},
           "sun": {"direction": [0.0, 0.0, 1.0], "irradiance": math.pi},
           "camera": {"position": eye.tolist(), "look_at": face.tolist(), "up": [0.0, 1.0, 0.0], "fov": FOV,
                      "resolution": [PIXELS, PIXELS]}}
    return scene_from_dict(doc, name=f"disort_tau{tau:g}_mu{mu:g}")


def mitsuba_intensity(tau: float, mu: float, spp: int, g: float = G, seed: int = 0) -> tuple[float, float]:
    """Mitsuba multiple's intensity: (the mean radiance over the pixels, its standard error from their spread)."""
    from cloudbench.method import render
    from cloudbench.plugins import get_method

    r = render(get_method("mitsuba"), slab_scene(tau, mu, g), {"scattering": "multiple", "spp": spp, "seed": seed})
    values = r.radiance[..., 0].ravel().astype(np.float64)
    return float(values.mean()), float(values.std(ddof=1) / math.sqrt(values.size))

