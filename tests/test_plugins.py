"""Plug-ins from other distributions (cloudbench.plugins): entry points merged with the built-in registries,
a clash or a broken plug-in one error naming the distribution, and examples/plugin-method's method through the
same interface checks as the built-in ones.

A distribution is faked the way an installed one looks to importlib.metadata: a `NAME-0.1.dist-info` folder with
METADATA and entry_points.txt on sys.path. The commands run in a subprocess with that folder on PYTHONPATH, so
the registries are built from scratch and nothing leaks into the other tests."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from cloudbench import plugins
from cloudbench.errors import Refused

from .test_architecture import check_interface, check_no_sun

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "plugin-method"
EMISSION = "cloudbench.methods/emission = cloudbench_emission:EmissionAbsorption"


def fake_distribution(site: Path, name: str, *entries: str, files: dict | None = None) -> Path:
    """`entries`: "group/name = value"; `files`: relative path -> text, written beside the dist-info."""
    info = site / f"{name.replace('-', '_')}-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    groups: dict[str, list[str]] = {}
    for entry in entries:
        group, line = entry.split("/", 1)
        groups.setdefault(group, []).append(line)
    (info / "entry_points.txt").write_text("".join(f"[{g}]\n" + "".join(f"{x}\n" for x in lines) + "\n"
                                                   for g, lines in groups.items()))
    for rel, text in (files or {}).items():
        (site / rel).parent.mkdir(parents=True, exist_ok=True)
        (site / rel).write_text(textwrap.dedent(text))
    return site


def cloudbench(site: Path, *args: str, code: str | None = None, cwd: Path | None = None):
    """`cloudbench ARGS` (or `python -c CODE`) with the fake distributions of `site` installed."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(EXAMPLE), os.environ.get("PYTHONPATH", "")])}
    argv = [sys.executable, "-c", code] if code else [sys.executable, "-c",
                                                      "import sys; from cloudbench.cli import main; sys.exit(main())",
                                                      *args]
    return subprocess.run(argv, capture_output=True, text=True, env=env, cwd=cwd, timeout=300)


def test_the_example_package_is_listed_and_renders_through_the_cli_and_the_api(tmp_path):
    site = fake_distribution(tmp_path / "site", "cloudbench-emission", EMISSION)
    listed = cloudbench(site, "methods")
    assert listed.returncode == 0, listed.stderr
    assert "emission: [march]" in listed.stdout and "(from cloudbench-emission)" in listed.stdout
    assert "svs: [slice]" in listed.stdout  # the built-in ones are still there
    out = tmp_path / "render"
    done = cloudbench(site, "render", "cumulus", "-m", "emission", "-p", "steps=64", "-s", "camera.resolution=[16,16]",
                      "-o", str(out))
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.iterdir()) == ["preview.png", "radiance.exr", "render.json", "transmittance.exr"]
    # through the API: no shadow, so never darker than the ray marcher's single scattering, with the same view
    # transmittance (both march the same chord at the same steps: 1e-3 is float32 over 64 products)
    api = cloudbench(site, code=textwrap.dedent("""
        import numpy as np, cloudbench as cb
        s = cb.load_scene("cumulus", ["camera.resolution=[16,16]"])
        e, r = cb.render(s, "emission", steps=64), cb.render(s, "raymarch", steps=64)
        assert e.radiance.shape == (16, 16, 3)
        assert np.abs(e.transmittance - r.transmittance).max() < 1e-3
        assert (e.radiance >= r.radiance - 1e-6).all() and e.radiance.mean() > 1.2 * r.radiance.mean()
        print("ok", cb.methods()["emission"].distribution)
        """))
    assert api.returncode == 0 and "ok cloudbench-emission" in api.stdout, api.stderr


def test_the_example_method_meets_the_interface(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLE))
    from cloudbench_emission import EmissionAbsorption

    check_interface(EmissionAbsorption)
    check_no_sun(EmissionAbsorption)


def readme_method() -> type:
    """The plain `Method` subclass README.md's "Adding a method" shows, executed as it is written there."""
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme[readme.index("## Adding a method"):readme.index("### As your own package")]
    code = section[section.index("```python\n") + len("```python\n"):]
    namespace: dict = {}
    exec(compile(code[:code.index("```")], "README.md (Adding a method)", "exec"), namespace)
    return namespace["Unshadowed"]


def test_the_readme_method_runs_through_the_protocol_and_reads_the_scene_by_the_files_names(monkeypatch):
    """Not a GL method: a plain numpy Method, checked as every registered one is, through cloudbench render (a
    plug-in registered for the test) and against the quadrature's transmittance, which on the homogeneous box it
    gets exactly (a constant density, sampled at any point, is the density); its radiance lacks the shadow only,
    so it lies above the quadrature's everywhere the cloud is."""
    import numpy as np

    from cloudbench.method import render
    from cloudbench.refcache import reference_for
    from cloudbench.scene import load_scene

    cls = readme_method()
    check_interface(cls)
    check_no_sun(cls)
    scene = load_scene("homogeneous_box", ["camera.resolution=[16,12]"])
    r = render(cls, scene, {"steps": 32})
    ref = reference_for(scene, "reference", {"error_estimate": False})
    assert r.radiance.shape == (12, 16, 3) and r.stats["renderer"].startswith("numpy")
    assert np.abs(r.transmittance - ref.transmittance).max() < 1e-4
    cloud = ref.transmittance < 0.9
    assert cloud.any() and (r.radiance[cloud] > ref.radiance[cloud]).all()
    dark = load_scene("homogeneous_box", ["camera.resolution=[4,4]", "medium.albedo=0.0"])
    with pytest.raises(Refused, match="medium.albedo = 0"):
        render(cls, dark, {})


