"""The house's layout (DESIGN.md 6, issue 19): no import circle, rooms of a size a newcomer can
hold, the environment apart from training and plotting, no script running another script.

The import graph is read from the source (``ast``), so it counts every import: module level,
under ``TYPE_CHECKING`` and inside functions. An edge goes from a module to each project module
it names (``from rhpc_env.grid import powerflow`` names ``rhpc_env.grid.powerflow``; ``from
rhpc_env.config import X`` names ``rhpc_env.config``); the parent packages that Python imports on
the way are not edges (every module would otherwise be in a circle with ``rhpc_env/__init__``).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("rhpc_env", "agents")

MAX_SIM_LINES = 420
"""``rhpc_env/sim.py``: orchestration of one step only (the issue's "at most about 400")."""
MAX_CLASS_LINES = 420
"""No class in ``rhpc_env/envs/`` above about 400 lines."""
MAX_SCRIPT_LINES = 320
"""Every script in ``train/`` a thin command line, at most about 300 lines."""


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_modules() -> dict[str, Path]:
    """Every module of the packages, by dotted name."""
    return {module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def imported(tree: ast.AST, name: str, is_package: bool, modules: set[str]) -> set[str]:
    """The project modules that the module ``name`` names in any import statement."""
    found: set[str] = set()
    package = name if is_package else name.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")
                up = up[: len(up) - (node.level - 1)]
                base = ".".join(up + ([base] if base else []))
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base
                       for alias in node.names]
        else:
            continue
        found.update(t for t in targets if t in modules and t != name)
    return found


def import_graph() -> dict[str, set[str]]:
    modules = project_modules()
    names = set(modules)
    return {name: imported(ast.parse(path.read_text()), name, path.name == "__init__.py", names)
            for name, path in modules.items()}


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    sys.setrecursionlimit(10_000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_circle_finder_finds_a_circle_and_a_relative_import():
    tree = ast.parse("from . import b\nif TYPE_CHECKING:\n    from p.c import X\n")
    assert imported(tree, "p.a", False, {"p.a", "p.b", "p.c"}) == {"p.b", "p.c"}
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert circles(graph) == [["a", "b", "c"]]
    assert circles({"a": {"b"}, "b": set()}) == []


def test_no_import_circle_in_the_package():
    graph = import_graph()
    assert len(graph) > 50  # every module was read
    assert circles(graph) == []


def test_the_simulator_is_orchestration_only():
    lines = len((ROOT / "rhpc_env" / "sim.py").read_text().splitlines())
    assert lines <= MAX_SIM_LINES, f"rhpc_env/sim.py has {lines} lines"


def test_no_class_in_envs_above_about_400_lines():
    big = []
    for path in sorted((ROOT / "rhpc_env" / "envs").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef):
                size = node.end_lineno - node.lineno + 1
                if size > MAX_CLASS_LINES:
                    big.append(f"{path.name}:{node.name} ({size} lines)")
    assert big == []


def test_every_training_script_is_a_thin_command_line():
    scripts = sorted((ROOT / "train").glob("*.py"))
    assert len(scripts) >= 6
    long = [f"{p.name} ({n} lines)" for p in scripts
            if (n := len(p.read_text().splitlines())) > MAX_SCRIPT_LINES]
    assert long == []


def test_no_script_runs_another_script():
    offenders = []
    for path in sorted((ROOT / "train").glob("*.py")) + sorted((ROOT / "rhpc_env").rglob("*.py")):
        text = path.read_text()
        for needle in ("load_script", "spec_from_file_location", "runpy", '"train" /',
                       "'train' /", "train/adversary.py\"", "sys.executable, str(ROOT"):
            if needle in text:
                offenders.append(f"{path.relative_to(ROOT)}: {needle}")
    assert offenders == []


HEAVY = ("rhpc_env.lab", "rhpc_env.envs.render", "rhpc_env.policies", "agents", "torch",
         "stable_baselines3", "ray")
"""What the environment must not load: the experiments, its own plotting, policies and the
learning frameworks (matplotlib itself comes with pandapower, which builds the feeder)."""


@pytest.mark.parametrize("entry, heavy", [
    ("import rhpc_env", HEAVY + ("matplotlib", "pandapower")),
    ("import rhpc_env.envs", HEAVY + ("matplotlib", "pandapower")),
    ("import rhpc_env, gymnasium; gymnasium.make('RHPC-Islanded-v0').reset(seed=0)", HEAVY),
    ("import rhpc_env; rhpc_env.parallel_env().reset(seed=0)", HEAVY),
])
def test_the_environment_pulls_in_no_training_or_plotting_code(entry, heavy):
    """``rhpc_env.envs`` and what it imports never load the lab, torch, SB3, Ray or plotting."""
    probe = (f"import sys\n{entry.replace('; ', chr(10))}\n"
             f"print(sorted({{m.split('.')[0] if not m.startswith('rhpc_env') else m "
             f"for m in sys.modules if m.startswith({heavy!r})}}))\n")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True, cwd=ROOT).stdout.strip().splitlines()[-1]
    assert out == "[]"
