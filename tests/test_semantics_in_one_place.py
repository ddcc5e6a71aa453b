"""The thesis text / thesis code choice is one object (sb3_marl/maddpg/semantics.py, sb3_marl/rec_maddpg/semantics.py):
no other module of the library branches on ``thesis_code_compat`` or on anything derived from it. The semantics
hand out named implementations (a sampler of the buffer, a pass of the recurrent critics, a noise-draws object, the
task arguments) that the rest of the library calls without asking which one it got."""

from __future__ import annotations

import ast
import pathlib

import sb3_marl
from sb3_marl.common.thesis_code_items import GROUPS, ITEMS, REC_ITEMS

LIBRARY = pathlib.Path(sb3_marl.__file__).parent
#: where the flag may decide something: the one place that turns it into the semantics object
CHOOSER = ("maddpg/maddpg.py", "make_semantics")
#: where the choice is data, not behaviour: the report labels the runs of a selection as an arm; a buffer pickled
#: before the noise draws were an object turns its old flag into that object
LABELS = (("zoo/report.py", "load_runs"), ("common/buffers.py", "__setstate__"))
#: calls that turn the flag into the semantics object (or ask it about the tasks)
CONVERTERS = ("make_semantics", "task_kwargs_of")
#: what the semantics objects hand out, and the flags they once were: a condition on any of them outside the
#: semantics files is a branch on the choice
DERIVED = {
    "thesis_code_compat",
    "redraw_noise",
    "action_noise_per_subspace",
    "per_subspace",
    "loss_padding",
    "thesis_code_tasks",
    "recurrent_actors",
    "noise_draws",
    "action_simplices",
    "stores_obs_noise",
    "stores_act_noise",
    "NoiseDraws",
    "FreshNoiseDraws",
    "ActionSimplices",
    "WholeActionSimplex",
}
#: the names of the thesis code's items and groups (as strings in a condition: a test of the selection)
ITEM_NAMES = set(ITEMS) | set(REC_ITEMS) | set(GROUPS)


def branches_on_the_choice(tree: ast.AST) -> list[tuple[int, str]]:
    """(line, enclosing function) of every condition (if, conditional expression, while, and/or) that reads the flag,
    a name or attribute of :data:`DERIVED`, an attribute of a ``semantics`` object, or an item's name."""

    def reads_choice(node: ast.AST) -> bool:
        if isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) in CONVERTERS:
            return False  # the flag turned into the semantics object: asking that object is the point
        if isinstance(node, ast.Name) and node.id in DERIVED:
            return True
        if isinstance(node, ast.Attribute):
            if node.attr in DERIVED:
                return True
            if (
                isinstance(node.value, (ast.Name, ast.Attribute))
                and getattr(node.value, "attr", getattr(node.value, "id", "")) == "semantics"
            ):
                return True
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in DERIVED | ITEM_NAMES:
            return True
        return any(reads_choice(child) for child in ast.iter_child_nodes(node))

    found = []

    def visit(node: ast.AST, function: str) -> None:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            function = node.name
        tests = []
        if isinstance(node, (ast.If, ast.IfExp, ast.While)):
            tests.append(node.test)
        elif isinstance(node, ast.BoolOp):
            tests.extend(node.values)
        elif isinstance(node, ast.comprehension):
            tests.extend(node.ifs)
        for test in tests:
            if reads_choice(test):
                found.append((node.lineno if hasattr(node, "lineno") else test.lineno, function))
        for child in ast.iter_child_nodes(node):
            visit(child, function)

    visit(tree, "")
    return found


def test_no_module_outside_the_semantics_branches_on_the_choice():
    offending = []
    for path in sorted(LIBRARY.rglob("*.py")):
        relative = path.relative_to(LIBRARY).as_posix()
        if relative.endswith("semantics.py") or relative == "common/thesis_code_items.py":
            continue  # the choice itself, and the names it is made of
        for line, function in branches_on_the_choice(ast.parse(path.read_text())):
            if (relative, function) != CHOOSER and (relative, function) not in LABELS:
                offending.append(f"{relative}:{line} ({function})")
    assert not offending, f"branches on the thesis code's choice outside the semantics objects: {offending}"


def test_the_check_finds_a_branch_on_the_flag_and_on_what_it_derives():
    code = (
        "def f(self):\n"
        "    if self.thesis_code_compat:\n"
        "        return 1\n"
        "    if self.make_semantics(self.thesis_code_compat).redraw_noise:\n"
        "        return 2\n"
        "    x = 3 if x and kwargs.get('thesis_code_compat') else 4\n"
        "    if buffer.redraw_noise:\n"
        "        return 5\n"
        "    if self.semantics.items:\n"
        "        return 6\n"
        "    if isinstance(draws, FreshNoiseDraws):\n"
        "        return 7\n"
        "    if 'tasks' in chosen:\n"
        "        return 8\n"
        "    return [a for a in b if a.per_subspace]\n"
    )
    lines = [line for line, _ in branches_on_the_choice(ast.parse(code))]
    assert lines == [2, 4, 6, 6, 7, 9, 11, 13, 15]
    assert branches_on_the_choice(ast.parse("def g(self):\n    if self.sigma > 0:\n        return 1\n")) == []
