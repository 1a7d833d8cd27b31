"""The notebooks on real scans (``05_mri_cohort``: the ten CHAOS MRI; ``06_ct_with_constraints``:
the CT torso), run from the first cell to the last on the data of ../shared/data (skipped with
the folder's name when it is absent). The cohort notebook transfers the reference into its first
scan only here (``MRI_ANATOMY_COHORT_TRANSFERS=1``: the whole cohort takes about 25 minutes on 2
cores); its stored outputs are the whole cohort's. A module of its own, so that these long runs
take a worker of their own."""

from __future__ import annotations

from pathlib import Path

import pytest

from .conftest import DATA, data_path
from .test_notebooks import ON_DATA, assert_same_figures, nbformat, regenerate, run_notebook

pytestmark = [pytest.mark.data, pytest.mark.slow]


@pytest.mark.parametrize("path", ON_DATA, ids=[p.stem for p in ON_DATA])
def test_a_real_scan_notebook_runs(path: Path):
    pytest.importorskip("nbclient", reason="the test extras install nbclient")
    for folder in regenerate.needs_data(nbformat.read(path, as_version=4)):
        data_path(*folder.split("/"))
    stored, executed = run_notebook(path, env={"MRI_ANATOMY_DATA": str(DATA),
                                               "MRI_ANATOMY_COHORT_TRANSFERS": "1"})
    for pattern, tolerance, what in FIGURES[path.stem]:
        assert_same_figures(stored, executed, pattern, tolerance, what, name=path.stem)


#: What each notebook prints of the real scans, checked against its stored outputs: (the
#: lines' pattern, the tolerance of each number, what they are). The fat maps are
#: deterministic; the transfers go through ITK's registrations, which a library's new
#: version can move by a figure or two.
FIGURES = {
    "05_mri_cohort": [
        (r"^(chaos_case_\d+) +median +([\d.]+) mm \(anterior +([\d.]+) +right +([\d.]+) +"
         r"posterior +([\d.]+) +left +([\d.]+)\) +fat ([\d.]+) l",
         (0.15,) * 6, "fat thickness (median, by side; mm) and volume (l)"),
        (r"^(chaos_case_\d+) +placed at +([-\d.]+) mm .*mean Dice ([\d.]+)",
         (5.0, 0.03), "placement height (mm) and mean Dice of the four organs"),
    ],
    "06_ct_with_constraints": [
        (r"^(by itself|held) +mean Dice of the \d+ structures held in neither: ([\d.]+)",
         (0.03,), "mean Dice of the structures not held"),
        (r"^((?:bone|organ|muscle)_\w+) +([\d.]+) +([\d.]+)(?: +held)?$",
         (0.05, 0.05), "Dice by itself and held"),
    ],
}
