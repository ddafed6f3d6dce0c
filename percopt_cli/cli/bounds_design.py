"""``percopt bounds CONFIG --derive --design``: search, check the best points on a short run, write the overlay."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import typer
import yaml

from percopt_cli.cli.common import console, json_text, progress_bar
from percopt_cli.control.bounds import resolve_inputs
from percopt_cli.control.bounds.design import OUTER_POINTS, TAU_POINTS, search
from percopt_cli.control.loop import ControlLoop
from percopt_cli.core.atomic import atomic_file
from percopt_cli.core.config import ExperimentConfig, config_to_dict, config_to_yaml
from percopt_cli.core.errors import Verdict

FIELDS = {"tau": "simulation.tau", "eta": "controller.eta", "kappa": "plant.kappa", "lambda0": "cost.lambda0",
          "safety": "cost.safety"}
CHECK_EPISODES = 8
CHECK_CANDIDATES = 5
TUBE_CANDIDATES = 8  # best (tau, eta) points whose schedules are tried against the a priori tube
DENSIFY = (1, 2, 3)  # waypoint subdivisions tried (closer waypoints: a smaller tube after each switch)
PERIOD_FACTORS = (1.0, 2.0)  # schedule period per subdivided leg, times period / densify


def schedules(cfg: ExperimentConfig) -> list[dict[str, Any]]:
    """The schedule variants the design tries: waypoints subdivided ``d`` times, period ``f period / d``.

    Only for a time schedule (another kind switches when the run says). The horizon keeps every
    waypoint's share and one more period at the end.
    """
    sch = cfg.controller.schedule
    if sch.kind != "time":
        return [{}]
    wp = np.asarray(cfg.scene.waypoints, dtype=np.float64)
    out = []
    for d in DENSIFY:
        pts = [wp[0]] + [a + (b - a) * j / d for a, b in zip(wp[:-1], wp[1:]) for j in range(1, d + 1)]
        for f in PERIOD_FACTORS:
            period = float(sch.period) * f / d
            horizon = int(math.ceil((len(pts) + 1) * period / cfg.simulation.tau - 1e-9))
            out.append({"densify": d, "period": period, "waypoints": [[float(x), float(y)] for x, y in pts],
                        "horizon_s": horizon * cfg.simulation.tau})
    return out


def with_schedule(cfg: ExperimentConfig, sched: dict[str, Any], tau: float) -> ExperimentConfig:
    """``cfg`` with a schedule variant of :func:`schedules` (its horizon in samples of ``tau``)."""
    if not sched:
        return cfg
    data = config_to_dict(cfg)
    data["scene"]["waypoints"] = sched["waypoints"]
    data["controller"]["schedule"]["period"] = sched["period"]
    data["simulation"]["horizon"] = int(math.ceil(sched["horizon_s"] / tau - 1e-9))
    data["bounds"]["k"] = data["simulation"]["horizon"]
    return ExperimentConfig.model_validate(data)


def tube_pass(cfg: ExperimentConfig, model: Path | None) -> tuple[bool, float | None, list[str]]:
    """The a priori verdict of ``cfg`` (the tube included): ``(certified, held-aware bound, reasons)``."""
    from percopt_cli.cli.bounds_inputs import eps_spec
    from percopt_cli.control.bounds import compute_report
    from percopt_cli.control.bounds.apriori import apriori_for

    loop = ControlLoop.from_config(cfg)
    eps = eps_spec(cfg, model, False, None)
    inp = resolve_inputs(loop, cfg.bounds, cfg.perception, derive=True, eps=eps)
    v = apriori_for(cfg, loop, inp, compute_report(inp, variant="tight", k=0), variant="tight", eps=eps)
    return v.certified, None if v.tube is None else float(np.max(v.tube.bound)), list(v.reasons)


def overlay(cfg: ExperimentConfig, params: dict[str, float]) -> dict[str, Any]:
    """The config changes of a design point: its parameters, and the horizon and RK4 substeps rescaled to ``tau``.

    The horizon keeps the run's duration ``horizon tau``; the substeps keep the RK4 step ``tau / substeps``.
    """
    out: dict[str, Any] = {}
    for name, value in params.items():
        section, key = FIELDS[name].split(".")
        out.setdefault(section, {})[key] = float(value)
    sim = cfg.simulation
    tau = params.get("tau", sim.tau)
    out.setdefault("simulation", {})["horizon"] = int(math.ceil(sim.horizon * sim.tau / tau - 1e-9))
    out["simulation"]["substeps"] = int(max(1, math.ceil(sim.substeps * tau / sim.tau - 1e-9)))
    return out


def apply(cfg: ExperimentConfig, over: dict[str, Any]) -> ExperimentConfig:
    data = config_to_dict(cfg)
    for section, values in over.items():
        data[section].update(values)
    return ExperimentConfig.model_validate(data)


def _derive_at(cfg: ExperimentConfig, outer: dict[str, float], eps):
    c = apply(cfg, {FIELDS[k].split(".")[0]: {FIELDS[k].split(".")[1]: v} for k, v in outer.items()}) if outer else cfg
    loop = ControlLoop.from_config(c)
    return resolve_inputs(loop, c.bounds, c.perception, derive=True, eps=eps)


def check_point(cfg: ExperimentConfig, model: Path | None, episodes: int) -> tuple[list[str], dict[str, Any]]:
    """Simulate ``episodes`` of ``cfg`` (its perception) and check them against the derivation's region."""
    from percopt_cli.cli.bounds_inputs import eps_spec, region_of
    from percopt_cli.control.bounds.certificate import certify_run
    from percopt_cli.control.bounds.derive import loop_scales
    from percopt_cli.control.bounds.region import RunArrays
    from percopt_cli.runs.experiment import Experiment
    from percopt_cli.runs.simulate import simulate

    exp = Experiment.from_config(cfg, model_dir=model)
    tr = simulate(exp, episodes=episodes, keep_dense=False)
    run = RunArrays(t=tr.t, r=tr.r, x_hat=tr.x_hat, u=tr.u, u_star=tr.u_star, z_norm=tr.z_norm, waypoint=tr.waypoint,
                    alive=tr.alive, fault=tr.fault | (tr.held if tr.held is not None else False),
                    optimum_ok=tr.optimum_ok, lam=tr.lambda_k)
    eps = eps_spec(cfg, model, False, None)
    inp = resolve_inputs(exp.loop, cfg.bounds, cfg.perception, derive=True, eps=eps)
    from percopt_cli.control.bounds import EpsSpec

    eps = eps or EpsSpec(inp.eps, "sup", inp.sources.get("eps", ""))
    region = region_of(cfg, exp.loop, inp, True, eps)
    cert = certify_run(exp.loop, inp, run, variant="tight", region=region, eps=eps,
                       sc=loop_scales(exp.loop, cfg.bounds.delta), x_star=tr.x_star)
    z = np.where(run.live, run.z_norm, np.nan)
    return [v.line() for v in cert.violations], {"episodes": episodes, "z_max": float(np.nanmax(z)),
                                                 "min_slack": cert.run_info["min_slack"]}


