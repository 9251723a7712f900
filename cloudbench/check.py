"""`cloudbench check`: CI accuracy thresholds. Each case renders at CI size, is scored against its cached
reference (the quadrature, or the case's `reference = {method, params}`), and must keep its metric at or
below the stated maximum."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pandas as pd

from cloudbench import plugins
from cloudbench.errors import CloudbenchError

_KEYS = {"name", "scene", "overrides", "method", "params", "metric", "max", "reference", "at_frame"}
METRICS = ("rel_l2", "rmse", "delta_e_mean", "delta_e_p95", "flip", "transmittance_mae", "nan_count",
           "negative_count")
# an animated scene's (docs/design.md §16): the sequence's, where a per-frame metric gates its worst frame
SEQUENCE_METRICS = ("largest_jump", "temporal_error")


def load_thresholds(path: Path | None = None) -> list[dict]:
    path = path or plugins.thresholds_file()
    try:
        doc = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise CloudbenchError(f"thresholds file {str(path)!r}: {exc}") from None
    cases = doc.get("check", [])
    if set(doc) - {"check"} or not cases:
        raise CloudbenchError(f"thresholds file {str(path)!r}: expected [[check]] tables only")
    for i, case in enumerate(cases):
        where = f"thresholds file {str(path)!r}, check {i + 1} ({case.get('name', '?')})"
        unknown = set(case) - _KEYS
        missing = {"name", "scene", "method", "metric", "max"} - set(case)
        if unknown or missing:
            raise CloudbenchError(f"{where}: unknown keys {sorted(unknown)}, missing keys {sorted(missing)}")
        if case["metric"] not in METRICS + SEQUENCE_METRICS:
            raise CloudbenchError(f"{where}: metric = {case['metric']!r}: must be one of "
                                  f"{', '.join(METRICS + SEQUENCE_METRICS)}")
        if "at_frame" in case and (case["metric"] != "largest_jump" or type(case["at_frame"]) is not int
                                   or case["at_frame"] < 1):
            raise CloudbenchError(f"{where}: at_frame = {case['at_frame']!r}: the frame (1 or more) where a "
                                  f"largest_jump gate's largest jump must be; metric is {case['metric']!r}")
        plugins.get_method(case["method"]).resolve_params(case.get("params", {}))  # names and ranges checked now
        ref = case.get("reference", {"method": plugins.DEFAULT_REFERENCE})
        if not isinstance(ref, dict) or set(ref) - {"method", "params"} or "method" not in ref:
            raise CloudbenchError(f"{where}: reference = {ref!r}: expected {{method = NAME, params = {{...}}}}")
        plugins.get_method(ref["method"]).resolve_params(ref.get("params", {}))
    return cases


def _reference(case: dict):
    ref = case.get("reference")
    return None if ref is None else (ref["method"], dict(ref.get("params", {})))


def run_check(path: Path | None = None, verbose: bool = True, only: list[str] | None = None) -> pd.DataFrame:
    """Every case (or those named in `only`) rendered and scored; `result` is pass, BREACH, REFUSED (a gate
    case is meant to render, so a refusal fails it too) or PROBLEM (within its threshold, but the method says its
    image is not what it claims: `Method.problems`, e.g. a solve stopped on its budget). A missing back end is an
    error, not a row. Each row has its reference's own noise estimate, against which a Mitsuba-referenced case's
    margin is set, and a sequence's row the frame of its largest jump (`at_frame`): a case that states
    `at_frame` gates the jump there, so a largest jump at another frame breaches it whatever its size (a popping
    gate whose largest jump is elsewhere measures something else)."""
    from cloudbench.runner import Cell, Frames, evaluate, evaluate_sequence, load_frames, sessions

    cases = load_thresholds(path)
    if only is not None:  # a planted fault needs only the cases it is meant to breach
        unknown = set(only) - {c["name"] for c in cases}
        if unknown:
            raise CloudbenchError(f"check: no case named {', '.join(sorted(unknown))}")
        cases = [c for c in cases if c["name"] in only]
    cells = [Cell.make(c["scene"], c["method"], c.get("params", {}), c.get("overrides", ()),
                       reference=_reference(c)) for c in cases]
    rows = []
    with sessions(cells):
        for case, cell in zip(cases, cells):
            # no counting frame: the gate reports no cost columns, and it cost about three frames per case
            scene = load_frames(cell.scene, cell.overrides)
            frame = None
            if isinstance(scene, Frames):  # every frame's row; a per-frame metric gates the worst frame
                frame_rows, _ = evaluate_sequence(cell, scene, cell.key(scene.content_hash()), warmup=0, frames=1)
                row = frame_rows[0]
                values = [r.get(case["metric"], math.nan) for r in frame_rows]
                value = math.nan if any(v is None or not math.isfinite(v) for v in values) else max(values)
                frame = row.get("largest_jump_frame")
            elif case["metric"] in SEQUENCE_METRICS:
                raise CloudbenchError(f"check {case['name']}: metric {case['metric']} needs an animated scene "
                                      f"([animation] with more than one frame); {cell.scene!r} is static")
            else:
                row, _, _ = evaluate(cell, scene, warmup=0, frames=1, count=False)
                value = row.get(case["metric"], math.nan)
            ok = row["status"] == "ok" and value is not None and math.isfinite(value) and value <= case["max"]
            ok = ok and case.get("at_frame", frame) == frame
            # what the method says is wrong with its image (an unconverged solve) fails the case whatever its error
            problem = row.get("problems") if isinstance(row.get("problems"), str) else ""
            result = ("PROBLEM" if problem else "pass") if ok else "REFUSED" if row["status"] == "refused" else \
                "BREACH"
            rows.append({"check": case["name"], "method": case["method"], "metric": case["metric"], "value": value,
                         "max": case["max"], "at_frame": frame,
                         "expected_frame": case.get("at_frame"), "margin": case["max"] / value if value else math.inf,
                         "reference_noise": row.get("reference_noise"), "result": result, "problems": problem})
    table = pd.DataFrame(rows)
    if verbose:
        print(table.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
        refused = int((table["result"] == "REFUSED").sum())
        bad = int((table["result"] == "BREACH").sum())
        problem = int((table["result"] == "PROBLEM").sum())
        for _, r in table[table["result"] == "PROBLEM"].iterrows():
            print(f"check {r['check']}: {r['problems']}")
        print(f"check: {len(table) - bad - refused - problem} within thresholds, {bad} breached, {refused} refused, "
              f"{problem} with a problem the method reported")
    return table
