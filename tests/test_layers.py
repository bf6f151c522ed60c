"""Layers that read one way: no import circle inside core/ (every import, function-level ones too,
at module granularity), and no function over 80 lines in product code but commented numba kernels.

Import edges: ``import a.b`` -> module a.b; ``from a import b`` -> a.b when that is a module, else
a (its ``__init__``); relative imports resolved in the importing package; ``importlib.import_module``
with a literal name counts too (a computed name cannot be followed)."""
from __future__ import annotations

import ast
from pathlib import Path
import re
import textwrap

ROOT = Path(__file__).resolve().parents[1]
PRODUCT = [ROOT / "__init__.py", ROOT / "blender_cli.py"] + [
    p for folder in ("core", "auto3r_addon", "operators", "panels") for p in sorted((ROOT / folder).rglob("*.py"))]
MAX_LINES = 80


def _modules(root: Path, package: str, folder: str) -> dict[str, Path]:
    """{dotted module name: path} for every .py under ``root / folder``; ``root`` is package ``package``."""
    out = {}
    for p in sorted((root / folder).rglob("*.py")):
        parts = [package, *p.relative_to(root).with_suffix("").parts]
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


def import_graph(root: Path, package: str = "auto3r", folder: str = "core") -> dict[str, dict[str, int]]:
    """{module: {imported module inside ``folder``: line of the first such import}}."""
    mods = _modules(root, package, folder)
    graph = {}
    for name, path in mods.items():
        pkg = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]

        def absolute(module: str | None, level: int) -> str:
            if not level:
                return module or ""
            return ".".join(pkg[:len(pkg) - level + 1] + ([module] if module else []))

        edges: dict[str, int] = {}

        def add(target: str, line: int) -> None:
            if target in mods and target != name:
                edges.setdefault(target, line)

        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    add(alias.name, node.lineno)
            elif isinstance(node, ast.ImportFrom):
                base = absolute(node.module, node.level)
                for alias in node.names:
                    add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in mods else base, node.lineno)
            elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None))
                  == "import_module" and node.args and isinstance(node.args[0], ast.Constant)
                  and isinstance(node.args[0].value, str)):
                target = node.args[0].value
                level = len(target) - len(target.lstrip("."))
                add(absolute(target[level:] or None, level), node.lineno)
        graph[name] = edges
    return graph


def import_cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """One cycle [a, b, ..., a] per strongly connected component of more than one module."""
    index, low, stack, on_stack, comps = {}, {}, [], set(), []

    def visit(v):  # Tarjan; core/ is a few dozen modules, recursion is fine
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    cycles = []
    for comp in comps:   # the shortest way from the component's first module back to it
        start = min(comp)
        paths, frontier, back = {start: [start]}, [start], None
        while back is None:
            nxt = []
            for v in frontier:
                for w in sorted(graph[v]):
                    if w == start and back is None:
                        back = paths[v] + [start]
                    elif w in comp and w not in paths:
                        paths[w] = paths[v] + [w]
                        nxt.append(w)
            frontier = nxt
        cycles.append(back)
    return sorted(cycles)


def _describe(cycle: list[str], graph) -> str:
    return " -> ".join(cycle) + "\n" + "\n".join(
        f"    {a} imports {b} (line {graph[a][b]})" for a, b in zip(cycle, cycle[1:]))


def test_core_has_no_import_cycle():
    graph = import_graph(ROOT)
    assert len(graph) > 40 and graph["auto3r.core.scan.loop"], "the walker found no core modules or imports"
    cycles = import_cycles(graph)
    assert not cycles, "import circles inside core/ (move what both sides use below both):\n" + "\n".join(
        _describe(c, graph) for c in cycles)


def test_cycle_finder_sees_a_circle(tmp_path):
    """The walker is real: a circle through a function-level relative import and a package's
    ``__init__`` is found, and a one-way chain is not."""
    files = {
        "core/__init__.py": "",
        "core/a.py": "from .b import f\n",
        "core/b.py": "def f():\n    from .pkg import g\n    return g\n",
        "core/pkg/__init__.py": "from ..c import h as g\n",
        "core/c.py": "import importlib\n\ndef h():\n    return importlib.import_module('auto3r.core.a')\n",
        "core/d.py": "from . import c\nfrom .pkg import sub\n",
        "core/pkg/sub.py": "import numpy\n",
    }
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    graph = import_graph(tmp_path)
    assert graph["auto3r.core.d"] == {"auto3r.core.c": 1, "auto3r.core.pkg.sub": 2}
    assert import_cycles(graph) == [["auto3r.core.a", "auto3r.core.b", "auto3r.core.pkg", "auto3r.core.c",
                                     "auto3r.core.a"]]
    (tmp_path / "core/c.py").write_text("def h():\n    return 1\n")
    assert import_cycles(import_graph(tmp_path)) == []


# --- function length ---------------------------------------------------------------------------

def _is_numba(fn: ast.FunctionDef) -> bool:
    return any(re.search(r"\b(njit|numba|nb\.jit|jit)\b", ast.unparse(d)) for d in fn.decorator_list)


def _has_reason(fn: ast.FunctionDef, lines: list[str]) -> bool:
    """A '# numba kernel, <why it stays whole>' comment right above the decorators."""
    first = min([d.lineno for d in fn.decorator_list] + [fn.lineno])
    above = []
    for line in reversed(lines[:first - 1]):
        if not line.strip().startswith("#"):
            break
        above.append(line)
    return any(re.search(r"numba kernel\W+\w+", line) for line in above)


def long_functions(source: str, where: str = "<source>") -> list[str]:
    """'where:line name (N lines)' for each function longer than MAX_LINES that is not an exempt
    numba kernel."""
    lines = source.splitlines()
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            n = node.end_lineno - node.lineno + 1
            if n > MAX_LINES and not (_is_numba(node) and _has_reason(node, lines)):
                out.append(f"{where}:{node.lineno} {node.name} ({n} lines)")
    return out


def test_no_function_over_80_lines_in_product_code():
    offenders = [x for p in PRODUCT for x in long_functions(p.read_text(encoding="utf-8"), str(p.relative_to(ROOT)))]
    assert not offenders, (f"functions over {MAX_LINES} lines (split them; a numba kernel may stay whole "
                           "with a '# numba kernel, <why>' comment above it):\n" + "\n".join(offenders))


def test_length_check_exempts_only_commented_numba_kernels():
    body = "".join(f"    x{i} = {i}\n" for i in range(MAX_LINES))   # def + 80 lines = 81
    plain = f"def f():\n{body}"
    kernel = f"@nb.njit(parallel=True)\ndef k():\n{body}"
    reasoned = "# numba kernel, one pass over the tiles\n" + kernel
    assert long_functions(plain) == ["<source>:1 f (81 lines)"]
    assert long_functions(kernel) == ["<source>:2 k (81 lines)"]
    assert long_functions(reasoned) == []
    assert long_functions("# numba kernel, but not one\n" + plain) == ["<source>:2 f (81 lines)"]
    assert long_functions(textwrap.dedent(f"def g():\n{''.join(body.splitlines(True)[1:])}")) == []
