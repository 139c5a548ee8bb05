"""The package's import graph, read from the source: no module imports another that (directly or not) imports
it back, at the top or inside a function; blocks under ``if TYPE_CHECKING:`` do not run and do not count. The
loops are one saving and one loading loop over the robot interface, apart from each other."""

from __future__ import annotations

import ast
from pathlib import Path

import encmc_cli

PACKAGE = Path(encmc_cli.__file__).parent


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _runtime_nodes(tree: ast.AST):  # noqa: ANN202 - the import nodes that run
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            node.body = []  # not executed: annotations only
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node


def import_graph() -> dict[str, set[str]]:
    """module -> the encmc modules it imports when it runs (the most specific module each import names)."""
    modules = _modules()
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in _runtime_nodes(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                base = node.module or ""
                if node.level:
                    kept = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(kept + ([base] if base else []))
                targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base
                           for alias in node.names]
            graph[name] |= {t for t in targets if t in modules and t != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm, iteratively)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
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
                    work.append((child, iter(sorted(graph[child]))))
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
                    found.append(sorted(component))
    return found


def test_no_module_imports_itself_back() -> None:
    graph = import_graph()
    assert len(graph) > 80
    assert cycles(graph) == []


def test_the_cycle_finder_finds_a_cycle() -> None:
    """The check above can fail: a circle of three and a pair are found, a chain is not."""
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"e"}, "e": {"d"}, "f": {"a"}}
    assert sorted(cycles(graph)) == [["a", "b", "c"], ["d", "e"]]


def test_the_loops_are_one_saving_and_one_loading_loop_over_the_robot_interface() -> None:
    graph = import_graph()
    assert not (PACKAGE / "loops" / "joints.py").exists()
    for loop in ("encmc_cli.loops.saving", "encmc_cli.loops.loading"):
        assert "encmc_cli.loops.arms" in graph[loop] and "encmc_cli.robots" in graph["encmc_cli.loops.arms"]
    assert "encmc_cli.loops.saving" not in graph["encmc_cli.loops.loading"]
    assert "encmc_cli.loops.loading" not in graph["encmc_cli.loops.saving"]
    for module in graph:  # nothing of the loops reaches into a simulation's arm but the robots
        if module.startswith("encmc_cli.loops."):
            assert "encmc_cli.sim.arm" not in graph[module], module


def test_the_plant_side_reads_an_archive_through_the_rows_protocol_not_the_hdf5_reader() -> None:
    graph = import_graph()
    assert "encmc_cli.memory.reader" not in graph["encmc_cli.roles.plant"]
    assert "encmc_cli.memory.rows" in graph["encmc_cli.roles.plant"]


#: The package root holds only the shared vocabulary and the entry points; everything else is in a layer.
ROOT_MODULES = {"__init__", "__main__", "entry", "config", "errors", "results"}


def test_the_package_root_shows_the_layers() -> None:
    """Infrastructure in infra/, experiments in experiments/, the rest by role; nothing else at the root."""
    assert {p.stem for p in PACKAGE.glob("*.py")} == ROOT_MODULES
    assert {"infra", "experiments", "api", "cli", "crypto", "roles", "memory", "net", "loops"} <= {
        p.name for p in PACKAGE.iterdir() if (p / "__init__.py").exists()}


def test_infrastructure_stands_on_nothing_but_errors_and_config() -> None:
    graph = import_graph()
    allowed = {"encmc_cli.errors", "encmc_cli.config", "encmc_cli.infra"}
    infra = [m for m in graph if m.startswith("encmc_cli.infra.")]
    assert len(infra) == 5
    for module in infra:
        assert all(t.startswith("encmc_cli.infra") or t in allowed for t in graph[module]), (module, graph[module])


def test_nothing_below_the_api_imports_the_experiments_or_the_command_line() -> None:
    graph = import_graph()
    for module, targets in graph.items():
        if module.startswith(("encmc_cli.experiments", "encmc_cli.cli", "encmc_cli.api")) or module in (
                "encmc_cli", "encmc_cli.__main__", "encmc_cli.entry"):
            continue
        above = {t for t in targets if t.startswith(("encmc_cli.experiments", "encmc_cli.cli"))}
        assert not above, (module, above)
