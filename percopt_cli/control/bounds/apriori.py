"""The a priori verdict: the theorem's conditions, the tube, and whether every input was known before the run.

:func:`apriori_verdict` decides "certified a priori" (docs/theory.md, "The a priori tube"):

* the selected variant certifies at the constants (``rho(M1) < 1``, ``c_P < 1``);
* where the constants hold only on a region (a barrier with obstacles: every slack
  ``>= bounds.delta``), the tube (:func:`~.tube.check_tube`) lies in it, with the vehicle's
  corners clear of every obstacle; a hold pattern the gate allows is covered
  (``perception.max_held``); a loop that can hold without a limit is refused;
* ``eps``, ``drift`` and ``z0`` are a priori: none was measured in the run being checked
  (those give "certified for this run" at most).

Pure numpy; it never prints.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from percopt_cli.control.bounds.derive import loop_scales
from percopt_cli.control.bounds.eps import EpsSpec
from percopt_cli.control.bounds.report import BoundReport
from percopt_cli.control.bounds.theorem import BoundInputs
from percopt_cli.control.bounds.tube import TubeCheck, check_tube
from percopt_cli.control.loop import ControlLoop

__all__ = ["AprioriVerdict", "apriori_for", "apriori_json", "apriori_verdict", "holds_possible", "needs_region"]


@dataclass(frozen=True)
class AprioriVerdict:
    """``certified``: certified a priori; ``reasons``: one line per reason it is not; ``tube``: the tube's check."""

    certified: bool
    reasons: tuple[str, ...]
    tube: TubeCheck | None
    a_priori_inputs: bool
    notes: tuple[str, ...] = field(default_factory=tuple)

    def to_dict(self, tau: float) -> dict[str, Any]:
        return {"certified_a_priori": self.certified, "reasons": list(self.reasons),
                "a_priori_inputs": self.a_priori_inputs, "notes": list(self.notes),
                "tube": None if self.tube is None else self.tube.to_dict(tau)}


def needs_region(loop: ControlLoop) -> bool:
    """Whether the constants hold only on the slack region (a barrier and at least one obstacle)."""
    return bool(loop.cost.psi.barrier) and loop.cost.lambda0 > 0 and loop.scene.n_obstacles > 0


def holds_possible(perception, estimator_reads_images: bool) -> bool:
    """Whether the loop can hold a step: a confidence threshold or the motion gate on an image estimator."""
    if not estimator_reads_images:
        return False
    rb = perception.reject_below
    return (rb == "auto" or float(rb) > 0) or perception.gate is not None


def _a_posteriori(inp: BoundInputs, eps: EpsSpec | None) -> list[str]:
    out = []
    if eps is not None and eps.kind == "a_posteriori":
        out.append("eps is a posteriori (the largest error of the run being checked)")
    for name in ("drift", "z0", "eps"):
        if inp.sources.get(name, "").startswith("log"):
            out.append(f"{name} was measured in the run being checked ({inp.sources[name]})")
    return out


def apriori_verdict(loop: ControlLoop, inp: BoundInputs, report: BoundReport, *, variant: str, eps: EpsSpec | None,
                    delta: float, vehicle_size: float, max_held: int | None, can_hold: bool,
                    K1: int) -> AprioriVerdict:
    """Decide "certified a priori" for the loop at ``inp`` (see the module docstring)."""
    deciding = "corrected" if variant == "all" else variant
    reasons: list[str] = []
    v = report.variants.get(deciding)
    if v is None or not v.certified:
        reasons.append(f"{deciding}: {v.reason if v is not None else 'not computed'}")
    if can_hold and max_held is None:
        reasons.append("perception.max_held: unset while the gate can hold steps (perception.reject_below > 0 or "
                       "perception.gate set): an unbounded run of holds has no a priori bound; set "
                       "perception.max_held")
    post = _a_posteriori(inp, eps)
    tube = None
    notes: list[str] = []
    if needs_region(loop) and not reasons:
        sc = loop_scales(loop, delta)
        tube = check_tube(loop, inp, sc, variant="tight", eps_r=inp.eps / sc.eps_scale, delta=delta,
                          vehicle_size=vehicle_size, max_held=max_held if can_hold else None, K1=K1)
        if tube is None:
            reasons.append("the a priori tube needs a time schedule (controller.schedule.kind time): with another "
                           "schedule the switching samples depend on the run; check a run with --log")
        elif not tube.ok:
            reasons.extend(tube.lines(loop.tau))
    elif not needs_region(loop):
        notes.append("no region to check: without a barrier (or without obstacles) the constants hold everywhere")
    if eps is not None and eps.kind == "conformal":
        notes.append("eps is split-conformal: it assumes the closed loop's images exchangeable with the "
                     "calibration set (docs/theory.md, 'An eps valid in closed loop')")
    certified = not reasons and not post
    return AprioriVerdict(certified=certified, reasons=tuple(reasons + post), tube=tube,
                          a_priori_inputs=not post, notes=tuple(notes))


def apriori_for(cfg, loop: ControlLoop, inp: BoundInputs, report: BoundReport, *, variant: str,
                eps: EpsSpec | None) -> AprioriVerdict:
    """:func:`apriori_verdict` with the config's ``bounds.delta``, vehicle size, ``perception`` and horizon."""
    reads_images = cfg.perception.kind in ("network", "centroid")
    return apriori_verdict(loop, inp, report, variant=variant, eps=eps, delta=cfg.bounds.delta,
                           vehicle_size=cfg.render.vehicle_size, max_held=cfg.perception.max_held,
                           can_hold=holds_possible(cfg.perception, reads_images), K1=cfg.simulation.horizon + 1)


def apriori_json(report: BoundReport, verdict: AprioriVerdict, eps: EpsSpec, K: int, region: list[str],
                 scheduled: dict, covering, tau: float) -> dict[str, Any]:
    """``percopt bounds --json`` without ``--log``: the theorem's report, eps, the region and the a priori verdict."""
    d = report.to_dict()
    d.update(eps=eps.to_dict(K), guarantee=eps.guarantee(K), region=region,
             scheduled={n: [float(x) for x in b] for n, b in scheduled.items()},
             a_priori=verdict.to_dict(tau), covering=None if covering is None else covering.to_dict(),
             verdict="certified a priori" if verdict.certified else "not certified a priori")
    return d
