"""A reference anatomy from a folder of meshes and its manifest (YAML or CSV), or from a
reference config (a ``reference:`` section pointing at a mesh folder or a label volume)."""

from __future__ import annotations

import csv
import os
import re
from dataclasses import dataclass
from pathlib import Path

from ..anatomy import SIDES, TISSUE_CLASSES, Plane, ReferenceAnatomy, Structure
from ..config import from_mapping, load_config, read_yaml
from ..errors import InputError, MissingInputError
from ..io import (
    SURFACE_SUFFIXES,
    UNITS_MM,
    frame_to_ras,
    load_labels,
    load_surface,
    load_volume,
    read_json,
    read_manifest,
    suffix_of,
)
from ..mesh_ops import weld
from ..provenance import checksum
from ..tissue_classes import tissue_class_of
from ._labels import reference_from_labels
from ._names import (
    is_axial,
    limb_charts,
    mirror_name,
    sagittal_plane_from_pairs,
    side_of,
    with_atlas,
)

__all__ = ["ReferenceConfig", "load_reference"]

_MANIFEST_NAMES = ("reference.yaml", "reference.yml", "manifest.yaml", "manifest.csv",
                   "names.csv")


def load_reference(path: str | os.PathLike, *, manifest: str | None = None,
                   units: str | None = None, frame: str | None = None,
                   licence: str | None = None, skin: str | None = None,
                   name: str | None = None) -> ReferenceAnatomy:
    """Load a reference anatomy from a folder of meshes and its manifest, or from a config
    file with a ``reference:`` section (see ``sample_configs/reference_*.yaml``).

    The manifest is YAML (``name``, ``units``, ``frame``, ``skin``, ``structures: [{name,
    file, tissue_class, side, mirror, axial}]``, ``sagittal_plane``, ``licence``) or a CSV table
    with at least ``file`` and a tissue column (``tissue`` or ``tissue_class``), optionally
    ``side`` and ``name``/``structure``: BodyParts3D's ``names.csv`` is one. A CSV carries no
    units or frame: give them (or a config that does). Missing sides, mirror partners, axial
    flags and tissue classes are derived from the names; a missing sagittal plane from the
    left/right pairs.
    """
    path = Path(path)
    if not path.exists():
        raise MissingInputError(path)
    if path.is_file() and path.suffix in (".yaml", ".yml") and _is_config(path):
        return _from_config(path)
    folder = path if path.is_dir() else path.parent
    manifest_path = folder / manifest if manifest else (path if path.is_file() else None)
    if manifest_path is None:
        found = [folder / n for n in _MANIFEST_NAMES if (folder / n).exists()]
        if not found:
            raise InputError(folder, f"no manifest found (looked for {', '.join(_MANIFEST_NAMES)})")
        manifest_path = found[0]
    if not manifest_path.exists():
        raise MissingInputError(manifest_path)
    if manifest_path.suffix == ".csv":
        entries = _read_csv_manifest(manifest_path)
        meta = {}
    else:
        meta, entries = _read_yaml_manifest(manifest_path)
    units = units or meta.get("units")
    frame = frame or meta.get("frame")
    if units is None or frame is None:
        raise InputError(manifest_path, "the manifest does not say its units and frame: give "
                                        "them in a reference config (units: m, frame: LSA for "
                                        "BodyParts3D, as sample_configs/"
                                        "reference_bodyparts3d.yaml does), or units= and "
                                        "frame= to load_reference")
    return _assemble(folder, manifest_path, entries, meta, units=units, frame=frame,
                     licence=licence, skin_file=skin, name=name)


@dataclass(frozen=True)
class ReferenceConfig:
    """The ``reference:`` section of a reference config (``sample_configs/reference_*.yaml``):
    a folder of meshes (``path``, and what its manifest does not say: ``manifest``, ``units``,
    ``frame``, ``skin``, ``name``, ``licence``), or a label volume (``labels``, with its
    ``names`` table and the key ``names_map`` that picks a map in it, and optionally the
    ``image`` the body's outline is segmented from, of ``contrast``). Paths are relative to
    the config's folder."""

    path: str | None = None
    manifest: str | None = None
    units: str | None = None
    frame: str | None = None
    skin: str | None = None
    name: str | None = None
    licence: str | None = None
    labels: str | None = None
    names: str | None = None
    names_map: str | None = None
    image: str | None = None
    contrast: str = "ct"

    def __post_init__(self):
        if (self.path is None) == (self.labels is None):
            raise ValueError("give 'path' (a folder of meshes) or 'labels' (a label volume), "
                             "one of the two")
        if self.units is not None and self.units not in UNITS_MM:
            raise ValueError(f"units must be one of {sorted(UNITS_MM)}, got {self.units!r}")
        if self.frame is not None:
            frame_to_ras(self.frame)        # refused, saying what a frame is


def _is_config(path: Path) -> bool:
    try:
        data = read_yaml(path)
    except InputError:
        return False
    return isinstance(data, dict) and set(data) == {"reference"}


def _from_config(path: Path) -> ReferenceAnatomy:
    section = load_config(path, sections=("reference",))["reference"]
    c = from_mapping(ReferenceConfig, section, source=path, where="reference")
    base = path.parent
    if c.labels is not None:
        names = _names_table(base / c.names, c.names_map, path) if c.names else None
        labels = load_labels(base / c.labels, names=names)
        image = load_volume(base / c.image) if c.image else None
        return reference_from_labels(labels, image=image, contrast=c.contrast, name=c.name,
                                     licence=c.licence or "")
    return load_reference(base / c.path, manifest=c.manifest, units=c.units, frame=c.frame,
                          licence=c.licence, skin=c.skin, name=c.name)


