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

from cloudbench.method import Param

from . import gl, slicing
from .gl_method import OCTAVE_PARAMS, spreading_params
from .slice_method import SLICE_PARAMS, GLSliceMethod

# The spread light pass's kernel puts at most this weight on each of its four outer taps (light_spread.frag):
# the centre keeps at least 1/5, so the kernel stays non-negative and the light buffer a convex combination.
MAX_TAP_WEIGHT = 0.2


class SVS(GLSliceMethod):
    name = "svs"
    summary = "Shadow-View Slices: one pass, slices between eye and sun (theta_e : theta_s = 1 : 2)"
    params = SLICE_PARAMS[:1] + (
        Param("ratio", float, 1.0 / 3.0, "r = theta_e / (theta_e + theta_s): 0 view-aligned, 1/2 half-angle, "
              "1 light-aligned", lo=0.0, hi=1.0),
        Param("eye_interval", str, "per_pixel", "eye path per slice: per_pixel d/|cos(w_p, n)| (paper 3.3) "
              "or constant d/cos(theta_e)", choices=("per_pixel", "constant")),
    ) + tuple(p for p in SLICE_PARAMS[1:] if p not in OCTAVE_PARAMS) + spreading_params()

    def planned_textures(self):
        out = super().planned_textures()
        if self.scene.sun is not None:
            res = self.shadow_resolution()
            out["shadow_buffer"] = ((res, res), self.light_channels() * gl.PRECISION[self.p["precision"]][1])
            if self.spread() is not None:
                out["spread_buffer"] = out["shadow_buffer"]
        return out

    def setup(self):
        self.setup_gl()
        s = self.scene
        self.stack = None  # the last frame's slices, for stats
        self.taps = None  # the last frame's spread-kernel tap offsets
        eye = self.make_program("eye", "slice.vert", "svs_eye.frag",
                                self.defines(EYE_INTERVAL=self.p["eye_interval"] == "constant"))
        self.set_common_uniforms(eye)
        if s.sun is not None:  # a scene without a sun gets no shadow buffer and no light pass
            dtype, _ = gl.PRECISION[self.p["precision"]]
            res = self.shadow_resolution()
            channels = self.light_channels()  # one sun transmittance per octave
            self.shadow = self.allocate("shadow_buffer", lambda: self.ctx.texture((res, res), channels, dtype=dtype))
            self.shadow.repeat_x = self.shadow.repeat_y = False
            self.shadow_fbo = self.own(self.ctx.framebuffer([self.shadow]))
            self.light = slicing.light_frame(s.sun.direction, s.box_min, s.box_max)
            if self.spread() is None:
                light = self.make_program("light", "slice.vert", "light.frag", self.defines())
                self.set_common_uniforms(light)
                gl.set_uniforms(light, u_clip_from_world=slicing.light_projection(self.light))
            else:
                self.setup_spread(res, channels, dtype)
            gl.set_uniforms(eye, u_light_u=self.light.u_axis, u_light_v=self.light.v_axis,
                            u_light_lo=self.light.lo, u_light_size=self.light.size)
        # u_shadow on its own unit even without a sun: two sampler types on one unit invalidate the draw
        gl.set_uniforms(eye, u_has_sun=s.sun is not None, u_shadow=1)

    def setup_spread(self, res: int, channels: int, dtype: str):
        """The second light buffer and the two programs of the spread light pass (light_spread.frag)."""
        self.spread_target = self.allocate("spread_buffer",
                                           lambda: self.ctx.texture((res, res), channels, dtype=dtype))
        self.spread_fbo = self.own(self.ctx.framebuffer([self.spread_target]))
        texel = self.light.size / res  # world units per texel along u and v
        mfp = 1.0 / self.scene.medium.extinction  # mean free path at density 1
        self.spread_rate = (self.spread() * mfp / texel[0]) ** 2  # u-texels^2 per unit optical depth
        self.aspect2 = float((texel[0] / texel[1]) ** 2)
        clip = slicing.light_projection(self.light)
        for key, shader in (("light_spread", "light_spread.frag"), ("light_copy", "light_copy.frag")):
            prog = self.make_program(key, "slice.vert", shader, self.defines())
            self.set_common_uniforms(prog)
            gl.set_uniforms(prog, u_clip_from_world=clip, u_light_before=1, u_light_after=3,
                            u_spread_rate=self.spread_rate, u_aspect2=self.aspect2)

    def spread_taps(self, light_interval: float) -> tuple[int, int]:
        """Tap offsets (texels along u, v) that keep every outer weight at or below MAX_TAP_WEIGHT where the
        slice crosses the densest voxel."""
        depth = self.scene.medium.extinction * float(self.scene.density.max()) * light_interval
        variance_u = float(self.spread_rate.max()) * depth
        return tuple(max(1, math.ceil(math.sqrt(v / (2.0 * MAX_TAP_WEIGHT))))
                     for v in (variance_u, variance_u * self.aspect2))

    def draw_frame(self):
        import moderngl

        s, cam = self.scene, self.scene.camera
        sun = s.sun.direction if s.sun is not None else None
        axes = self.frame_axes(sun, self.p["ratio"])
        stack = slicing.slice_stack(axes.normal, self.p["slices"], s.box_min, s.box_max)
        keys = ("eye", "light") if sun is not None else ("eye",)
        spreading = sun is not None and self.spread() is not None
        if spreading:  # the spread light pass and its copy instead of the blended light pass
            keys = ("eye", "light_spread", "light_copy")
        eye_vao, *light = self.upload_slices(stack, *keys)
        eye = self.prog("eye")
        gl.set_uniforms(eye, u_clip_from_world=slicing.view_projection(cam, s.box_min, s.box_max),
                        u_normal=axes.normal, u_spacing=stack.spacing, u_back_to_front=axes.back_to_front,
                        u_const_interval=stack.spacing / max(math.cos(axes.theta_e), 1e-6))
        self.volume.use(0)
        self.passes.append("eye")
        if sun is not None:
            dl = slicing.light_interval(stack, axes)
            gl.set_uniforms(eye, u_light_interval=dl)
            if spreading:
                self.taps = self.spread_taps(dl)
                gl.set_uniforms(self.prog("light_spread"), u_light_interval=dl, u_tap=self.taps)
                self.spread_target.use(3)  # the copy's source; the spread pass reads the light buffer, unit 1
            else:
                gl.set_uniforms(self.prog("light"), u_light_interval=dl)
            light_vao = light[0]
            self.use_target(self.shadow_fbo)
            self.shadow_fbo.clear(1.0, 1.0, 1.0, 1.0)
            self.shadow.use(1)
            self.passes.append("shadow")
        self.clear_eye(axes.back_to_front)
        eye_blend, light_blend = self.eye_blend(axes.back_to_front), (moderngl.ZERO, moderngl.SRC_COLOR)
        for i in range(stack.n):
            if stack.count[i] == 0:
                continue
            self.use_target(self.eye_fbo)
            if sun is not None:
                self.ctx.blend_func = eye_blend
            self.draw_slice(eye_vao, stack, i)
            if spreading:  # the buffer after the slice, blurred, into the second buffer, and back
                self.ctx.disable(moderngl.BLEND)
                self.use_target(self.spread_fbo)
                self.draw_slice(light_vao, stack, i)
                self.use_target(self.shadow_fbo)
                self.draw_slice(light[1], stack, i)
                self.ctx.enable(moderngl.BLEND)
            elif sun is not None:  # then the slice attenuates the sun for the slices after it
                self.use_target(self.shadow_fbo)
                self.ctx.blend_func = light_blend  # shadow *= slice attenuation
                self.draw_slice(light_vao, stack, i)
        self.ctx.disable(moderngl.BLEND)
        self.stack = stack

    def extra_stats(self):
        out = super().extra_stats()
        if self.stack is not None:
            out["spacing"] = self.stack.spacing
        if self.taps is not None:
            out["spread_taps"] = list(self.taps)
        return out


class HalfAngle(SVS):
    """Kniss et al. 2003 half-angle slicing: SVS with r = 1/2."""

    name = "half_angle"
    summary = "half-angle slicing (Kniss et al. 2003): SVS with ratio r = 1/2"
    params = tuple(p for p in SVS.params if p.name != "ratio")
    fixed_params = {"ratio": 0.5}
