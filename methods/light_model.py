"""The light model every GL method shares (docs/design.md §10, §14): what the sun's light carries through the
medium and how a method's shaders are told. Single scattering (the paper's), Wrenninge's octave approximation
of multiple scattering, Kniss et al. 2003's blurred indirect term, and multiple scattering by grid diffusion
(its solve in `diffusion` and `diffusion_gl`). The slice methods propagate it slice to
slice through their light buffers, the ray marcher through its secondary march or light volume; both read the
same parameters, channels, extinctions and defines from here."""

from __future__ import annotations

import numpy as np

from cloudbench.errors import ParameterError
from cloudbench.method import Param

from . import diffusion, diffusion_gl

# Wrenninge's octave approximation of multiple scattering (docs/design.md §10), for every GL method:
# L = sum_i L_1(sigma_s a^i, sun path extinction sigma_t b^i, anisotropy g c^i); the view keeps sigma_t.
# Each octave's sun transmittance is one channel of the light buffer, volume or march (four at most).
OCTAVE_PARAMS = (
    Param("scattering", str, "single", "single = single scattering (the paper's); octaves = Wrenninge's octave "
          "approximation of multiple scattering; diffusion = exact single scattering plus orders >= 2 from a "
          "flux-limited diffusion solve on a grid (no fitted constant)", choices=("single", "octaves", "diffusion")),
    Param("octaves", int, 3, "octaves N (scattering = octaves): one light channel each", lo=1, hi=4,
          applies=("scattering", ("octaves",))),
    Param("octave_scattering", float, 0.5, "a: octave i scatters with sigma_s a^i", lo=0.0, hi=1.0,
          applies=("scattering", ("octaves",))),
    Param("octave_extinction", float, 0.5, "b: octave i's sun path has extinction sigma_t b^i (a <= b: no "
          "energy created)", lo=0.0, hi=1.0, applies=("scattering", ("octaves",))),
    Param("octave_phase", float, 0.5, "c: octave i's Henyey-Greenstein anisotropy is g c^i (every lobe's; a "
          "tabulated phase, mie, is blended toward isotropic instead: c^i p + (1 - c^i) / (4 pi))", lo=0.0, hi=1.0,
          applies=("scattering", ("octaves",))),
)


# What the light model's components keep from one frame of a sequence to the next (GLMethod.caches)
CACHES = dict(diffusion_gl.CACHES)

# Every GL method's light parameters: the scattering choice, the octaves' and the diffusion solve's.
LIGHT_PARAMS = OCTAVE_PARAMS + diffusion.DIFFUSION_PARAMS


# Kniss et al. 2003's indirect term and the sideways spread of light (docs/design.md §10), for the methods
# whose light buffer propagates slice to slice (svs, half_angle): a second light buffer whose channels are
# blurred as they propagate. The blur's variance per axis grows as spread^2 mean free paths^2 (at density 1)
# per unit optical depth crossed: zero in empty space, independent of the slice count.
SPREAD_MAX = 16.0
_KNISS = ("scattering", ("kniss",))  # where the Kniss parameters do anything
KNISS_PARAMS = (
    Param("indirect_scattering", float, 1.0, "Kniss: the indirect light scatters albedo x this of what it "
          "extinguishes, isotropically (above 1 it adds light, as the octaves' sum of a^i does)", lo=0.0, hi=4.0,
          applies=_KNISS),
    Param("indirect_extinction_r", float, 0.25, "Kniss: scale of sigma_t on the indirect light's path, red",
          lo=0.0, hi=1.0, applies=_KNISS),
    Param("indirect_extinction_g", float, 0.25, "Kniss: the same, green", lo=0.0, hi=1.0, applies=_KNISS),
    Param("indirect_extinction_b", float, 0.25, "Kniss: the same, blue", lo=0.0, hi=1.0, applies=_KNISS),
    Param("indirect_spread", float, 1.0, "Kniss: sideways spread of the indirect light (its blur's standard "
          "deviation: spread mean free paths at density 1 x sqrt(optical depth crossed))", lo=0.0, hi=SPREAD_MAX,
          applies=_KNISS),
)
OCTAVE_SPREAD_PARAM = Param(
    "octave_spread", float, 0.0, "octaves: sideways spread of octave i's light, blurred as it propagates (standard "
    "deviation i x spread mean free paths at density 1 x sqrt(optical depth crossed)); 0 = none, no second buffer",
    lo=0.0, hi=SPREAD_MAX, applies=("scattering", ("octaves",)))


def spreading_params() -> tuple:
    """The scattering choices and parameters of a method with a propagating light buffer."""
    choices = (*OCTAVE_PARAMS[0].choices, "kniss")
    scattering = Param("scattering", str, "single", OCTAVE_PARAMS[0].help + "; kniss = Kniss et al. 2003's "
                       "blurred indirect term", choices=choices)
    resolution = Param("spread_resolution", int, 0, "texels per side of the spread buffer, which carries the "
                       "channels that spread (they are blurred: coarser than the shadow buffer); 0 = auto: a "
                       "quarter of the widest channel's spread across the box per texel, 8 to 128 and at most the "
                       "shadow buffer's", lo=0, hi=4096, applies=("scattering", ("octaves", "kniss")))
    return (scattering, *LIGHT_PARAMS[1:], OCTAVE_SPREAD_PARAM, *KNISS_PARAMS, resolution)


