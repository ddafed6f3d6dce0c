"""What ``percopt bounds`` (and ``--design``'s checks) take as given: the perception bound and the assumed region."""

from __future__ import annotations

from pathlib import Path

from percopt_cli.control.bounds import EpsSpec, eps_constant
from percopt_cli.control.bounds.region import Region, RunArrays
from percopt_cli.control.controller import Box
from percopt_cli.core.config import ExperimentConfig
from percopt_cli.core.errors import ConfigError

__all__ = ["eps_spec", "region_of"]


def eps_spec(cfg: ExperimentConfig, model: Path | None, from_log: bool, run: RunArrays | None) -> EpsSpec | None:
    """The perception bound: ``--eps-from-log`` > ``bounds.constants.eps`` > ``--model`` > the perception section."""
    kind, delta = cfg.bounds.eps.kind, cfg.bounds.eps.delta
    if from_log and run is not None:
        e = run.e[run.valid]
        return EpsSpec(float(e.max()) if e.size else 0.0, "a_posteriori", "log: the largest |x_hat_k - r_k| the run saw",
                       n_set=int(e.size))
    given = cfg.bounds.constants.eps
    if kind == "covering":
        from percopt_cli.control.bounds.covering import check_covering

        cov = cfg.bounds.eps.covering
        problems = [] if given is not None else [
            "bounds.constants.eps: needed with bounds.eps.kind covering (the eps the covering checks)"]
        try:
            check_covering(cov.spacing, cov.headings, cov.renderings, cov.confidence, delta, cfg.bounds.delta)
        except ConfigError as exc:
            problems += list(exc.problems)
        if problems:
            raise ConfigError(*problems)
        return EpsSpec(float(given), "covering", "config: bounds.constants.eps, checked on a covering of the tube",
                       delta=delta)
    if given is not None:
        if kind == "conformal" and delta is None:
            raise ConfigError("bounds.eps.delta: needed with bounds.eps.kind conformal and a hand-given "
                              "bounds.constants.eps (the per-sample miscoverage it holds at)")
        return EpsSpec(float(given), kind, "config: bounds.constants.eps", delta=delta if kind == "conformal" else None)
    if model is not None:
        from percopt_cli.io.modelmeta import eps_from_model

        return eps_from_model(model, kind, delta)
    return eps_constant(cfg.perception, None, 1.0)[0]


def region_of(cfg: ExperimentConfig, loop, inp, derive: bool, eps: EpsSpec | None) -> Region:
    """The region the constants hold on: ``bounds.delta`` wherever a barrier meets an obstacle, derived or given.

    Constants given by hand keep the region and every check (a hand-given ``l_x`` is valid where
    the slacks are what it was computed for: ``bounds.delta``). The drift and ``z0`` are checked
    where they were derived; the holds against ``perception.max_held``; the body by its corners.
    """
    def derived(name: str) -> bool:
        return inp.sources.get(name, "").startswith("derived")

    import math

    box = (loop.uc.lower, loop.uc.upper) if isinstance(loop.uc, Box) else None
    barrier = bool(loop.cost.psi.barrier) and loop.cost.lambda0 > 0 and loop.scene.n_obstacles > 0
    why = "" if barrier else "no barrier: the constants hold everywhere"
    body = cfg.render.vehicle_size / math.sqrt(2) if barrier else None  # a clearance claim needs the region
    return Region(delta=cfg.bounds.delta if not why else None, no_delta=why,
                  eps=eps.value if eps is not None else inp.eps, drift=inp.drift if derived("drift") else None,
                  z0=inp.z0 if derived("z0") else None, drift_points=derived("drift"), box=box,
                  max_held=cfg.perception.max_held, body=body)


def covering_check(cfg: ExperimentConfig, model: Path | None, tube, eps: EpsSpec):
    """``bounds.eps.kind covering``: render the covering of ``tube`` and check ``eps`` per state (a CoveringResult)."""
    import numpy as np

    from percopt_cli.cli.common import progress_bar
    from percopt_cli.control.bounds.covering import covering_states, verify_eps
    from percopt_cli.perception.estimators import resolve_reject_below
    from percopt_cli.runs.experiment import Experiment
    from percopt_cli.runs.simulate import perceive

    cov = cfg.bounds.eps.covering
    exp = Experiment.from_config(cfg, model_dir=model)
    est, renderer = exp.estimator, exp.renderer
    reject = resolve_reject_below(cfg.perception.reject_below, est)
    states = covering_states(tube, cov.spacing, cov.headings)

    def estimate(poses, rng):
        frames = renderer.render(poses, rng) if getattr(est, "needs_images", False) else None
        return perceive(est, frames, poses)

    total = states.shape[0] * cov.renderings
    with progress_bar("covering the tube", total, unit="img") as advance:
        return verify_eps(estimate, states, eps=eps.value, spacing=cov.spacing, renderings=cov.renderings,
                          delta=float(eps.delta), confidence=cov.confidence, reject_below=float(reject or 0.0),
                          rng=np.random.default_rng(cov.seed), batch=cfg.perception.batch_size, progress=advance)
