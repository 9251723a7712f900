"""A method's error-cost Pareto set on a scene, searched over its declared tuning knobs (docs/design.md §17).

A `Study` is one (scene, method) search: Optuna's multi-objective samplers (TPE for small budgets, NSGA-II)
minimise rel_l2 and a cost (`frame_ms`, or the rasteriser-independent `fetches_per_pixel`) over the method's
knobs (`Method.knobs`, `Param.search`), asked define-by-run: a knob that applies only under a mode
(`Param.applies`) is asked only where that mode was chosen. Every trial is a cell of the shared runner, so each
is a row of its journal: `run_studies` goes in rounds, each study asking `batch` trials, every round's cells in
one `run_cells` call on the executor chosen (local or Dask), then each trial told its row's values.

Resume is replay: a sampler with a fixed seed asks the same trials when told the same values, and the values
come from the table, so a new process asks the trials the killed one asked, finds their rows (cells in the
table are not rendered again) and goes on from where it stopped, ending in the table an unbroken run makes.
Optuna is imported inside functions: it is a heavy import that no other command needs.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from cloudbench import atomic, plugins
from cloudbench import executor as executors
from cloudbench.errors import ParameterError
from cloudbench.runner import Cell

if TYPE_CHECKING:
    import pandas as pd

OBJECTIVES = ("frame_ms", "fetches_per_pixel")
SAMPLERS = ("tpe", "nsga2")
ERROR = "rel_l2"  # the error every search minimises beside its cost


@dataclass(frozen=True)
class Study:
    """One search: `method` on `scene` (a name in scenes/ or a path to a scene file) with `overrides`, each trial
    scored against `reference` ((method, params), as `Cell.make` takes it); `trials` the budget, `batch` the
    trials asked per round (rendered together, in parallel on Dask), `seed` the sampler's."""

    scene: str
    method: str
    overrides: tuple = ()
    reference: tuple = (plugins.DEFAULT_REFERENCE, {})
    trials: int = 20
    seed: int = 0
    objective: str = "frame_ms"
    sampler: str = "tpe"
    batch: int = 1

    def __post_init__(self):
        if self.objective not in OBJECTIVES:
            raise ParameterError(f"study {self.name}: objective = {self.objective!r}: must be one of "
                                 f"{', '.join(OBJECTIVES)}")
        if self.sampler not in SAMPLERS:
            raise ParameterError(f"study {self.name}: sampler = {self.sampler!r}: must be one of {', '.join(SAMPLERS)}")
        if self.trials < 1:
            raise ParameterError(f"study {self.name}: trials = {self.trials}: at least 1")
        if self.batch < 1 or (self.sampler == "nsga2" and self.batch < 2):
            raise ParameterError(f"study {self.name}: batch = {self.batch}: at least 1 (2 with nsga2, whose "
                                 f"generation it is)")
        plugins.get_method(self.method)  # an unknown method fails here, naming the registered ones

    @property
    def name(self) -> str:
        """The study's label in every row of its trials (the `study` column)."""
        return f"{self.method}@{self.scene}" + (f" {' '.join(self.overrides)}" if self.overrides else "")


def check_knobs(method_cls) -> None:
    """Errors in a method's knob declarations that the method module cannot check without the scene model."""
    from cloudbench.scene.model import CHANGES

    for p in method_cls.params:
        unknown = [part for part in p.static if part not in CHANGES]
        if unknown:
            raise ParameterError(f"method {method_cls.name}: parameter {p.name}: static = {unknown[0]!r}: not a "
                                 f"scene part (one of {', '.join(CHANGES)})")
        if p.applies is not None and p.search is not None:
            method_cls.param(p.applies[0])  # a mode that is not a parameter is a declaration error


def suggest(trial, method_cls) -> dict:
    """The trial's value of every knob of `method_cls` that applies, asked of the Optuna `trial` define-by-run:
    knobs without a mode first, then each knob whose mode (`Param.applies`) has a value it applies under (the
    mode a knob asked here, else its pinned or default value). Knobs that do not apply are left out (they are at
    their default: giving one is an error, `Method.resolve_params`)."""
    check_knobs(method_cls)
    knobs = method_cls.knobs()
    out: dict = {}
    for p in sorted(knobs, key=lambda p: p.applies is not None):  # stable: declaration order within each group
        if p.applies is not None:
            mode, values = p.applies
            value = out.get(mode, method_cls.fixed_params.get(mode, method_cls.param(mode).default))
            if value not in values:
                continue
        choices = p.search_choices()
        if choices is not None:
            out[p.name] = trial.suggest_categorical(p.name, list(choices))
        elif p.type is int:
            out[p.name] = trial.suggest_int(p.name, int(p.search.lo), int(p.search.hi), log=p.search.log)
        else:
            out[p.name] = trial.suggest_float(p.name, float(p.search.lo), float(p.search.hi), log=p.search.log)
    return out


