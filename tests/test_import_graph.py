"""The import graph of the policy and env packages, read from source (AST, function-level imports
included)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {
    "lerobot_policy_tidal": ROOT / "lerobot_policy_tidal",
    "gym_intercept": ROOT / "envs" / "gym_intercept",
}


def _modules() -> dict[str, Path]:
    modules = {}
    for package, folder in PACKAGES.items():
        for path in folder.rglob("*.py"):
            parts = [package, *path.relative_to(folder).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def _imported_names(name: str, path: Path) -> set[str]:
    """Every absolute dotted name that `name` imports anywhere in its source (`from m import x` gives m and
    m.x)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{anchor}.{base}" if base else anchor
            names.update({base, *(f"{base}.{alias.name}" for alias in node.names)})
    return names


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """Our modules that `name` imports anywhere in its source, each resolved to the module it names."""
    targets = set()
    for target in _imported_names(name, path):
        while target and target not in modules:  # `from pkg.mod import obj` -> pkg.mod
            target = target.rpartition(".")[0]
        if target and target != name:
            targets.add(target)
    return targets


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(name, path, modules) for name, path in modules.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle per strongly connected component with more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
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
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_walker_sees_function_level_and_relative_imports(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def f():\n    from pkg.b import g\n")
    (pkg / "b.py").write_text("from . import a\n")
    modules = {"pkg": pkg / "__init__.py", "pkg.a": pkg / "a.py", "pkg.b": pkg / "b.py"}
    graph = {name: _imports(name, path, modules) for name, path in modules.items()}
    assert graph == {"pkg": set(), "pkg.a": {"pkg.b"}, "pkg.b": {"pkg", "pkg.a"}}
    assert _cycles(graph) == [["pkg.a", "pkg.b"]]


def test_no_import_cycles_between_modules():
    assert _cycles(_graph()) == []


def test_the_env_package_imports_nothing_from_the_policy_package():
    graph = _graph()
    offenders = {
        name: sorted(t for t in targets if t.startswith("lerobot_policy_tidal"))
        for name, targets in graph.items()
        if name.startswith("gym_intercept")
    }
    assert {name: t for name, t in offenders.items() if t} == {}


def test_the_policy_package_ships_and_imports_no_test_helpers():
    assert not (PACKAGES["lerobot_policy_tidal"] / "testing").exists()
    offenders = {}
    for name, path in _modules().items():
        found = sorted(
            n for n in _imported_names(name, path) if n.split(".")[0] in ("tests", "helpers", "conftest")
        )
        if name.startswith("lerobot_policy_tidal") and found:
            offenders[name] = found
    assert offenders == {}


def test_the_env_distributions_own_tests_import_nothing_from_the_policy_or_its_tests():
    """envs/tests runs with LeRobot and the env installed, and without this repository's tests/."""
    offenders = {}
    for path in sorted((ROOT / "envs" / "tests").glob("*.py")):
        found = sorted(
            n
            for n in _imported_names(path.stem, path)
            if n.split(".")[0] in ("lerobot_policy_tidal", "reproduction", "helpers", "tests")
        )
        if found:
            offenders[path.name] = found
    assert list((ROOT / "envs" / "tests").glob("test_*.py")) and offenders == {}
