"""The dependency rules of the layout, checked statically on the source (every import, also inside
functions): runtime/ and artifacts/ are torch-free and import nothing from the offline stages; every
module sits on a floor and imports only from its own floor or lower ones; no two modules import each other,
directly or round a longer circle.

Floors, lowest first (``FLOORS``):

0. the ``clon`` helpers (errors, fileio, display, cli_args, decode_check): standard library and numpy only
1. ``artifacts``: the torch-free on-disk formats
2. ``runtime``: torch-free detection
3. ``onboarding`` and ``export``, the offline stages. ``export`` may import ``onboarding`` (the stage before
   it: its CLI names onboarding's inputs to point at ``clon onboard``), never the reverse (``SIDEWAYS``)
4. ``robot``: from the offline floor only ``export.toy_bundle``, the weight-free toy bundle the MuJoCo pick
   packs its rendered templates with when it runs without SAM 3 (``ONLY_FROM``); the arm's computer runs
   the torch-free runtime, never the offline stages
5. ``benchmarks``: evaluation, latency, the sim pick's success rate, over everything below
6. the commands on top: ``clon.cli`` (imports the stage CLIs by name), ``clon.demo``, ``clon.__main__``
"""

from __future__ import annotations

import ast
from collections import deque
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OFFLINE_LIBS = {"torch", "torchvision", "transformers", "onnx", "onnxscript", "trimesh", "pyrender"}
UPSTREAM = {"runtime": {"clon.export", "clon.onboarding", "clon.benchmarks", "clon.robot"},
            "artifacts": {"clon.export", "clon.onboarding", "clon.benchmarks", "clon.robot", "clon.runtime"}}

# folder -> package (pyproject.toml [tool.setuptools] package-dir)
PACKAGES = {"clon": "clon", "artifacts": "clon.artifacts", "runtime": "clon.runtime", "onboarding": "clon.onboarding",
            "export": "clon.export", "robot": "clon.robot", "benchmarks": "clon.benchmarks"}
HELPERS = ("clon", "clon.errors", "clon.fileio", "clon.display", "clon.cli_args", "clon.decode_check")
COMMANDS = ("clon.cli", "clon.demo", "clon.__main__")
# (floor name, its parts): a part is a package (a module belongs to the longest one it equals or sits under)
# or a tuple of modules that form one part named after the floor; ``clon`` names only clon/__init__.py
FLOORS = (
    ("clon helpers", (HELPERS,)),
    ("artifacts", ("clon.artifacts",)),
    ("runtime", ("clon.runtime",)),
    ("onboarding / export", ("clon.onboarding", "clon.export")),
    ("robot", ("clon.robot",)),
    ("benchmarks", ("clon.benchmarks",)),
    ("commands", (COMMANDS,)),
)
SIDEWAYS = {"clon.export": {"clon.onboarding"}}  # part -> the parts of its own floor it may import
ONLY_FROM = {("clon.robot", "onboarding / export"): {"clon.export.toy_bundle"}}  # (part, lower floor) -> its only modules


def imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


