# The lean reference subject, scanned over the trunk (T1, fat-bright).
# mri-anatomy phantom --config sample_configs/phantom_lean_reference.yaml --out ref
phantom:
  preset: lean
scan:
  contrast: t1
  shape: [160, 112, 160]
  region: trunk
  seed: 0
