"""`cloudbench` command line: scenes, methods, render, export, run, sweep, check, report. A thin layer over the
Python API (`cloudbench.api`): parse, call, print."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cloudbench import api, atomic, metrics, plugins
from cloudbench.errors import CloudbenchError, ParameterError


def cmd_scenes(args) -> int:
    """Every scene; one that fails to load (or a plug-in scene folder that does) is reported after the others are
    listed (exit 2)."""
    from cloudbench.scene import load_sequence

    failed = list(plugins.scene_folder_errors())
    for name, (path, _) in plugins.scene_files().items():
        try:
            seq = load_sequence(path)
            scene = seq.scene(0)  # an animated file's voxels and needs: its first frame's
        except CloudbenchError as exc:
            failed.append(exc)
            continue
        nx, ny, nz = scene.resolution
        animated = f" ({seq.frames} frames)" if seq.frames > 1 else ""
        print(f"{name:18s} {nx}x{ny}x{nz}  needs: {', '.join(scene.needs):24s} {scene.description}{animated}")
    for exc in failed:
        print(f"cloudbench: error: {exc}", file=sys.stderr)
    return 2 if failed else 0


def cmd_methods(args) -> int:
    """Every method; a plug-in that fails to load is reported after the others are listed (exit 2)."""
    failed = []
    for name, entry in plugins.method_entries().items():
        try:
            cls = plugins.get_method(name)
        except CloudbenchError as exc:
            failed.append(exc)
            continue
        origin = "" if entry.builtin else f" (from {entry.distribution})"
        print(f"{name}: [{cls.kind}] {cls.summary}{origin}")
        for p in cls.params:
            print(f"    {p.describe()}")
        for reason, when in cls.refusals.items():
            print(f"    refuses ({reason}): {when}")
    for exc in failed:
        print(f"cloudbench: error: {exc}", file=sys.stderr)
    return 2 if failed else 0


def cmd_render(args) -> int:
    import statistics

    from cloudbench.scene import load_sequence

    seq = load_sequence(args.scene, args.set)
    params = plugins.get_method(args.method).parse_params(args.param)
    if args.frame is not None or seq.frames == 1:
        scene = seq.scene(args.frame or 0)  # of an animated file it knows its frame (a path tracer's seeds)
        # a frame of an animated scene has a folder of its own, not the sequence's
        name = f"{seq.name}-{args.method}" + (f"-frame_{args.frame:04d}" if seq.frames > 1 else "")
        return _render_one(args, scene, params, Path(args.output or f"results/render/{name}"))
    scenes = [seq.scene(i) for i in range(seq.frames)]  # every frame validated before any work
    out = Path(args.output or f"results/render/{seq.name}-{args.method}")
    atomic.check_replaceable(out, api.render_output)  # before the render, whose results would have nowhere to go
    renders = api.render_sequence(scenes, args.method, warmup=args.warmup, timed_frames=args.timed_frames,
                                  **params)
    api.save_sequence(renders, out)
    later = renders[1:] or renders
    cost, update = (statistics.median(r.timings[k] for r in later) for k in ("frame_cost_ms", "update_ms"))
    cam = scenes[0].camera
    print(f"{args.method} on {seq.name} ({cam.width}x{cam.height}), {len(renders)} frames: setup "
          f"{renders[0].timings['setup_ms']:.0f} ms, frame cost {cost:.1f} ms with its update {update:.1f} ms "
          f"(medians over the frames after the first), memory {max(r.stats['memory_bytes'] for r in renders)} B -> "
          f"{out}/frame_0000 .. frame_{len(renders) - 1:04d}")
    invalid = [i for i, r in enumerate(renders) if r.invalid_output]
    for i in invalid:
        counts = metrics.output_counts(renders[i].radiance, renders[i].transmittance)
        print(f"cloudbench: error: {args.method} on {seq.name}, frame {i}: invalid output, "
              f"{metrics.describe_counts(counts)} (files kept in {out / f'frame_{i:04d}'})", file=sys.stderr)
    flawed = [i for i, r in enumerate(renders) if r.problems]
    for i in flawed:
        for line in renders[i].problems:
            print(f"cloudbench: error: {args.method} on {seq.name}, frame {i}: {line} (files kept in "
                  f"{out / f'frame_{i:04d}'})", file=sys.stderr)
    return 1 if invalid or flawed else 0


def _render_one(args, scene, params, out: Path) -> int:
    atomic.check_replaceable(out, api.render_output)  # before the render, whose results would have nowhere to go
    result = api.render(scene, args.method, warmup=args.warmup, timed_frames=args.timed_frames, **params)
    frame = result.frame
    result.save(out)
    t = result.timings
    print(f"{args.method} on {scene.name} ({scene.camera.width}x{scene.camera.height})"
          + ("" if frame is None else f", frame {frame}") + ": "
          f"setup {t['setup_ms']:.0f} ms, frame {t['frame_ms']:.1f} ms (median of {t['frames']}"
          + (f"; {t['cpu_ms']:.1f} ms of it issuing commands" if t.get("cpu_ms") is not None else "")
          + (f"; device {t['gpu_ms']:.1f} ms" if t.get("gpu_ms") is not None else "") + "), "
          f"memory {result.stats['memory_bytes']} B -> {out}")
    if result.invalid_output:  # the files stay: they are what there is to look at
        counts = metrics.output_counts(result.radiance, result.transmittance)
        print(f"cloudbench: error: {args.method} on {scene.name}: invalid output, {metrics.describe_counts(counts)} "
              f"(files kept in {out})", file=sys.stderr)
    for line in result.problems:  # the image is not what the method claims: the files stay, the exit says so
        print(f"cloudbench: error: {args.method} on {scene.name}: {line} (files kept in {out})", file=sys.stderr)
    return 1 if result.invalid_output or result.problems else 0


def cmd_export(args) -> int:
    from cloudbench.export import export_scene, exported
    from cloudbench.scene import load_sequence

    seq = load_sequence(args.scene, args.set)
    if args.frame is None and seq.frames > 1:
        raise ParameterError(f"export: scene {str(args.scene)!r} is animated ({seq.frames} frames): export one "
                             f"with --frame 0 .. {seq.frames - 1}")
    scene = seq.scene(args.frame or 0)
    name = f"{scene.name}-{args.format}" + (f"-frame_{args.frame:04d}" if seq.frames > 1 else "")
    out = Path(args.output or f"results/export/{name}")
    atomic.check_replaceable(out, exported(out))  # before the export's work (a Mitsuba scene's set-up)
    for path in export_scene(scene, args.format, args.param, out):
        print(f"wrote {path}")
    return 0


def cmd_run(args) -> int:
    from cloudbench.experiment import write_site

    table = api.run(args.experiment, quick=args.quick, out=args.output, executor=_executor(args),
                    methods=args.methods, scenes=args.scenes)
    print(f"wrote {Path(table.attrs['out']) / 'report.md'}")
    if args.output is None and not args.no_site:  # a run into a folder of its own is not the stored result
        print(f"wrote {write_site(args.quick, [args.experiment])}")
    for line in table.attrs["problems"]:
        print(f"{args.experiment}: FAIL {line}")
    return 1 if table.attrs["problems"] else 0


def _executor(args):
    from cloudbench.executor import Executor

    return Executor(args.executor, args.workers, args.scheduler)


def _executor_arguments(parser) -> None:
    parser.add_argument("--executor", choices=("local", "dask"), default="local",
                        help="local: one cell after another here (default); dask: on a Dask cluster")
    parser.add_argument("--workers", type=int, help="dask: start a local cluster of N worker processes")
    parser.add_argument("--scheduler", metavar="ADDRESS", help="dask: use the cluster at this scheduler address")


def cmd_check(args) -> int:
    from cloudbench.check import run_check

    table = run_check(Path(args.thresholds) if args.thresholds else None, only=args.only or None)
    return 0 if (table["result"] == "pass").all() else 1


def cmd_report(args) -> int:
    import pandas as pd

    from cloudbench.experiment import output_dir, write_report

    if args.check_docs or args.write_docs:
        return _docs(args)
    names = args.experiment or plugins.experiment_names()
    wrote = 0
    for name in names:
        exp = plugins.get_experiment(name)  # an unknown name is an error of its own, before looking for its table
        out = output_dir(name, args.quick)
        if not (out / "table.parquet").exists():
            if args.experiment:
                raise CloudbenchError(f"experiment {name!r}: no stored table at {out / 'table.parquet'}")
            continue
        if not args.html:  # the site shows the stored reports as they are (a report may need references)
            print(f"wrote {write_report(exp, name, pd.read_parquet(out / 'table.parquet'), out, args.quick)}")
        wrote += 1
    if not wrote:
        raise CloudbenchError("no stored experiment tables under results/ to report on")
    if args.html:
        from cloudbench.experiment import write_site

        print(f"wrote {write_site(args.quick, args.experiment or None)}")
    return 0


def _docs(args) -> int:
    """The documentation's figures against the committed tables (cloudbench/docfigures.py)."""
    from cloudbench import docfigures
    from cloudbench.experiment import doc_blocks

    blocks = doc_blocks()
    if args.write_docs:
        for doc in docfigures.write(blocks=blocks):
            print(f"wrote {doc}")
    problems = docfigures.check(blocks=blocks)
    for problem in problems:
        print(f"cloudbench: report: {problem}", file=sys.stderr)
    if not problems:
        print(f"the figures of {', '.join(docfigures.DOCS)} agree with the committed tables")
    return 1 if problems else 0