def test_a_name_clash_is_one_error_naming_both_distributions(tmp_path):
    site = fake_distribution(tmp_path / "site", "other-renderers", "cloudbench.methods/svs = other_renderers:SVS",
                             files={"other_renderers.py": "SVS = None\n"})
    done = cloudbench(site, "methods")
    assert done.returncode == 2
    (line,) = done.stderr.strip().splitlines()
    assert "method 'svs'" in line and "'cloudbench'" in line and "'other-renderers'" in line, line


def test_a_plugin_that_fails_to_import_breaks_only_itself(tmp_path):
    site = fake_distribution(tmp_path / "site", "broken-plugin", "cloudbench.methods/broken = no_such_module:Broken",
                             EMISSION)
    done = cloudbench(site, "methods")
    assert done.returncode == 2  # listed the others, then the one error
    assert "svs: [slice]" in done.stdout and "emission: [march]" in done.stdout
    (line,) = done.stderr.strip().splitlines()
    assert "method 'broken'" in line and "'broken-plugin'" in line and "no_such_module" in line, line
    render = cloudbench(site, "render", "cumulus", "-m", "broken", "-o", str(tmp_path / "r"))
    assert render.returncode == 2 and "'broken-plugin'" in render.stderr and not (tmp_path / "r").exists()


def test_an_entry_point_that_is_not_a_method_class_is_refused_by_name(tmp_path):
    site = fake_distribution(tmp_path / "site", "wrong-plugin", "cloudbench.methods/wrong = wrong_plugin:render",
                             files={"wrong_plugin.py": "def render(scene):\n    return None\n"})
    done = cloudbench(site, "methods")
    assert done.returncode == 2 and "method 'wrong'" in done.stderr
    assert "subclass of cloudbench.method.Method" in done.stderr


def test_scene_folders_generators_and_experiments_from_a_plugin(tmp_path):
    box = (Path(plugins.scene_dir()) / "homogeneous_box.toml").read_text()
    generated = box.replace('generator = "homogeneous"', 'generator = "plugin_sphere"').replace(
        "resolution = [4, 4, 4]", "resolution = [8, 8, 8]").replace("density = 1.0\n", "")
    assert generated.count("plugin_sphere") == 1 and "[8, 8, 8]" in generated
    site = fake_distribution(
        tmp_path / "site", "cloud-pack",
        "cloudbench.scenes/cloud_pack = cloud_pack",
        "cloudbench.scenes/plugin_sphere = cloud_pack.gen:SPHERE",
        "cloudbench.experiments/pack_check = cloud_pack.exp:EXPERIMENT",
        files={"cloud_pack/__init__.py": "", "cloud_pack/pack_box.toml": box, "cloud_pack/pack_sphere.toml": generated,
               "cloud_pack/gen.py": """
                   import numpy as np
                   from cloudbench.scene import Generator

                   def sphere(resolution, seed):
                       axes = [(np.arange(n) + 0.5) / n * 2 - 1 for n in resolution]
                       x, y, z = np.meshgrid(*axes, indexing="ij")
                       return (x * x + y * y + z * z < 0.8).astype(np.float32)

                   SPHERE = Generator("plugin_sphere", sphere, "a ball")
                   """,
               "cloud_pack/exp.py": """
                   '''A plug-in experiment: one cell.'''
                   from cloudbench.experiment import Experiment
                   from cloudbench.runner import Cell

                   EXPERIMENT = Experiment(title="one svs render of the plug-in's box",
                                           cells=lambda quick: [Cell.make("pack_box", "svs", {"slices": 8},
                                                                          ["camera.resolution=[8,8]"])],
                                           report=lambda table, out, quick: ["one row"])
                   """})
    listed = cloudbench(site, "scenes")
    assert listed.returncode == 0, listed.stderr
    assert "pack_box" in listed.stdout and "pack_sphere" in listed.stdout and "cumulus" in listed.stdout
    code = textwrap.dedent("""
        import cloudbench as cb
        s = cb.load_scene("pack_sphere")
        assert s.resolution == (8, 8, 8) and 0 < s.density.mean() < 1, s.density.mean()
        info = cb.experiments()["pack_check"]
        assert info.distribution == "cloud-pack" and info.description == "A plug-in experiment: one cell."
        print("ok", cb.scenes()["pack_box"].distribution)
        """)
    done = cloudbench(site, code=code)
    assert done.returncode == 0 and "ok cloud-pack" in done.stdout, done.stderr
    ran = cloudbench(site, "run", "pack_check", "-o", str(tmp_path / "run"), cwd=tmp_path)
    assert ran.returncode == 0, ran.stderr
    assert (tmp_path / "run" / "table.parquet").exists()


