"""The notebooks: stored with the outputs of the cells as they stand (``python
notebooks/regenerate.py``), and run from the first cell to the last on a fresh kernel, calling
only the package (no logic lives in a notebook). The phantom notebooks run here; those on real
scans in :mod:`tests.test_notebooks_real`. Running them is slow: deselect with
``-m "not slow"``."""

from __future__ import annotations

import types
from pathlib import Path

import pytest

from .conftest import REPO

nbformat = pytest.importorskip("nbformat", reason="the test extras install nbformat")

#: ``notebooks/regenerate.py``, read as a module (without writing its bytecode beside it)
regenerate = types.ModuleType("regenerate")
_source = REPO / "notebooks" / "regenerate.py"
regenerate.__file__ = str(_source)
exec(compile(_source.read_text(encoding="utf-8"), str(_source), "exec"), regenerate.__dict__)

NOTEBOOKS = regenerate.notebooks()
ON_DATA = [p for p in NOTEBOOKS if regenerate.needs_data(nbformat.read(p, as_version=4))]
ON_PHANTOM = [p for p in NOTEBOOKS if p not in ON_DATA]


def output_kinds(cell) -> list:
    """What a code cell showed, as kinds: each display's MIME types (a figure, a table, a
    value) and whether it printed; warnings on stderr are left out (they come and go with
    the libraries' versions)."""
    kinds = []
    for out in cell.get("outputs", []):
        if out["output_type"] in ("display_data", "execute_result"):
            kinds.append(("display", tuple(sorted(out["data"]))))
        elif out["output_type"] == "stream" and out["name"] == "stdout":
            kinds.append(("stdout",))
        elif out["output_type"] == "error":
            kinds.append(("error", out.get("ename")))
    return sorted(set(kinds))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_the_stored_outputs_are_those_of_the_stored_cells(path: Path):
    """Every code cell was run, in order, from the source it holds now (its recorded digest),
    by this version of the package, without an error; the notebook shows figures and stays
    within the size a repository browser shows (``regenerate.py --check``)."""
    problems = regenerate.stale(nbformat.read(path, as_version=4), path.name)
    assert not problems, "\n".join(problems)


def test_a_stale_notebook_is_told_apart():
    """A stored notebook with a cell edited, one run out of order, an error, an older
    version or too many figures: each said, naming the cell."""
    path = NOTEBOOKS[-1]
    fresh = nbformat.read(path, as_version=4)
    assert not regenerate.stale(fresh, path.name)
    code = [c for c in fresh.cells if c.cell_type == "code"]

    def edited(change):
        notebook = nbformat.read(path, as_version=4)
        change(notebook, [c for c in notebook.cells if c.cell_type == "code"])
        return "\n".join(regenerate.stale(notebook, path.name))

    assert "code cell 2" in edited(lambda nb, cells: setattr(cells[1], "source",
                                                             cells[1].source + "\n1 + 1"))
    assert "execution count" in edited(lambda nb, cells: setattr(cells[2], "execution_count",
                                                                 len(code) + 1))
    assert "stores an error" in edited(lambda nb, cells: cells[0].outputs.append(
        nbformat.v4.new_output("error", ename="ValueError", evalue="", traceback=[])))
    assert "stored by mri_anatomy 0.0.0" in edited(
        lambda nb, cells: nb.metadata["mri_anatomy"].update(version="0.0.0"))
    assert "MB, over" in edited(lambda nb, cells: cells[0].outputs.append(
        nbformat.v4.new_output("display_data", data={"image/jpeg": "A" * regenerate.MAX_BYTES})))
    assert "stores no figure" in edited(lambda nb, cells: [c.outputs.clear() for c in cells])


def run_notebook(path: Path, env: dict | None = None):
    """Run ``path`` as :mod:`notebooks/regenerate` does (in its folder, a fresh kernel) and
    check it: no cell fails, the folder is left as it was, and each code cell shows the
    kinds of output its stored one does (the figures drawn are those stored)."""
    before = sorted(p.name for p in path.parent.iterdir())
    executed = regenerate.execute(path, env=env, timeout=1200)
    assert sorted(p.name for p in path.parent.iterdir()) == before, "a notebook wrote files"
    stored = nbformat.read(path, as_version=4)
    pairs = zip([c for c in stored.cells if c.cell_type == "code"],
                [c for c in executed.cells if c.cell_type == "code"])
    for n, (old, new) in enumerate(pairs, start=1):
        assert output_kinds(new) == output_kinds(old), \
            f"{path.name}, code cell {n} shows {output_kinds(new)} where its stored outputs " \
            f"show {output_kinds(old)}: run `python notebooks/regenerate.py {path.stem}`"
    return stored, executed