def check_transports(study: Study, cls) -> None:
    """Before anything renders: no value of a choice knob may change the light transport the study is scored for
    (`check_transport` checks each trial too, for a range knob that does)."""
    default = cls.transport(cls.resolve_params({}))
    for p in cls.knobs():
        for value in p.search_choices() or ():
            try:
                here = cls.transport(cls.resolve_params({p.name: value}))
            except ParameterError:  # a knob that applies only under a mode not set by default
                continue
            if here != default:
                raise ParameterError(f"study {study.name}: knob {p.name} = {value!r} models {here} scattering, the "
                                     f"method at its defaults {default}: a knob must not change what a study is "
                                     f"scored against (declare no search on it, or register a variant that pins it)")


def check_transport(search: _Search, params: dict) -> None:
    """A study scores every trial against one reference, chosen by the light transport of the method at its
    defaults (`Method.transport`): a knob that changes the transport would score some trials against the wrong
    one. One error naming the knobs, before any of it renders."""
    cls = search.method_cls
    default, here = cls.transport(cls.resolve_params({})), cls.transport(cls.resolve_params(params))
    if here != default:
        given = ", ".join(f"{k}={v!r}" for k, v in sorted(params.items()))
        raise ParameterError(f"study {search.study.name}: trial {search.asked} ({given}) models {here} scattering, "
                             f"the method at its defaults {default}: a knob must not change what a study is scored "
                             f"against (declare no search on it, or register a variant that pins it)")


AT_BOUND = 0.02  # of a knob's searched range (on its log scale where it is searched so): "at" an end of it


def at_bounds(method_cls, params: dict) -> list[str]:
    """The range knobs (`Search(lo, hi)`) of `params` within AT_BOUND of an end of their searched range (a sampled
    float never lands on the end itself): a winner there may do better beyond it, so the range, not the method,
    may have decided."""
    out = []
    for p in method_cls.knobs():
        if p.search_choices() is not None or p.name not in params:
            continue
        lo, hi, v = float(p.search.lo), float(p.search.hi), float(params[p.name])
        if p.search.log:
            lo, hi, v = math.log(lo), math.log(hi), math.log(max(v, 1e-300))
        if min(abs(v - lo), abs(v - hi)) <= AT_BOUND * (hi - lo):
            value = params[p.name]
            out.append(f"{p.name}={value:g}" if isinstance(value, float) else f"{p.name}={value}")
    return out


def outcome(row, objective: str) -> tuple[tuple[float, float] | None, str]:
    """What a trial is told from its row: ((rel_l2, cost), "") where it rendered a valid image the method stands
    by, else (None, why it failed): refused (its declared reason), invalid output, the method's own problems
    with its image, or no error or cost (a cost the run did not count)."""
    import pandas as pd

    from cloudbench import report

    one = pd.DataFrame([row])
    if row.get("status") != "ok":
        return None, f"refused ({row.get('refusal')}): {row.get('refusal_reason')}"
    if report.invalid_rows(one).iloc[0]:
        return None, f"invalid output ({report.INVALID})"
    if report.flawed_rows(one).iloc[0]:
        return None, f"method problems: {row['problems']}"
    values = []
    for column in (ERROR, objective):
        value = pd.to_numeric(row.get(column), errors="coerce")
        if value is None or not math.isfinite(value):
            return None, f"no {column}"
        if column == objective and value <= 0:  # a cost of nothing: a timer or counter that did not run
            return None, f"{column} = {value:g}, not a cost"
        values.append(float(value))
    return (values[0], values[1]), ""


def outcomes(table: pd.DataFrame) -> pd.DataFrame:
    """Per trial row of a search's table (a `study` column; not the winners' re-timings): study, trial, state
    (complete or fail) and failure (why, empty where complete), as the search told them."""
    import pandas as pd

    from cloudbench.ranking import retimes

    rows = table[table["study"].notna() & ~retimes(table)] if "study" in table else table.iloc[:0]
    out = []
    for _, r in rows.iterrows():
        values, why = outcome(r.to_dict(), r["objective"])
        out.append({"study": r["study"], "trial": int(r["trial"]), "state": "complete" if values else "fail",
                    "failure": why})
    return pd.DataFrame(out, columns=["study", "trial", "state", "failure"])


