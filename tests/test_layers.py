"""The package's layers (docs/architecture.md), from the code's own imports — at module level and
inside functions alike: no module imports from a higher layer, and no imports go round in a
circle, not even within a layer."""

from __future__ import annotations

import ast
import importlib.util
import pathlib

import sim3fit

SRC = pathlib.Path(sim3fit.__file__).parent

# The modules that moved, by their old name: each now only warns and re-exports the new one.
MOVED = {"helmert": "geodesy.helmert", "sinex": "geodesy.sinex"}

# From the bottom. A module may import from its own layer and the ones before it.
LAYERS = [
    ("base", ["_core", "_cpu", "_core_testing", "_arrays", "_numbers", "_validate", "_covariances", "_provided"]),
    ("model", ["transform", "results"]),
    ("estimators", ["_fns", "_reevaluate", "_correlated", "_translation", "fit", "batch", "diagnostics", "robust",
                    "dask", "problems"]),
    ("files", ["io"]),
    ("applications", ["geodesy", "stereo", "trajectory"]),
    ("front ends", ["", "cli", "experiments"]),  # "": the package's face, sim3fit/__init__.py
    ("old names", list(MOVED)),  # deprecated modules that only re-export their new home
]


def module_name(path):
    parts = list(path.relative_to(SRC.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def is_module(name):
    """Whether `name` is a module (or package) of sim3fit, compiled ones included."""
    try:
        return importlib.util.find_spec(name) is not None
    except ModuleNotFoundError:
        return False


def imports():
    """{module: {imported sim3fit module}} over every import statement of the package."""
    graph = {}
    for path in SRC.rglob("*.py"):
        name = module_name(path)
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        found = graph.setdefault(name, set())
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if not target.startswith("sim3fit"):
                    continue
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    found.add(sub if is_module(sub) else target)
            elif isinstance(node, ast.Import):
                found.update(a.name for a in node.names if a.name.startswith("sim3fit"))
        found.discard(name)
    return graph


def layer_of(module):
    rest = module.split(".")[1:] if "." in module else [""]
    top = rest[0]
    if top.startswith("_core_"):
        top = "_core"  # the compiled variants
    for k, (_, members) in enumerate(LAYERS):
        if top in members:
            return k
    raise AssertionError(f"{module} is in no layer of LAYERS: give it one")


def test_every_module_has_a_layer_and_imports_only_downward():
    graph = imports()
    upward = sorted(f"{m} ({LAYERS[layer_of(m)][0]}) imports {t} ({LAYERS[layer_of(t)][0]})"
                    for m, targets in graph.items() for t in targets if layer_of(t) > layer_of(m))
    assert upward == []


def test_no_imports_go_round_in_a_circle():
    graph = imports()
    state, stack, circles = {}, [], []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for t in sorted(graph.get(m, ())):
            if state.get(t) == "open":
                circles.append(stack[stack.index(t):] + [t])
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert circles == []


def test_the_value_types_methods_that_higher_layers_do_are_provided():
    # Similarity.to_helmert, SimilarityFit.diagnostics, ... (sim3fit/_provided.py): registered by
    # the modules that do the work, which `import sim3fit` loads
    from sim3fit import _provided

    assert set(_provided._IMPLEMENTATIONS) == {"Similarity.to_helmert", "Similarity.from_helmert",
                                               "SimilarityFit.helmert", "SimilarityFit.diagnostics",
                                               "SimilarityFitBatch.diagnostics"}


def test_no_module_of_the_package_imports_an_old_name():
    # sim3fit.helmert and sim3fit.sinex warn when imported: the package itself uses the new names
    old = {f"sim3fit.{name}" for name in MOVED}
    users = sorted(f"{m} imports {t}" for m, targets in imports().items() for t in targets
                   if t in old and m not in old)
    assert users == []
