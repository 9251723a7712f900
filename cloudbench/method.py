"""The method interface: declared parameters, one scene in, radiance and transmittance out.

A method is a subclass of `Method` that declares its parameters and the cases it refuses, and
implements `setup` (compile, upload: timed apart) and `frame` (one image: timed over repeated frames).
`render()` is the one measuring protocol (docs/design.md §5) every method goes through, so timings are
comparable. Whether a method can render a scene is declared before set-up (`refuse`); anything that goes
wrong after that (no GL context, an internal error) is an error, never a refusal.
"""

from __future__ import annotations

import contextlib
import math
import statistics
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple

import numpy as np

from cloudbench.errors import ParameterError, Refused


@dataclass(frozen=True)
class Search:
    """Where a parameter search may take a tuning knob (docs/design.md §17, cloudbench/search.py): `lo`..`hi`
    (`log`: sampled on a log scale, for a cost knob such as a slice count), or `choices`; neither: the
    parameter's own choices (a bool: false and true). Apart from the parameter's validation range, which says
    what is legal, this says what a researcher would try."""

    lo: float | None = None
    hi: float | None = None
    log: bool = False
    choices: tuple | None = None

    def describe(self) -> str:
        if self.choices is not None:
            return " | ".join(map(str, self.choices))
        return f"{self.lo:g}..{self.hi:g}" + (" log" if self.log else "")


@dataclass(frozen=True)
class Param:
    """A declared method parameter: the CLI, sweeps and validation all read this."""

    name: str
    type: type  # int, float, str or bool
    default: Any
    help: str
    choices: tuple | None = None
    lo: float | None = None  # inclusive bounds
    hi: float | None = None
    # (mode parameter, its values) where this parameter does anything: given explicitly under another mode it is
    # an error (`Method.resolve_params`), not a silent no-op that would make a row of its own
    applies: tuple[str, tuple] | None = None
    # a tuning knob: the searched space (`Search`); None: the search leaves the parameter at its default
    search: Search | None = None
    # the scene parts (cloudbench.scene.model CHANGES: camera, sun, volume, ...) that must stay fixed for a truthy
    # value to be valid (a shadow volume built once needs a static sun): a moving-sun ranking leaves such rows out
    static: tuple[str, ...] = ()

    def __post_init__(self):
        s = self.search
        if s is None:
            return
        where = f"parameter {self.name}: search"
        if s.choices is not None:
            if s.lo is not None or s.hi is not None:
                raise ParameterError(f"{where} = {s!r}: give choices or lo..hi, not both")
            if not s.choices:
                raise ParameterError(f"{where}: choices must not be empty")
            for c in s.choices:
                self.validate(c)
        elif s.lo is not None or s.hi is not None:
            if self.type not in (int, float) or s.lo is None or s.hi is None or not s.lo < s.hi:
                raise ParameterError(f"{where} = {s!r}: a range needs an int or float parameter and lo < hi")
            if s.log and s.lo <= 0:
                raise ParameterError(f"{where} = {s!r}: a log range needs lo > 0")
            self.validate(self.type(s.lo))
            self.validate(self.type(s.hi))
        elif self.choices is None and self.type is not bool:
            raise ParameterError(f"{where} = {s!r}: give a range or choices (the parameter has no choices)")

    def search_choices(self) -> tuple | None:
        """The values a search picks from, for a knob searched over choices; None for a range (or no knob)."""
        s = self.search
        if s is None or (s.choices is None and s.lo is not None):
            return None
        return s.choices if s.choices is not None else self.choices if self.choices is not None else (False, True)

    def describe(self) -> str:
        if self.choices is not None:
            rng = " | ".join(str(c) for c in self.choices)
        elif self.lo is not None or self.hi is not None:
            lo = "-inf" if self.lo is None else self.type(self.lo)
            hi = "inf" if self.hi is None else self.type(self.hi)
            rng = f"[{lo}, {hi}]"
        else:
            rng = "any"
        only = "" if self.applies is None else f" [with {self.applies[0]} = {' | '.join(map(str, self.applies[1]))}]"
        if self.search is not None:
            choices = self.search_choices()
            only += f" [searched: {self.search.describe() if choices is None else ' | '.join(map(str, choices))}]"
        if self.static:
            only += f" [true needs a static {', '.join(self.static)}]"
        return f"{self.name}: {self.type.__name__} = {self.default!r} ({rng}){only} {self.help}"

    def parse(self, text: str):
        """Value from command-line text, then validated."""
        try:
            if self.type is bool:
                low = text.strip().lower()
                if low not in ("true", "false", "1", "0", "yes", "no"):
                    raise ValueError
                value = low in ("true", "1", "yes")
            elif self.type is int:
                value = int(text)
            elif self.type is float:
                value = _parse_float(text)
            else:
                value = text
        except ValueError:
            raise ParameterError(f"parameter {self.name} = {text!r}: not a {self.type.__name__}") from None
        return self.validate(value)

    def validate(self, value):
        if isinstance(value, np.generic):  # a numpy scalar (np.int64 from an array of values): its Python value
            value = value.item()
        if self.type is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if self.type is int and isinstance(value, float) and value.is_integer():
            value = int(value)
        if self.type is str and not isinstance(value, str):
            value = str(value)
        if not isinstance(value, self.type) or (self.type is int and isinstance(value, bool)):
            raise ParameterError(f"parameter {self.name} = {value!r}: must be a {self.type.__name__}")
        if self.type is float and not math.isfinite(value):
            raise ParameterError(f"parameter {self.name} = {value!r}: must be finite")
        if self.choices is not None and value not in self.choices:
            raise ParameterError(f"parameter {self.name} = {value!r}: must be one of "
                                 f"{', '.join(map(str, self.choices))}")
        if self.lo is not None and value < self.lo:
            raise ParameterError(f"parameter {self.name} = {value!r}: must be >= {self.lo:g}")
        if self.hi is not None and value > self.hi:
            raise ParameterError(f"parameter {self.name} = {value!r}: must be <= {self.hi:g}")
        return value


