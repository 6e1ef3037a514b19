"""The package's structure (docs/design.md, "Module map"): no import cycle, no private names across modules."""

import ast
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "sb3_pomp"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _top_level_imports(path: Path) -> list[ast.ImportFrom | ast.Import]:
    """Imports executed when the module is imported: module level, outside ``if TYPE_CHECKING:``."""
    tree = ast.parse(path.read_text())
    found: list[ast.ImportFrom | ast.Import] = []
    for node in tree.body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            found.append(node)
        elif isinstance(node, ast.If) and not (isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"):
            found.extend(n for n in ast.walk(node) if isinstance(n, (ast.Import, ast.ImportFrom)))
    return found


def _graph() -> dict[str, set[str]]:
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        for node in _top_level_imports(path):
            targets = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            if isinstance(node, ast.ImportFrom) and node.module:
                # `from sb3_pomp.pomp import losses` imports the submodule too.
                targets += [f"{node.module}.{a.name}" for a in node.names]
            for target in targets:
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                if target and target != name:
                    graph[name].add(target)
                # Importing `a.b.c` from outside the sub-package `a.b` runs `a.b`'s __init__ first (the root
                # package is already being imported by then; inside `a.b`, its __init__ is too).
                package = target.rpartition(".")[0]
                while "." in package:
                    if package != name and not name.startswith(f"{package}.") and package in modules:
                        graph[name].add(package)
                    package = package.rpartition(".")[0]
    return graph


def test_no_import_cycle():
    graph = _graph()
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycle = stack[stack.index(nxt) :] + [nxt]
                # A package importing its own submodules (its public API) is not a cycle of concepts.
                if not all(b.startswith(f"{a}.") or a.startswith(f"{b}.") for a, b in zip(cycle, cycle[1:])):
                    raise AssertionError(f"import cycle: {' -> '.join(cycle)}")
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)


def test_no_private_names_imported_across_modules():
    offenders = []
    for path in PACKAGE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("sb3_pomp"):
                private = [a.name for a in node.names if a.name.startswith("_") and not a.name.startswith("__")]
                offenders += [f"{path.name}: {name}" for name in private]
    assert not offenders, offenders


def _cycle_found(tmp_path, monkeypatch, files: dict[str, str]) -> str:
    package = tmp_path / "sb3_pomp"
    for name, text in {"__init__.py": "", **files}.items():
        (package / name).parent.mkdir(parents=True, exist_ok=True)
        (package / name).write_text(text)
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", package)
    try:
        test_no_import_cycle()
    except AssertionError as error:
        return str(error)
    raise AssertionError("the cycle was not found")


def test_the_cycle_check_can_fail(tmp_path, monkeypatch):
    """The check sees real cycles: two modules importing each other, and one through a sub-package's __init__."""
    direct = {"a.py": "from sb3_pomp.b import g\n", "b.py": "from sb3_pomp.a import f\n"}
    assert "sb3_pomp.a -> sb3_pomp.b -> sb3_pomp.a" in _cycle_found(tmp_path / "1", monkeypatch, direct)
    # rule.py imports sub/norm.py, which first runs sub/__init__.py, which imports sub/algo.py, which imports rule.
    through_init = {
        "rule.py": "from sb3_pomp.sub.norm import n\n",
        "sub/__init__.py": "from sb3_pomp.sub.algo import A\n",
        "sub/norm.py": "n = 1\n",
        "sub/algo.py": "from sb3_pomp.rule import R\n",
    }
    found = _cycle_found(tmp_path / "2", monkeypatch, through_init)
    assert "sb3_pomp.rule -> sb3_pomp.sub -> sb3_pomp.sub.algo -> sb3_pomp.rule" in found
