"""Architecture rules, checked on the source: the core stays installable and usable alone, the packages
depend one way (core <- simulator <- benchmark <- studies), no module imports itself back, and the
packages find their files from their own location (so an installed wheel works)."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("em3d_core", "em3d_sim", "benchmark", "studies")
FORBIDDEN_IN_CORE = {"mitsuba", "drjit", "em3d_sim", "benchmark", "studies", "trimesh", "dask", "distributed"}
#: what each package may not import: the layers above it
FORBIDDEN_ABOVE = {"em3d_sim": {"benchmark", "studies"}, "benchmark": {"studies"}}
#: package files that may reach above their package through ``__file__`` (with the reason)
REPOSITORY_PATH_ALLOWED = {
    "em3d_sim/dataset/runner.py": "the git commit of the source checkout, recorded as provenance when there is one",
    "benchmark/suites.py": "the scene files are the checkout's top-level scenes/ (user data, beside the code); "
                           "$EM3D_SCENES_DIR points an installed package at a copy",
}


def _sources(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def _import_nodes(tree: ast.AST):
    """Every import of the module, at any depth (a function-level import is still a dependency), except
    those under ``if TYPE_CHECKING:`` (annotations only, never executed)."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            stack.extend(node.orelse)
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def _imported_modules(path: Path) -> set[str]:
    """Dotted names the module imports (``from a.b import c`` gives ``a.b`` and ``a.b.c``)."""
    names: set[str] = set()
    for node in _import_nodes(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def _imports(path: Path) -> set[str]:
    return {n.split(".")[0] for n in _imported_modules(path)}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@pytest.mark.parametrize("path", _sources("em3d_core"), ids=lambda p: str(p.relative_to(ROOT)))
def test_core_never_imports_simulator(path: Path) -> None:
    bad = _imports(path) & FORBIDDEN_IN_CORE
    assert not bad, f"{path} imports {bad}; em3d_core must run without the simulator"


@pytest.mark.parametrize("package", sorted(FORBIDDEN_ABOVE))
def test_packages_depend_one_way(package: str) -> None:
    bad = {str(p.relative_to(ROOT)): sorted(_imports(p) & FORBIDDEN_ABOVE[package]) for p in _sources(package)}
    bad = {k: v for k, v in bad.items() if v}
    assert not bad, f"{package} imports the layers above it: {bad}"


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    found = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    found.append(sorted(comp))
    return found


def test_cycle_finder_finds_a_cycle() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles() -> None:
    """No first-party module imports, directly or through others, a module that imports it back;
    function-level imports count (they only defer the cycle to the first call)."""
    modules = {_module_name(p): p for pkg in PACKAGES for p in _sources(pkg)}
    graph = {name: (_imported_modules(path) & set(modules)) - {name} for name, path in modules.items()}
    assert not _cycles(graph), f"import cycles: {_cycles(graph)}"


def _reaches_above_package(tree: ast.AST) -> list[int]:
    """Lines where ``...__file__...).parents[N]`` (N >= 1) or ``.parent.parent`` leaves the module's package."""
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Subscript) and isinstance(node.value, ast.Attribute) and node.value.attr == "parents":
            if isinstance(node.slice, ast.Constant) and node.slice.value == 0:
                continue                                   # parents[0]: the module's own folder
            if any(isinstance(n, ast.Name) and n.id == "__file__" for n in ast.walk(node.value)):
                lines.append(node.lineno)
        if (isinstance(node, ast.Attribute) and node.attr == "parent" and isinstance(node.value, ast.Attribute)
                and node.value.attr == "parent"
                and any(isinstance(n, ast.Name) and n.id == "__file__" for n in ast.walk(node.value))):
            lines.append(node.lineno)
    return lines


def test_packages_read_their_files_from_their_own_location() -> None:
    """A file outside the module's package (``Path(__file__).parents[1] / "scenes"``) is not in an
    installed wheel: package data lives in the package and is found next to the module that reads it."""
    offenders = {}
    for pkg in PACKAGES:
        for path in _sources(pkg):
            rel = str(path.relative_to(ROOT))
            lines = _reaches_above_package(ast.parse(path.read_text(), filename=rel))
            if lines and rel not in REPOSITORY_PATH_ALLOWED:
                offenders[rel] = lines
    assert not offenders, f"files read by repository path (file: lines): {offenders}"
    assert _reaches_above_package(ast.parse("R = Path(__file__).resolve().parents[1]\nH = Path(__file__).parents[0]\n"
                                            "U = Path(__file__).parent.parent\n")) == [1, 3]


def test_mitsuba_variant_selected_in_one_place() -> None:
    offenders = []
    for path in (ROOT / "em3d_sim").rglob("*.py"):
        if path.name == "backend.py":
            continue
        if "set_variant(" in path.read_text():
            offenders.append(str(path.relative_to(ROOT)))
    assert not offenders, f"Mitsuba's variant is selected outside em3d_sim/backend.py: {offenders}"
