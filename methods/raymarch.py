"""`raymarch`: GPU ray marching, the method real-time renderers use today (docs/design.md §9).

One full-screen pass: per pixel the view ray is clipped to the occupied box and its chord marched front to
back in `steps` equal intervals, so every ray samples the medium it crosses `steps` times (a slice method's
ray crosses at most `slices` slices: at equal counts the march is at least as fine on every ray). Each
interval is composited with the slice methods' own per-sample rule (shared shader code): with `exact` the
extinction and the sun's transmittance are read at the interval's midpoint and the view step is integrated
exactly (Hillaire 2016's energy-conserving step), second order in h; `exact_step` and `riemann` read them at
the interval's start. The sun's transmittance comes from a secondary march toward the sun (`shadow=march`,
`light_steps` midpoint samples to the occupied box's exit) or from a light-transmittance volume
(`shadow=volume`) built on the GPU one layer at a time each frame (`cache_shadow_volume`: once, in set-up) and
read trilinearly. Where the density is zero nothing is marched toward the sun (exact: such an interval neither
attenuates nor scatters). Marches stop once their transmittance is below `min_transmittance`; the bias that
adds is bounded and reported.
"""

from __future__ import annotations

import math

import numpy as np

from cloudbench.method import Param, Search

from . import gl
from .gl_method import GL_PARAMS, ORDER, GLMethod
from .light_model import LIGHT_PARAMS, octave_label
from .shadow_volume import CACHE as SHADOW_VOLUME_CACHE
from .shadow_volume import ShadowVolumeCache

# the light volume's image format per `precision` and channels (one, or one per octave)
_IMAGE_FORMAT = {(8, 1): "r8", (16, 1): "r16f", (32, 1): "r32f", (8, 4): "rgba8", (16, 4): "rgba16f",
                 (32, 4): "rgba32f"}
# The auto light volume takes the density grid's resolution, but no fewer texels than this on any axis:
# trilinear transmittance over grid-sized texels is 24% off on a 5x4x3 grid (convention_grid, relative L2,
# measured), 0.6% at 64 texels; a thin slab (2x2x2 grid, 0.2 thick) needs them across its thickness.
LIGHT_VOLUME_MIN = 64
OCCUPANCY_UNIT = 3  # texture unit of the occupancy grid (0 density, 1 light volume, 2 a split march's state)
# what the occupancy grid depends on: the density alone (a volume update rebuilds it; docs/design.md §16)
OCCUPANCY_CACHE = {"occupancy": ("volume",)}
FRESH_UNIT, HISTORY_UNIT = 4, 5  # temporal amortisation: this frame's marched pixels, the previous frame's image
# The pixel each frame marches in its block, frame k taking entry k mod n (a sequence's first frame marches all):
# each order visits every pixel of the block once per cycle, spread out as a Bayer matrix spreads its thresholds.
BLOCK_ORDER = {2: ((0, 0), (1, 1), (1, 0), (0, 1)),
               4: ((0, 0), (2, 2), (2, 0), (0, 2), (1, 1), (3, 3), (3, 1), (1, 3),
                   (1, 0), (3, 2), (3, 0), (1, 2), (0, 1), (2, 3), (2, 1), (0, 3))}


