"""The layer rules of docs/architecture.md, checked on the real import graph of the package.

The graph is read from the source (every ``import``, at module top or inside a function), so a
lazy import cannot hide a forbidden dependency or a circle; a subprocess then checks that reading
data really leaves torch unloaded."""

import ast
import pathlib
import subprocess
import sys

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "mmdl"

# Lowest first (docs/architecture.md): a module imports only from its own layer or those below.
LAYERS = {
    "mmdl.data": 1, "mmdl.products": 1, "mmdl.sky": 1, "mmdl.geometry": 1,
    "mmdl.nets": 2,
    "mmdl.store": 3, "mmdl.catalog": 3, "mmdl.readers": 3, "mmdl.convert": 3, "mmdl.cutouts": 3,
    "mmdl.interchange": 3, "mmdl.s10_layout": 3, "mmdl.beams": 3, "mmdl.pysm": 3,
    "mmdl.mock": 4, "mmdl.pipeline": 4, "mmdl.bulk": 4, "mmdl.train": 4, "mmdl.simulation": 4,
    "mmdl.stats": 4,
    "mmdl.report": 5,
    "mmdl.cli": 6,
}
NO_TORCH = ("mmdl.products", "mmdl.sky", "mmdl.geometry", "mmdl.store", "mmdl.catalog", "mmdl.readers",
            "mmdl.convert", "mmdl.cutouts", "mmdl.interchange", "mmdl.beams", "mmdl.pysm", "mmdl.stats",
            "mmdl.report")


def module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in PACKAGE.rglob("*.py")}


def imports_of(name: str) -> set[str]:
    """Every module ``name`` imports (mmdl modules resolved to the deepest existing one; others by
    their top-level name), at module top or inside functions."""
    tree = ast.parse(MODULES[name].read_text())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            targets = [f"{node.module}.{a.name}" for a in node.names] + [node.module]
        else:
            continue
        for t in targets:
            if not t.startswith("mmdl"):
                found.add(t.split(".")[0])
                continue
            while t and t not in MODULES:
                t = t.rpartition(".")[0]
            if t and t != name and not name.startswith(t + "."):  # a package's own submodules may import it
                found.add(t)
    return found


GRAPH = {name: imports_of(name) for name in MODULES}


def closure(name: str) -> set[str]:
    seen, todo = set(), [name]
    while todo:
        for dep in GRAPH.get(todo.pop(), ()):
            if dep not in seen:
                seen.add(dep)
                todo.append(dep)
    return seen


def layer(name: str) -> int | None:
    for prefix, n in LAYERS.items():
        if name == prefix or name.startswith(prefix + "."):
            return n
    return None


def in_(name: str, *prefixes: str) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def test_every_module_has_a_layer():
    missing = sorted(m for m in MODULES if m != "mmdl" and layer(m) is None)
    assert not missing, f"place these modules in a layer (docs/architecture.md and LAYERS here): {missing}"


def test_no_import_circles():
    state, cycles = {}, []

    def visit(node, path):
        state[node] = "open"
        for dep in GRAPH.get(node, ()):
            if dep not in MODULES:
                continue
            if state.get(dep) == "open":
                cycles.append(path[path.index(dep):] + [dep])
            elif dep not in state:
                visit(dep, path + [dep])
        state[node] = "done"

    for m in sorted(MODULES):
        if m not in state:
            visit(m, [m])
    assert not cycles, "import circles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_modules_import_only_their_layer_or_below():
    bad = [f"{m} (layer {layer(m)}) imports {d} (layer {layer(d)})" for m in MODULES if m != "mmdl"
           for d in GRAPH[m] if d in MODULES and d != "mmdl" and layer(d) > layer(m)]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("prefix", NO_TORCH)
def test_data_layers_never_reach_torch(prefix):
    for m in (m for m in MODULES if in_(m, prefix)):
        reach = closure(m)
        assert "torch" not in reach and not any(in_(d, "mmdl.nets") for d in reach), m


def test_pipeline_never_imports_training_mock_statistics_report_or_bulk_jobs():
    for m in (m for m in MODULES if in_(m, "mmdl.pipeline")):
        bad = [d for d in closure(m)
               if in_(d, "mmdl.train", "mmdl.mock", "mmdl.stats", "mmdl.report", "mmdl.bulk")]
        assert not bad, f"{m} reaches {bad}"


def test_statistics_use_only_the_data_layers():
    """``stats`` sits in layer 4 beside training (whose calibration uses its grid-axis statistic) but
    reads products only: it imports layers 1 and 3, never the pipeline, training or the mock."""
    for m in (m for m in MODULES if in_(m, "mmdl.stats")):
        bad = [d for d in GRAPH[m] if d in MODULES and layer(d) in (2, 4) and not in_(d, "mmdl.stats")]
        assert not bad, f"{m} imports {bad}"


def test_nothing_imports_the_cli():
    assert not [m for m in MODULES if "mmdl.cli" in GRAPH[m]]


def test_reading_data_does_not_load_torch():
    code = ("import sys, mmdl; mmdl.open_product; mmdl.open_catalog; mmdl.cutout; "
            "import mmdl.readers, mmdl.convert, mmdl.interchange, mmdl.stats; "
            "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith('mmdl.nets')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_the_graph_is_read():  # the checks above are only as good as the graph
    assert "mmdl.pipeline.run" in MODULES and "mmdl.products" in GRAPH["mmdl.pipeline.corrections"]
    assert "torch" in closure("mmdl.pipeline.run")  # band inference loads the networks
