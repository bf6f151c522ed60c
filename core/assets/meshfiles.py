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
