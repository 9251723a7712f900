"""`reference`: deterministic quadrature of the single-scattering integral, written with Dr.Jit.

Along each camera ray (clipped to the box outside which the filtered density
is zero) the path is cut into equal steps of at most `step`; within a step the
extinction is taken at its midpoint and the view attenuation is integrated
exactly (`T_v (1 - a)`), so a homogeneous medium is exact along the view ray.
The sun's optical depth at each step midpoint is marched along a shadow ray
with the same rule. Errors are second order in the step (tests check that
they shrink 4x when the step halves). Albedo, phase and sun irradiance are
constant along a ray, so the kernel integrates one scalar per pixel,

    J = sum_k T_v,k (1 - a_k) T_s(x_k),   L = albedo * p(w . l) * E * J,

and returns the view transmittance T_v alongside: a product of midpoint-rule step attenuations, exact
for a homogeneous medium, second order otherwise.
"""

from __future__ import annotations

import math

import numpy as np

from cloudbench.env import import_drjit
from cloudbench.errors import EnvironmentError_
from cloudbench.method import Method, Param, ReferenceImage, render

from .geometry import ray_box

# Marching stops once the remaining view transmittance or the sun's transmittance is negligible:
# T below exp(-25) ~ 1.4e-11 changes radiance by less than 1e-10 of the sun's own contribution.
_TAU_CUTOFF = 25.0