def octave_label(params: dict) -> str:
    """The series suffix of the multiple-scattering approximation ('' for single scattering)."""
    mode = params.get("scattering", "single")
    if mode == "kniss":
        w, r, g, b, s = (params.get(p.name, p.default) for p in KNISS_PARAMS)
        ext = f"{r:g}" if r == g == b else f"{r:g}/{g:g}/{b:g}"
        return f" + Kniss ({w:g}, {ext}, spread {s:g})"
    if mode == "diffusion":
        defaults = {p.name: p.default for p in diffusion.DIFFUSION_PARAMS}
        changed = [f"{k.removeprefix('diffusion_')} {params[k]}" for k in ("diffusion_limiter", "diffusion_cell")
                   if k in params and params[k] != defaults[k]]
        changed += [params["diffusion_solver"]] if params.get("diffusion_solver", defaults["diffusion_solver"]) != \
            defaults["diffusion_solver"] else []
        changed += ["cold"] if not params.get("diffusion_warm_start", True) else []  # a sequence's frames from zero
        changed += ["no extrapolation"] if not params.get("diffusion_extrapolate", True) else []
        return " + diffusion" + (f" ({', '.join(changed)})" if changed else "")
    if mode != "octaves":
        return ""
    n, a, b, c = (params.get(p.name, p.default) for p in OCTAVE_PARAMS[1:])
    spread = params.get("octave_spread", 0.0)
    return f" + {n} octaves ({a:g}, {b:g}, {c:g})" + (f", spread {spread:g}" if spread else "")


class LightModel:
    """The light model of one render, from the method's resolved parameters (a method without the octave or
    Kniss parameters is single scattering)."""

    def __init__(self, method: str, params: dict):
        self.p = params
        if self.octaves() and params["octave_scattering"] > params["octave_extinction"]:
            raise ParameterError(f"method {method}: octave_scattering = {params['octave_scattering']:g} exceeds "
                                 f"octave_extinction = {params['octave_extinction']:g}; a <= b or the octaves "
                                 f"create energy (Wrenninge 2013)")
        if self.diffusion():
            diffusion.check_params(method, params)

    def octaves(self) -> int:
        """Octaves rendered: 0 for single scattering (and for a method without the octave parameters)."""
        return self.p["octaves"] if self.p.get("scattering") == "octaves" else 0

    def kniss(self) -> bool:
        return self.p.get("scattering") == "kniss"

    def diffusion(self) -> bool:
        """Whether orders >= 2 come from the grid diffusion solve (the method's shaders then add its term)."""
        return self.p.get("scattering") == "diffusion"

    def channels(self) -> int:
        """Channels of the sun's transmittance in light buffers and volumes: one per octave (Kniss: the direct
        sun and the indirect RGB), or one."""
        return 4 if self.octaves() or self.kniss() else 1

    def extinction(self) -> np.ndarray:
        """Per light channel, the scale of sigma_t on its sun path: b^i for octave i; Kniss: 1, then the
        indirect extinctions; single scattering: 1."""
        if self.octaves():
            return self.p["octave_extinction"] ** np.arange(4.0)
        if self.kniss():
            return np.array([1.0, *(self.p[f"indirect_extinction_{c}"] for c in "rgb")])
        return np.ones(4)

    def spread(self) -> np.ndarray | None:
        """Per light channel, the sideways spread (in mean free paths at density 1 per sqrt(optical depth)),
        or None where no channel spreads (then there is no second light buffer)."""
        if self.octaves() and self.p.get("octave_spread", 0.0) > 0:
            return self.p["octave_spread"] * np.arange(4.0)  # octave i spreads i times as wide; 0 is single's
        if self.kniss() and self.p["indirect_spread"] > 0:
            return self.p["indirect_spread"] * np.array([0.0, 1.0, 1.0, 1.0])
        return None

    def defines(self) -> dict:
        return {"OCTAVES": self.octaves(), "KNISS": int(self.kniss())}

    @staticmethod
    def convergence_history(scene, params: dict, solver: str = "sweeps") -> list[tuple[float, float]]:
        """(fine-grid sweep equivalents, relative residual) at each refresh of the diffusion solve on the CPU, by
        the GPU's sweeps or the multigrid solve, for a report's plot (`diffusion_tools.convergence_history`;
        experiments reach it through the method class, which they may import, as `light_model_type`)."""
        from .diffusion_tools import convergence_history

        return convergence_history(scene, params, solver)

    @staticmethod
    def reference_fluence(scene, params: dict) -> tuple[float, float]:
        """(max phi_d, max |F|) of the CPU reference solver (`diffusion.solve_reference`, converged: not the GPU
        solve) for a method's resolved parameters `params`, both with E in them; (0, 0) where nothing is solved.
        For bounds on a render that must not come from the solve being judged."""
        from .diffusion_tools import solve_scene

        _, phi, flux, _ = solve_scene(scene, params)
        if phi is None:
            return 0.0, 0.0
        return float(phi.max()), 0.0 if flux is None else float(np.linalg.norm(flux, axis=-1).max())

    def components(self, method) -> list:
        """The parts of `method`'s render that have textures, passes and caches of their own (`gl_method`'s
        component hooks): the diffusion solve, active where scattering = diffusion."""
        return [diffusion_gl.Diffusion(method, self.diffusion())]

    def uniforms(self) -> dict:
        """What every program of the method gets (a shader that does not read one simply lacks it)."""
        out = {"u_light_extinction": self.extinction()}
        if self.octaves():
            out["u_octave"] = np.array([self.p["octave_scattering"], self.p["octave_extinction"],
                                        self.p["octave_phase"]])
        if self.kniss():
            out["u_indirect"] = float(self.p["indirect_scattering"])
        return out
