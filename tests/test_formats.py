"""Splat formats: .spz, .compressed.ply, .sog (plus INRIA .ply / .splat) round trips within each
format's quantisation, point-cloud PLYs, refusals, atomic writes, and a cross-check against an
independent reader/writer (PlayCanvas splat-transform, installed from npm on first use)."""
from __future__ import annotations

import io
import json
from pathlib import Path
import shutil
import struct
import subprocess
import zipfile

import numpy as np
import pytest

from auto3r.core.fileio import NoSpace

from auto3r.core.assets import formats as F
from auto3r.core.assets.formats import (GAUSSIAN_SUFFIXES, SH_C0, SH_REST_COUNT, GaussianAsset, gaussian_suffix,
                                        read_gaussians, read_ply, sh_dc_from_rgb, write_gaussians, write_ply)
from auto3r.core.assets.playcanvas import CHUNK, morton_order
from auto3r.core.assets.spz import read_spz, write_spz
from auto3r.core.assets.transform import from_axes, to_axes, transform_asset

ROOT = Path(__file__).resolve().parents[1]
SPLAT_TRANSFORM_VERSION = "3.13.1"
NODE_DIR = ROOT / "out" / "node"  # git-ignored (/out/); the npm install is cached there


def make_asset(n=600, degree=3, seed=0, sh_scale=0.3) -> GaussianAsset:
    rng = np.random.default_rng(seed)
    k = SH_REST_COUNT[degree]
    return GaussianAsset(
        means=rng.normal(size=(n, 3)) * [1.0, 2.0, 0.5],
        scales_log=rng.uniform(-6, -1, size=(n, 3)),
        quats=rng.normal(size=(n, 4)),
        opacity_logit=rng.normal(scale=2, size=n),
        sh_dc=sh_dc_from_rgb(rng.uniform(0, 1, size=(n, 3))),
        sh_rest=np.clip(rng.normal(scale=sh_scale, size=(n, k, 3)), -0.99, 0.99),
    )


def permuted(a: GaussianAsset, order) -> GaussianAsset:
    return GaussianAsset(a.means[order], a.scales_log[order], a.quats[order], a.opacity_logit[order],
                         a.sh_dc[order], a.sh_rest[order])


def in_file(a: GaussianAsset, suffix: str) -> GaussianAsset:
    """``a`` (Blender's axes) in the axes a ``suffix`` file holds it: quantisation is compared there."""
    return to_axes(a, F.FILE_AXES[suffix])


def rot_err(a, b) -> float:
    """Largest 1 - |<qa, qb>| (0 for the same rotation, q and -q alike)."""
    return float(np.max(1 - np.abs((a.quats_normalized.astype(np.float64) * b.quats_normalized).sum(1)), initial=0))


def maxerr(x, y) -> float:
    return float(np.max(np.abs(np.asarray(x, np.float64) - y), initial=0))


def one_line_error(fn, *args) -> str:
    with pytest.raises(ValueError) as e:
        fn(*args)
    msg = str(e.value)
    assert msg and "\n" not in msg
    return msg


# --- dispatch -------------------------------------------------------------------------------

def test_suffixes_and_dispatch(tmp_path):
    assert GAUSSIAN_SUFFIXES == (".ply", ".compressed.ply", ".splat", ".spz", ".sog", ".glb")
    assert gaussian_suffix("a/B.Compressed.PLY") == ".compressed.ply"
    assert gaussian_suffix("x.ply") == ".ply" and gaussian_suffix("x.SOG") == ".sog"
    assert gaussian_suffix("x.obj") is None and gaussian_suffix("ply") is None
    a = make_asset(40, 1)
    for suffix in GAUSSIAN_SUFFIXES:
        assert len(read_gaussians(write_gaussians(tmp_path / f"a{suffix}", a))) == 40
    head = (tmp_path / "a.compressed.ply").read_bytes()[:800]
    assert b"element chunk 1" in head and b"packed_position" in head
    # a compressed PLY named plain .ply is still read by its header
    shutil.copy(tmp_path / "a.compressed.ply", tmp_path / "c.ply")
    assert len(read_gaussians(tmp_path / "c.ply")) == 40
    msg = one_line_error(write_gaussians, tmp_path / "a.obj", a)
    assert all(s in msg for s in GAUSSIAN_SUFFIXES)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["c.ply"] + [f"a{s}" for s in GAUSSIAN_SUFFIXES])


