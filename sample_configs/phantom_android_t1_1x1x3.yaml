# An android (belly, flanks) subject: abdominal T1 at 1 x 1 x 3 mm, slightly rotated in the
# scanner, with a mild left-right asymmetry.
phantom:
  preset: android
  asymmetry: 0.04
  rotation_deg: [0.0, 2.0, 4.0]
  shift_mm: [6.0, -4.0, 0.0]
scan:
  contrast: t1
  shape: [420, 300, 60]
  spacing_mm: [1.0, 1.0, 3.0]
  region: abdomen
  axcodes: LPS
  noise: 0.02
  bias: 0.25
  seed: 1
