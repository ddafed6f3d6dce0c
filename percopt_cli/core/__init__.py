"""The base every other package stands on: error kinds, the experiment file, atomic outputs.

Owns: :mod:`.errors` (every failure a user can cause, with its exit code), :mod:`.config`
(the pydantic model of the YAML experiment file, its sections in :mod:`.schema`, one line
per problem; every float finite), :mod:`.overrides` (the ``--set`` grammar),
:mod:`.yamlio` (reading YAML, error lines with ``FILE:LINE``), :mod:`.geometry` (convex
obstacles' clearances and tangent half-planes, batched: what the validators and the
simulator's free space both use), :mod:`.numerics` (arithmetic that valid values can still
break: overflowing times, RK4's stability limit), :mod:`.resources` (the memory and disk
a job needs, estimated from its config, and what the machine has), :mod:`.atomic`
(outputs built under a ``.partial-`` sibling and renamed when complete; one writer per
output), :mod:`.machine` (the CPU's model name and flags).

Paper: none directly; the config names every quantity of the paper's problem, Algorithm 1
and Theorem 1, with the defaults for what the paper leaves out (docs/config.md).

May import: nothing of percopt.
"""
