# A lean character: a thin, even layer, a little more on the thighs; none under the scalp.
editor:
  unit: mm
parameters:
  "*": 3.0
  thigh_*: 6.0
  pelvis: 5.0
  skull: 0.0
