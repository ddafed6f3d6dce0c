"""Arithmetic that valid inputs can still break.

Every float field of the experiment file is finite (pydantic's ``allow_inf_nan=False`` on
the sections' base, :class:`percopt_cli.core.config.Section`). Finite values can still
combine into nonsense: ``tau * horizon`` overflows to inf and ``t / period`` makes the
waypoint index inf (checked at the config, for every command); and a plant faster than
the integrator's stability limit makes the *integrator* blow up, which would read as a
verdict on the loop (checked before a simulation starts: ``runs.simulate``). Each check
returns one problem line per problem (empty when fine).
"""

from __future__ import annotations

import math

import numpy as np

MAX_STEPS = 2**53
"""Integration steps past this cannot be told apart in float64 time (``k * tau / substeps``)."""

RK4_REAL_LIMIT = 2.785293563405282
"""RK4 is stable for ``h lambda`` on the negative real axis down to this value."""


def time_problems(tau: float, horizon: int, substeps: int) -> list[str]:
    """``tau * horizon`` must be finite and the integrator's step count representable."""
    out = []
    t_end = tau * horizon
    if not math.isfinite(t_end):
        out.append(f"tau * horizon = {tau:g} * {horizon:,} overflows (the last sample time is not a finite "
                   "number); lower tau or horizon")
    if horizon * substeps > MAX_STEPS:
        out.append(f"horizon * substeps = {horizon * substeps:,} integration steps is more than 2^53 "
                   "(sample times would no longer be distinct); lower horizon or substeps")
    elif t_end > 0 and tau / substeps == 0.0:
        out.append(f"tau / substeps = {tau:g} / {substeps} underflows to 0; raise tau or lower substeps")
    return out


def schedule_problems(t_end: float, kind: str, period: float) -> list[str]:
    """A timed schedule divides time by its period: the quotient must stay finite."""
    if kind == "time" and not math.isfinite(t_end / period):
        return [f"controller.schedule.period: {period:g} s is too small for a run of {t_end:g} s "
                "(t / period overflows); raise it"]
    return []


def rk4_gain(z: complex) -> float:
    """``|R(z)|`` of classical RK4, ``R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24``: one step scales a
    mode ``e^(lambda t)`` by it (``z = h lambda``)."""
    return abs(1 + z + z * z / 2 + z**3 / 6 + z**4 / 24)


def rk4_problems(kind: str, kappa: float, A: list[list[float]] | None, tau: float, substeps: int,
                 max_substeps: int = 10_000) -> list[str]:
    """The plant's modes must be inside RK4's stability region at the step ``tau / substeps``.

    An LTI plant's modes are the eigenvalues of ``A``: outside the region RK4 amplifies a
    mode at every step, whatever the controller does, and the state overflows. The
    unicycle's distance to its target obeys ``xi' = -kappa xi cos^2 phi`` (rate up to
    ``kappa``): past ``kappa h = 2.785`` its position blows up. (Its heading error,
    ``phi' = -kappa (phi + sin phi)``, rate ``2 kappa`` near 0, leaves the region first, at
    ``kappa h = 1.39``, but stays bounded by the nonlinearity; that is not refused.)
    tests/test_config_numbers.py checks both sides of the limit.
    """
    if kind == "unicycle":
        modes = np.array([-kappa])
    elif A is not None:
        try:
            modes = np.linalg.eigvals(np.asarray(A, dtype=float))
        except (ValueError, np.linalg.LinAlgError):
            return []  # the plant's own validator reports a bad A
    else:
        return []
    h = tau / substeps
    with np.errstate(all="ignore"):
        worst = max((rk4_gain(complex(z) * h) for z in modes), default=0.0)
    if math.isfinite(worst) and worst <= 1.0:
        return []
    fastest = float(np.max(np.abs(modes)))
    what = f"plant.kappa = {kappa:g}" if kind == "unicycle" else f"plant.A's fastest mode |lambda| = {fastest:.4g}/s"
    need = tau * fastest / (0.9 * RK4_REAL_LIMIT)
    fix = f"raise simulation.substeps to {math.ceil(need):,} or more, or " if need <= max_substeps else ""
    slower = "lower plant.kappa" if kind == "unicycle" else "use a plant with slower modes"
    return [f"{what} is past RK4's stability limit at the step tau / substeps = {h:.4g} s (the integrator itself "
            f"would be unstable, whatever the loop does); {fix}{slower}"]
