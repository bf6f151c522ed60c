"""A batch's inputs are the user's objects only (no bpy, no Blender; real files, real links, a
real lock): the batch's own folder, folders holding a batch or a scan and folders reached again
through a link are left out, each skip said once; a file reached by two paths is one object;
a batch holds its folder's lock, a dry run does not.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
import time

import pytest

from auto3r.core.batch.inputs import MANIFEST, BatchInputError, assign_names, expand_inputs, open_manifest
from auto3r.core.folderlock import LOCK_NAME, FolderBusy, FolderLock


def _files(root: Path, *paths: str) -> None:
    for p in paths:
        (root / p).parent.mkdir(parents=True, exist_ok=True)
        (root / p).write_bytes(b"x")


def _expand(specs, out=None):
    skipped = []
    items = expand_inputs([str(s) for s in specs], out, on_skip=lambda folder, why: skipped.append((str(folder), why)))
    return [it.key for it in items], skipped


def test_a_link_loop_lists_each_object_once(tmp_path):
    props = tmp_path / "props"
    _files(tmp_path, "props/a.obj", "props/sub/b.glb", "shared/c.stl")
    (props / "again").symlink_to(props)                    # a loop back to the top
    (props / "sub" / "up").symlink_to("..")                # and one from below (relative)
    (props / "ext").symlink_to(tmp_path / "shared")        # a folder outside: followed once
    (props / "ext2").symlink_to(tmp_path / "shared")
    (props / "a_too.obj").symlink_to("a.obj")              # one file by two names: one object
    t0 = time.monotonic()
    keys, skipped = _expand([props])
    assert keys == [str(props / "a.obj"), str(props / "ext" / "c.stl"), str(props / "sub" / "b.glb")]
    assert assign_names(expand_inputs([str(props)]), {}) == dict(zip(keys, ["a", "c", "b"]))
    assert [(Path(f).relative_to(props).as_posix(), why.split(",")[0]) for f, why in skipped] == [
        ("again", f"the same folder as {props}"), ("ext2", f"the same folder as {props / 'ext'}"),
        ("sub/up", f"the same folder as {props}")]
    # a recursive pattern searches the same way (glob itself would follow both loops 40 deep)
    keys2, _ = _expand([props / "**" / "*.*"])
    assert sorted(keys2) == sorted(keys)
    # the folder twice, and through its loop: still each object once, named by the first path
    keys3, _ = _expand([props, props / "again" / "sub", props / "again" / "a.obj"])
    assert keys3 == keys
    assert time.monotonic() - t0 < 5


def test_folders_holding_a_scan_or_a_batch_are_skipped(tmp_path):
    _files(tmp_path, "props/chair.obj", "props/old_scan/asset.ply", "props/old_batch/objects/chair/asset.ply",
           "props/old_batch/x/lamp.glb", "props/deep/lamp.glb")
    props = tmp_path / "props"
    (props / "old_scan" / "metrics.json").write_text("{}")
    (props / "old_batch" / MANIFEST).write_text("{}")
    keys, skipped = _expand([props])
    assert keys == [str(props / "chair.obj"), str(props / "deep" / "lamp.glb")]
    assert skipped == [(str(props / "old_batch"), "holds a batch"), (str(props / "old_scan"), "holds a scan")]
    skipped = []          # a pattern whose only match lies in a scan folder matches nothing
    with pytest.raises(BatchInputError, match="no mesh files match"):
        expand_inputs([str(props / "*" / "*.ply")], on_skip=lambda folder, why: skipped.append((folder, why)))
    assert skipped == [(props / "old_scan", "holds a scan")]
    keys, skipped = _expand([props / "chair.obj", props / "old_scan"])      # named: still a scan folder
    assert keys == [str(props / "chair.obj")] and skipped == [(str(props / "old_scan"), "holds a scan")]
    # a file named on its own is an input wherever it is
    assert _expand([props / "old_scan" / "asset.ply"])[0] == [str(props / "old_scan" / "asset.ply")]


@pytest.mark.parametrize("how", ["absolute", "relative", "link"])
def test_the_batch_s_own_folder_is_not_an_input(tmp_path, monkeypatch, how):
    """``auto3r batch props --out props/out``, given as a relative path or through a link."""
    _files(tmp_path, "props/chair.obj", "props/out/objects/chair/asset.ply", "props/out/objects/chair/log.txt")
    (tmp_path / "props" / "out" / MANIFEST).unlink(missing_ok=True)   # no manifest: the rule is the folder itself
    (tmp_path / "outlink").symlink_to(tmp_path / "props" / "out")
    monkeypatch.chdir(tmp_path)
    out = {"absolute": tmp_path / "props" / "out", "relative": "props/out", "link": "outlink"}[how]
    keys, skipped = _expand(["props", "props/**/*.*"], out=out)
    assert keys == [str(tmp_path / "props" / "chair.obj")]
    assert skipped == [("props/out", "this batch's output")]        # said once for both inputs


def test_a_batch_holds_its_folder_and_a_dry_run_does_not(tmp_path, capsys):
    from auto3r.core.batch.driver import BatchOptions, run_batch
    from auto3r.core.scan.config import ScanConfig
    _files(tmp_path, "props/chair.obj")
    out = tmp_path / "out"
    said = []
    with FolderLock(out, "auto3r batch"):            # another batch runs there (the lock is per open file)
        assert (out / LOCK_NAME).exists()
        with pytest.raises(FolderBusy, match=rf"{out} is in use by auto3r batch \(pid {os.getpid()} on "):
            run_batch([str(tmp_path / "props")], out, ScanConfig(), BatchOptions(), say=said.append)
        assert [p.name for p in out.iterdir()] == [LOCK_NAME]          # refused: nothing written
        # a dry run writes nothing: it neither locks nor refuses
        assert run_batch([str(tmp_path / "props")], out, ScanConfig(), BatchOptions(dry_run=True), say=said.append) == 0
        assert capsys.readouterr().out.split()[:2] == ["chair", "scan"]
        # the lock file made before the manifest is not "a folder that holds no batch"
        m = open_manifest(out, {"views": 3}, expand_inputs([str(tmp_path / "props")]))
        assert m["objects"] == {str(tmp_path / "props" / "chair.obj"): "chair"}
    assert json.loads((out / MANIFEST).read_text())["objects"] == m["objects"]
    assert not (out / LOCK_NAME).exists()