class Raymarch(ShadowVolumeCache, GLMethod):
    name = "raymarch"
    kind = "march"
    caches = {**GLMethod.caches, **SHADOW_VOLUME_CACHE, **OCCUPANCY_CACHE}
    samples_param = "steps"
    summary = "GPU ray marching: full-screen pass, view march, sun by secondary march or light volume"
    params = (
        Param("steps", int, 200, "view samples per ray: its chord through the occupied box in this many intervals",
              lo=1, hi=16384, search=Search(16, 1024, log=True)),
        Param("shadow", str, "march", "sun transmittance: a secondary march per sample, or a light volume",
              choices=("march", "volume"), search=Search()),
        # searched under both shadow modes, although the light volume does not read it (it declares no
        # `applies`: experiments refine it with the view steps whatever the mode)
        Param("light_steps", int, 32, "midpoint samples of the secondary march, sample to the occupied box's exit",
              lo=1, hi=4096, search=Search(4, 256, log=True)),
        Param("light_spacing", str, "equal", "the secondary march's intervals: equal, or quadratic (interval j of "
              "light_steps spans the path's [(j/N)^2, ((j+1)/N)^2]: shortest at the sample, where the transmittance "
              "is most sensitive to the optical depth)", choices=("equal", "quadratic"),
              applies=("shadow", ("march",))),
        # a light volume at the grid's resolution (0), or a fixed cube: 256^3 x 32 bits is 64 MiB
        Param("shadow_resolution", int, 0, "light volume texels on every axis; 0 = the density grid's own "
              f"resolution, at least {LIGHT_VOLUME_MIN} on every axis", lo=0, hi=2048, applies=("shadow", ("volume",)),
              search=Search(choices=(0, 64, 128, 256))),
        Param("cache_shadow_volume", bool, False, "static sun: build the light volume once, in set-up",
              applies=("shadow", ("volume",)), search=Search(), static=("sun",)),
        Param("integration", str, "exact", "per-sample rule: riemann sigma h at the interval's start; exact_step = "
              "exact view step, sample at the start; exact = exact view step, sample at the midpoint",
              choices=("riemann", "exact_step", "exact")),
        Param("jitter", str, "none", "first-sample offset per pixel: none, or hash (a deterministic per-pixel "
              "shift in [0, 1) of a step: banding becomes noise)", choices=("none", "hash")),
        Param("skip", str, "none", "empty-space skipping: none, or occupancy (a coarse grid of the density's "
              "largest value per cell, built on the GPU in set-up: view and sun marches jump over the cells where "
              "every sample reads 0, to their first sample past it; the same image, fewer samples)",
              choices=("none", "occupancy")),
        Param("skip_cell", int, 8, "occupancy: voxels per side of a coarse cell", lo=1, hi=256,
              applies=("skip", ("occupancy",))),
        Param("placement", str, "chord", "what the view march's steps cut: the ray's chord through the occupied box, "
              "or its occupied length (the parts in occupied coarse cells of the occupancy grid, joined: the empty "
              "cells between add nothing, so the same steps fall closer together where the cloud is)",
              choices=("chord", "occupied")),
        Param("temporal", str, "none", "temporal amortisation in a sequence: none, or reproject (each frame after the "
              "first marches one pixel of each block, `interleave` pixels, in a fixed order; the others take the "
              "previous frame's image reprojected to the cloud's front, clamped to the fresh pixels around them "
              "where the scene changed, interpolated where the reprojection leaves the image)",
              choices=("none", "reproject")),
        Param("interleave", int, 16, "reproject: pixels per block (2x2 or 4x4), one marched per frame",
              choices=(4, 16), applies=("temporal", ("reproject",))),
        Param("history_clamp", str, "minmax", "reproject: where the scene changed, clamp the history to the range "
              "of the 4 x 4 fresh pixels around it (minmax), or keep it as reprojected (none)",
              choices=("minmax", "none"), applies=("temporal", ("reproject",))),
        Param("min_transmittance", float, 1e-4, "stop the view and the sun march below this transmittance; 0 = "
              "never (the bias is at most this x albedo x max phase x E, stat termination_bias_bound)",
              lo=0.0, hi=1.0),
    ) + tuple(GL_PARAMS.values()) + LIGHT_PARAMS

    @classmethod
    def refined(cls, params: dict, factor: int) -> dict:
        """The secondary march is refined with the view march (the light volume's resolution is not: its
        trilinear floor stays)."""
        base = cls.resolve_params(params)
        return {**params, "steps": factor * base["steps"], "light_steps": factor * base["light_steps"]}

    @classmethod
    def label(cls, params: dict) -> str:
        extras = []
        if params.get("shadow", "march") == "volume":
            extras.append("volume, cached" if params.get("cache_shadow_volume") else "volume")
        if params.get("jitter", "none") != "none":
            extras.append("jitter")
        if params.get("skip", "none") != "none":
            extras.append("skip")
        if params.get("light_spacing", "equal") != "equal" and params.get("shadow", "march") == "march":
            extras.append("quadratic sun")
        if params.get("placement", "chord") != "chord":
            extras.append("occupied steps")
        if params.get("temporal", "none") != "none":
            clamp = "" if params.get("history_clamp", "minmax") == "minmax" else ", no clamp"
            extras.append(f"reproject 1/{int(params.get('interleave', 16))}{clamp}")
        return (f"{cls.name} ({', '.join(extras)})" if extras else cls.name) + octave_label(params)

    def skips(self) -> bool:
        return self.p["skip"] == "occupancy"

    def amortises(self) -> bool:
        return self.p["temporal"] == "reproject"

    def places(self) -> bool:
        return self.p["placement"] == "occupied"

    def needs_occupancy(self) -> bool:
        """The grid serves the marches' skipping, the view march's placement and the temporal resolve's front
        depth."""
        return self.skips() or self.places() or self.amortises()

    def march_defines(self, use_volume: bool, **extra) -> dict:
        return self.defines(SHADOW=use_volume, JITTER=self.p["jitter"] == "hash", SKIP=self.skips(),
                            PLACEMENT=self.places(), OCCUPANCY=self.needs_occupancy(),
                            LIGHT_SPACING=not use_volume and self.p["light_spacing"] == "quadratic", **extra)

    def block(self) -> int:
        return int(round(math.sqrt(self.p["interleave"])))

    def fresh_dims(self) -> tuple[int, int]:
        cam, n = self.scene.camera, self.block()
        return -(-cam.width // n), -(-cam.height // n)

    def occupancy_dims(self) -> tuple[int, int, int]:
        """Coarse cells per axis: the density grid's voxels over skip_cell, rounded up."""
        return tuple(-(-int(n) // self.p["skip_cell"]) for n in self.scene.resolution)

    def occupancy_uniforms(self) -> dict:
        s, cell = self.scene, self.p["skip_cell"]
        size = (s.box_max - s.box_min) / np.asarray(s.resolution, np.float64) * cell  # world units per coarse cell
        return {"u_occupancy": OCCUPANCY_UNIT, "u_occupancy_dims": self.occupancy_dims(), "u_occupancy_cell": size}

    def setup_temporal(self, use_volume: bool, camera_uniforms: dict, march_uniforms: dict) -> None:
        """The sparse march (one pixel per block), the resolve pass and its textures: this frame's marched pixels
        and two float images, the previous frame's (read) and this frame's (written), which swap at each update.
        The images are kept across updates (their size stays): they are the history."""
        cam = self.scene.camera
        sparse = self.make_program("march_sparse", "fullscreen.vert", "raymarch.frag",
                                   self.march_defines(use_volume, SPARSE=True))
        self.set_common_uniforms(sparse)
        gl.set_uniforms(sparse, **camera_uniforms, **march_uniforms, **self.occupancy_uniforms(),
                        u_block=self.block())
        resolve = self.make_program("resolve", "fullscreen.vert", "temporal.frag", self.defines(SKIP=True))
        self.set_common_uniforms(resolve)
        gl.set_uniforms(resolve, **camera_uniforms, **self.occupancy_uniforms(),
                        u_fresh=FRESH_UNIT, u_history=HISTORY_UNIT, u_fresh_dims=self.fresh_dims(),
                        u_block=self.block())
        self.passes.append("resolve")
        make = lambda: self.ctx.texture((cam.width, cam.height), 4, dtype="f4")  # noqa: E731
        self.fresh = self.allocate("temporal_fresh", make)
        self.fresh_fbo = self.own(self.ctx.framebuffer([self.fresh]))
        self.history = [self.allocate(f"temporal_history_{k}", make) for k in (0, 1)]
        for tex in self.history:
            tex.repeat_x = tex.repeat_y = False
        self.history_fbos = [self.own(self.ctx.framebuffer([tex])) for tex in self.history]
        # what the sequence carries (update restores it after the set-up it re-runs): the scene frame, the camera
        # the history was seen with, which image is this frame's, and whether there is a history at all
        self.temporal = getattr(self, "temporal", None) or {"frame": 0, "camera": None, "current": 0,
                                                              "history": False, "rendered": False}

    def update(self, scene):
        """The next frame of a sequence; with temporal amortisation, the frame just shown becomes the history."""
        state = dict(getattr(self, "temporal", None) or {}) if self.amortises() else None
        camera = self.scene.camera
        super().update(scene)
        if state is None:
            return
        same_size = (camera.width, camera.height) == (scene.camera.width, scene.camera.height)
        self.temporal = {"frame": state["frame"] + 1, "camera": camera, "current": 1 - state["current"],
                         "history": state["rendered"] and same_size, "rendered": False}

    def temporal_frame(self, march, vao):
        """One amortised frame: the sparse march into `fresh`, then the resolve into this frame's image."""
        prev, state = self.temporal["camera"], self.temporal
        n, (fw, fh) = self.block(), self.fresh_dims()
        offset = BLOCK_ORDER[n][state["frame"] % (n * n)]
        sparse = self.prog("march_sparse")
        gl.set_uniforms(sparse, u_offset=offset)
        self.run_march(sparse, vao, self.fresh_fbo, viewport=(0, 0, fw, fh))
        resolve = self.prog("resolve")
        tan_half = math.tan(math.radians(prev.fov) / 2.0)
        moved = "camera" in self.changed
        gl.set_uniforms(resolve, u_offset=offset, u_prev_eye=prev.position, u_prev_forward=prev.forward,
                        u_prev_right=prev.right, u_prev_up=prev.true_up,
                        u_prev_screen_scale=np.array([tan_half * prev.width / prev.height, tan_half]),
                        u_camera_moved=moved, u_clamp=bool(self.changed) and self.p["history_clamp"] == "minmax")
        self.fresh.use(FRESH_UNIT)
        self.history[1 - state["current"]].use(HISTORY_UNIT)
        self.occupancy.use(OCCUPANCY_UNIT)
        self.use_target(self.history_fbos[state["current"]])
        self.draw(self.vertex_array(resolve), 3)

    def count_state(self) -> tuple:
        """An amortised frame marches a sparse set of pixels, offset by the frame: another draw sequence than a
        sequence's first frame of the same scene."""
        state = getattr(self, "temporal", None) if self.amortises() else None
        if not state or not state["history"]:
            return ()
        n = self.block()
        return ("amortised", BLOCK_ORDER[n][state["frame"] % (n * n)])

    def build_occupancy(self):
        """The coarse cells' largest density (occupancy.comp), one dispatch; a barrier before a march reads it."""
        build = self.prog("occupancy")
        self.volume.use(0)
        self.occupancy.bind_to_image(0, read=False, write=True)
        dims = self.occupancy_dims()
        self.dispatch(build, *(math.ceil(n / 4) for n in dims))
        self.ctx.memory_barrier()
        self.passes.append("occupancy")
        self.occupancy_built = True

    def cache_built(self, name: str) -> bool:
        if name == "occupancy":
            return bool(getattr(self, "occupancy_built", False))
        return super().cache_built(name)

    def uses_volume(self) -> bool:
        return self.scene.sun is not None and self.p["shadow"] == "volume"

    def light_volume_dims(self) -> tuple[int, int, int]:
        """Texels per axis: `shadow_resolution` on every axis, or (auto) the density grid's resolution with
        at least LIGHT_VOLUME_MIN on every axis."""
        if self.p["shadow_resolution"]:
            return (self.p["shadow_resolution"],) * 3
        return tuple(max(int(n), LIGHT_VOLUME_MIN) for n in self.scene.resolution)

    def planned_textures(self):
        out = super().planned_textures()
        cam = self.scene.camera
        for k in range(min(len(self.march_passes()) - 1, 2)):
            out[f"march_state_{k}"] = ((cam.width, cam.height), 16)
        if self.uses_volume():
            out["light_volume"] = (self.light_volume_dims(),
                                   self.light_model.channels() * gl.PRECISION[self.p["precision"]][1])
        if self.needs_occupancy():
            out["occupancy"] = (self.occupancy_dims(), 32)
        if self.amortises():
            for name in ("temporal_fresh", "temporal_history_0", "temporal_history_1"):
                out[name] = ((cam.width, cam.height), 128)
        return out

    def max_step(self) -> float:
        """The longest interval of any ray: the occupied box's diagonal over `steps` (world units)."""
        box = self.scene.occupied_box or (self.scene.box_min, self.scene.box_max)
        return float(np.linalg.norm(box[1] - box[0])) / self.p["steps"]

    def march_passes(self) -> list[tuple[int, int]]:
        """(first interval, count) per pass. A ray crosses at most steps + 1 intervals (a jittered start
        adds one). llvmpipe counts every pass through a loop's head, the failing exit test too: an interval
        costs one view iteration and, with a secondary march, light_steps + 1 more (measured: the largest
        safe pass is 65535 / (light_steps + 2) intervals, to the interval). Where the device ends loops
        after a number of iterations (llvmpipe), the march is split so no pass can reach it; one pass
        elsewhere."""
        intervals = self.p["steps"] + 1
        limit = gl.device_limits()["loop_iterations"]
        if limit is None:
            return [(0, intervals)]
        marches_sun = self.scene.sun is not None and not self.uses_volume()
        per_interval = 1 + (self.p["light_steps"] + 1 if marches_sun else 0)
        # placement walks the grid's cells twice a pass (the occupied length, then the cursor), each walk at most
        # the cells across the grid plus its exit tests
        walks = 2 * (sum(self.occupancy_dims()) + 4) if self.places() else 0
        per_pass = max(1, (limit - 16 - walks) // per_interval)  # 16: the view loop's own exit test, with room
        return [(first, min(per_pass, intervals - first)) for first in range(0, intervals, per_pass)]

    def setup(self):
        self.setup_gl()
        s, cam = self.scene, self.scene.camera
        use_volume = self.uses_volume()
        skip = self.skips()
        march = self.make_program("march", "fullscreen.vert", "raymarch.frag", self.march_defines(use_volume))
        self.set_common_uniforms(march)
        if self.needs_occupancy():
            gl.set_uniforms(march, **self.occupancy_uniforms())
            self.occupancy = self.allocate("occupancy", lambda: self.ctx.texture3d(self.occupancy_dims(), 1,
                                                                                  dtype="f4"))
            self.occupancy_ms = None  # this frame's build, if it builds (a kept grid reports none)
            if not self.cache_valid("occupancy"):  # an update that changed the density builds it again
                self.occupancy_built = False
                occupancy = self.make_program("occupancy", None, "occupancy.comp", self.defines())
                self.set_common_uniforms(occupancy)
                gl.set_uniforms(occupancy, u_occupancy_dims=self.occupancy_dims(),
                                u_occupancy_voxels=self.p["skip_cell"])
                self.occupancy_ms = self.timed_build(self.build_occupancy)
                # the share of empty cells, a stat: read back outside the timed build (a sync no renderer makes)
                peaks = np.frombuffer(self.occupancy.read(), dtype=np.float32)
                self.empty_cells = float(np.mean(peaks == 0.0))
        tan_half = math.tan(math.radians(cam.fov) / 2.0)
        camera_uniforms = {"u_cam_forward": cam.forward, "u_cam_right": cam.right, "u_cam_up": cam.true_up,
                           "u_screen_scale": np.array([tan_half * cam.width / cam.height, tan_half]),
                           "u_resolution": np.array([float(cam.width), float(cam.height)])}
        march_uniforms = {"u_steps": self.p["steps"], "u_light_steps": self.p["light_steps"],
                          "u_min_transmittance": self.p["min_transmittance"], "u_has_sun": s.sun is not None,
                          "u_light_volume": 1, "u_prev": 2}
        gl.set_uniforms(march, **camera_uniforms, **march_uniforms)
        self.passes.append("march")
        if self.amortises():
            self.setup_temporal(use_volume, camera_uniforms, march_uniforms)
        self.march_plan = self.march_passes()
        # Split passes carry (radiance, T) in float buffers whatever `precision` is (only the image is stored
        # at that precision): two alternate from the third pass on; the last pass writes the eye buffer.
        self.states = []
        for k in range(min(len(self.march_plan) - 1, 2)):
            tex = self.allocate(f"march_state_{k}", lambda: self.ctx.texture((cam.width, cam.height), 4, dtype="f4"))
            self.states.append((tex, self.own(self.ctx.framebuffer([tex]))))
        self.reset_shadow_volume()
        if not use_volume:  # no sun or a secondary march: no light volume and no light pass
            return
        dims = self.light_volume_dims()
        dtype, _ = gl.PRECISION[self.p["precision"]]
        channels = self.light_model.channels()
        self.light_volume = self.allocate("light_volume", lambda: self.ctx.texture3d(dims, channels, dtype=dtype))
        self.light_volume.repeat_x = self.light_volume.repeat_y = self.light_volume.repeat_z = False
        build = self.make_program("light", None, "light_volume.comp",
                                  self.defines(IMAGE_FORMAT=_IMAGE_FORMAT[self.p["precision"], channels], SKIP=skip))
        self.set_common_uniforms(build)
        if skip:
            gl.set_uniforms(build, **self.occupancy_uniforms())
        gl.set_uniforms(build, u_light_dims=dims, u_cell=(s.box_max - s.box_min) / np.asarray(dims, np.float64),
                        u_light_steps=self.p["light_steps"], u_min_transmittance=self.p["min_transmittance"])
        self.volume_built = self.cache_valid("shadow_volume")  # an update that left sun, density and medium
        if self.p["cache_shadow_volume"] and not self.volume_built:
            self.shadow_volume_ms = self.timed_build(self.build_light_volume)

    def build_light_volume(self):
        """One dispatch per z layer, each texel a secondary march; a barrier before the march reads it."""
        dims = self.light_volume_dims()
        build = self.prog("light")
        self.volume.use(0)
        if self.skips():
            self.occupancy.use(OCCUPANCY_UNIT)
        self.light_volume.bind_to_image(0, read=False, write=True)
        for layer in range(dims[2]):
            build["u_layer"].value = layer
            self.dispatch(build, math.ceil(dims[0] / 8), math.ceil(dims[1] / 8))
        self.ctx.memory_barrier()
        self.passes.append("light_volume")
        self.volume_built = True
        if self.variant == "plain":  # the counting and floor frames are not the method's frames
            self.shadow_volume_builds += 1

    def draw_frame(self):
        if self.scene.occupied_box is None:  # nothing to march: radiance 0, view transmittance 1
            self.use_target(self.eye_fbo)
            self.eye_fbo.clear(0.0, 0.0, 0.0, 1.0)
            return
        if self.uses_volume() and not (self.p["cache_shadow_volume"] and self.volume_built):
            self.build_light_volume()
        march = self.prog("march")
        self.volume.use(0)
        if self.uses_volume():
            self.light_volume.use(1)
        if self.needs_occupancy():
            self.occupancy.use(OCCUPANCY_UNIT)
        vao = self.vertex_array(march)
        import moderngl

        self.ctx.disable(moderngl.BLEND)  # the pass writes its state; a shared context may have blending on
        if not self.amortises():
            self.run_march(march, vao, self.eye_fbo)
            return
        state = self.temporal
        if state["history"]:
            self.temporal_frame(march, self.vertex_array(self.prog("march_sparse")))
        else:  # a sequence's first frame, or a static render: every pixel marched
            self.run_march(march, vao, self.history_fbos[state["current"]])
        state["rendered"] = True
        cam = self.scene.camera
        self.ctx.copy_framebuffer(self.eye_fbo, self.history_fbos[state["current"]])
        self.counts["copies"] += 1
        self.use_target(self.eye_fbo)
        self.ctx.viewport = (0, 0, cam.width, cam.height)

    def run_march(self, march, vao, target_fbo, viewport=None):
        """The march's passes (one, or split where the device ends long loops), the last into `target_fbo`;
        `viewport`: the fragments marched (the sparse march's blocks), else the whole target."""
        plan = self.march_plan
        for i, (first, count) in enumerate(plan):
            target = target_fbo if i == len(plan) - 1 else self.states[i % 2][1]
            if len(plan) > 1:  # the state the pass carries on from; pass 0 reads none, but binds no buffer it writes
                (self.states[(i - 1) % 2][0] if i else self.eye_target).use(2)
            gl.set_uniforms(march, u_first=first, u_count=count, u_has_prev=i > 0)
            self.use_target(target)
            if viewport is not None:
                self.ctx.viewport = viewport
            self.draw(vao, 3)

    def termination_bias_bound(self) -> float:
        """|radiance bias| of stopping at T < eps: the view march drops at most eps x the source (the rest of
        sum T (1 - a) T_s is below eps), the sun march overstates T_s by at most eps; the two have opposite
        signs, so the larger bounds both: eps x max albedo x max phase x max E. The Riemann rule's terms
        sigma dt exceed 1 - a by up to x / (1 - exp(-x)), x = max sigma x h; linear attenuation can make T
        negative, and then nothing is bounded (NaN). The view transmittance is off by at most eps."""
        s, eps = self.scene, self.p["min_transmittance"]
        if s.sun is None or eps == 0.0:
            return 0.0
        if self.p["attenuation"] == "linear":
            return math.nan
        m = s.medium
        peak_phase = m.phase_max()
        bound = eps * float(np.max(m.albedo)) * peak_phase * float(np.max(s.sun.irradiance))
        if self.p["integration"] == "riemann":
            x = m.extinction * float(s.density.max()) * self.max_step()
            bound *= max(1.0, x / -math.expm1(-x)) if x > 0 else 1.0
        return bound

    def extra_stats(self):
        out = super().extra_stats()
        out.update(max_step=self.max_step(), termination_bias_bound=self.termination_bias_bound(),
                   march_passes=len(self.march_passes()),
                   order=ORDER[self.p["integration"]] if self.p["attenuation"] == "exp" else 1)
        if self.uses_volume():
            out["light_volume_dims"] = "x".join(map(str, self.light_volume_dims()))
        if self.amortises():  # rays this frame marched per pixel (a sequence's first frame: all); a partial block
            amortised = bool(getattr(self, "temporal", {}).get("history"))  # at an edge still marches its ray
            cam, (fw, fh) = self.scene.camera, self.fresh_dims()
            out["temporal_marched_fraction"] = fw * fh / (cam.width * cam.height) if amortised else 1.0
        if self.needs_occupancy():
            out.update(occupancy_dims="x".join(map(str, self.occupancy_dims())),
                       occupancy_empty_fraction=getattr(self, "empty_cells", math.nan),
                       occupancy_ms=self.occupancy_ms)
        return out
