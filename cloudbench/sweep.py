"""`cloudbench sweep`: any method, any declared parameters, as a grid over the shared runner."""

from __future__ import annotations

import itertools
from pathlib import Path

from cloudbench import plugins
from cloudbench.errors import ParameterError


def parse_grid(method_cls, items) -> dict:
    """['slices=16,64', 'ratio=1/4,1/2'] -> {'slices': [16, 64], 'ratio': [0.25, 0.5]}, each value validated;
    an item may also be a (name, [values]) pair of Python values (the API's)."""
    grid = {}
    for item in items:
        if not isinstance(item, str):
            name, values = item
            p = method_cls.param(name)
            grid[p.name] = [p.validate(v) for v in values]
            if not grid[p.name]:
                raise ParameterError(f"sweep parameter {p.name}: no values given")
            continue
        p, values = method_cls.split_assignment(item, "NAME=V1,V2,...")
        grid[p.name] = [p.parse(v) for v in values.split(",") if v.strip()]
        if not grid[p.name]:
            raise ParameterError(f"sweep parameter {p.name}: no values given")
    return grid


def run_sweep(scene: str, method: str, params, overrides, output=None, reference: str = plugins.DEFAULT_REFERENCE,
              executor=None) -> Path:
    import pandas as pd

    from cloudbench import atomic, report
    from cloudbench.executor import LOCAL, run_cells
    from cloudbench.runner import Cell
    from cloudbench.scene import load_scene

    cls = plugins.get_method(method)
    grid = parse_grid(cls, params)
    loaded = load_scene(scene, list(overrides))  # validate the scene before any work
    out = Path(output) if output else Path("results") / "sweep" / f"{loaded.name}-{method}"
    names = list(grid)
    ref = (reference, dict(plugins.get_method(reference).reference_params))
    combos = [dict(zip(names, combo)) for combo in itertools.product(*grid.values())]
    for combo in combos:  # every point of the grid, before any work (a parameter its mode does not read fails here)
        cls.resolve_params(combo)
    cells = [Cell.make(scene, method, combo, tuple(overrides), reference=ref) for combo in combos] if grid else [
        Cell.make(scene, method, {}, tuple(overrides), reference=ref)]
    table = run_cells(cells, out, executor=executor or LOCAL)
    t = report.ok_rows(table)
    cols = [f"param_{n}" for n in names] + ["rel_l2", "rmse", "psnr", "delta_e_mean", "flip", "frame_ms",
                                            "frame_ms_spread", "memory_bytes", "invalid_output"]
    t = t.assign(variant=t.apply(lambda r: ", ".join(f"{n}={r[f'param_{n}']}" for n in names[1:]) or method,
                                 axis=1)) if len(t) else t
    lines = [f"# sweep: {method} on {loaded.name}", "",
             f"Grid: {', '.join(f'{n} = {v}' for n, v in grid.items()) or 'defaults'}; errors against `{reference}`.",
             ""]
    if len(t):
        lines += [report.error_vs_time_plot(t, out / "error_vs_time.png", f"{method} on {loaded.name}"), "",
                  report.markdown(pd.DataFrame(t[[c for c in cols if c in t]])), ""]
    else:
        lines += [f"No row was rendered: all {len(table)} rows are refused.", ""]
    lines += report.refusal_summary(table) + report.footer(table)
    with atomic.open_text(out / "report.md") as f:
        f.write("\n".join(lines))
    return out