# --- round trips within quantisation --------------------------------------------------------

@pytest.mark.parametrize("version", [2, 3, 4])
@pytest.mark.parametrize("degree", [0, 1, 3])
def test_spz_round_trip(tmp_path, version, degree):
    """SPZ steps: position 1/4096 (12 fractional bits), log scale 1/16, opacity 1/255,
    f_dc 1/(0.15 * 255), rotation 10 bits smallest-three (8 bits xyz in v2),
    SH 8 bits rounded to 5 bits (degree 1: error <= 4.5/128) or 4 bits (degree 2+: <= 8.5/128)."""
    a = from_axes(make_asset(500, degree), "rub")   # its SH in range in the file's axes
    p = write_spz(tmp_path / "a.spz", a, version=version)
    raw = p.read_bytes()
    assert raw[:2] == b"\x1f\x8b" if version < 4 else raw[:4] == b"NGSP"
    a, b = in_file(a, ".spz"), in_file(read_spz(p), ".spz")
    assert len(b) == len(a) and b.sh_degree == degree
    assert maxerr(b.means, a.means) <= 0.5 / 4096 + 1e-6
    assert maxerr(b.scales_log, a.scales_log) <= 0.5 / 16 + 1e-5
    assert maxerr(b.opacity, a.opacity) <= 0.5 / 255 + 1e-5
    assert maxerr(b.sh_dc, a.sh_dc) <= 0.5 / (0.15 * 255) + 1e-5
    assert maxerr(b.rgb, a.rgb) <= SH_C0 * 0.5 / (0.15 * 255) + 1e-5
    assert rot_err(a, b) <= (1e-2 if version == 2 else 1e-5)  # v2: w from 8-bit x, y, z
    if degree:
        assert maxerr(b.sh_rest[:, :3], a.sh_rest[:, :3]) <= 4.5 / 128 + 1e-6
        assert maxerr(b.sh_rest[:, 3:], a.sh_rest[:, 3:]) <= 8.5 / 128 + 1e-6


def _chunk_spans(values: np.ndarray) -> np.ndarray:
    """Per Gaussian (in file order), the max - min of its chunk of 256 along each axis."""
    n = len(values)
    pad = np.concatenate([values, np.repeat(values[-1:], -n % CHUNK, axis=0)])
    c = pad.reshape(-1, CHUNK, values.shape[1])
    return np.repeat(c.max(1) - c.min(1), CHUNK, axis=0)[:n]


@pytest.mark.parametrize("degree", [0, 2, 3])
def test_compressed_ply_round_trip(tmp_path, degree):
    """Compressed PLY, in Morton order: position and log scale 11/10/11 bits of their chunk's range
    (error <= range / (2^bits - 1) / 2), colour 8 bits of the chunk's range, opacity 1/255,
    rotation smallest-three 10 bits, SH [-4, 4] in steps of 1/32 (error <= 1/64)."""
    a = from_axes(make_asset(1000, degree), "3dgs")
    b = in_file(read_gaussians(write_gaussians(tmp_path / "a.compressed.ply", a)), ".ply")
    a = in_file(a, ".ply")
    a = permuted(a, morton_order(a.means))
    steps = np.array([2047, 1023, 2047], np.float64)
    assert np.all(np.abs(b.means - a.means) <= _chunk_spans(a.means) / steps / 2 + 1e-6)
    assert np.all(np.abs(b.scales_log - a.scales_log) <= _chunk_spans(a.scales_log) / steps / 2 + 1e-5)
    assert np.all(np.abs(b.rgb - a.rgb) <= _chunk_spans(a.rgb) / 255 / 2 + 1e-5)
    assert maxerr(b.opacity, a.opacity) <= 0.5 / 255 + 1e-5
    assert rot_err(a, b) <= 1e-5
    assert b.sh_degree == degree and maxerr(b.sh_rest, a.sh_rest) <= 1 / 64 + 1e-6


def _sog_meta(path):
    with zipfile.ZipFile(path) as z:
        return json.loads(z.read("meta.json")), sorted(z.namelist())


