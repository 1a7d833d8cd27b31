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
                                                       "transfer.json", "fin.ply: the skin "
                                                       "mesh is not manifold"))
    for record in ("fatmap.json", "transfer.json", "metrics.json", "fat_edit.json",
                   "summary.tsv"):
        assert not (out / record).exists()