def run_design(cfg: ExperimentConfig, variant: str, ranges: dict[str, tuple[float, float]], model: Path | None,
               out: Path | None, as_json: bool) -> None:
    """Search, check the best points on a short run, print the best one and write ``design.yaml``."""
    name = "corrected" if variant in ("all", "printed") else variant
    defaults = {"tau": cfg.simulation.tau, "eta": cfg.controller.eta}
    outer = int(np.prod([OUTER_POINTS for k in ("kappa", "lambda0", "safety") if k in ranges] or [1]))
    from percopt_cli.cli.bounds_inputs import eps_spec

    t0 = time.perf_counter()
    eps = eps_spec(cfg, model, False, None)
    with progress_bar("design", outer * TAU_POINTS, unit="points", enabled=not as_json) as advance:
        res = search(lambda o: _derive_at(cfg, o, eps), name, ranges, defaults, progress=advance)
    search_s = time.perf_counter() - t0
    checks, tubes = [], []
    best = None
    for point in res.ranked[:TUBE_CANDIDATES]:  # the a priori tube, over the schedule variants
        over = overlay(cfg, point.params)
        for sched in schedules(cfg):
            c = with_schedule(apply(cfg, over), sched, point.params["tau"])
            ok, tube_bound, reasons = tube_pass(c, model)
            tubes.append({"params": point.params, "densify": sched.get("densify"), "period": sched.get("period"),
                          "certified_a_priori": ok, "tube_bound": tube_bound, "reason": reasons[0] if reasons else ""})
            if not ok:
                continue
            problems, info = check_point(c, model, CHECK_EPISODES)
            checks.append({"params": point.params, "radius": point.radius, "densify": sched.get("densify"),
                           "period": sched.get("period"), "violations": problems, **info})
            if not problems:
                if sched:
                    sch = {**config_to_dict(cfg)["controller"]["schedule"], "period": sched["period"]}
                    over = {**over, "scene": {**over.get("scene", {}), "waypoints": sched["waypoints"]},
                            "controller": {**over.get("controller", {}), "schedule": sch},
                            "simulation": {**over["simulation"], "horizon": c.simulation.horizon},
                            "bounds": {**over.get("bounds", {}), "k": c.simulation.horizon}}
                best = (point, over)
                break
            if len(checks) >= CHECK_CANDIDATES:
                break
        if best is not None or len(checks) >= CHECK_CANDIDATES:
            break
    wall = time.perf_counter() - t0
    summary = {"variant": name, "evaluated": res.evaluated, "outer_points": res.outer, "certified_points": len(res.ranked),
               "search_s": search_s, "wall_s": wall, "checks": checks, "tube_checks": tubes,
               "best": None if best is None else {"params": best[0].params, "radius": best[0].radius,
                                                  "overlay": best[1]}}
    files = _write(out, cfg, best, summary) if out is not None and best is not None else []
    summary["files"] = [str(f) for f in files]
    _print(summary, as_json)
    if best is None:
        why = ("no point of the search is certified" if not res.ranked else
               f"no schedule of the {TUBE_CANDIDATES} best points keeps the a priori tube in the region "
               f"({tubes[0]['reason'] if tubes else ''})" if not checks else
               f"the {len(checks)} best certified points each left the derivation's region on a {CHECK_EPISODES}-episode run")
        raise Verdict(f"--design: {why}; widen the ranges or change the scene (docs/theory.md)")


