"""The package's import graph: no cycle, and imports inside functions only where they defer on
purpose (the command line, the lazy `reproduce` subpackage, optional or heavy third-party
libraries, deprecated shims)."""

from __future__ import annotations

import ast
import functools
import pathlib

SRC = pathlib.Path(__file__).resolve().parents[1] / "src"
PKG = "jaxcons"

#: Function-local imports of the package's own modules that remain to be lifted, by module
#: (a ratchet: a module may lose them, never gain; a module not listed has none).
REMAINING_LOCAL: dict[str, int] = {}


def _modules() -> dict[str, pathlib.Path]:
    out = {}
    for p in sorted((SRC / PKG).rglob("*.py")):
        parts = list(p.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


MODULES = _modules()


def _target(mod: str, node: ast.ImportFrom | ast.Import) -> list[str]:
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        if node.level:
            base = mod.split(".")
            if not MODULES[mod].name == "__init__.py":
                base = base[:-1]
            base = base[: len(base) - (node.level - 1)]
            pkg = ".".join(base + ([node.module] if node.module else []))
        else:
            pkg = node.module or ""
        names = [f"{pkg}.{a.name}" if f"{pkg}.{a.name}" in MODULES else pkg for a in node.names]
    out = []
    for t in names:
        while t and t not in MODULES and "." in t:
            t = t.rsplit(".", 1)[0]
        if t in MODULES:
            out.append(t)
    return out


def _is_deprecated_shim(fn: ast.AST) -> bool:
    return any(isinstance(n, ast.Name) and n.id == "DeprecationWarning" for n in ast.walk(fn))


def _imports():
    """`(module, target, lineno, local, deferred_on_purpose)` for every import of a package
    module, `local` when inside a function."""
    rows = []
    for mod, path in MODULES.items():
        tree = ast.parse(path.read_text())

        def visit(node, fn):
            for child in ast.iter_child_nodes(node):
                inner = fn
                if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    inner = child
                if isinstance(child, (ast.Import, ast.ImportFrom)):
                    for t in _target(mod, child):
                        on_purpose = fn is not None and (
                            mod.startswith(f"{PKG}._cli")
                            or t.startswith(f"{PKG}.reproduce")
                            or _is_deprecated_shim(fn)
                        )
                        rows.append((mod, t, child.lineno, fn is not None, on_purpose))
                visit(child, inner)

        visit(tree, None)
    return rows


@functools.cache
def imports():
    # parsed when a test asks (not at collection, which every test worker does)
    return _imports()


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found = []

    def strong(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            strong(v)
    return found


def test_no_import_cycle():
    edges: dict[str, set[str]] = {m: set() for m in MODULES}
    for mod, t, _, _, on_purpose in imports():
        # a package's __init__ re-exporting its submodules is not a dependency of theirs on it
        if not on_purpose and t != mod and not t.startswith(mod + "."):
            edges[mod].add(t)
    assert _cycles(edges) == []


def test_function_local_imports_only_on_purpose():
    counts: dict[str, list[int]] = {}
    for mod, _, line, local, on_purpose in imports():
        if local and not on_purpose:
            counts.setdefault(mod, []).append(line)
    grown = {m: lines for m, lines in counts.items() if len(lines) > REMAINING_LOCAL.get(m, 0)}
    assert grown == {}, f"function-local imports of package modules (lift them): {grown}"


def test_the_checker_sees_imports():
    """The analysis itself: it finds the package's top-level imports and classifies a deferred
    command-line import as on purpose."""
    top = {(m, t) for m, t, _, local, _ in imports() if not local}
    assert (f"{PKG}._graph_families", f"{PKG}._graph") in top
    assert any(m.startswith(f"{PKG}._cli") and local and ok for m, _, _, local, ok in imports())
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": set()}) == [["a", "b"]]


def test_every_module_imports_alone():
    """Each module imports by itself, with no package module loaded before it (no load-bearing
    import order); one interpreter, the package's modules dropped between imports.

    Importing any submodule runs the package's `__init__` first, so for every module that
    `import jaxcons` itself loads, a fresh import of it is a fresh `import jaxcons`: that is
    checked once, and only the modules it does not load are imported one by one."""
    import subprocess
    import sys

    mods = [m for m in MODULES if not m.startswith(f"{PKG}.reproduce") and m != f"{PKG}.__main__"]
    script = (
        "import importlib, sys\n"
        "def drop():\n"
        "    for k in [k for k in sys.modules if k == 'jaxcons' or k.startswith('jaxcons.')]:\n"
        "        del sys.modules[k]\n"
        "import jaxcons\n"
        "loaded = set(sys.modules)\n"
        f"rest = [m for m in {mods!r} if m not in loaded]\n"
        "assert len(rest) < len(loaded), rest\n"
        "for m in rest:\n"
        "    drop()\n"
        "    importlib.import_module(m)\n"
        "print(len(rest))\n"
    )
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert int(r.stdout.split()[-1]) > 0  # the package has modules `import jaxcons` does not load


def test_every_limit_is_defined_once_in_the_limits_module():
    """The size limits live in `jaxcons._limits`; other modules import them (under the same
    or a local name) and never assign a name of their own to one of those values."""
    import jaxcons._limits as limits

    names = {n for n in vars(limits) if n.isupper()}
    assert {"PATHS_MAX", "KEEP_MAX", "ROWS_MAX_EDGES", "MODES_MAX_EDGES"} <= names
    redefined = []
    for path in (SRC / PKG).rglob("*.py"):
        if path.name == "_limits.py":
            continue
        for node in ast.parse(path.read_text()).body:
            targets = node.targets if isinstance(node, ast.Assign) else []
            for t in targets:
                if isinstance(t, ast.Name) and t.id in names:
                    redefined.append(f"{path.relative_to(SRC / PKG)}:{t.id}")
    assert not redefined, redefined
