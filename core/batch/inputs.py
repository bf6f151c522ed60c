"""A batch's inputs and its folder's manifest (no bpy, no torch).

Inputs are files, folders (searched recursively for supported mesh files), glob patterns and
list files (``@list.txt``, or any ``.txt`` / ``.lst`` input: one input per line, relative to the
list's folder, lines starting with ``#`` are comments). A ``.blend`` input may name its object (``shelf.blend:Chair``).
Outputs are not inputs: a folder search leaves out the batch's own folder and any folder holding a
batch (``batch.json``) or a scan (``metrics.json``); a link to a folder is followed once (a link
back up, ``props/again -> props``, is not followed at all), and a file reached by two paths is
one object, named by the first.

Each object gets a folder name once, recorded in ``OUT/batch.json``; names stay the same on every
rerun, and identical file names in different folders get their parent folders' names in front.
"""
from __future__ import annotations

from dataclasses import dataclass
import fnmatch
import glob
import json
import os
from pathlib import Path
import re
import secrets
from typing import Callable

from ..assets.meshfiles import SUPPORTED_MESH_EXTENSIONS, split_blend_object
from ..fileio import atomic_write_text
from ..folderlock import LOCK_NAME

LIST_SUFFIXES = (".txt", ".lst")
MANIFEST = "batch.json"
SCAN_METRICS = "metrics.json"          # a folder holding it holds a scan: an output, not an input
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


def _inside(path: str, folder: str) -> bool:
    try:
        return os.path.commonpath([path, folder]) == folder
    except ValueError:          # (Windows) on another drive
        return False


class _Search:
    """One expansion's folder rules: the batch's own folder (``out``) and folders holding a batch
    or a scan are outputs, not inputs; a folder reached again (a link back up, two links to one
    folder) is searched once. ``on_skip(path, why)`` hears of each skipped folder once."""

    def __init__(self, out=None, on_skip: Callable[[Path, str], None] | None = None):
        self.out = os.path.realpath(os.path.expanduser(os.fspath(out))) if out is not None else None
        self.on_skip = on_skip
        self.told: set[str] = set()

    def skip_reason(self, folder: Path) -> str | None:
        if self.out is not None and _inside(os.path.realpath(folder), self.out):
            return "this batch's output"
        if (folder / MANIFEST).is_file():
            return "holds a batch"
        if (folder / SCAN_METRICS).is_file():
            return "holds a scan"
        return None

    def skip(self, folder: Path, why: str) -> None:
        if self.on_skip is not None and str(folder) not in self.told:
            self.told.add(str(folder))
            self.on_skip(folder, why)

    def walk(self, folder: Path, seen: dict | None = None):
        """(folder, its file names) for ``folder`` and its subfolders, depth first in name order,
        leaving out hidden names, skipped folders and folders searched already (by real path)."""
        seen = {} if seen is None else seen
        real = os.path.realpath(folder)
        why = f"the same folder as {seen[real]}, searched already" if real in seen else self.skip_reason(folder)
        if why:
            self.skip(folder, why)
            return
        seen[real] = folder
        try:
            entries = sorted((e.name, e.is_dir()) for e in os.scandir(folder) if not e.name.startswith("."))
        except OSError:                 # unreadable: as os.walk, nothing from it
            return
        yield folder, [n for n, is_dir in entries if not is_dir]
        for n, is_dir in entries:
            if is_dir:
                yield from self.walk(folder / n, seen)


def _magic(text: str) -> bool:
    return any(c in text for c in "*?[")


def _is_mesh(name: str) -> bool:
    return Path(name).suffix.lower() in SUPPORTED_MESH_EXTENSIONS


def _folder_items(folder: Path, search: _Search) -> list[Item]:
    return [_item(str(root / f)) for root, files in search.walk(folder) for f in files if _is_mesh(f)]


