# Name map for `mri-anatomy validate`: the built-in (phantom) reference's organs -> the manual
# labels of a CHAOS MRI case (`mri-anatomy data fetch chaos_case_01`; ids 1 liver, 2 right
# kidney, 3 left kidney, 4 spleen). For the BodyParts3D reference: validate_map_chaos.yaml.
labels:
  source: CHAOS challenge (T2-SPIR), manual
structures:
  liver: [1]
  kidney_right: [2]
  kidney_left: [3]
  spleen: [4]
