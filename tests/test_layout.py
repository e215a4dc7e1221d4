"""The package's layers, read from its source: ``common/`` imports no algorithm, suite or dataset tooling, the dataset
tooling no algorithm or suite, and no module imports itself through others (function-level imports included)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "sb3_modap"

# What training needs must not depend on what uses it: the algorithm, the suite, the tools that make datasets, the
# zoo and the hub commands; nor on the top-level package, which imports the algorithm (a module or package, and
# everything under it).
TOP = "sb3_modap"
ABOVE_COMMON = (
    "sb3_modap.modap",
    "sb3_modap.benchmark",
    "sb3_modap.datasets",
    "sb3_modap.collect",
    "sb3_modap.zoo",
    "sb3_modap.hub",
    "sb3_modap.push_to_hub",
    "sb3_modap.load_from_hub",
    "sb3_modap.train",
    "sb3_modap.enjoy",
    "sb3_modap.record_video",
)
ABOVE_DATASETS = ("sb3_modap.modap", "sb3_modap.benchmark")
# The old import paths' table names its targets as strings only; it is exempt all the same, as it serves every layer.
EXEMPT = {"sb3_modap.common.moved_paths"}


def module_name(path: Path, root: Path = PACKAGE) -> str:
    parts = path.relative_to(root.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def imported_modules(path: Path, modules: set[str], root: Path = PACKAGE) -> set[str]:
    """
    The package's modules that a file imports, anywhere in it (in functions too): ``from a.b import c`` imports
    ``a.b.c`` when that is a module, else ``a.b``; relative imports are resolved.
    """
    name = module_name(path, root)
    package = name if is_package(path) else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{anchor}.{base}" if base else anchor
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names]
        else:
            continue
        for target in targets:
            # `import a.b.c` runs a, a.b and a.b.c: the deepest of them that is one of ours
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


def import_graph(root: Path = PACKAGE) -> dict[str, set[str]]:
    """Every module of the package and the package's modules it imports."""
    files = {module_name(path, root): path for path in sorted(root.rglob("*.py"))}
    return {name: imported_modules(path, set(files), root) for name, path in files.items()}


def within(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == prefix or name.startswith(prefix + ".") for prefix in prefixes)


def upward_imports(graph: dict[str, set[str]], layer: str, above: tuple[str, ...]) -> list[str]:
    """The imports of the modules of ``layer`` that reach a layer above it, or the top-level package itself."""
    return sorted(
        f"{module} imports {target}"
        for module, targets in graph.items()
        if within(module, (layer,)) and module not in EXEMPT
        for target in targets
        if target == TOP or within(target, above)
    )


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle (its modules, the first repeated at the end), ``None`` when there is none."""
    done: set[str] = set()

    def visit(module: str, path: list[str]) -> list[str] | None:
        if module in path:
            return [*path[path.index(module) :], module]
        if module in done or module in EXEMPT:
            return None
        for target in sorted(graph.get(module, ())):
            cycle = visit(target, [*path, module])
            if cycle:
                return cycle
        done.add(module)
        return None

    for module in sorted(graph):
        cycle = visit(module, [])
        if cycle:
            return cycle
    return None


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return import_graph()


def test_common_imports_nothing_above_it(graph):
    assert upward_imports(graph, "sb3_modap.common", ABOVE_COMMON) == []


def test_dataset_tooling_imports_no_algorithm_or_suite(graph):
    assert upward_imports(graph, "sb3_modap.datasets", ABOVE_DATASETS) == []


def test_no_import_cycle(graph):
    assert find_cycle(graph) is None


def test_graph_sees_what_the_package_imports(graph):
    """The walk reads what the layers rest on: top-level, function-level and module imports of every form."""
    assert "sb3_modap.common.dataset_lookup" in graph["sb3_modap.common.data"]  # `from sb3_modap.common import x`
    assert "sb3_modap.common.dataset_lookup" in graph["sb3_modap.benchmark.job"]  # inside a function
    assert "sb3_modap.datasets" in graph["sb3_modap.collect"]
    assert len(graph) > 40


def copy_of_the_package(tmp_path: Path, file: str, added: str) -> Path:
    """A copy of the package's sources with ``added`` appended to ``file`` (relative to the package)."""
    root = tmp_path / "sb3_modap"
    for path in PACKAGE.rglob("*.py"):
        copy = root / path.relative_to(PACKAGE)
        copy.parent.mkdir(parents=True, exist_ok=True)
        copy.write_text(path.read_text())
    (root / file).write_text((root / file).read_text() + "\n" + added)
    return root


