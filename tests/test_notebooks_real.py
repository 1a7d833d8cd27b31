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
from .test_notebooks import ON_DATA, nbformat, regenerate, run_notebook

pytestmark = [pytest.mark.data, pytest.mark.slow]


@pytest.mark.parametrize("path", ON_DATA, ids=[p.stem for p in ON_DATA])
def test_a_real_scan_notebook_runs(path: Path):
    pytest.importorskip("nbclient", reason="the test extras install nbclient")
    for folder in regenerate.needs_data(nbformat.read(path, as_version=4)):
        data_path(*folder.split("/"))
    run_notebook(path, env={"MRI_ANATOMY_DATA": str(DATA), "MRI_ANATOMY_COHORT_TRANSFERS": "1"})
