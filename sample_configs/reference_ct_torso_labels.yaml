# A reference anatomy from a TotalSegmentator label map of a CT torso: one mesh per label by
# marching cubes, the skin from the CT's body outline (open where the field of view cuts it).
reference:
  labels: ../../shared/data/scans/ct_torso/seg_total_fast_multilabel.nii.gz
  names: ../../shared/data/scans/totalseg_class_maps.json   # its 'total' map is used
  image: ../../shared/data/scans/ct_torso/ct.nii.gz
  contrast: ct
  name: ct_torso (TotalSegmentator labels)
  licence: Apache-2.0 (TotalSegmentator reference files)
