"""An output folder is replaced whole (`atomic.replace_dir`), so a render, a sequence or an export may replace only
what such a write makes there: anything else (a .git, notes, a frame folder holding a file of the user's) is
refused before any work, with one line naming the folder and the entry, and nothing is deleted. "." and ".."
are resolved first, and the working directory (or a folder holding it) is never replaced."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cloudbench import api
from cloudbench.cli import main

RENDER = ["render", "homogeneous_box", "-m", "svs", "-p", "slices=16", "-s", "camera.resolution=[8,8]",
          "--warmup", "0", "--frames", "1"]
FILES = ["preview.png", "radiance.exr", "render.json", "transmittance.exr"]


@pytest.fixture
def no_work(monkeypatch):
    """A render that would start records it: a refusal must come before any work."""
    calls = []
    monkeypatch.setattr(api, "render", lambda *a, **k: calls.append(a) or pytest.fail("rendered before refusing"))
    monkeypatch.setattr(api, "render_sequence", lambda *a, **k: calls.append(a) or pytest.fail("rendered"))
    return calls


def _tree(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _refused(capsys, folder: str, entry: str) -> None:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert f"output folder {folder!r}" in err and f"holds {entry!r}" in err, err


def test_a_render_into_a_folder_holding_git_and_notes_is_refused_before_any_work(tmp_path, capsys, no_work):
    out = tmp_path / "out"
    (out / ".git").mkdir(parents=True)
    (out / ".git" / "HEAD").write_text("x")
    (out / ".notes").write_text("keep")
    before = _tree(out)
    assert main([*RENDER, "-o", str(out)]) == 2
    _refused(capsys, str(out), ".git")
    assert _tree(out) == before and not no_work
    (out / ".git" / "HEAD").unlink()
    (out / ".git").rmdir()
    assert main([*RENDER, "-o", str(out)]) == 2
    _refused(capsys, str(out), ".notes")
    assert (out / ".notes").read_text() == "keep"


@pytest.mark.parametrize("entry, make", [("frame_0000", "file"), ("render.json", "folder"),
                                         ("frame_0001/radiance.exr", "folder")])
def test_an_entry_of_the_other_kind_than_a_render_makes_is_the_users(tmp_path, capsys, no_work, entry, make):
    """A render makes frame folders and files: a file the user named like a frame folder, or a folder named like a
    render's file, is not one (seen deleted when the check read names alone)."""
    out = tmp_path / "out"
    path = out / entry
    path.parent.mkdir(parents=True)
    if make == "file":
        path.write_text("keep")
    else:
        path.mkdir()
        (path / "inside").write_text("keep")
    before = _tree(out)
    assert main([*RENDER, "-o", str(out)]) == 2
    _refused(capsys, str(out), entry)
    assert _tree(out) == before and not no_work


def test_a_frame_folder_holding_a_file_of_the_users_is_the_users(tmp_path, capsys, no_work):
    out = tmp_path / "out"
    (out / "frame_0000").mkdir(parents=True)
    (out / "frame_0000" / "radiance.exr").write_bytes(b"old")
    (out / "frame_0000" / "mine.txt").write_text("keep")
    assert main([*RENDER, "-o", str(out)]) == 2
    _refused(capsys, str(out), "frame_0000/mine.txt")
    assert (out / "frame_0000" / "mine.txt").exists()


def test_a_link_in_the_folder_is_refused_not_followed(tmp_path, capsys, no_work):
    out, elsewhere = tmp_path / "out", tmp_path / "elsewhere"
    out.mkdir()
    elsewhere.mkdir()
    (elsewhere / "radiance.exr").write_text("keep")
    (out / "frame_0000").symlink_to(elsewhere)
    assert main([*RENDER, "-o", str(out)]) == 2
    _refused(capsys, str(out), "frame_0000")
    assert (elsewhere / "radiance.exr").read_text() == "keep"