def _parse_float(text: str) -> float:
    text = text.strip()
    if "/" in text:  # ratios read naturally as fractions: ratio=1/3
        num, den = text.split("/", 1)
        return float(num) / float(den)
    return float(text)


class Refusal(NamedTuple):
    """Why a method does not render a scene: `reason`, one of the keys the method declares in `refusals`,
    and a message that names the scene value behind it."""

    reason: str
    message: str


@dataclass
class ReferenceImage:
    """A method's image used as the reference of a scene, with its own error estimate."""

    radiance: np.ndarray
    transmittance: np.ndarray
    noise: float  # relative L2 error estimate of the image itself (noise floor, discretisation error)
    timings: dict
    stats: dict = field(default_factory=dict)  # how the estimate was made (convergence ratio, step, ...)


@dataclass
class RenderResult:
    radiance: np.ndarray  # float32 (height, width, 3), linear RGB over black, world units (W sr^-1 m^-2 per E)
    transmittance: np.ndarray  # float32 (height, width): view transmittance through the volume
    timings: dict  # setup_ms, frame_ms (median), frame_ms_spread, frames, frame_ms_all, ...
    stats: dict  # passes, memory_bytes, renderer, and whatever else the method reports
    params: dict


# slice: GL slicing; march: GL ray marching; reference: deterministic, with an error estimate; path_tracer
KINDS = ("slice", "march", "reference", "path_tracer", "other")
TRANSPORTS = ("single", "multiple")  # what `Method.transport` may say


