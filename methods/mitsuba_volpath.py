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
emitter, alpha = 1 - T per sample (a Bernoulli estimate, so it carries noise),
and T = 1 - alpha is returned unclipped.

The noise estimate (`estimate_noise`) renders a second estimate as four quarter-spp seeds: the noise of
one image is |first - second| / sqrt(2), and the four quarters say whether it falls as 1 / sqrt(spp) and
whether a few pixels carry it (a heavy tail); either is a warning in the stats, not a small number.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from cloudbench.env import import_drjit, import_mitsuba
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
# Seeds a frame draws from: its render and its noise estimate's four quarters (seed, seed + 1 .. seed + 4). Frame f
# of a sequence starts at seed + SEEDS_PER_FRAME f (`frame_seed`), so no two frames share a draw.
SEEDS_PER_FRAME = 5


def _phase_plugin(medium) -> dict:
    """The medium's phase function as Mitsuba's: isotropic, hg, or for two_hg a blendphase of two hg lobes,
    whose `weight` is the second phase's, for mie a tabphase of the very table (regular cosines on [-1, 1], linear
    between: tests/test_references.py evaluates each against Medium.phase_value, and samples the table)."""
    if medium.phase == "mie":  # nine digits: float32's rounding and more, 2.6 MB of text for 2^18 + 1 values
        return {"type": "tabphase", "values": ",".join(f"{v:.9g}" for v in medium.mie_table.values)}
    if medium.phase == "isotropic":
        return {"type": "isotropic"}
    if medium.phase == "hg":
        return {"type": "hg", "g": float(medium.hg_g)}
    return {"type": "blendphase", "weight": 1.0 - float(medium.hg_weight),
            "phase1": {"type": "hg", "g": float(medium.hg_g)}, "phase2": {"type": "hg", "g": float(medium.hg_g2)}}


def frame_seed(seed: int, frame: int) -> int:
    """Frame `frame`'s first seed, for a render of the frame in its sequence or alone (`--frame K`), an export of it
    and the reference cache's key alike: the one place the per-frame seeds are made."""
    return seed + SEEDS_PER_FRAME * frame


def _pick_variant(wanted: str) -> str:
    if wanted != "auto":
        return wanted
    dr = import_drjit()  # LLVM configured first: the reference cache asks this before Mitsuba is imported

    return "cuda_ad_rgb" if dr.has_backend(dr.JitBackend.CUDA) else "llvm_ad_rgb"


