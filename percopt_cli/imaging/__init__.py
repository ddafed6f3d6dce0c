"""q(x): camera images of states, rendered in batches with seeded randomization.

Owns: :mod:`.render` (the renderer), :mod:`.paper` (the paper's effects), :mod:`.frame`
(the effect interface and how a pipeline is drawn), :mod:`.effects` (the
``realistic`` and ``hard`` presets: one module per effect and the ``EFFECTS`` registry),
:mod:`.kernels` and :mod:`.fx_kernels` (the compiled pixel loops, numba), :mod:`.warm`
(compiling them as a step of its own), :mod:`.cache` (where numba keeps them) and
:mod:`.visibility` (whether the vehicle survives the camera: the solvability check). Only
this package imports numba.

Paper: the measurement ``zeta_k = q(x(k tau))`` of Sec. 5 (a top-down RGB image of the
roundabout with the red vehicle).

May import: core, world.
"""

from percopt_cli.imaging import cache as _cache

_cache.ensure()  # before any kernel module imports numba: a writable cache folder for the kernels