class Method:
    """Base class. Subclasses set `name`, `summary`, `kind`, `params` (and `refusals` with `refuse`) and
    implement `setup` and `frame`."""

    name: ClassVar[str]
    summary: ClassVar[str]
    # What family the method belongs to (one of KINDS): experiments select methods by kind from the registry.
    kind: ClassVar[str] = "other"
    # Parameters to render with when a sweep scores against this method (a path tracer's sample count).
    reference_params: ClassVar[dict] = {}
    # Every reason the method may refuse a scene, declared: reason -> when it applies. Only these make a
    # result row "refused" (docs/design.md §8); reports and verdicts count such rows as not applicable.
    refusals: ClassVar[dict[str, str]] = {}
    params: ClassVar[tuple[Param, ...]] = ()
    # Parameters a registered variant pins (half_angle is svs with ratio 1/2): not settable, but in self.p.
    fixed_params: ClassVar[dict] = {}
    # Measuring protocol defaults: a reference renders once; a real-time method warms up, then repeats.
    warmup_frames: ClassVar[int] = 0
    timed_frames: ClassVar[int] = 1
    # An offline method (a path tracer, a quadrature) renders once whatever an experiment asks of the
    # real-time ones: repeating a 50 s frame seven times measures nothing new.
    offline: ClassVar[bool] = True
    # A renderer with a scene format of its own names it here and implements `export`: `cloudbench export
    # --format NAME` then writes the scene as that renderer's files, to be checked without cloudbench.
    export_format: ClassVar[str | None] = None
    # What invalidates each cache the method keeps from one frame of a sequence to the next (docs/design.md §16):
    # cache name -> the parts of the scene it depends on (cloudbench.scene.model.CHANGES: camera, sun, volume,
    # medium, background). A frame whose scene changed one of them rebuilds that cache, in its own cost.
    caches: ClassVar[dict[str, tuple[str, ...]]] = {}

    def __init__(self, scene, **params):
        self.scene = scene
        self.given = dict(params)  # as asked, for `update`'s default, which makes the method anew
        self.p = self.resolve_params(params)
        self.passes: list[str] = []  # names of the passes that ran (stats.passes)
        self.memory: dict[str, int] = {}  # resource name -> bytes it occupies (stats.memory_bytes)
        self.images: tuple[np.ndarray, np.ndarray] | None = None  # the last frame, for the default `read`
        self.measured_frames = 0  # how many of the last frames the protocol times (set by `render`)
        self.in_sequence = False  # set by `render_sequence` before set-up: later frames will come through `update`

    @classmethod
    def param(cls, name: str) -> Param:
        """The declared parameter `name`, or an error listing the declared ones."""
        for p in cls.params:
            if p.name == name:
                return p
        raise ParameterError(f"method {cls.name}: unknown parameter {name!r} "
                             f"(declared: {', '.join(p.name for p in cls.params) or 'none'})")

    @classmethod
    def knobs(cls) -> tuple[Param, ...]:
        """The tuning knobs a parameter search explores (declared `Param.search`), in declaration order; a
        parameter a variant pins (`fixed_params`) is none."""
        return tuple(p for p in cls.params if p.search is not None and p.name not in cls.fixed_params)

    @classmethod
    def transport(cls, params: dict) -> str:
        """The light transport the image models with these resolved parameters (one of TRANSPORTS): "single",
        one scattering event, scored against the single-scattering quadrature; "multiple", every order, scored
        against a path tracer's multiple scattering (the suite chooses each study's reference by it)."""
        return "single"

    @classmethod
    def needs_static(cls, params: dict) -> tuple[str, ...]:
        """The scene parts that must stay fixed for `params` (resolved) to be valid: `Param.static` of each
        truthy value, sorted (a row's `needs_static` column joins them)."""
        parts = {part for p in cls.params if p.static and params.get(p.name) for part in p.static}
        return tuple(sorted(parts))

    @classmethod
    def resolve_params(cls, given: dict) -> dict:
        for name in sorted(given):
            cls.param(name)
        resolved = {p.name: (p.validate(given[p.name]) if p.name in given else p.default) for p in cls.params}
        resolved = {**resolved, **cls.fixed_params}
        for p in cls.params:
            if p.applies is not None and p.name in given and resolved[p.applies[0]] not in p.applies[1]:
                mode, values = p.applies
                raise ParameterError(f"method {cls.name}: parameter {p.name} = {resolved[p.name]!r} does nothing "
                                     f"with {mode} = {resolved[mode]!r} (it applies with {mode} = "
                                     f"{' | '.join(map(str, values))})")
        return resolved

    @classmethod
    def split_assignment(cls, item: str, what: str = "NAME=VALUE") -> tuple[Param, str]:
        """`'slices=64'` -> (the declared Param, '64')."""
        if "=" not in item:
            raise ParameterError(f"method parameter {item!r}: expected {what}")
        key, text = (s.strip() for s in item.split("=", 1))
        return cls.param(key), text

    @classmethod
    def parse_params(cls, items) -> dict:
        """`['slices=64', 'ratio=1/3']` -> validated dict (names checked, values parsed by their type)."""
        out = {}
        for item in items or ():
            p, text = cls.split_assignment(item)
            out[p.name] = p.parse(text)
        return out

    @classmethod
    def label(cls, params: dict) -> str:
        """The series name of a result with these parameters in plots and tables (a variant that behaves as
        another method, e.g. a cached shadow volume, can be its own series)."""
        return cls.name

    # -- to implement
    def refuse(self) -> Refusal | None:
        """Called before set-up: a `Refusal` (reason declared in `refusals`) if this method does not render
        this scene with these parameters, else None. Must not touch a back end."""
        return None

    @classmethod
    def session(cls):
        """A context the runner holds around every render of this method in one run (e.g. a GL context
        and uploaded volumes that renders share). Entered before the first render, so a missing back end
        fails the run before any work."""
        return contextlib.nullcontext()

    @classmethod
    def reference(cls, scene, params: dict) -> ReferenceImage:
        """Render `scene` as a reference, with an estimate of the image's own error."""
        raise ParameterError(f"method {cls.name} cannot serve as a reference: it gives no estimate of its own error")

    @classmethod
    def key_params(cls, scene, params: dict) -> dict:
        """The resolved `params` as they decide this method's image of `scene`, for the reference cache's key
        (`refcache.key`): a method that decides something at render time from the machine or the scene (a back
        end left at "auto", a frame's seed) returns it made, so two images that differ never share a key."""
        return params

    def setup(self) -> None:
        """Compile, upload, allocate. Timed as setup_ms, apart from frames."""

    def frame(self) -> None:
        """Render one image. Timed; reading it back is not (see `read`)."""
        raise NotImplementedError

    def update(self, scene) -> None:
        """The next frame of a sequence: `scene` replaces the method's scene before that frame renders, and is
        timed in that frame's cost (`update_ms`: what a renderer pays when its scene moves). The default pays a
        whole set-up again, the cost of a method that keeps nothing between frames; a method with caches keeps
        what the change leaves valid (`caches`) and rebuilds the rest."""
        self.close()
        type(self).__init__(self, scene, **self.given)
        self.in_sequence = True
        self.setup()

    def finish(self) -> None:
        """Wait until the frame is really done (glFinish); frame timing stops after it."""

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """The last frame: (radiance (h, w, 3), transmittance (h, w)), row 0 at the top. Not timed."""
        return self.images

    def extra_stats(self) -> dict:
        return {}

    def columns(self) -> tuple[str, ...]:
        """The names among its stats and timings that the method reports as result-row columns of their own
        name (a solve's sweeps, a cache's build time), where every other stat is a `stat_NAME` column. The
        runner stores each as it is and knows none of them (a benchopt solver's dict): a stat comes from the
        render whose image is scored, a timing from the render that was timed."""
        return ()

    def problems(self) -> list[str]:
        """One line per way the last render's image is not what the method claims it is (a solve that stopped on
        its budget, not its tolerance): the CLI exits 1 naming each, a run's verdict fails the row. Empty: none.
        A declared refusal is decided before set-up instead (`refuse`); this is what set-up and frames found."""
        return []

    def extra_timings(self) -> dict:
        """Method-specific timings (GPU timer queries, cached passes), merged into `timings`."""
        return {}

    def after_frames(self, frame_ms: float, floor_frames: int = 0, count: bool = False) -> dict:
        """Called after the timed frames and the read-back, untimed: with `count`, measure what a frame costs
        beyond time (a GL method counts its fetches in one more frame, about three frames' time on llvmpipe);
        with `floor_frames`, time the method's floor. Returns timings to merge."""
        return {}

    def close(self) -> None:
        """Release resources."""

    def export(self, target) -> list[str]:
        """Write the scene, with these parameters, as the files of this renderer's own format into `target`
        (an `atomic.AtomicDir`); returns their names, the scene file first. Only with `export_format`."""
        raise ParameterError(f"method {self.name} has no scene format to export to")

    # -- shared protocol
    def stats(self) -> dict:
        return {"passes": list(dict.fromkeys(self.passes)), "memory_bytes": int(sum(self.memory.values())),
                "memory": dict(self.memory), **self.extra_stats(), "columns": list(self.columns()),
                "problems": list(self.problems())}


