"""Gaussian asset files: 3DGS PLY and .splat round trips, layout, sort order, errors, atomicity."""
from __future__ import annotations

import struct

import numpy as np
import pytest

from auto3r.core.fileio import NoSpace

from auto3r.core.assets import formats as asset_io
from auto3r.core.assets.formats import SH_C0, SH_REST_COUNT, GaussianAsset, ply_property_names, read_gaussians, read_ply, read_splat, sh_dc_from_rgb, write_gaussians, write_ply, write_splat
from auto3r.core.assets.transform import PLY_AXES_COMMENT, to_axes

FIELDS = ("means", "scales_log", "quats", "opacity_logit", "sh_dc", "sh_rest")


def make_asset(n=50, degree=3, seed=0) -> GaussianAsset:
    rng = np.random.default_rng(seed)
    k = SH_REST_COUNT[degree]
    return GaussianAsset(
        means=rng.normal(size=(n, 3)),
        scales_log=rng.uniform(-5, 0, size=(n, 3)),
        quats=rng.normal(size=(n, 4)),
        opacity_logit=rng.normal(scale=2, size=n),
        sh_dc=sh_dc_from_rgb(rng.uniform(0, 1, size=(n, 3))),
        sh_rest=rng.normal(scale=0.3, size=(n, k, 3)),
    )


def assert_assets_equal(a: GaussianAsset, b: GaussianAsset):
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == y.dtype == np.float32, f
        np.testing.assert_array_equal(x, y, err_msg=f)


def parse_header(path):
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    return data[:end].decode("ascii").splitlines(), data[end:]


# --- the data class -------------------------------------------------------------------------

def test_asset_properties():
    a = make_asset(10, degree=2)
    assert len(a) == 10 and a.sh_degree == 2
    assert a.sh_rest.shape == (10, 8, 3)
    np.testing.assert_allclose(a.opacity, 1 / (1 + np.exp(-a.opacity_logit)), rtol=1e-6)
    np.testing.assert_allclose(a.rgb, np.clip(0.5 + SH_C0 * a.sh_dc, 0, 1), rtol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(a.quats_normalized, axis=1), 1, rtol=1e-6)
    b = GaussianAsset(a.means, a.scales_log, a.quats, a.opacity_logit, np.full((10, 3), 100.0))
    assert b.sh_degree == 0 and b.sh_rest.shape == (10, 0, 3)
    assert np.all(b.rgb == 1.0)


@pytest.mark.parametrize("field, value, needle", [
    ("means", np.zeros((4, 2)), "means must have shape (N, 3), got (4, 2)"),
    ("quats", np.zeros((4, 3)), "quats must have shape (4, 4)"),
    ("opacity_logit", np.zeros((5,)), "opacity_logit must have shape (4,)"),
    ("sh_rest", np.zeros((4, 5, 3)), "K in {0, 3, 8, 15}"),
    ("sh_rest", np.zeros((4, 3)), "sh_rest must have shape"),
])
def test_asset_validation(field, value, needle):
    kwargs = {f: getattr(make_asset(4, 1), f) for f in FIELDS}
    kwargs[field] = value
    with pytest.raises(ValueError) as e:
        GaussianAsset(**kwargs)
    assert needle in str(e.value)


# --- PLY ------------------------------------------------------------------------------------

@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_ply_round_trip_exact(tmp_path, degree):
    a = make_asset(64, degree)
    path = write_ply(tmp_path / "a.ply", a, axes="blender")   # Z-up as given: bit for bit
    b = read_ply(path)                                         # its header comment says so
    assert b.sh_degree == degree
    assert_assets_equal(a, b)


def test_ply_header_is_inria_layout(tmp_path):
    """The default file: the INRIA layout in the 3DGS axes (file = (-x, -z, -y) of Blender's),
    which a header comment names."""
    a = make_asset(7, 3)
    lines, body = parse_header(write_ply(tmp_path / "a.ply", a))
    a = to_axes(a, "3dgs")
    expected = (["ply", "format binary_little_endian 1.0", PLY_AXES_COMMENT.format("3dgs"), "element vertex 7"]
                + [f"property float {n}" for n in
                   ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
                   + [f"f_rest_{i}" for i in range(45)]
                   + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]]
                + ["end_header"])
    assert lines == expected
    assert ply_property_names(3) == [l.split()[-1] for l in expected[4:-1]]
    assert len(body) == 7 * 62 * 4
    table = np.frombuffer(body, "<f4").reshape(7, 62)
    np.testing.assert_array_equal(table[:, 0:3], a.means)
    np.testing.assert_array_equal(table[:, 3:6], 0)  # normals
    np.testing.assert_array_equal(table[:, 6:9], a.sh_dc)
    # f_rest is channel-major: f_rest_{c*15 + j} = sh_rest[:, j, c]
    for c in range(3):
        np.testing.assert_array_equal(table[:, 9 + 15 * c: 9 + 15 * (c + 1)], a.sh_rest[:, :, c])
    np.testing.assert_array_equal(table[:, 54], a.opacity_logit)
    np.testing.assert_array_equal(table[:, 55:58], a.scales_log)
    np.testing.assert_array_equal(table[:, 58:62], a.quats)