def _nearest_in(codebook, x):
    c = np.asarray(codebook, np.float64)
    return np.min(np.abs(np.asarray(x, np.float64)[..., None] - c), axis=-1)


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_sog_round_trip(tmp_path, degree):
    """SOG, in Morton order: positions 16 bits of the log-transformed range (error <= range / 65535 / 2
    * (1 + |x|)), rotation smallest-three 8 bits, opacity 1/255; log scales and f_dc snap to the
    nearest entry of their 256-entry codebook; SH through the palette, exact when it has few
    distinct vectors and values."""
    a = make_asset(700, degree)
    if degree:  # 40 distinct SH vectors over 40 * 3K values: palette and codebook hold them exactly
        rng = np.random.default_rng(1)
        levels = np.linspace(-0.9, 0.9, 200).astype(np.float32)
        palette = rng.choice(levels, size=(40, a.sh_rest.shape[1], 3))
        a.sh_rest = palette[rng.integers(0, 40, len(a))]
    p = write_gaussians(tmp_path / "a.sog", a, axes="blender")  # as given: the palette stays exact
    meta, names = _sog_meta(p)
    assert meta["version"] == 2 and meta["count"] == 700
    assert names == sorted(["meta.json", "means_l.webp", "means_u.webp", "quats.webp", "scales.webp", "sh0.webp"]
                           + (["shN_centroids.webp", "shN_labels.webp"] if degree else []))
    b = read_gaussians(p, axes="blender")
    a = permuted(a, morton_order(a.means))
    lt = np.sign(a.means) * np.log1p(np.abs(a.means))
    bound = (lt.max(0) - lt.min(0)) / 65535 / 2 * (1 + np.abs(a.means)) * 1.01 + 1e-6
    assert np.all(np.abs(b.means - a.means) <= bound)
    assert rot_err(a, b) <= 1e-4
    assert maxerr(b.opacity, a.opacity) <= 0.5 / 255 + 1e-5
    np.testing.assert_allclose(np.abs(b.scales_log - a.scales_log),
                               _nearest_in(meta["scales"]["codebook"], a.scales_log), atol=1e-5)
    np.testing.assert_allclose(np.abs(b.sh_dc - a.sh_dc), _nearest_in(meta["sh0"]["codebook"], a.sh_dc), atol=1e-5)
    assert maxerr(b.rgb, a.rgb) <= 0.01  # 256 levels over the colour range
    assert b.sh_degree == degree
    if degree:
        assert maxerr(b.sh_rest, a.sh_rest) <= 1e-6


def test_sog_sh_palette_on_continuous_data(tmp_path):
    a = make_asset(1500, 2, sh_scale=0.2)
    a, b = in_file(a, ".sog"), in_file(read_gaussians(write_gaussians(tmp_path / "a.sog", a)), ".sog")
    a = permuted(a, morton_order(a.means))
    err = np.abs(b.sh_rest - a.sh_rest)
    assert err.mean() < 0.6 * np.abs(a.sh_rest).mean()  # a lossy palette, but it keeps most of the SH


