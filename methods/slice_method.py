"""What every slice method shares (docs/design.md §3): the slice count and per-slice rule, the auto shadow
resolution, the frame's slice orientation and its order check, the slice vertex buffer and the blending of
both cases. The GL plumbing is `gl_method.GLMethod`'s; geometry comes from `slicing`."""

from __future__ import annotations

import math

import numpy as np

from cloudbench.method import Param, Search

from . import gl, slicing
from .geometry import ray_box
from .gl_method import GL_PARAMS, INTEGRATION, ORDER, GLMethod
from .light_model import LIGHT_PARAMS, octave_label

__all__ = ["INTEGRATION", "ORDER", "SLICE_PARAMS", "GLSliceMethod", "auto_shadow_resolution"]

SLICE_PARAMS = (
    # the cost knob: from 16 slices (a few percent off on cumulus) to 1024 (under 0.5%, a second a frame here)
    Param("slices", int, 200, "number of slices", lo=1, hi=16384, search=Search(16, 1024, log=True)),
    Param("integration", str, "exact", "per-slice rule (docs/design.md §3): riemann is the paper's; exact_step "
          "= exact view step, sun at the slice; exact = exact step with the sun half an interval in; analytic = "
          "both exponentials integrated", choices=INTEGRATION),
    GL_PARAMS["attenuation"],
    GL_PARAMS["precision"],
    Param("shadow_resolution", int, 0, "shadow buffer texels per side; 0 = auto: the smallest power of two >= "
          "2.5 x slices, where the buffer's own error stays under about 2% of the slicing error, and at most "
          "what the density grid resolves in light space (8 texels per period of the projected grid), 4096 and "
          "GL_MAX_TEXTURE_SIZE (docs/design.md §3.7)", lo=0, hi=8192,
          # the auto rule, or a fixed buffer: 512 texels reaches 1% on cumulus in less than half the auto one's
          # time (issue 36); the light pass draws R^2 texels a slice: 2048 at 428 slices took 7.7 s a frame at
          # 64x64 on llvmpipe (measured), a trial of a minute
          search=Search(choices=(0, 256, 512, 1024))),
    GL_PARAMS["memory_budget_mb"],
    Param("clip", str, "box", "what a slice is clipped to: the occupied box, or bricks, the occupied coarse cells "
          "(clip_cell^3 voxels) within it, so a cloud with holes does not shade the air between its parts (the "
          "same image to float rounding: outside them every sample reads density 0)", choices=("box", "bricks")),
    Param("clip_cell", int, 8, "bricks: voxels per side of a coarse cell (small cells clip tighter and draw more "
          "instances a slice)", lo=2, hi=256, applies=("clip", ("bricks",))),
) + LIGHT_PARAMS

BRICK_UNIT = 6  # texture unit of the brick corners (slice.vert, clip = bricks)
BRICK_ORDERS_KEPT = 4  # orientations whose sorted bricks stay uploaded (a still view, BR's light and eye plans)


# Measured on cumulus (svs and half_angle, 64x64 and 256x256 alike): with R texels per side against 4096,
# the error at N slices is 1-2% higher at R = 2.56 N (N = 200, 400, 800) and 15-19% higher at R = 1.28 N.
# The slicing error falls as N^-2 and the buffer's as about R^-2.3, so R must grow with N.
AUTO_SHADOW_TEXELS_PER_SLICE = 2.5
# The light pass draws R^2 texels per slice: past 4096 (1024 slices: 11.6 s a frame on llvmpipe) the rule
# would ask 16384^2 at 4096 slices, hours a frame. Above 1638 slices the buffer's floor shows again.
AUTO_SHADOW_MAX = 4096