def test_ply_degree0_has_no_f_rest(tmp_path):
    lines, _ = parse_header(write_ply(tmp_path / "a.ply", make_asset(3, 0)))
    assert not any("f_rest" in l for l in lines)
    assert len(lines) == 4 + 17 + 1


def write_foreign_ply(path, a: GaussianAsset, fmt="binary_little_endian", dtype="f4", shuffle=True,
                      extra=True, leading_element=True):
    """A PLY as another tool might write it: other property order, extra props, doubles, other elements."""
    n, k = len(a), a.sh_rest.shape[1]
    cols = {"x": a.means[:, 0], "y": a.means[:, 1], "z": a.means[:, 2],
            "f_dc_0": a.sh_dc[:, 0], "f_dc_1": a.sh_dc[:, 1], "f_dc_2": a.sh_dc[:, 2],
            "opacity": a.opacity_logit}
    for i in range(3):
        cols[f"scale_{i}"] = a.scales_log[:, i]
    for i in range(4):
        cols[f"rot_{i}"] = a.quats[:, i]
    for c in range(3):
        for j in range(k):
            cols[f"f_rest_{c * k + j}"] = a.sh_rest[:, j, c]
    if extra:
        cols["red"] = np.full(n, 7, np.float32)
        cols["filter_3D"] = np.ones(n, np.float32)
    names = list(cols)
    if shuffle:
        names = [names[i] for i in np.random.default_rng(1).permutation(len(names))]
    ply_type = {"f4": "float", "f8": "double"}[dtype]
    head = ["ply", f"format {fmt} 1.0", "comment written by another tool"]
    if leading_element:
        head += ["element camera 2", "property float fx", "property uchar id"]
    head += [f"element vertex {n}"] + [f"property {ply_type} {nm}" for nm in names] + ["end_header"]
    out = ("\n".join(head) + "\n").encode()
    order = ">" if fmt == "binary_big_endian" else "<"
    if fmt == "ascii":
        if leading_element:
            out += b"1.5 3\n2.5 4\n"
        rows = np.stack([cols[nm] for nm in names], 1).astype(np.float64)
        out += "".join(" ".join(repr(float(v)) for v in r) + "\n" for r in rows).encode()
    else:
        if leading_element:
            out += struct.pack(order + "fBfB", 1.5, 3, 2.5, 4)
        rec = np.empty(n, [(nm, order + dtype) for nm in names])
        for nm in names:
            rec[nm] = cols[nm]
        out += rec.tobytes()
    path.write_bytes(out)
    return path


@pytest.mark.parametrize("degree", [0, 1, 3])
@pytest.mark.parametrize("fmt, dtype", [("binary_little_endian", "f4"), ("binary_big_endian", "f4"),
                                        ("binary_little_endian", "f8"), ("ascii", "f8")])
def test_ply_from_other_tools(tmp_path, degree, fmt, dtype):
    a = make_asset(20, degree)
    b = read_ply(write_foreign_ply(tmp_path / "o.ply", a, fmt=fmt, dtype=dtype), axes="blender")  # as it is
    assert b.sh_degree == degree
    assert_assets_equal(a, b)  # float32 -> double -> float32 is exact


def test_read_write_gaussians_dispatch(tmp_path):
    a = make_asset(5, 1)
    assert_assets_equal(a, read_gaussians(write_gaussians(tmp_path / "a.PLY", a, axes="blender")))
    assert read_gaussians(write_gaussians(tmp_path / "a.splat", a)).sh_degree == 0
    with pytest.raises(ValueError, match="expected .ply or .splat"):
        write_gaussians(tmp_path / "a.obj", a)


