"""`mitsuba`: Mitsuba 3 volumetric path tracing, the ground truth.

The scene maps one to one: the density grid becomes a `gridvolume` (indexed
[z, y, x], cell-centred, trilinear, clamped) scaled by the extinction, inside
a `cube` with a `null` BSDF; the sun a `directional` emitter (its `direction`
is the way light travels, so minus ours); the camera a `perspective` sensor
with a box pixel filter. Single scattering is `max_depth = 2`: one scattering
event plus the emitter sample from it. That value is not assumed; the test
suite checks depths 1, 2, 3 against the analytic slab.

Multiple scattering runs with Russian roulette off (`rr_depth = 0`): at albedo 0.99 roulette from depth 5
multiplies a surviving path's throughput by 0.99 / 0.95 per event, and the image is fireflies (5.5%
noise at 8192 spp on cumulus, one pixel 3.76 against about 0.43, measured); without it the noise falls
as 1 / sqrt(spp) at 1.2x the time per sample. Depth is capped at MULTIPLE_DEPTH, which no path at these
albedos reaches.

View transmittance comes from the film's alpha channel: with no environment
emitter, alpha = 1 - T per sample (a Bernoulli estimate, so it carries noise).

The noise estimate (`estimate_noise`) renders a second estimate as four quarter-spp seeds: the noise of
one image is |first - second| / sqrt(2), and the four quarters say whether it falls as 1 / sqrt(spp) and
whether a few pixels carry it (a heavy tail); either is a warning in the stats, not a small number.
"""

from __future__ import annotations

import warnings

import numpy as np

from cloudbench.env import import_mitsuba
from cloudbench.errors import EnvironmentError_
from cloudbench.method import Method, Param, ReferenceImage, Refusal, render

# The camera ray is re-spawned at the null boundary a little past it, skipping a thin layer of medium
# (measured 0.8% low on a dense slab). A boundary cube 2% larger than the grid box moves that layer
# into vacuum; the medium itself still ends at the grid box.
_BOUNDARY_MARGIN = 0.02


# Delta tracking takes about (max sigma_t x path length) majorant steps per ray: past this it would run
# for hours on a 2-core machine, so such a scene is refused before rendering.
MAX_MAJORANT_DEPTH = 2e4
MULTIPLE_DEPTH = 1 << 16  # "all orders": volpath's max_depth for multiple scattering

# Heavy-tail and scaling checks of the noise estimate (noise_statistics): with 1 / sqrt(spp) noise a quarter
# of the samples has twice the noise; Gaussian pixel noise puts about 1% of the squared difference in the
# largest 0.1% of pixels (inhomogeneous images more), fireflies most of it.
SPP_SCALING_RANGE = (1.5, 2.7)
TAIL_SHARE_LIMIT = 0.25


def _pick_variant(wanted: str) -> str:
    if wanted != "auto":
        return wanted
    import drjit as dr

    return "cuda_ad_rgb" if dr.has_backend(dr.JitBackend.CUDA) else "llvm_ad_rgb"


