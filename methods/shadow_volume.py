"""A light-space cache of the sun's transmittance on a grid that a method may build once, in set-up, where the sun
is static (`cache_shadow_volume`): Behrens-Ratering's shadow volume, the ray marcher's light volume. The method
declares the cache (its dependencies for sequences, docs/design.md §16), reports its build time and builds as row
columns of their own (`shadow_volume_ms`; `shadow_volume_builds` is a stat) and sets `volume_built`."""

from __future__ import annotations

# the sun's transmittance on a grid depends on the sun, the density and the medium
CACHE = {"shadow_volume": ("sun", "volume", "medium")}


class ShadowVolumeCache:
    """Mixed into a GLMethod whose `setup` calls `reset_shadow_volume` and whose builds count
    `shadow_volume_builds` and set `volume_built`."""

    def reset_shadow_volume(self) -> None:
        self.shadow_volume_ms: float | None = None
        self.shadow_volume_builds = 0

    def cache_built(self, name: str) -> bool:
        if name == "shadow_volume":
            return bool(getattr(self, "volume_built", False))
        return super().cache_built(name)

    def unchanged(self) -> None:
        super().unchanged()
        self.reset_shadow_volume()

    def extra_stats(self):
        return {**super().extra_stats(), "shadow_volume_builds": self.shadow_volume_builds}

    def extra_timings(self):
        return {**super().extra_timings(), "shadow_volume_ms": self.shadow_volume_ms}

    def columns(self):
        return (*super().columns(), "shadow_volume_ms")
