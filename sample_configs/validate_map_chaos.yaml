# Name map for `mri-anatomy validate`: BodyParts3D structures (sample_configs/
# reference_bodyparts3d.yaml) -> the manual labels of the CHAOS MRI cases in
# ../shared/data/scans/mr_abdomen_chaos (1 liver, 2 right kidney, 3 left kidney, 4 spleen).
labels:
  source: CHAOS challenge (T2-SPIR), manual
structures:
  organ_liver: [1]
  organ_kidney_R: [2]
  organ_kidney_L: [3]
  organ_spleen: [4]
