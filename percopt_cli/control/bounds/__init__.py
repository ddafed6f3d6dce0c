"""Theorem 1 of Cothren et al. (IFAC 2023): constants, conditions, ``r_M1, c_M1`` and the tracking bound.

:mod:`.theorem` evaluates the three variants (printed, corrected, tight) from given
constants; :mod:`.contraction` is the unicycle's worst-heading contraction ``J``;
:mod:`.freespace` says how the free space moves with the estimate (``l_F``, ``l_self``,
``jump``); :mod:`.derive` derives the constants from a built
:class:`~percopt_cli.control.loop.ControlLoop`; :mod:`.region` checks a run against the
region the derivation assumed and gives the constants over the region it visited;
:mod:`.recursion` drives the recursion with a drive sequence (a time schedule's, or a log's);
:mod:`.eps` states in what sense ``eps`` holds; :mod:`.design` searches the loop's parameters
for the smallest certified radius; :mod:`.report` gives each variant's verdict; :mod:`.tube`
checks the a priori tube against the region and :mod:`.apriori` decides "certified a priori";
:mod:`.covering` checks ``eps`` per state on a covering of the tube. docs/theory.md derives
every line.
"""

from percopt_cli.control.bounds.contraction import unicycle_J, unicycle_tau_for_J
from percopt_cli.control.bounds.derive import (
    derive_constants,
    drift_constant,
    eps_constant,
    missing_log_fields,
    perception_constants,
    resolve_inputs,
    scales,
    scheduled_drift,
)
from percopt_cli.control.bounds.eps import EPS_KINDS, EpsSpec
from percopt_cli.control.bounds.freespace import FreeSpaceConstants, freespace_constants
from percopt_cli.control.bounds.recursion import a_posteriori_bound, forced_response, scheduled_bound
from percopt_cli.control.bounds.region import (
    Region,
    RunArrays,
    RunConstants,
    RunGeometry,
    Violation,
    run_constants,
    run_geometry,
    skipped_steps,
    violations,
)
from percopt_cli.control.bounds.report import (
    BoundReport,
    LogComparison,
    VariantReport,
    compare_with_log,
    compute_report,
    drift_from_u_star,
)
from percopt_cli.control.bounds.theorem import (
    CONSTANT_NAMES,
    K_MAX,
    PERCEPTION_NAMES,
    VARIANTS,
    BoundInputs,
    c_star,
    choose_c,
    corrected_matrices,
    eta_max_schur,
    jump_column,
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
    "CONSTANT_NAMES", "K_MAX", "PERCEPTION_NAMES", "VARIANTS", "BoundInputs", "BoundReport", "LogComparison",
    "VariantReport", "c_star", "choose_c", "compare_with_log", "compute_report", "corrected_matrices",
    "drift_from_u_star", "eta_max_schur", "jump_column", "lyapunov_r", "output_matrices", "power_norms", "r_of_c",
    "schur_2x2", "spectral_norm", "spectral_radius", "tau_min_schur", "theorem_matrices", "unicycle_J",
    "unicycle_tau_for_J", "derive_constants", "drift_constant", "eps_constant", "resolve_inputs",
    "missing_log_fields", "perception_constants", "scales", "scheduled_drift", "EPS_KINDS", "EpsSpec",
    "FreeSpaceConstants", "freespace_constants", "a_posteriori_bound", "forced_response", "scheduled_bound",
    "Region", "RunArrays", "RunConstants", "RunGeometry", "Violation", "run_constants", "run_geometry",
    "skipped_steps", "violations",
]