def test_ply_and_splat_round_trip(tmp_path):
    a = make_asset(300, 3)
    b = read_gaussians(write_gaussians(tmp_path / "a.ply", a, axes="blender"))  # INRIA, Z-up: exact
    for f in ("means", "scales_log", "quats", "opacity_logit", "sh_dc", "sh_rest"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    c = read_gaussians(write_gaussians(tmp_path / "a.splat", a, axes="blender"), axes="blender")  # sorted, 8-bit colour, no SH
    c = permuted(c, np.argsort(F.splat_order(a)))
    assert maxerr(c.means, a.means) == 0 and maxerr(c.rgb, a.rgb) <= 0.5 / 255 + 1e-6 and c.sh_degree == 0


def test_empty_and_single(tmp_path):
    for n in (0, 1):
        a = make_asset(n, 1)
        for suffix in (".compressed.ply", ".spz", ".sog"):
            b = read_gaussians(write_gaussians(tmp_path / f"e{n}{suffix}", a))
            assert len(b) == n


def test_spz_large_positions(tmp_path):
    a = make_asset(30, 0)
    a.means[0, 0] = 3000.0  # past 12 fractional bits' 2048: the header's fractional bits go down to 11
    b = in_file(read_spz(write_spz(tmp_path / "mm.spz", a)), ".spz")
    a = in_file(a, ".spz")
    assert struct.unpack_from("<B", __import__("gzip").decompress((tmp_path / "mm.spz").read_bytes()), 13)[0] == 11
    assert maxerr(b.means, a.means) <= 0.5 / 2048 + 1e-4
    a.means[0, 0] = 5e6  # past 24 bits
    assert "24-bit" in one_line_error(write_spz, tmp_path / "far.spz", a)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mm.spz"]


def test_spz_small_object_keeps_its_detail(tmp_path):
    """An object 1e-4 units across gets more fractional bits (12 would round it to one point)."""
    a = make_asset(50, 0)
    a.means[:] = a.means / np.abs(a.means).max() * 1e-4
    b, a = in_file(read_spz(write_spz(tmp_path / "tiny.spz", a)), ".spz"), in_file(a, ".spz")
    frac = struct.unpack_from("<B", __import__("gzip").decompress((tmp_path / "tiny.spz").read_bytes()), 13)[0]
    assert frac == 12 + 14
    assert maxerr(b.means, a.means) <= 0.5 / (1 << frac) + 1e-12


def test_point_cloud_with_nan_points(tmp_path):
    pts = [tuple(r) for r in _grid(n=3)] + [(float("nan"), 0.0, 0.0)]
    a = read_gaussians(_ply(tmp_path / "n.ply", [("x", "float"), ("y", "float"), ("z", "float")], pts))
    assert len(a) == 28 and np.isfinite(a.scales_log).all()
    assert len(F.finite_part(a)[0]) == 27


# --- point clouds and other PLYs ------------------------------------------------------------

def _ply(path, names_types, rows, fmt="binary_little_endian", extra_elements=""):
    lines = ["ply", f"format {fmt} 1.0", f"element vertex {len(rows)}"]
    lines += [f"property {t} {n}" for n, t in names_types]
    header = "\n".join(lines) + "\n" + extra_elements + "end_header\n"
    if fmt == "ascii":
        body = "".join(" ".join(str(v) for v in r) + "\n" for r in rows).encode()
    else:
        codes = {"float": "f", "double": "d", "uchar": "B", "ushort": "H", "int": "i"}
        fmt_s = "<" + "".join(codes[t] for _, t in names_types)
        body = b"".join(struct.pack(fmt_s, *r) for r in rows)
    path.write_bytes(header.encode() + body)
    return path


def _grid(step=0.1, n=5):
    g = np.stack(np.meshgrid(*[np.arange(n) * step] * 3, indexing="ij"), -1).reshape(-1, 3)
    return g


@pytest.mark.parametrize("colour", ["uchar", "float", "none", "ascii", "double-xyz"])
def test_point_cloud_ply(tmp_path, colour):
    pts = _grid()
    rgb = np.random.default_rng(0).integers(0, 256, size=(len(pts), 3))
    if colour == "uchar":
        spec = [("x", "float"), ("y", "float"), ("z", "float"), ("red", "uchar"), ("green", "uchar"), ("blue", "uchar")]
        rows = [tuple(p) + tuple(int(v) for v in c) for p, c in zip(pts, rgb)]
        p = _ply(tmp_path / "pc.ply", spec, rows)
    elif colour in ("float", "ascii"):
        spec = [("x", "float"), ("y", "float"), ("z", "float"), ("nx", "float"), ("red", "float"),
                ("green", "float"), ("blue", "float")]
        rows = [tuple(p) + (0.0,) + tuple(c / 255.0) for p, c in zip(pts, rgb)]
        p = _ply(tmp_path / "pc.ply", spec, rows, fmt="ascii" if colour == "ascii" else "binary_little_endian")
    elif colour == "double-xyz":
        p = _ply(tmp_path / "pc.ply", [("x", "double"), ("y", "double"), ("z", "double")], [tuple(r) for r in pts])
    else:
        p = _ply(tmp_path / "pc.ply", [("x", "float"), ("y", "float"), ("z", "float")], [tuple(r) for r in pts])
    a = read_gaussians(p)
    assert len(a) == len(pts) and a.sh_degree == 0
    np.testing.assert_allclose(a.means, pts, atol=1e-6)
    # isotropic, half the mean distance to the 3 nearest neighbours (0.1 on this grid, corners aside)
    assert np.all(a.scales_log[:, 0] == a.scales_log[:, 1]) and np.all(a.scales_log[:, 1] == a.scales_log[:, 2])
    np.testing.assert_allclose(np.median(a.scales), 0.05, rtol=1e-4)
    np.testing.assert_allclose(a.opacity, F.POINT_CLOUD_OPACITY, rtol=1e-5)
    if colour == "none" or colour == "double-xyz":
        np.testing.assert_allclose(a.rgb, 0.5, atol=1e-6)
    else:
        np.testing.assert_allclose(a.rgb, rgb / 255.0, atol=1e-5)


def test_inria_ply_with_extra_properties_and_any_degree(tmp_path):
    for degree in range(4):
        a = make_asset(20, degree)
        names = F.ply_property_names(degree)
        table = np.concatenate([F.ply_records(a).view("<f4").reshape(20, -1), np.ones((20, 2), "<f4")], axis=1)
        spec = [(n, "float") for n in names] + [("custom", "float"), ("seg", "float")]
        p = _ply(tmp_path / f"x{degree}.ply", spec, [tuple(r) for r in table])
        b = read_gaussians(p, axes="blender")    # the file's values as they are
        assert b.sh_degree == degree
        np.testing.assert_array_equal(b.sh_rest, a.sh_rest)
        np.testing.assert_array_equal(b.means, a.means)


def test_ply_refusals(tmp_path):
    p = _ply(tmp_path / "x.ply", [("u", "float"), ("v", "float")], [(0.0, 1.0)])
    assert one_line_error(read_gaussians, p) == (
        f"{p}: a PLY vertex element without x, y, z: not a point cloud or Gaussian file")
    faces = "element face 1\nproperty list uchar int vertex_indices\n"
    m = _ply(tmp_path / "m.ply", [("x", "float"), ("y", "float"), ("z", "float")], [(0.0, 0.0, 0.0)] * 3,
             extra_elements=faces)
    assert "mesh PLY (1 faces)" in one_line_error(read_gaussians, m)
    g = _ply(tmp_path / "g.ply", [("x", "float"), ("y", "float"), ("z", "float"), ("f_dc_0", "float")],
             [(0.0, 0.0, 0.0, 1.0)])
    assert "missing 3DGS properties" in one_line_error(read_gaussians, g)  # half a Gaussian file is not a cloud
    half = write_gaussians(tmp_path / "h.compressed.ply", make_asset(600, 2))
    half.write_bytes(half.read_bytes()[: half.stat().st_size // 2])
    assert "truncated compressed PLY" in one_line_error(read_gaussians, half)
    p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement chunk 1\nproperty float min_x\n"
                  b"element vertex 1\nproperty uint packed_position\nend_header\n" + bytes(8))
    assert "not a valid compressed PLY" in one_line_error(read_gaussians, p)


# --- refusals of foreign and truncated files ------------------------------------------------

PNG = b"\x89PNG\r\n\x1a\n" + bytes(64)


def _zip(**members) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for name, data in members.items():
            z.writestr(name, data)
    return buf.getvalue()


def test_foreign_and_truncated_files(tmp_path):
    good = {s: write_gaussians(tmp_path / f"good{s}", make_asset(300, 1)).read_bytes() for s in (".spz", ".sog")}
    spz4 = write_spz(tmp_path / "v4.spz", make_asset(300, 1), version=4).read_bytes()
    cases = {
        "png.spz": (PNG, "no 'NGSP' header"),
        "cut.spz": (good[".spz"][: len(good[".spz"]) // 2], "gzip stream truncated"),
        "cut4.spz": (spz4[: len(spz4) // 2], "truncated"),
        "raw.spz": (struct.pack("<IIIBBBB", 0x5053474E, 3, 1000, 0, 12, 0, 0), "truncated"),
        "v9.spz": (struct.pack("<IIIBBBB", 0x5053474E, 9, 0, 0, 12, 0, 0), "unsupported version 9"),
        "empty.spz": (b"", "no 'NGSP' header"),
        "png.sog": (PNG, "not a zip"),
        "nometa.sog": (_zip(**{"means_l.webp": b"x"}), "no meta.json"),
        "badmeta.sog": (_zip(**{"meta.json": b"{not json"}), "not JSON"),
        "v1.sog": (_zip(**{"meta.json": json.dumps({"version": 1})}), "versions 2 and 3 are supported"),
        "cut.sog": (good[".sog"][: len(good[".sog"]) // 2], ".sog"),
        "noimg.sog": (_zip(**{"meta.json": zipfile.ZipFile(io.BytesIO(good[".sog"])).read("meta.json")}),
                      "missing from the zip"),
        "png.compressed.ply": (PNG, "not a PLY file"),
        "spz.sog": (good[".spz"], "not a zip"),
    }
    for name, (data, needle) in cases.items():
        (tmp_path / name).write_bytes(data)
    before = sorted(p.name for p in tmp_path.iterdir())
    for name, (data, needle) in cases.items():
        msg = one_line_error(read_gaussians, tmp_path / name)
        assert needle in msg and str(tmp_path / name) in msg, (name, msg)
    # a SOG whose image is not WebP
    with zipfile.ZipFile(io.BytesIO(good[".sog"])) as z:
        members = {n: z.read(n) for n in z.namelist()}
    members["quats.webp"] = PNG
    (tmp_path / "badimg.sog").write_bytes(_zip(**members))
    assert "quats.webp is not a readable WebP" in one_line_error(read_gaussians, tmp_path / "badimg.sog")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(before + ["badimg.sog"])
    assert "not found" in one_line_error(read_gaussians, tmp_path / "nope.spz")


@pytest.mark.parametrize("suffix", [".compressed.ply", ".spz", ".sog"])
def test_failing_write_leaves_nothing_behind(tmp_path, monkeypatch, suffix):
    target = tmp_path / f"a{suffix}"

    def disk_full(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("os.fsync", disk_full)
    with pytest.raises(NoSpace, match="no space left on the disk of"):   # one line, the old file kept
        write_gaussians(target, make_asset(50, 1))
    assert list(tmp_path.iterdir()) == []
    target.write_bytes(b"old contents")
    with pytest.raises(NoSpace):
        write_gaussians(target, make_asset(50, 1))
    assert target.read_bytes() == b"old contents" and list(tmp_path.iterdir()) == [target]
    monkeypatch.undo()
    assert len(read_gaussians(write_gaussians(target, make_asset(50, 1)))) == 50
    assert list(tmp_path.iterdir()) == [target]


def test_write_rejects_non_asset(tmp_path):
    for suffix in (".compressed.ply", ".spz", ".sog"):
        with pytest.raises(TypeError):
            write_gaussians(tmp_path / f"a{suffix}", {"means": np.zeros((1, 3))})
    assert list(tmp_path.iterdir()) == []


# --- independent reader: PlayCanvas splat-transform -----------------------------------------

@pytest.fixture(scope="module")
def splat_transform():
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node and npm are needed for the splat-transform cross-check (not on PATH)")
    exe = NODE_DIR / "node_modules" / ".bin" / "splat-transform"
    pkg = NODE_DIR / "node_modules" / "@playcanvas" / "splat-transform" / "package.json"
    if not exe.exists() or json.loads(pkg.read_text()).get("version") != SPLAT_TRANSFORM_VERSION:
        NODE_DIR.mkdir(parents=True, exist_ok=True)
        subprocess.run([npm, "install", "--prefix", str(NODE_DIR), "--no-audit", "--no-fund",
                        f"@playcanvas/splat-transform@{SPLAT_TRANSFORM_VERSION}"],
                       check=True, capture_output=True, timeout=600)

    def run(src, dst, *flags):
        r = subprocess.run([str(exe), "-w", *flags, str(src), str(dst)], check=False, capture_output=True, text=True,
                           timeout=300)
        assert r.returncode == 0 and Path(dst).exists(), f"splat-transform {src} -> {dst} failed:\n{r.stdout}\n{r.stderr}"
    return run


@pytest.mark.parametrize("suffix", [".spz", ".compressed.ply", ".sog"])
def test_splat_transform_reads_our_files(tmp_path, splat_transform, suffix):
    """Our file -> splat-transform -> INRIA PLY: the values are those our reader decodes (to float
    rounding; opacity compared after the sigmoid, as the readers clamp the logit differently) and
    within the format's quantisation of the asset written. Compared in the file's axes:
    splat-transform 3.13 carries coordinates through as they are, an .spz's RUB too (it does not
    turn them into the PLY's RDF, as SPZ's own library does: docs/formats.md)."""
    a = make_asset(900, 3 if suffix != ".sog" else 1)
    ours = write_gaussians(tmp_path / f"a{suffix}", a)
    splat_transform(ours, tmp_path / "back.ply")
    theirs, mine = read_ply(tmp_path / "back.ply", axes="blender"), in_file(read_gaussians(ours), suffix)
    a = in_file(a, suffix)
    assert len(theirs) == len(a) and theirs.sh_degree == a.sh_degree
    for f in ("means", "scales_log", "sh_dc", "sh_rest"):
        assert maxerr(getattr(theirs, f), getattr(mine, f)) <= 1e-5, f
    assert maxerr(theirs.opacity, mine.opacity) <= 1e-5 and rot_err(theirs, mine) <= 1e-6
    ref = a if suffix == ".spz" else permuted(a, morton_order(a.means))
    assert maxerr(theirs.opacity, ref.opacity) <= 0.5 / 255 + 1e-5
    assert rot_err(theirs, ref) <= 1e-4
    assert maxerr(theirs.rgb, ref.rgb) <= 0.01
    if suffix == ".compressed.ply":
        assert np.all(np.abs(theirs.means - ref.means) <= _chunk_spans(ref.means) / [2047, 1023, 2047] / 2 + 1e-6)
    else:
        assert maxerr(theirs.means, ref.means) <= {".spz": 0.5 / 4096 + 1e-6, ".sog": 2e-4}[suffix]


@pytest.mark.parametrize("suffix, sog", [(".spz", None), (".compressed.ply", None), (".sog", 2), (".sog", 3)])
def test_we_read_splat_transform_files(tmp_path, splat_transform, suffix, sog):
    """INRIA PLY -> splat-transform -> our reader: the same Gaussians (matched by position, since
    the compressed formats reorder) within quantisation. splat-transform's SOG truncates opacity
    (1/255; version 3 (its default): (byte / 204)^2) and drops the colour of fully transparent
    splats (WebP without 'exact'): compared where opacity > 0. Version 3 turns splats by an 8-bit
    exponential map."""
    from scipy.spatial import cKDTree
    a = make_asset(300, 1)
    src = write_ply(tmp_path / "a.ply", a)
    out = tmp_path / f"st{suffix}"
    splat_transform(src, out, *(["-g", "cpu", "-i", "1", "--sog-version", str(sog)] if sog else []))
    if sog:
        with zipfile.ZipFile(out) as z:
            assert json.loads(z.read("meta.json"))["version"] == sog
    b, a = in_file(read_gaussians(out), suffix), in_file(a, ".ply")   # coordinates carried through as they are
    assert len(b) == len(a) and b.sh_degree == 1
    dist, idx = cKDTree(a.means).query(b.means)
    assert len(np.unique(idx)) == len(a) and dist.max() <= 0.02  # a one-to-one match
    ref = permuted(a, idx)
    assert maxerr(b.opacity, ref.opacity) <= (1 / 204 if sog == 3 else 1 / 255) + 1e-5
    assert rot_err(b, ref) <= (1e-3 if sog == 3 else 1e-4)
    visible = b.opacity > 0.5 / 255
    assert maxerr(b.rgb[visible], ref.rgb[visible]) <= 0.01
    assert maxerr(b.scales_log, ref.scales_log) <= 0.04
    if suffix != ".sog":
        assert maxerr(b.sh_rest, ref.sh_rest) <= 4.5 / 128 + 1e-6


# --- glTF (.glb, KHR_gaussian_splatting) ------------------------------------------------------

def test_glb_round_trip_and_layout(tmp_path):
    """Float accessors: positions and SH exact; scale and opacity through exp/log and the sigmoid;
    the file in glTF's axes (file = (x, z, -y) of Blender's, as its glTF exporter writes)."""
    from auto3r.core.assets.gltf import EXT, decode_glb
    a = make_asset(120, 3)
    p = write_gaussians(tmp_path / "a.glb", a)
    data = p.read_bytes()
    assert data[:4] == b"glTF" and len(data) % 4 == 0
    gltf = json.loads(data[20:20 + struct.unpack_from("<I", data, 12)[0]])
    prim = gltf["meshes"][0]["primitives"][0]
    assert gltf["extensionsUsed"] == [EXT] and prim["mode"] == 0 and prim["extensions"][EXT]["kernel"] == "ellipse"
    assert len([n for n in prim["attributes"] if "SH_DEGREE" in n]) == 16
    raw = decode_glb(data)
    np.testing.assert_array_equal(raw.means, to_axes(a, "rub").means)
    b = read_gaussians(p)
    np.testing.assert_array_equal(b.means, a.means)
    assert maxerr(b.sh_rest, a.sh_rest) <= 1e-6 and maxerr(b.scales_log, a.scales_log) <= 1e-5
    assert maxerr(b.opacity, a.opacity) <= 1e-6 and rot_err(a, b) <= 1e-6
    assert "at least one" in one_line_error(write_gaussians, tmp_path / "e.glb", make_asset(0, 1))
    assert "always in RUB" in one_line_error(write_gaussians, tmp_path / "z.glb", a, "blender")
    (tmp_path / "bad.glb").write_bytes(data[:40])
    assert "not a Gaussian .glb" in one_line_error(read_gaussians, tmp_path / "bad.glb")
    (tmp_path / "short.glb").write_bytes(data[:-100])
    assert "truncated" in one_line_error(read_gaussians, tmp_path / "short.glb")
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.glb", "bad.glb", "short.glb"]


def test_splat_transform_and_our_glb(tmp_path, splat_transform):
    """splat-transform 3.13 reads our .glb and we read its: glTF's axes agree, and it relates its
    PLYs to glTF by a half turn about z (PlayCanvas's PLY convention; docs/formats.md)."""
    from auto3r.core.assets.gltf import decode_glb
    half_z = np.diag([-1.0, -1.0, 1.0, 1.0])
    a = make_asset(200, 2)
    ours = write_gaussians(tmp_path / "a.glb", a)
    splat_transform(ours, tmp_path / "back.ply")
    theirs = read_ply(tmp_path / "back.ply", axes="blender")
    want = transform_asset(decode_glb(ours.read_bytes()), half_z)
    assert maxerr(theirs.means, want.means) <= 1e-6 and maxerr(theirs.sh_rest, want.sh_rest) <= 1e-5
    assert rot_err(theirs, want) <= 1e-6 and maxerr(theirs.opacity, want.opacity) <= 1e-5
    src = write_ply(tmp_path / "b.ply", a)
    splat_transform(src, tmp_path / "st.glb")
    b = transform_asset(decode_glb((tmp_path / "st.glb").read_bytes()), half_z)
    ref = read_ply(src, axes="blender")
    assert maxerr(b.means, ref.means) <= 1e-6 and maxerr(b.sh_rest, ref.sh_rest) <= 1e-5 and rot_err(b, ref) <= 1e-6


def test_ply_axes_come_from_the_header(tmp_path):
    """A PLY names its axes: ours say so; another tool's (no comment) is the 3DGS convention; a
    compressed PLY of an older Auto3R (Generated by Auto3R, no axes) was Blender's Z-up."""
    from auto3r.core.assets.playcanvas import encode_compressed_ply
    a = make_asset(256, 1)
    for axes in ("3dgs", "blender"):
        p = write_ply(tmp_path / f"{axes}.ply", a, axes=axes)
        assert f"comment axes={axes} ".encode() in p.read_bytes()[:300]
        np.testing.assert_allclose(read_ply(p).means, a.means, atol=1e-6)
    raw = F.ply_records(a).tobytes()
    (tmp_path / "theirs.ply").write_bytes(F.ply_header(len(a), F.ply_property_names(1)) + raw)
    np.testing.assert_allclose(to_axes(read_ply(tmp_path / "theirs.ply"), "3dgs").means, a.means, atol=1e-6)
    (tmp_path / "old.compressed.ply").write_bytes(encode_compressed_ply(a))       # no axes comment
    old = read_gaussians(tmp_path / "old.compressed.ply")
    assert np.abs(old.means - permuted(a, morton_order(a.means)).means).max() < 0.02
    (tmp_path / "bad.ply").write_bytes(p.read_bytes().replace(b"axes=blender", b"axes=sideway"))
    assert "unknown axes 'sideway'" in one_line_error(read_ply, tmp_path / "bad.ply")
