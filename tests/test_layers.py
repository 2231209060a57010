"""The house: imports point one way, crowdsim and bn -> train -> eval, and no module imports
another that imports it back (read from the source, lazy imports inside functions included)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("crowdsim", "bn", "train", "eval")
# what each package may import of the project
ALLOWED = {"crowdsim": {"crowdsim"}, "bn": {"bn"}, "train": {"crowdsim", "train"},
           "eval": {"crowdsim", "bn", "train", "eval"}}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports() -> dict[str, set[str]]:
    """module -> the project modules it imports anywhere in its source."""
    modules = {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            else:
                continue
            found |= {t for t in targets if t in modules}
        graph[name] = found - {name}
    return graph


def test_each_package_imports_only_the_floors_below_it():
    wrong = [f"{m} imports {t}" for m, targets in _imports().items() for t in sorted(targets)
             if t.split(".")[0] not in ALLOWED[m.split(".")[0]]]
    assert wrong == []


def test_no_module_imports_one_that_imports_it_back():
    graph = _imports()
    for pkg_init in PACKAGES:  # a package's __init__ re-exports its modules: not a cycle
        graph[pkg_init] = set()
    cycles = []

    def visit(node, stack, on_stack, done):
        on_stack.add(node)
        stack.append(node)
        for nxt in sorted(graph[node]):
            if nxt in on_stack:
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in done:
                visit(nxt, stack, on_stack, done)
        stack.pop()
        on_stack.discard(node)
        done.add(node)

    done: set[str] = set()
    for node in sorted(graph):
        if node not in done:
            visit(node, [], set(), done)
    assert cycles == []


def test_the_checker_sees_a_lazy_import_inside_a_function():
    graph = _imports()
    # eval.__main__ imports its subcommands only inside main(): still edges of the graph
    assert {"eval.online_experiment", "eval.replay"} <= graph["eval.__main__"]