def _write(out: Path, cfg: ExperimentConfig, best, summary: dict) -> list[Path]:
    point, over = best
    out.mkdir(exist_ok=True)
    head = (f"# percopt bounds --design: {summary['variant']} asymptotic radius {point.radius:.4g} "
            f"({summary['evaluated']} points evaluated); apply with --set or merge into the config\n")
    paths = []
    for fname, text in (("design.yaml", head + yaml.safe_dump(over, sort_keys=True)),
                        ("design-config.yaml", head + config_to_yaml(apply(cfg, over)))):
        with atomic_file(out / fname) as tmp:
            Path(tmp).write_text(text, encoding="utf-8")
        paths.append(out / fname)
    return paths


def _print(summary: dict, as_json: bool) -> None:
    if as_json:
        typer.echo(json_text(summary))
        return
    say = console.print
    say(f"design ({summary['variant']}): {summary['evaluated']} points evaluated, {summary['certified_points']} "
        f"certified, search {summary['search_s']:.1f} s, wall {summary['wall_s']:.1f} s", markup=False)
    for c in summary["checks"]:
        verdict = "stays in the region" if not c["violations"] else f"leaves it: {c['violations'][0]}"
        say(f"  radius {c['radius']:.4g} at {_params(c['params'])}: {c['episodes']}-episode run {verdict}", markup=False)
    if summary["best"] is not None:
        b = summary["best"]
        sets = " ".join(f"--set {s}.{k}={v:g}" for s, kv in b["overlay"].items() for k, v in kv.items())
        say(f"best: radius {b['radius']:.4g} at {_params(b['params'])}; apply with {sets}", markup=False)
    for f in summary.get("files", []):
        say(f"wrote {f}", markup=False)


def _params(p: dict[str, float]) -> str:
    return ", ".join(f"{k} = {v:.4g}" for k, v in p.items())
