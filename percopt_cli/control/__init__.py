"""The control side: plants, costs, Algorithm 1, the optimum it tracks, and Theorem 1.

Owns: :mod:`.plant` (``x' = f(x, u, w)``, the steady-state map ``h`` and its Jacobian
``H``, integrators with a zero-order hold), :mod:`.costs` (``phi_k``, ``psi_k`` with the
log-barrier over ``F_k``), :mod:`.controller` (``U_c``, its projection, Algorithm 1's
step, the waypoint schedule), :mod:`.optimum` (``u*_k`` at every sample) and
:mod:`.bounds` (Theorem 1's constants, conditions and tracking bound).

Paper: the problem formulation and Algorithm 1, Theorem 1 (Sec. 4 and the appendix's
proof; docs/theory.md), the unicycle of Sec. 5.

May import: core, world.
"""