@pytest.mark.parametrize(
    "file, added, imported",
    [
        ("common/recurrent/buffers.py", "from sb3_modap.modap.modap import MoDAP\n", "sb3_modap.modap.modap"),
        ("common/data.py", "def f():\n    from sb3_modap.datasets import collect_dataset\n", "sb3_modap.datasets"),
        ("common/save_util.py", "def f():\n    import sb3_modap.benchmark.job\n", "sb3_modap.benchmark.job"),
        ("common/callbacks.py", "from sb3_modap import zoo\n", "sb3_modap.zoo"),
        ("common/recurrent/policies.py", "from ...modap import diversity\n", "sb3_modap.modap.diversity"),
        ("common/rollout.py", "from sb3_modap import hub\n", "sb3_modap.hub"),
    ],
)
def test_an_upward_import_fails_the_check(tmp_path, file, added, imported):
    """The layer check on a copy of the package with one such import added to ``common/`` fails, naming it."""
    graph = import_graph(copy_of_the_package(tmp_path, file, added))
    assert f"{module_name(tmp_path / 'sb3_modap' / file, tmp_path / 'sb3_modap')} imports {imported}" in upward_imports(
        graph, "sb3_modap.common", ABOVE_COMMON
    )


def test_a_tooling_import_of_the_algorithm_fails_the_check(tmp_path):
    for added, imported in (
        ("def f():\n    from sb3_modap import MoDAP\n", TOP),
        ("import sb3_modap.modap\n", "sb3_modap.modap"),
    ):
        graph = import_graph(copy_of_the_package(tmp_path / imported, "datasets/recipe.py", added))
        assert upward_imports(graph, "sb3_modap.datasets", ABOVE_DATASETS) == [f"sb3_modap.datasets.recipe imports {imported}"]


@pytest.mark.parametrize(
    "file, added",
    [
        ("common/save_util.py", "from sb3_modap.common.offline_algorithm import OfflineAlgorithm\n"),
        ("common/dataset_errors.py", "def f():\n    from sb3_modap.common.data import OfflineData\n"),
    ],
)
def test_an_import_circle_fails_the_check(tmp_path, file, added):
    cycle = find_cycle(import_graph(copy_of_the_package(tmp_path, file, added)))
    assert cycle is not None and module_name(tmp_path / "sb3_modap" / file, tmp_path / "sb3_modap") in cycle


def private_overrides(source: str, bases: tuple[str, ...] = ("MoDAP", "OfflineAlgorithm")) -> list[str]:
    """The private methods that classes deriving from ``bases`` define (dunder methods aside)."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ClassDef) and any(ast.unparse(base).split(".")[-1] in bases for base in node.bases):
            found += [
                f"{node.name}.{item.name}"
                for item in node.body
                if isinstance(item, ast.FunctionDef | ast.AsyncFunctionDef)
                and item.name.startswith("_")
                and not item.name.endswith("__")
            ]
    return found


def test_no_benchmark_script_overrides_a_private_method_of_modap():
    """A benchmark is a user of the package: it plugs into public seams (``rollout_source``, callbacks), or it drifts
    from the code it measures."""
    scripts = sorted((PACKAGE.parent / "benchmarks").glob("*.py"))
    assert scripts
    assert [f"{path.name}: {name}" for path in scripts for name in private_overrides(path.read_text())] == []
    assert private_overrides("class Sim(MoDAP):\n    def _generate_rollouts(self):\n        pass\n") == [
        "Sim._generate_rollouts"
    ]
