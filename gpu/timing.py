"""GPU timings of every GL method, for a machine with only numpy and moderngl (docs/design.md §11).

    python gpu/timing.py pack [--quick]   here, with the full install: the cells of fig4 and error_vs_time
                                          that GL methods render, and their references, into results/gpu/pack/
    python gpu/timing.py run [--quick]    on the GPU machine: render every packed cell with its experiment's
                                          timing protocol (carried in the pack), score it against its packed
                                          reference, and write results/gpu/table.csv and results/gpu/report.md
                                          (--quick: CI-sized cells and protocol, under results/gpu-quick/)

`run` needs neither Mitsuba nor Dr.Jit, pandas nor colour-science: it imports cloudbench from this checkout
(no install needed) and computes the relative L2 error with numpy. The EGL device is the first one EGL
offers, or CLOUDBENCH_EGL_DEVICE=N; the renderer string in every row says what ran. gpu/run.sh sets up a
virtual environment from wheels carried in gpu/wheels/ and runs it.
"""

from __future__ import annotations

import argparse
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
            if cell.supersample != 1:  # `run` renders with method.render alone: it would score a point sample
                raise SystemExit(f"{experiment}: cell {cell.method} {dict(cell.params)} is supersampled "
                                 f"({cell.supersample}), which gpu/timing.py does not do")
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
                          "labels": dict(cell.labels), "scene_hash": key, "reference_noise": refs[key].noise,
                          "protocol": protocol})
    manifest = {"cells": cells, "quick": quick, "commit": provenance.commit(), "date": provenance.now()}
    with atomic.open_text(out / "pack" / "manifest.json") as f:
        json.dump(manifest, f, indent=1)
    print(f"packed {len(cells)} cells and {len(refs)} references into {out / 'pack'}")


TIMINGS = ("warmup_frames", "frames", "frame_ms", "frame_ms_spread", "gpu_ms", "setup_ms", "shadow_volume_ms",
           "floor_frame_ms", "fill_rate_floor_ratio")
COLUMNS = ("experiment", "label", "method", "params", "overrides", "rel_l2", "reference_noise", *TIMINGS,
           "fetches_per_pixel", "texture_fetches", "fragments", "draw_calls", "target_switches", "memory_bytes",
           "renderer", "commit", "pack_commit", "date")


def run(quick: bool, out: Path) -> None:
    import numpy as np

    from cloudbench import plugins, provenance
    from cloudbench.method import render
    from cloudbench.metrics import rel_l2
    from cloudbench.scene import load_scene

    try:
        manifest = json.loads((out / "pack" / "manifest.json").read_text())
    except FileNotFoundError:
        raise SystemExit(f"no pack in {out / 'pack'}: run `python gpu/timing.py pack{' --quick' if quick else ''}` "
                         f"where the references are (the full install), and carry the folder") from None
    started, rows = time.perf_counter(), []
    sessions = {}
    for i, cell in enumerate(manifest["cells"]):
        cls = plugins.get_method(cell["method"])
        if cls.name not in sessions:
            sessions[cls.name] = cls.session()
            sessions[cls.name].__enter__()
        scene = load_scene(cell["scene"], cell["overrides"])
        if scene.content_hash() != cell["scene_hash"]:  # the scene changed since the pack: its reference is not
            raise SystemExit(f"scene {cell['scene']} {cell['overrides']}: not the scene of the packed reference "
                             f"(pack from {manifest['commit']}); pack again")
        ref = np.load(out / "pack" / f"{cell['scene_hash']}.npz")
        p = cell["protocol"]  # the floor only where the method has one (after_frames), as in the runner
        r = render(cls, scene, cell["params"], warmup=p["warmup"], frames=p["frames"], floor_frames=p["floor_frames"],
                   count=p["count"])
        t, s = r.timings, r.stats
        rows.append({"experiment": cell["experiment"], "label": cls.label(cell["params"]), "method": cls.name,
                     "params": json.dumps(cell["params"], sort_keys=True), "overrides": json.dumps(cell["overrides"]),
                     "rel_l2": rel_l2(r.radiance, ref["radiance"]), "reference_noise": cell["reference_noise"],
                     **{k: t.get(k) for k in TIMINGS},
                     **{k: s.get(k) for k in ("fetches_per_pixel", "texture_fetches", "fragments", "draw_calls",
                                              "target_switches", "memory_bytes", "renderer")},
                     "commit": provenance.commit(), "pack_commit": manifest["commit"], "date": provenance.now()})
        print(f"[{i + 1}/{len(manifest['cells'])}] {rows[-1]['label']} {cell['params']}: "
              f"{t['frame_ms']:.2f} ms, rel_l2 {rows[-1]['rel_l2']:.4g}", flush=True)
        _write_table(rows, out)  # after every cell: a run cut short keeps what it measured
    for session in sessions.values():
        session.__exit__(None, None, None)
    elapsed = time.perf_counter() - started
    _report(rows, elapsed, quick, out)
    print(f"wrote {out / 'table.csv'} and {out / 'report.md'} ({len(rows)} rows in {elapsed:.0f} s)")


def _write_table(rows, out):
    from cloudbench import atomic

    with atomic.atomic_path(out / "table.csv") as tmp:
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, COLUMNS)
            writer.writeheader()
            writer.writerows(rows)


def _report(rows, elapsed, quick, out):
    from cloudbench import atomic

    shown = ("experiment", "label", "params", "rel_l2", "frame_ms", "gpu_ms", "fetches_per_pixel", "draw_calls",
             "fill_rate_floor_ratio")

    def cell(v):
        return f"{v:.4g}" if isinstance(v, float) else "" if v is None else str(v)

    protocols = "; ".join(f"{w} warm-up, median of {n}" for w, n in sorted({(r["warmup_frames"], r["frames"])
                                                                           for r in rows}))

    lines = [f"# GPU timings of the GL methods{' (quick)' if quick else ''}", "",
             f"Renderer(s): {'; '.join(sorted({r['renderer'] for r in rows}))}. {len(rows)} cells in "
             f"{elapsed:.0f} s; errors against references packed at commit {rows[0]['pack_commit'] if rows else '?'}, "
             f"frame times wall time after glFinish ({protocols}).", "",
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
