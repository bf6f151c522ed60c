"""A batch's inputs and its folder's manifest (no bpy, no torch).

Inputs are files, folders (searched recursively for supported mesh files), glob patterns and
list files (``@list.txt``, or any ``.txt`` / ``.lst`` input: one input per line, relative to the
list's folder, lines starting with ``#`` are comments). A ``.blend`` input may name its object (``shelf.blend:Chair``).

Each object gets a folder name once, recorded in ``OUT/batch.json``; names stay the same on every
rerun, and identical file names in different folders get their parent folders' names in front.
"""
from __future__ import annotations

from dataclasses import dataclass
import glob
import json
import os
from pathlib import Path
import re
import secrets

from ..assets.meshfiles import SUPPORTED_MESH_EXTENSIONS, split_blend_object
from ..fileio import atomic_write_text

LIST_SUFFIXES = (".txt", ".lst")
MANIFEST = "batch.json"
OBJECTS_DIR = "objects"
FORMAT_VERSION = 1


class BatchInputError(ValueError):
    """The batch cannot start (no inputs, a typo in a path, another batch's folder)."""


@dataclass(frozen=True)
class Item:
    """One object of the batch: ``source`` an absolute file path, ``blend_object`` the object
    of a .blend file (None: all of it); ``problem`` set when it cannot be scanned at all."""
    source: str
    blend_object: str | None = None
    problem: str | None = None

    @property
    def key(self) -> str:
        """The batch's name for the input, and what the scan's ``object`` takes."""
        return self.source + (f":{self.blend_object}" if self.blend_object else "")


def _problem(path: Path) -> str | None:
    ext = path.suffix.lower()
    if ext not in SUPPORTED_MESH_EXTENSIONS:
        return (f"unsupported file type {ext or '(none)'!r}; convert it to one of "
                f"{', '.join(SUPPORTED_MESH_EXTENSIONS)}")
    if not path.is_file():
        return "file not found; check the path"
    if path.stat().st_size == 0:
        return "empty file (0 bytes): it contains no mesh; export the model again"
    return None


def _item(spec: str, base: Path | None = None) -> Item:
    path_s, obj = split_blend_object(spec)
    path = Path(os.path.expanduser(path_s))
    if base is not None and not path.is_absolute():
        path = base / path
    path = Path(os.path.abspath(path))
    return Item(str(path), obj, _problem(path))


def _folder_items(folder: Path) -> list[Item]:
    found = []
    for root, dirs, files in os.walk(folder, followlinks=True):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        found += [Path(root) / f for f in sorted(files)
                  if not f.startswith(".") and Path(f).suffix.lower() in SUPPORTED_MESH_EXTENSIONS]
    return [_item(str(p)) for p in found]


def _list_items(listfile: Path, seen: set) -> list[Item]:
    if listfile in seen:
        raise BatchInputError(f"list file {listfile} includes itself")
    seen = seen | {listfile}
    items = []
    for line in listfile.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            items += _expand_one(line, listfile.parent, seen, from_list=True)
    return items


def _expand_one(spec: str, base: Path | None, seen: set, from_list: bool = False) -> list[Item]:
    raw = spec[1:] if spec.startswith("@") else spec
    path_s, _ = split_blend_object(raw)
    path = Path(os.path.expanduser(path_s))
    if base is not None and not path.is_absolute():
        path = base / path
    if spec.startswith("@") or (path.suffix.lower() in LIST_SUFFIXES and path.is_file()):
        if not path.is_file():
            raise BatchInputError(f"list file {path} not found")
        return _list_items(path.resolve(), seen)
    if path.is_dir():
        return _folder_items(path)
    if any(c in path_s for c in "*?["):
        matches = sorted(glob.glob(str(path), recursive=True))
        items = []
        for m in matches:
            mp = Path(m)
            if mp.is_dir():
                items += _folder_items(mp)
            elif mp.suffix.lower() in SUPPORTED_MESH_EXTENSIONS:
                items.append(_item(m))
        if not items and not from_list:
            raise BatchInputError(f"no mesh files match {spec!r} (supported: {', '.join(SUPPORTED_MESH_EXTENSIONS)})")
        return items
    if not path.exists() and not from_list:  # a typo on the command line: stop before any work
        raise BatchInputError(f"input {spec!r} not found: give mesh files, folders, glob patterns or list files")
    return [_item(raw, base)]


