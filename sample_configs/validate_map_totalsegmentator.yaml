# Name map for `mri-anatomy validate`: BodyParts3D structures (the reference of
# sample_configs/reference_bodyparts3d.yaml) -> label ids of a TotalSegmentator 'total' label
# map (v2 ids, as in ../shared/data/scans/totalseg_class_maps.json). Label names work too
# when the label map carries them.
labels:
  source: TotalSegmentator total (v2)
structures:
  bone_vert_lumbar: [27, 28, 29, 30, 31]   # vertebrae_L5 .. vertebrae_L1
  bone_sacrum: [25]
  bone_hip_bone_L: [77]
  bone_hip_bone_R: [78]
  bone_femur_L: [75]
  bone_femur_R: [76]
  organ_kidney_L: [3]
  organ_kidney_R: [2]
  organ_liver: [5]
  organ_spleen: [1]
  organ_stomach: [6]
  organ_pancreas: [7]
  organ_heart: [51]
  organ_bladder: [21]
  organ_small_intestine: [18]
  organ_large_intestine: [20]
  muscle_iliopsoas_L: [88]
  muscle_iliopsoas_R: [89]
  muscle_gluteus_maximus_L: [80]
  muscle_gluteus_maximus_R: [81]
  muscle_gluteus_medius_L: [82]
  muscle_gluteus_medius_R: [83]
  muscle_erector_spinae_L: [86]             # autochthon_left
  muscle_erector_spinae_R: [87]