class Reference(Method):
    name = "reference"
    summary = "deterministic single-scattering quadrature (Dr.Jit); midpoint-rule view transmittance"
    kind = "reference"
    params = (
        Param("step", float, 0.0, "march step in world units; 0 = auto: min(voxel/2, 0.1/max sigma_t, "
              "smallest occupied extent/128), at least the occupied diagonal/4096", lo=0.0),
        Param("shadow_step", float, 0.0, "shadow-ray step in world units; 0 = same as step", lo=0.0),
        Param("pixel_samples", int, 1, "n: stratified n x n rays per pixel, averaged (box filter, as Mitsuba); "
              "1 = the pixel centre, as rasterisation samples", lo=1, hi=16),
        Param("backend", str, "auto", "Dr.Jit backend", choices=("auto", "llvm", "cuda")),
        Param("error_estimate", bool, True, "as a reference: also render at 4x and 2x its step to estimate its own "
              "error (Richardson); false = the same image alone, in about 3/4 of the time, its error not estimated "
              "(reference_noise NaN). No effect on a plain render"),
        Param("refine", int, 4, "as a reference: the image at step / refine (view and shadow step); 1 = the step "
              "itself, 16 times cheaper and about 3e-4 from converged on cumulus: enough against an image whose "
              "own error is far larger (a path tracer's noise). No effect on a plain render", lo=1, hi=64),
    )

    @classmethod
    def session(cls):
        dr = import_drjit()  # a Dr.Jit without a usable backend (no LLVM) fails the run here, before any work
        if not (dr.has_backend(dr.JitBackend.LLVM) or dr.has_backend(dr.JitBackend.CUDA)):
            raise EnvironmentError_("method reference: Dr.Jit has neither an LLVM nor a CUDA backend (on Debian "
                                    "install libllvm19; DRJIT_LIBLLVM_PATH selects the library)")
        return super().session()

    @classmethod
    def reference(cls, scene, params: dict) -> ReferenceImage:
        """The image at the step (`step`, or the auto step) and the shadow step over `refine` (4: a quarter of
        each). With `error_estimate` (the default) also rendered at 4 and 2 times that step, h and h/2 below
        with the default refine, the finest image's error estimated
        by Richardson with the convergence ratio the three measure, q = |I_h - I_h/2| / |I_h/2 - I_h/4|:
        error(I_h/4) ~ |I_h/2 - I_h/4| / (q - 1), or |I_h/2 - I_h/4| itself where q <= 1 (no convergence to
        extrapolate). The auto step is not yet asymptotic: q is about 3 on cumulus, not the 4 of second order,
        and grows as the step shrinks, so the estimate errs high (32x32 cumulus, three variants, against
        h/32: estimated 3.2e-5 / 3.4e-5 / 3.6e-5, true 1.8e-5 / 1.7e-5 / 1.3e-5). Without it only the finest
        image is rendered, and its noise is NaN: an estimate not made is never reported as one. The coarser two
        cost about 5/16 of the finest (the sun's march halves with the view's; 40x40 cumulus: 17 s with them,
        12.7 s without)."""
        params = dict(params)
        step, shadow_step = cls(scene, **params).steps()
        r = cls.resolve_params(params)["refine"]
        # the finest image first and alone: the same render, bit for bit, whether or not an estimate follows
        finest = render(cls, scene, {**params, "step": step / r, "shadow_step": shadow_step / r})
        if not cls.resolve_params(params)["error_estimate"]:
            return ReferenceImage(finest.radiance, finest.transmittance, math.nan, finest.timings,
                                  {"step": step / r, "refine": r, "error_estimate": False})
        images = [render(cls, scene, {**params, "step": step / k, "shadow_step": shadow_step / k})
                  for k in (r / 4, r / 2)] + [finest]
        radiance = [np.asarray(r.radiance, np.float64) for r in images]
        d_coarse, d_fine = (float(np.linalg.norm(a - b)) for a, b in zip(radiance, radiance[1:]))
        norm = float(np.linalg.norm(radiance[2]))
        ratio = d_coarse / d_fine if d_fine > 0 else float("inf")
        error = d_fine / (ratio - 1.0) if ratio > 1.0 else d_fine  # q <= 1: not converging, no extrapolation
        return ReferenceImage(finest.radiance, finest.transmittance, error / norm if norm > 0 else 0.0,
                              finest.timings, {"convergence_ratio": ratio, "step": step / r, "refine": r})

    def steps(self) -> tuple[float, float]:
        """(step, shadow_step) this render takes, known before set-up: the reference renders at fractions."""
        step = self.p["step"] or self.auto_step()
        return step, self.p["shadow_step"] or step

    def auto_step(self) -> float:
        """Fine enough that the quadrature's own error is well below the slice methods' at thousands of
        slices: about 3e-4 relative on cumulus, measured against half the step (tests)."""
        s = self.scene
        sigma_max = s.medium.extinction * float(s.density.max())
        h = float(s.voxel_size.min()) / 2.0
        if sigma_max > 0:
            h = min(h, 0.1 / sigma_max)  # at most 0.1 optical thickness per step
        occupied = s.occupied_box
        if occupied is not None:
            extent = occupied[1] - occupied[0]
            h = min(h, float(extent.min()) / 128.0)  # coarse grids (a homogeneous box is 4^3) still get many steps
            # Stiff media (density x 1e4) would ask for millions of steps per ray; past 4096 steps across the
            # occupied box the exact-step rule stays bounded (every term lies in [0, 1]), only less accurate.
            h = max(h, float(np.linalg.norm(extent)) / 4096.0)
        return h

    @staticmethod
    def _backend(wanted: str) -> str:
        if wanted != "auto":
            return wanted
        dr = import_drjit()
        return "cuda" if dr.has_backend(dr.JitBackend.CUDA) else "llvm"

    @classmethod
    def key_params(cls, scene, params: dict) -> dict:
        """For the reference cache's key: the back end "auto" resolves to here (LLVM and CUDA round differently)."""
        try:
            return {**params, "backend": cls._backend(params["backend"])}
        except (ImportError, EnvironmentError_):  # no usable Dr.Jit here: nothing was rendered with it here either
            return params

    def setup(self):
        dr = import_drjit()
        self.dr = dr
        backend = self._backend(self.p["backend"])
        self.backend = backend
        self.m = __import__(f"drjit.{backend}", fromlist=["Float"])
        s = self.scene
        self.step, self.shadow_step = self.steps()
        self.occupied = s.occupied_box
        zyx = np.ascontiguousarray(s.density.transpose(2, 1, 0)).ravel()
        self.grid = self.m.Float(zyx)
        self.memory["density_grid"] = zyx.nbytes
        self.passes.append("quadrature")

    def frame(self):
        s, cam = self.scene, self.scene.camera
        h, w = cam.height, cam.width
        n_sub = self.p["pixel_samples"] ** 2
        dirs = cam.pixel_directions(self.p["pixel_samples"]).reshape(-1, 3)
        if self.occupied is None:  # empty volume: nothing scatters, nothing attenuates
            self.images = np.zeros((h, w, 3), np.float32), np.ones((h, w), np.float32)
            return
        t0, t1 = ray_box(cam.position, dirs, *self.occupied)
        J, T = self._integrate(dirs, t0, t1)
        if s.sun is None:
            radiance = np.zeros((h * w * n_sub, 3))
        else:
            cos_theta = dirs @ s.sun.direction
            k = s.medium.albedo[None, :] * s.medium.phase_value(cos_theta)[:, None] * s.sun.irradiance[None, :]
            radiance = k * J[:, None]
        radiance = radiance.reshape(h, w, n_sub, 3).mean(axis=2)
        T = T.reshape(h, w, n_sub).mean(axis=2)
        self.images = radiance.astype(np.float32), T.astype(np.float32)

    def _integrate(self, dirs, t0, t1):
        dr, m = self.dr, self.m
        s = self.scene
        Float, UInt32, Array3f = m.Float, m.UInt32, m.Array3f
        # Scene constants enter the kernel as opaque variables, not literals, so one compiled kernel serves
        # every scene of the same structure (a sweep over suns or densities compiles once).
        def const(v, kind=Float):
            return dr.opaque(kind, v)

        res = [int(n) for n in s.resolution]
        size = s.box_max - s.box_min
        scale = [const(float(res[a] / size[a])) for a in range(3)]  # world -> cell units
        offset = [const(float(s.box_min[a] * res[a] / size[a] + 0.5)) for a in range(3)]  # cell centres at +0.5
        top_f = [const(float(res[a] - 1)) for a in range(3)]
        top_i = [const(res[a] - 1, UInt32) for a in range(3)]
        nx, ny = const(res[0], UInt32), const(res[1], UInt32)
        occ_min, occ_max = ([float(c) for c in b] for b in self.occupied)
        grid = self.grid
        sigma_scale = const(float(s.medium.extinction))
        has_sun = s.sun is not None
        l = [float(c) for c in (s.sun.direction if has_sun else np.zeros(3))]

        def density(p):
            # cell-centred trilinear filtering, clamped at the faces (OpenGL LINEAR + CLAMP_TO_EDGE)
            idx, frac = [], []
            for a in range(3):
                u = dr.clip(p[a] * scale[a] - offset[a], 0.0, top_f[a])
                i0 = dr.minimum(UInt32(dr.floor(u)), top_i[a])
                i1 = dr.minimum(i0 + 1, top_i[a])
                idx.append((i0, i1))
                frac.append(u - Float(i0))
            out = Float(0.0)
            for cz, wz in ((idx[2][0], 1.0 - frac[2]), (idx[2][1], frac[2])):
                for cy, wy in ((idx[1][0], 1.0 - frac[1]), (idx[1][1], frac[1])):
                    row = (cz * ny + cy) * nx
                    v0 = dr.gather(Float, grid, row + idx[0][0])
                    v1 = dr.gather(Float, grid, row + idx[0][1])
                    out += wz * wy * dr.lerp(v0, v1, frac[0])
            return out

        def exit_distance(p, d):
            t = Float(1e30)
            for a in range(3):
                if abs(d[a]) > 1e-12:
                    bound = const(occ_max[a] if d[a] > 0 else occ_min[a])
                    t = dr.minimum(t, (bound - p[a]) / const(d[a]))
            return dr.maximum(t, 0.0)

        step, shadow_step = const(float(self.step)), const(float(self.shadow_step))

        cutoff_T = float(np.exp(-_TAU_CUTOFF))
        sun_dir = Array3f(*(const(c) for c in l))

        def shadow_depth(x, needed):
            s_len = exit_distance(x, l)
            # a step without medium scatters nothing ((1 - a) = 0 exactly): its shadow ray is left out (the same
            # bits; a ray through the occupied box's empty corners marched thousands of shadow steps for it)
            ns = dr.select(needed, UInt32(dr.ceil(s_len / shadow_step)), UInt32(0))
            ds = s_len / dr.maximum(Float(ns), 1.0)

            def body(k, tau):
                return k + 1, tau + sigma_scale * density(x + sun_dir * ((Float(k) + 0.5) * ds)) * ds

            _, tau = dr.while_loop((UInt32(0), Float(0.0)), lambda k, tau: (k < ns) & (tau < _TAU_CUTOFF), body)
            return tau

        def march(o, d, t_start, t_end):
            length = dr.maximum(t_end - t_start, 0.0)
            n = UInt32(dr.ceil(length / step))
            dt = length / dr.maximum(Float(n), 1.0)

            def body(i, T, J):
                x = o + d * (t_start + (Float(i) + 0.5) * dt)
                sigma = sigma_scale * density(x)
                a = dr.exp(-sigma * dt)
                if has_sun:
                    J = J + T * (1.0 - a) * dr.exp(-shadow_depth(x, sigma > 0.0))
                return i + 1, T * a, J

            _, T, J = dr.while_loop((UInt32(0), Float(1.0), Float(0.0)),
                                    lambda i, T, J: (i < n) & (T > cutoff_T), body)
            return J, T

        o = Array3f(*[Float(np.full(len(dirs), c)) for c in s.camera.position])
        d = Array3f(*[Float(dirs[:, a]) for a in range(3)])
        J, T = march(o, d, Float(t0), Float(t1))
        T = dr.select(T < np.exp(-_TAU_CUTOFF), 0.0, T)
        return np.array(J, dtype=np.float64), np.array(T, dtype=np.float64)

    def extra_stats(self):
        # The auto step's floor (diagonal / 4096) can override the 0.1-per-step bound on stiff media: what a
        # step really spans is reported, not assumed (cumulus x100: about 1.7).
        sigma_max = self.scene.medium.extinction * float(self.scene.density.max())
        return {"renderer": f"Dr.Jit {self.dr.__version__} ({self.backend})", "step": self.step,
                "shadow_step": self.shadow_step, "max_step_optical_thickness": sigma_max * self.step,
                "max_shadow_step_optical_thickness": sigma_max * self.shadow_step}
