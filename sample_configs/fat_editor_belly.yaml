# Fat editor parameters (mri-anatomy fat-edit TARGET --params this.yaml --out DIR): the fat
# around each bone (group) as a fraction of the depth from the skin to the nearest bone, after
# the paper's example: 0.4 for the pelvis and sacrum (a thick belly), 0 for the skull (no fat
# under the scalp). Names are the editor's handles (mri_anatomy.fat_editor.BONE_GROUPS, or the
# bones' own names with `groups: per_bone`); glob patterns work, later entries win.
editor:
  unit: fraction          # or mm: the parameters are thicknesses in millimetres
  groups: default
parameters:
  "*": 0.15
  pelvis: 0.4
  sacrum: 0.4
  spine_lumbar: 0.35
  skull: 0.0
  hand_*: 0.05
  foot_*: 0.05
weights:
  grid_mm: 12