def check_refusal(method: Method) -> None:
    """Ask `method` whether it renders its scene (docs/design.md §8.3), before any set-up: raises `Refused` where
    it declines. The one place a refusal is judged, so that every caller (the protocol, the Dask client asking an
    offline method before its reference is made) turns the same answers into rows: a reason the method does not
    declare in `refusals` is a bug in the method, a RuntimeError, never a "refused" row."""
    cls = type(method)
    refusal = method.refuse()
    if refusal is None:
        return
    if refusal.reason not in cls.refusals:
        raise RuntimeError(f"method {cls.name} refused with undeclared reason {refusal.reason!r} "
                           f"(declared: {', '.join(cls.refusals) or 'none'})")
    raise Refused(cls.name, refusal.reason, refusal.message)


def _frame_counts(method_cls: type[Method], warmup: int | None, frames: int | None) -> tuple[int, int]:
    """(warm-up, timed) frames: as asked, else the method's protocol defaults; checked."""
    warmup = method_cls.warmup_frames if warmup is None else warmup
    frames = method_cls.timed_frames if frames is None else frames
    if frames < 1:
        raise ParameterError(f"frames = {frames}: at least one timed frame is needed")
    if warmup < 0:
        raise ParameterError(f"warmup = {warmup}: must be >= 0")
    return warmup, frames


