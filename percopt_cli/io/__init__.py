"""Files: datasets and MCAP logs, written and read back.

Owns: :mod:`.dataset` (the sharded image datasets, their manifest and the gen-data
writer) and :mod:`.runlog` (``run.mcap``: both loops of a run, for Foxglove and for
``percopt report``). It serializes the objects the packages below make, so it may import
all of them.

Paper: none; the formats are percopt's (docs/architecture.md).

May import: core, world, imaging, control, perception, runs.
"""
