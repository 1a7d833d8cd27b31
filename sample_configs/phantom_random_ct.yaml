# A random adult drawn with seed 42, CT of the whole trunk (HU, with the scanner table).
phantom:
  random: 42
scan:
  contrast: ct
  shape: [192, 144, 160]
  region: trunk
  noise: 0.02
  seed: 42