class MitsubaVolpath(Method):
    name = "mitsuba"
    summary = "Mitsuba 3 volpath path tracer: single or multiple scattering ground truth"
    kind = "path_tracer"
    reference_params = {"spp": 1024}  # a sweep's reference: noise about 1/4 of the default 64 spp
    refusals = {
        "stiff_majorant": f"max sigma_t x box diagonal above {MAX_MAJORANT_DEPTH:g} majorant steps per ray: "
                          "delta tracking would not finish in reasonable time",
        "camera_in_medium": "camera inside the volume box or its boundary margin: in-medium cameras are not "
                            "verified against the quadrature",
    }
    params = (
        Param("scattering", str, "single", "single = one scattering event; multiple = all orders",
              choices=("single", "multiple")),
        Param("spp", int, 64, "samples per pixel", lo=1, hi=1 << 20),
        Param("seed", int, 0, "sampler seed", lo=0, hi=2**31 - 1),
        Param("max_depth", int, 0, "override volpath max_depth (0 = from scattering: 2 single, "
              f"{MULTIPLE_DEPTH} multiple; -1 unlimited)", lo=-1, hi=1 << 16),
        Param("rr_depth", int, 0, "Russian roulette from this depth; 0 = off (rr_depth above max_depth): with "
              "roulette at albedo 0.99 the multiple-scattering image is fireflies", lo=0, hi=1 << 16),
        Param("estimate_noise", bool, False, "render a second seed and report the noise floor (stats)"),
        Param("variant", str, "auto", "Mitsuba variant", choices=("auto", "llvm_ad_rgb", "cuda_ad_rgb")),
    )

    def depth(self) -> int:
        if self.p["max_depth"] != 0:
            return self.p["max_depth"]
        return 2 if self.p["scattering"] == "single" else MULTIPLE_DEPTH

    def rr_depth(self) -> int:
        return self.p["rr_depth"] or max(self.depth(), MULTIPLE_DEPTH) + 1

    def refuse(self) -> Refusal | None:
        s = self.scene
        depth = s.medium.extinction * float(s.density.max()) * float(np.linalg.norm(s.box_max - s.box_min))
        if depth > MAX_MAJORANT_DEPTH:
            return Refusal("stiff_majorant", f"scene {s.name!r}: max sigma_t x box diagonal = {depth:.3g} majorant "
                           f"steps per ray (limit {MAX_MAJORANT_DEPTH:g}); delta tracking would not finish in "
                           f"reasonable time")
        margin = (s.box_max - s.box_min) * _BOUNDARY_MARGIN / 2
        if np.all(s.camera.position > s.box_min - margin) and np.all(s.camera.position < s.box_max + margin):
            # Giving the sensor the medium is the documented way, but on a dense box it gave 1.8x the
            # quadrature's radiance with fireflies (extinction 20, max_depth 2): refused until understood.
            return Refusal("camera_in_medium", f"scene {s.name!r}: camera.position = {s.camera.position.tolist()} "
                           f"is inside the volume box (or its boundary margin); in-medium cameras are not verified "
                           f"for Mitsuba here")
        return None

    @classmethod
    def session(cls):
        mi = import_mitsuba()  # a missing Mitsuba or LLVM fails the run here, before any work
        variant = _pick_variant("auto")
        try:
            mi.set_variant(variant)
        except (ImportError, AttributeError, RuntimeError) as exc:
            raise EnvironmentError_(f"method mitsuba: variant {variant!r} is not usable here ({exc})") from None
        return super().session()

    @classmethod
    def reference(cls, scene, params: dict) -> ReferenceImage:
        """The image at `params`, its noise floor from a second seed."""
        r = render(cls, scene, {**params, "estimate_noise": True})
        stats = {k: r.stats[k] for k in ("noise_rel_l2", "spp_scaling", "tail_share", "noise_warning", "max_depth",
                                         "rr_depth") if k in r.stats}
        if "noise_warning" in stats:
            warnings.warn(f"mitsuba reference of scene {scene.name!r}: {stats['noise_warning']}", stacklevel=2)
        return ReferenceImage(r.radiance, r.transmittance, r.stats["noise_rel_l2"], r.timings, stats)

    def setup(self):
        mi = import_mitsuba()
        variant = _pick_variant(self.p["variant"])
        try:
            mi.set_variant(variant)
        except (ImportError, AttributeError, RuntimeError) as exc:
            raise EnvironmentError_(f"method mitsuba: variant {variant!r} is not usable here ({exc})") from None
        self.mi, self.variant = mi, variant
        self.mi_scene = mi.load_dict(self.scene_dict())
        self.memory["density_grid"] = self.scene.density.nbytes
        self.passes.append(f"volpath(max_depth={self.depth()})")

    def scene_dict(self) -> dict:
        mi, s, cam = self.mi, self.scene, self.scene.camera
        T = mi.ScalarTransform4f
        size = s.box_max - s.box_min
        centre = (s.box_max + s.box_min) / 2
        grid_to_world = T().translate(s.box_min.tolist()).scale(size.tolist())  # unit cube -> box
        cube_to_world = T().translate(centre.tolist()).scale((size / 2 * (1 + _BOUNDARY_MARGIN)).tolist())
        zyx = np.ascontiguousarray(s.density.transpose(2, 1, 0))[..., None]
        phase = {"type": "isotropic"} if s.medium.phase == "isotropic" else {"type": "hg", "g": s.medium.hg_g}
        medium = {
            "type": "heterogeneous",
            "albedo": {"type": "rgb", "value": s.medium.albedo.tolist()},
            "sigma_t": {"type": "gridvolume", "grid": mi.VolumeGrid(zyx), "to_world": grid_to_world,
                        "filter_type": "trilinear"},
            "scale": float(s.medium.extinction),
            "phase": phase,
        }
        doc = {
            "type": "scene",
            # rr_depth above max_depth unless asked: roulette adds noise, and fireflies at high albedo
            "integrator": {"type": "volpath", "max_depth": self.depth(), "rr_depth": self.rr_depth()},
            "sensor": {
                "type": "perspective", "fov_axis": "y", "fov": float(cam.fov),
                "to_world": T().look_at(origin=cam.position.tolist(), target=cam.look_at.tolist(),
                                        up=cam.up.tolist()),
                "film": {"type": "hdrfilm", "width": cam.width, "height": cam.height, "pixel_format": "rgba",
                         "rfilter": {"type": "box"}, "sample_border": False},
                "sampler": {"type": "independent", "sample_count": self.p["spp"]},
            },
            "volume": {"type": "cube", "to_world": cube_to_world, "bsdf": {"type": "null"}, "interior": medium},
        }
        if s.sun is not None:
            doc["sun"] = {"type": "directional", "direction": (-s.sun.direction).tolist(),
                          "irradiance": {"type": "rgb", "value": s.sun.irradiance.tolist()}}
        return doc

    def _render(self, seed: int):
        img = np.array(self.mi.render(self.mi_scene, spp=self.p["spp"], seed=seed), dtype=np.float32)
        if img.ndim != 3 or img.shape[2] != 4:
            raise RuntimeError(f"mitsuba returned an image of shape {img.shape}, expected (h, w, 4)")
        return img[..., :3], np.clip(1.0 - img[..., 3], 0.0, 1.0)

    def frame(self):
        self.images = self._render(self.p["seed"])

    def noise_floor(self, first: np.ndarray) -> dict:
        """Noise of one render from a second estimate made of four quarter-spp seeds (noise_statistics)."""
        if self.p["spp"] < 4:
            quarters = [self._render(self.p["seed"] + 1)[0]]
        else:
            saved = self.p["spp"]
            self.p["spp"] = saved // 4
            try:
                quarters = [self._render(self.p["seed"] + 1 + k)[0] for k in range(4)]
            finally:
                self.p["spp"] = saved
        return noise_statistics(first, quarters, saved_spp_ratio(self.p["spp"]))

    def extra_stats(self):
        out = {"renderer": f"Mitsuba {self.mi.__version__} ({self.variant})", "max_depth": self.depth(),
               "rr_depth": self.rr_depth()}
        if self.p["estimate_noise"] and self.images is not None:
            out.update(self.noise_floor(self.images[0]))
        return out


