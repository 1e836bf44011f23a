"""The package's architecture, read from its source with ``ast``: imports go one way (no cycle
in the import graph, function-local imports included), no module uses another module's private
name, and the top level stays light (``import lightfit_torch`` and ``lightfit --help`` load no
torch)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import lightfit_torch

PACKAGE = Path(lightfit_torch.__file__).parent
ROOT = "lightfit_torch"


def _modules() -> dict[str, Path]:
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        found[name] = path
    return found


MODULES = _modules()


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(tree: ast.AST):
    """Every import node of ``tree``, at any depth, outside ``if TYPE_CHECKING:`` blocks."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node):
            stack.extend(node.orelse)
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def _edges(tree: ast.AST) -> tuple[set[str], list[str], dict[str, str]]:
    """The package modules ``tree`` imports, the private names it takes from other modules,
    and the local names bound to package modules (for attribute checks)."""
    targets: set[str] = set()
    private: list[str] = []
    aliases: dict[str, str] = {}
    for node in _imports(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith(ROOT):
                    targets.add(alias.name)
                    if alias.asname:
                        aliases[alias.asname] = alias.name
            continue
        if node.level or not (node.module or "").startswith(ROOT):
            continue
        for alias in node.names:
            submodule = f"{node.module}.{alias.name}"
            if submodule in MODULES:
                targets.add(submodule)
                aliases[alias.asname or alias.name] = submodule
                continue
            targets.add(node.module)
            if alias.name.startswith("_") and not alias.name.startswith("__"):
                private.append(f"{node.module}.{alias.name}")
    return targets, private, aliases


def _private_attributes(tree: ast.AST, aliases: dict[str, str]) -> list[str]:
    used = []
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name)
            and node.value.id in aliases
            and node.attr.startswith("_")
            and not node.attr.startswith("__")
        ):
            used.append(f"{aliases[node.value.id]}.{node.attr}")
    return used


def _graph() -> tuple[dict[str, set[str]], dict[str, list[str]]]:
    graph, private = {}, {}
    for name, path in MODULES.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        targets, names, aliases = _edges(tree)
        graph[name] = {t for t in targets if t != name and t in MODULES}
        names += _private_attributes(tree, aliases)
        private[name] = [n for n in names if not n.startswith(f"{name}.")]
    return graph, private


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` (its modules in order), or None."""
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for target in sorted(graph[node]):
            if state.get(target) == 1:
                return path[path.index(target) :] + [target]
            if target not in state and (found := visit(target)):
                return found
        state[node] = 2
        path.pop()
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_the_import_graph_has_no_cycle() -> None:
    graph, _ = _graph()
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))


def test_the_cycle_finder_finds_a_planted_cycle() -> None:
    graph, _ = _graph()
    graph = {name: set(targets) for name, targets in graph.items()}
    graph["lightfit_torch.frames"].add("lightfit_torch.fit")  # fit imports frames, indirectly
    assert _cycle(graph) is not None


def test_no_module_imports_another_modules_private_name() -> None:
    _, private = _graph()
    offenders = {name: names for name, names in private.items() if names}
    assert not offenders


def test_the_private_name_check_sees_both_forms() -> None:
    tree = ast.parse(
        "from lightfit_torch.ibl import _grid\nfrom lightfit_torch import native\nnative._lib\n"
    )
    _, names, aliases = _edges(tree)
    assert names == ["lightfit_torch.ibl._grid"]
    assert _private_attributes(tree, aliases) == ["lightfit_torch.native._lib"]


def test_every_subpackage_says_what_it_holds() -> None:
    for name, path in MODULES.items():
        if path.name == "__init__.py":
            assert ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))), name


def test_the_names_the_readme_teaches_import_from_the_top_level() -> None:
    for name in ("fit_files", "FitOptions", "fit_light_count", "fit_lights", "load_panorama",
                 "probe_radiance", "probe_normals", "shade", "dense_rel_rmse", "LightfitError"):
        assert getattr(lightfit_torch, name).__name__ == name
    assert set(lightfit_torch.__all__) <= set(dir(lightfit_torch))


def _imports_torch(code: str) -> bool:
    script = f"import sys\n{code}\nprint('torch' in sys.modules)"
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=True
    )
    return done.stdout.strip().splitlines()[-1] == "True"


def test_import_and_help_load_no_torch() -> None:
    assert not _imports_torch("import lightfit_torch")
    for argv in (["--help"], ["fit", "--help"], ["export", "--help"], ["--version"]):
        run = (
            f"from lightfit_torch.cli import main\ntry:\n    main({argv!r})\n"
            "except SystemExit:\n    pass"
        )
        assert not _imports_torch(run), argv
    assert _imports_torch("import lightfit_torch\nlightfit_torch.fit_lights")


def test_version_is_the_installed_distributions() -> None:
    from importlib import metadata

    done = subprocess.run(
        [sys.executable, "-m", "lightfit_torch", "--version"], capture_output=True, text=True,
        timeout=120, check=True,
    )  # fmt: skip
    assert done.stdout.strip() == f"lightfit {metadata.version('lightfit-torch')}"
