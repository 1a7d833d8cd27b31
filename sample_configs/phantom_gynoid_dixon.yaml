# A gynoid (hips, buttocks, thighs) subject: Dixon fat and water images of the pelvis.
phantom:
  preset: gynoid
scan:
  contrast: dixon
  shape: [256, 192, 96]
  spacing_mm: [1.8, 1.8, 4.0]
  region: pelvis
  seed: 2
