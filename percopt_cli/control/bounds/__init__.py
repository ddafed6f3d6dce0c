"""Theorem 1 of Cothren et al. (IFAC 2023): constants, conditions, ``r_M1, c_M1`` and the tracking bound.

:mod:`.theorem` evaluates the three variants (printed, corrected, tight) from given
constants; :mod:`.contraction` is the unicycle's worst-heading contraction ``J``;
:mod:`.derive` derives the constants from a built :class:`~percopt_cli.control.loop.ControlLoop`.
docs/theory.md derives every line.
"""

from percopt_cli.control.bounds.contraction import unicycle_J, unicycle_tau_for_J
from percopt_cli.control.bounds.derive import (
    derive_constants,
    eps_constant,
    missing_log_fields,
    resolve_inputs,
)
from percopt_cli.control.bounds.theorem import (
    CONSTANT_NAMES,
    K_MAX,
    VARIANTS,
    BoundInputs,
    BoundReport,
    LogComparison,
    VariantReport,
    c_star,
    choose_c,
    compare_with_log,
    compute_report,
    drift_from_u_star,
    eta_max_schur,
    lyapunov_r,
    output_matrices,
    power_norms,
    r_of_c,
    schur_2x2,
    spectral_norm,
    spectral_radius,
    tau_min_schur,
    theorem_matrices,
)

__all__ = [
    "CONSTANT_NAMES", "K_MAX", "VARIANTS", "BoundInputs", "BoundReport", "LogComparison", "VariantReport",
    "c_star", "choose_c", "compare_with_log", "compute_report", "drift_from_u_star", "eta_max_schur",
    "lyapunov_r", "output_matrices", "power_norms", "r_of_c", "schur_2x2", "spectral_norm", "spectral_radius",
    "tau_min_schur", "theorem_matrices", "unicycle_J", "unicycle_tau_for_J", "derive_constants",
    "eps_constant", "resolve_inputs", "missing_log_fields",
]