def expand_inputs(specs: list[str]) -> list[Item]:
    """The batch's objects in input order, each once. A missing path on the command line or a
    pattern matching nothing raises BatchInputError; a bad entry of a list file, an unsupported
    or empty file becomes an Item with a ``problem`` (an error row; the batch goes on)."""
    if not specs:
        raise BatchInputError("no inputs: give mesh files, folders, glob patterns or list files")
    items: dict[str, Item] = {}
    for spec in specs:
        for it in _expand_one(os.fspath(spec), None, set()):
            items.setdefault(it.key, it)
    if not items:
        raise BatchInputError(f"no mesh files found in {', '.join(map(str, specs))} (supported: "
                              f"{', '.join(SUPPORTED_MESH_EXTENSIONS)})")
    return list(items.values())


def _slug(text: str) -> str:
    s = re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("._-")
    return s[:80] or "object"


def _candidate_names(item: Item) -> list[str]:
    """The file's stem, then with more and more parent folders in front, then with its type."""
    p = Path(item.source)
    stem = p.stem + (f"-{item.blend_object}" if item.blend_object else "")
    parents = [q.name for q in p.parents if q.name][:4]
    names = [_slug(stem)] + [_slug("-".join(reversed(parents[:k])) + "-" + stem) for k in range(1, len(parents) + 1)]
    return names + [_slug(f"{names[-1]}-{p.suffix.lstrip('.').lower()}")]


def assign_names(items: list[Item], known: dict[str, str]) -> dict[str, str]:
    """key -> folder name for every item: names already in ``known`` (the manifest) are kept,
    new items get the first free candidate name (never one another item holds)."""
    names = dict(known)
    taken = set(names.values())
    for it in items:
        if it.key in names:
            continue
        cands = _candidate_names(it)
        name = next((c for c in cands if c not in taken), None)
        k = 2
        while name is None:
            name = f"{cands[0]}-{k}" if f"{cands[0]}-{k}" not in taken else None
            k += 1
        names[it.key] = name
        taken.add(name)
    return names


def read_manifest(out: Path) -> dict | None:
    p = out / MANIFEST
    if not p.exists():
        return None
    try:
        m = json.loads(p.read_text())
        if not isinstance(m, dict) or "config" not in m or "objects" not in m:
            raise ValueError
    except (ValueError, OSError):
        raise BatchInputError(f"{p} is not an Auto3R batch manifest; choose another --out") from None
    return m


def open_manifest(out: Path, config: dict, items: list[Item], write: bool = True) -> dict:
    """The batch folder's manifest: created, or checked against the settings it was made with
    (a batch folder holds scans made one way) and extended with new objects (``write=False``:
    the same checks and names, nothing written)."""
    m = read_manifest(out)
    if m is None:
        if out.exists() and any(out.iterdir()):
            raise BatchInputError(f"{out} is not empty and holds no batch; choose an empty or new --out")
        m = {"format_version": FORMAT_VERSION, "id": secrets.token_hex(8), "config": config, "objects": {}}
    elif m["config"] != config:
        diff = [k for k in sorted(set(config) | set(m["config"])) if config.get(k) != m["config"].get(k)]
        shown = ", ".join(f"{k} {m['config'].get(k)!r} there, {config.get(k)!r} now" for k in diff[:3])
        raise BatchInputError(f"{out} holds a batch made with other scan settings ({shown}); rerun it with "
                              f"its settings or choose another --out")
    m.setdefault("id", secrets.token_hex(8))   # Ray tasks recognise shared storage by it
    names = assign_names(items, m["objects"])
    m["objects"] = names
    if write:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / MANIFEST, json.dumps(m, indent=1))
    return m
