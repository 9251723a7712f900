"""Multiple scattering: how far each real-time method's approximation of a cloud's brightness is from
Mitsuba's path-traced multiple scattering (docs/design.md §10).

Twenty settings: `cumulus` as shipped (A), another sun and camera (B), a thinner cloud (C), and two clouds of
other shapes under other suns and views (D, seed 23, in no fit, but its results were read when the diffusion
limiter was chosen; E, seed 101, held out: its parameters were set before anything was rendered of it), each
isotropic, with Henyey-Greenstein g = 0.8, with the water droplets' Mie phase at its defaults (`mie`: 10 um,
v_eff 0.1, g = 0.864), and with two Henyey-Greenstein lobes fitted to that table (`2hg`, TWO_LOBES); the last
two in the full run only, and no approximation is fitted on them. Every real-time method renders
single scattering, Wrenninge's octaves at
their literature values (N = 3, a = b = c = 0.5) and grid diffusion (docs/design.md §14: no constant fitted to an
image, but its source, first moment and limiter chosen after A-D were seen, §14.1); `svs` and `half_angle`
also Kniss's indirect term and octaves whose light spreads
sideways. Each fitted approximation's parameters are fitted on setting A of its phase function (`calibrate`,
a grid search) and reported on B, C and D, where they were not fitted. The fit is
cached under a key of its inputs and code (`fit_key`) and found only when a fitted cell's parameters are first
asked for (`FittedCell`), so listing the cells costs nothing.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math

import numpy as np

from cloudbench.experiment import DEFAULT_TIMING, Experiment
from cloudbench.report import error_vs_time_plot, figure, markdown, ok_rows, refusal_problems
from cloudbench.runner import Cell, box_down

from .common import mitsuba_multiple, realtime_methods

SCENE = "cumulus"

# (setting, overrides): the scene as shipped, another sun and camera, a thinner cloud, two clouds of other shapes;
# each isotropic, with Henyey-Greenstein g = 0.8 and with the droplets' Mie table (the scene model's defaults).
_GEOMETRY = {
    "A": [],
    "B": ["sun.direction=[-0.6,0.2,0.77]", "camera.position=[3.5,-2.0,0.6]"],
    "C": ["medium.extinction=8.0"],
    "D": ["volume.seed=23", "medium.extinction=20.0", "sun.direction=[0.75,0.45,0.48]",
          "camera.position=[-3.2,-2.6,0.9]"],
    "E": ["volume.seed=101", "medium.extinction=40.0", "sun.direction=[-0.3,0.5,0.81]",
          "camera.position=[3.6,1.2,1.6]"],
}
# Two Henyey-Greenstein lobes as production renderers approximate the droplets' phase, here fitted to the scene
# model's own Mie table (10 um, v_eff 0.1) by a rule fixed before any render (cloudbench.scene.mie.two_lobes): its
# g, which the P1 solve reads, and chi_2, which delta-M scaling would, matched; the one freedom left by least
# squares of log p over the scattering angle. Four digits: the fit's minimum is flat (its free parameter moves
# about 1e-4 between starts), and the rounded lobes hold the table's g and chi_2 to 1e-4.
# docs/probes/two_hg_fit.py prints the fit against the table; a test checks these against the fit.
TWO_LOBES = {"hg_weight": 0.9784, "hg_g": 0.8962, "hg_g2": -0.5982}
_PHASE = {"iso": [], "hg": ["medium.phase=\"hg\"", "medium.hg_g=0.8"], "mie": ["medium.phase=\"mie\""],
          "2hg": ["medium.phase=\"two_hg\"", *(f"medium.{k}={v}" for k, v in TWO_LOBES.items())]}
SETTINGS = {f"{g}-{p}": go + po for g, go in _GEOMETRY.items() for p, po in _PHASE.items()}
# where each phase function's parameters are fitted; the Mie settings have no fit (a phase with no entry here
# renders only the approximations that fit nothing, `approximations`)
FIT_ON = {"iso": "A-iso", "hg": "A-hg"}


def phase_of(setting: str) -> str:
    return setting.split("-")[1]


UNFITTED_PHASES = ("mie", "2hg")  # the phases the quick run leaves out (none has a fit: FIT_ON)


def settings(quick: bool) -> list[str]:
    """The settings a run renders: the quick run (CI) leaves out C, D and E, which exercise no code A and B do
    not (B is the one unfitted setting each phase's fits transfer to there; C cost CI 100 s), and the Mie phase,
    whose GL, quadrature and Mitsuba paths have tests of their own (tests/test_references.py, test_octaves.py,
    test_scenes.py) and whose references would add minutes of Mitsuba to CI; the two lobes too, whose paths are
    tested likewise (two_hg in the same files)."""
    return [s for s in SETTINGS if not (quick and (s[0] in "CDE" or phase_of(s) in UNFITTED_PHASES))]
FIT_METHOD = "svs"  # the fits render with this method (the approximations' parameters are the method's own)
SPREADING = ("svs", "half_angle")  # the methods with a propagating light buffer: Kniss and the spread
LITERATURE = {"scattering": "octaves", "octaves": 3, "octave_scattering": 0.5, "octave_extinction": 0.5,
              "octave_phase": 0.5}  # Wrenninge 2013 / Hillaire 2016
# Mitsuba's volpath at max_depth n + 1 renders orders 1..n: where each setting's light sits (report only)
ORDER_DEPTHS = (2, 3, 4)
# The reference's pixels are box-filtered areas, the GL methods' points at their centres: at 64x64 that
# alone is 0.061 rel-L2 on cumulus (the quadrature at pixel centres against its 4x4 box average, measured)
# and lifts the fitted octaves from 0.232 to 0.253. Every render here takes 4 x 4 samples per pixel.
SUPERSAMPLE = 4


def size(quick: bool) -> int:
    return 32 if quick else 64


reference = mitsuba_multiple


def overrides(setting: str, quick: bool) -> list[str]:
    n = size(quick)
    return [f"camera.resolution=[{n},{n}]", *SETTINGS[setting]]


def order_spp(quick: bool) -> int:
    """Samples per pixel of the order split's renders: only their means are read."""
    return 64 if quick else 1024


def diffusion_params(quick: bool) -> dict:
    """Grid diffusion at its defaults; the quick run solves on cells of 4 voxels (an eighth of the cells: CI's
    budget), the full run at the default 2."""
    return {"scattering": "diffusion", **({"diffusion_cell": 4} if quick else {})}


def samples(quick: bool) -> tuple[int, ...]:
    """Samples along a ray for the error-against-cost sweep on A-iso; the other settings use the default."""
    return (200,) if quick else (25, 50, 100, 200)  # BR's 4-channel volume at 400 exceeds the memory budget


# ---------------------------------------------------------------------------- calibration

def _grids(quick: bool, phase: str) -> dict:
    if quick:
        b, c, s, k = (0.5, 0.9), (0.5,) if phase == "iso" else (0.5, 1.0), (1.0, 4.0), (0.1, 0.5)
    else:
        b = (0.3, 0.4, 0.5, 0.6, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95)
        c = (0.5,) if phase == "iso" else (0.25, 0.5, 0.75, 1.0)  # c does nothing without anisotropy
        s, k = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0), (0.02, 0.05, 0.1, 0.2, 0.35, 0.5, 0.75, 1.0)
    return {"b": b, "c": c, "spread": s, "k": k, "kniss_spread": (0.0, *s), "a_steps": 41, "w_steps": 81}


