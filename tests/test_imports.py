"""The modules of ``minic3dm`` and ``data_synth`` import each other without a cycle.

Read from the source with ``ast``, not by importing: every ``import`` and ``from ... import``
statement of a package module counts, at the top of the file, inside a function (a deferred
import) or under ``if __name__ == "__main__"``. ``from pkg import name`` depends on the module
``pkg.name`` when there is one, else on ``pkg``. Importing ``a.b.c`` also runs the package
``a.b``, so that counts as a dependency too, unless the importer is inside ``a.b`` (a package's
own ``__init__`` is already running when its modules import each other).
"""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("minic3dm", "data_synth")


def package_modules() -> dict[str, tuple[Path, bool]]:
    """Dotted module name -> (file, is a package ``__init__``)."""
    modules = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            is_package = parts[-1] == "__init__"
            modules[".".join(parts[:-1] if is_package else parts)] = (path, is_package)
    return modules


def imported_names(tree: ast.AST, package: str) -> list[str]:
    """Every dotted name an import statement anywhere in ``tree`` may load (``package``: the
    module's package, for relative imports)."""
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(parts + ([node.module] if node.module else []))
            names += [base] + [f"{base}.{alias.name}" for alias in node.names]
    return names


def import_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports (directly), per the module docstring."""
    modules = package_modules()
    graph = {}
    for name, (path, is_package) in modules.items():
        package = name if is_package else name.rpartition(".")[0]
        edges = set()
        for imported in imported_names(ast.parse(path.read_text(encoding="utf-8")), package):
            while imported and imported not in modules:  # pkg.function -> pkg
                imported = imported.rpartition(".")[0]
            parts = imported.split(".")
            for n in range(1, len(parts) + 1):
                target = ".".join(parts[:n])
                inside = name == target or name.startswith(target + ".")
                if target in modules and not inside:
                    edges.add(target)
        graph[name] = edges
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle ``[a, b, ..., a]`` of ``graph``, or None (depth-first search)."""
    state, path = {}, []  # state: 1 on the current path, 2 done

    def visit(node):
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_find_cycle_finds_a_deferred_import_loop():
    """The checker itself: a loop closed by an import inside a function is reported."""
    tree = ast.parse("import os\n\ndef main():\n    from minic3dm import course\n")
    assert "minic3dm.course" in imported_names(tree, "minic3dm")
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert find_cycle(graph) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_the_package_modules_import_no_cycle():
    graph = import_graph()
    assert {"minic3dm.train", "minic3dm.cli.train", "minic3dm.course", "data_synth.builtin"} <= set(graph)
    assert "minic3dm.train" in graph["minic3dm.cli.train"]  # deferred and relative imports are read
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)