def _set_variant(mi, wanted: str) -> str:
    variant = _pick_variant(wanted)
    try:
        mi.set_variant(variant)
    except (ImportError, AttributeError, RuntimeError) as exc:
        raise EnvironmentError_(f"method mitsuba: variant {variant!r} is not usable here ({exc})") from None
    return variant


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
        _set_variant(import_mitsuba(), "auto")  # a missing Mitsuba or LLVM fails the run here, before any work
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

    sequence_frame = 0  # how many updates led to this frame: which frame it is where its scene does not say

    def update(self, scene):
        """A sequence's next frame: set up again (the default update), drawing from that frame's own seeds, so
        that the frames are independent draws of the noise, as a path tracer's animation is, and not one noise
        pattern that a still camera would hold in place (a flicker the temporal error would not see)."""
        frame = self.frame_index() + 1
        super().update(scene)
        self.sequence_frame = frame

    def frame_index(self) -> int:
        """Which frame of its sequence this is: the scene's own index where it has one (a frame of an animated
        file, rendered in its sequence or alone: frame K is the same image either way), else the updates counted
        (a sequence of scenes made one by one)."""
        return self.sequence_frame if self.scene.frame is None else self.scene.frame

    def seed(self) -> int:
        """This frame's first seed (its render's; the noise estimate's quarters take the next four)."""
        return frame_seed(self.p["seed"], self.frame_index())

    @classmethod
    def key_params(cls, scene, params: dict) -> dict:
        """What decides the image besides the scene's content and the code, for the reference cache's key: the
        variant "auto" resolves to here (LLVM and CUDA round differently), and the first seed of the scene's frame
        (frame K at seed 0 is the draw of a static render at seed 5K)."""
        try:
            variant = _pick_variant(params["variant"])
        except ImportError:  # no Dr.Jit here: nothing of this variant was rendered here either
            variant = params["variant"]
        return {**params, "variant": variant, "seed": frame_seed(params["seed"], scene.frame or 0)}

    def setup(self):
        mi = import_mitsuba()
        self.mi, self.variant = mi, _set_variant(mi, self.p["variant"])
        self.mi_scene = mi.load_dict(_resolved(mi, self.scene_dict()))
        self.memory["density_grid"] = self.scene.density.nbytes
        self.passes.append(f"volpath(max_depth={self.depth()})")

    def scene_dict(self, volume_file: str | None = None) -> dict:
        """The scene as a Mitsuba dictionary, with its transforms as `_Ops` (resolve with `_resolved`). With
        `volume_file` the grid is read from that .vol file (an export), else handed over in memory."""
        s, cam = self.scene, self.scene.camera
        size = s.box_max - s.box_min
        centre = (s.box_max + s.box_min) / 2
        grid_to_world = _Ops(("scale", size.tolist()), ("translate", s.box_min.tolist()))  # unit cube -> box
        cube_to_world = _Ops(("scale", (size / 2 * (1 + _BOUNDARY_MARGIN)).tolist()), ("translate", centre.tolist()))
        if volume_file is None:
            zyx = np.ascontiguousarray(s.density.transpose(2, 1, 0))[..., None]
            grid = {"grid": self.mi.VolumeGrid(zyx)}
        else:
            grid = {"filename": volume_file}
        phase = _phase_plugin(s.medium)
        medium = {
            "type": "heterogeneous",
            "albedo": {"type": "rgb", "value": s.medium.albedo.tolist()},
            "sigma_t": {"type": "gridvolume", **grid, "to_world": grid_to_world, "filter_type": "trilinear"},
            "scale": float(s.medium.extinction),
            "phase": phase,
        }
        doc = {
            "type": "scene",
            # rr_depth above max_depth unless asked: roulette adds noise, and fireflies at high albedo
            "integrator": {"type": "volpath", "max_depth": self.depth(), "rr_depth": self.rr_depth()},
            "sensor": {
                "type": "perspective", "fov_axis": "y", "fov": float(cam.fov),
                "to_world": _Ops(("lookat", cam.position.tolist(), cam.look_at.tolist(), cam.up.tolist())),
                # float32 so that an EXR the stock `mitsuba` writes holds the same numbers (float16 by default)
                "film": {"type": "hdrfilm", "width": cam.width, "height": cam.height, "pixel_format": "rgba",
                         "component_format": "float32", "rfilter": {"type": "box"}, "sample_border": False},
                # mi.render adds its seed to the sampler's: frame() passes the seed, an export stores it here
                "sampler": {"type": "independent", "sample_count": self.p["spp"],
                            "seed": 0 if volume_file is None else self.seed()},
            },
            "volume": {"type": "cube", "to_world": cube_to_world, "bsdf": {"type": "null"}, "interior": medium},
        }
        if s.sun is not None:
            doc["sun"] = {"type": "directional", "direction": (-s.sun.direction).tolist(),
                          "irradiance": {"type": "rgb", "value": s.sun.irradiance.tolist()}}
        return doc

    export_format = "mitsuba"

    def export(self, target) -> list[str]:
        """scene.xml and density.vol: stock `mitsuba scene.xml` (or `mi.load_file`, then `mi.render` with its
        default seed) renders the image this method renders with the same parameters, bit for bit."""
        from cloudbench.scene.volumes import write_vol

        mi = import_mitsuba()
        self.mi, self.variant = mi, _set_variant(mi, self.p["variant"])
        s = self.scene
        write_vol(target.path("density.vol"), s.density, s.box_min, s.box_max)
        target.path("scene.xml").write_text(_xml(mi, self.variant, self.scene_dict(volume_file="density.vol")))
        return ["scene.xml", "density.vol"]

    def _render(self, seed: int):
        img = np.array(self.mi.render(self.mi_scene, spp=self.p["spp"], seed=seed), dtype=np.float32)
        if img.ndim != 3 or img.shape[2] != 4:
            raise RuntimeError(f"mitsuba returned an image of shape {img.shape}, expected (h, w, 4)")
        # T = 1 - alpha as computed, not clipped to [0, 1]: the image is scored as it is (as radiance is), so
        # an alpha outside [0, 1] (a film, filter or integrator change) shows in the row's metrics instead of
        # being hidden
        return img[..., :3], 1.0 - img[..., 3]

    def frame(self):
        self.images = self._render(self.seed())

    def noise_floor(self, first: np.ndarray) -> dict:
        """Noise of one render from a second estimate made of four quarter-spp seeds (noise_statistics)."""
        if self.p["spp"] < 4:
            quarters = [self._render(self.seed() + 1)[0]]
        else:
            saved = self.p["spp"]
            self.p["spp"] = saved // 4
            try:
                quarters = [self._render(self.seed() + 1 + k)[0] for k in range(4)]
            finally:
                self.p["spp"] = saved
        return noise_statistics(first, quarters, saved_spp_ratio(self.p["spp"]))

    def extra_stats(self):
        out = {"renderer": f"Mitsuba {self.mi.__version__} ({self.variant})", "max_depth": self.depth(),
               "rr_depth": self.rr_depth(), "seed": self.seed()}
        if self.p["estimate_noise"] and self.images is not None:
            out.update(self.noise_floor(self.images[0]))
        return out


