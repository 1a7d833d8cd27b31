"""Every command, given a corrupt or wrong input, exits with status 2 and a message that names
the file, and leaves no record that looks complete."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mri_anatomy.cli import main


@pytest.fixture
def junk(tmp_path):
    scan = tmp_path / "scan.nii.gz"
    scan.write_bytes(b"\x1f\x8b\x08\x00 not really gzip")
    mesh = tmp_path / "skin.vtp"
    mesh.write_text("<VTKFile>broken")
    yaml = tmp_path / "bad.yaml"
    yaml.write_text("transfer: {grid_mm: -1}\n")
    # asks for erosion along a forest, which a mesh target has not
    (tmp_path / "erosion.yaml").write_text("transfer: {erosion: forest}\n")
    # a readable skin with a fin: a triangle on an edge that two others share (not manifold)
    import trimesh

    from mri_anatomy.io import save_surface
    from mri_anatomy.surface import Surface

    ball = trimesh.creation.icosphere(subdivisions=3, radius=200.0)
    fin = [[*ball.faces[0, :2], len(ball.vertices)]]
    save_surface(Surface(np.vstack([ball.vertices, [[0, 0, 400.0]]]),
                         np.vstack([ball.faces, fin])), tmp_path / "fin.ply")
    return tmp_path, scan, mesh, yaml


@pytest.mark.parametrize("command", [
    ["fatmap", "{scan}", "--out", "{out}"],
    ["transfer", "{scan}", "--out", "{out}"],
    ["transfer", "{mesh}", "--fatmap", "{scan}", "--out", "{out}"],
    ["validate", "{tmp}", "--labels", "{scan}", "--map", "{yaml}", "--out", "{out}"],
    ["fat-edit", "{mesh}", "--params", "{yaml}", "--out", "{out}"],
    ["transfer", "{fin}", "--fatmap", "{scan}", "--out", "{out}"],
    ["transfer", "{fin}", "--fatmap", "{scan}", "--config", "{tmp}/erosion.yaml", "--out",
     "{out}"],
    ["fat-edit", "{fin}", "--params", "{belly}", "--out", "{out}"],
    ["batch", "{scan}", "--out", "{out}"],
])
def test_hostile_input_gives_a_clear_error(junk, capsys, command):
    tmp, scan, mesh, yaml = junk
    out = tmp / "out"
    belly = Path(__file__).parents[1] / "sample_configs" / "fat_editor_belly.yaml"
    args = [a.format(scan=scan, mesh=mesh, yaml=yaml, out=out, tmp=tmp, fin=tmp / "fin.ply",
                     belly=belly) for a in command]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "error:" in err and any(n in err for n in ("scan.nii.gz", "skin.vtp", "bad.yaml",
                                                       "result.json", "fin.ply: the skin "
                                                       "mesh is not manifold",
                                                       "erosion.yaml: transfer: erosion"))
    for record in ("result.json", "summary.tsv"):
        assert not (out / record).exists()


@pytest.mark.parametrize("command", ["fatmap", "transfer"])
def test_a_scan_too_large_for_memory_is_refused_up_front(tmp_path, capsys, monkeypatch, command):
    """The fat map's memory is estimated from the scan's size before any work (on a machine
    given 600 MiB here), and the scan named; nothing is written."""
    import mri_anatomy.pipeline as pipeline
    from mri_anatomy.io import save_volume
    from mri_anatomy.pipeline import FATMAP_BYTES_PER_VOXEL, check_fatmap_memory
    from mri_anatomy.volume import Volume

    scan = tmp_path / "big.nii"
    save_volume(Volume(np.zeros((64, 64, 64), np.float32), np.eye(4)), scan)
    monkeypatch.setattr(pipeline, "total_memory_bytes", lambda: 600 * 2 ** 20)
    out = tmp_path / "out"
    assert main([command, str(scan), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "big.nii: a fat map of its 64x64x64 voxels needs about" in err and "GiB" in err
    assert not out.exists() or not any(out.iterdir())
    # the estimate grows with the voxels, and a limit above it lets the scan through
    need = check_fatmap_memory((64, 64, 64), "x", limit_bytes=2 ** 40)
    assert check_fatmap_memory((128, 64, 64), "x", limit_bytes=2 ** 40) - need == \
        FATMAP_BYTES_PER_VOXEL * 64 ** 3
