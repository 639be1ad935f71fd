"""The floor plan, checked by reading the code with `ast`: every import (also those inside functions)
stays on its floor or below, and no modules import each other in a loop.

Floors (README "Architecture", ../shared/DESIGN.md): ground `cell.core` (and the bare `cell` package),
robot `cell.robot`, rooms `drivers`, `calibration`, `perception`, `tasks`, roof the rest of `cell`.
"""

from __future__ import annotations

import ast
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cell", "drivers", "calibration", "perception", "tasks")

# What each floor or room may import (besides itself and third-party packages).
ALLOWED: dict[str, set[str]] = {
    "ground": set(),
    "robot": {"ground"},
    "drivers": {"ground", "robot"},
    "calibration": {"ground", "robot"},
    "perception": {"ground"},
    "tasks": {"ground", "robot", "drivers", "calibration", "perception"},
    "roof": {"ground", "robot", "drivers", "calibration", "perception", "tasks"},
}
# Narrower rules inside a room's allowance: (importer floor, imported module prefix, only inside functions,
# why). tasks sees the drivers' contracts, not their implementations; perception renders synthetic data
# with the simulator, loaded lazily so that a detector never pulls MuJoCo.
SPECIAL = (
    ("perception", "drivers.sim", True, "perception may use the simulator only lazily, to render synthetic data"),
)
TASKS_DRIVERS = ("drivers.base", "drivers.safety")


def floor_of(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] not in PACKAGES:
        return None
    if parts[0] == "cell":
        if len(parts) == 1 or parts[1] == "core":
            return "ground"
        if parts[1] == "robot":
            return "robot"
        return "roof"
    return parts[0]


@dataclass(frozen=True)
class Import:
    importer: str
    imported: str
    line: int
    in_function: bool


def module_name(path: Path, root: Path) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _resolve(name: str, modules: set[str]) -> str:
    """The longest prefix of dotted `name` that is a module of ours (a name imported from a module
    resolves to the module)."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        cand = ".".join(parts[:k])
        if cand in modules:
            return cand
    return name


def collect_imports(root: Path, packages=PACKAGES) -> tuple[set[str], list[Import]]:
    files = [p for pkg in packages for p in sorted((root / pkg).rglob("*.py")) if (root / pkg).is_dir()]
    modules = {module_name(p, root) for p in files}
    out: list[Import] = []
    for p in files:
        me = module_name(p, root)
        is_pkg = p.name == "__init__.py"
        tree = ast.parse(p.read_text(encoding="utf-8"), filename=str(p))
        funcs: set[int] = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
                for sub in ast.walk(node):
                    funcs.add(id(sub))
        for node in ast.walk(tree):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = me.split(".") if is_pkg else me.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    mod = ".".join([*base, node.module] if node.module else base)
                else:
                    mod = node.module or ""
                names = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in modules else mod for a in node.names]
            for n in names:
                if n.split(".")[0] not in packages:
                    continue
                target = _resolve(n, modules)
                if target != me:
                    out.append(Import(me, target, node.lineno, id(node) in funcs))
    return modules, out


def violations(imports: list[Import]) -> list[str]:
    bad = []
    for imp in imports:
        src, dst = floor_of(imp.importer), floor_of(imp.imported)
        if src is None or dst is None or src == dst:
            continue
        where = f"{imp.importer}:{imp.line} imports {imp.imported}"
        special = [s for s in SPECIAL if s[0] == src and imp.imported.startswith(s[1])]
        if special:
            _, _, lazy_only, why = special[0]
            if lazy_only and not imp.in_function:
                bad.append(f"{where} at module level ({why})")
            continue
        if dst not in ALLOWED[src]:
            bad.append(f"{where}: the {src} floor may import only {sorted(ALLOWED[src]) or 'third-party packages'}")
        elif src == "tasks" and dst == "drivers" and not imp.imported.startswith(TASKS_DRIVERS):
            bad.append(f"{where}: tasks use the drivers' contracts ({', '.join(TASKS_DRIVERS)}), not implementations")
    return bad


def cycles(modules: set[str], imports: list[Import]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), each a list of module names."""
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for imp in imports:
        if imp.imported in graph:
            graph[imp.importer].add(imp.imported)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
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

    for m in sorted(graph):
        if m not in index:
            visit(m)
    return found


def test_no_import_goes_against_the_floors():
    """Every module imports only from its own floor or below (also inside functions)."""
    _, imports = collect_imports(ROOT)
    bad = violations(imports)
    assert not bad, "imports against the floor plan:\n" + "\n".join(bad)


def test_no_module_import_cycles():
    """No two modules import each other, directly or round a loop (also inside functions)."""
    modules, imports = collect_imports(ROOT)
    found = cycles(modules, imports)
    assert not found, "import cycles:\n" + "\n".join(" -> ".join(c) for c in found)


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(textwrap.dedent(text))
    stubs = ("cell/config.py", "cell/core/__init__.py", "cell/core/errors.py", "cell/robot/__init__.py",
             "cell/robot/ik.py", "cell/robot/description.py", "drivers/base.py", "drivers/sim/__init__.py",
             "drivers/sim/world.py", "perception/detector.py", "tasks/calibration.py", "tasks/grasp.py")
    for rel in (*(f"{pkg}/__init__.py" for pkg in PACKAGES), *stubs):
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        if not p.exists():
            p.touch()
    return tmp_path


@pytest.mark.parametrize(
    ("files", "expect"),
    [
        ({"drivers/x.py": "from cell.config import CellConfig\n"}, "drivers.x:1 imports cell.config"),
        ({"cell/core/x.py": "def f():\n    import drivers.base\n"}, "cell.core.x:2 imports drivers.base"),
        ({"cell/robot/x.py": "from drivers import base\n"}, "cell.robot.x:1 imports drivers"),
        ({"perception/x.py": "from drivers.sim import world\n"}, "at module level"),
        ({"tasks/x.py": "from drivers.sim.world import SimWorld\n"}, "contracts"),
        ({"calibration/x.py": "from tasks.calibration import run\n"}, "calibration.x:1 imports tasks"),
    ],
)
def test_checker_flags_a_forbidden_import(tmp_path, files, expect):
    """The checker itself fails on each kind of forbidden import (so the real test can fail)."""
    root = _tree(tmp_path, files)
    _, imports = collect_imports(root)
    bad = violations(imports)
    assert any(expect in b for b in bad), bad


def test_checker_allows_what_the_floors_allow(tmp_path):
    """Imports downwards, and perception's lazy simulator import, are not flagged."""
    root = _tree(tmp_path, {
        "cell/commands/x.py": "import tasks.grasp\nfrom drivers.sim import world\n",
        "tasks/grasp.py": "from drivers.base import Arm\nfrom perception import detector\nfrom cell.robot import ik\n",
        "perception/synth.py": "def render():\n    from drivers.sim import world\n",
        "drivers/sim/world.py": "from cell.robot.description import aubo_i5\nfrom cell.core.errors import E\n",
    })
    _, imports = collect_imports(root)
    assert violations(imports) == []


def test_checker_finds_a_cycle(tmp_path):
    """A loop through a function-level import is still a cycle."""
    root = _tree(tmp_path, {
        "drivers/a.py": "from drivers import b\n",
        "drivers/b.py": "def f():\n    from drivers.a import g\n",
    })
    modules, imports = collect_imports(root)
    assert cycles(modules, imports) == [["drivers.a", "drivers.b"]]