def test_splat_tiny_scale_survives(tmp_path):
    a = make_asset(4, 0)
    a.scales_log[0] = -200.0  # exp underflows to 0 in float32
    b = read_splat(write_splat(tmp_path / "t.splat", a))
    assert np.all(np.isfinite(b.scales_log)) and b.scales_log.min() < -80


def test_empty_asset_round_trip(tmp_path):
    a = make_asset(0, 2)
    assert_assets_equal(a, read_ply(write_ply(tmp_path / "e.ply", a)))
    assert len(read_splat(write_splat(tmp_path / "e.splat", a))) == 0


# --- .splat ---------------------------------------------------------------------------------

@pytest.mark.parametrize("degree", [0, 3])
def test_splat_round_trip_within_quantisation(tmp_path, degree):
    a = make_asset(200, degree)
    path = write_splat(tmp_path / "a.splat", a, axes="blender")   # as given: compared value for value
    assert path.stat().st_size == 200 * 32
    b = read_splat(path, axes="blender")
    assert b.sh_degree == 0 and len(b) == 200
    order = asset_io.splat_order(a)
    np.testing.assert_array_equal(b.means, a.means[order])
    np.testing.assert_allclose(b.scales_log, a.scales_log[order], atol=1e-5)
    np.testing.assert_allclose(b.rgb, a.rgb[order], atol=0.5 / 255 + 1e-6)
    np.testing.assert_allclose(b.opacity, a.opacity[order], atol=0.5 / 255 + 1e-6)
    # uint8 quaternions: each component within 0.5/128 of the normalised one (sign kept)
    np.testing.assert_allclose(b.quats, a.quats_normalized[order], atol=0.5 / 128 + 1e-6)
    # a read splat writes again with the same positions and colours (re-sorting may reorder ties)
    c = read_splat(write_splat(tmp_path / "b.splat", b, axes="blender"), axes="blender")
    def colours(x):
        return {tuple(m): tuple(rgb) for m, rgb in zip(x.means.tolist(), np.round(x.rgb * 255).tolist())}
    assert colours(c) == colours(b)


def test_splat_record_layout_and_sort_order(tmp_path):
    a = make_asset(100, 0)
    data = write_splat(tmp_path / "a.splat", a).read_bytes()
    a = to_axes(a, "3dgs")    # the file's axes (the 3DGS convention by default)
    rec = np.frombuffer(data, asset_io.SPLAT_RECORD)
    pos = np.frombuffer(data, "<f4").reshape(100, 8)[:, :3]
    np.testing.assert_array_equal(pos, rec["position"])
    volume = np.prod(rec["scale"].astype(np.float64), axis=1)
    alpha = rec["rgba"][:, 3].astype(np.float64)
    hi, lo = volume * (alpha + 0.5) / 255 * (1 + 1e-5), volume * (alpha - 0.5) / 255
    key = -np.exp(a.scales_log.astype(np.float64).sum(1)) * a.opacity
    assert np.all(np.diff(key[asset_io.splat_order(a)]) >= 0)
    # descending importance in the file, up to the alpha byte's rounding
    assert np.all(lo[1:] <= hi[:-1])
    # first record is the most important Gaussian
    best = int(np.argmin(key))
    np.testing.assert_array_equal(rec["position"][0], a.means[best])
    np.testing.assert_allclose(rec["scale"][0], np.exp(a.scales_log[best]), rtol=1e-6)
    q = a.quats[best] / np.linalg.norm(a.quats[best])
    np.testing.assert_array_equal(rec["rot"][0], np.clip(np.round(q * 128 + 128), 0, 255))
    np.testing.assert_array_equal(rec["rgba"][0, 3], np.round(a.opacity[best] * 255))


# --- errors ---------------------------------------------------------------------------------

def one_line_error(fn, *args) -> str:
    with pytest.raises(ValueError) as e:
        fn(*args)
    msg = str(e.value)
    assert "\n" not in msg and msg
    return msg


def test_missing_file(tmp_path):
    assert "not found" in one_line_error(read_ply, tmp_path / "nope.ply")
    assert "not found" in one_line_error(read_splat, tmp_path / "nope.splat")
    assert "not a file" in one_line_error(read_ply, tmp_path)


