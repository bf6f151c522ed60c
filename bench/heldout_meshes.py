"""The second held-out set, ``heldout2``: real meshes from pinned, installable packages.

    .venv/bin/python bench/heldout_meshes.py --out out/heldout2     (writes out/heldout2/NAME.blend)

The first held-out set (bench/holdout_objects.py) is procedural and has become a development set.
These objects are scanned or modelled by people, not built by any generator of ours: a range scan
(armadillo), a CAD assembly (engine), sculpted animals (camel), a game model with painted textures
(spider) and a vertex-coloured model (airplane). They come from two Debian packages and one PyPI
wheel, each pinned by version and SHA-256. Downloads are cached under OUT/downloads/ (``apt-get
download`` and ``pip download``; a file already there with the right hash is used as it is), the
source files are extracted to OUT/src/NAME/, and each object is written as one Blender file,
OUT/NAME.blend: one mesh object, Z up, standing on z = 0 and centred in x and y, in the source's
own units (the scan normalises size), its materials kept and its textures packed. Prints a table
and writes OUT/manifest.json. No setting is ever chosen on these objects (docs/benchmarks.md).
"""
from __future__ import annotations

import argparse
import hashlib
import io
import json
import math
from pathlib import Path
import subprocess
import sys
import tarfile
import zipfile

#: package -> how to fetch it (pinned: version, file name and SHA-256) and its licence
PACKAGES = {
    "assimp-testmodels": dict(
        kind="deb", version="5.2.5~ds0-1", file="assimp-testmodels_5.2.5~ds0-1_all.deb",
        sha256="526f326186000cd6f631ea806128548a7d3d391abd8149fddc5c4c8513e80b8a",
        short="BSD-3-clause", licence="BSD-3-clause (Debian copyright of assimp's test/models/; test/models-nonbsd is excluded)"),
    "libcgal-demo": dict(
        kind="deb", version="5.5.1-2", file="libcgal-demo_5.5.1-2_all.deb",
        sha256="78b09b23d4d6d1bf15552a1060b419ab3fc09918486462faed197e5fc6ac3735",
        short="GPL-3+/LGPL-3+ (CGAL)", licence="shipped with CGAL 5.5.1 (GPL-3+/LGPL-3+; the data files carry no licence of their own)"),
    "pymeshlab": dict(
        kind="pypi", version="2025.7.post1", file="pymeshlab-2025.7.post1-cp311-cp311-manylinux_2_35_x86_64.whl",
        sha256="c3c1b01f101334b14469ace3b004382cd313b80a128f551a1da77e3053f09c30",
        pip_platform=("--platform", "manylinux_2_35_x86_64", "--python-version", "3.11",
                      "--implementation", "cp", "--abi", "cp311"),
        short="GPL-3.0", licence="GPL-3.0 (pymeshlab's LICENSE; tests/sample_meshes are MeshLab's samples)"),
}
ASSIMP = "usr/share/assimp/models/"
CGAL_DATA = "usr/share/doc/libcgal-dev/data.tar.gz"   # a tar inside the .deb's data tar
PML = "pymeshlab-2025.7.post1.data/purelib/pymeshlab/tests/sample_meshes/"

