"""`behrens_ratering`: Behrens and Ratering 1998, two passes with a reconstructed shadow volume.

Pass 1 slices the volume perpendicular to the light, multiplies each slice's attenuation into a
light-space shadow map, and copies the map after every slice into the next layer of a shadow volume
(a GPU-side copy through a pixel buffer, as glCopyTexSubImage3D did): layer k holds the sun's
transmittance on light plane k, layer 0 is the unattenuated sun. Pass 2 slices perpendicular to the
view and composites back to front, reading density and the shadow volume (trilinear, so the sun's
transmittance is reconstructed between light planes). With `cache_shadow_volume` the sun is taken as
static: pass 1 runs once during set-up and frames run pass 2 only.
"""

from __future__ import annotations

from cloudbench.method import Param, Search

from . import gl, slicing
from .shadow_volume import CACHE as SHADOW_VOLUME_CACHE
from .shadow_volume import ShadowVolumeCache
from .slice_method import INTEGRATION, SLICE_PARAMS, GLSliceMethod

_BR_PARAMS = {
    "integration": Param("integration", str, "exact", "view-slice rule: riemann is the paper's; exact = exact view "
                         "step with the sun's transmittance read from the shadow volume at the sample point",
                         ("riemann", "exact")),
    # The volume's memory grows as resolution^2 x layers, so its resolution is the method's trade of memory
    # for accuracy, not a free choice: measured on cumulus at 64x64, 200 slices and layers, relative L2
    # 0.0283 / 0.0080 / 0.0031 / 0.0025 at 128 / 256 / 512 / 1024 (0.05 / 0.21 / 0.84 GB); at 512 the floor
    # is about 0.0019 whatever the slice count (0.0021 at 400, 0.0019 at 800).
    "shadow_resolution": Param("shadow_resolution", int, 512, "shadow map and shadow volume texels per side; 0 = "
                               "the slice methods' auto rule (2.5 x slices, rounded up to a power of two)",
                               lo=0, hi=8192,
                               # fixed sizes only: the auto rule's 4096 texels at 1024 slices is a volume of many
                               # GiB; at 1024 texels and 32 bits, 380 light slices or more exceed llvmpipe's budget
                               # (checked on cumulus: 360 renders) and are refused (memory_budget), a failed trial
                               search=Search(choices=(128, 256, 512, 1024))),
}