class _Ops(tuple):
    """A transform as its operations, applied first to last: ("scale", xyz), ("translate", xyz) or ("lookat",
    origin, target, up). One description for both consumers: `_resolved` builds the transform that `load_dict`
    takes, and `_xml` writes the same operations, because Mitsuba's XML writer prints a transform decomposed
    from its float32 matrix (a lookat re-derived from it), and the scene read back differs in the last bits
    (1.6e-7 in radiance at 8x8, measured)."""

    def __new__(cls, *ops):
        return super().__new__(cls, ops)

    def scalar(self, mi):
        # in double, as Mitsuba's XML parser composes them (float32 composition differs in the last bits)
        t = mi.ScalarTransform4d()
        for op, *args in reversed(self):  # T().translate(a).scale(b) scales first: chain in reverse
            if op == "lookat":
                origin, target, up = args
                t = t.look_at(origin=origin, target=target, up=up)
            else:
                t = getattr(t, op)(args[0])
        return t

    def xml(self, element) -> None:
        import xml.etree.ElementTree as ET

        def vec(v):
            return ", ".join(repr(float(x)) for x in v)

        for op, *args in self:
            if op == "lookat":
                ET.SubElement(element, "lookat", origin=vec(args[0]), target=vec(args[1]), up=vec(args[2]))
            else:
                ET.SubElement(element, op, value=vec(args[0]))


def _resolved(mi, doc):
    """The dictionary with every `_Ops` made a ScalarTransform4f, for `mi.load_dict`."""
    if isinstance(doc, _Ops):
        return doc.scalar(mi)
    if isinstance(doc, dict):
        return {k: _resolved(mi, v) for k, v in doc.items()}
    return doc


def _xml(mi, variant: str, doc: dict) -> str:
    """Mitsuba's own XML for the dictionary (mi.parser), with each transform written as its operations."""
    import xml.etree.ElementTree as ET

    state = mi.parser.parse_dict(mi.parser.ParserConfig(variant), _resolved(mi, doc))
    root = ET.fromstring(mi.parser.write_string(state))

    def fix(element, node: dict) -> None:
        for child in element:
            value = node.get(child.get("name"))
            if child.tag == "transform" and isinstance(value, _Ops):
                for old in list(child):
                    child.remove(old)
                value.xml(child)
            elif isinstance(value, dict):
                fix(child, value)

    fix(root, doc)
    ET.indent(root)
    return ET.tostring(root, encoding="unicode") + "\n"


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
    # a black image has no noise to measure (0); a non-finite one no noise that means anything (NaN, never 0)
    noise = float(np.linalg.norm(diff) / norm) if norm > 0 else (0.0 if norm == 0 else math.nan)
    out = {"noise_rel_l2": noise, "noise_rmse": float(np.sqrt(np.mean(diff**2)))}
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
