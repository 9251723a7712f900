"""The main job: the default scene (`cumulus`, the paper's figure 4) rendered by every registered method
with its default parameters, each compared with the `reference` quadrature.

Writes results/fig4/<method>/{radiance,transmittance}.exr, preview.png, render.json, a table
(table.csv) and report.md. `--quick` renders at 128x128 for CI.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from cloudbench.cli import render_to_dir
from cloudbench.metrics import rel_l2, rmse

SCENE = "cumulus"


def main(quick: bool = False, output: str | None = None) -> int:
    from methods import method_names
    from scenes import load_scene

    out = Path(output or ("results/fig4-quick" if quick else "results/fig4"))
    overrides = ["camera.resolution=[128,128]"] if quick else []
    scene = load_scene(SCENE, overrides)
    order = ["reference"] + [m for m in method_names() if m != "reference"]
    records = {}
    for name in order:
        params = {"estimate_noise": True} if name == "mitsuba" else {}
        records[name] = render_to_dir(scene, name, params, out / name)
        print(f"  {name:12s} frame {records[name]['timings']['frame_ms']:9.1f} ms")
    ref = records["reference"]["_result"]
    rows = []
    for name, rec in records.items():
        res = rec["_result"]
        rows.append({"scene": SCENE, "method": name, "rel_l2": rel_l2(res.radiance, ref.radiance),
                     "rmse": rmse(res.radiance, ref.radiance),
                     "transmittance_mae": float(abs(res.transmittance - ref.transmittance).mean()),
                     "reference_noise": rec["stats"].get("noise_rel_l2", 0.0),
                     "frame_ms": rec["timings"]["frame_ms"], "setup_ms": rec["timings"]["setup_ms"],
                     "memory_bytes": rec["stats"]["memory_bytes"], "renderer": rec["stats"].get("renderer", ""),
                     "commit": rec["commit"]})
    table = pd.DataFrame(rows)
    tmp = out / ".table.csv.tmp"
    table.to_csv(tmp, index=False)
    tmp.replace(out / "table.csv")
    lines = [f"# fig4: `{SCENE}` at {scene.camera.width}x{scene.camera.height}", "",
             "Every registered method with its default parameters; errors against the `reference` "
             "quadrature (linear radiance). `reference_noise` is Mitsuba's own noise floor (two seeds).", "",
             table.to_markdown(index=False, floatfmt=".4g"), "",
             " ".join(f"![{n}]({n}/preview.png)" for n in records), ""]
    (out / "report.md").write_text("\n".join(lines))
    print(table.to_string(index=False))
    print(f"wrote {out}/report.md")
    return 0
