"""The package's layers (docs/architecture.md, "Layers"): every import inside lmpbundle points to
the module's own layer or a lower one, and no modules import each other in a cycle.

Read from the source with ``ast`` (nothing is imported): every ``import`` and ``from ... import``
of every module, at module level or inside a function, absolute or relative.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = "lmpbundle"
SOURCE = Path(__file__).resolve().parents[1] / PACKAGE

# bottom to top: a module may import from its own layer and the layers before it
LAYERS = [
    ("errors",),  # the foundation
    ("geometry",),
    ("energy",),
    ("minimize",),
    ("lammps",),
    ("workflow",),
    ("analysis",),
    ("reproduce", "plots", "view"),
    ("cli", "__main__", "__init__"),  # the command line and the package's own lmpbundle.load
]
# on the side: imports nothing of the package but the foundation; imported only by these
THEORY = "theory"
THEORY_USERS = {"analysis", "reproduce", "plots", "cli"}
RANK = {part: rank for rank, parts in enumerate(LAYERS) for part in parts}
# ``from lmpbundle import __version__``: the package's version string, set before any of its
# modules is imported, is part of the foundation
ROOT_NAMES = {"__version__"}


def module_name(path: Path, source: Path = SOURCE) -> str:
    parts = path.relative_to(source.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules(source: Path = SOURCE) -> dict[str, Path]:
    """Every module of the package: dotted name -> file."""
    return {module_name(p, source): p for p in sorted(source.rglob("*.py"))}


def _unit(module: str) -> str:
    """The part of the package a module belongs to: its subpackage or top-level module
    (``__init__`` for the package itself)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def imports(module: str, text: str, known: set[str], is_package: bool) -> list[tuple[str, str | None, int]]:
    """The package's modules that ``module`` (source ``text``; an ``__init__.py`` if
    ``is_package``) imports: (target module, name taken from the package itself or None, line).
    ``from X import y`` imports module ``X.y`` when that is one of the package's modules
    (``known``), else ``X``."""
    package = module if is_package else module.rsplit(".", 1)[0]
    out = []
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Import):
            out += [(a.name, None, node.lineno) for a in node.names if a.name.split(".")[0] == PACKAGE]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            if source.split(".")[0] != PACKAGE:
                continue
            for a in node.names:
                sub = f"{source}.{a.name}"
                if sub in known:
                    out.append((sub, None, node.lineno))
                else:
                    out.append((source, a.name if source == PACKAGE else None, node.lineno))
    return out


def graph(source: Path = SOURCE) -> dict[str, list[tuple[str, str | None, int]]]:
    mods = modules(source)
    return {m: imports(m, p.read_text(), set(mods), p.name == "__init__.py") for m, p in mods.items()}


def allowed(src: str, dst: str, name: str | None) -> bool:
    a, b = _unit(src), _unit(dst)
    if src == dst or b == "errors" or (dst == PACKAGE and name in ROOT_NAMES):
        return True
    if a == THEORY:
        return b == THEORY
    if b == THEORY:
        return a in THEORY_USERS
    return RANK[b] <= RANK[a]


def violations(g: dict) -> list[str]:
    return [
        f"{src} (line {line}) imports {dst}{'.' + name if name else ''}: "
        f"{_unit(src)} may not import {_unit(dst)}"
        for src, targets in g.items()
        for dst, name, line in targets
        if not allowed(src, dst, name)
    ]


def cycles(g: dict) -> list[list[str]]:
    """One cycle through each strongly connected group of modules that import each other
    (Tarjan), as a path ``[a, b, ..., a]``."""
    edges = {
        m: sorted({d for d, name, _ in ts if d != m and not (d == PACKAGE and name)}) for m, ts in g.items()
    }
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in edges.get(v, []):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                found.append(_path_in(set(group), edges))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def _path_in(group: set[str], edges: dict) -> list[str]:
    """A cycle inside a strongly connected ``group``, from its first module back to it."""
    start = min(group)
    prev: dict[str, str] = {}
    todo = [start]
    while todo:
        v = todo.pop(0)
        for w in edges[v]:
            if w == start:
                path = [v]
                while path[-1] != start:
                    path.append(prev[path[-1]])
                return [start] + path[::-1][1:] + [start]
            if w in group and w not in prev:
                prev[w] = v
                todo.append(w)
    raise AssertionError("not a cycle")


@pytest.mark.fast
def test_every_module_is_in_a_layer():
    units = {_unit(m) for m in modules()}
    assert units - set(RANK) - {THEORY} == set(), "a new subpackage or module: add it to LAYERS"
    assert len(modules()) > 30  # the package was found


@pytest.mark.fast
def test_imports_point_to_the_same_or_a_lower_layer():
    assert violations(graph()) == []


@pytest.mark.fast
def test_no_import_cycle():
    assert cycles(graph()) == []


def _fake_package(tmp_path: Path, files: dict[str, str]) -> Path:
    root = tmp_path / PACKAGE
    for rel, text in {"__init__.py": "", "errors.py": "", **files}.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    for d in root.rglob("*"):
        if d.is_dir() and not (d / "__init__.py").exists():
            (d / "__init__.py").write_text("")
    return root


@pytest.mark.fast
def test_the_checks_find_upward_imports_and_cycles(tmp_path):
    # the rule itself can fail: upward (relative, absolute, inside a function), into theory,
    # out of theory, the package's own names other than its version, and a cycle
    root = _fake_package(
        tmp_path,
        {
            "geometry/bundle.py": "from ..errors import require\nfrom .. import __version__\n"
            "def f():\n    from ..workflow.sweep import execute\n",
            "energy/model.py": "import lmpbundle.analysis.fits\nfrom ..theory import continuum\n",
            "theory/continuum.py": "from lmpbundle.geometry import bundle\n",
            "workflow/sweep.py": "from .. import load\nfrom .storage import x\n",
            "workflow/storage.py": "from . import sweep\n",
            "analysis/fits.py": "from ..theory.continuum import gamma_c\nfrom ..geometry.bundle import y\n",
        },
    )
    bad = violations(graph(root))
    assert [v.split(" imports ")[1].split(":")[0] for v in bad] == [
        "lmpbundle.analysis.fits",
        "lmpbundle.theory.continuum",
        "lmpbundle.workflow.sweep",
        "lmpbundle.geometry.bundle",
        "lmpbundle.load",
    ]
    assert cycles(graph(root)) == [
        ["lmpbundle.workflow.storage", "lmpbundle.workflow.sweep", "lmpbundle.workflow.storage"]
    ]
