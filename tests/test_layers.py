"""The package's layers point one way: every import, at the top of a module or inside a function."""

import ast
import re
from pathlib import Path

import cbf_marl

PACKAGE = Path(cbf_marl.__file__).parent

ARCHITECTURE = PACKAGE.parent / "docs" / "architecture.md"


def _doc_table(heading: str) -> list[list[str]]:
    """The rows (cells) of the first Markdown table after the line that starts with ``heading``."""
    lines = ARCHITECTURE.read_text().splitlines()
    start = next(k for k, line in enumerate(lines) if line.startswith(heading))
    rows, seen = [], False
    for line in lines[start + 1 :]:
        if line.startswith("|"):
            seen = True
            cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
            if not set(cells[0]) <= set("-: "):
                rows.append(cells)
        elif seen:
            break
    return rows[1:]  # without the header


def _names(cell: str) -> list[str]:
    return [f"cbf_marl.{name}" for name in re.findall(r"`([A-Za-z_0-9]+)`", cell)]


# what docs/architecture.md says: lower layers never import higher ones; within a layer only the listed imports
LAYERS = [_names(cells[1]) for cells in _doc_table("## Layers")]
SAME_LAYER = {_names(cells[0])[0]: set(_names(cells[1])) for cells in _doc_table("Imports within a layer")}


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer(module: str) -> int:
    if module == "cbf_marl":
        return 3  # the package's own __init__ re-exports the math (cbf, qp) and the errors
    best = None
    for rank, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and (best is None or len(prefix) > best[1]):
                best = (rank, len(prefix))
    assert best is not None, f"{module} has no layer: add it to LAYERS"
    return best[0]


def imports() -> dict[str, set[str]]:
    modules = {module_name(p) for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for path in PACKAGE.rglob("*.py"):
        here = module_name(path)
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("cbf_marl"):
                for alias in node.names:
                    sub = f"{node.module}.{alias.name}"
                    found.add(sub if sub in modules else node.module)
            elif isinstance(node, ast.Import):
                found |= {a.name for a in node.names if a.name.startswith("cbf_marl")}
        graph[here] = found - {here}
    return graph


def test_every_import_points_down():
    wrong = [
        f"{importer} (layer {layer(importer)}) imports {imported} (layer {layer(imported)})"
        for importer, targets in imports().items()
        for imported in targets
        if layer(imported) > layer(importer)
    ]
    assert not wrong, "\n".join(wrong)


def _top(module: str) -> str:
    return ".".join(module.split(".")[:2])


def test_imports_within_a_layer_are_the_documented_ones():
    """Every import within a layer between two different modules is in docs/architecture.md's
    list, and every listed one happens (the list is the map, kept true)."""
    found: dict[str, set[str]] = {}
    for importer, targets in imports().items():
        for imported in targets:
            if importer == "cbf_marl" or imported == "cbf_marl" or _top(imported) == _top(importer):
                continue
            if layer(imported) == layer(importer):
                found.setdefault(_top(importer), set()).add(_top(imported))
    assert found == SAME_LAYER


def test_the_layer_table_covers_every_module():
    assert len(LAYERS) == 10 and all(LAYERS)
    for module in imports():
        layer(module)  # asserts it has one


def test_no_import_cycles():
    graph = imports()
    packages = {m for m in graph if (PACKAGE.parent / m.replace(".", "/") / "__init__.py").exists()}
    edges = {m: {t for t in targets if t not in packages} for m, targets in graph.items() if m not in packages}
    state: dict[str, int] = {}

    def visit(node, path):
        state[node] = 1
        for nxt in edges.get(node, ()):
            assert state.get(nxt) != 1, "import cycle: " + " -> ".join([*path, nxt])
            if nxt not in state:
                visit(nxt, [*path, nxt])
        state[node] = 2

    for module in edges:
        if module not in state:
            visit(module, [module])
    assert len(state) > 20


COMPARES_A_COMPUTE_NAME = re.compile(
    r"""(==|!=|\bin)\s*[(\[{]?\s*["'](numpy|numba)["']|["'](numpy|numba)["']\s*(==|!=)"""
    r"""|\bcompute\s*(==|!=)|\bcompute\s+(not\s+)?in\s*[(\[{]"""
)


def test_only_the_back_ends_compare_compute_names():
    """Every branch on ``compute`` is a method call on a back end object: no module outside
    ``cbf_marl/backends/`` compares a compute name (``compute == "numba"``, ``in ("numpy", ...)``)."""
    found = [
        f"{path.relative_to(PACKAGE.parent)}:{number}: {line.strip()}"
        for path in sorted(PACKAGE.rglob("*.py"))
        if "backends" not in path.relative_to(PACKAGE).parts
        for number, line in enumerate(path.read_text().splitlines(), 1)
        if COMPARES_A_COMPUTE_NAME.search(line.split("#")[0])
    ]
    assert not found, "\n".join(found)


def test_the_pattern_finds_a_comparison():
    assert COMPARES_A_COMPUTE_NAME.search('if self.compute == "numba":')
    assert COMPARES_A_COMPUTE_NAME.search("if compute in ('numpy', 'auto'):")
    assert COMPARES_A_COMPUTE_NAME.search("if config.compute != other:")
    assert not COMPARES_A_COMPUTE_NAME.search('backend = backends.resolve("numba")')
    assert not COMPARES_A_COMPUTE_NAME.search('if "compute" in run_kwargs:')


def test_the_engine_sits_below_the_shield_and_the_env_above_it():
    assert layer("cbf_marl.engine") < layer("cbf_marl.shield") < layer("cbf_marl.envs")