def _names_table(file: Path, key: str | None, config: Path) -> dict | Path:
    """The id-to-name table for a label volume: the JSON file itself, or, when it holds
    several maps (TotalSegmentator's class maps file: ``total``, ``body``...), the one ``key``
    picks (``total`` by default); :func:`~mri_anatomy.io.load_labels` checks the ids."""
    raw = read_json(file, what="JSON label table")
    if not (isinstance(raw, dict) and raw and all(isinstance(v, dict) for v in raw.values())):
        return file
    key = key or ("total" if "total" in raw else None)
    if key not in raw:
        raise InputError(config, f"names_map must pick one of {sorted(raw)} in {file.name}")
    return raw[key]


def _read_csv_manifest(path: Path) -> list[dict]:
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except (UnicodeDecodeError, csv.Error) as exc:
        raise InputError(path, f"not a CSV table ({exc})") from None
    if not rows or "file" not in rows[0]:
        raise InputError(path, "a CSV manifest needs a 'file' column")
    tissue_col = "tissue_class" if "tissue_class" in rows[0] else \
        "tissue" if "tissue" in rows[0] else None
    entries = []
    for row in rows:
        file = row["file"].strip()
        entries.append({"file": file, "name": row.get("name") or Path(file).stem.split(".")[0],
                        "tissue_class": row.get(tissue_col) if tissue_col else None,
                        "side": row.get("side") or None, "description": row.get("structure")})
    return entries


def _read_yaml_manifest(path: Path) -> tuple[dict, list[dict]]:
    data = read_manifest(path)
    entries = [{"name": st.get("name") or Path(st["file"]).stem, **st}
               for st in data["structures"] or []]
    if data.get("skin"):
        entries.insert(0, {"file": data["skin"], "name": "skin", "tissue_class": "skin"})
    for n, f in (data.get("surfaces") or {}).items():
        if n != "skin":
            entries.append({"file": f, "name": n, "surface": True})
    return data, entries


def _assemble(folder: Path, manifest_path: Path, entries: list[dict], meta: dict, *, units,
              frame, licence, skin_file, name) -> ReferenceAnatomy:
    skin, surfaces, structures = None, {}, []
    skipped = [e["file"] for e in entries if suffix_of(Path(e["file"])) not in SURFACE_SUFFIXES]
    entries = [e for e in entries if e["file"] not in skipped]  # a rig, notes: not meshes
    names = [e["name"] for e in entries]
    for e in entries:
        file = folder / e["file"]
        if not file.exists():
            raise InputError(manifest_path, f"lists {e['file']!r}, which is not in {folder}")
        cls = (e.get("tissue_class") or "").strip().lower() or None
        is_skin = (skin_file is not None and e["file"] == skin_file) or \
            (skin_file is None and (cls == "skin" or e["name"] == "skin") and skin is None)
        if skin_file is not None and cls == "skin" and not is_skin:
            continue
        mesh = load_surface(file, units=units, frame=frame)
        if is_skin:
            if mesh.n_points > 0.9 * mesh.n_faces:  # a soup of faces (an OBJ read per corner)
                mesh = weld(mesh, tol_mm=1e-4, by=("uv",) if "uv" in mesh.point_data else ())
            skin = mesh
            continue
        if e.get("surface") or re.search(r"skin", e["name"], re.I):
            key = "skin_inner" if re.search(r"inner", e["name"], re.I) else e["name"]
            surfaces[key] = mesh
            continue
        if cls not in TISSUE_CLASSES:
            cls = tissue_class_of(e["name"] + " " + (e.get("description") or ""))
        side = (e.get("side") or "").strip().lower() or side_of(e["name"])
        side = side if side in SIDES else "midline"
        mirror = e.get("mirror") or (mirror_name(e["name"], names) if side != "midline"
                                     else None)
        axial = bool(e["axial"]) if "axial" in e else is_axial(e["name"], cls, side)
        structures.append(Structure(e["name"], cls, mesh, side=side, mirror=mirror,
                                    axial=axial, label=e.get("label")))
    if skin is None:
        raise InputError(manifest_path, "lists no skin (a row with tissue 'skin', or 'skin:')")
    if meta.get("sagittal_plane"):
        plane = Plane.from_dict(meta["sagittal_plane"])
    else:  # from the left/right pairs; a skin alone: through its centre, normal along R
        plane = sagittal_plane_from_pairs(
            structures, fallback=Plane(skin.points_ras_mm.mean(0), [1.0, 0.0, 0.0]))
    if "uv" not in skin.point_data:
        skin = with_atlas(skin, limb_charts(skin, structures, plane), plane)
    return ReferenceAnatomy(
        name or meta.get("name") or folder.name, skin, tuple(structures), plane,
        surfaces=surfaces,
        provenance={"source": str(folder), "manifest": manifest_path.name, "units": units,
                    "frame": frame, "manifest_sha256": checksum(manifest_path),
                    "not_meshes_skipped": skipped},
        licence=licence or meta.get("licence") or _licence_of(folder))


def _licence_of(folder: Path) -> str:
    for name in ("ATTRIBUTION.txt", "LICENSE", "LICENCE", "LICENSE.txt"):
        f = folder / name
        if f.exists():
            first = f.read_text(encoding="utf-8", errors="replace").strip().splitlines()
            return f"see {name}: {first[0] if first else ''}"
    return "unknown"
