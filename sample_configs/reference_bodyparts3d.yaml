# The BodyParts3D whole male body as a reference anatomy (a separate data asset: CC BY-SA 2.1 JP,
# see its ATTRIBUTION.txt). Paths are relative to this file.
#   python -c "from mri_anatomy.reference import load_reference; print(load_reference('sample_configs/reference_bodyparts3d.yaml'))"
reference:
  path: ../../shared/data/reference/bodyparts3d
  manifest: names.csv     # file, structure, tissue, side; names come from the file stems
  units: m
  frame: LSA              # +x anatomical left, +y superior, +z anterior
  name: BodyParts3D 4.0 (male)
  licence: "CC BY-SA 2.1 JP, (c) The Database Center for Life Science; cite Mitsuhashi et al., NAR 2009"
