"""The zoo's modules import one another without a circle (issue 54): the import graph of ``sb3_marl/zoo/*.py``,
module-level and function-local imports alike, is a DAG, and no module imports another's private name.

A function-local import hides a circle from Python (it runs late) but not from a reader: the modules' order of
dependence is the one this graph gives.
"""

from __future__ import annotations

import ast
import os

ZOO = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "sb3_marl", "zoo")
PACKAGE = "sb3_marl.zoo"
#: the package itself (``from sb3_marl.zoo import x`` of a name that is no module of it)
INIT = "__init__"


def zoo_modules(folder: str = ZOO) -> list[str]:
    """The zoo's module names (``cli``, ``train``, ..., ``__init__``, ``__main__``)."""
    return sorted(name[:-3] for name in os.listdir(folder) if name.endswith(".py"))


def imported_names(source: str, modules: list[str]) -> list[tuple[str, str]]:
    """``(module, name)`` for every import of a zoo module in ``source``, at any depth (inside functions too);
    ``name`` is the imported name of ``from ... import name`` (``""`` for a plain ``import``). ``from sb3_marl.zoo
    import x`` imports module ``x``; relative imports resolve against the package."""
    found: list[tuple[str, str]] = []

    def of(dotted: str) -> str | None:
        if dotted == PACKAGE:
            return INIT
        if dotted.startswith(PACKAGE + "."):
            head = dotted[len(PACKAGE) + 1 :].split(".")[0]
            return head if head in modules else None
        return None

    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                module = of(alias.name)
                if module is not None:
                    found.append((module, ""))
        elif isinstance(node, ast.ImportFrom):
            dotted = node.module or ""
            if node.level:  # relative: against sb3_marl.zoo (its modules are one level deep)
                dotted = PACKAGE + (f".{dotted}" if dotted else "")
            module = of(dotted)
            if module is None:
                continue
            for alias in node.names:
                if module == INIT and alias.name in modules:
                    found.append((alias.name, ""))  # from sb3_marl.zoo import train: the module
                else:
                    found.append((module, alias.name))
    return found


def import_graph(folder: str = ZOO) -> dict[str, set[str]]:
    """Module -> the zoo modules it imports (``__init__`` itself left out when it imports nothing)."""
    modules = zoo_modules(folder)
    graph: dict[str, set[str]] = {}
    for module in modules:
        with open(os.path.join(folder, f"{module}.py")) as f:
            names = imported_names(f.read(), modules)
        graph[module] = {imported for imported, _ in names if imported != module}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A circle of ``graph`` as its path (first node repeated at the end), or None when the graph is a DAG."""
    state: dict[str, str] = {}  # "open" while on the path, "done" once all it reaches is explored
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = "open"
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state:
                cycle = visit(nxt)
                if cycle is not None:
                    return cycle
        path.pop()
        state[node] = "done"
        return None

    for node in sorted(graph):
        if node not in state:
            cycle = visit(node)
            if cycle is not None:
                return cycle
    return None


def private_imports(folder: str = ZOO) -> list[str]:
    """``importer -> module.name`` for every private name (``_x``) one zoo module imports from another."""
    modules = zoo_modules(folder)
    out = []
    for module in modules:
        with open(os.path.join(folder, f"{module}.py")) as f:
            names = imported_names(f.read(), modules)
        out += [f"{module} -> {imp}.{name}" for imp, name in names if name.startswith("_") and imp != module]
    return out


def test_the_zoo_imports_form_no_circle():
    graph = import_graph()
    assert {"cli", "train", "optimize"} <= set(graph)  # the graph is the zoo's
    assert "train" in graph["cli"] and "train" in graph["optimize"]  # function-local and module-level edges
    cycle = find_cycle(graph)
    assert cycle is None, f"the zoo's modules import one another in a circle: {' -> '.join(cycle)}"


def test_no_zoo_module_imports_a_private_name_of_another():
    assert private_imports() == []


def test_the_cycle_finder_finds_circles_and_passes_a_dag():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"b"}}) == ["b", "b"]
    assert find_cycle({"x": {"a"}, "a": {"b", "c"}, "b": {"d"}, "c": {"d"}, "d": {"a"}}) in (
        ["a", "b", "d", "a"],
        ["a", "c", "d", "a"],
    )
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set(), "d": {"a"}}) is None


def test_the_graph_sees_every_way_to_import_a_zoo_module(tmp_path):
    zoo = tmp_path / "zoo"
    zoo.mkdir()
    (zoo / "__init__.py").write_text("")
    (zoo / "a.py").write_text("from sb3_marl.zoo.b import thing\n")
    (zoo / "b.py").write_text("def late():\n    from sb3_marl.zoo import c\n")  # function-local
    (zoo / "c.py").write_text("import sb3_marl.zoo.d as d\n")
    (zoo / "d.py").write_text("import os\nfrom . import a\nfrom .b import _private\n")  # relative
    graph = import_graph(str(zoo))
    assert graph == {"__init__": set(), "a": {"b"}, "b": {"c"}, "c": {"d"}, "d": {"a", "b"}}
    assert find_cycle(graph) == ["a", "b", "c", "d", "a"]
    assert private_imports(str(zoo)) == ["d -> b._private"]