def module_files(packages: dict[str, str], root: Path) -> dict[str, Path]:
    """Module name -> source file for every ``.py`` under each package folder (also the scripts under
    ``benchmarks/results/``, which import clon like any module)."""
    out = {}
    for folder, package in packages.items():
        for path in sorted((root / folder).rglob("*.py")):
            parts = list(path.relative_to(root / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join([package, *parts])] = path
    return out


def _imported_names(node: ast.AST, module: str, is_package: bool) -> list[str]:
    """The dotted names one import statement can load: ``from a.b import c`` -> a.b.c (a module if one
    exists by that name, else a name in a.b); relative imports resolved against ``module``."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    base = node.module or ""
    if node.level:
        parts = module.split(".") if is_package else module.split(".")[:-1]
        parts = parts[: len(parts) - (node.level - 1)]
        base = ".".join(parts + ([node.module] if node.module else []))
    return [f"{base}.{a.name}" for a in node.names] + [base]


def import_graph(files: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the modules of ``files`` it imports anywhere (module level, functions, TYPE_CHECKING blocks)."""
    def known(name: str) -> str | None:
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for module, path in files.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                names = _imported_names(node, module, path.name == "__init__.py")
                if isinstance(node, ast.ImportFrom):  # `from a import b`: b if it is a module, else a
                    names = [n for n in names[:-1] if n in files] or [names[-1]]
                deps.update(filter(None, map(known, names)))
        deps.discard(module)
        graph[module] = deps
    return graph


def floor_of(module: str, floors=FLOORS) -> tuple[int, str] | None:
    """(floor index, the part the module belongs to), or None for a module no floor names."""
    best, best_len = None, -1
    for index, (floor, parts) in enumerate(floors):
        for part in parts:
            for entry in (part if isinstance(part, tuple) else (part,)):
                inside = module == entry or (entry != "clon" and module.startswith(entry + "."))
                if inside and len(entry) > best_len:
                    best, best_len = (index, floor if isinstance(part, tuple) else part), len(entry)
    return best


def floor_violations(graph: dict[str, set[str]], floors=FLOORS, sideways=SIDEWAYS, only_from=ONLY_FROM) -> list[str]:
    """Every import that goes up a floor, sideways without a ``sideways`` allowance, or to a lower floor's
    module that ``only_from`` leaves out; one line each, importer -> imported."""
    bad = []
    for module, deps in sorted(graph.items()):
        here = floor_of(module, floors)
        for dep in sorted(deps):
            there = floor_of(dep, floors)
            if here is None or there is None:
                continue  # test_every_module_sits_on_a_floor names these
            (fh, eh), (ft, et) = here, there  # floor index and part of the importer, of the imported
            only = only_from.get((eh, floors[ft][0]))
            if ft > fh:
                bad.append(f"{module} -> {dep}: up from floor {floors[fh][0]!r} to {floors[ft][0]!r}")
            elif ft == fh and eh != et and et not in sideways.get(eh, set()):
                bad.append(f"{module} -> {dep}: sideways on floor {floors[fh][0]!r} ({eh} may not import {et})")
            elif ft < fh and only is not None and dep not in only:
                bad.append(f"{module} -> {dep}: {eh} imports from floor {floors[ft][0]!r} only {', '.join(sorted(only))}")
    return bad


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components with more than one module (iterative: no recursion limit)."""
    index, low, on_stack, stack, out, counter = {}, {}, set(), [], [], [0]
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph.get(start, ()))))]
        index[start] = low[start] = counter[0]
        counter[0] += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter[0]
                    counter[0] += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    out.append(sorted(component))
    return sorted(out)


def _shortest_cycle_through(start: str, graph: dict[str, set[str]], members: set[str]) -> list[str]:
    """The shortest path start -> ... -> start inside one component (breadth first)."""
    parent, queue = {start: None}, deque([start])
    while queue:
        node = queue.popleft()
        for child in sorted(graph[node] & members):
            if child == start:
                path = [node]
                while parent[path[-1]] is not None:
                    path.append(parent[path[-1]])
                return [start, *reversed(path[:-1]), start] if node != start else [start, start]
            if child not in parent:
                parent[child] = node
                queue.append(child)
    raise AssertionError(f"{start} is in a component but on no cycle")


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One shortest cycle through each module of each circular component, duplicates dropped."""
    out, seen = [], set()
    for component in strongly_connected(graph):
        members = set(component)
        for module in component:
            cycle = _shortest_cycle_through(module, graph, members)
            key = frozenset(zip(cycle, cycle[1:]))
            if key not in seen:
                seen.add(key)
                out.append(cycle)
    return out


GRAPH = import_graph(module_files(PACKAGES, ROOT))


@pytest.mark.parametrize("folder", sorted(UPSTREAM))
def test_torch_free_folders_import_no_offline_library_and_nothing_upstream(folder):
    files = sorted((ROOT / folder).glob("*.py"))
    assert files
    bad = []
    for f in files:
        for mod in imports(f):
            if mod.split(".")[0] in OFFLINE_LIBS or any(mod == u or mod.startswith(u + ".") for u in UPSTREAM[folder]):
                bad.append(f"{f.relative_to(ROOT)}: {mod}")
    assert not bad, "forbidden imports:\n" + "\n".join(bad)


def test_the_checker_sees_imports_inside_functions(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def f():\n    import torch.nn\n    from onnx import helper\n")
    assert imports(f) == {"torch.nn", "onnx"}


def test_every_package_folder_and_module_sits_on_a_floor():
    folders = {p.parent.name for p in ROOT.glob("*/__init__.py")}
    assert folders == set(PACKAGES), f"package folders without a floor: {sorted(folders - set(PACKAGES))}"
    assert len(GRAPH) > 100, "the scan found too few modules"
    assert not [m for m in GRAPH if floor_of(m) is None], "modules on no floor"


def test_no_module_imports_from_a_higher_floor():
    bad = floor_violations(GRAPH)
    assert not bad, "imports against the floors:\n" + "\n".join(bad)


def test_no_import_cycles_between_modules():
    cycles = find_cycles(GRAPH)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def _write(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)


def test_the_checker_sees_an_upward_import_and_a_cycle_inside_functions_in_a_synthetic_package(tmp_path):
    _write(tmp_path, {
        "low/__init__.py": "",
        "low/a.py": "def f():\n    from p.high import b\n",  # up a floor, inside a function
        "low/c.py": "from . import a\n",  # relative import, resolved to p.low.a
        "high/__init__.py": "",
        "high/b.py": "import p.low.a\n",
        "high/d.py": "from p.low.c import thing\n",  # a name in p.low.c, not a module
    })
    floors = (("low", ("p.low",)), ("high", ("p.high",)))
    graph = import_graph(module_files({"low": "p.low", "high": "p.high"}, tmp_path))
    assert graph["p.low.c"] == {"p.low.a"} and graph["p.high.d"] == {"p.low.c"}
    assert floor_violations(graph, floors, {}, {}) == ["p.low.a -> p.high.b: up from floor 'low' to 'high'"]
    assert find_cycles(graph) == [["p.high.b", "p.low.a", "p.high.b"]]


def test_the_checker_refuses_sideways_imports_and_lower_modules_left_out_of_an_allowance(tmp_path):
    _write(tmp_path, {
        "base/__init__.py": "", "base/x.py": "",
        "left/__init__.py": "", "left/m.py": "from p.right import n\n",
        "right/__init__.py": "", "right/n.py": "from p.left import m\n", "right/toy.py": "",
        "top/__init__.py": "", "top/t.py": "from p.right import toy, n\nfrom p.base import x\n",
    })
    floors = (("base", ("p.base",)), ("mid", ("p.left", "p.right")), ("top", ("p.top",)))
    packages = {"base": "p.base", "left": "p.left", "right": "p.right", "top": "p.top"}
    graph = import_graph(module_files(packages, tmp_path))
    bad = floor_violations(graph, floors, {"p.left": {"p.right"}}, {("p.top", "mid"): {"p.right.toy"}})
    assert bad == ["p.right.n -> p.left.m: sideways on floor 'mid' (p.right may not import p.left)",
                   "p.top.t -> p.right.n: p.top imports from floor 'mid' only p.right.toy"]
    assert find_cycles(graph) == [["p.left.m", "p.right.n", "p.left.m"]]