#: object -> where it is in its package, its up axis there, and what it is. ``files``: the main
#: file first (with an OBJ, the MTL and the textures it names). ``up``: the source's up axis
#: ("y": turned to Blender's Z up here; "z": as it is, or already turned by Blender's importer).
OBJECTS = {
    "armadillo": dict(
        package="libcgal-demo", inner=CGAL_DATA, files=("data/meshes/armadillo.off",), up="y",
        what="range scan (the Stanford 3D Scanning Repository's Armadillo): arms and claws occlude the body",
        short="GPL-3+/LGPL-3+ (CGAL); Stanford: research use",
        licence_note="scan: Stanford 3D Scanning Repository, free for research use with credit"),
    "engine": dict(
        package="assimp-testmodels", files=(ASSIMP + "glTF2/2CylinderEngine-glTF-Binary/2CylinderEngine.glb",),
        up="z", what="CAD assembly of a two-cylinder engine (glTF sample model): deep concavities, "
                     "many parts hiding one another, flat-coloured materials",
        short="BSD-3-clause (Debian); upstream CC BY 4.0",
        licence_note="Khronos glTF sample model 2CylinderEngine (Cesium), upstream CC BY 4.0"),
    "camel": dict(
        package="libcgal-demo", inner=CGAL_DATA, files=("data/meshes/camel.off",), up="y",
        what="sculpted animal, closed: four thin legs, a thin neck, the space between the legs"),
    "spider": dict(
        package="assimp-testmodels",
        files=(ASSIMP + "OBJ/spider.obj", ASSIMP + "OBJ/spider.mtl", ASSIMP + "OBJ/SpiderTex.jpg",
               ASSIMP + "OBJ/drkwood2.jpg", ASSIMP + "OBJ/engineflare1.jpg", ASSIMP + "OBJ/wal67ar_small.jpg",
               ASSIMP + "OBJ/wal69ar_small.jpg"),
        up="z", what="game model with painted image textures: eight thin legs, a low-poly body"),
    "airplane": dict(
        package="pymeshlab", files=(PML + "colored_airplane.ply",), up="y",
        what="modelled airplane, closed, per-vertex colours: thin wings and tail planes"),
}


#: CGAL's meshes for the uncertainty networks' training data (``--train-meshes DIR``, then
#: ``python -m auto3r.research uq-data --meshes DIR``): scanned and modelled real meshes, none of
#: them a heldout2 object or a variant of one, and not CGAL's bunny (the benchmark's bunny).
TRAIN_MESHES = (
    "refined_elephant", "diplodocus", "man", "bear", "mannequin-devil", "ChineseDragon-10kv", "lion-head",
    "lion", "bull", "mech-holes-shark", "dino", "homer", "femur", "cow", "triceratops", "mushroom", "bones",
    "elk", "head", "hand", "cactus", "pig", "helmet", "boeing",                     # organic and modelled
    "fandisk", "blade", "cheese", "turbine", "b9_mesh", "anchor_dense", "rotor_small", "couplingdown",
    "pinion", "spool", "knot1", "knot2", "handle", "dragknob", "eight", "blobby")   # CAD and abstract
assert not {Path(f).stem for o in OBJECTS.values() for f in o["files"]} & {*TRAIN_MESHES, "bunny00"}


class FetchError(SystemExit):
    """A download or extraction failed; the message is one line saying what to do."""


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _last_line(text: str) -> str:
    """The last error line of a tool's output (pip's and apt's start with ERROR: / E:)."""
    lines = [ln.strip() for ln in (text or "").splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith(("ERROR:", "E:", "error:"))]
    return (errors or lines or ["no output"])[-1]


def download(package: str, cache: Path) -> Path:
    """The pinned file of ``package`` in ``cache`` (downloaded unless already there with its hash)."""
    spec = PACKAGES[package]
    cache = cache.resolve()
    path = cache / spec["file"]
    if path.exists() and sha256(path) == spec["sha256"]:
        return path
    cache.mkdir(parents=True, exist_ok=True)
    if spec["kind"] == "deb":
        cmd = ["apt-get", "download", f"{package}={spec['version']}"]
        hint = "run 'apt-get update' first (a Debian 12 package list)"
    else:
        cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
               *spec["pip_platform"], "-d", str(cache), f"{package}=={spec['version']}"]
        hint = "check that PyPI is reachable"
    try:
        r = subprocess.run(cmd, cwd=cache, capture_output=True, text=True, timeout=1800)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise FetchError(f"{package} {spec['version']}: could not run {cmd[0]!r} ({e}); "
                         f"or put {spec['file']} into {cache}/ by hand")
    if r.returncode != 0 or not path.exists():
        why = _last_line(r.stderr) if r.returncode else f"no {spec['file']} was written"
        raise FetchError(f"{package} {spec['version']}: download failed ({why}); {hint}, "
                         f"or put {spec['file']} into {cache}/ by hand")
    got = sha256(path)
    if got != spec["sha256"]:
        raise FetchError(f"{package} {spec['version']}: {path} has SHA-256 {got[:16]}..., not the pinned "
                         f"{spec['sha256'][:16]}...; delete it and run again")
    return path