class BehrensRatering(ShadowVolumeCache, GLSliceMethod):
    name = "behrens_ratering"
    summary = "Behrens-Ratering two-pass slicing: light slices -> shadow volume, then view slices"
    caches = {**GLSliceMethod.caches, **SHADOW_VOLUME_CACHE}
    params = SLICE_PARAMS[:1] + (
        Param("light_slices", int, 200, "slices perpendicular to the light in pass 1 (shadow volume layers - 1)",
              lo=1, hi=4096, search=Search(16, 512, log=True)),
        Param("cache_shadow_volume", bool, False, "static sun: build the shadow volume once, in set-up",
              search=Search(), static=("sun",)),
    ) + tuple(_BR_PARAMS.get(p.name, p) for p in SLICE_PARAMS[1:])

    @classmethod
    def sampling(cls, n: int) -> dict:
        return {"slices": n, "light_slices": n}  # both passes refined together

    @classmethod
    def label(cls, params):
        base = super().label(params)
        return f"{base} (cached)" if params.get("cache_shadow_volume") else base

    def defines(self, **extra):
        # In pass 2 the sun's transmittance is read at the sample point itself: the exact rule is the
        # exact step with no half-interval shift (the shader's exact_step variant).
        out = super().defines(**extra)
        out["INTEGRATION"] = INTEGRATION.index("riemann" if self.p["integration"] == "riemann" else "exact_step")
        return out

    def planned_textures(self):
        out = super().planned_textures()
        if self.scene.sun is not None:
            res, bits = self.shadow_resolution(), self.light_model.channels() * gl.PRECISION[self.p["precision"]][1]
            out.update(shadow_map=((res, res), bits), shadow_volume=((res, res, self.p["light_slices"] + 1), bits),
                       copy_buffer=((res * res,), bits))
        return out

    def setup(self):
        self.setup_gl()
        s = self.scene
        eye = self.make_program("eye", "slice.vert", "br_eye.frag", self.defines())
        self.set_common_uniforms(eye)
        gl.set_uniforms(eye, u_has_sun=s.sun is not None, u_shadow_volume=1)
        self.reset_shadow_volume()
        if s.sun is None:  # no sun: no shadow map, no shadow volume, no pass 1
            self.slice_arrays(self.p["slices"])  # the slice index buffer, once
            return
        dtype, _ = gl.PRECISION[self.p["precision"]]
        res, n_light, channels = self.shadow_resolution(), self.p["light_slices"], self.light_model.channels()
        self.shadow = self.allocate("shadow_map", lambda: self.ctx.texture((res, res), channels, dtype=dtype))
        self.shadow_fbo = self.own(self.ctx.framebuffer([self.shadow]))
        self.shadow_volume = self.allocate("shadow_volume",
                                           lambda: self.ctx.texture3d((res, res, n_light + 1), channels, dtype=dtype))
        self.shadow_volume.repeat_x = self.shadow_volume.repeat_y = self.shadow_volume.repeat_z = False
        self.pbo = self.allocate("copy_buffer",
                                 lambda: self.ctx.buffer(reserve=res * res * channels
                                                         * gl.PRECISION[self.p["precision"]][1]))
        light = self.make_program("light", "slice.vert", "light.frag", self.defines())
        self.set_common_uniforms(light)
        # light slices over the occupied box only (an empty grid: over the whole box, never drawn from)
        self.light = self.light_frame()
        self.light_plan = slicing.slice_plan(self.light.d_l, n_light, *(self.slice_box() or (s.box_min, s.box_max)))
        gl.set_uniforms(light, u_clip_from_world=slicing.light_projection(self.light),
                        u_light_interval=self.light_plan.spacing)
        gl.set_uniforms(eye, u_light_u=self.light.u_axis, u_light_v=self.light.v_axis,
                        u_light_lo=self.light.lo, u_light_size=self.light.size, u_light_dir=self.light.d_l,
                        u_light_s0=self.light_plan.s_min, u_light_spacing=self.light_plan.spacing,
                        u_light_layers=float(n_light + 1), u_shadow_volume=1)
        # one slice index buffer for both passes; the light slices never move, so their plan is set once here
        self.slice_arrays(max(self.p["slices"], n_light))
        self.use_plan(self.light_plan, "light")
        self.volume_built = self.cache_valid("shadow_volume")  # an update that left sun, density and medium
        if self.p["cache_shadow_volume"] and not self.volume_built:
            self.shadow_volume_ms = self.timed_build(self.build_shadow_volume)

    def build_shadow_volume(self):
        """Pass 1: light slices in the order light travels; after each, copy the map into the next layer."""
        import moderngl

        res = self.shadow_resolution()
        dtype = gl.PRECISION[self.p["precision"]][0]
        self.volume.use(0)
        self.use_target(self.shadow_fbo)
        self.shadow_fbo.clear(1.0, 1.0, 1.0, 1.0)
        self.ctx.enable(moderngl.BLEND)
        self.ctx.blend_func = (moderngl.ZERO, moderngl.SRC_COLOR)  # map *= slice attenuation

        def copy_layer(k):
            self.counts["copies"] += 1
            self.shadow_fbo.read_into(self.pbo, components=self.light_model.channels(), dtype=dtype, alignment=1)
            self.shadow_volume.write(self.pbo, viewport=(0, 0, k, res, res, 1), alignment=1)

        copy_layer(0)
        (light_vao,) = self.slice_arrays(self.light_plan.n, "light")
        for i in range(self.light_plan.n):
            self.draw_slice(light_vao, i)
            copy_layer(i + 1)
        self.ctx.disable(moderngl.BLEND)
        self.passes.append("shadow_volume")
        self.volume_built = True
        if self.variant == "plain":  # the counting and floor frames are not the method's frames
            self.shadow_volume_builds += 1

    def draw_frame(self):
        import moderngl

        s, cam = self.scene, self.scene.camera
        box = self.slice_box()
        if s.sun is not None and box is not None and not (self.p["cache_shadow_volume"] and self.volume_built):
            self.build_shadow_volume()
        axes = self.frame_axes(None, 0.0)  # view-aligned, back to front: in order for every pixel
        if box is None:  # nothing to slice: the frame is the cleared eye buffer
            self.clear_eye(back_to_front=True)
            self.ctx.disable(moderngl.BLEND)
            self.passes.append("eye")
            return
        stack = slicing.slice_plan(axes.normal, self.p["slices"], *box)
        (vao,) = self.slice_arrays(stack.n, "eye")
        self.use_plan(stack, "eye")
        gl.set_uniforms(self.prog("eye"), u_clip_from_world=slicing.view_projection(cam, *box),
                        u_normal=axes.normal, u_spacing=stack.spacing)
        self.volume.use(0)
        if s.sun is not None:
            self.shadow_volume.use(1)
        self.clear_eye(back_to_front=True)
        for i in range(stack.n):
            self.draw_slice(vao, i)
        self.ctx.disable(moderngl.BLEND)
        self.passes.append("eye")