def _sampler(study: Study):
    import optuna

    if study.sampler == "nsga2":
        return optuna.samplers.NSGAIISampler(population_size=study.batch, seed=study.seed)
    # constant liar: the trials of one round, asked before any is told, are kept apart
    return optuna.samplers.TPESampler(seed=study.seed, constant_liar=True,
                                      n_startup_trials=max(study.batch, min(10, study.trials // 3)))


@dataclass
class _Search:
    """A study under way: its Optuna study, the scene content hash of its cells' keys, the values told per
    configuration (a repeat of one is told the same, not rendered again), and a record of every trial."""

    study: Study
    optuna: object
    method_cls: type
    scene_hash: str
    asked: int = 0
    told: dict | None = None
    record: list | None = None


def _start(study: Study) -> _Search:
    import optuna

    from cloudbench.runner import Frames, load_frames

    scene = load_frames(study.scene, list(study.overrides))
    check_transports(study, plugins.get_method(study.method))
    if isinstance(scene, Frames):
        raise ParameterError(f"study {study.name}: scene {study.scene!r} is animated ({len(scene)} frames); a "
                             f"search scores static scenes")
    directions = ["minimize", "minimize"]
    return _Search(study, optuna.create_study(directions=directions, sampler=_sampler(study)),
                   plugins.get_method(study.method), scene.content_hash(), told={}, record=[])


def trial_cell(study: Study, method_cls, params: dict, trial: int, relabel: dict | None = None) -> Cell:
    """The cell of one trial: labelled with its study, trial number, objective, the scene parts its
    configuration needs static (`needs_static`, joined; "" where none), and what a searched configuration may
    do without failing the run (any declared refusal, invalid output, problems: a failed trial, told so).
    `relabel`: labels that replace these (a per-frame twin's study, and the trial it is the twin of)."""
    needs = method_cls.needs_static(method_cls.resolve_params(params))
    labels = {"study": study.name, "trial": trial, "objective": study.objective, "needs_static": ",".join(needs),
              "expected_invalid": True, "expected_problems": True, **(relabel or {})}
    if method_cls.refusals:
        labels["expected_refusal"] = "|".join(method_cls.refusals)
    return Cell.make(study.scene, study.method, params, study.overrides, labels, reference=study.reference)


def twin_cell(study: Study, method_cls, params: dict, trial: int, changing: tuple[str, ...]) -> Cell | None:
    """The trial's configuration with every setting that needs one of the `changing` scene parts fixed
    (`Param.static`) at its default: what the configuration costs where that part changes every frame (a cached
    shadow volume rebuilt each frame is the same image, at the uncached price), or None where it needs none. Its
    row is labelled `twin_of` the trial, in a study of its own (`STUDY [per frame]`), so the search's own trials
    and their outcomes stay as told."""
    twin = dict(params)
    for p in method_cls.params:
        if set(p.static) & set(changing) and params.get(p.name):
            twin.pop(p.name)  # its default: a static-only setting is falsy by default (checked below)
    if twin == params:
        return None
    if set(method_cls.needs_static(method_cls.resolve_params(twin))) & set(changing):
        raise ParameterError(f"method {method_cls.name}: a static-only setting's default still needs "
                             f"{', '.join(changing)} fixed")
    return trial_cell(study, method_cls, twin, trial, {"study": f"{study.name} [per frame]", "twin_of": trial})


# A full run's re-timing: each winner and control 2 times, in separate sweeps (each in a shuffled order): a median
# with half the noise of a search's one timing, at a tenth of a full suite's renders (3 were a sixth, with as many
# controls as winners a third); at most 40 controls, what the drift's median needs, not one per winner
RETIME_REPETITIONS = 2
RETIME_CONTROLS = 40
RETIME_SEED = 0


def winners(table: pd.DataFrame, keys, changing: tuple = ()) -> list[str]:
    """The cell keys, among `keys` (this run's trials and twins), of every configuration a ranking of those rows
    names cheapest to some error target (`ranking.cheapest` by each row's study objective): with a static sun over
    the searched trials, and where the sun is among the `changing` parts with a moving sun over the per-frame
    twins too. In table order."""
    from cloudbench import ranking

    keys = set(keys)
    rows = table[table["cell_key"].isin(keys) & ~ranking.retimes(table)] if "cell_key" in table else table.iloc[:0]
    if ranking.ERROR not in rows:  # every trial refused: nothing won
        return []
    chosen = set()
    for objective, g in rows.groupby("objective", sort=True):
        suns = {"static": g[g["twin_of"].isna()] if "twin_of" in g else g}
        if "sun" in changing:
            suns["moving"] = g
        for sun, t in suns.items():
            if len(t):
                best = ranking.cheapest(t, ranking.TARGETS, objective, sun)
                chosen |= set(best.loc[best["reached"], "cell_key"])
    return [k for k in rows["cell_key"] if k in chosen]


def controls(table: pd.DataFrame, keys, chosen: list[str], cap: int = RETIME_CONTROLS) -> list[str]:
    """As many valid trials of `keys` that are no winner as there are winners, at most `cap` (all there are, if
    fewer), drawn with a fixed seed: re-timed beside the winners, their ratio of second to first timing is
    what the winners' would be without selection (machine drift, load), so the winners' excess over it is the
    winner's curse."""
    import numpy as np

    from cloudbench import ranking

    if not chosen:
        return []
    rows = table[table["cell_key"].isin(set(keys)) & ~ranking.retimes(table)]
    rows = rows[ranking.valid_rows(rows, "frame_ms")] if len(rows) else rows
    pool = sorted(set(rows["cell_key"]) - set(chosen))
    rng = np.random.default_rng(RETIME_SEED)
    size = min(len(chosen), len(pool), cap)
    return [pool[i] for i in sorted(rng.choice(len(pool), size=size, replace=False))]


def retime_cells(rendered: dict, chosen: list[str], control: list[str],
                 repetitions: int = RETIME_REPETITIONS) -> list[Cell]:
    """The winners' and the controls' cells again, `repetitions` times each (repetition 1, 2, ...: cells of
    their own), labelled `retime_of` the original row's cell key and `retime_kind` winner or control. Each
    repetition is one sweep over all of them in its own shuffled order, so no configuration is timed twice in a
    row and winners and controls share the machine's state (the runner keeps this order within each scene and
    method)."""
    import numpy as np

    from cloudbench.ranking import RETIME

    rng = np.random.default_rng(RETIME_SEED)
    jobs = [(k, "winner") for k in chosen] + [(k, "control") for k in control]
    out = []
    for repetition in range(1, repetitions + 1):
        for i in rng.permutation(len(jobs)):
            key, kind = jobs[i]
            cell = rendered[key]
            labels = tuple(sorted({**dict(cell.labels), RETIME: key, "retime_kind": kind}.items()))
            out.append(dataclasses.replace(cell, labels=labels, repetition=repetition))
    return out


def run_studies(studies: list[Study], out: Path, *, executor=executors.LOCAL, warmup: int | None = None,
                frames: int | None = None, progress: bool = True, count: bool = True, changing: tuple = (),
                retime: bool | tuple[int, int] = False, **kw) -> pd.DataFrame:
    """Run every study to its trial budget into `out` (one table, one journal); returns the table, whose
    `attrs["trials"]` is every trial of these studies: study, trial, params (JSON), state (complete, fail or
    repeat: a configuration asked before, told the same values and counted in the budget, with no row of its
    own), failure (why), same_as (the trial whose row a repeat is), its values, and sampler_state (complete or
    fail: what the Optuna study holds). `changing`: scene parts a ranking lets change every frame (the sun): each
    completed trial whose configuration needs one fixed is rendered again without those settings (`twin_cell`),
    after the searches, never told to them. `retime`, (repetitions, most controls) or True for a full run's
    (RETIME_REPETITIONS, RETIME_CONTROLS): then every configuration a ranking names cheapest to a target
    (`winners`) is rendered again, beside other trials as controls (`controls`, `retime_cells`), and the rankings
    cost each winner at the median of its re-timings."""
    import optuna
    import pandas as pd

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    names = [s.name for s in studies]
    if len(set(names)) != len(names):
        raise ParameterError(f"run_studies: study {next(n for n in names if names.count(n) > 1)!r} given twice")
    if not count and any(s.objective == "fetches_per_pixel" for s in studies):
        raise ParameterError("objective fetches_per_pixel needs the counting frame (count=True)")
    searches = [_start(s) for s in studies]
    table = pd.DataFrame()
    rendered: dict = {}  # cell key -> this run's cell of each trial and twin: what a re-timing repeats
    while True:
        round_ = []  # (search, optuna trial, number, params, configuration, cell or None)
        for s in searches:
            for _ in range(min(s.study.batch, s.study.trials - s.asked)):
                trial = s.optuna.ask()
                params = suggest(trial, s.method_cls)
                check_transport(s, params)
                config = tuple(sorted(params.items()))
                fresh = config not in s.told and all(r[4] != config for r in round_ if r[0] is s)
                cell = trial_cell(s.study, s.method_cls, params, trial.number) if fresh else None
                if cell is not None:
                    rendered[cell.key(s.scene_hash)] = cell
                round_.append((s, trial, trial.number, params, config, cell))
                s.asked += 1
        if not round_:
            break
        cells = [r[5] for r in round_ if r[5] is not None]
        if cells:
            table = executors.run_cells(cells, out, executor=executor, warmup=warmup, frames=frames,
                                        progress=progress, count=count, **kw)
        rows = table.set_index("cell_key", drop=False) if "cell_key" in table else None
        for s, trial, number, params, config, cell in round_:
            if cell is not None:
                key = cell.key(s.scene_hash)
                if rows is None or key not in rows.index:
                    raise RuntimeError(f"study {s.study.name}: trial {number}'s row ({key}) is not in the table")
                row = rows.loc[key]
                row = (row.iloc[-1] if isinstance(row, pd.DataFrame) else row).to_dict()
                values, why = outcome(row, s.study.objective)
                s.told[config] = (values, why, number)
                state = "complete" if values else "fail"
            else:
                values, why, first = s.told[config]
                state = "repeat"
            if values is None:
                trial.set_user_attr("failure", why)
                s.optuna.tell(trial, state=optuna.trial.TrialState.FAIL)
            else:
                s.optuna.tell(trial, list(values))
            s.record.append({"study": s.study.name, "method": s.study.method, "scene": s.study.scene,
                             "trial": number, "params": json.dumps(params, sort_keys=True), "state": state,
                             "failure": why, "same_as": number if cell is not None else first,
                             ERROR: values[0] if values else math.nan,
                             "cost": values[1] if values else math.nan, "objective": s.study.objective})
        # told so far, on disk after every round: a run killed later leaves the record of what its journal holds
        write_trials(out, pd.DataFrame([r for s in searches for r in s.record]), partial=True)
    if changing:  # each valid configuration that needs a changing part fixed, again at its per-frame price
        twins = [(s, twin_cell(s.study, s.method_cls, json.loads(r["params"]), r["trial"], changing))
                 for s in searches for r in s.record if r["state"] == "complete"]
        rendered.update({c.key(s.scene_hash): c for s, c in twins if c is not None})
        twins = [c for _, c in twins if c is not None]
        if twins:
            table = executors.run_cells(twins, out, executor=executor, warmup=warmup, frames=frames,
                                        progress=progress, count=count, **kw)
    if retime:  # the winners' costs measured again, with controls, after every search: what the rankings cost them at
        repetitions, cap = (RETIME_REPETITIONS, RETIME_CONTROLS) if retime is True else retime
        chosen = winners(table, rendered, changing)
        again = retime_cells(rendered, chosen, controls(table, rendered, chosen, cap), repetitions)
        if again:
            table = executors.run_cells(again, out, executor=executor, warmup=warmup, frames=frames,
                                        progress=progress, count=count, **kw)
    for s in searches:  # what the sampler holds, beside what the search meant to tell it
        held = {t.number: t.state.name.lower() for t in s.optuna.get_trials(deepcopy=False)}
        for r in s.record:
            r["sampler_state"] = held[r["trial"]]
    table = table.copy()
    table.attrs["trials"] = pd.DataFrame([r for s in searches for r in s.record])
    write_trials(out, table.attrs["trials"])
    return table


def write_trials(out: Path, trials: pd.DataFrame, partial: bool = False) -> None:
    """trials.csv: every trial the searches asked, as they told it (`run_studies`' record: a repeat of a
    configuration has no row of the table but counts toward its study's budget, a failure keeps its reason).
    Studies of other runs into the folder (other selections) keep their records. `partial`: a record still
    growing (after a round), which replaces the file's trials of the same number only, so a replay of a finished
    search killed before it caught up leaves the whole record, not its first rounds."""
    import pandas as pd

    if not len(trials):
        return
    path = Path(out) / "trials.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        kept = pd.read_csv(path)
        if partial:  # the file's trial stays where this record told it the same configuration (a replay's)
            told = dict(zip(zip(trials["study"], trials["trial"]), trials["params"]))
            same = [told.get((s, t)) == p for s, t, p in zip(kept["study"], kept["trial"], kept["params"])]
            stale = [(s, t) in told and not k for s, t, k in zip(kept["study"], kept["trial"], same)]
            on_file = {(s, t) for (s, t), k in zip(zip(kept["study"], kept["trial"]), same) if k}
            trials = trials[[(s, t) not in on_file for s, t in zip(trials["study"], trials["trial"])]]
        else:
            stale = kept["study"].isin(set(trials["study"]))
        trials = pd.concat([kept[~pd.Series(stale, index=kept.index, dtype=bool)], trials], ignore_index=True)
        trials = trials.sort_values(["study", "trial"], kind="stable", ignore_index=True)
    with atomic.open_text(path) as f:
        trials.to_csv(f, index=False)