def _deb_data(deb: Path) -> tarfile.TarFile:
    """The data tar of a .deb (an ar archive: debian-binary, control.tar.*, data.tar.*)."""
    raw = deb.read_bytes()
    if not raw.startswith(b"!<arch>\n"):
        raise FetchError(f"{deb.name} is not a Debian package (no ar header); delete it and run again")
    pos = 8
    while pos + 60 <= len(raw):
        name = raw[pos:pos + 16].decode().strip().rstrip("/")
        size = int(raw[pos + 48:pos + 58].decode().strip())
        if name.startswith("data.tar"):
            try:
                return tarfile.open(fileobj=io.BytesIO(raw[pos + 60:pos + 60 + size]))
            except tarfile.ReadError as e:
                raise FetchError(f"{deb.name}: cannot read its {name} ({e})")
        pos += 60 + size + (size & 1)
    raise FetchError(f"{deb.name} has no data.tar member; delete it and run again")


def _tar_member(tar: tarfile.TarFile, name: str, where: str) -> bytes:
    for candidate in (name, "./" + name):
        try:
            f = tar.extractfile(candidate)
        except KeyError:
            continue
        if f is not None:
            return f.read()
    raise FetchError(f"{where} has no {name}: the pinned package changed? delete the download and run again")


def extract(name: str, archive: Path, dest: Path) -> Path:
    """Write object ``name``'s source files from its package's ``archive`` into ``dest``; the main file."""
    spec = OBJECTS[name]
    dest.mkdir(parents=True, exist_ok=True)
    if archive.suffix == ".whl":
        with zipfile.ZipFile(archive) as z:
            names = set(z.namelist())
            files = {m: z.read(m) for m in spec["files"] if m in names}
    else:
        tar = _deb_data(archive)
        if "inner" in spec:
            tar = tarfile.open(fileobj=io.BytesIO(_tar_member(tar, spec["inner"], archive.name)))
        files = {m: _tar_member(tar, m, f"{archive.name}:{spec.get('inner', '')}") for m in spec["files"]}
    missing = [m for m in spec["files"] if m not in files]
    if missing:
        raise FetchError(f"{archive.name} has no {missing[0]}: the pinned package changed? delete it and run again")
    for m, data in files.items():
        (dest / Path(m).name).write_bytes(data)
    return dest / Path(spec["files"][0]).name


def read_off(path: Path):
    """The product's OFF reader (core/assets/meshfiles.py), failing as this script does."""
    from auto3r.core.assets.meshfiles import read_off as read
    try:
        return read(path)
    except ValueError as e:
        raise FetchError(f"{e}; delete {path.parent} and run again")


def _mesh_from(name, verts, faces):
    import bpy
    me = bpy.data.meshes.new(name)
    me.from_pydata([tuple(v) for v in verts.tolist()], [], faces)
    me.validate()
    me.update()
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def _vertex_colour_material(obj) -> None:
    """A Principled BSDF whose base colour is the mesh's colour attribute (the PLY's vertex colours)."""
    from auto3r.auto3r_addon import scene as S
    attrs = obj.data.color_attributes
    if not len(attrs):
        return
    mat, nodes, links, bsdf = S.principled_material(f"{obj.name}_vertex_colour")
    bsdf.inputs["Roughness"].default_value = 0.5
    col = nodes.new("ShaderNodeVertexColor")
    col.layer_name = attrs[0].name
    links.new(col.outputs["Color"], bsdf.inputs["Base Color"])
    obj.data.materials.clear()
    obj.data.materials.append(mat)


