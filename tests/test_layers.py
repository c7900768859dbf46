"""The layers point one way, read from the source (not from `sys.modules`): difflight imports
neither fitting nor data_synth, data_synth not fitting; the shading core imports no edge
library or edge module; no package's modules form an import circle, and no fitting module
imports a sibling inside a function (to dodge one)."""

import ast
import pathlib
import subprocess
import sys

import pytest

import data_synth
import difflight
import fitting


ROOTS = {p.__name__: pathlib.Path(p.__file__).parent for p in (difflight, fitting, data_synth)}
# The shading core: materials, lights, the lighting model, the equation over samples and
# buffers. Edges: the rasterizer (trimesh, embree), image I/O (OpenImageIO), scene files.
CORE = ("_custom_types", "_errors", "_safe", "_normals", "_color", "_material", "_light",
        "_model", "_phong", "_gbuffer", "_shade")
EDGE_MODULES = {"_raster", "_io", "_scene"}
EDGE_LIBRARIES = {"trimesh", "embreex", "rtree", "OpenImageIO", "matplotlib", "scipy"}


def _imports(path: pathlib.Path, *, top_level_only: bool = False):
    """`(absolute package or None, relative module or None, at top level)` of every import."""
    tree = ast.parse(path.read_text())
    top = {id(node) for node in tree.body}
    for node in ast.walk(tree):
        at_top = id(node) in top
        if top_level_only and not at_top:
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name.split(".")[0], None, at_top
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                yield node.module.split(".")[0], None, at_top
            else:
                yield None, (node.module or "").split(".")[0], at_top


def _modules(package: str):
    return sorted(ROOTS[package].glob("*.py"))


@pytest.mark.parametrize("package,forbidden", [
    ("difflight", {"fitting", "data_synth"}),
    ("data_synth", {"fitting"}),
])
def test_lower_layers_never_import_upper_ones(package, forbidden):
    for path in _modules(package):
        absolute = {a for a, _, _ in _imports(path) if a}
        assert not absolute & forbidden, (path.name, absolute & forbidden)


def test_shading_core_imports_no_edge():
    for name in CORE:
        path = ROOTS["difflight"] / f"{name}.py"
        found = list(_imports(path))
        libraries = {a for a, _, _ in found if a} & EDGE_LIBRARIES
        modules = {r for _, r, _ in found if r} & EDGE_MODULES
        assert not libraries and not modules, (name, libraries, modules)


def test_edge_libraries_stay_in_their_edge_module():
    homes = {"trimesh": {"_raster"}, "OpenImageIO": {"_io"}}
    for path in _modules("difflight"):
        for library, home in homes.items():
            if any(a == library for a, _, _ in _imports(path)):
                assert path.stem in home, (library, path.name)


@pytest.mark.parametrize("package", ["difflight", "fitting", "data_synth"])
def test_no_import_circle(package):
    """Counting imports inside functions too: a deferred import cannot hide a circle."""
    graph = {path.stem: {r for _, r, _ in _imports(path) if r} for path in _modules(package)}
    graph.pop("__init__")
    done, active = set(), []

    def visit(module):
        assert module not in active, f"import circle: {' -> '.join(active + [module])}"
        if module in done:
            return
        active.append(module)
        for other in graph.get(module, ()):
            visit(other)
        active.pop()
        done.add(module)

    for module in graph:
        visit(module)


def test_fitting_imports_its_modules_at_the_top():
    """Each fitting module sits below the ones that use it, so none needs a deferred import
    of a sibling (only edges are deferred, for import time: `data_synth` in the CLI)."""
    for path in _modules("fitting"):
        inner = [r for _, r, top in _imports(path) if r and not top]
        assert not inner, f"fitting/{path.name} imports {inner} inside a function"


def test_matplotlib_is_imported_only_where_a_picture_is_drawn():
    """`import fitting` loads no matplotlib (an optional extra), and nothing switches the
    user's backend."""
    code = "import sys, fitting, data_synth; print('matplotlib' in sys.modules)"
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=True).stdout.strip()
    assert loaded == "False"
    for package in ROOTS:
        for path in _modules(package):
            assert "matplotlib.use(" not in path.read_text(), path
