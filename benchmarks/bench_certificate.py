"""Benchmark: Theorem 1's certificate on configs/certified.yaml, 1,000 episodes with the network in the loop.

    python benchmarks/bench_certificate.py --model MODEL_DIR [--episodes 1000] [--config configs/certified.yaml]
                                          [--noise 0.02] [--figure docs/img/certificate.png] [--json OUT.json]

Runs the perception loop (the network, or ``--noise`` bounded noise in its place) and the
oracle twin from the same initial conditions, in batches of 32 episodes so that every episode
keeps its dense (between-samples) path, each batch with its own seed. For each loop it reports,
per bound (a priori printed -- the paper's, for comparison --, corrected and tight, the
scheduled and a posteriori recursions, the constants of the region the run visited):

* the fraction of samples where ``|z_k|`` is above the bound, and of dense inter-sample points
  where ``|z(t)|`` is above ``bound_k + beta`` -- it must be 0 for corrected and tight (the
  printed variant makes no claim between samples: its dense count uses ``bound_k``);
* the tightness: ``max |z_k| / bound_k``, and the bound's largest value over the last half
  against the largest ``|z_k|`` there (for corrected and tight: their asymptotic radius);
* the episodes whose run left the derivation's region (which assumption), and the perception
  error's tail against ``eps``.

Then ``percopt bounds --derive --design`` on the same config: wall time and points evaluated.
Prints the CPU model and the load (``os.getloadavg()``) before and after: the machine may be
shared.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from percopt_cli.cli.bounds_inputs import eps_spec, region_of  # noqa: E402
from percopt_cli.control.bounds import EpsSpec, RunArrays, compute_report, resolve_inputs  # noqa: E402
from percopt_cli.control.bounds.apriori import apriori_for  # noqa: E402
from percopt_cli.control.bounds.certificate import certify_run  # noqa: E402
from percopt_cli.control.bounds.derive import loop_scales  # noqa: E402
from percopt_cli.core.config import load_config  # noqa: E402
from percopt_cli.core.machine import cpu_model  # noqa: E402
from percopt_cli.perception.estimators import ExactEstimator  # noqa: E402
from percopt_cli.runs.experiment import Experiment  # noqa: E402
from percopt_cli.runs.simulate import DENSE_EPISODES, simulate  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BOUNDS = ("printed", "corrected", "tight", "scheduled", "held_aware", "run_corrected", "run_tight", "a_posteriori")



def arrays(tr) -> RunArrays:
    return RunArrays(t=tr.t, r=tr.r, x_hat=tr.x_hat, u=tr.u, u_star=tr.u_star, z_norm=tr.z_norm, waypoint=tr.waypoint,
                     alive=tr.alive, fault=tr.fault,
                     optimum_ok=tr.optimum_ok, lam=tr.lambda_k, dense_t=tr.dense_t, dense_x=tr.dense_x)


class Tally:
    """Counts over batches, per bound: samples and dense points above, worst ratios, tightness."""

    def __init__(self) -> None:
        self.n = {b: [0, 0, 0, 0] for b in BOUNDS}  # samples, above, dense points, dense above
        self.ratio = {b: 0.0 for b in BOUNDS}
        self.bound_end: dict[str, float] = {}
        self.bound_half: dict[str, float] = {}
        self.z_last_half = 0.0
        self.z_max = 0.0
        self.violated: dict[str, int] = {}
        self.episodes = 0
        self.e_max = 0.0
        self.certified_apriori = True
        self.z_curves: list[np.ndarray] = []
        self.bounds_seq: dict[str, np.ndarray] = {}
        self.left_tube = 0  # episodes with a sample outside the a priori tube
        self.eps_exceeded = 0  # episodes with an accepted estimate farther than eps
        self.max_run_held = 0
        self.verdict = None

    def add(self, cert, run: RunArrays) -> None:
        self.episodes += run.z_norm.shape[0]
        z = np.where(run.live, run.z_norm, np.nan)
        self.z_max = max(self.z_max, float(np.nanmax(z)))
        self.z_last_half = max(self.z_last_half, float(np.nanmax(z[:, z.shape[1] // 2:])))
        self.e_max = max(self.e_max, float(np.max(run.e[run.live])))
        self.z_curves.append(z)
        seqs = cert.sequences()
        for b in BOUNDS:
            c, d = cert.comparisons.get(b), cert.dense.get(b)
            if c is None:
                continue
            t = self.n[b]
            t[0] += c.samples
            t[1] += len(c.violations)
            if d:
                t[2] += d["points"]
                t[3] += d["above"]
            self.ratio[b] = max(self.ratio[b], c.max_ratio)
            if b in seqs:
                self.bound_end[b] = float(seqs[b][-1])
                half = float(np.max(seqs[b][seqs[b].shape[0] // 2:]))
                self.bound_half[b] = min(self.bound_half.get(b, np.inf), half)
                self.bounds_seq.setdefault(b, seqs[b])
        for v in cert.violations:
            self.violated[v.assumption] = self.violated.get(v.assumption, 0) + 1
        self.certified_apriori &= cert.certified_apriori
        self.verdict = cert.verdict
        if cert.verdict is not None and cert.verdict.tube is not None:
            tube = cert.verdict.tube
            out = np.zeros(run.r.shape[:2], dtype=bool)
            for c, rad in tube.balls:
                d = np.linalg.norm(run.r - c[None, : run.r.shape[1]], axis=-1)
                out |= d > rad[None, : run.r.shape[1]] * (1 + 1e-9)
            self.left_tube += int(np.any(out & run.live, axis=1).sum())

    def add_holds(self, tr, eps: float) -> None:
        from percopt_cli.control.bounds.region import longest_runs

        held = tr.held if tr.held is not None else np.zeros(tr.z_norm.shape, dtype=bool)
        pred = tr.predicted if tr.predicted is not None else np.zeros_like(held)
        accepted = tr.alive & ~held & ~pred
        err = np.linalg.norm(tr.x_hat - tr.r, axis=-1)
        self.eps_exceeded += int(np.any(accepted & (err > eps), axis=1).sum())
        self.max_run_held = max(self.max_run_held, int(longest_runs(held & tr.alive).max()))


def run_loop(cfg, model: Path | None, label: str, episodes: int, noise: float | None) -> tuple[Tally, dict]:
    """Simulate ``episodes`` of one loop in batches of :data:`DENSE_EPISODES` and check each batch."""
    tally = Tally()
    info: dict = {}
    done, b = 0, 0
    while done < episodes:
        n = min(DENSE_EPISODES, episodes - done)
        c = cfg.model_copy(update={"seed": int(cfg.seed) + 1000 + b})
        exp = Experiment.from_config(c, model_dir=model)
        if label == "oracle":
            exp = exp.with_estimator(ExactEstimator())
        tr = simulate(exp, episodes=n, label=label, keep_dense=True)
        if label == "oracle":
            eps = EpsSpec(0.0, "sup", "exact state", what="estimator")
        else:
            eps = eps_spec(c, model, False, None)
        inp = resolve_inputs(exp.loop, c.bounds, c.perception, derive=True, eps=eps)
        eps = eps or EpsSpec(inp.eps, "sup", inp.sources.get("eps", ""), what="estimator")
        region = region_of(c, exp.loop, inp, True, eps)
        run = arrays(tr)
        verdict = apriori_for(c, exp.loop, inp, compute_report(inp, variant="all", k=0), variant="all", eps=eps)
        cert = certify_run(exp.loop, inp, run, variant="all", region=region, eps=eps,
                           sc=loop_scales(exp.loop, c.bounds.delta), x_star=tr.x_star, verdict=verdict)
        tally.add(cert, run)
        tally.add_holds(tr, eps.value)
        tube = verdict.tube
        info = {"eps": eps.to_dict(run.z_norm.shape[1]), "tight_radius": cert.apriori.variants["tight"].asymptotic,
                "corrected_radius": cert.apriori.variants["corrected"].asymptotic,
                "verdict": verdict.to_dict(exp.loop.tau) | {"tube": None},
                "held_aware_radius": None if tube is None else float(np.max(tube.bound[tube.bound.shape[0] // 2:])),
                "body_clearance": None if tube is None else tube.body_clearance, "K": int(run.z_norm.shape[1]),
                "delta": eps.delta}
        done += n
        b += 1
        print(f"  {label}: {done}/{episodes} episodes", file=sys.stderr, flush=True)
    return tally, info


def report(label: str, t: Tally, info: dict) -> dict:
    print(f"\n{label}: {t.episodes} episodes; largest |z_k| {t.z_max:.4g}, over the last half {t.z_last_half:.4g}; "
          f"largest perception error {t.e_max:.4g} m; eps {info['eps']['value']:.4g} m ({info['eps']['kind']})")
    print(f"  guarantee: {info['eps']['guarantee']}")
    print(f"  episodes that left the derivation's region: {t.violated or 'none'}")
    v = info.get("verdict") or {}
    print(f"  a priori: {'certified a priori' if v.get('certified_a_priori') else 'not certified a priori'}; "
          f"episodes outside the a priori tube: {t.left_tube}; longest run of holds: {t.max_run_held}")
    for r in (v.get("reasons") or [])[:4]:
        print(f"    {r}")
    if info.get("delta"):
        allowed = t.episodes * info["K"] * info["delta"]
        print(f"  episodes with an accepted error above eps: {t.eps_exceeded} (the stated probability allows about "
              f"{allowed:.1f}: E K delta = {t.episodes} x {info['K']} x {info['delta']:g})")
    else:
        print(f"  episodes with an accepted error above eps: {t.eps_exceeded} (eps is a supremum: 0 allowed)")
    print(f"  {'bound':15s} {'samples above':>15s} {'dense above':>17s} {'max |z|/bound':>14s} {'bound end':>10s} "
          f"{'max bound / max |z| (last half)':>32s}")
    out = {}
    for b in BOUNDS:
        s, a, dp, da = t.n[b]
        if not s:
            continue
        end, half = t.bound_end.get(b), t.bound_half.get(b)
        tight = half / t.z_last_half if half is not None and t.z_last_half > 0 else None
        print(f"  {b:15s} {a:>7d} / {s:<7d} {da:>8d} / {dp:<8d} {t.ratio[b]:>14.4g} "
              f"{end if end is not None else float('nan'):>10.4g} {tight if tight is not None else float('nan'):>32.4g}")
        out[b] = {"samples": s, "above": a, "fraction_above": a / s, "dense_points": dp, "dense_above": da,
                  "max_ratio": t.ratio[b], "bound_end": end, "bound_last_half_over_z_last_half": tight}
    return {"episodes": t.episodes, "z_max": t.z_max, "z_max_last_half": t.z_last_half, "e_max": t.e_max,
            "violated_assumptions": t.violated, "bounds": out, "left_tube": t.left_tube,
            "eps_exceeded_episodes": t.eps_exceeded, "max_run_held": t.max_run_held, **info}


def design_timing(config: Path, model: Path | None, noise_sets: list[str]) -> dict:
    exe = ROOT / ".venv" / "bin" / "percopt"
    cmd = [str(exe) if exe.exists() else "percopt", "bounds", str(config), "--derive", "--design", "--variant", "tight",
           "--tau", "0.3:2", "--eta", "0.05:1.5", "--json", *noise_sets]
    if model is not None:
        cmd += ["--model", str(model)]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    try:
        d = json.loads(res.stdout)
    except json.JSONDecodeError:
        return {"error": res.stderr.strip().splitlines()[-1:] or ["?"], "wall_s": wall}
    print(f"\n--design (tight, tau 0.3:2, eta 0.05:1.5): {d['evaluated']} points evaluated, "
          f"{d['certified_points']} certified, search {d['search_s']:.1f} s, command wall {wall:.1f} s; best "
          f"{d['best']}")
    return {**d, "command_wall_s": wall}


def figure(path: Path, perception: Tally, oracle: Tally, t: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), dpi=120, sharey=True)
    for ax, tally, title in ((axes[0], perception, "perception loop"), (axes[1], oracle, "oracle (exact state)")):
        z = np.concatenate(tally.z_curves)
        for e in range(min(z.shape[0], 300)):
            ax.plot(t, z[e], color="0.35", lw=0.4, alpha=0.25)
        ax.plot(t, np.nanmax(z, axis=0), color="k", lw=1.2, label=f"max over {z.shape[0]} episodes")
        for b, color in (("corrected", "tab:blue"), ("tight", "tab:green"), ("scheduled", "tab:olive")):
            if b in tally.bounds_seq:
                ax.plot(t, tally.bounds_seq[b], color=color, lw=1.6, label=f"{b} (max |z|/bound {tally.ratio[b]:.2g})")
        ax.set_yscale("log")
        ax.set_title(f"configs/certified.yaml: {title}")
        ax.set_xlabel("t [s]")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="lower left")
    axes[0].set_ylabel("|z_k|")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=None, help="model directory (the network in the loop)")
    ap.add_argument("--noise", type=float, default=None, help="bounded noise in place of the network (no --model)")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "certified.yaml")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="config override (section.key=value)")
    ap.add_argument("--figure", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--no-design", action="store_true")
    args = ap.parse_args()
    if args.model is None and args.noise is None:
        ap.error("give --model MODEL_DIR (the network) or --noise METRES (bounded noise in its place)")
    sets = list(args.sets)
    if args.model is None:
        sets += ["perception.kind=noisy", f"perception.noise={args.noise}", "bounds.eps.kind=sup"]
    cfg = load_config(args.config, sets)
    os.environ.setdefault("PERCOPT_THREADS", "2")
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; load before {os.getloadavg()}")
    t0 = time.perf_counter()
    perc, perc_info = run_loop(cfg, args.model, "perception", args.episodes, args.noise)
    orac, orac_info = run_loop(cfg, args.model, "oracle", args.episodes, args.noise)
    sim_s = time.perf_counter() - t0
    out = {"config": str(args.config), "model": str(args.model) if args.model else None, "noise": args.noise,
           "sets": sets, "cpu": cpu_model(), "simulate_and_check_s": sim_s,
           "perception": report("perception loop", perc, perc_info), "oracle": report("oracle twin", orac, orac_info)}
    hr = perc_info.get("held_aware_radius")
    ratio = hr / out["perception"]["z_max_last_half"] if hr and out["perception"]["z_max_last_half"] else None
    print(f"\ntight a priori radius {perc_info['tight_radius']:.4g} (corrected {perc_info['corrected_radius']:.4g}); "
          f"held-aware (scheduled) bound over the last half {hr if hr is not None else float('nan'):.4g} = "
          f"{ratio if ratio is not None else float('nan'):.3g}x the largest |z_k| there; body clearance "
          f"{perc_info.get('body_clearance')}; simulate and check: {sim_s:.1f} s")
    out["held_aware_over_z"] = ratio
    if not args.no_design:
        out["design"] = design_timing(args.config, args.model, [x for s in sets for x in ("--set", s)])
    if args.figure is not None:
        figure(args.figure, perc, orac, np.arange(cfg.simulation.horizon + 1) * cfg.simulation.tau)
        print(f"wrote {args.figure}")
    print(f"load after {os.getloadavg()}")
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2, default=float))


if __name__ == "__main__":
    main()