def saved_spp_ratio(spp: int) -> float:
    """spp of the first image over that of a quarter (4 unless spp is not a multiple of 4)."""
    return spp / max(spp // 4, 1)


def noise_statistics(first: np.ndarray, quarters: list, quarter_ratio: float = 4.0) -> dict:
    """The noise of `first` from a second, independent estimate: the mean of `quarters` (four renders of a
    quarter of first's samples each, or one render of as many). Returns noise_rel_l2 (||first - second||
    / sqrt(2) over ||first||), noise_rmse, and with four quarters spp_scaling (noise of a quarter over
    noise of first: 2 for 1 / sqrt(spp)), tail_share (the share of ||first - second||^2 in the largest 0.1%
    of pixels) and noise_warning where either says the number is not to be trusted."""
    first = np.asarray(first, np.float64)
    second = np.mean([np.asarray(q, np.float64) for q in quarters], axis=0)
    diff = (first - second) / np.sqrt(2.0)
    norm = float(np.linalg.norm(first))
    out = {"noise_rel_l2": float(np.linalg.norm(diff) / norm) if norm > 0 else 0.0,
           "noise_rmse": float(np.sqrt(np.mean(diff**2)))}
    if len(quarters) != 4 or norm == 0:
        return out
    q = [np.asarray(x, np.float64) for x in quarters]
    quarter_noise = np.sqrt((np.sum((q[0] - q[1]) ** 2) + np.sum((q[2] - q[3]) ** 2)) / 4.0)
    one_noise = float(np.linalg.norm(diff))
    scaling = float(quarter_noise / one_noise) if one_noise > 0 else float("nan")
    per_pixel = np.sum(diff**2, axis=-1).ravel() if diff.ndim == 3 else (diff**2).ravel()
    top = max(1, per_pixel.size // 1000)
    tail = float(np.sort(per_pixel)[-top:].sum() / per_pixel.sum()) if per_pixel.sum() > 0 else 0.0
    out.update(spp_scaling=scaling, tail_share=tail)
    expected = float(np.sqrt(quarter_ratio))
    low, high = (r * expected / 2.0 for r in SPP_SCALING_RANGE)
    problems = []
    if not low <= scaling <= high:
        problems.append(f"noise of a quarter of the samples is {scaling:.2f}x that of all, not {expected:.2f}x "
                        f"(1 / sqrt(spp))")
    if tail > TAIL_SHARE_LIMIT:
        problems.append(f"the largest {top} pixel differences carry {tail:.0%} of the noise (a heavy tail: "
                        f"fireflies)")
    if problems:
        out["noise_warning"] = "; ".join(problems)
    return out