def _rel(image, ref) -> float:
    return float(np.linalg.norm(image - ref) / np.linalg.norm(ref))


def _octave_images(render, params: dict) -> list[np.ndarray]:
    """The four octaves' images at (b, c, spread) of `params`: the image of N octaves at a = b minus that
    of N - 1, over b^(N-1). Every (N, a) image is then sum_i a^i I_i with no new render (a enters only as
    the octaves' weights)."""
    b = params["octave_extinction"]
    totals = [render({**params, "octaves": n, "octave_scattering": b}) for n in (1, 2, 3, 4)]
    return [totals[0]] + [(totals[i] - totals[i - 1]) / b**i for i in (1, 2, 3)]


def _best_octaves(images, ref, b, a_steps):
    """(rel-L2, N, a) minimising over N = 1..4 and a in [0, b]."""
    best = (math.inf, 1, 0.0)
    for a in np.linspace(0.0, b, a_steps):
        total = np.zeros_like(images[0])
        for n in range(1, 5):
            total = total + a ** (n - 1) * images[n - 1]
            best = min(best, (_rel(total, ref), n, float(a)))
    return best


def fit_key(phase: str, quick: bool) -> str:
    """The fit's cache key: its inputs and the code that turns them into a fit, by content (no hand-bumped
    version, no commit: a new commit or an edit elsewhere does not refit, an edit to what the fit runs does).
    - inputs: the setting's scene, the grids, FIT_METHOD, SUPERSAMPLE;
    - what it is scored against: the reference's cache key (its scene, parameters and code, refcache.key);
    - what renders it: FIT_METHOD's code (its modules and the framework's it runs, its shaders, the libraries'
      versions: refcache.method_code_hash);
    - the fit itself: this module (the grids, the search, the objective) and cloudbench.runner (box_down), each
      as a file (what they import that the fit runs is in the method's code above)."""
    from cloudbench import provenance, refcache
    from cloudbench.scene import load_scene

    scene = load_scene(SCENE, overrides(FIT_ON[phase], quick))
    ref_method, ref_params = reference(quick)
    blob = json.dumps([scene.content_hash(), refcache.key(scene, ref_method, ref_params), _grids(quick, phase),
                       FIT_METHOD, SUPERSAMPLE, refcache.method_code_hash(FIT_METHOD),
                       provenance.code_hash([__name__, "cloudbench.runner"], transitive=False)], default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def calibrate(phase: str, quick: bool) -> dict:
    """Grid-search each approximation's parameters on setting FIT_ON[phase] with FIT_METHOD: approximation ->
    {"params": ..., "rel_l2": ...}. Cached by content (`fit_key`)."""
    from cloudbench import atomic, plugins
    from cloudbench.method import render as render_method
    from cloudbench.refcache import cache_dir, reference_for
    from cloudbench.scene import load_scene

    setting, grids = FIT_ON[phase], _grids(quick, phase)
    scene = load_scene(SCENE, overrides(setting, quick))
    ref_method, ref_params = reference(quick)
    path = cache_dir() / f"fit-{fit_key(phase, quick)}.json"
    if path.exists():
        return json.loads(path.read_text())
    method = plugins.get_method(FIT_METHOD)
    fine = load_scene(SCENE, overrides(setting, quick) + [f"camera.resolution=[{SUPERSAMPLE * scene.camera.width},"
                                                          f"{SUPERSAMPLE * scene.camera.height}]"])
    with plugins.get_method(ref_method).session():
        ref = reference_for(scene, ref_method, ref_params).radiance.astype(np.float64)
    renders = 0

    def render(params):
        nonlocal renders
        renders += 1
        image = render_method(method, fine, params, warmup=0, frames=1).radiance
        return box_down(image, SUPERSAMPLE).astype(np.float64)

    def refused(params) -> bool:  # a spread too wide for the spread buffer: that grid point is left out
        return method(fine, **params).refuse() is not None

    out = {}
    with method.session():
        single = render({})
        out["single"] = {"params": {}, "rel_l2": _rel(single, ref)}
        # octaves: (b, c) on the grid, (N, a) exactly from the octave images
        best = (math.inf,)
        for b, c in itertools.product(grids["b"], grids["c"]):
            imgs = _octave_images(render, {"scattering": "octaves", "octave_extinction": b, "octave_phase": c})
            err, n, a = _best_octaves(imgs, ref, b, grids["a_steps"])
            best = min(best, (err, n, a, b, c))
        err, n, a, b, c = best
        out["octaves"] = {"params": {"scattering": "octaves", "octaves": n, "octave_scattering": round(a, 4),
                                     "octave_extinction": b, "octave_phase": c}, "rel_l2": err}
        # octaves with sideways spread: around the octaves' best b, their c, the spread on its grid
        near_b = sorted({x for x in grids["b"] if abs(x - b) <= 0.1 + 1e-9})
        best = (math.inf,)
        for b2, s in itertools.product(near_b, grids["spread"]):
            p = {"scattering": "octaves", "octaves": 4, "octave_extinction": b2, "octave_phase": c, "octave_spread": s}
            if refused(p):
                continue
            imgs = _octave_images(render, p)
            e2, n2, a2 = _best_octaves(imgs, ref, b2, grids["a_steps"])
            best = min(best, (e2, n2, a2, b2, s))
        e2, n2, a2, b2, s = best
        out["octaves_spread"] = {"params": {"scattering": "octaves", "octaves": n2, "octave_scattering": round(a2, 4),
                                            "octave_extinction": b2, "octave_phase": c, "octave_spread": s},
                                 "rel_l2": e2}
        # Kniss: the image is single + w x indirect, so w comes exactly from one render per (k, spread)
        best = (math.inf,)
        w_max = method.param("indirect_scattering").hi
        for k, s in itertools.product(grids["k"], grids["kniss_spread"]):
            p = {"scattering": "kniss", "indirect_scattering": 1.0, "indirect_spread": s,
                 **{f"indirect_extinction_{ch}": k for ch in "rgb"}}
            if refused(p):
                continue
            indirect = render(p) - single
            for w in np.linspace(0.0, w_max, grids["w_steps"]):
                best = min(best, (_rel(single + w * indirect, ref), float(w), k, s))
        err, w, k, s = best
        out["kniss"] = {"params": {"scattering": "kniss", "indirect_scattering": round(w, 4), "indirect_spread": s,
                                   **{f"indirect_extinction_{ch}": k for ch in "rgb"}}, "rel_l2": err}
    out["_fit"] = {"setting": setting, "method": FIT_METHOD, "renders": renders, "grids": grids}
    payload = json.dumps(out, indent=1)
    atomic.write_bytes(path, payload.encode())
    return json.loads(payload)  # as a cached fit reads (lists, not tuples): the same fit either way


# ---------------------------------------------------------------------------- cells and report

def approximations(method: str, fits: dict | None, quick: bool = False) -> list[tuple[str, dict]]:
    """(label, params) of every approximation `method` renders, fitted ones from `fits` (None: a phase with no fit,
    whose settings render the others alone). The quick run (CI) gives the methods without a spreading light buffer
    single scattering and diffusion only: their octaves are the shared light model's, which svs and half_angle
    exercise there (it cost CI about 60 s)."""
    if quick and method not in SPREADING:
        return [("single", {}), ("diffusion", diffusion_params(quick))]
    out = [("single", {}), ("octaves (literature)", dict(LITERATURE))]
    if fits is not None:
        out.append(("octaves (fitted)", fits["octaves"]["params"]))
    out.append(("diffusion", diffusion_params(quick)))
    if method in SPREADING:
        out.append(("kniss (defaults)", {"scattering": "kniss"}))
        if fits is not None:
            out += [("kniss (fitted)", fits["kniss"]["params"]),
                    ("octaves + spread (fitted)", fits["octaves_spread"]["params"])]
    if method == FIT_METHOD:  # the baseline solver at the same tolerance: the solvers compared (`_solver_lines`)
        out.append((BASELINE_SOLVE, {**diffusion_params(quick), "diffusion_solver": "sweeps"}))
    return out


BASELINE_SOLVE = "diffusion (sweeps)"


@dataclasses.dataclass(frozen=True)
class FitSpec:
    """The parameters of a fitted cell before the fit: its approximation's fit and the sampling on top."""

    phase: str
    method: str
    label: str
    quick: bool
    sampling: tuple = ()  # sorted (name, value) pairs of the samples along a ray, over the fitted ones

    def resolve(self) -> tuple:
        params = dict(approximations(self.method, fit_for(self.phase, self.quick), self.quick))[self.label]
        return tuple(sorted({**params, **dict(self.sampling)}.items()))


class FittedCell(Cell):
    """A cell whose parameters include fitted ones, found the first time they are asked for: the runner asks
    when it keys the cells of a run (`pending_cells`, before any render), so listing cells (`cells`) needs no
    fit, while a run gets the very cells, keys and rows it had when `cells` fitted first. Its `params` are a
    `FitSpec` until then; resolved, its fields and key are those of a plain Cell with those parameters."""

    @property
    def params(self) -> tuple:
        value = self.__dict__["_params"]
        if isinstance(value, FitSpec):
            value = self.__dict__["_params"] = value.resolve()  # frozen: the instance dict, as the dataclass does
        return value

    @params.setter
    def params(self, value) -> None:  # the dataclass __init__ (object.__setattr__) sets params through here
        self.__dict__["_params"] = value

    @property
    def unresolved(self):
        """The FitSpec, or the parameters where the fit was found already: what the cell is, without fitting."""
        return self.__dict__["_params"]


_FITS: dict = {}  # (phase, quick) -> fit, once per process (calibrate itself reads the cached fit from disk)


def fit_for(phase: str, quick: bool) -> dict:
    """The fit of `phase` (`calibrate`), found once per process."""
    if (phase, quick) not in _FITS:
        _FITS[phase, quick] = calibrate(phase, quick)
    return _FITS[phase, quick]


def cells(quick: bool) -> list[Cell]:
    """Every cell; those of fitted approximations are `FittedCell`s, so listing them runs no calibration. The
    approximations' labels and which parameters each has do not depend on the fit's values, only on the method,
    so the list itself is the same with or without the fit."""
    from cloudbench import plugins

    ref = reference(quick)
    unfitted = {name: {"params": {}} for name in ("octaves", "kniss", "octaves_spread")}  # labels only
    out = []
    for setting in settings(quick):
        phase = phase_of(setting)
        for method in realtime_methods():
            sampler = plugins.get_method(method)
            counts = samples(quick) if setting == "A-iso" else (None,)
            fits = unfitted if phase in FIT_ON else None
            for (label, params), n in itertools.product(approximations(method, fits, quick), counts):
                sampling = sampler.sampling(n) if n else {}
                fitted = "fitted" in label
                # a spread fitted on A may be too wide for another setting's spread buffer: a declared refusal.
                # Kniss's indirect term and the spread octaves spread light sideways, fitted or not (the label
                # says which, as a fitted cell's parameters are not known yet)
                spreads = "kniss" in label or "spread" in label
                cell = Cell.make(SCENE, method, {**params, **sampling}, overrides(setting, quick), reference=ref,
                                 labels={"setting": setting, "approximation": label,
                                         "fitted_on": FIT_ON[phase] if fitted else "",
                                         "expected_refusal": "spread_unresolved" if spreads else ""},
                                 supersample=SUPERSAMPLE)
                if fitted:
                    spec = FitSpec(phase, method, label, quick, tuple(sorted(sampling.items())))
                    cell = FittedCell(**{**{f.name: getattr(cell, f.name) for f in dataclasses.fields(Cell)},
                                         "params": spec})
                out.append(cell)
    return out


def _denoised(t):
    """rel-L2 with the reference's own noise taken out (independent noise adds in quadrature)."""
    return np.sqrt(np.maximum(t["rel_l2"] ** 2 - t["reference_noise"] ** 2, 0.0))


def _default_rows(t):
    """The rows at each method's default sampling (the settings other than A-iso have only those)."""
    from cloudbench import plugins

    def is_default(row):
        m = plugins.get_method(row["method"])
        return row[f"param_{m.samples_param}"] == m.param(m.samples_param).default

    return t[t.apply(is_default, axis=1)]


def default_cuts(t):
    """The rows at each method's default sampling, with `cut`: single scattering's rel-L2 over the row's (same method
    and setting)."""
    d = _default_rows(t)
    single = d[d["approximation"] == "single"].set_index(["method", "setting"])["rel_l2"]
    return d.assign(cut=[single.get((m, s), math.nan) / e for m, s, e in zip(d["method"], d["setting"], d["rel_l2"])])


def report(table, out, quick):
    from cloudbench import plugins
    from cloudbench.refcache import reference_for
    from cloudbench.scene import load_scene

    t = ok_rows(table)
    # the settings the table holds, in the experiment's order: a table from before a setting was added (a committed
    # run rebuilt by `cloudbench report`) is reported as it is, without rendering the new setting's references
    present = [s for s in settings(quick) if s in set(t["setting"])]
    t["rel_l2_denoised"] = _denoised(t)
    t["series"] = t["method"] + " " + t["approximation"]
    d = default_cuts(t)

    # the references: noise and the brightness multiple scattering adds
    ref_method, ref_params = reference(quick)
    refs, orders = [], []
    with plugins.get_method(ref_method).session():
        for setting in present:
            scene = load_scene(SCENE, overrides(setting, quick))
            # the quadrature only for its mean: its error estimate (three renders for one) is not used
            multiple = reference_for(scene, ref_method, ref_params)
            quad = reference_for(scene, "reference", {"error_estimate": False})
            stats = multiple.stats
            refs.append({"setting": setting, "reference_noise": multiple.noise,
                         "spp_scaling": stats.get("spp_scaling"), "tail_share": stats.get("tail_share"),
                         "mean_multiple_over_single": float(multiple.radiance.mean() / quad.radiance.mean()),
                         "reference_ms": multiple.timings.get("frame_ms")})
            # where the light sits: volpath at max_depth n + 1 holds orders 1..n (quick: on the fitted settings)
            if quick and setting not in FIT_ON.values():
                continue
            means = [reference_for(scene, ref_method, {**ref_params, "max_depth": depth, "spp": order_spp(quick)})
                     .radiance.mean() for depth in ORDER_DEPTHS]
            total = float(multiple.radiance.mean())
            shares = np.diff([0.0, *means, total]) / total
            orders.append({"setting": setting, **{f"order {n}": shares[n - 1] for n in range(1, len(ORDER_DEPTHS) + 1)},
                           f"orders >= {len(ORDER_DEPTHS) + 1}": shares[-1]})
    lines = [f"Reference: Mitsuba `volpath`, multiple scattering with Russian roulette off, {ref_params['spp']} spp "
             f"at {size(quick)}x{size(quick)}; its noise from four quarter-spp seeds (`spp_scaling` 2 means it "
             "falls as 1 / sqrt(spp); `tail_share` is the share of the squared difference in the largest 0.1% of "
             "pixels). `mean_multiple_over_single`: the image mean of multiple over single scattering (the "
             "quadrature): the brightness every single-scattering method misses.", "", markdown(pd_frame(refs)), "",
             f"Every real-time image is rendered with {SUPERSAMPLE}x{SUPERSAMPLE} samples per pixel (at "
             f"{SUPERSAMPLE} times the resolution, box-averaged down), as the reference's pixels are box-filtered "
             "areas: at pixel centres the cloud's edges alone would add 0.06 rel-L2 at 64x64. Frame times and "
             "fetches per pixel are those of the supersampled render.", "",
             f"Where the light sits: each order's share of the reference's image mean (volpath at max_depth 2, 3, 4 "
             f"at {order_spp(quick)} spp, against all orders; each a difference of noisy means, so a small share can "
             "come out negative). With g = 0.8 the high orders stay forward-peaked: diffusion re-emits them through "
             "the P1 field, phi + 3 g F . w (docs/design.md §14.3).", "", markdown(pd_frame(orders)), ""]
    lines += _diffusion_lines(d, out, quick, present)

    fit_rows = []
    for label in ("octaves (fitted)", "kniss (fitted)", "octaves + spread (fitted)"):
        for setting in FIT_ON.values():
            r = d[(d["approximation"] == label) & (d["setting"] == setting) & (d["method"] == FIT_METHOD)]
            if len(r):
                r = r.iloc[0]
                keys = _FIT_KEYS["kniss" if "kniss" in label else "spread" if "spread" in label else "octaves"]
                params = {k: r[f"param_{k}"] for k in keys}
                fit_rows.append({"approximation": label, "fitted on": setting, "parameters": _params_text(params)})
    lines += ["Fitted parameters: a grid search on the setting named, rendered with `svs`, minimising rel-L2 "
              "against the reference; (N, a) of the octaves and Kniss's weight come exactly from per-octave and "
              "indirect images (no render per value). Every other setting of the same phase function reuses them "
              "unchanged.", "", markdown(pd_frame(fit_rows)), ""]

    wide = d.pivot_table(index="series", columns="setting", values="rel_l2")
    cut = d.pivot_table(index="series", columns="setting", values="cut")
    lines += ["rel-L2 against the reference at each method's default sampling (200 slices or steps):", "",
              wide.reset_index().to_markdown(index=False, floatfmt=".3f"), "",
              "Cut: single scattering's rel-L2 over the approximation's (same method and setting):", "",
              cut.reset_index().to_markdown(index=False, floatfmt=".2f"), ""]
    lines += _goal_lines(d)
    bias_cols = ["series", "setting", "mean_ratio", "bias_core", "bias_inner", "bias_outer", "bias_rim", "rel_l2",
                 "rel_l2_denoised"]
    svs = d[d["method"] == FIT_METHOD].sort_values(["setting", "approximation"])
    lines += ["Where each approximation is too bright or too dark (`svs`): the signed error in bands of the "
              "reference's view transmittance T, sum(image - reference) / sum(reference) over the band's pixels: "
              "core T < 0.01, inner 0.01-0.1, outer 0.1-0.5, rim 0.5-0.99; `mean_ratio` is the image mean over "
              "the reference's. `rel_l2_denoised` takes the reference's noise out in quadrature.", "",
              markdown(svs[bias_cols]), ""]
    sweep = t[t["setting"] == "A-iso"].assign(variant=lambda x: x["series"])
    lines += [error_vs_time_plot(sweep, out / "ms_error_vs_time.png", "A-iso: error against frame time"), "",
              "A-iso, every method and approximation over " + ", ".join(map(str, samples(quick))) + " samples per ray.",
              ""]
    if sweep["texture_fetches"].notna().any():
        lines += [error_vs_time_plot(sweep, out / "ms_error_vs_fetches.png", "A-iso: error against texture fetches",
                                     time="fetches_per_pixel",
                                     xlabel=f"texture fetches per rendered pixel (counted; {SUPERSAMPLE}x{SUPERSAMPLE} "
                                            "per scored pixel)"), ""]
    grid = _image_grid(d, out, quick, present)
    if grid:
        lines += [grid, "", "`svs` at 200 slices per setting (rows), each approximation and the reference "
                  "(columns), each row exposed so that its reference's 99th percentile shows at 0.9; under each "
                  "image its signed difference from the reference, (image - reference) / max(reference), red too "
                  "bright, blue too dark, full scale +-0.5.", ""]
    return lines


# The goals for the diffusion term (no constant fitted; its defaults chosen on A-D, design §14.1): single
# scattering's rel-L2 over its own, per setting. Those of isotropic and g = 0.8 are stated met in the report,
# README and design §14.4, and the full run's verdict fails a row short of them; the Mie phase's (issue 34's 3x)
# is not met, and the report says where, without failing the run on a claim nobody makes. The two lobes have none:
# issue 34 asks for their settings, not for a cut on them (the report gives their cuts).
DIFFUSION_GOAL = {"iso": 5.0, "A-hg": 3.0, "hg": 2.0, "mie": 3.0}
ENFORCED_GOALS = ("iso", "hg")  # the phases whose goal the verdict holds


def _diffusion_goal(setting: str) -> float:
    """The setting's goal for diffusion's cut, NaN where there is none."""
    return DIFFUSION_GOAL.get(setting, DIFFUSION_GOAL.get(phase_of(setting), math.nan))


def _blank_goals(table):
    """The table as shown: a setting with no goal (the two lobes) has a blank goal, not NaN."""
    shown = table.copy()
    shown["goal"] = [f"{g:g}" if g == g else "" for g in shown["goal"]]
    return shown


def _diffusion_lines(d, out, quick, present) -> list[str]:
    """The grid diffusion rows: error, cut and the goal per setting and method, the solve's cost, and the
    CPU mirror's convergence."""
    rows = d[d["approximation"] == "diffusion"].copy()
    if not len(rows):
        return []
    rows["goal"] = rows["setting"].map(_diffusion_goal)
    hit = rows["cut"] >= rows["goal"]  # False where there is no goal (NaN): only read where there is one
    rows["met"] = hit.map({True: "yes", False: "no"}).where(rows["goal"].notna(), "")  # blank where none
    # the largest cut the reference can show, in expectation: its own noise adds to any image's error in
    # quadrature, so no image scores much below it, and the cut is about single scattering's rel-L2 over the noise.
    # An estimate, as the noise is (from one pair of renders; a heavy-tailed estimator's is uncertain: design §14.3)
    rows["cut_cap"] = rows["cut"] * rows["rel_l2"] / rows["reference_noise"]
    cols = ["method", "setting", "rel_l2", "cut", "goal", "met", "cut_cap", "mean_ratio", "frame_ms", "diffusion_ms",
            "diffusion_sweep_equivalents", "diffusion_refreshes", "diffusion_residual", "diffusion_converged",
            "diffusion_damped", "diffusion_bytes"]
    params = diffusion_params(quick)
    lines = [f"Grid diffusion (docs/design.md §14), one configuration for every setting: {_params_text(params)}, "
             "every other diffusion parameter at its default (none fitted; the solver multigrid). `cut` is single "
             "scattering's rel-L2 over diffusion's, same method and setting; the goal is 5x isotropic, 3x on A-hg "
             "and 2x on the other g = 0.8 settings (the full run fails a row short of these), and 3x with the Mie "
             "phase (issue 34's; reported, not held); the two lobes fitted to the Mie table (`2hg`: "
             f"{_params_text(TWO_LOBES)}) have none. `diffusion_ms`: the solve, once per sun and volume, in set-up "
             "(its medium and source pass, cycles and read-backs); `diffusion_sweep_equivalents` its work in "
             "fine-grid sweeps (methods/multigrid.py); `frame_ms` includes the one extra fetch per sample. "
             "D and E are clouds of other shapes; D's results were read when the limiter was chosen "
             "(docs/design.md §14.1), E is held out. `cut_cap` is single scattering's rel-L2 over the reference's own "
             "noise: the largest cut that reference can show, since its noise adds to every image's error in "
             "quadrature; where it is below the goal, the goal cannot be judged at the reference's samples.", "",
             markdown(_blank_goals(rows.sort_values(["setting", "method"])[[c for c in cols if c in rows]])), ""]
    phase = rows["setting"].map(phase_of)
    held = phase.isin(ENFORCED_GOALS)
    for part, where in ((rows[held], "of the isotropic and g = 0.8 settings (the full run's verdict holds them)"),
                        (rows[phase == "mie"], "with the Mie phase (reported, not held)")):
        if not len(part):
            continue
        unmet = part[~hit[part.index]]
        lines += [f"- goal met in {int(hit[part.index].sum())} of {len(part)} rows {where}" + (
            "; not on " + ", ".join(f"{m} {st} ({c:.2f}x" + (f"; the reference shows at most {k:.2f}x)" if k < g
                                                             else ")")
                                    for m, st, c, k, g in zip(unmet["method"], unmet["setting"], unmet["cut"],
                                                              unmet["cut_cap"], unmet["goal"]))
            if len(unmet) else "") + "."]
    lobes, table_rows = rows[phase == "2hg"], rows[phase == "mie"]
    if len(lobes):  # beside the Mie rows, with what each reference can show (the Mie references are the noisier)
        def spread(part):
            return (f"{part['cut'].min():.2f}x to {part['cut'].max():.2f}x over {len(part)} rows (the references "
                    f"show at most {part['cut_cap'].min():.2f}x to {part['cut_cap'].max():.2f}x)")

        lines += [f"- with the two lobes fitted to the Mie table (no goal): cuts of {spread(lobes)}; with the Mie "
                  "table itself " + (f"{spread(table_rows)}." if len(table_rows) else "not rendered.")]
    lines += [""]
    if rows["diffusion_ms"].notna().any():
        lines += [_diffusion_cost_plot(rows, out / "ms_diffusion_cost.png"), "",
                  "Diffusion's error against the solve's time (left) and the frame's (right), per setting and method.",
                  ""]
    lines += _solver_lines(d, out)
    lines += _convergence_lines(out, quick, present)
    return lines


def _solver_lines(d, out) -> list[str]:
    """The two GPU solvers at the same tolerance, `svs` on every setting: their work, their solve's time and the
    difference of their images (from the saved renders; none where the report is rebuilt without them)."""
    import pandas as pd

    svs = d[d["method"] == FIT_METHOD].set_index(["setting", "approximation"])
    rows = []
    for setting in sorted({s for s, a in svs.index if a == BASELINE_SOLVE}):
        if (setting, "diffusion") not in svs.index:
            continue
        multi, base = svs.loc[(setting, "diffusion")], svs.loc[(setting, BASELINE_SOLVE)]
        paths = [out / "renders" / r["cell_key"] / "radiance.npy" for r in (multi, base)]
        images = [np.load(p) for p in paths if p.exists()]
        difference = (float(np.linalg.norm(images[0] - images[1]) / np.linalg.norm(images[1]))
                      if len(images) == 2 else math.nan)
        rows.append({"setting": setting, "multigrid work": multi["diffusion_sweep_equivalents"],
                     "sweeps work": base["diffusion_sweep_equivalents"],
                     "work, sweeps / multigrid": base["diffusion_sweep_equivalents"]
                     / multi["diffusion_sweep_equivalents"],
                     "multigrid ms": multi["diffusion_ms"], "sweeps ms": base["diffusion_ms"],
                     "time, sweeps / multigrid": base["diffusion_ms"] / multi["diffusion_ms"],
                     "multigrid ms / frame_ms": multi["diffusion_ms"] / multi["frame_ms"],
                     "image rel-L2 between them": difference, "multigrid cut": multi["cut"],
                     "sweeps cut": base["cut"]})
    if not rows:
        return []
    table = pd.DataFrame(rows)
    return ["The two solvers of the diffusion system on the GPU (`svs`, each at the same tolerance, in the same run; "
            "docs/design.md §14.5): the multigrid solve (the default) and the red-black sweeps it replaced. Work in "
            "fine-grid sweep equivalents; `multigrid ms / frame_ms` the solve against a frame of the same render; "
            "the image difference between the two renders (rel-L2 against the sweeps' image).", "",
            markdown(table, floatfmt=".3g"), "",
            f"- work, sweeps over multigrid: {table['work, sweeps / multigrid'].min():.2f}x to "
            f"{table['work, sweeps / multigrid'].max():.2f}x; the solve's time: "
            f"{table['time, sweeps / multigrid'].min():.2f}x to {table['time, sweeps / multigrid'].max():.2f}x; the "
            f"multigrid solve {table['multigrid ms / frame_ms'].min():.1f} to "
            f"{table['multigrid ms / frame_ms'].max():.1f} frames; the images within "
            f"{table['image rel-L2 between them'].max():.2g} of each other.", ""]


def _diffusion_cost_plot(rows, path):
    def draw(fig, ax):
        ax.remove()
        for i, (time, label) in enumerate((("diffusion_ms", "solve [ms] (diffusion_ms)"),
                                           ("frame_ms", "median frame [ms]"))):
            a = fig.add_subplot(1, 2, i + 1)
            for method, g in rows.groupby("method"):
                a.scatter(g[time], g["rel_l2"], label=method, alpha=0.8)
                if i == 0:
                    for _, r in g.iterrows():
                        a.annotate(r["setting"], (r[time], r["rel_l2"]), fontsize=6, alpha=0.7)
            a.set_xscale("log")
            a.set_yscale("log")
            a.set_xlabel(label)
            a.set_ylabel("relative L2 error against Mitsuba")
            a.grid(True, which="both", alpha=0.3)
            a.legend(fontsize=7)

    return figure(path, draw, size=(10.0, 4.2))


def _convergence_lines(out, quick, present) -> list[str]:
    """The solve's residual against its work in fine-grid sweep equivalents per setting, on the CPU: the red-black
    sweeps (`solve_sweeps`) and the multigrid solve (methods/multigrid.py), each the GPU's algorithm in float64, at
    the experiment's parameters with a tenth of the tolerance; and the work each took to the default tolerance."""
    from cloudbench import plugins
    from cloudbench.scene import load_scene

    method = plugins.get_method(FIT_METHOD)
    p = method.resolve_params(diffusion_params(quick))
    default = p["diffusion_tolerance"]
    tol = default / 10
    curves, multigrid_work = {}, {}
    for setting in present:
        scene = load_scene(SCENE, overrides(setting, quick))
        for solver in SOLVERS:
            history = method.light_model_type.convergence_history(scene, {**p, "diffusion_tolerance": tol}, solver)
            curves[setting, solver] = np.array(history).reshape(-1, 2)
        # the work table's multigrid solve at the default tolerance: its nested levels solve to the tolerance asked,
        # so the curve to a tenth of it is another solve (the sweeps' path does not depend on it: their curve's)
        history = np.array(method.light_model_type.convergence_history(scene, p, "multigrid")).reshape(-1, 2)
        multigrid_work[setting] = float(history[-1, 0]) if len(history) and history[-1, 1] < default else math.nan

    def draw(fig, ax):
        colours = {}
        for (setting, solver), h in curves.items():
            line = ax.semilogy(h[:, 0], h[:, 1], label=f"{setting} {solver}", ls=SOLVERS[solver],
                               color=colours.get(setting))
            colours.setdefault(setting, line[0].get_color())
        ax.axhline(default, color="k", lw=0.8, ls=":", label="default tolerance")
        ax.set_xscale("log")
        ax.set_xlabel("fine-grid sweep equivalents")
        ax.set_ylabel("residual / source (2-norms, at the refreshed D)")
        ax.set_title("diffusion solve on the CPU: red-black sweeps (solid), multigrid (dashed)", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=6, ncol=2)

    def to_default(h):  # the work at the first refresh below the default tolerance (NaN: never)
        below = np.flatnonzero(h[:, 1] < default) if len(h) else []
        return float(h[below[0], 0]) if len(below) else math.nan

    import pandas as pd

    work = pd.DataFrame([{"setting": s, "sweeps": to_default(curves[s, "sweeps"]),
                          "multigrid": multigrid_work[s]} for s in present])
    work["sweeps / multigrid"] = work["sweeps"] / work["multigrid"]
    reached = [k for k, h in curves.items() if len(h) and h[-1, 1] < tol]
    return [figure(out / "ms_diffusion_convergence.png", draw), "",
            f"Each curve runs to a tenth of the default tolerance ({tol:g}) or the budget: {len(reached)} of "
            f"{len(curves)} reached it (the first channel; the GPU's solves stop at the default tolerance, their "
            "work in the tables above). Residual jumps are the limiter's refreshes of D. A pass "
            "over a grid counts the stencil entries it reads against one red-black sweep of the fine grid "
            "(methods/multigrid.py); the sweeps' count adds each refresh's D and residual passes to the sweeps.", "",
            f"Work to the default tolerance ({default:g}), fine-grid sweep equivalents:", "",
            markdown(work, floatfmt=".1f"), ""]


SOLVERS = {"sweeps": "-", "multigrid": "--"}  # the diffusion solvers of the convergence plot, and their lines


_OCTAVE_KEYS = ("octaves", "octave_scattering", "octave_extinction", "octave_phase")
_FIT_KEYS = {"octaves": _OCTAVE_KEYS, "spread": (*_OCTAVE_KEYS, "octave_spread"),
             # the fit gives the three indirect extinctions one value: a grey cloud has no colour to fit
             "kniss": ("indirect_scattering", "indirect_extinction_r", "indirect_spread")}


def _params_text(params: dict) -> str:
    return ", ".join(f"{k} = {v:g}" if isinstance(v, float) else f"{k} = {v}" for k, v in params.items())


def pd_frame(rows):
    import pandas as pd

    return pd.DataFrame(rows)


def _goal_lines(d) -> list[str]:
    """How far the best approximation is from the issue's goal: 5x on its fitted setting, 3x elsewhere."""
    lines = []
    fitted = d[d["approximation"].str.contains("fitted") & (d["method"] == FIT_METHOD)]
    for phase, setting in FIT_ON.items():
        rows = fitted[fitted["setting"].map(phase_of) == phase]
        if not len(rows):
            continue
        per = rows.pivot_table(index="approximation", columns="setting", values="cut")
        best = per[setting].idxmax()
        others = [s for s in per.columns if s != setting]
        worst_other = per.loc[best, others].min() if others else math.nan
        lines.append(f"- **{phase}**: the best fitted approximation on {setting} is `{best}`, a cut of "
                     f"{per.loc[best, setting]:.2f}x there (goal 5x) and at least {worst_other:.2f}x on "
                     f"{', '.join(others)} (goal 3x).")
    return (["Against the goal (an approximation that cuts single scattering's rel-L2 5x where it was fitted and "
             "3x where it was not), `svs`:", "", *lines, ""] if lines else [])


def _image_grid(d, out, quick, present):
    from cloudbench.imageio import display_srgb
    from cloudbench.refcache import reference_for
    from cloudbench.scene import load_scene

    renders = out / "renders"
    rows = d[d["method"] == FIT_METHOD]
    labels = ["single", "octaves (literature)", "octaves (fitted)", "kniss (fitted)", "octaves + spread (fitted)",
              "diffusion"]
    entries = []
    for setting in present:
        r = rows[rows["setting"] == setting].set_index("approximation")
        # a fitted approximation on a phase with no fit is no cell of the setting: its panel stays empty
        rendered = [label for label in labels if phase_of(setting) in FIT_ON or "fitted" not in label]
        paths = {label: renders / r.loc[label, "cell_key"] / "radiance.npy" if label in r.index else None
                 for label in rendered}
        if not all(p is not None and p.exists() for p in paths.values()):
            return ""  # report rebuilt without the (uncommitted) renders: keep the committed figure
        entries.append((setting, [np.load(paths[label]) if label in paths else None for label in labels]))
    ref_method, ref_params = reference(quick)

    def draw(fig, ax):
        ax.remove()
        ncol = len(labels) + 1
        for i, (setting, images) in enumerate(entries):
            scene = load_scene(SCENE, overrides(setting, quick))
            ref = reference_for(scene, ref_method, ref_params).radiance
            scale = float(ref.max())
            # multiple scattering is several stops brighter than the scene's (single-scattering) exposure
            # allows: each row is exposed so that the reference's 99th percentile shows at 0.9
            exposure = math.log2(0.9 / max(float(np.percentile(ref, 99)), 1e-12))
            for j, (label, img) in enumerate([*zip(labels, images), ("reference", ref)]):
                if img is None:
                    continue
                top = fig.add_subplot(2 * len(entries), ncol, 2 * i * ncol + j + 1)
                top.imshow(display_srgb(img, exposure))
                top.set_title(f"{setting}: {label}" if j == 0 else label, fontsize=6)
                top.axis("off")
                bottom = fig.add_subplot(2 * len(entries), ncol, (2 * i + 1) * ncol + j + 1)
                signed = (img - ref).mean(axis=-1) / scale
                bottom.imshow(signed, cmap="RdBu_r", vmin=-0.5, vmax=0.5)
                bottom.axis("off")

    return figure(out / "ms_images.png", draw, size=(1.6 * (len(labels) + 1), 3.0 * len(entries)))


def _is_quick(table) -> bool:
    """Whether the table is the quick run's: its images are size(True) pixels wide."""
    return any(f"camera.resolution=[{size(True)},{size(True)}]" in str(o) for o in table["scene_overrides"])


def _missing_rows(table, quick: bool) -> list[str]:
    """Every cell the run lists has a row, rendered or not (refusal_problems names a row that is there but not
    rendered): the report's tables and goal lines, the verdict and the docs' figures are of those rows, and a cell
    missing from the table (a run cut short, a table from before a setting was added) would shrink "every
    setting" unnoticed. Cells and rows are matched by method, setting, approximation and samples along a ray;
    listing the cells runs no fit."""
    from cloudbench import plugins

    def samples_of(method: str, params) -> int:
        m = plugins.get_method(method)
        given = dict(params.sampling if isinstance(params, FitSpec) else params)
        return int(given.get(m.samples_param, m.param(m.samples_param).default))

    def samples_column(method: str) -> str:
        return f"param_{plugins.get_method(method).samples_param}"

    have = {(r["method"], r["setting"], r["approximation"], int(r[samples_column(r["method"])]))
            for _, r in table.iterrows()}
    missing = []
    for cell in cells(quick):
        labels = dict(cell.labels)
        params = cell.unresolved if isinstance(cell, FittedCell) else cell.params
        key = (cell.method, labels["setting"], labels["approximation"], samples_of(cell.method, params))
        if key not in have:
            missing.append(f"{key[0]} {key[2]} on {key[1]} at {key[3]} samples: no row, so the run does not cover "
                           f"every cell its report and the docs speak of")
    return missing


def verdict(table) -> list[str]:
    """What fails the run: a refusal no cell expects (or nothing rendered); a cell the run lists with no row
    (`_missing_rows`); a diffusion row whose solve did not
    converge (damped or not: its cut would be of another fluence than the one the method claims; every method's
    own problems fail the run besides, cloudbench.experiment.problems); and in the full run, where the report,
    the README and docs/design.md §14 state it met on every setting, diffusion's goal (DIFFUSION_GOAL) missed on
    any row of a phase in ENFORCED_GOALS (the Mie settings' goal is reported, not held: no document states it
    met). The quick run (32x32, cells of 4 voxels) only reports the goal: it was never stated there."""
    problems = refusal_problems(table)
    t = ok_rows(table)
    if not len(t):
        return problems
    problems += _missing_rows(table, _is_quick(table))
    solves = t[t["approximation"].isin(["diffusion", BASELINE_SOLVE])]
    rows = t[t["approximation"] == "diffusion"]
    if "diffusion_converged" in solves:
        for _, r in solves[~solves["diffusion_converged"].fillna(True).astype(bool)].iterrows():
            damped = ", damped" if bool(r.get("diffusion_damped")) else ""
            work = r.get("diffusion_sweep_equivalents", math.nan)  # a table from before the column: its sweeps
            spent = f"{work:.0f} sweep equivalents" if work == work else f"{r['diffusion_sweeps']:.0f} sweeps"
            problems.append(f"{r['method']} {r['approximation']} on {r['setting']}: the solve did not converge "
                            f"(residual {r['diffusion_residual']:.3g} after {spent}{damped})")
    if not _is_quick(table):
        d = _default_rows(t)
        single = d[d["approximation"] == "single"].set_index(["method", "setting"])["rel_l2"]
        for _, r in _default_rows(rows).iterrows():
            if phase_of(r["setting"]) not in ENFORCED_GOALS:
                continue
            cut = single.get((r["method"], r["setting"]), math.nan) / r["rel_l2"]
            goal = _diffusion_goal(r["setting"])
            if not cut >= goal:
                problems.append(f"{r['method']} diffusion on {r['setting']}: cuts single scattering's rel-L2 "
                                f"{cut:.2f}x, short of its goal of {goal:g}x")
    return problems


EXPERIMENT = Experiment(
    title="multiple-scattering approximations of every real-time method against Mitsuba's path-traced truth",
    cells=cells,
    report=report,
    verdict=verdict,
    save_images=True,
    cost=True,  # the error-against-fetches plot
    # the quick run (CI) times one frame and warms none: its rows are judged on error, and three frames a row were
    # 35 of its 140 s
    timing={"quick": (0, 1), "full": DEFAULT_TIMING["full"]},
)
