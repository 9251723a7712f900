"""What the experiment declarations share: image sizes, sun placement, and the slice methods."""

from __future__ import annotations

import math

import numpy as np

from cloudbench import plugins


def slice_methods() -> list[str]:
    """Every registered slice method, in registry order."""
    return plugins.method_names(kind="slice", builtin=True)


REALTIME_KINDS = ("slice", "march")

def quadrature(quick: bool) -> tuple[str, dict]:
    """The quadrature at its finest step without its h, h/2, h/4 error estimate (a quarter of the time saved;
    `reference_noise` is then NaN, not a number nobody computed): the reference of every experiment whose report
    does not read the estimate. fig4 and error_vs_time show it and keep the default.

    The quick runs (CI) take a step and a sun step half the auto ones (refine 2) instead of a quarter: a quarter of
    the time, since every view step marches the sun, and 6.1e-5 from refine 8 on cumulus, 6.5e-5 on the stratus
    deck, 1.2e-5 dense (64x64; refine 4: 1.5e-5, 1.2e-5, 4.5e-6; measured), far below the 1e-3 and more the quick
    runs' rows are judged at."""
    return "reference", {"error_estimate": False, **({"refine": 2} if quick else {})}


QUADRATURE = quadrature(False)  # the full runs'


def mitsuba_multiple(quick: bool) -> tuple[str, dict]:
    """Mitsuba multiple scattering, Russian roulette off (the method's default): the reference of a method whose
    image models every order (`Method.transport`). At 64x64 and 4096 spp its noise is 1.4% isotropic and about 5%
    with g = 0.8 (forward scattering makes the sun's sample noisier)."""
    return "mitsuba", {"scattering": "multiple", "spp": 256 if quick else 4096}


def reference_for(method: str, quick: bool) -> tuple[str, dict]:
    """What `method` at its defaults (and pinned parameters) is scored against: the quadrature where it models
    single scattering, Mitsuba's multiple scattering where it models every order."""
    cls = plugins.get_method(method)
    return quadrature(quick) if cls.transport(cls.resolve_params({})) == "single" else mitsuba_multiple(quick)


def realtime_methods() -> list[str]:
    """The real-time GL methods, slice methods and ray marchers, in registry order."""
    return [m for m in plugins.method_names(builtin=True) if plugins.get_method(m).kind in REALTIME_KINDS]


# The ray marcher as games ship it (docs/design.md §9): empty-space skipping and a sun march of 20 quadratic
# intervals (shorter near the sample), at fig4's size 0.25% rel-L2 against 0.32% for 32 equal ones; fig4 runs it
# at 128 view steps beside the 200-step march of before, error_vs_time over the view steps
SHIPPED_MARCH = {"skip": "occupancy", "light_spacing": "quadratic", "light_steps": 20}


def sampling(method: str, n: int) -> dict:
    """The parameters giving `method` n samples along a ray: slices (and light slices), or march steps."""
    return plugins.get_method(method).sampling(n)


def resolution(quick: bool, full: int = 256, small: int = 64) -> str:
    n = small if quick else full
    return f"camera.resolution=[{n},{n}]"


def sun_at_angle(scene_name: str, angle_deg: float, overrides=()) -> str:
    """Override placing the sun at `angle_deg` between v (toward the eye) and l (toward the sun), tilted
    upward from the view axis: 0 = sun behind the viewer, 180 = sun straight ahead, 90 = the case switch."""
    from cloudbench.scene import load_scene

    v = load_scene(scene_name, list(overrides)).camera.view_vector
    up = np.array([0.0, 0.0, 1.0]) - v[2] * v
    up /= np.linalg.norm(up)
    a = math.radians(angle_deg)
    l = math.cos(a) * v + math.sin(a) * up
    return f"sun.direction=[{l[0]:.9f},{l[1]:.9f},{l[2]:.9f}]"