def test_garbage(tmp_path):
    p = tmp_path / "g.ply"
    p.write_bytes(np.random.default_rng(0).bytes(1000))
    assert "not a PLY file" in one_line_error(read_ply, p)
    p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty floot x\nend_header\n")
    assert "bad PLY header line 4" in one_line_error(read_ply, p)
    p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n")
    assert "end_header" in one_line_error(read_ply, p)
    p.write_bytes(b"")
    assert "not a PLY file" in one_line_error(read_ply, p)
    s = tmp_path / "g.splat"
    s.write_bytes(b"x" * 33)
    assert "multiple of 32" in one_line_error(read_splat, s)
    s.write_bytes(np.full(8, np.nan, "<f4").tobytes())
    assert "not a .splat file" in one_line_error(read_splat, s)
    assert "PLY file" in one_line_error(read_splat, write_ply(tmp_path / "x.ply", make_asset(2, 0)))


def test_truncated_ply(tmp_path):
    p = write_ply(tmp_path / "t.ply", make_asset(10, 2))
    p.write_bytes(p.read_bytes()[:-5])
    msg = one_line_error(read_ply, p)
    assert "truncated" in msg and "10 vertices" in msg
    a = write_foreign_ply(tmp_path / "t.txt.ply", make_asset(4, 0), fmt="ascii", dtype="f8")
    a.write_text("\n".join(a.read_text().splitlines()[:-1]) + "\n")
    assert "truncated" in one_line_error(read_ply, a)


def test_mesh_ply_is_not_a_splat(tmp_path):
    p = tmp_path / "mesh.ply"
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
              "property float y\nproperty float z\nproperty uchar red\nproperty uchar green\n"
              "property uchar blue\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n")
    body = b"".join(struct.pack("<fffBBB", i, 0, 0, 255, 0, 0) for i in range(3))
    p.write_bytes(header.encode() + body + struct.pack("<Biii", 3, 0, 1, 2))
    msg = one_line_error(read_ply, p)
    assert "not a Gaussian splat file" in msg and "mesh" in msg and "f_dc_0" in msg


def test_other_foreign_plys(tmp_path):
    p = tmp_path / "c.ply"
    p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement chunk 1\nproperty float min_x\n"
                  b"element vertex 1\nproperty uint packed_position\nend_header\n" + bytes(8))
    assert "compressed" in one_line_error(read_ply, p)
    p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement face 0\n"
                  b"property list uchar int vertex_indices\nend_header\n")
    assert "no 'vertex' element" in one_line_error(read_ply, p)
    a = make_asset(3, 1)
    q = write_foreign_ply(tmp_path / "k.ply", a, shuffle=False, extra=False, leading_element=False)
    q.write_bytes(q.read_bytes().replace(b"property float f_rest_8\n", b"property float f_rest_x\n"))
    assert "f_rest" in one_line_error(read_ply, q)


# --- atomic writes --------------------------------------------------------------------------

@pytest.mark.parametrize("writer", [write_ply, write_splat])
def test_failing_write_leaves_nothing_behind(tmp_path, monkeypatch, writer):
    target = tmp_path / ("a" + (".ply" if writer is write_ply else ".splat"))

    def disk_full(f, records):
        f.write(b"half a file")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(asset_io, "_write_array", disk_full)
    with pytest.raises(NoSpace, match="no space left on the disk of"):   # one line, the old file kept
        writer(target, make_asset(10, 1))
    assert list(tmp_path.iterdir()) == []

    target.write_bytes(b"old contents")
    with pytest.raises(NoSpace):
        writer(target, make_asset(10, 1))
    assert target.read_bytes() == b"old contents"
    assert list(tmp_path.iterdir()) == [target]

    monkeypatch.undo()
    writer(target, make_asset(10, 1))
    assert len(read_gaussians(target)) == 10
    assert list(tmp_path.iterdir()) == [target]


def test_write_rejects_non_asset(tmp_path):
    with pytest.raises(TypeError):
        write_ply(tmp_path / "a.ply", {"means": np.zeros((1, 3))})
    assert list(tmp_path.iterdir()) == []


def test_million_gaussians_write_fast(tmp_path):
    import time
    n = 1_000_000
    rng = np.random.default_rng(0)
    a = GaussianAsset(rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.normal(size=(n, 4)),
                      rng.normal(size=n), rng.normal(size=(n, 3)))
    t = time.perf_counter()
    p = write_ply(tmp_path / "big.ply", a)
    elapsed = time.perf_counter() - t
    assert p.stat().st_size > n * 17 * 4
    assert elapsed < 2.0, f"writing 1M degree-0 Gaussians took {elapsed:.2f} s"