def cmd_sweep(args) -> int:
    from cloudbench.report import ok_rows, row_problems

    table = api.sweep(args.scene, args.method, args.param, args.set, args.output, args.reference, _executor(args))
    print(f"wrote {Path(table.attrs['out']) / 'report.md'}")
    if not len(ok_rows(table)):  # refusals are the user's to read; none ok fails
        print("cloudbench: sweep: no cell rendered (every one refused)", file=sys.stderr)
        return 1
    problems = row_problems(table)  # a sweep's cells expect none: every such row is kept, and fails the sweep
    for line in problems:
        print(f"cloudbench: sweep: FAIL {line}", file=sys.stderr)
    return 1 if problems else 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cloudbench", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("scenes", help="list the scenes and what each needs").set_defaults(func=cmd_scenes)
    sub.add_parser("methods", help="list the methods and their parameters").set_defaults(func=cmd_methods)
    r = sub.add_parser("render", help="render one scene with one method (an animated one: every frame, as a "
                       "sequence, into OUTPUT/frame_NNNN)")
    r.add_argument("scene", help="scene name in scenes/ or path to a .toml file")
    r.add_argument("-m", "--method", required=True)
    r.add_argument("-p", "--param", action="append", default=[], metavar="NAME=VALUE", help="method parameter")
    r.add_argument("-s", "--set", action="append", default=[], metavar="KEY=VALUE",
                   help="scene override by dotted key, TOML value, quoted where it has brackets: "
                        "-s \"camera.resolution=[96,96]\"")
    r.add_argument("-o", "--output", help="output folder (default results/render/SCENE-METHOD)")
    r.add_argument("--warmup", type=int, help="warm-up frames (default: the method's)")
    # --frames, its first name, beside --frame K: kept so that scripts written for it still run
    r.add_argument("--timed-frames", "--frames", type=int, dest="timed_frames", metavar="N",
                   help="timed frames, after the warm-up (default: the method's)")
    r.add_argument("--frame", type=int, metavar="K", help="an animated scene: render its frame K alone, the "
                   "image its sequence renders for it, a path tracer's seeds too (default: every frame)")
    r.set_defaults(func=cmd_render)
    ex = sub.add_parser("export", help="write a scene (after overrides) as OpenVDB (vdb) or as a renderer's own "
                        "scene (mitsuba), to open without cloudbench")
    ex.add_argument("scene", help="scene name in scenes/ or path to a .toml file")
    ex.add_argument("--format", required=True, metavar="FORMAT",
                    help="vdb: density.vdb + scene.toml; mitsuba: scene.xml + density.vol for stock mitsuba")
    ex.add_argument("-p", "--param", action="append", default=[], metavar="NAME=VALUE",
                    help="the exporting method's parameters (mitsuba: spp, seed, scattering, ...)")
    ex.add_argument("-s", "--set", action="append", default=[], metavar="KEY=VALUE", help="scene override")
    ex.add_argument("-o", "--output", help="output folder (default results/export/SCENE-FORMAT)")
    ex.add_argument("--frame", type=int, metavar="K", help="an animated scene: the frame to export (required)")
    ex.set_defaults(func=cmd_export)
    run = sub.add_parser("run", help=f"run an experiment: {', '.join(plugins.experiment_names())}")
    run.add_argument("experiment")
    run.add_argument("--quick", action="store_true", help="CI-sized version")
    run.add_argument("-o", "--output", help="results folder (default results/EXPERIMENT)")
    run.add_argument("-m", "--method", action="append", default=[], dest="methods", metavar="NAME",
                     help="an experiment that searches (suite): run these methods, built-in or plug-in, instead of "
                          "its own (repeatable)")
    run.add_argument("--scene", action="append", default=[], dest="scenes", metavar="PATH",
                     help="an experiment that searches (suite): add this scene, a name or a scene file, beside its "
                          "own (repeatable)")
    run.add_argument("--no-site", action="store_true",
                     help="leave the results site as it is (`report --html` rebuilds it: CI builds it once, after "
                          "every experiment has run)")
    _executor_arguments(run)
    run.set_defaults(func=cmd_run)
    sw = sub.add_parser("sweep", help="sweep any declared parameters of one method on one scene")
    sw.add_argument("scene")
    sw.add_argument("-m", "--method", required=True)
    sw.add_argument("-p", "--param", action="append", default=[], metavar="NAME=V1,V2,...",
                    help="values to sweep (the grid is their product)")
    sw.add_argument("-s", "--set", action="append", default=[], metavar="KEY=VALUE", help="scene override")
    sw.add_argument("-o", "--output", help="results folder (default results/sweep/SCENE-METHOD)")
    sw.add_argument("--reference", default=plugins.DEFAULT_REFERENCE,
                    help="what errors are measured against")
    _executor_arguments(sw)
    sw.set_defaults(func=cmd_sweep)
    ck = sub.add_parser("check", help="CI accuracy thresholds: exit non-zero on any breach")
    ck.add_argument("--thresholds", help="thresholds file (default experiments/thresholds.toml)")
    ck.add_argument("--only", nargs="+", metavar="CASE", help="run only these cases (names in the thresholds file)")
    ck.set_defaults(func=cmd_check)
    rp = sub.add_parser("report", help="rebuild experiment reports from their stored tables")
    rp.add_argument("experiment", nargs="*")
    rp.add_argument("--quick", action="store_true", help="the quick runs' reports")
    rp.add_argument("--html", action="store_true", help="build the static results site from the stored tables and "
                    "reports instead, results/site/ (results/site-quick/ with --quick): open its index.html")
    rp.add_argument("--check-docs", action="store_true", help="check the figures in README.md and docs/design.md "
                    "against the committed tables (exit 1 naming each that differs); run in the repository root")
    rp.add_argument("--write-docs", action="store_true", help="rewrite the docs' generated blocks from the committed "
                    "tables, then check")
    rp.set_defaults(func=cmd_report)
    return parser


def main(argv=None) -> int:
    try:  # the parser lists the experiments: a clash between plug-ins is an error there too
        args = build_parser().parse_args(argv)
        return args.func(args)
    except CloudbenchError as exc:
        print(f"cloudbench: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cloudbench: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
