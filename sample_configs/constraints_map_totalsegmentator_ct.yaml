# Constraints for `mri-anatomy transfer --constraints LABELS --constraints-map THIS`: BodyParts3D
# structures (sample_configs/reference_bodyparts3d.yaml) -> label ids of a TotalSegmentator
# 'total' CT label map (v2 ids, as in ../shared/data/scans/totalseg_class_maps.json; label names
# work too when the label map carries them). Each structure named here whose label the map holds
# is fitted onto it and held by the transfer; delete the lines of structures you do not trust
# (a model's labels are not a manual truth) or that you want the transfer to place by itself.
# The same format as `validate --map` (sample_configs/validate_map_totalsegmentator.yaml).
labels:
  source: TotalSegmentator total (v2), CT
structures:
  bone_vert_thoracic: [32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43]   # T12 .. T1
  bone_vert_lumbar: [27, 28, 29, 30, 31]                                  # L5 .. L1
  bone_sacrum: [25]
  bone_hip_bone_L: [77]
  bone_hip_bone_R: [78]
  bone_femur_L: [75]
  bone_femur_R: [76]
  bone_sternum: [116]
  bone_ribs_L: [92, 93, 94, 95, 96, 97, 98, 99, 100, 101, 102, 103]
  bone_ribs_R: [104, 105, 106, 107, 108, 109, 110, 111, 112, 113, 114, 115]
  organ_liver: [5]
  organ_spleen: [1]
  organ_kidney_L: [3]
  organ_kidney_R: [2]
  organ_stomach: [6]
  organ_pancreas: [7]
  organ_gallbladder: [4]
  organ_heart: [51]
  organ_bladder: [21]
  muscle_gluteus_maximus_L: [80]
  muscle_gluteus_maximus_R: [81]
  muscle_gluteus_medius_L: [82]
  muscle_gluteus_medius_R: [83]
  muscle_iliopsoas_L: [88]
  muscle_iliopsoas_R: [89]
  muscle_erector_spinae_L: [86]     # autochthon_left
  muscle_erector_spinae_R: [87]