# A finer buffer than the grid can fill stores little new: the sun's transmittance is a projection of the
# trilinearly filtered density, whose finest detail along a light axis a is one period of the projected grid,
# 1 / sum_i |a_i| / h_i. Trilinear filtering has kinks at every cell face, so bilinear reconstruction keeps
# gaining past two texels a period. Measured on cumulus (128x128x64; svs and half_angle, 64x64, against the
# quadrature; about 220 periods across the occupied box in light space at the default sun): at 800 slices the
# error is 2.7x the 4096-texel buffer's at 2 texels a period (512), 1.2x at 4 (1024), 1.03x at 8 (2048); at 4
# an oblique sun's 400 -> 800 slice error ratio fell to 1.9 (second order lost: tests/test_slice_methods.py).
# At 8 the cumulus grid never binds before the slice rule does; coarser grids (the shipped 64x64x32 OpenVDB
# cumulus, a single voxel, an empty grid) stop at what they can show. Only where the medium fades to zero
# inside the box: density that reaches a box face ends there in a jump, a detail of every size (a 4^3
# homogeneous cube at 800 slices lost its convergence under a 64-texel bound).
AUTO_SHADOW_TEXELS_PER_VOXEL = 8.0


def grid_texels(scene, light: slicing.LightFrame) -> float:
    """Texels per side that resolve the density grid's light-space footprint over the frame `light`."""
    h = scene.voxel_size
    return AUTO_SHADOW_TEXELS_PER_VOXEL * max(float(light.size[0] * np.sum(np.abs(light.u_axis) / h)),
                                              float(light.size[1] * np.sum(np.abs(light.v_axis) / h)))


def auto_shadow_resolution(slices: int, max_texture_size: int, grid_limit: float | None = None) -> int:
    """The slice rule's power of two, bounded by `grid_limit` texels (rounded up to a power of two too)."""
    wanted = 1 << math.ceil(math.log2(AUTO_SHADOW_TEXELS_PER_SLICE * slices))
    if grid_limit is not None:
        wanted = min(wanted, 1 << math.ceil(math.log2(max(grid_limit, 1.0))))
    return min(wanted, AUTO_SHADOW_MAX, max_texture_size)