def render(method_cls: type[Method], scene, params: dict | None = None, *, warmup: int | None = None,
           frames: int | None = None, floor_frames: int = 0, count: bool = False) -> RenderResult:
    """The measuring protocol: setup timed apart, warm-up frames, then timed frames (median and spread);
    then, untimed, whatever the method measures after them (`after_frames`: with `count` the counted cost,
    which every result row has; the fill-rate floor over `floor_frames` frames)."""
    method = method_cls(scene, **(params or {}))
    warmup, frames = _frame_counts(method_cls, warmup, frames)
    check_refusal(method)
    try:
        return _measure(method, warmup, frames, floor_frames, count)
    except Refused as exc:  # refusing is decided before set-up, in refuse(), or it is not a refusal
        raise RuntimeError(f"method {method_cls.name} raised Refused after set-up began: {exc}") from exc
    finally:
        method.close()


def render_sequence(method_cls: type[Method], scenes, params: dict | None = None, *, warmup: int | None = None,
                    frames: int | None = None, count: bool = False) -> list[RenderResult]:
    """The measuring protocol over the frames of a sequence (docs/design.md §16): every frame's scene is asked
    whether the method renders it before any set-up (a refusal of one frame refuses the sequence); set-up on the
    first frame, timed apart, and its warm-up frames; then per frame the update to its scene (none for the
    first: `update_ms` 0), timed once, and `frames` timed frames (their median: frame_ms). A frame's cost,
    `frame_cost_ms`, is update_ms plus the first timed frame after the update, what a renderer showing each frame
    once pays: a cache the change invalidates is rebuilt in one of the two. One result per frame; a one-frame
    sequence is `render`'s static case, with update_ms 0."""
    scenes = list(scenes)
    if not scenes:
        raise ParameterError("render_sequence: no frames")
    for i, scene in enumerate(scenes):
        try:
            check_refusal(method_cls(scene, **(params or {})))
        except Refused as exc:
            raise Refused(exc.method, exc.reason, f"{exc.message} (at frame {i})") from None
    method = method_cls(scenes[0], **(params or {}))
    method.in_sequence = len(scenes) > 1
    warmup, frames = _frame_counts(method_cls, warmup, frames)
    out = []
    try:
        for i, scene in enumerate(scenes):
            update_ms = 0.0
            if i:
                t0 = time.perf_counter()
                method.update(scene)
                method.finish()
                update_ms = (time.perf_counter() - t0) * 1e3
            result = _measure(method, warmup if i == 0 else 0, frames, 0, count, setup=i == 0)
            # what a renderer pays for the frame: its update and the first render after it (the repeats' median
            # is the frame's steady state: a cache or page a first render warmed is warm in the repeats)
            result.timings.update(update_ms=update_ms, frame_cost_ms=update_ms + result.timings["frame_ms_all"][0])
            out.append(result)
    except Refused as exc:
        raise RuntimeError(f"method {method_cls.name} raised Refused after set-up began: {exc}") from exc
    finally:
        method.close()
    return out


def _measure(method: Method, warmup: int, frames: int, floor_frames: int = 0, count: bool = False,
             setup: bool = True) -> RenderResult:
    """Set-up timed apart, warm-up frames, then timed frames: median and interquartile range."""
    setup_ms = 0.0
    if setup:
        t0 = time.perf_counter()
        method.setup()
        method.finish()
        setup_ms = (time.perf_counter() - t0) * 1e3
    for _ in range(warmup):
        method.frame()
        method.finish()
    times = []
    method.measured_frames = frames  # the last `frames` frames are the timed ones
    for _ in range(frames):
        t0 = time.perf_counter()
        method.frame()
        method.finish()
        times.append((time.perf_counter() - t0) * 1e3)
    radiance, transmittance = method.read()
    median = statistics.median(times)
    after = method.after_frames(median, floor_frames, count)
    q = np.percentile(times, [25, 75]) if len(times) > 1 else (median, median)
    timings = {"setup_ms": setup_ms, "frame_ms": median, "frame_ms_spread": float(q[1] - q[0]),
               "frames": frames, "warmup_frames": warmup, "frame_ms_all": times,
               "spread_kind": "interquartile range", **method.extra_timings(), **after}
    return RenderResult(np.asarray(radiance, np.float32), np.asarray(transmittance, np.float32), timings,
                        method.stats(), dict(method.p))
