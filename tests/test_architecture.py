"""The floors of the package, read from its source: no import circles; numerical stages never
import drawing, the commands or the chain (at the top of a module or inside a function); io
knows the data types and no stage; the commands leave the stages to the chain; the library
never chooses Matplotlib's backend."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from .conftest import REPO

PACKAGE = REPO / "mri_anatomy"

#: the layers above the numerical stages: the chain, the commands, the drawing
CHAIN = {"mri_anatomy.pipeline"}
COMMANDS = {"mri_anatomy.cli", "mri_anatomy.batch", "mri_anatomy.demo"}
DRAWING_PREFIX = "mri_anatomy.viz"
#: modules that run a stage of the method (the chain calls them; the commands do not)
STAGES = {"mri_anatomy.segment", "mri_anatomy.thickness", "mri_anatomy.register",
          "mri_anatomy.transfer", "mri_anatomy.interpolate", "mri_anatomy.field",
          "mri_anatomy.mesh_ops"}
#: what io may import: the data types and the floors under them
IO_MAY_IMPORT = {"mri_anatomy.errors", "mri_anatomy.config", "mri_anatomy.volume",
                 "mri_anatomy.surface", "mri_anatomy.anatomy", "mri_anatomy.fatmap",
                 "mri_anatomy.result", "mri_anatomy.params", "mri_anatomy.provenance",
                 "mri_anatomy.tissue_classes", "mri_anatomy.affines", "mri_anatomy.itk"}


def _name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(path: Path, *, everywhere: bool) -> set[str]:
    """The modules ``path`` imports (``everywhere``: also inside functions), absolute."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    name = _name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    nodes = ast.walk(tree) if everywhere else tree.body
    out = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if node.module:
                out.add(target)
            out.update(f"{target}.{a.name}" for a in node.names
                       if f"{target}.{a.name}" in MODULES)
    return out


def _graph() -> dict[str, set[str]]:
    return {m: {t for t in _imports(p, everywhere=False) if t in MODULES and t != m}
            for m, p in MODULES.items()}


def test_no_import_circles():
    graph = _graph()
    seen: dict[str, int] = {}          # 1 on the path, 2 done
    cycles = []

    def visit(m, path):
        seen[m] = 1
        for t in graph[m]:
            if seen.get(t) == 1:
                cycles.append(path[path.index(t):] + [t])
            elif t not in seen:
                visit(t, path + [t])
        seen[m] = 2

    for m in graph:
        if m not in seen:
            visit(m, [m])
    assert not cycles, cycles


def test_the_imports_inside_functions_are_seen():
    """A check that could not see a function's own imports would pass on a lazy import."""
    slices = MODULES["mri_anatomy.viz.slices"]
    assert "skimage.measure" in _imports(slices, everywhere=True)
    assert "skimage.measure" not in _imports(slices, everywhere=False)


NUMERICAL = sorted(m for m in MODULES if m not in CHAIN | COMMANDS | {"mri_anatomy"}
                   and not m.startswith(DRAWING_PREFIX))


@pytest.mark.parametrize("module", NUMERICAL)
def test_numerical_stages_never_draw_nor_call_the_commands(module):
    imported = _imports(MODULES[module], everywhere=True)
    bad = sorted(i for i in imported if i.split(".")[0] == "matplotlib"
                 or i.startswith(DRAWING_PREFIX) or i in COMMANDS | CHAIN)
    assert not bad, f"{module} imports {bad}"


@pytest.mark.parametrize("module", sorted(m for m in MODULES if m.startswith("mri_anatomy.io")))
def test_io_knows_the_data_types_and_no_stage(module):
    imported = {i for i in _imports(MODULES[module], everywhere=True)
                if i.startswith("mri_anatomy") and not i.startswith("mri_anatomy.io")}
    assert imported <= IO_MAY_IMPORT, sorted(imported - IO_MAY_IMPORT)


@pytest.mark.parametrize("module", sorted(COMMANDS))
def test_the_commands_leave_the_stages_to_the_chain(module):
    """A command may name a stage's parameters (``RegisterParams``), never run the stage."""
    path = MODULES[module]
    package = _name(path).rpartition(".")[0]
    used = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.level and node.module:
            target = f"{package}.{node.module}" if node.level == 1 else node.module
            if target in STAGES:
                used += [f"{target}.{a.name}" for a in node.names
                         if not a.name.endswith("Params")]
        elif isinstance(node, ast.Import):
            used += [a.name for a in node.names if a.name in STAGES]
    assert not used, used


def test_importing_the_package_draws_nothing():
    """``import mri_anatomy`` gives the notebook API without importing Matplotlib; ``ma.viz``
    comes on first use."""
    import subprocess
    import sys

    code = ("import sys, mri_anatomy as ma; assert 'matplotlib' not in sys.modules; "
            "ma.viz.plot_transfer; assert 'matplotlib' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


def test_only_the_command_chooses_a_matplotlib_backend():
    for module, path in MODULES.items():
        text = path.read_text(encoding="utf-8")
        if "matplotlib.use(" in text or "switch_backend(" in text:
            assert module == "mri_anatomy.cli", module
