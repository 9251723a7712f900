"""`cloudbench export`: a scene, after its generator and overrides, written in a standard format, so that
what a table measured can be opened without cloudbench (docs/design.md §13).

`vdb` is the scene's own: its density as an OpenVDB grid placed by the grid's transform, and a scene.toml
that loads back to the same scene. Every other format belongs to a method that is a renderer of its own
(`Method.export_format`, e.g. `mitsuba`): the method writes the scene as its renderer reads it, with the
method's parameters (-p), so the renderer's stock command line renders the method's image.
"""

from __future__ import annotations

import json
from pathlib import Path

from cloudbench import atomic, plugins, provenance
from cloudbench.errors import ParameterError, Refused

SCENE_FORMAT = "vdb"


def formats() -> dict[str, str]:
    """Format name -> what it writes."""
    out = {SCENE_FORMAT: "the density as an OpenVDB grid (density.vdb) and scene.toml, which loads it"}
    for name in plugins.method_names():
        cls = plugins.get_method(name)
        if cls.export_format:
            out[cls.export_format] = f"the scene as method {name} renders it, for its own renderer"
    return out


def _exporting_method(fmt: str):
    for name in plugins.method_names():
        cls = plugins.get_method(name)
        if cls.export_format == fmt:
            return cls
    raise ParameterError(f"export --format {fmt!r}: not a format ({', '.join(formats())})")


def export_scene(scene, fmt: str, param_items, out: str | Path) -> list[Path]:
    """Write `scene` in format `fmt` into folder `out`, all files or none; returns the paths written."""
    out = Path(out)
    if fmt == SCENE_FORMAT:
        if param_items:
            raise ParameterError(f"export --format {fmt}: takes no method parameters, got {list(param_items)}")
        cls, params = None, {}
    else:
        cls = _exporting_method(fmt)
        params = cls.resolve_params(cls.parse_params(param_items))
    method = None
    if cls is not None:
        method = cls(scene, **params)
        refusal = method.refuse()  # a scene the method will not render is not "the method's image" either
        if refusal is not None:
            raise Refused(cls.name, refusal.reason, refusal.message)
    names: list[str] = []

    def build(tmp: Path) -> None:
        with atomic.AtomicDir(tmp) as target:
            names.extend(_export_vdb(scene, target) if method is None else method.export(target))
            record = {"format": fmt, "files": names, "method": cls.name if cls else None, "params": params,
                      "stats": method.extra_stats() if method else {},  # e.g. the renderer and variant used
                      "scene": {"name": scene.name, "content_hash": scene.content_hash(), **scene.source},
                      "commit": provenance.commit(), "versions": provenance.versions(), "date": provenance.now()}
            target.path("export.json").write_text(json.dumps(record, indent=2, default=str) + "\n")

    # replaced whole, as a render's folder is: an earlier export's files in another format never stay beside these
    out = atomic.replace_dir(build, out, exported(out))
    return [out / n for n in [*names, "export.json"]]


def exported(folder: str | Path):
    """What an export made in `folder`, for `atomic.replace_dir`: the files its export.json lists, and that file.
    A format's file names are its method's, so the record is the only way to tell them from the user's: a folder
    without one holds nothing an export made."""
    try:
        files = json.loads((Path(folder) / "export.json").read_text())["files"]
        made = {str(f) for f in files} | {"export.json"}
    except (OSError, ValueError, KeyError, TypeError):
        made = set()
    return made.__contains__


def _export_vdb(scene, target) -> list[str]:
    import tomli_w

    from cloudbench.scene import scene_to_doc
    from cloudbench.scene.vdb import write_vdb

    write_vdb(target.path("density.vdb"), scene.density, scene.box_min, scene.box_max, grid="density",
              metadata={"cloudbench_scene": scene.name, "cloudbench_content_hash": scene.content_hash()})
    # No box: the grid's transform places it, as it does for any tool that opens density.vdb.
    doc = scene_to_doc(scene, {"file": "density.vdb", "grid": "density"})
    doc["description"] = f"{scene.description} (exported from scene {scene.name} by cloudbench)"
    target.path("scene.toml").write_text(tomli_w.dumps(doc))
    return ["scene.toml", "density.vdb"]
