"""The house rules, read from the source (issue 17): no import circle among ``ceda`` modules,
packages importing only down the layers of docs/architecture.md (named exceptions), and no
function longer than :data:`MAX_LINES` except the allowlist below.

What counts as an import: every ``import`` / ``from ... import`` statement anywhere in a
file — module level, inside functions and methods, and under ``if TYPE_CHECKING:`` (a
type-only import is still a dependency of the design, and the core ↔ viewer circle was one).
Relative imports are resolved. ``from pkg import name`` is an edge to the submodule
``pkg.name`` when that module exists, else to ``pkg`` itself. Importing ``a.b.c`` also runs
``a/__init__.py`` and ``a/b/__init__.py``; those implicit parent-package edges are not
counted (a package's ``__init__`` re-exporting its own modules is not a circle).
Dynamic imports (``importlib``) are not seen; ``ceda/`` has none.

A function's length is its ``def`` line through its last line (decorators excluded,
docstring and comments included); nested functions and methods are measured on their own
and also count inside the function that holds them.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "ceda"
MAX_LINES = 100

# Functions longer than MAX_LINES that may stay, by qualified name, with why. Two kinds:
# - "declarative": long because of a declarative table; a CLI command's option list is its
#   signature, so the signature is exempt but the body (docstring on) must fit MAX_LINES.
# - "pending": another engineer still has to split it (or it is kept on purpose, noted).
# An entry whose function has become short, or no longer exists, fails the test: delete
# the entry, so this list only shrinks.
ALLOWED: dict[str, tuple[str, str]] = {
    "ceda.cli.replay.replay_cmd": ("declarative", "`ceda replay`: its option list"),
    "ceda.cli.reproduce.reproduce_cmd": ("declarative", "`ceda reproduce`: its option list"),
    "ceda.cli.main.evaluate_cmd": ("declarative", "`ceda evaluate`: its option list"),
}


# The layers of docs/architecture.md, lowest first: a module imports its own layer or lower
# ones. The root package (``ceda/__init__.py``, re-exporting config and env) sits with env.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("errors", "rng", "numerics", "random_suite", "config"),
    ("planning",),
    ("env", "ceda"),
    ("policies",),
    ("flight", "replay"),
    ("experiments",),
    ("agents",),
    ("marl",),  # the world for MARL libraries: drives the agents' choice space
    ("bench", "cli"),
)
# Imports from a lower layer up into a higher one that are there on purpose, each inside a
# function (so nothing higher loads when the lower module does) unless listed in AT_IMPORT.
# A new one fails the test; one that disappears fails it too (delete the entry).
UPWARD: dict[tuple[str, str], str] = {
    ("ceda.policies.resolve", "ceda.agents.policy"): (
        "a checkpoint path typed after --policy becomes the trained CedaPolicy"
    ),
    ("ceda.policies.resolve", "ceda.agents.set_policy"): (
        "a token-set checkpoint typed after --policy becomes the trained SetPolicy"
    ),
    ("ceda.policies.resolve", "ceda.agents.checkpoint"): (
        "which kind of network a checkpoint path holds (DQN or token-set)"
    ),
    ("ceda.policies.heuristics", "ceda.agents.actions"): (
        "random_targets: random choices in the learned policy's target action space"
    ),
    ("ceda.experiments.jobs", "ceda.agents.config"): "the multi-seed `ceda train` job",
    ("ceda.experiments.jobs", "ceda.agents.train"): "the multi-seed `ceda train` job",
    ("ceda.experiments.jobs", "ceda.agents.labels"): "`ceda train-imitate`'s label jobs",
    ("ceda.experiments.suite", "ceda.cli.tables"): (
        "`ceda evaluate --suite` prints its one table with the CLI's table helper"
    ),
    ("ceda.policies.follower_reference", "ceda.agents.actions"): (
        "the frozen pre-batching follower subclasses TargetActions; only tests and "
        "`ceda bench` import it (it would sit better above agents)"
    ),
}
# upward imports that run when the lower module is imported (no circle, but a smell)
AT_IMPORT = {("ceda.policies.follower_reference", "ceda.agents.actions")}


# --------------------------------------------------------------------------- the source


def module_files(package: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` under ``package``."""
    out = {}
    for path in sorted(package.rglob("*.py")):
        parts = list(path.relative_to(package.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def import_nodes(tree: ast.AST, in_functions: bool) -> list[ast.Import | ast.ImportFrom]:
    """The import statements of a module; without ``in_functions``, only those that run
    when the module is imported (module level, class bodies, ``if``/``try`` blocks)."""
    out: list[ast.Import | ast.ImportFrom] = []
    todo = [tree]
    while todo:
        node = todo.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            out.append(node)
        elif in_functions or not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            todo.extend(ast.iter_child_nodes(node))
    return out


def import_graph(package: Path, in_functions: bool = True) -> dict[str, set[str]]:
    """Module -> the modules of ``package`` it imports (see the module docstring)."""
    files = module_files(package)
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        here = name if path.name == "__init__.py" else name.rpartition(".")[0]
        edges: set[str] = set()
        for node in import_nodes(ast.parse(path.read_text(), str(path)), in_functions):
            if isinstance(node, ast.Import):
                edges.update(a.name for a in node.names if a.name in files)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = here.split(".")[: len(here.split(".")) - node.level + 1]
                    base = ".".join([*up, *([node.module] if node.module else [])])
                for alias in node.names:
                    sub = f"{base}.{alias.name}"
                    if sub in files:
                        edges.add(sub)
                    elif base in files:
                        edges.add(base)
        edges.discard(name)
        graph[name] = edges
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []
    for root in sorted(graph):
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
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    top = stack.pop()
                    on_stack.discard(top)
                    comp.append(top)
                    if top == node:
                        break
                if len(comp) > 1:
                    cycles.append(sorted(comp))
    return cycles


@dataclass(frozen=True)
class Function:
    name: str  # module.Class.method, module.outer.inner
    path: Path
    line: int
    length: int  # def line .. last line
    body: int  # first body line (docstring) .. last line: the length without the signature


def functions(package: Path) -> list[Function]:
    out: list[Function] = []

    def visit(node: ast.AST, prefix: str, path: Path) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                name = f"{prefix}.{child.name}"
                end = child.end_lineno or child.lineno
                out.append(
                    Function(
                        name,
                        path,
                        child.lineno,
                        end - child.lineno + 1,
                        end - child.body[0].lineno + 1,
                    )
                )
                visit(child, name, path)
            elif isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}.{child.name}", path)
            else:
                visit(child, prefix, path)

    for module, path in module_files(package).items():
        visit(ast.parse(path.read_text(), str(path)), module, path)
    return out


# --------------------------------------------------------------------------- the rules


def test_no_import_circle_among_ceda_modules():
    graph = import_graph(PACKAGE)
    assert len(graph) > 50 and sum(map(len, graph.values())) > 100  # it read the package
    cycles = import_cycles(graph)
    detail = [
        " <-> ".join(c) + ": " + "; ".join(f"{m} -> {sorted(graph[m] & set(c))}" for m in c)
        for c in cycles
    ]
    assert not cycles, "import circles:\n" + "\n".join(detail)


def layer_of(module: str) -> int:
    parts = module.split(".")
    top = parts[1] if len(parts) > 1 else parts[0]
    for rank, packages in enumerate(LAYERS):
        if top in packages:
            return rank
    raise AssertionError(f"{module}: its package {top!r} is in no layer; add it to LAYERS")


def test_packages_follow_the_layers():
    graph = import_graph(PACKAGE)
    upward = {(m, t) for m, targets in graph.items() for t in targets if layer_of(t) > layer_of(m)}
    new = sorted(upward - set(UPWARD))
    gone = sorted(set(UPWARD) - upward)
    assert not new, "imports up the layers (docs/architecture.md):\n" + "\n".join(
        f"{m} -> {t}" for m, t in new
    )
    assert not gone, f"UPWARD entries no longer in the code, delete them: {gone}"
    at_import = import_graph(PACKAGE, in_functions=False)
    eager = sorted((m, t) for m, t in set(UPWARD) - AT_IMPORT if t in at_import[m])
    assert not eager, (
        f"upward imports that run at import time (move them into the function): {eager}"
    )
    lazy_now = sorted((m, t) for m, t in AT_IMPORT if t not in at_import.get(m, set()))
    assert not lazy_now, f"AT_IMPORT entries no longer at import time, delete them: {lazy_now}"


def test_no_function_over_the_limit_outside_the_allowlist():
    found = {f.name: f for f in functions(PACKAGE)}
    problems = []
    for f in found.values():
        if f.length <= MAX_LINES:
            continue
        where = f"{f.name} ({f.path.relative_to(ROOT)}:{f.line}, {f.length} lines)"
        kind = ALLOWED.get(f.name, (None, ""))[0]
        if kind is None:
            problems.append(f"{where}: over {MAX_LINES} lines; split it")
        elif kind == "declarative" and f.body > MAX_LINES:
            problems.append(f"{where}: its body alone is {f.body} lines; split the body")
    for name in ALLOWED:
        if name not in found:
            problems.append(f"{name}: allowlisted but gone; delete its ALLOWED entry")
        elif found[name].length <= MAX_LINES:
            problems.append(f"{name}: {found[name].length} lines now; delete its ALLOWED entry")
    assert not problems, "\n".join(problems)


def test_allowlist_entries_say_why():
    for name, (kind, note) in ALLOWED.items():
        assert name.startswith("ceda.") and kind in ("declarative", "pending"), name
        assert len(note) > 15, name


# ------------------------------------------------------- the walkers see what they must


def write_package(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root / "pkg"


CIRCLE = ["pkg.a", "pkg.sub.b"]  # pkg/sub/b.py imports pkg.a back in every case below
TYPE_ONLY = "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import pkg.sub.b\n"


@pytest.mark.parametrize(
    ("a_text", "sub_init", "expected"),
    [
        pytest.param("from pkg.sub import b\n", "", CIRCLE, id="module-level"),
        pytest.param("def f():\n    from pkg.sub.b import g\n", "", CIRCLE, id="in-function"),
        pytest.param(TYPE_ONLY, "", CIRCLE, id="type-only"),
        pytest.param("from .sub import b\n", "", CIRCLE, id="relative"),
        pytest.param(
            "from pkg.sub import thing\n",  # a name of the package: an edge to its __init__
            "thing = 1\nfrom pkg.a import x\n",
            ["pkg.a", "pkg.sub"],
            id="package-name",
        ),
    ],
)
def test_the_import_walker_finds_every_kind_of_circle(tmp_path, a_text, sub_init, expected):
    pkg = write_package(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/a.py": a_text,
            "pkg/sub/__init__.py": sub_init,
            "pkg/sub/b.py": "from ..a import x\n",
            "pkg/c.py": "import pkg.a\n",  # into the circle, not part of it
        },
    )
    assert import_cycles(import_graph(pkg)) == [expected]


def test_the_import_walker_passes_a_layered_package(tmp_path):
    pkg = write_package(
        tmp_path,
        {
            "pkg/__init__.py": "from pkg.top import run\n",  # re-export: no circle counted
            "pkg/base.py": "X = 1\n",
            "pkg/mid.py": "from pkg.base import X\n",
            "pkg/top.py": "from pkg import mid\ndef run():\n    from pkg.base import X\n",
        },
    )
    graph = import_graph(pkg)
    assert graph["pkg.top"] == {"pkg.mid", "pkg.base"} and graph["pkg"] == {"pkg.top"}
    assert import_graph(pkg, in_functions=False)["pkg.top"] == {"pkg.mid"}
    assert import_cycles(graph) == []


def test_function_lengths_are_measured_per_def(tmp_path):
    body = "".join(f"    x{i} = {i}\n" for i in range(101))
    pkg = write_package(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/m.py": (
                "class K:\n    @staticmethod\n    def long(\n        a: int = 1,\n    ) -> None:\n"
                + body.replace("    x", "        x")
                + "def outer():\n    def inner():\n        pass\n    return inner\n"
            ),
        },
    )
    found = {f.name: f for f in functions(pkg)}
    assert set(found) == {"pkg.m.K.long", "pkg.m.outer", "pkg.m.outer.inner"}
    assert found["pkg.m.K.long"].length == 104 and found["pkg.m.K.long"].body == 101
    assert found["pkg.m.outer"].length == 4 and found["pkg.m.outer.inner"].length == 2
