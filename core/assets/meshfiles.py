"""The mesh files a scan reads, checked without Blender (the batch driver never imports bpy).

A ``.blend`` input may name one of its objects: ``shelf.blend:Chair`` (the part after the last
colon, so Windows drive letters are safe); without a name every mesh object of the file's
scenes is scanned together, as the other importers join a file's meshes.
"""
from __future__ import annotations

import os
from pathlib import Path

#: File types the scan imports, extension -> human-readable name.
SUPPORTED_MESH_EXTENSIONS = {
    ".obj": "Wavefront OBJ (with its MTL textures)",
    ".glb": "glTF binary",
    ".gltf": "glTF",
    ".ply": "PLY mesh",
    ".stl": "STL",
    ".fbx": "FBX",
    ".off": "OFF (Geomview; CGAL's and Princeton's meshes)",
    ".blend": "Blender file (file.blend:Object names one object)",
}


def split_blend_object(spec: str) -> tuple[str, str | None]:
    """``"a/shelf.blend:Chair"`` -> ``("a/shelf.blend", "Chair")``; anything else -> ``(spec, None)``."""
    head, sep, name = spec.rpartition(":")
    if sep and head.lower().endswith(".blend") and name and not name.startswith(("\\", "/")):
        return head, name
    return spec, None


def check_mesh_path(path: str | os.PathLike) -> Path:
    """ValueError unless ``path`` is an existing, non-empty file of a supported type (a
    ``.blend:Object`` suffix is not part of the path: split it off first)."""
    path = Path(os.fspath(path)).expanduser()
    ext = path.suffix.lower()
    if ext not in SUPPORTED_MESH_EXTENSIONS:
        raise ValueError(f"cannot import {path.name!r}: unsupported file type {ext or '(none)'!r}; "
                         f"convert it to one of {', '.join(SUPPORTED_MESH_EXTENSIONS)}")
    if not path.is_file():
        raise ValueError(f"mesh file {str(path)!r} not found; check the path")
    if path.stat().st_size == 0:  # importers differ on an empty file (5.3's OBJ reader cannot mmap it)
        raise ValueError(f"{path.name!r} is empty (0 bytes): it contains no mesh; export the model again")
    return path


def read_off(path: str | os.PathLike):
    """(vertices N x 3 float64, faces: a list of index lists) of an ASCII OFF file (also COFF and
    NOFF: colours and normals after a vertex's coordinates or a face's indices are skipped).
    ValueError, saying what is wrong, for anything else."""
    import numpy as np
    path = Path(path)
    try:
        text = path.read_text(errors="strict")
    except UnicodeDecodeError:
        raise ValueError(f"{path.name!r} is not an ASCII OFF file (binary OFF is not read); "
                         f"save it as ASCII OFF, OBJ or PLY") from None
    lines = [t for t in (ln.split("#")[0].split() for ln in text.splitlines()) if t]
    if not lines or not lines[0][0].upper().endswith("OFF"):
        raise ValueError(f"{path.name!r} does not start with an OFF header; check the file is an OFF mesh")
    head, body = (lines[0][1:], lines[1:]) if len(lines[0]) > 1 else ((lines[1], lines[2:]) if len(lines) > 1 else ([], []))
    try:
        nv, nf = int(head[0]), int(head[1])
        verts = np.array([[float(x) for x in t[:3]] for t in body[:nv]], dtype=np.float64).reshape(-1, 3)
        faces = [[int(x) for x in t[1:1 + int(t[0])]] for t in body[nv:nv + nf]]
    except (ValueError, IndexError):
        raise ValueError(f"{path.name!r}: a malformed OFF header, vertex or face; check the file") from None
    if len(verts) != nv or len(faces) != nf or any(i < 0 or i >= nv for f in faces for i in f):
        raise ValueError(f"{path.name!r} is cut short or has a face index out of range "
                         f"({len(verts)} of {nv} vertices, {len(faces)} of {nf} faces read); check the file")
    return verts, faces