def test_a_scene_name_two_folders_share_is_an_error(tmp_path):
    box = (Path(plugins.scene_dir()) / "homogeneous_box.toml").read_text()
    site = fake_distribution(tmp_path / "site", "copycat", "cloudbench.scenes/copycat = copycat",
                             files={"copycat/__init__.py": "", "copycat/cumulus.toml": box})
    done = cloudbench(site, "scenes")
    assert done.returncode == 2
    assert "scene 'cumulus'" in done.stderr and "'cloudbench'" in done.stderr and "'copycat'" in done.stderr


def test_the_built_in_experiments_leave_plugin_methods_out(tmp_path):
    """A plug-in changes no committed result: the experiments compare the built-in methods only."""
    site = fake_distribution(tmp_path / "site", "cloudbench-emission", EMISSION)
    code = ("from cloudbench.experiments import common; from cloudbench import plugins; "
            "print(common.realtime_methods(), 'emission' in plugins.method_names())")
    done = cloudbench(site, code=code)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split("]")[0].count("emission") == 0 and done.stdout.strip().endswith("True")


def test_an_experiment_name_clash_is_one_error_even_before_the_command_runs(tmp_path):
    """The parser lists the experiments, so a clash there must still be the one-line error, exit 2."""
    site = fake_distribution(tmp_path / "site", "copy-fig4", "cloudbench.experiments/fig4 = copy_fig4:EXPERIMENT",
                             files={"copy_fig4.py": "EXPERIMENT = None\n"})
    done = cloudbench(site, "methods")
    assert done.returncode == 2, done.stderr
    (line,) = done.stderr.strip().splitlines()
    assert "experiment 'fig4'" in line and "'copy-fig4'" in line and "'cloudbench'" in line, line


def test_a_broken_scene_folder_or_generator_takes_only_its_own_scenes(tmp_path):
    box = (Path(plugins.scene_dir()) / "homogeneous_box.toml").read_text()
    uses = box.replace('generator = "homogeneous"', 'generator = "broken_gen"').replace("density = 1.0\n", "")
    site = fake_distribution(tmp_path / "site", "half-broken",
                             "cloudbench.scenes/gone_folder = no_such_package",
                             "cloudbench.scenes/broken_gen = no_such_package.gen:GEN",
                             "cloudbench.scenes/good_folder = good_folder",
                             files={"good_folder/__init__.py": "", "good_folder/uses_broken.toml": uses})
    listed = cloudbench(site, "scenes")
    assert listed.returncode == 2  # the others listed, then the folder's one error
    assert "cumulus" in listed.stdout and "homogeneous_box" in listed.stdout
    folder, scene = listed.stderr.strip().splitlines()
    assert "scene folder 'gone_folder'" in folder and "'half-broken'" in folder, folder
    assert "volume generator 'broken_gen'" in scene, scene
    code = textwrap.dedent("""
        import cloudbench as cb
        from cloudbench.errors import CloudbenchError
        assert cb.load_scene("cumulus").name == "cumulus"          # built-in scenes, generated ones too
        try:
            cb.load_scene("uses_broken")
        except CloudbenchError as exc:
            print("refused:", exc)
        try:
            cb.load_scene("in_the_gone_folder")
        except CloudbenchError as exc:
            print("unknown:", exc)
        """)
    done = cloudbench(site, code=code)
    assert done.returncode == 0, done.stderr
    assert "refused: volume generator 'broken_gen'" in done.stdout
    assert "unknown: scene folder 'gone_folder'" in done.stdout  # the name may be in the folder that failed


def test_two_plugins_with_one_generator_name_is_an_error_naming_both(tmp_path):
    gen = "from cloudbench.scene import Generator\nGEN = Generator('twin', lambda r, s: None, 'x')\n"
    site = fake_distribution(tmp_path / "site", "first-pack", "cloudbench.scenes/twin = first_pack:GEN",
                             files={"first_pack.py": gen, "second_pack.py": gen})
    fake_distribution(site, "second-pack", "cloudbench.scenes/twin = second_pack:GEN")
    done = cloudbench(site, "scenes")
    assert done.returncode == 2
    assert "volume generator 'twin'" in done.stderr and "'first-pack'" in done.stderr and "'second-pack'" in done.stderr


def test_the_callable_modules_pickle_and_patch_as_modules():
    import pickle
    from unittest import mock

    import cloudpickle

    import cloudbench as cb

    assert pickle.loads(pickle.dumps(cb.sweep)) is cb.sweep and pickle.loads(pickle.dumps(cb)) is cb
    restored = cloudpickle.loads(cloudpickle.dumps(lambda: sorted(cb.methods())[:1]))
    assert restored() == ["behrens_ratering"]
    with mock.patch("cloudbench.sweep") as patched:
        assert cb.sweep is patched
    assert callable(cb.sweep) and cb.sweep.run_sweep.__module__ == "cloudbench.sweep"