def _import_joined(src: Path):
    """Blender's importer (OBJ and glTF come in Z up, PLY as in the file), then every imported mesh
    object baked to world space (instanced data copied) and joined into one; the rest deleted."""
    import bpy
    from mathutils import Matrix
    importer = {".obj": bpy.ops.wm.obj_import, ".ply": bpy.ops.wm.ply_import,
                ".glb": bpy.ops.import_scene.gltf}[src.suffix]
    importer(filepath=str(src))
    meshes = [o for o in bpy.data.objects if o.type == "MESH"]
    for o in meshes:
        mw = o.matrix_world.copy()
        o.parent = None
        if o.data.users > 1:
            o.data = o.data.copy()
        o.data.transform(mw)
        o.matrix_world = Matrix.Identity(4)
    for o in [o for o in bpy.data.objects if o.type != "MESH"]:
        bpy.data.objects.remove(o, do_unlink=True)
    bpy.context.view_layer.update()
    if not meshes:
        raise FetchError(f"{src.name}: no mesh was imported; delete {src.parent} and run again")
    active = max(meshes, key=lambda o: len(o.data.vertices))
    if len(meshes) > 1:
        with bpy.context.temp_override(active_object=active, object=active, selected_objects=meshes,
                                       selected_editable_objects=meshes):
            bpy.ops.object.join()
    return active


def build(name: str, src: Path):
    """Import ``src`` as one mesh object, Z up, on z = 0, centred in x and y (no scaling)."""
    import bpy
    import numpy as np
    from mathutils import Matrix
    from auto3r.auto3r_addon import scene as S
    S.reset_scene()
    if src.suffix == ".off":
        obj = _mesh_from(name, *read_off(src))
    else:
        obj = _import_joined(src)
    obj.name = name
    me = obj.data
    if OBJECTS[name]["up"] == "y":   # (x, y, z) -> (x, -z, y)
        me.transform(Matrix.Rotation(math.pi / 2, 4, "X"))
    co = np.empty(3 * len(me.vertices))
    me.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    lo, hi = co.min(0), co.max(0)
    me.transform(Matrix.Translation((-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2])))
    me.update()
    if src.suffix == ".ply":
        _vertex_colour_material(obj)
    for o in list(bpy.data.objects):
        if o is not obj:
            bpy.data.objects.remove(o, do_unlink=True)
    return obj


def write_train_meshes(dest: Path, cache: Path) -> None:
    """TRAIN_MESHES from the pinned libcgal-demo package, as DIR/NAME.off (checked readable)."""
    tar = _deb_data(download("libcgal-demo", cache))
    inner = tarfile.open(fileobj=io.BytesIO(_tar_member(tar, CGAL_DATA, "libcgal-demo")))
    dest.mkdir(parents=True, exist_ok=True)
    for n in TRAIN_MESHES:
        path = dest / f"{n}.off"
        tmp = dest / f".{n}.tmp.off"
        tmp.write_bytes(_tar_member(inner, f"data/meshes/{n}.off", CGAL_DATA))
        read_off(tmp)
        tmp.replace(path)
    print(f"{len(TRAIN_MESHES)} training meshes in {dest}")