def printed(notebook, pattern: str) -> dict[str, tuple[float, ...]]:
    """The figures a notebook printed on the lines ``pattern`` matches (a regular expression
    whose first group names the line and whose other groups are numbers), by name."""
    import re

    text = "".join(out.get("text", "") for cell in notebook.cells if cell.cell_type == "code"
                   for out in cell.get("outputs", [])
                   if out["output_type"] == "stream" and out["name"] == "stdout")
    return {m.group(1): tuple(float(v) for v in m.groups()[1:])
            for m in re.finditer(pattern, text, re.MULTILINE)}


def assert_same_figures(stored, executed, pattern: str, tolerance: tuple[float, ...], what: str,
                        *, name: str):
    """Each line ``pattern`` matches in the run notebook prints, within ``tolerance`` (one
    per number), the figures its stored outputs print for the same name: the notebook's
    figures are the code's (a change that moves them regenerates it, and says so)."""
    old, new = printed(stored, pattern), printed(executed, pattern)
    assert new, f"{name}: the run printed no {what}"
    for key, values in new.items():
        assert key in old, f"{name}: {key}'s {what} is not among the stored outputs"
        assert len(values) == len(old[key]) == len(tolerance), \
            f"{name}: {key}'s {what}: {len(values)} figures, {len(old[key])} stored, " \
            f"{len(tolerance)} tolerances"
        for value, was, tol in zip(values, old[key], tolerance):
            assert abs(value - was) <= tol, \
                f"{name}: {key}'s {what} {value} where the stored outputs print {was} (more " \
                f"than {tol} apart): run `python notebooks/regenerate.py {name}` and say why"


@pytest.mark.slow
@pytest.mark.parametrize("path", ON_PHANTOM, ids=[p.stem for p in ON_PHANTOM])
def test_a_phantom_notebook_runs(path: Path):
    pytest.importorskip("nbclient", reason="the test extras install nbclient")
    run_notebook(path)


def test_a_progress_bar_is_stored_as_a_reader_sees_it():
    """A stream's pieces joined and its carriage returns applied: a bar's updates become its
    last state; a bar that cleared itself leaves nothing."""
    new = nbformat.v4.new_output
    outputs = [new("stream", name="stderr", text="\rsegmenting 0/4"),
               new("stream", name="stderr", text="\rsegmenting 1/4"),
               new("stream", name="stdout", text="median 6.1 mm\n"),
               new("stream", name="stdout", text="median 8.6 mm\n"),
               new("display_data", data={"text/plain": "<Figure>"}),
               new("stream", name="stderr", text="\rplacing 2/4\r          \r")]
    kept = regenerate.coalesce_streams(outputs)
    assert [(o.output_type, o.get("name"), o.get("text")) for o in kept] == [
        ("stream", "stderr", "segmenting 1/4"),
        ("stream", "stdout", "median 6.1 mm\nmedian 8.6 mm\n"),
        ("display_data", None, None)]


def test_a_notebook_printing_other_figures_is_told_apart():
    """The figures a run prints are checked against the stored ones, line by line: the same
    pass, a figure moved beyond its tolerance fails naming the line, and a line the stored
    outputs lack fails too."""
    import copy

    new = nbformat.v4.new_output
    notebook = nbformat.v4.new_notebook()
    cell = nbformat.v4.new_code_cell("print(...)")
    cell.outputs = [new("stream", name="stdout",
                        text="case_1  mean Dice 0.711  12 s\ncase_2  mean Dice 0.540  9 s\n")]
    notebook.cells = [cell]
    pattern = r"^(case_\d+) +mean Dice ([\d.]+)"
    assert printed(notebook, pattern) == {"case_1": (0.711,), "case_2": (0.54,)}
    assert_same_figures(notebook, copy.deepcopy(notebook), pattern, (0.03,), "Dice", name="nb")
    moved = copy.deepcopy(notebook)
    moved.cells[0].outputs[0].text = "case_1  mean Dice 0.671  12 s\ncase_2  mean Dice 0.560\n"
    with pytest.raises(AssertionError, match="case_1's Dice 0.671 where the stored outputs"):
        assert_same_figures(notebook, moved, pattern, (0.03,), "Dice", name="nb")
    other = copy.deepcopy(notebook)
    other.cells[0].outputs[0].text = "case_3  mean Dice 0.711\n"
    with pytest.raises(AssertionError, match="case_3's Dice is not among the stored outputs"):
        assert_same_figures(notebook, other, pattern, (0.03,), "Dice", name="nb")
    with pytest.raises(AssertionError, match="1 figures, 1 stored, 2 tolerances"):
        assert_same_figures(notebook, notebook, pattern, (0.03, 0.03), "Dice", name="nb")