class GLSliceMethod(GLMethod):
    """A stack of slices composited into the eye buffer: orientation, order check, vertex buffer, blending."""

    kind = "slice"
    has_floor = True
    samples_param = "slices"

    def __init__(self, scene, **params):
        super().__init__(scene, **params)
        self.ordered: slicing.OrderedAxes | None = None  # the last frame's slicing and its order check
        self._visible_dirs: np.ndarray | None = None
        self.vbo = None
        # clip = bricks: what the bricks are of, the uploaded orders, each program's plan and each vertex array's key
        # (an update releases the GL objects and runs this again)
        self._bricks_key, self._brick_orders, self._plan_orders, self._vao_keys = None, {}, {}, {}
        self._bound_bricks = None

    @classmethod
    def label(cls, params: dict) -> str:
        """A shadow resolution other than the method's default is its own series."""
        default = cls.param("shadow_resolution").default
        res = params.get("shadow_resolution", default)
        cell = params.get("clip_cell", cls.param("clip_cell").default)
        bricks = (f" (bricks{'' if cell == cls.param('clip_cell').default else f' {cell}'})"
                  if params.get("clip", "box") == "bricks" else "")
        return (cls.name if res == default else f"{cls.name} (shadow {int(res)})") + bricks + octave_label(params)

    def slice_box(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The box the slices and the light passes cover: the occupied part of the scene's (None: the grid is
        empty, and a frame is a clear). Texture coordinates stay those of the whole box."""
        return self.scene.occupied_box

    def light_frame(self) -> slicing.LightFrame:
        """The sun's orthographic frame fitted to the slice box (a scene with a sun)."""
        box = self.slice_box() or (self.scene.box_min, self.scene.box_max)
        return slicing.light_frame(self.scene.sun.direction, *box)

    def shadow_resolution(self) -> int:
        """The shadow buffer's texels per side: the parameter, or the rule above where it is 0."""
        res = self.p["shadow_resolution"]
        if res:
            return res
        s, limit = self.scene, None
        box = s.occupied_box
        if s.sun is not None and box is None:
            limit = 1.0  # an empty grid: nothing is ever drawn into the buffer
        elif s.sun is not None and np.all(box[0] > s.box_min) and np.all(box[1] < s.box_max):
            limit = grid_texels(s, self.light_frame())
        return auto_shadow_resolution(self.p["slices"], gl.device_limits()["max_texture_size"], limit)

    def frame_axes(self, sun, ratio: float) -> slicing.SliceAxes:
        """The frame's slice orientation, bent toward the eye axis where `ratio` would composite some pixel
        that sees the box out of order (docs/design.md §3); the check is redone only when view or sun move."""
        cam = self.scene.camera
        key = (tuple(cam.view_vector), None if sun is None else tuple(sun), ratio)
        if self.ordered is None or self._ordered_key != key:
            if self._visible_dirs is None:
                dirs = cam.pixel_directions()
                t0, t1 = ray_box(cam.position, dirs, self.scene.box_min, self.scene.box_max)
                self._visible_dirs = dirs[t1 > t0]
            self.ordered = slicing.ordered_slice_axes(cam.view_vector, sun, ratio, self._visible_dirs)
            self._ordered_key = key
        return self.ordered.axes

    def defines(self, **extra) -> dict:
        return super().defines(BRICKS=self.clips_bricks(), **extra)

    def clips_bricks(self) -> bool:
        return self.p["clip"] == "bricks"

    def bricks(self) -> slicing.Bricks:
        """The occupied bricks of this scene, from Scene.occupancy: made again only where the density grid, its box
        or the cell changed (an update that changed nothing keeps them, and their uploaded orders)."""
        s, cell = self.scene, self.p["clip_cell"]
        box = self.slice_box() or (s.box_min, s.box_max)  # an empty grid: no occupied cell, no brick
        key = (id(s.density), cell, tuple(np.concatenate(box)))
        if self._bricks_key != key:
            for _, texture in self._brick_orders.values():
                self.owned.remove(texture)
                texture.release()
            self._bricks = slicing.bricks(s.occupancy(cell), s.box_min, s.box_max, cell, s.resolution, *box)
            self._brick_orders, self._bricks_key = {}, key
        return self._bricks

    def brick_order(self, plan: slicing.SlicePlan):
        """The bricks sorted along `plan`'s normal and uploaded: made when the orientation (or the bricks) change,
        kept for the last BRICK_ORDERS_KEPT (a still view uploads nothing after its first frame). Asked again at
        every draw (a dictionary lookup), so a draw never holds an order that was released."""
        import moderngl

        bricks = self.bricks()
        key = (tuple(plan.normal), plan.s_min, plan.spacing, plan.n)
        if key not in self._brick_orders:
            while len(self._brick_orders) >= BRICK_ORDERS_KEPT:
                _, texture = self._brick_orders.pop(next(iter(self._brick_orders)))
                self.owned.remove(texture)
                texture.release()
            order = slicing.brick_order(bricks, plan)
            rows, width = order.texels.shape[:2]
            texture = self.own(self.ctx.texture((width, rows), 4, order.texels.tobytes(), dtype="f4"))
            texture.filter = (moderngl.NEAREST, moderngl.NEAREST)
            self._brick_orders[key] = (order, texture)
        self.memory["slice_bricks"] = sum(t.size[0] * t.size[1] * 16 for _, t in self._brick_orders.values())
        return self._brick_orders[key]

    def extra_stats(self):
        out = super().extra_stats()
        if self.clips_bricks() and self.slice_box() is not None:
            b, (lo, hi) = self.bricks(), self.slice_box()
            # where the medium reaches a face of the box the slice's rim there carries density, and the bricks' rim
            # (the same line in rounded pieces) can put a pixel within rounding of it on the other side (§3.9)
            at_face = bool(np.any(lo <= self.scene.box_min) or np.any(hi >= self.scene.box_max))
            out.update(bricks=len(b.lo), clip_empty_fraction=b.empty_fraction, clip_medium_at_box_face=at_face)
        if self.ordered is not None:
            axes = self.ordered.axes
            out.update(case=axes.case, ratio_used=self.ordered.ratio_used,
                       order_violation_fraction=self.ordered.violation_fraction,
                       theta_e_deg=math.degrees(axes.theta_e), theta_s_deg=math.degrees(axes.theta_s))
        if self.scene.sun is not None:
            out["shadow_resolution"] = self.shadow_resolution()
        out["order"] = ORDER[self.p["integration"]] if self.p["attenuation"] == "exp" else 1
        return out

    def slice_arrays(self, count: int, *keys):
        """The vertex array of each program `key` over the slice index buffer: (i, k) for slice i = 0 .. count-1
        and polygon vertex k = 0 .. 5, made once at set-up (again only if a frame needs more slices), so a frame
        uploads nothing: the vertex shader makes the polygon from the plan's uniforms (`use_plan`)."""
        index = slicing.slice_vertex_index(count)
        if self.vbo is None or self.vbo.size < index.nbytes:
            for obj in [self.vbo, *self.vaos.values()] if self.vbo is not None else []:
                self.owned.remove(obj)
                obj.release()
            self.vaos = {}
            self.vbo = self.own(self.ctx.buffer(index.tobytes()))
            self.memory["slice_vertices"] = self.vbo.size
        vaos = [self.vertex_array(self.prog(key), self.vbo) for key in keys]
        self._vao_keys.update({id(v): key for v, key in zip(vaos, keys)})
        return vaos

    def use_plan(self, plan: slicing.SlicePlan, *keys):
        """The frame's slices, for each program `key` that draws them: the planes, and the box they cut (with
        clip = bricks, the bricks sorted along the plan's normal)."""
        for key in keys:
            gl.set_uniforms(self.prog(key), u_slice_normal=plan.normal, u_slice_s_min=plan.s_min,
                            u_slice_spacing=plan.spacing, u_slice_lo=plan.lo, u_slice_hi=plan.hi)
        if self.clips_bricks():
            self.brick_order(plan)
            self._plan_orders.update({key: plan for key in keys})
            for key in keys:
                gl.set_uniforms(self.prog(key), u_bricks=BRICK_UNIT)
            self._bound_bricks = None

    def draw_slice(self, vao, i: int):
        k = slicing.SLICE_POLYGON_VERTICES
        if not self.clips_bricks():
            self.draw(vao, k, k * i, fan=True)
            return
        key = self._vao_keys[id(vao)]
        order, texture = self.brick_order(self._plan_orders[key])
        n = int(order.count[i])
        if n == 0:  # the plane crosses no brick: nothing of it can meet medium
            return
        if self._bound_bricks is not texture:
            texture.use(BRICK_UNIT)
            self._bound_bricks = texture
        gl.set_uniforms(self.prog(key), u_brick_first=int(order.first[i]))
        self.draw(vao, k, k * i, fan=True, instances=n)
        self.counts["brick_instances"] = self.counts.get("brick_instances", 0) + n

    def clear_eye(self, back_to_front: bool):
        import moderngl

        self.use_target(self.eye_fbo)
        self.eye_fbo.clear(0.0, 0.0, 0.0, 1.0)  # radiance 0, view transmittance 1
        self.ctx.enable(moderngl.BLEND)
        self.ctx.blend_func = self.eye_blend(back_to_front)

    @staticmethod
    def eye_blend(back_to_front: bool):
        """The fragment writes (C, a). Back to front: S = C + a S, T = a T. Front to back: S = S + a* C,
        a* = a a* (alpha holds the accumulated view transmittance)."""
        import moderngl

        if back_to_front:
            return (moderngl.ONE, moderngl.SRC_ALPHA, moderngl.ZERO, moderngl.SRC_ALPHA)
        return (moderngl.DST_ALPHA, moderngl.ONE, moderngl.ZERO, moderngl.SRC_ALPHA)
