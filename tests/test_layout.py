"""The floor plan holds: import-linter's contracts, public-only benchmarks, small files, imports in sight."""
import ast
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("magnified", "sim", "actors", "learner", "experiments")
MAX_LINES = 400  # STYLE.md: split a module that grows past about 400 lines by concept


def _sources(*roots: str) -> list[Path]:
    return sorted(p for r in roots for p in (ROOT / r).rglob("*.py") if "protos" not in p.parts)


def test_import_linter_contracts_hold():
    exe = shutil.which("lint-imports", path=str(Path(sys.executable).parent)) or shutil.which("lint-imports")
    assert exe, "lint-imports (import-linter) is not installed: scripts/setup.sh installs the test extra"
    run = subprocess.run([exe, "--no-cache"], cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    assert "broken" in run.stdout and " 0 broken" in run.stdout


def test_every_room_says_what_it_owns():
    for init in [p for p in _sources(*PACKAGES) if p.name == "__init__.py"]:
        doc = ast.get_docstring(ast.parse(init.read_text()))
        assert doc and len(doc) > 40, f"{init.relative_to(ROOT)} has no docstring saying what the folder owns"


def test_no_module_over_400_lines():
    long = [f"{p.relative_to(ROOT)}: {n}" for p in _sources(*PACKAGES, "benchmarks", "scripts")
            if (n := len(p.read_text().splitlines())) > MAX_LINES]
    assert not long, long


def _project_imports(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node, node.module, [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                yield node, a.name, []


def test_project_imports_are_at_module_top():
    """A function-level import of the project's own code hides the real graph from import-linter's reader."""
    hidden = []
    for p in _sources(*PACKAGES, "benchmarks"):
        tree = ast.parse(p.read_text())
        top = {id(n) for n in tree.body}
        for node, module, _ in _project_imports(tree):
            if module.split(".")[0] in PACKAGES and id(node) not in top:
                line = p.read_text().splitlines()[node.lineno - 1]
                if not re.search(r"#.*(heavy|optional)", line):
                    hidden.append(f"{p.relative_to(ROOT)}:{node.lineno}: {line.strip()}")
    assert not hidden, hidden


def test_benchmarks_import_only_public_modules():
    bad = []
    for p in _sources("benchmarks"):
        for node, module, names in _project_imports(ast.parse(p.read_text())):
            root = module.split(".")[0]
            if root not in PACKAGES:
                continue
            private = [n for n in names if n.startswith("_")] + [m for m in module.split(".") if m.startswith("_")]
            if root in ("actors", "learner") or (root == "experiments" and module != "experiments.launch") or private:
                bad.append(f"{p.name}:{node.lineno}: {module} {names}")
    assert not bad, bad


@pytest.mark.parametrize("pattern", [r"getattr\([^)]*[\"'](hz|uses_log)[\"']", r"inspect\.signature\(planner"])
def test_no_glue_between_planners(pattern):
    glued = [f"{p.relative_to(ROOT)}:{i}" for p in _sources(*PACKAGES)
             for i, line in enumerate(p.read_text().splitlines(), 1) if re.search(pattern, line)]
    assert not glued, glued


def test_no_import_circle_between_modules():
    """import-linter's layers forbid circles between rooms; this forbids them between any two modules."""
    import grimp  # import-linter's graph builder

    graph = grimp.build_graph(*PACKAGES)
    adjacency = {m: graph.find_modules_directly_imported_by(m) for m in graph.modules}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    circles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in adjacency[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for module in sorted(graph.modules):
        if module not in index:
            visit(module)
    assert not circles, circles
