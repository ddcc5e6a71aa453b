"""The thesis text / thesis code choice is one object (sb3_marl/maddpg/semantics.py, sb3_marl/rec_maddpg/semantics.py):
no other module of the library branches on ``thesis_code_compat``."""

from __future__ import annotations

import ast
import pathlib

import sb3_marl

LIBRARY = pathlib.Path(sb3_marl.__file__).parent
#: where the flag may decide something: the one place that turns it into the semantics object
CHOOSER = ("maddpg/maddpg.py", "make_semantics")
#: where a run's selection is data, not a choice of behaviour: the report labels the runs of a selection as an arm
LABELS = (("zoo/report.py", "load_runs"),)
#: calls that turn the flag into the semantics object (or ask it about the tasks)
CONVERTERS = ("make_semantics", "thesis_code_tasks_of")


def branches_on_the_flag(tree: ast.AST) -> list[tuple[int, str]]:
    """(line, enclosing function) of every condition (if, conditional expression, and/or, comparison) that reads a
    name or attribute ``thesis_code_compat``, or a ``get("thesis_code_compat")``."""

    def reads_flag(node: ast.AST) -> bool:
        if isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) in CONVERTERS:
            return False  # the flag turned into the semantics object: asking that object is the point
        if isinstance(node, ast.Name) and node.id == "thesis_code_compat":
            return True
        if isinstance(node, ast.Attribute) and node.attr == "thesis_code_compat":
            return True
        if isinstance(node, ast.Constant) and node.value == "thesis_code_compat":
            return True
        return any(reads_flag(child) for child in ast.iter_child_nodes(node))

    found = []

    def visit(node: ast.AST, function: str) -> None:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            function = node.name
        tests = []
        if isinstance(node, (ast.If, ast.IfExp, ast.While)):
            tests.append(node.test)
        elif isinstance(node, ast.BoolOp):
            tests.extend(node.values)
        for test in tests:
            if reads_flag(test):
                found.append((node.lineno, function))
        for child in ast.iter_child_nodes(node):
            visit(child, function)

    visit(tree, "")
    return found


def test_no_module_outside_the_semantics_branches_on_thesis_code_compat():
    offending = []
    for path in sorted(LIBRARY.rglob("*.py")):
        relative = path.relative_to(LIBRARY).as_posix()
        if relative.endswith("semantics.py"):
            continue
        for line, function in branches_on_the_flag(ast.parse(path.read_text())):
            if (relative, function) != CHOOSER and (relative, function) not in LABELS:
                offending.append(f"{relative}:{line} ({function})")
    assert not offending, f"branches on thesis_code_compat outside the semantics objects: {offending}"


def test_the_check_finds_a_branch_on_the_flag():
    code = (
        "def f(self):\n"
        "    if self.thesis_code_compat:\n"
        "        return 1\n"
        "    if self.make_semantics(self.thesis_code_compat).redraw_noise:\n"
        "        return 2\n"
        "    return 3 if x and kwargs.get('thesis_code_compat') else 4\n"
    )
    assert [line for line, _ in branches_on_the_flag(ast.parse(code))] == [2, 6, 6]
