# Name map for `mri-anatomy validate` on a phantom subject: the built-in reference's
# structures -> the phantom's label names (its labels.nii.gz carries them in
# labels.labels.json). The demo's transferred trunk structures.
labels:
  source: mri_anatomy phantom
structures:
  vertebrae_T12: [vertebrae_T12]
  vertebrae_L1: [vertebrae_L1]
  vertebrae_L2: [vertebrae_L2]
  vertebrae_L3: [vertebrae_L3]
  vertebrae_L4: [vertebrae_L4]
  vertebrae_L5: [vertebrae_L5]
  sacrum: [sacrum]
  hip_left: [hip_left]
  hip_right: [hip_right]
  liver: [liver]
  kidney_left: [kidney_left]
  kidney_right: [kidney_right]
  spleen: [spleen]
  stomach: [stomach]
  iliopsoas_left: [iliopsoas_left]
  iliopsoas_right: [iliopsoas_right]
  autochthon_left: [autochthon_left]
  autochthon_right: [autochthon_right]
