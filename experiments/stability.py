"""Numerical stability on the stiff and extreme cases of docs/design.md §6, for every method.

Each case is a scene variant (and, for the paper-formulation variants, method parameters). Every method
renders it at its defaults unless the case is about a parameter; the real-time methods (slices, ray
marching) also render it with every discretisation along a ray 4x finer (`Method.refined`: slices and
light slices, view and light steps), to see whether the error falls (the quick run: on QUICK_CONVERGENCE
only). A row passes when the image is finite, non-negative and bounded by the single-scattering bound
albedo * max p * E (no single-scattered radiance can exceed it).
A case states which methods it expects to refuse it and for which declared reason: such a row is not
applicable (counted apart, never a pass); any other refusal fails the suite, and so does a suite where
nothing rendered.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from cloudbench import plugins
from cloudbench.experiment import Experiment
from cloudbench.report import expected, figure, markdown
from cloudbench.runner import Cell

from .common import quadrature, realtime_methods, sun_at_angle

SCENE = "cumulus"


@dataclass(frozen=True)
class Case:
    name: str
    overrides: tuple = ()
    params: dict = field(default_factory=dict)  # method parameters, for the real-time methods only
    methods: tuple | None = None  # None: every registered method
    default_config: bool = True  # False: a paper-formulation or precision variant, expected to misbehave
    refusals: dict = field(default_factory=dict)  # method -> the declared reason it is expected to refuse with
    samples: int | None = None  # samples along a ray (slices or steps), for the real-time methods only
    sequence: bool = False  # an animated case: a row per frame, no 4x render


def _volume_file(name: str) -> str:
    """A grid shipped in the scenes' data folder: single_voxel.npy is 16x16x8 zeros with [8, 8, 4] = 1;
    thin_sheet.npy is 32x32x16 zeros with [4:28, 4:28, 8] = 1, one voxel thick (the thinnest support the
    filter allows); cumulus_64x64x32.vdb is the OpenVDB file of scene cumulus_vdb (the cumulus box, which
    the scene's own box_min / box_max give here); pulse_{frame:04d}.npy is a three-frame sequence, the single
    voxel, then an all-zero grid, then the voxel again."""
    # relative to the scene file (scenes/, installed or not), so a stored table loads its scenes on any machine
    return f'volume.file="data/{name}"'


def cases(quick: bool, res: str) -> list[Case]:
    angle = lambda a: sun_at_angle(SCENE, a, [res])  # noqa: E731
    wide = lambda a: sun_at_angle(SCENE, a, [res, "camera.fov=120.0", "camera.position=[0.1,-1.2,0.2]"])  # noqa: E731
    realtime = tuple(realtime_methods())
    # delta tracking through 1e4 x the density needs about 1e6 majorant steps per ray
    stiff = {"mitsuba": "stiff_majorant"}
    in_medium = {"mitsuba": "camera_in_medium"}
    out = [Case(f"density x{scale:g}", (f"medium.extinction={30.0 * scale:g}",), refusals=stiff if scale > 1e3 else {})
           for scale in ((1e-4, 1.0, 1e4) if quick else (1e-4, 1e-2, 1.0, 1e2, 1e4))]
    out += [
        Case("empty volume", ("volume.generator=\"homogeneous\"", "volume.density=0.0", "volume.resolution=[4,4,4]",
                              "volume.seed=0")),
        Case("single voxel", (_volume_file("single_voxel.npy"),)),
        Case("thin sheet", (_volume_file("thin_sheet.npy"),)),
        # a real-format volume through every method: the shipped OpenVDB cumulus (64x64x32, read by OpenVDB)
        Case("OpenVDB volume (cumulus 64x64x32)", (_volume_file("cumulus_64x64x32.vdb"),)),
        Case("sun behind camera (v.l=+1)", (angle(0.0),)),
        Case("sun in front (v.l=-1)", (angle(180.0),)),
        Case("v.l=+1e-3", (angle(math.degrees(math.acos(1e-3))),)),
        Case("v.l=-1e-3", (angle(math.degrees(math.acos(-1e-3))),)),
        Case("sun grazing the slices (r=0, v.l=1e-3)", (angle(math.degrees(math.acos(1e-3))),),
             {"ratio": 0.0}, ("svs",), False),
        Case("fov 5", ("camera.fov=5.0", "camera.position=[0.6,-22.0,0.9]")),
        Case("fov 120", ("camera.fov=120.0", "camera.position=[0.1,-1.2,0.2]")),
        # a wide field near the switch: there the requested normal would composite some pixels in reverse
        *[Case(f"fov 120, sun {a:g} deg from the view", ("camera.fov=120.0", "camera.position=[0.1,-1.2,0.2]",
                                                        wide(a))) for a in (85.0, 95.0)],
        Case("camera on the box face", ("camera.position=[0.1,-1.0,0.2]",), refusals=in_medium),
        Case("camera inside the box", ("camera.position=[0.75,-0.8,0.3]", "camera.look_at=[0.0,0.0,0.0]"),
             refusals=in_medium),
        Case("albedo 0", ("medium.albedo=0.0",)),
        Case("albedo 1", ("medium.albedo=1.0",)),
        Case("hg g=+0.99", ("medium.phase=\"hg\"", "medium.hg_g=0.99")),
        Case("hg g=-0.99", ("medium.phase=\"hg\"", "medium.hg_g=-0.99")),
        # about the sharpest forward peak the Mie table holds (cloudbench/scene/mie.py: at 12.5 um Mie theory's phase
        # function integrates to 1.0012 on it, at 15 um to 1.0021, refused), a peak of 981 per steradian, in view:
        # the sun in front
        Case("mie r_eff=12.5um, sun in front", ("medium.phase=\"mie\"", "medium.mie_effective_radius=12.5",
                                                 angle(180.0))),
    ]
    for n in (1, 2, 4096):
        # 4096 slices' stiffness is in the eye and light buffers' per-slice opacity (about 1e-3), whatever the
        # light buffer's size; the auto rule's 4096^2 texels a slice cost 40 s a frame in the quick suite, so the
        # slice methods take 512 there (BR's default)
        light = {"shadow_resolution": 512} if quick and n > 1000 else {}
        out.append(Case(f"{n} samples (slices or steps)", (), light, samples=n, methods=realtime))
    out.append(Case("light volume (raymarch shadow=volume)", (), {"shadow": "volume"}, ("raymarch",)))
    octaves = {"scattering": "octaves", "octaves": 4, "octave_scattering": 0.9, "octave_extinction": 0.9}
    out.append(Case("octaves (4, a = b = 0.9), albedo 1", ("medium.albedo=1.0",), octaves, realtime))
    out.append(Case("octaves (4, a = b = 0.9), density x100", ("medium.extinction=3000",), octaves, realtime))
    # the spread pass (svs, half_angle) at wide spreads (octave 3 of spread 3 spreads 9 mean free paths per
    # sqrt(optical depth), about as wide as cumulus's spread buffer resolves at 200 slices)
    spreading = ("svs", "half_angle")
    spread = {**octaves, "octave_spread": 3.0}
    kniss = {"scattering": "kniss", "indirect_scattering": 4.0, "indirect_spread": 8.0}
    for label, params in (("octaves + spread 3", spread), ("Kniss (w = 4, spread 8)", kniss)):
        out.append(Case(f"{label}, albedo 1", ("medium.albedo=1.0",), params, spreading))
        out.append(Case(f"{label}, density x100", ("medium.extinction=3000",), params, spreading))
    # grid diffusion (docs/design.md §14) where its solve is stiff or degenerate; the quick suite solves on cells
    # of 4 voxels (an eighth of the cells, CI's budget)
    diffusion = {"scattering": "diffusion", **({"diffusion_cell": 4} if quick else {})}
    for label, overrides in (("empty volume", ("volume.generator=\"homogeneous\"", "volume.density=0.0",
                                               "volume.resolution=[4,4,4]", "volume.seed=0")),
                             ("albedo 1", ("medium.albedo=1.0",)), ("density x100", ("medium.extinction=3000",)),
                             ("single voxel", (_volume_file("single_voxel.npy"),)),
                             ("sun at the horizon", ("sun.direction=[0.8,-0.6,0.0]",)),
                             ("hg g=0.8 (P1 term)", ("medium.phase=\"hg\"", "medium.hg_g=0.8"))):
        out.append(Case(f"diffusion, {label}", overrides, diffusion, realtime))
    # Sequences (docs/design.md §16): each frame is a row, and the pair passes only where every frame does. What
    # a frame hands the next (kept caches, an uploaded density, a slicing) must survive an empty frame, a sun
    # that crosses the horizon and a camera that passes through the box.
    out.append(Case("sequence: the volume empty for a frame", (_volume_file("pulse_{frame:04d}.npy"),
                                                               "animation.frames=3"), sequence=True))
    out.append(Case("sequence: the sun crossing the horizon", (
        "animation.frames=3", "animation.key=[{frame=0, sun.direction=[0.8,-0.45,0.4]}, "
        "{frame=2, sun.direction=[0.8,-0.45,-0.4]}]"), sequence=True))
    out.append(Case("sequence: the camera through the box", (
        "animation.frames=3", "animation.key=[{frame=0, camera.position=[0.2,-3.0,0.3], "
        "camera.look_at=[0.2,0.0,0.3]}, {frame=2, camera.position=[0.2,3.0,0.3], camera.look_at=[0.2,6.0,0.3]}]"),
        refusals=in_medium, sequence=True))
    # Allocation failures: before, a shadow volume the driver could not allocate rendered black, silently.
    # Where a device takes 4096^2 x 201 layers as a 3-D texture, the 13 GB still exceed the budget.
    out.append(Case("shadow volume beyond the device", (), {"shadow_resolution": 4096}, ("behrens_ratering",),
                    refusals={"behrens_ratering": "device_limit|memory_budget"}))
    out.append(Case("shadow volume over the memory budget", (), {"light_slices": 1200, "memory_budget_mb": 1024.0},
                    ("behrens_ratering",), refusals={"behrens_ratering": "memory_budget"}))
    for bits in (8, 16):
        out.append(Case(f"{bits}-bit buffers", (), {"precision": bits}, realtime, False))
    for scale in ((1.0, 1e2) if quick else (1.0, 1e2, 1e4)):
        dens = (f"medium.extinction={30.0 * scale:g}",)
        out.append(Case(f"linear attenuation, density x{scale:g}", dens, {"attenuation": "linear"}, realtime, False))
        out.append(Case(f"riemann, density x{scale:g}", dens, {"integration": "riemann"}, realtime, False))
        if scale != 1.0:
            out.append(Case(f"8-bit buffers, density x{scale:g}", dens, {"precision": 8}, realtime, False))
    return out


# The quick suite (CI) checks convergence at 4x on these cases only, where the full run checks every case: the 4x
# slice frames were two thirds of its time (800 slices, 5 to 27 s a frame on CI's 2 cores), and no verdict reads
# them (convergence is a report column; tests/test_slice_methods.py gates each method's order).
QUICK_CONVERGENCE = ("density x1", "hg g=+0.99", "OpenVDB volume (cumulus 64x64x32)")


def cells(quick: bool) -> list[Cell]:
    n = 32 if quick else 96
    res = f"camera.resolution=[{n},{n}]"
    spp = 16 if quick else 64
    realtime = set(realtime_methods())
    out = []
    for case in cases(quick, res):
        for method in case.methods or plugins.method_names(builtin=True):
            params = dict(case.params) if method in realtime else {}
            if "shadow_resolution" in params and plugins.get_method(method).kind != "slice":
                del params["shadow_resolution"]  # the slice methods' light buffer (raymarch's means its light volume)
            if method in realtime and case.samples is not None:
                # the samples along a view ray only (BR's light slices stay: 4096 of them would make a shadow
                # volume beyond GL_MAX_3D_TEXTURE_SIZE, a refusal, not the case)
                params[plugins.get_method(method).samples_param] = case.samples
            if method == "mitsuba":
                params = {"spp": spp}
            labels = {"case": case.name, "default_config": case.default_config, "samples_factor": 1,
                      "expected_refusal": case.refusals.get(method, "")}
            out.append(Cell.make(SCENE, method, params, (res, *case.overrides), labels, reference=quadrature(quick)))
            # at 4x slices BR's default shadow volume is 512 x 512 x 801 layers (840 MB): full runs only
            if (method in realtime and case.samples is None and not case.refusals and not case.sequence
                    and not (quick and (method == "behrens_ratering" or case.name not in QUICK_CONVERGENCE))):
                finer = plugins.get_method(method).refined(params, 4)
                out.append(Cell.make(SCENE, method, finer, (res, *case.overrides), {**labels, "samples_factor": 4},
                                     reference=quadrature(quick)))
    return out


def single_scattering_bound(scene, phase_scale: float = 1.0) -> float:
    """albedo * max phase * E: a bound on single-scattered radiance, since integral T sigma dt <= 1 (the phase
    function's lobes' asymmetries x `phase_scale`: an octave's)."""
    if scene.sun is None:
        return 0.0
    m = scene.medium
    return float(m.albedo.max() * m.phase_max(phase_scale) * scene.sun.irradiance.max())


def radiance_bound(scene, params: dict, fluence: tuple[float, float] = (0.0, 0.0)) -> float:
    """The bound of the row's model: single scattering's; with octaves (docs/design.md §10)
    sum_i a^i albedo max p(g c^i) E, each octave being single scattering with less light (spread or not: the
    blur is a convex combination, so every channel stays at or below 1); with Kniss's term single
    scattering's plus w albedo E / (4 pi), its isotropic indirect light being at most the sun; with grid
    diffusion single scattering's plus albedo max(phi_d) / (4 pi) (its term is albedo phi_d / (4 pi) x
    integral T sigma dt <= 1; with an anisotropic phase the P1 term, clamped at 0, adds at most 3 |g| max|F|).
    For diffusion `fluence` is (max phi_d, max |F|) from a solve that is not the one judged (`reference_fluence`,
    with FLUENCE_MARGIN): a bound made of the row's own fluence doubled with a solve twice too bright."""
    mode = params.get("scattering")
    if mode == "diffusion":
        phi, flux = (FLUENCE_MARGIN * v for v in fluence)
        emitted = phi + 3.0 * abs(scene.medium.mean_cosine) * flux
        return single_scattering_bound(scene) + float(scene.medium.albedo.max()) * emitted / (4 * math.pi)
    if mode == "kniss":
        indirect = 0.0 if scene.sun is None else (float(params["indirect_scattering"]) * scene.medium.albedo.max()
                                                  * scene.sun.irradiance.max() / (4 * math.pi))
        return single_scattering_bound(scene) + indirect
    if mode != "octaves":
        return single_scattering_bound(scene)
    n, a, c = int(params["octaves"]), float(params["octave_scattering"]), float(params["octave_phase"])
    return sum(a**i * single_scattering_bound(scene, c**i) for i in range(n))


# How far a diffusion row's solve may be from the CPU reference solver's, converged, on the same grid: its max
# fluence within this factor of the reference's. The GPU solve stops at a residual of diffusion_tolerance (1e-3 of
# the source by default), a float32 solve of the same equations. Measured on the quick suite's six diffusion cases
# (cells of 4 voxels): the GPU's max fluence over the reference's 0.99999 to 1.0001 (svs, 40x40; at 32x32, every
# real-time method: 0.99996 to 1.0001), and its max |F|
# 0.99999 of the reference's on the P1 case. 1.01 leaves that a hundred times room and fails a solve 1% too bright.
FLUENCE_MARGIN = 1.01
_FLUENCE: dict = {}  # (overrides, method, parameters) -> the reference solve's (max phi, max |F|), per process


def _row_params(row) -> dict:
    """The row's resolved parameters of its own method (a table's param_ columns hold every method's)."""
    cls = plugins.get_method(row["method"])
    return {p.name: p.validate(row[f"param_{p.name}"]) for p in cls.params
            if f"param_{p.name}" in row and not pd.isna(row[f"param_{p.name}"])}


def reference_fluence(scene, row) -> tuple[float, float]:
    """The CPU reference solve's (max phi_d, max |F|) for a diffusion row's scene and parameters, once each."""
    cls = plugins.get_method(row["method"])
    params = {**cls.resolve_params({"scattering": "diffusion"}), **_row_params(row)}
    key = (row["scene_overrides"], json.dumps({k: v for k, v in params.items() if k.startswith("diffusion_")},
                                              sort_keys=True, default=str))
    if key not in _FLUENCE:
        _FLUENCE[key] = cls.light_model_type.reference_fluence(scene, params)
    return _FLUENCE[key]


# "converges": at 4x the slices or steps the error falls at no less than this share of the order the method's
# rule promises (error ~ samples^-order), or is already below CONVERGED, about 60 times the quadrature's own error
# at refine 4 (16 times at the quick runs' refine 2).
CONVERGENCE_SHARE = 0.75
CONVERGED = 1e-3


def judge(table):
    """Add `bound`, `bounded`, `passes` (rendered and within all three), `not_applicable` (refused for the
    reason the case expects), `unexpected_refusal` and, for slice methods, `observed_order` and
    `converges` (see CONVERGENCE_SHARE)."""
    from cloudbench.scene import load_sequence

    t = table.copy()
    for column in ("refusal", "refused_by", "refusal_reason", "expected_refusal", "max_radiance", "nan_count",
                   "negative_count", "rel_l2"):
        if column not in t:  # a table with no refused row, or no rendered one, lacks the other kind's columns
            t[column] = np.nan
    # a sequence case's bound from its first frame: no key an animation sets (camera, sun direction, time) is in it
    scenes = {ov: load_sequence(SCENE, json.loads(ov)).scene(0) for ov in set(t["scene_overrides"].dropna())}
    model = [c for c in ("param_scattering", "param_octaves", "param_octave_scattering", "param_octave_phase",
                         "param_indirect_scattering") if c in t]
    ok = t["status"] == "ok"
    diffusion = ok & (t["param_scattering"] == "diffusion") if "param_scattering" in t else ok & False
    fluence = {i: reference_fluence(scenes[t.at[i, "scene_overrides"]], t.loc[i]) for i in t.index[diffusion]}
    t["reference_max_fluence"] = pd.Series({i: f[0] for i, f in fluence.items()}, dtype=float)
    t["bound"] = [radiance_bound(scenes[r["scene_overrides"]], {c.split("_", 1)[1]: r[c] for c in model},
                                 fluence.get(i, (0.0, 0.0))) for i, r in t.iterrows()]
    # the solve's own fluence (where it reports one) within the reference solve's: a solve too bright fails here
    # whatever the view does with it
    solved = pd.to_numeric(t["stat_diffusion_max_fluence"], errors="coerce") if "stat_diffusion_max_fluence" in t \
        else pd.Series(np.nan, index=t.index)
    fluence_ok = ~diffusion | solved.isna() | (solved <= FLUENCE_MARGIN * t["reference_max_fluence"] * (1 + 1e-6))
    # 1e-6 absolute: float32 rounding on images whose bound is about 0.1
    t["fluence_bounded"] = fluence_ok
    t["bounded"] = ok & (t["max_radiance"] <= t["bound"] * (1 + 1e-4) + 1e-6) & fluence_ok
    t["finite"] = ok & (t["nan_count"] == 0)
    t["non_negative"] = ok & (t["negative_count"] == 0)
    refused = t["status"] == "refused"
    t["not_applicable"] = refused & pd.Series([expected(r) for _, r in t.iterrows()], index=t.index, dtype=bool)
    t["expected_refusal"] = t["expected_refusal"].map(lambda v: v if isinstance(v, str) else "")
    t["unexpected_refusal"] = (t["status"] != "ok") & ~t["not_applicable"]
    t["passes"] = t["finite"] & t["non_negative"] & t["bounded"]
    # a sequence's rows (one a frame) have no 4x render: the convergence check is the static cases'
    static = (t["sequence_frames"].fillna(1) == 1) if "sequence_frames" in t else True
    coarse = t[(t["samples_factor"] == 1) & static].set_index(["case", "method"])
    fine = t[t["samples_factor"] == 4].set_index(["case", "method"])
    if len(fine):
        base = coarse.reindex(fine.index)
        order = np.log(base["rel_l2"] / fine["rel_l2"]) / np.log(4.0)
        promised = base["stat_order"] if "stat_order" in base else np.nan
        conv = pd.DataFrame({"observed_order": order, "promised_order": promised,
                             "converges": (order >= CONVERGENCE_SHARE * promised) | (fine["rel_l2"] <= CONVERGED)})
        t = t.merge(conv.reset_index(), on=["case", "method"], how="left")
    else:
        t["observed_order"] = t["promised_order"] = t["converges"] = np.nan
    return t


def pairs(t):
    """The judged rows with a sequence's frames made one (case, method) row: it passes only where every frame
    passes, and its worst frame stands for it (the largest max_radiance over its bound, NaN and negative counts
    summed); `failing_frames` lists the frames that do not pass. A static case is its one row."""
    if "sequence_frames" not in t or not (t["sequence_frames"].fillna(1) > 1).any():
        return t.assign(failing_frames="")
    out = []
    for _, g in t.groupby(["case", "method", "samples_factor"], sort=False, dropna=False):
        if len(g) == 1:
            out.append(g.iloc[0].to_dict() | {"failing_frames": ""})
            continue
        worst = g.loc[(g["max_radiance"] / g["bound"]).fillna(np.inf).idxmax()].to_dict()
        bad = g[~g["passes"] & ~g["not_applicable"]]
        worst.update(passes=bool(g["passes"].all()), not_applicable=bool(g["not_applicable"].all()),
                     unexpected_refusal=bool(g["unexpected_refusal"].any()), bounded=bool(g["bounded"].all()),
                     nan_count=g["nan_count"].sum(), negative_count=g["negative_count"].sum(),
                     failing_frames=",".join(str(int(f)) for f in bad["frame"]), rel_l2=g["rel_l2"].max())
        out.append(worst)
    return pd.DataFrame(out)


def verdict(table) -> list[str]:
    """The suite's assertion: every method at its default configuration passes every case it is meant to
    render; a refusal counts only where the case expects it, for the reason it names. A sequence passes only
    where every frame does."""
    t = pairs(judge(table))
    if not (t["status"] == "ok").any():
        return [f"nothing rendered: all {len(t)} rows are refused"]
    base = t[(t["samples_factor"] == 1) & t["default_config"].astype(bool)]
    problems = [f"{r['method']} on '{r['case']}': status {r['status']} ({r['refused_by']} {r['refusal']}: "
                f"{r['refusal_reason']}), but the case expects "
                f"{'refusal ' + repr(r['expected_refusal']) if r['expected_refusal'] else 'a render'}"
                for _, r in base[base["unexpected_refusal"]].iterrows()]
    bad = base[(base["status"] == "ok") & ~base["passes"]]
    return problems + [f"{r['method']} on '{r['case']}'"
                       f"{' (frames ' + r['failing_frames'] + ')' if r['failing_frames'] else ''}: "
                       f"{r['nan_count']:.0f} NaN/Inf, {r['negative_count']:.0f} "
                       f"negative, max {r['max_radiance']:.4g} against bound {r['bound']:.4g}"
                       + ("" if r.get("fluence_bounded", True) else
                          f", solved max fluence {r['stat_diffusion_max_fluence']:.4g} above {FLUENCE_MARGIN:g} x "
                          f"the reference solve's {r['reference_max_fluence']:.4g}")
                       for _, r in bad.iterrows()]


def report(table, out, quick):
    t = pairs(judge(table))
    base = t[t["samples_factor"] == 1]
    verdicts = base.assign(result=np.select([base["passes"], base["not_applicable"]], ["pass", "n/a"], "FAIL"))
    summary = verdicts.pivot_table(index="case", columns="method", values="result", aggfunc="first")
    default = base[base["default_config"].astype(bool)]
    failures = base[~base["passes"] & ~base["not_applicable"]]
    cols = ["case", "method", "status", "refusal", "nan_count", "negative_count", "max_radiance", "bound", "rel_l2",
            "observed_order", "promised_order", "converges"]
    cols += [c for c in ("stat_diffusion_max_fluence", "reference_max_fluence") if c in base]

    def counts(rows):
        applicable = rows[~rows["not_applicable"]]
        return (f"{int(applicable['passes'].sum())} of {len(applicable)} pass, {int(rows['not_applicable'].sum())} "
                f"not applicable")

    lines = [f"(case, method) pairs at the default configuration: {counts(default)} (finite, non-negative, "
             f"bounded by the model's radiance bound, albedo * max p * E for single scattering, see "
             f"`radiance_bound`; not applicable: refused for the reason the case declares). "
             f"Including the paper-formulation and precision variants: {counts(base)}.",
             "", "Result per case and method (pass, n/a = declared refusal, FAIL):", "",
             markdown(summary.reset_index().fillna("")), "",
             f"Every row at the base sample count (`observed_order`: log4 of the error ratio at 4x the slices or "
             f"steps; "
             f"`converges`: at least {CONVERGENCE_SHARE:g} of the order the rule promises, or an error at 4x below "
             f"{CONVERGED:g}"
             f"{'; this quick run renders 4x only on ' + ', '.join(QUICK_CONVERGENCE) if quick else ''}):", "",
             markdown(base[cols].sort_values(["case", "method"])), ""]
    if len(failures):
        lines += ["Failures:", "", markdown(failures[cols]), ""]
    grid = _worst_grid(base, out)
    if grid:
        lines += [grid, "", "The worst cases by relative error (top) beside their references (bottom).", ""]
    return lines


def _worst_grid(base, out, count=6):
    from cloudbench.imageio import display_srgb
    from cloudbench.refcache import reference_for
    from cloudbench.scene import load_scene

    ok = base[(base["status"] == "ok") & np.isfinite(base["rel_l2"]) & (base["method"] != "reference")]
    worst = ok.sort_values("rel_l2", ascending=False).head(count)
    items = []
    for _, row in worst.iterrows():
        path = out / "renders" / row["cell_key"] / "radiance.npy"
        if path.exists():
            scene = load_scene(SCENE, json.loads(row["scene_overrides"]))
            items.append((f"{row['case']}\n{row['method']} ({row['rel_l2']:.2g})", np.load(path),
                          reference_for(scene, row["reference_method"],  # the row's own, whichever run
                                        json.loads(row["reference_params"])).radiance, scene.exposure))
    if not items:
        return ""

    def draw(fig, ax):
        ax.remove()
        for i, (label, img, ref, exposure) in enumerate(items):
            for k, im in enumerate((img, ref)):
                a = fig.add_subplot(2, len(items), k * len(items) + i + 1)
                a.imshow(display_srgb(np.nan_to_num(np.clip(im, 0, None), posinf=1e3), exposure))
                a.set_title(label if k == 0 else "reference", fontsize=6)
                a.axis("off")

    return figure(out / "stability_worst.png", draw, size=(2.2 * len(items), 4.8))


def headline(table) -> str:
    t = pairs(judge(table))
    base = t[t["samples_factor"] == 1]
    default = base[base["default_config"].astype(bool)]

    def passed(rows):
        applicable = rows[~rows["not_applicable"]]
        return f"{int(applicable['passes'].sum())} of {len(applicable)}"

    return (f"At their defaults, {passed(default)} (case, method) pairs pass (finite, non-negative, bounded), "
            f"{int(default['not_applicable'].sum())} not applicable; with the paper-formulation and precision "
            f"variants {passed(base)}.")


EXPERIMENT = Experiment(
    title="stiff and extreme cases: NaN, negative, bounded, convergent",
    cells=cells,
    report=report,
    timing={"quick": (0, 1), "full": (0, 1)},
    save_images=True,
    verdict=verdict,
    headline=headline,
)
