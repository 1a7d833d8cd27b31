# MakeHuman's base body (hm08): a skin with its own UVs and no structures (CC0 1.0).
reference:
  path: ../../shared/data/reference/makehuman
  manifest: names.csv     # the rig row (default.mhskel) is not a mesh and is skipped
  units: m
  frame: LSA              # MakeHuman: +y up, +z anterior, +x the character's left
  name: MakeHuman hm08 base body
  licence: CC0-1.0
