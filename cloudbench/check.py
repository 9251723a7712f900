"""`cloudbench check`: CI accuracy thresholds. Each case renders at CI size, is scored against its cached
quadrature reference, and must keep its metric at or below the stated maximum."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pandas as pd

from cloudbench.errors import CloudbenchError
from cloudbench.provenance import ROOT

THRESHOLDS = ROOT / "experiments" / "thresholds.toml"
_KEYS = {"name", "scene", "overrides", "method", "params", "metric", "max"}
METRICS = ("rel_l2", "rmse", "delta_e_mean", "delta_e_p95", "flip", "transmittance_mae", "nan_count",
           "negative_count")


def load_thresholds(path: Path = THRESHOLDS) -> list[dict]:
    try:
        doc = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise CloudbenchError(f"thresholds file {str(path)!r}: {exc}") from None
    cases = doc.get("check", [])
    if set(doc) - {"check"} or not cases:
        raise CloudbenchError(f"thresholds file {str(path)!r}: expected [[check]] tables only")
    from methods import get_method

    for i, case in enumerate(cases):
        where = f"thresholds file {str(path)!r}, check {i + 1} ({case.get('name', '?')})"
        unknown = set(case) - _KEYS
        missing = {"name", "scene", "method", "metric", "max"} - set(case)
        if unknown or missing:
            raise CloudbenchError(f"{where}: unknown keys {sorted(unknown)}, missing keys {sorted(missing)}")
        if case["metric"] not in METRICS:
            raise CloudbenchError(f"{where}: metric = {case['metric']!r}: must be one of {', '.join(METRICS)}")
        get_method(case["method"]).resolve_params(case.get("params", {}))  # names and ranges checked now
    return cases


def run_check(path: Path = THRESHOLDS, verbose: bool = True) -> pd.DataFrame:
    from cloudbench.runner import Cell, evaluate
    from methods import gl

    rows = []
    with gl.sharing():
        for case in load_thresholds(path):
            cell = Cell.make(case["scene"], case["method"], case.get("params", {}), case.get("overrides", ()))
            row, _, _ = evaluate(cell, warmup=0, frames=1)
            value = row.get(case["metric"], math.nan)
            ok = row["status"] == "ok" and value is not None and math.isfinite(value) and value <= case["max"]
            rows.append({"check": case["name"], "method": case["method"], "metric": case["metric"], "value": value,
                         "max": case["max"], "margin": case["max"] / value if value else math.inf,
                         "result": "pass" if ok else "BREACH"})
    table = pd.DataFrame(rows)
    if verbose:
        print(table.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
        bad = int((table["result"] != "pass").sum())
        print(f"check: {len(table) - bad} within thresholds, {bad} breached")
    return table
