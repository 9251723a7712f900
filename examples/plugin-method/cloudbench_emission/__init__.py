"""`emission`: emission-absorption ray marching, a GL method that lives outside cloudbench.

Every view sample emits the sun's light scattered once toward the eye as if nothing shadowed it (T_sun = 1):
sigma_s p(w . l) E, composited front to back with the exact step (1 - a) / sigma_t. No march toward the sun, no
light buffer: its frame is what any ray marcher pays before it computes a shadow, a lower bound on the cost of
`raymarch` at the same `steps`. Its view transmittance is the ray marcher's; its radiance is brighter than single
scattering wherever the cloud shadows itself.

What a GL method implements (cloudbench.methods.gl_method.GLMethod does the rest: context, density texture,
eye buffer, timing, counted cost, memory and refusals): its parameters, `setup` (compile and set uniforms)
and `draw_frame` (draw into `self.eye_fbo`: radiance in rgb, view transmittance in alpha).
"""

from __future__ import annotations

import math
from pathlib import Path

from cloudbench.method import Param, Search
from cloudbench.methods import gl
from cloudbench.methods.gl_method import GL_PARAMS, GLMethod

# cloudbench's reference cache keys a method's code by content, shaders included: it hashes every file of a
# module's SHADER_DIR
SHADER_DIR = Path(__file__).parent


class EmissionAbsorption(GLMethod):
    name = "emission"
    kind = "march"
    samples_param = "steps"
    summary = "emission-absorption ray marching: single scattering, no shadow (T_sun = 1): a ray marcher's cost floor"
    params = (
        Param("steps", int, 200, "view samples per ray: its chord through the occupied box in this many intervals",
              lo=1, hi=4096, search=Search(16, 1024, log=True)),
        *GL_PARAMS.values(),  # precision among them, a knob of every GL method
    )
    fixed_params = {"integration": "exact"}  # the shared shader code's per-sample rule: midpoint, exact step

    def setup(self):
        self.setup_gl()
        cam = self.scene.camera
        prog = self.make_program("march", "fullscreen.vert", str(SHADER_DIR / "emission.frag"), self.defines())
        self.set_common_uniforms(prog)
        tan_half = math.tan(math.radians(cam.fov) / 2.0)
        gl.set_uniforms(prog, u_cam_forward=cam.forward, u_cam_right=cam.right, u_cam_up=cam.true_up,
                        u_screen_scale=(tan_half * cam.width / cam.height, tan_half),
                        u_resolution=(float(cam.width), float(cam.height)), u_steps=self.p["steps"],
                        u_has_sun=self.scene.sun is not None)
        self.passes.append("march")

    def draw_frame(self):
        import moderngl

        self.use_target(self.eye_fbo)
        if self.scene.occupied_box is None:  # nothing to march: radiance 0, view transmittance 1
            self.eye_fbo.clear(0.0, 0.0, 0.0, 1.0)
            return
        self.volume.use(0)
        self.ctx.disable(moderngl.BLEND)  # the pass writes its result; a shared context may have blending on
        self.draw(self.vertex_array(self.prog("march")), 3)