def _match(pattern: tuple, parts: tuple) -> bool:
    """Path components ``parts`` against glob components (``**``: any number of folders)."""
    if not pattern:
        return not parts
    if pattern[0] == "**":
        return _match(pattern[1:], parts) or (bool(parts) and _match(pattern, parts[1:]))
    return bool(parts) and fnmatch.fnmatch(parts[0], pattern[0]) and _match(pattern[1:], parts[1:])


def _glob_items(path: Path, search: _Search) -> list[Item]:
    """The mesh files a pattern matches (a matched folder: the mesh files in it); ``**`` searches
    the folders below with the folder rules (links followed once), not glob's."""
    parts = path.parts
    if "**" in parts:
        k = next(i for i, p in enumerate(parts) if _magic(p))
        base, pattern = Path(*parts[:k]) if k else Path("."), parts[k:]
        files = []
        for root, names in search.walk(base):
            rel = Path(os.path.relpath(root, base)).parts
            files += [root / f for f in names if _is_mesh(f)
                      and any(_match(pattern, (rel + (f,))[:j]) for j in range(len(rel) + 2))]
        return [_item(str(p)) for p in sorted(files, key=str)]
    items = []
    for m in sorted(glob.glob(str(path))):
        mp = Path(m)
        if mp.is_dir():
            items += _folder_items(mp, search)
        elif _is_mesh(m):
            why = search.skip_reason(mp.parent)
            if why:
                search.skip(mp.parent, why)
            else:
                items.append(_item(m))
    return items


def _list_items(listfile: Path, seen: set, search: _Search) -> list[Item]:
    if listfile in seen:
        raise BatchInputError(f"list file {listfile} includes itself")
    seen = seen | {listfile}
    items = []
    for line in listfile.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            items += _expand_one(line, listfile.parent, seen, search, from_list=True)
    return items


def _expand_one(spec: str, base: Path | None, seen: set, search: _Search, from_list: bool = False) -> list[Item]:
    raw = spec[1:] if spec.startswith("@") else spec
    path_s, _ = split_blend_object(raw)
    path = Path(os.path.expanduser(path_s))
    if base is not None and not path.is_absolute():
        path = base / path
    if spec.startswith("@") or (path.suffix.lower() in LIST_SUFFIXES and path.is_file()):
        if not path.is_file():
            raise BatchInputError(f"list file {path} not found")
        return _list_items(path.resolve(), seen, search)
    if path.is_dir():
        return _folder_items(path, search)
    if _magic(path_s):
        items = _glob_items(path, search)
        if not items and not from_list:
            raise BatchInputError(f"no mesh files match {spec!r} (supported: {', '.join(SUPPORTED_MESH_EXTENSIONS)})")
        return items
    if not path.exists() and not from_list:  # a typo on the command line: stop before any work
        raise BatchInputError(f"input {spec!r} not found: give mesh files, folders, glob patterns or list files")
    return [_item(raw, base)]


def expand_inputs(specs: list[str], out=None, on_skip: Callable[[Path, str], None] | None = None) -> list[Item]:
    """The batch's objects in input order, each once (by the file's real path; the first path
    seen names it). Folders are searched without ``out`` (the batch's folder), folders holding
    a batch or a scan, and any folder twice; ``on_skip(folder, why)`` hears of each of those
    once. A missing path on the command line or a pattern matching nothing raises
    BatchInputError; a bad entry of a list file, an unsupported or empty file becomes an Item
    with a ``problem`` (an error row; the batch goes on)."""
    if not specs:
        raise BatchInputError("no inputs: give mesh files, folders, glob patterns or list files")
    search = _Search(out, on_skip)
    items: dict[tuple, Item] = {}
    for spec in specs:
        for it in _expand_one(os.fspath(spec), None, set(), search):
            items.setdefault((os.path.realpath(it.source), it.blend_object), it)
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
        if out.exists() and any(p.name != LOCK_NAME for p in out.iterdir()):   # the batch's lock comes first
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