@pytest.mark.parametrize("given", [".", "..", "{cwd}/.", "{cwd}/", "{cwd}/sub/.."])
def test_dot_and_the_working_directory_are_resolved_and_never_replaced(tmp_path, capsys, monkeypatch, no_work,
                                                                       given):
    """"." names the working directory: replacing it by rename would leave the shell in a deleted folder, so it
    (or a folder holding it) is refused, empty or not; "." holding a file of the user's keeps it."""
    cwd = tmp_path / "cwd"
    (cwd / "sub").mkdir(parents=True)
    monkeypatch.chdir(cwd)
    (cwd / "notes.txt").write_text("keep")
    before = _tree(tmp_path)
    assert main([*RENDER, "-o", given.format(cwd=cwd)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "is the working directory or holds it" in err, err
    assert _tree(tmp_path) == before and not no_work


def test_an_empty_working_directory_is_not_replaced_either(tmp_path, capsys, monkeypatch, no_work):
    monkeypatch.chdir(tmp_path)
    assert main([*RENDER, "-o", "."]) == 2
    assert "is the working directory" in capsys.readouterr().err and tmp_path.is_dir()


def test_a_render_replaces_its_own_files_and_an_interrupted_writes_temporaries(tmp_path, capsys):
    """What a render makes, and the hidden temporaries of those names that a killed write leaves, are the
    render's to replace; a trailing slash names the same folder."""
    out = tmp_path / "out"
    (out / "frame_0003").mkdir(parents=True)  # a longer sequence's frame: gone after a static render
    (out / "frame_0003" / "radiance.exr").write_bytes(b"old")
    (out / "radiance.exr").write_bytes(b"old")
    (out / ".radiance.exr.4242.tmp.exr").write_bytes(b"torn")
    (out / "frame_0003" / ".render.json.17.tmp.json").write_bytes(b"torn")
    (out / ".transmittance.exr.4242-4250.tmp.exr").write_bytes(b"torn")  # a write's, naming its thread
    assert main([*RENDER, "-o", f"{out}/"]) == 0
    assert sorted(p.name for p in out.iterdir()) == FILES
    assert json.loads((out / "render.json").read_text())["method"] == "svs"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no temporary beside it


def test_a_temporary_of_a_name_a_render_does_not_make_is_foreign(tmp_path, capsys, no_work):
    out = tmp_path / "out"
    out.mkdir()
    (out / ".notes.txt.12.tmp.txt").write_text("keep")
    assert main([*RENDER, "-o", str(out)]) == 2
    _refused(capsys, str(out), ".notes.txt.12.tmp.txt")


def test_save_sequence_and_save_refuse_a_folder_holding_anything_else(tmp_path):
    import cloudbench as cb

    scene = cb.load_scene("homogeneous_box", ["camera.resolution=[8,8]"])
    r = cb.render(scene, "svs", slices=16, warmup=0, timed_frames=1)
    out = tmp_path / "seq"
    (out / ".git").mkdir(parents=True)
    with pytest.raises(cb.CloudbenchError, match=r"holds '\.git'"):
        cb.save_sequence([r, r], out)
    with pytest.raises(cb.CloudbenchError, match=r"holds '\.git'"):
        r.save(out)
    assert [p.name for p in out.iterdir()] == [".git"]
    (out / ".git").rmdir()
    cb.save_sequence([r, r], out)
    assert sorted(p.name for p in out.iterdir()) == ["frame_0000", "frame_0001"]


def test_an_export_replaces_an_earlier_export_whole_and_refuses_anything_else(tmp_path, capsys):
    """An export's folder holds what its export.json lists; a scene.toml of the user's (no export.json naming it)
    is refused, not overwritten."""
    out = tmp_path / "x"
    args = ["export", "homogeneous_box", "--format", "vdb", "-s", "camera.resolution=[8,8]", "-o", str(out)]
    assert main(args) == 0
    assert sorted(p.name for p in out.iterdir()) == ["density.vdb", "export.json", "scene.toml"]
    (out / "stale.vdb").write_text("the user's")
    assert main(args) == 2
    _refused(capsys, str(out), "stale.vdb")
    assert (out / "stale.vdb").exists()
    (out / "stale.vdb").unlink()
    assert main(args) == 0
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "scene.toml").write_text("the user's scene")
    assert main([*args[:-1], str(mine)]) == 2
    _refused(capsys, str(mine), "scene.toml")
    assert (mine / "scene.toml").read_text() == "the user's scene"
