"""Reference anatomies on disk: a folder of meshes and a YAML manifest.

The manifest (``reference.yaml``) is a mapping with these keys, each checked (a misspelt key is
refused, naming the nearest known one):

``name``, ``units`` (``mm``, ``cm``, ``m``), ``frame`` (``RAS``, ``LPS``... or BodyParts3D's
``LSA``), ``skin`` (its mesh file), ``surfaces`` (name -> file: ``skin_inner``, ``fascia``,
``eroded_skin``), ``sagittal_plane`` (``point_ras_mm``, ``normal``), ``structures`` (a list
of ``{name, file, tissue_class, side, mirror, axial, label, description}``), ``licence`` and
``provenance``. :func:`save_reference` writes every key; a hand-written manifest may leave
out what :func:`mri_anatomy.reference.load_reference` can derive from the names.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import yaml

from ..anatomy import SIDES, Plane, ReferenceAnatomy, Structure
from ..config import check_keys, read_yaml, to_plain
from ..errors import InputError
from ..provenance import provenance
from ._atomic import whole_folder, write_text
from ._records import write_record
from ._surfaces import load_surface, save_surface

__all__ = ["MANIFEST_KEYS", "STRUCTURE_KEYS", "read_manifest", "read_saved_reference",
           "save_reference", "write_reference"]

MANIFEST_KEYS = ("name", "units", "frame", "skin", "surfaces", "sagittal_plane", "structures",
                 "licence", "provenance")
STRUCTURE_KEYS = ("name", "file", "tissue_class", "side", "mirror", "axial", "label",
                  "description")


def read_manifest(path: str | os.PathLike) -> dict:
    """A reference manifest, its keys checked at every level (the structures' too)."""
    path = Path(path)
    data = read_yaml(path)
    if not isinstance(data, dict) or "structures" not in data:
        raise InputError(path, "a reference manifest is a mapping with 'structures' (a list of "
                               "{name, file, tissue_class, ...}) and 'skin'")
    check_keys(data, MANIFEST_KEYS, source=path, where="manifest")
    structures = data["structures"] or []
    if not isinstance(structures, list):
        raise InputError(path, "'structures' must be a list of {name, file, ...}")
    for i, st in enumerate(structures):
        if not isinstance(st, dict) or "file" not in st:
            raise InputError(path, f"structures[{i}] must be a mapping with at least 'file'")
        check_keys(st, STRUCTURE_KEYS, source=path, where=f"structures[{i}]")
    plane = data.get("sagittal_plane")
    if plane is not None:
        if not isinstance(plane, dict):
            raise InputError(path, "'sagittal_plane' must be {point_ras_mm, normal}")
        check_keys(plane, ("point_ras_mm", "normal"), source=path, where="sagittal_plane")
    surfaces = data.get("surfaces")
    if surfaces is not None and not isinstance(surfaces, dict):
        raise InputError(path, "'surfaces' must be a mapping of name to mesh file")
    return data


def write_reference(reference: ReferenceAnatomy, folder: str | os.PathLike, *,
                    skin_file: str = "meshes/skin.vtp", surface_files: dict | None = None,
                    mesh_dir: str = "meshes", suffixes: tuple[str, ...] = (".vtp",),
                    manifest: str = "reference.yaml") -> Path:
    """Write ``reference`` into a folder being built: its meshes (RAS mm; the skin as
    ``skin_file``, each other surface as ``surface_files[name]`` or ``MESH_DIR/NAME.vtp``,
    every structure once per suffix, the manifest naming the first) and the manifest."""
    folder = Path(folder)
    save_surface(reference.skin, folder / skin_file)
    surfaces = {}
    for name, surface in reference.surfaces.items():
        surfaces[name] = (surface_files or {}).get(name, f"{mesh_dir}/{name}.vtp")
        save_surface(surface, folder / surfaces[name])
    for s in reference.structures:
        for suffix in suffixes:
            save_surface(s.mesh, folder / mesh_dir / f"{s.name}{suffix}")
    text = {
        "name": reference.name, "units": "mm", "frame": "RAS", "skin": skin_file,
        "surfaces": surfaces,
        "sagittal_plane": {"point_ras_mm": reference.sagittal_plane.point.tolist(),
                           "normal": reference.sagittal_plane.normal.tolist()},
        "structures": [{"name": s.name, "file": f"{mesh_dir}/{s.name}{suffixes[0]}",
                        "label": None if s.label is None else int(s.label),
                        "tissue_class": s.tissue_class, "side": s.side, "mirror": s.mirror,
                        "axial": bool(s.axial)} for s in reference.structures],
        "licence": reference.licence,
        "provenance": to_plain(reference.provenance),
    }
    write_text(folder / manifest, yaml.safe_dump(text, sort_keys=False))
    return folder / manifest


def save_reference(reference: ReferenceAnatomy, folder: str | os.PathLike) -> Path:
    """Write ``reference`` as a folder (``meshes/*.vtp``, the skin with its (u,v), and
    ``reference.yaml``) that :func:`mri_anatomy.reference.load_reference` reads back; the
    folder is written whole (:func:`~mri_anatomy.io.whole_folder`)."""
    with whole_folder(folder) as tmp:
        write_reference(reference, tmp)
        write_record(tmp, "reference", {"reference": reference.name,
                                        "structures": reference.names},
                     provenance=provenance(step="save_reference"))
    return Path(folder)


def read_saved_reference(manifest: str | os.PathLike) -> ReferenceAnatomy:
    """A reference written by :func:`write_reference` (every key of every structure given,
    RAS mm, a skin with its (u,v)): no name is guessed, nothing is derived."""
    path = Path(manifest)
    data = read_manifest(path)
    folder = path.parent
    if data.get("units") != "mm" or data.get("frame") != "RAS":
        raise InputError(path, "not written by mri_anatomy (units mm, frame RAS expected)")
    try:
        structures = tuple(
            Structure(st["name"], st["tissue_class"], load_surface(folder / st["file"]),
                      side=st["side"] if st["side"] in SIDES else "midline",
                      mirror=st.get("mirror"), axial=bool(st["axial"]), label=st.get("label"))
            for st in data["structures"])
        plane = data["sagittal_plane"]
        return ReferenceAnatomy(
            data["name"], load_surface(folder / data["skin"]), structures,
            Plane(np.asarray(plane["point_ras_mm"], float), np.asarray(plane["normal"], float)),
            surfaces={n: load_surface(folder / f) for n, f in (data.get("surfaces") or {}).items()},
            provenance=data.get("provenance") or {}, licence=data.get("licence") or "")
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(path, f"an incomplete manifest ({type(exc).__name__}: {exc})") from None
