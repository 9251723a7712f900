"""Multiple scattering: how far each real-time method's approximation of a cloud's brightness is from
Mitsuba's path-traced multiple scattering (docs/design.md §10)."""

from __future__ import annotations

SCENE = "cumulus"

# (setting, overrides): the scene as shipped, another sun and camera, a thinner cloud; each isotropic and
# with Henyey-Greenstein g = 0.8.
_GEOMETRY = {
    "A": [],
    "B": ["sun.direction=[-0.6,0.2,0.77]", "camera.position=[3.5,-2.0,0.6]"],
    "C": ["medium.extinction=8.0"],
}
_PHASE = {"iso": [], "hg": ["medium.phase=\"hg\"", "medium.hg_g=0.8"]}
SETTINGS = {f"{g}-{p}": go + po for g, go in _GEOMETRY.items() for p, po in _PHASE.items()}


def size(quick: bool) -> int:
    return 32 if quick else 64


def reference(quick: bool) -> tuple[str, dict]:
    """Mitsuba multiple scattering, Russian roulette off (the method's default): at 64x64 and 4096 spp
    its noise is about 1.4% (5.7% at 256 spp, falling as 1 / sqrt(spp)), small beside the errors measured."""
    return "mitsuba", {"scattering": "multiple", "spp": 256 if quick else 4096}


def overrides(setting: str, quick: bool) -> list[str]:
    n = size(quick)
    return [f"camera.resolution=[{n},{n}]", *SETTINGS[setting]]