def mesh_stats(obj) -> dict:
    """Triangles, vertices, size; ``open_edges``: edges of one face only once coincident vertices
    are welded (an importer's split normals and UV seams are not holes): 0 for a closed mesh."""
    import numpy as np
    me = obj.data
    me.calc_loop_triangles()
    co = np.empty(3 * len(me.vertices))
    me.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    size = co.max(0) - co.min(0)
    _, weld = np.unique(np.round(co / (1e-6 * float(np.linalg.norm(size)))), axis=0, return_inverse=True)
    weld = weld.reshape(-1)
    loop_vert = np.empty(len(me.loops), dtype=np.int64)
    me.loops.foreach_get("vertex_index", loop_vert)
    start = np.empty(len(me.polygons), dtype=np.int64)
    me.polygons.foreach_get("loop_start", start)
    total = np.empty(len(me.polygons), dtype=np.int64)
    me.polygons.foreach_get("loop_total", total)
    nxt = np.arange(len(me.loops)) + 1
    nxt[start + total - 1] = start                      # each polygon's last loop wraps to its first
    a, b = weld[loop_vert], weld[loop_vert[nxt]]
    keys = np.stack([np.minimum(a, b), np.maximum(a, b)], 1)[a != b]
    _, counts = np.unique(keys, axis=0, return_counts=True)
    images = sorted({n.image.name for m in me.materials if m and m.node_tree
                     for n in m.node_tree.nodes if n.type == "TEX_IMAGE" and n.image})
    return {"triangles": len(me.loop_triangles), "vertices": len(me.vertices), "open_edges": int((counts == 1).sum()),
            "edges": int(len(counts)), "size": [round(float(v), 4) for v in size],
            "materials": len(me.materials), "textures": images}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/heldout2")
    ap.add_argument("--names", default=",".join(OBJECTS), help=f"a comma list of {', '.join(OBJECTS)}")
    ap.add_argument("--train-meshes", metavar="DIR", default=None,
                    help="instead: write the networks' training meshes (TRAIN_MESHES) to DIR/NAME.off")
    args = ap.parse_args(argv)
    if args.train_meshes:
        return write_train_meshes(Path(args.train_meshes), Path(args.out) / "downloads")
    names = [n for n in args.names.split(",") if n]
    for n in names:
        if n not in OBJECTS:
            raise SystemExit(f"unknown heldout2 object {n!r}: use {', '.join(OBJECTS)}")
    root = Path(args.out)
    root.mkdir(parents=True, exist_ok=True)
    archives = {p: download(p, root / "downloads") for p in dict.fromkeys(OBJECTS[n]["package"] for n in names)}

    from auto3r.core import threads
    threads.configure()
    import bpy
    rows = []
    for n in names:
        spec = OBJECTS[n]
        pkg = PACKAGES[spec["package"]]
        src = extract(n, archives[spec["package"]], root / "src" / n)
        obj = build(n, src)
        bpy.ops.file.pack_all()
        stats = mesh_stats(obj)
        path = root / f"{n}.blend"
        tmp = root / f".{n}.tmp.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(tmp.resolve()), compress=True)
        tmp.replace(path)
        licence = pkg["licence"] + (f"; {spec['licence_note']}" if "licence_note" in spec else "")
        rows.append({"name": n, "package": spec["package"], "version": pkg["version"], "kind": pkg["kind"],
                     "licence_short": spec.get("short", pkg["short"]),
                     "archive": pkg["file"], "archive_sha256": pkg["sha256"], "member": spec["files"][0],
                     "file": str(path), "what": spec["what"], "licence": licence, **stats})
        print(f"built {n}: {stats['triangles']} triangles", file=sys.stderr, flush=True)
    old = {}
    mpath = root / "manifest.json"
    if mpath.exists():
        old = {r["name"]: r for r in json.loads(mpath.read_text()).get("objects", [])}
    old.update({r["name"]: r for r in rows})
    objects = [old[n] for n in OBJECTS if n in old]
    tmp = root / ".manifest.tmp.json"
    tmp.write_text(json.dumps({"group": "heldout2", "objects": objects}, indent=1))
    tmp.replace(mpath)
    print(f"{'name':10s} {'source':31s} {'file':30s} {'triangles':>9s} {'open edges':>10s}  licence")
    for r in rows:
        print(f"{r['name']:10s} {r['package'] + '@' + r['version']:31s} {r['file']:30s} {r['triangles']:9d} "
              f"{r['open_edges']:10d}  {r['licence_short']}")
    print(f"manifest: {mpath}")


if __name__ == "__main__":
    main()
