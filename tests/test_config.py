"""One strict, recursive parameter loader: YAML into nested frozen dataclasses, the same sections
for every command, refusals that name the file, the section and the key."""

from __future__ import annotations

import pytest

from mri_anatomy.config import dump_config, from_mapping, load_config, section_to
from mri_anatomy.errors import InputError
from mri_anatomy.interpolate import HarmonicParams
from mri_anatomy.params import PipelineParams
from mri_anatomy.register import RegisterParams
from mri_anatomy.transfer import TransferParams

from .conftest import REPO


def test_nested_sections_become_nested_frozen_dataclasses():
    params = section_to(TransferParams, {"harmonic": {"tol": 1e-3}}, section="transfer")
    assert isinstance(params.harmonic, HarmonicParams) and params.harmonic.tol == 1e-3
    assert params.harmonic.max_iterations == HarmonicParams().max_iterations
    with pytest.raises(dataclasses_frozen_error()):
        params.harmonic.tol = 1.0


def dataclasses_frozen_error():
    import dataclasses

    return dataclasses.FrozenInstanceError


@pytest.mark.parametrize("text, message", [
    ("transfer:\n  harmonic: {tool: 0.001}\n",
     "section 'transfer.harmonic': unknown key 'tool' (did you mean 'tol'?)"),
    ("register:\n  radi_mm: [80, 40]\n", "unknown key 'radi_mm' (did you mean 'radii_mm'?)"),
    ("segmnt:\n  contrast: ct\n", "unknown section 'segmnt' (did you mean 'segment'?)"),
    ("register:\n  radii_mm: 5\n", "section 'register': radii_mm must be a list of numbers, "
                                   "got 5"),
    ("transfer:\n  grid_mm: fine\n", "grid_mm must be a number or null, got 'fine'"),
    ("segment:\n  bias_correction: 1\n", "bias_correction must be true or false"),
    ("fatmap:\n  texture_size: 256.5\n", "texture_size must be a whole number"),
    ("register:\n  init: auto\n  init: moments\n", "line 3: key 'init' is given twice"),
    ("transfer:\n  harmonic:\n    tol: 0.1\n    tol: 0.2\n", "key 'tol' is given twice"),
    ("transfer:\n  erosion: sideways\n", "section 'transfer': erosion must be 'normals' or "
                                         "'forest'"),
    ("register: [1, 2]\n", "section 'register' must be a mapping"),
    ("- a\n- b\n", "a mapping of sections"),
    ("register: {init: [\n", "not valid YAML"),
])
def test_a_bad_config_is_refused_naming_the_file_and_the_key(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        PipelineParams.from_file(path)
    assert str(err.value).startswith(str(path)) and message in str(err.value), str(err.value)


def test_numbers_yaml_reads_as_strings_are_numbers(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("transfer:\n  harmonic: {tol: 1e-3}\nregister:\n  converged_mm: 5E-2\n")
    params = PipelineParams.from_file(path)
    assert params.transfer.harmonic.tol == 0.001 and params.register.converged_mm == 0.05


def test_every_pipeline_parameter_round_trips_through_yaml(tmp_path):
    params = PipelineParams().updated({
        "segment": {"contrast": "ct", "skin_mm": 1.5},
        "register": {"init": "landmarks", "landmarks_reference": [[0, 0, 0], [1, 0, 0],
                                                                 [0, 1, 0]],
                     "landmarks_subject": [[0, 0, 1], [1, 0, 1], [0, 1, 1]],
                     "radii_mm": [100, 50]},
        "transfer": {"grid_mm": 5, "harmonic": {"tol": 0.005}}})
    assert params.register.radii_mm == (100.0, 50.0)
    assert params.register.landmarks_subject[1] == (1.0, 0.0, 1.0)
    path = tmp_path / "params.yaml"
    path.write_text(dump_config(params))
    assert PipelineParams.from_file(path) == params
    transform = RegisterParams(init="transform", transform=tuple(
        tuple(float(i == j) for j in range(4)) for i in range(4)))
    assert from_mapping(RegisterParams, load_config_text(tmp_path, dump_config(
        {"register": transform}))["register"]) == transform


def load_config_text(tmp_path, text):
    path = tmp_path / "x.yaml"
    path.write_text(text)
    return load_config(path)


def test_the_sample_configs_load_strictly():
    from mri_anatomy.fat_editor import load_editor_params
    from mri_anatomy.phantom import load_phantom_config
    from mri_anatomy.reference import ReferenceConfig
    from mri_anatomy.validate import check_name_map

    configs = sorted((REPO / "sample_configs").glob("*.yaml"))
    assert configs
    for path in configs:
        name = path.name
        if name.startswith("phantom_"):
            load_phantom_config(path)
        elif name.startswith("fat_editor_"):
            load_editor_params(path)
        elif name.startswith(("validate_map_", "constraints_map_")):
            check_name_map(path)
        elif name.startswith("reference_"):
            from_mapping(ReferenceConfig, load_config(path)["reference"], source=path,
                         where="reference")
        else:
            PipelineParams.from_file(path)


def test_a_reference_manifest_with_a_misspelt_key_is_refused(tmp_path):
    from mri_anatomy.reference import load_reference

    (tmp_path / "reference.yaml").write_text(
        "name: x\nunits: mm\nframe: RAS\nskin: skin.vtp\nlicence: CC0\n"
        "structures:\n  - {name: a, file: a.vtp, tisue_class: bone}\n")
    with pytest.raises(InputError, match="structures\\[0\\].*'tisue_class' \\(did you mean "
                                         "'tissue_class'\\?\\)"):
        load_reference(tmp_path)
    (tmp_path / "reference.yaml").write_text("name: x\nunit: mm\nstructures: []\n")
    with pytest.raises(InputError, match="'unit' \\(did you mean 'units'\\?\\)"):
        load_reference(tmp_path)
    config = tmp_path / "ref.yaml"
    config.write_text("reference:\n  path: .\n  frmae: LSA\n")
    with pytest.raises(InputError, match="ref.yaml: section 'reference': unknown key 'frmae'"):
        load_reference(config)
