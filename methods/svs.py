"""`svs`: Shadow-View Slices (Miyazaki, Dobashi, Nishita), one pass; `half_angle`: the same with r = 1/2.

One stack of slices, normal n = slerp(e, d_l, r), processed in the order light travels. For each slice:
the eye pass draws it from the camera into the eye buffer, lit by the light-space shadow buffer that
holds the sun's transmittance accumulated over the slices before it; then the light pass draws it from
the sun and multiplies its attenuation into the shadow buffer. Case (a) (v . l <= 0) composites back to
front, S_i = C_i + a_i S_{i-1}; case (b) (v . l > 0) front to back, S_i = S_{i-1} + a*_i C_i with the
accumulated view transmittance a* kept in the eye buffer's alpha. No shadow volume is ever made.
"""

from __future__ import annotations

import math

import numpy as np

from cloudbench.method import Param, Refusal, Search

from . import gl, slicing
from .light_model import LIGHT_PARAMS, spreading_params
from .slice_method import SLICE_PARAMS, GLSliceMethod

# The spread pass's kernel (light_spread.frag) has taps one texel away, each with weight at most this: the
# centre keeps at least 1/5, so the kernel stays non-negative and every channel a convex combination. A
# slice that asks more variance than one pass gives is blurred in several sub-steps; past MAX_SPREAD_SUBSTEPS
# the render is refused (the spread is too wide for the spread buffer's texels).
MAX_TAP_WEIGHT = 0.2
MAX_SPREAD_SUBSTEPS = 16
# 8 at the least: over the occupied box (slices cover no more) the widest stability spreads want fewer than
# 16 texels, and a floor of 16 asked 17 sub-steps of the blur where 8 texels resolve the spread as asked
AUTO_SPREAD_MAX, AUTO_SPREAD_MIN, AUTO_SPREAD_TEXELS_PER_SIGMA = 128, 8, 4.0
SPREAD_UNIT, SCRATCH_UNIT = 3, 5  # texture units of the spread buffer and its scratch copy


