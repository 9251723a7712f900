"""GPU timings of every GL method, for a machine with only numpy and moderngl (docs/design.md §11).

    python gpu/timing.py pack [--quick]   here, with the full install: the cells of fig4 and error_vs_time
                                          that GL methods render, and their references, into results/gpu/pack/
    python gpu/timing.py run [--quick]    on the GPU machine: render every packed cell with its experiment's
                                          timing protocol (carried in the pack), score it against its packed
                                          reference, and write results/gpu/table.csv and results/gpu/report.md
                                          (--quick: CI-sized cells and protocol, under results/gpu-quick/)

`run` needs neither Mitsuba nor Dr.Jit, pandas nor colour-science: it imports cloudbench from this checkout
(no install needed), renders each cell as the runner does (`runner.render_cell`: the measuring protocol,
supersampling and its box filter), writes the runner's timing, cost and provenance columns, and computes the
relative L2 error with numpy. The EGL device is the first one EGL offers, or CLOUDBENCH_EGL_DEVICE=N; the renderer
string in every row says what ran. gpu/run.sh sets up a virtual environment from wheels carried in gpu/wheels/ and
runs it.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import importlib.util
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _folder(quick: bool) -> Path:
    """results/gpu (committed where a GPU ran it), results/gpu-quick for the CI-sized check (not committed)."""
    return ROOT / "results" / ("gpu-quick" if quick else "gpu")


EXPERIMENTS = ("fig4", "error_vs_time")
GL_KINDS = ("slice", "march")


def _import_checkout():
    """cloudbench from this checkout, whatever is installed: the plug-in folders become
    cloudbench.methods / scenes / experiments as an install would map them (pyproject's package-dir)."""
    sys.path.insert(0, str(ROOT))
    import cloudbench

    if Path(cloudbench.__file__).resolve().parent != ROOT / "cloudbench":
        raise SystemExit(f"cloudbench imports from {cloudbench.__file__}, not from this checkout {ROOT}")
    for name in ("methods", "scenes", "experiments"):
        full = f"cloudbench.{name}"
        spec = importlib.util.spec_from_file_location(full, ROOT / name / "__init__.py",
                                                      submodule_search_locations=[str(ROOT / name)])
        module = importlib.util.module_from_spec(spec)
        sys.modules[full] = module
        spec.loader.exec_module(module)
        setattr(cloudbench, name, module)


def pack(quick: bool, out: Path) -> None:
    """The GL cells of the experiments and one reference per scene, from the reference cache."""
    import numpy as np

    from cloudbench import atomic, plugins, provenance
    from cloudbench.refcache import reference_for
    from cloudbench.scene import load_scene

    cells, refs = [], {}
    for experiment in EXPERIMENTS:
        exp = plugins.get_experiment(experiment)
        # the experiment's own protocol, as `cloudbench run` applies it (cloudbench/experiment.py): the GPU
        # machine renders with it, and cannot import the experiments (they need pandas)
        warmup, frames = exp.timing["quick" if quick else "full"]
        protocol = {"warmup": warmup, "frames": frames, "floor_frames": exp.floor_frames, "count": exp.cost}
        for cell in exp.cells(quick):
            if plugins.get_method(cell.method).kind not in GL_KINDS:
                continue
            scene = load_scene(cell.scene, list(cell.overrides))
            key = scene.content_hash()
            if key not in refs:
                ref = reference_for(scene, *cell.reference[:1], dict(cell.reference[1]))
                refs[key] = ref
                with atomic.atomic_path(out / "pack" / f"{key}.npz") as tmp:
                    with open(tmp, "wb") as f:
                        np.savez_compressed(f, radiance=ref.radiance, transmittance=ref.transmittance)
            cells.append({"experiment": experiment, "scene": cell.scene, "method": cell.method,
                          "params": dict(cell.params), "overrides": list(cell.overrides),
                          "labels": dict(cell.labels), "repetition": cell.repetition, "supersample": cell.supersample,
                          "scene_hash": key, "reference_noise": refs[key].noise, "protocol": protocol})
    manifest = {"cells": cells, "quick": quick, "commit": provenance.commit(), "date": provenance.now()}
    with atomic.open_text(out / "pack" / "manifest.json") as f:
        json.dump(manifest, f, indent=1)
    print(f"packed {len(cells)} cells and {len(refs)} references into {out / 'pack'}")


def _cell(packed: dict):
    """The runner's cell of a packed one (its reference is the packed image, so it keeps the default)."""
    from cloudbench.runner import Cell

    return Cell.make(packed["scene"], packed["method"], packed["params"], packed["overrides"], packed["labels"],
                     packed.get("repetition", 0), supersample=packed.get("supersample", 1))


def run(quick: bool, out: Path) -> None:
    import numpy as np

    from cloudbench import plugins, runner
    from cloudbench.metrics import rel_l2
    from cloudbench.scene import load_scene

    try:
        manifest = json.loads((out / "pack" / "manifest.json").read_text())
    except FileNotFoundError:
        raise SystemExit(f"no pack in {out / 'pack'}: run `python gpu/timing.py pack{' --quick' if quick else ''}` "
                         f"where the references are (the full install), and carry the folder") from None
    started, rows, entered = time.perf_counter(), [], set()
    # the GL methods' sessions only: runner.sessions would enter the references' too (Dr.Jit), which are packed
    with contextlib.ExitStack() as sessions:
        for i, packed in enumerate(manifest["cells"]):
            cell = _cell(packed)
            if cell.method not in entered:
                sessions.enter_context(plugins.get_method(cell.method).session())
                entered.add(cell.method)
            scene = load_scene(cell.scene, list(cell.overrides))
            if scene.content_hash() != packed["scene_hash"]:  # the scene changed since the pack: so did its reference
                raise SystemExit(f"scene {cell.scene} {list(cell.overrides)}: not the scene of the packed reference "
                                 f"(pack from {manifest['commit']}); pack again")
            ref = np.load(out / "pack" / f"{packed['scene_hash']}.npz")
            p = packed["protocol"]  # the experiment's, as `cloudbench run` renders the cell
            r = runner.render_cell(cell, scene, warmup=p["warmup"], frames=p["frames"],
                                   floor_frames=p["floor_frames"], count=p["count"])
            rows.append({"experiment": packed["experiment"], "label": plugins.get_method(cell.method).label(r.params),
                         "method": cell.method, "params": json.dumps(packed["params"], sort_keys=True),
                         "overrides": json.dumps(list(cell.overrides)), "supersample": cell.supersample,
                         "rel_l2": rel_l2(r.radiance, ref["radiance"]), "reference_noise": packed["reference_noise"],
                         "warmup_frames": r.timings["warmup_frames"],
                         **runner.timing_columns(r.timings, r.stats.get("columns", ())),
                         **{k: r.stats.get(k) for k in (*runner.COST_STATS, "memory_bytes", "renderer")},
                         **runner.provenance_columns(), "pack_commit": manifest["commit"]})
            print(f"[{i + 1}/{len(manifest['cells'])}] {rows[-1]['label']} {packed['params']}: "
                  f"{r.timings['frame_ms']:.2f} ms, rel_l2 {rows[-1]['rel_l2']:.4g}", flush=True)
            _write_table(rows, out)  # after every cell: a run cut short keeps what it measured
    elapsed = time.perf_counter() - started
    _report(rows, elapsed, quick, out)
    print(f"wrote {out / 'table.csv'} and {out / 'report.md'} ({len(rows)} rows in {elapsed:.0f} s)")


def _write_table(rows, out):
    from cloudbench import atomic

    with atomic.atomic_path(out / "table.csv") as tmp:
        with open(tmp, "w", newline="") as f:
            # the protocol's columns in every row, a method's own (a cache's build time) in its rows only
            writer = csv.DictWriter(f, list(dict.fromkeys(k for row in rows for k in row)), restval="")
            writer.writeheader()
            writer.writerows(rows)


def _report(rows, elapsed, quick, out):
    from cloudbench import atomic

    shown = ("experiment", "label", "params", "rel_l2", "frame_ms", "cpu_ms", "gpu_ms", "fetches_per_pixel",
             "draw_calls", "fill_rate_floor_ratio")

    def cell(v):
        return f"{v:.4g}" if isinstance(v, float) else "" if v is None else str(v)

    protocols = "; ".join(f"{w} warm-up, median of {n}" for w, n in sorted({(r["warmup_frames"], r["frames"])
                                                                           for r in rows}))

    lines = [f"# GPU timings of the GL methods{' (quick)' if quick else ''}", "",
             f"Renderer(s): {'; '.join(sorted({r['renderer'] for r in rows}))}. {len(rows)} cells in "
             f"{elapsed:.0f} s; errors against references packed at commit {rows[0]['pack_commit'] if rows else '?'}, "
             f"frame times wall time after glFinish ({protocols}); cpu_ms the part spent issuing commands. "
             f"GL timer queries (gpu_ms): {'; '.join(sorted({str(r.get('gpu_timer')) for r in rows}))}.", "",
             "| " + " | ".join(shown) + " |", "|" + "---|" * len(shown)]
    lines += ["| " + " | ".join(cell(r[k]) for k in shown) + " |" for r in rows]
    with atomic.open_text(out / "report.md") as f:
        f.write("\n".join(lines) + "\n")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=("pack", "run"))
    parser.add_argument("--quick", action="store_true", help="the CI-sized cells (a check of the script, not timings)")
    parser.add_argument("--folder", type=Path, help="instead of results/gpu (results/gpu-quick with --quick)")
    args = parser.parse_args(argv)
    _import_checkout()
    (pack if args.what == "pack" else run)(args.quick, args.folder or _folder(args.quick))
    return 0


if __name__ == "__main__":
    sys.exit(main())
