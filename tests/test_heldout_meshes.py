"""The heldout2 object set (bench/heldout_meshes.py) without the network: the group and its
names, the one-line errors for objects not built, unknown objects and failed downloads, and the
.deb / OFF readers on small files made here."""
from __future__ import annotations

import hashlib
import io
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"
sys.path.insert(0, str(BENCH))
import heldout_meshes as H  # noqa: E402  (stdlib only at import)


@pytest.fixture(scope="module")
def common(bench_common):
    return bench_common


def _one_line(exc) -> str:
    msg = str(exc.value.code)
    assert "\n" not in msg and msg
    return msg


def test_group_expands_to_the_built_objects(common):
    assert common.expand_objects("heldout2") == list(H.OBJECTS) == list(common.HELDOUT2_OBJECTS)
    assert common.expand_objects("suzanne,heldout2")[:2] == ["suzanne", "armadillo"]
    assert not set(common.HELDOUT2_OBJECTS) & (set(common.HOLDOUT_OBJECTS) | set(common.PYBULLET_OBJECTS)
                                               | {"suzanne"})
    for spec in H.OBJECTS.values():
        assert spec["package"] in H.PACKAGES and spec["up"] in ("y", "z")


def test_resolve_names_the_command_when_missing(common, tmp_path, monkeypatch):
    monkeypatch.setattr(common, "HELDOUT2_DIR", tmp_path)
    with pytest.raises(SystemExit) as e:
        common.resolve_object("camel")
    msg = _one_line(e)
    assert "heldout2 object 'camel' is not built" in msg and "bench/heldout_meshes.py --out" in msg
    (tmp_path / "camel.blend").write_bytes(b"x")
    assert common.resolve_object("camel") == str(tmp_path / "camel.blend")
    assert common.object_tag(common.resolve_object("camel")) == "camel"


def test_unknown_object_is_one_line(common):
    with pytest.raises(SystemExit) as e:
        common.resolve_object("no-such-object")
    assert "unknown object 'no-such-object'" in _one_line(e)
    with pytest.raises(SystemExit) as e:
        H.main(["--out", "unused", "--names", "camel,teapot"])
    assert "unknown heldout2 object 'teapot'" in _one_line(e)


def test_failed_download_is_one_line(tmp_path, monkeypatch):
    def fail(cmd, **kw):
        return subprocess.CompletedProcess(cmd, 100, "", "Reading package lists...\nE: Unable to locate package x\n")
    monkeypatch.setattr(H.subprocess, "run", fail)
    with pytest.raises(SystemExit) as e:
        H.download("libcgal-demo", tmp_path)
    msg = _one_line(e)
    assert msg.startswith("libcgal-demo 5.5.1-2: download failed (E: Unable to locate package x)")
    assert "apt-get update" in msg


def test_cached_download_with_the_pinned_hash_is_used(tmp_path, monkeypatch):
    data = b"a pinned archive"
    monkeypatch.setitem(H.PACKAGES, "fake", dict(kind="pypi", version="1", file="fake-1.whl",
                                                 sha256=hashlib.sha256(data).hexdigest(), pip_platform=()))
    (tmp_path / "fake-1.whl").write_bytes(data)
    monkeypatch.setattr(H.subprocess, "run", lambda *a, **k: pytest.fail("downloaded again"))
    assert H.download("fake", tmp_path) == (tmp_path / "fake-1.whl").resolve()


def _tar(files: dict, mode: str) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as t:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            t.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def _deb(data_tar: bytes) -> bytes:
    out = b"!<arch>\n"
    for name, body in (("debian-binary", b"2.0\n"), ("control.tar.xz", _tar({}, "w:xz")), ("data.tar.xz", data_tar)):
        out += f"{name:<16}{0:<12}{0:<6}{0:<6}{100644:<8}{len(body):<10}`\n".encode() + body + b"\n" * (len(body) & 1)
    return out


def test_extract_reads_a_deb_and_its_inner_tar(tmp_path, monkeypatch):
    off = b"OFF\n4 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n"
    inner = _tar({"data/meshes/tet.off": off}, "w:gz")
    deb = tmp_path / "fake.deb"
    deb.write_bytes(_deb(_tar({"./usr/share/doc/x/data.tar.gz": inner}, "w:xz")))
    monkeypatch.setitem(H.OBJECTS, "tet", dict(package="libcgal-demo", inner="usr/share/doc/x/data.tar.gz",
                                               files=("data/meshes/tet.off",), up="y"))
    src = H.extract("tet", deb, tmp_path / "src")
    assert src.read_bytes() == off
    verts, faces = H.read_off(src)
    assert verts.shape == (4, 3) and faces[0] == [0, 2, 1] and len(faces) == 4
    monkeypatch.setitem(H.OBJECTS, "gone", dict(package="libcgal-demo", inner="usr/share/doc/x/data.tar.gz",
                                                files=("data/meshes/gone.off",), up="y"))
    with pytest.raises(SystemExit) as e:
        H.extract("gone", deb, tmp_path / "src")
    assert "has no data/meshes/gone.off" in _one_line(e)
    (tmp_path / "bad.deb").write_bytes(b"not an archive")
    with pytest.raises(SystemExit) as e:
        H.extract("tet", tmp_path / "bad.deb", tmp_path / "src")
    assert "not a Debian package" in _one_line(e)