class SVS(GLSliceMethod):
    name = "svs"
    summary = "Shadow-View Slices: one pass, slices between eye and sun (theta_e : theta_s = 1 : 2)"
    params = SLICE_PARAMS[:1] + (
        Param("ratio", float, 1.0 / 3.0, "r = theta_e / (theta_e + theta_s): 0 view-aligned, 1/2 half-angle, "
              "1 light-aligned", lo=0.0, hi=1.0, search=Search(0.0, 1.0)),
        Param("eye_interval", str, "per_pixel", "eye path per slice: per_pixel d/|cos(w_p, n)| (paper 3.3) "
              "or constant d/cos(theta_e)", choices=("per_pixel", "constant")),
    ) + tuple(p for p in SLICE_PARAMS[1:] if p not in LIGHT_PARAMS) + spreading_params()
    refusals = {**GLSliceMethod.refusals, "spread_unresolved": f"a spread wider per slice than "
                f"{MAX_SPREAD_SUBSTEPS} sub-steps of the spread buffer's blur can give"}

    def spreading(self) -> bool:
        return self.scene.sun is not None and self.light_model.spread() is not None

    def planned_textures(self):
        out = super().planned_textures()
        if self.scene.sun is not None:
            res, bits = self.shadow_resolution(), gl.PRECISION[self.p["precision"]][1]
            # spreading, the shadow buffer keeps channel 0 (single scattering's, sharp) and the spread
            # buffer and its scratch copy carry the channels that spread
            channels = 1 if self.spreading() else self.light_model.channels()
            out["shadow_buffer"] = ((res, res), channels * bits)
            if self.spreading():
                n = self.spread_plan()[0]
                out["spread_buffer"] = out["spread_scratch"] = ((n, n), 4 * bits)
        return out

    def refuse(self):
        refusal = super().refuse()
        if refusal is None and self.spreading():
            res, n = self.spread_plan()
            if n > MAX_SPREAD_SUBSTEPS:
                return Refusal("spread_unresolved", f"method {self.name}: the spread asks {n} sub-steps of the "
                               f"{res}-texel spread buffer's blur per slice (at most {MAX_SPREAD_SUBSTEPS}): "
                               f"lower the spread or spread_resolution, or add slices")
        return refusal

    def spread_plan(self) -> tuple[int, int]:
        """(spread buffer texels per side, sub-steps per slice) for this scene and view. Auto: texels a
        quarter of the widest channel's standard deviation after crossing the box at its densest voxel, as a
        power of two from 8 to 128 and at most the shadow buffer's: it does not depend on the slice count."""
        s = self.scene
        box = self.slice_box() or (s.box_min, s.box_max)
        self.light = self.light_frame()
        axes = self.frame_axes(s.sun.direction, self.p["ratio"])
        dl = slicing.light_interval(slicing.slice_plan(axes.normal, self.p["slices"], *box), axes)
        res = self.p["spread_resolution"]
        if not res:
            depth_along_sun = float(np.ptp(slicing.box_corners(*box) @ self.light.d_l))
            box_depth = s.medium.extinction * float(s.density.max()) * depth_along_sun
            sigma = float(self.light_model.spread().max()) / s.medium.extinction * math.sqrt(max(box_depth, 0.0))
            wanted = float(self.light.size.max()) / max(sigma / AUTO_SPREAD_TEXELS_PER_SIGMA, 1e-12)
            res = 1 << max(0, math.ceil(math.log2(max(wanted, 1.0))))
            res = int(min(max(res, AUTO_SPREAD_MIN), AUTO_SPREAD_MAX, self.shadow_resolution()))
        return res, self.spread_substeps(dl, res)

    def setup(self):
        self.setup_gl()
        s = self.scene
        self.stack = None  # the last frame's slices, for stats
        self.substeps = None  # the last frame's sub-steps of the spread pass per slice
        eye = self.make_program("eye", "slice.vert", "svs_eye.frag",
                                self.defines(EYE_INTERVAL=self.p["eye_interval"] == "constant",
                                             SPREAD=int(self.spreading())))
        self.set_common_uniforms(eye)
        if s.sun is not None:  # a scene without a sun gets no shadow buffer and no light pass
            dtype, _ = gl.PRECISION[self.p["precision"]]
            res = self.shadow_resolution()
            channels = 1 if self.spreading() else self.light_model.channels()  # one sun transmittance per octave
            self.shadow = self.allocate("shadow_buffer", lambda: self.ctx.texture((res, res), channels, dtype=dtype))
            self.shadow.repeat_x = self.shadow.repeat_y = False
            self.shadow_fbo = self.own(self.ctx.framebuffer([self.shadow]))
            self.light = self.light_frame()
            light = self.make_program("light", "slice.vert", "light.frag", self.defines())
            self.set_common_uniforms(light)
            gl.set_uniforms(light, u_clip_from_world=slicing.light_projection(self.light))
            if self.spreading():
                self.setup_spread(dtype)
                gl.set_uniforms(eye, u_spread_light=SPREAD_UNIT)
            gl.set_uniforms(eye, u_light_u=self.light.u_axis, u_light_v=self.light.v_axis,
                            u_light_lo=self.light.lo, u_light_size=self.light.size)
        # u_shadow on its own unit even without a sun: two sampler types on one unit invalidate the draw
        gl.set_uniforms(eye, u_has_sun=s.sun is not None, u_shadow=1)
        self.slice_arrays(self.p["slices"])  # the slice index buffer, once

    def spread_rates(self, res: int):
        """Per channel, the blur's variance per unit optical depth in squared spread-buffer texels along u,
        and (texel_u / texel_v)^2, which turns it into texels along v."""
        texel = self.light.size / res  # world units per texel along u and v
        mfp = 1.0 / self.scene.medium.extinction  # mean free path at density 1
        return (self.light_model.spread() * mfp / texel[0]) ** 2, float((texel[0] / texel[1]) ** 2)

    def spread_substeps(self, light_interval: float, res: int) -> int:
        """Sub-steps per slice that keep every outer weight at or below MAX_TAP_WEIGHT where the slice
        crosses the densest voxel (a pass adds variance 2 w per axis, in texels^2)."""
        rate, aspect2 = self.spread_rates(res)
        depth = self.scene.medium.extinction * float(self.scene.density.max()) * light_interval
        variance = float(rate.max()) * depth * max(1.0, aspect2)
        return max(1, math.ceil(variance / (2.0 * MAX_TAP_WEIGHT)))

    def setup_spread(self, dtype: str):
        """The spread buffer, its scratch copy and the two programs of the spread pass (light_spread.frag)."""
        n = self.spread_res = self.spread_plan()[0]
        self.spread_target = self.allocate("spread_buffer", lambda: self.ctx.texture((n, n), 4, dtype=dtype))
        self.spread_scratch = self.allocate("spread_scratch", lambda: self.ctx.texture((n, n), 4, dtype=dtype))
        for tex in (self.spread_target, self.spread_scratch):  # sampled bilinearly: clamp, never wrap around
            tex.repeat_x = tex.repeat_y = False
        self.spread_fbo = self.own(self.ctx.framebuffer([self.spread_target]))
        self.scratch_fbo = self.own(self.ctx.framebuffer([self.spread_scratch]))
        self.spread_rate, self.aspect2 = self.spread_rates(n)
        clip = slicing.light_projection(self.light)
        for key, shader in (("light_spread", "light_spread.frag"), ("light_copy", "light_copy.frag")):
            prog = self.make_program(key, "slice.vert", shader, self.defines())
            self.set_common_uniforms(prog)
            # one set for both programs of the pass (the copy reads one buffer, the spread both)
            gl.broadcast_uniforms(prog, u_clip_from_world=clip, u_light_before=SPREAD_UNIT,
                                  u_light_after=SCRATCH_UNIT, u_spread_rate=self.spread_rate, u_aspect2=self.aspect2)

    def draw_frame(self):
        import moderngl

        s, cam = self.scene, self.scene.camera
        sun = s.sun.direction if s.sun is not None else None
        axes = self.frame_axes(sun, self.p["ratio"])
        box = self.slice_box()
        if box is None:  # nothing to slice: the frame is the cleared eye buffer (radiance 0, transmittance 1)
            self.clear_eye(axes.back_to_front)
            self.ctx.disable(moderngl.BLEND)
            self.passes.append("eye")
            self.stack = None
            return
        stack = slicing.slice_plan(axes.normal, self.p["slices"], *box)
        keys = ("eye", "light") if sun is not None else ("eye",)
        spreading = self.spreading()
        if spreading:  # the spread pass and its copy besides the blended light pass
            keys = (*keys, "light_spread", "light_copy")
        eye_vao, *light = self.slice_arrays(stack.n, *keys)
        self.use_plan(stack, *keys)
        eye = self.prog("eye")
        gl.set_uniforms(eye, u_clip_from_world=slicing.view_projection(cam, *box),
                        u_normal=axes.normal, u_spacing=stack.spacing, u_back_to_front=axes.back_to_front,
                        u_const_interval=stack.spacing / max(math.cos(axes.theta_e), 1e-6))
        self.volume.use(0)
        self.passes.append("eye")
        if sun is not None:
            dl = slicing.light_interval(stack, axes)
            gl.set_uniforms(eye, u_light_interval=dl)
            gl.set_uniforms(self.prog("light"), u_light_interval=dl)
            light_vao = light[0]
            self.use_target(self.shadow_fbo)
            self.shadow_fbo.clear(1.0, 1.0, 1.0, 1.0)
            self.shadow.use(1)
            self.passes.append("shadow")
            if spreading:
                self.substeps = self.spread_substeps(dl, self.spread_res)
                gl.set_uniforms(self.prog("light_spread"), u_light_interval=dl, u_substeps=float(self.substeps))
                self.use_target(self.spread_fbo)
                self.spread_fbo.clear(1.0, 1.0, 1.0, 1.0)
                self.spread_target.use(SPREAD_UNIT)
                self.spread_scratch.use(SCRATCH_UNIT)
                self.passes.append("spread")
        self.clear_eye(axes.back_to_front)
        eye_blend, light_blend = self.eye_blend(axes.back_to_front), (moderngl.ZERO, moderngl.SRC_COLOR)
        for i in range(stack.n):
            self.use_target(self.eye_fbo)
            if sun is not None:
                self.ctx.blend_func = eye_blend
            self.draw_slice(eye_vao, i)
            if sun is not None:  # then the slice attenuates the sun for the slices after it
                self.use_target(self.shadow_fbo)
                self.ctx.blend_func = light_blend  # shadow *= slice attenuation
                self.draw_slice(light_vao, i)
            if spreading:  # the spread buffer after the slice, blurred into the scratch copy and back
                self.ctx.disable(moderngl.BLEND)
                spread = self.prog("light_spread")
                for k in range(self.substeps):
                    gl.set_uniforms(spread, u_attenuate=k == 0)  # attenuated once, blurred in every sub-step
                    self.use_target(self.scratch_fbo)
                    self.draw_slice(light[1], i)
                    self.use_target(self.spread_fbo)
                    self.draw_slice(light[2], i)
                self.ctx.enable(moderngl.BLEND)
        self.ctx.disable(moderngl.BLEND)
        self.stack = stack

    def extra_stats(self):
        out = super().extra_stats()
        if self.stack is not None:
            out["spacing"] = self.stack.spacing
        if self.substeps is not None:
            out.update(spread_substeps=self.substeps, spread_resolution=self.spread_res)
        return out


class HalfAngle(SVS):
    """Kniss et al. 2003 half-angle slicing: SVS with r = 1/2."""

    name = "half_angle"
    summary = "half-angle slicing (Kniss et al. 2003): SVS with ratio r = 1/2"
    params = tuple(p for p in SVS.params if p.name != "ratio")
    fixed_params = {"ratio": 0.5}
