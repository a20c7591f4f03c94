"""The library's layout holds what the README says of it: imports run one way (no cycle between modules or between
packages, the recording package's wings apart), and the maps (the README's package tree, each package's module
list) name exactly the files that exist. Read from the source with ``ast``; nothing is imported."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIBRARIES = ("plants", "worldmodel")


def _modules() -> dict[str, Path]:
    """Every module of the two libraries: dotted name -> file (a package is its ``__init__.py``)."""
    out = {}
    for lib in LIBRARIES:
        for path in sorted((ROOT / lib).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """The library modules that ``name`` imports, at the top or inside a function; an import of a library name that
    is no module (nor a name in one) fails the test."""
    is_package = path.name == "__init__.py"
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            # `from package import module` imports the module, `from module import name` the module
            targets = [f"{module}.{a.name}" if f"{module}.{a.name}" in MODULES else module for a in node.names]
        else:
            continue
        for target in targets:
            if target.split(".")[0] not in LIBRARIES:
                continue
            assert target in MODULES, f"{path.relative_to(ROOT)}:{node.lineno} imports {target}, which is no module"
            if target != name:
                found.add(target)
    return found


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan's algorithm, iterative)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph.get(root, ()))))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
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
                    top = stack.pop()
                    on_stack.discard(top)
                    component.append(top)
                    if top == node:
                        break
                if len(component) > 1:
                    out.append(sorted(component))
    return out


def _package(name: str) -> str:
    return name if MODULES[name].name == "__init__.py" else name.rpartition(".")[0]


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_module_imports_another_that_imports_it_back():
    assert _cycles(GRAPH) == []


def test_no_package_imports_another_that_imports_it_back():
    """Between sibling packages (training and evaluation, say); a package and its own subpackages are one tree."""
    packages: dict[str, set[str]] = {}
    for name, targets in GRAPH.items():
        for target in targets:
            a, b = _package(name), _package(target)
            if a != b and not a.startswith(b + ".") and not b.startswith(a + "."):
                packages.setdefault(a, set()).add(b)
    assert _cycles(packages) == []


def test_plants_never_imports_worldmodel():
    wrong = [(a, b) for a, ts in GRAPH.items() for b in ts if a.startswith("plants") and b.startswith("worldmodel")]
    assert wrong == []


def test_the_recording_wings_stand_on_the_shared_bottom():
    """The own-format wing never imports the foreign one; no module of a wing or of the bottom imports the top
    (the package's ``__init__`` and ``load``); the bottom imports no wing."""
    top = {"plants.recording", "plants.recording.load"}
    own, foreign = "plants.recording.own", "plants.recording.foreign"
    wrong = []
    for name, targets in GRAPH.items():
        if not name.startswith("plants.recording.") or name in top:
            continue
        in_wing = name.startswith((own, foreign))
        for target in targets:
            if target in top:
                wrong.append(f"{name} imports the top, {target}")
            elif name.startswith(own) and target.startswith(foreign):
                wrong.append(f"{name} (own wing) imports {target} (foreign wing)")
            elif not in_wing and target.startswith((own, foreign)):
                wrong.append(f"{name} (bottom) imports {target}")
    assert wrong == []


def test_the_monitor_never_runs_the_fault_detection_study():
    """``worldmodel monitor``'s modules (the monitoring package outside ``study``, the CLI) never import the study."""
    study = "worldmodel.monitoring.study"
    wrong = [(a, b) for a, ts in GRAPH.items() for b in ts
             if a.startswith(("worldmodel.monitoring", "worldmodel.cli")) and not a.startswith(study)
             and b.startswith(study)]
    assert wrong == []


def _library_paths() -> set[str]:
    """Every package folder ("plants/reactor/") and module file ("plants/reactor/cstr.py") but ``__init__.py``."""
    out = set()
    for path in MODULES.values():
        rel = path.relative_to(ROOT).as_posix()
        out.add(rel[:-len("__init__.py")] if path.name == "__init__.py" else rel)
    return out


def _readme_tree() -> set[str]:
    """The paths the README's package tree names under plants/ and worldmodel/ (two spaces of indent a level)."""
    text = (ROOT / "README.md").read_text()
    start = text.index("The package tree")
    block = text[text.index("```\n", start) + 4:]
    block = block[:block.index("```")]
    out, stack = set(), []
    for line in block.splitlines():
        m = re.match(r"( *)(\S+)", line)
        if not m or not re.fullmatch(r"[A-Za-z_][\w]*(/|\.py)", m.group(2)):
            continue
        depth = len(m.group(1)) // 2
        stack[depth:] = [m.group(2)]
        if stack[0].rstrip("/") in LIBRARIES:
            out.add("".join(stack[:depth + 1]))
    return out


def test_the_readme_package_tree_names_every_library_file():
    listed, present = _readme_tree(), _library_paths()
    assert {"missing from the tree": sorted(present - listed), "listed but absent": sorted(listed - present)} == \
        {"missing from the tree": [], "listed but absent": []}


def test_every_package_docstring_lists_its_modules():
    """A package's ``__init__`` docstring has a line ``- ``name``: ...`` for each of its modules and subpackages."""
    wrong = {}
    for name, path in MODULES.items():
        if path.name != "__init__.py":
            continue
        doc = ast.get_docstring(ast.parse(path.read_text())) or ""
        listed = set(re.findall(r"^- ``(\w+)``", doc, re.M))
        present = {p.stem for p in path.parent.glob("*.py") if p.name != "__init__.py"}
        present |= {p.name for p in path.parent.iterdir() if (p / "__init__.py").is_file()}
        if listed != present:
            wrong[name] = {"unlisted": sorted(present - listed), "absent": sorted(listed - present)}
    assert wrong == {}
