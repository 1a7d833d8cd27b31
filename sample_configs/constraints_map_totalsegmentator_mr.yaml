# Constraints for `mri-anatomy transfer --constraints LABELS --constraints-map THIS`: BodyParts3D
# structures (sample_configs/reference_bodyparts3d.yaml) -> label ids of a TotalSegmentator
# 'total_mr' label map (ids as in ../shared/data/scans/totalseg_class_maps.json). Its MR task
# labels all vertebrae as one class (19), which no single BodyParts3D structure matches: the
# spine is left to the transfer. Delete the lines of structures you do not want held.
labels:
  source: TotalSegmentator total_mr
structures:
  bone_sacrum: [18]
  bone_hip_bone_L: [38]
  bone_hip_bone_R: [39]
  bone_femur_L: [36]
  bone_femur_R: [37]
  organ_liver: [5]
  organ_spleen: [1]
  organ_kidney_L: [3]
  organ_kidney_R: [2]
  organ_stomach: [6]
  organ_pancreas: [7]
  organ_gallbladder: [4]
  organ_heart: [22]
  organ_bladder: [16]
  muscle_gluteus_maximus_L: [40]
  muscle_gluteus_maximus_R: [41]
  muscle_gluteus_medius_L: [42]
  muscle_gluteus_medius_R: [43]
  muscle_iliopsoas_L: [48]
  muscle_iliopsoas_R: [49]
  muscle_erector_spinae_L: [46]     # autochthon_left
  muscle_erector_spinae_R: [47]
