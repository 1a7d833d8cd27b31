"""Shared fixtures. Off-screen rendering is set up before PyVista is imported anywhere."""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
os.environ.setdefault("PYVISTA_OFF_SCREEN", "true")
os.environ.setdefault("MPLBACKEND", "Agg")

import shutil  # noqa: E402
import tempfile  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
#: Real scans and reference anatomies, laid beside the repository (see ../shared/data/README.md).
DATA = Path(os.environ.get("MRI_ANATOMY_DATA", REPO.parent / "shared" / "data"))


def pytest_configure(config):
    """The package's disk cache (:mod:`mri_anatomy._cache`) in a folder of this test run's
    own, shared by its workers, subprocesses and notebook kernels (they inherit the
    environment) and removed at its end: every run starts as cold as a fresh machine, and
    leaves nothing in the user's cache. ``MRI_ANATOMY_CACHE`` set beforehand is kept."""
    if hasattr(config, "workerinput") or os.environ.get("MRI_ANATOMY_CACHE"):
        return
    folder = tempfile.mkdtemp(prefix="mri_anatomy-test-cache-")
    config._mri_anatomy_cache = folder
    os.environ["MRI_ANATOMY_CACHE"] = folder


def pytest_unconfigure(config):
    folder = getattr(config, "_mri_anatomy_cache", None)
    if folder is not None:
        shutil.rmtree(folder, ignore_errors=True)
        os.environ.pop("MRI_ANATOMY_CACHE", None)


#: Seconds each of the slowest modules took, all its tests together (``--durations`` and the
#: JUnit report of the suite on 2 cores, 2026-12-23, at e491dbc). The modules run heaviest
#: first, so that on several workers (``--dist loadscope``: a module on one worker) no long
#: one starts last while the other workers idle; the others follow in their usual order. Only
#: the wall time depends on it: refresh it when a module grows or shrinks by a minute.
MODULE_SECONDS = {
    "test_notebooks_real": 423, "test_placement": 192, "test_batch": 157,
    "test_transfer_real": 142, "test_segment": 136, "test_notebooks": 135,
    "test_chaos_real": 127, "test_register": 120, "test_subvoxel": 100, "test_transfer": 98,
    "test_cli": 94, "test_constraints_real": 92, "test_fat_editor": 69, "test_phantom": 53,
    "test_refine": 53, "test_constraints": 49, "test_results": 46, "test_bad_inputs": 37,
    "test_transfer_thighs": 35, "test_fat_editor_transfer": 34, "test_side_effects": 15,
}


def pytest_collection_modifyitems(config, items):
    """The slowest modules first (:data:`MODULE_SECONDS`); within a module, its own order."""
    def seconds(item):
        return MODULE_SECONDS.get(item.path.stem, 0)

    items.sort(key=seconds, reverse=True)    # stable: each module keeps its order


def data_path(*parts: str) -> Path:
    """Path inside the shared data folder; skips the test with a reason when it is absent."""
    path = DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not available: {path} is absent (see ../shared/data/README.md)")
    return path


def oblique_affine(spacing=(0.9, 0.9, 4.4), angles_deg=(20.0, -10.0, 35.0),
                   origin=(-100.0, 20.0, 7.0)) -> np.ndarray:
    """A voxel-to-RAS affine of ``spacing`` (mm), rotated by ``angles_deg`` about x, then y,
    then z (``Rz @ Ry @ Rx``): an oblique, anisotropic grid such as scanners write."""
    ax, ay, az = np.deg2rad(angles_deg)
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    a = np.eye(4)
    a[:3, :3] = rz @ ry @ rx @ np.diag(spacing)
    a[:3, 3] = origin
    return a


@pytest.fixture
def rng():
    return np.random.default_rng(20131104)


def save_transfer(folder, structures, *, skin=None, inputs=(), reference="test anatomy"):
    """A transfer result folder, as ``mri-anatomy transfer`` writes it, holding
    ``structures`` (Structures, or a mapping of name to Surface), the registered skin
    ``skin`` (default: a sphere round them, with (u,v)), recorded as made from ``inputs``."""
    from mri_anatomy.anatomy import Plane, ReferenceAnatomy, Structure
    from mri_anatomy.io import save_result
    from mri_anatomy.params import PipelineParams
    from mri_anatomy.result import PipelineResult
    from mri_anatomy.surface import Surface
    from mri_anatomy.tissue_classes import tissue_class_of

    if isinstance(structures, dict):
        structures = [Structure(n, tissue_class_of(n), m) for n, m in structures.items()]
    if skin is None:
        import trimesh

        pts = np.vstack([s.mesh.points_ras_mm for s in structures])
        ball = trimesh.creation.icosphere(subdivisions=3, radius=float(np.ptp(pts, 0).max()))
        skin = Surface(ball.vertices + pts.mean(0), ball.faces)
    if "uv" not in skin.point_data:
        skin = skin.with_point_data(uv=np.zeros((skin.n_points, 2)))
    anatomy = ReferenceAnatomy(reference, skin, tuple(structures),
                               Plane(skin.points_ras_mm.mean(0), [1.0, 0.0, 0.0]))
    return save_result(PipelineResult(PipelineParams(), reference=reference, anatomy=anatomy,
                                      registered_skin=skin), folder, inputs=inputs)
