"""Files: datasets and MCAP logs, written and read back.

Owns: :mod:`.dataset` (the sharded image datasets, their manifest and the gen-data
writer), :mod:`.import_images` (your own images and a CSV of states as such a dataset),
:mod:`.runlog` (``run.mcap``: both loops of a run, for Foxglove and for ``percopt
report``; its layout in :mod:`.runformat`, its 3D entities in :mod:`.runscene`, its reader
in :mod:`.runread`), :mod:`.records` (percopt's protobuf messages and their encoder) and
:mod:`.trainlog` (``train.mcap``: the training curves). It serializes the objects the
packages below make, so it may import all of them.

Paper: none; the formats are percopt's (docs/architecture.md).

May import: core, world, imaging, control, perception, runs.
"""
