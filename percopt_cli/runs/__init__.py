"""Runs: the experiment built once, the closed loop, its report, parameter studies.

Owns: :mod:`.simulate` (the sampled-data loop batched over episodes and its
perfect-state twin), :mod:`.report` (figures and ``summary.json``), :mod:`.sweep`
(parameter studies on a process pool or a Dask cluster) and :mod:`.dask_peer` (whether
the peer at ``--scheduler tcp://...`` is a Dask scheduler, asked before distributed is).

Paper: the closed loop of Algorithm 1 with perception in the loop (Fig. 2, Fig. 3).

May import: core, world, imaging, control, perception.
"""
