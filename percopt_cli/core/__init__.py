"""The base every other package stands on: error kinds, the experiment file, atomic outputs.

Owns: :mod:`.errors` (every failure a user can cause, with its exit code), :mod:`.config`
(the pydantic model of the YAML experiment file, ``--set`` overrides, one line per
problem; every float finite), :mod:`.numerics` (arithmetic that valid values can still
break: overflowing times, RK4's stability limit), :mod:`.resources` (the memory and disk
a job needs, estimated from its config, and what the machine has), :mod:`.atomic`
(outputs built under a ``.partial-`` sibling and renamed when complete; one writer per
output), :mod:`.machine` (the CPU's model name and flags).

Paper: none directly; the config names every quantity of the paper's problem, Algorithm 1
and Theorem 1, with the defaults for what the paper leaves out (docs/config.md).

May import: nothing of percopt.
"""
