"""Benchmark: the closed loop, percopt (batched) against a naive per-episode reference.

The reference is written here, independently of percopt's loop: one episode at a
time, a Python loop over samples, scalar geometry and controller, and
``scipy.integrate.solve_ivp`` per sampling interval (the zero-order hold), with the
optimum by ``scipy.optimize.minimize`` (SLSQP) at each sample. Its time per episode is
measured on a few episodes and scaled linearly (it runs one episode at a time), so the
ratios at N = 1,000 compare percopt's measured time with ``N x`` the reference's.

    python benchmarks/bench_simulate.py [--episodes 1 100 1000] [--naive 3] [--model MODEL_DIR]
                                        [--network-episodes 100] [--horizon 600] [--backends auto]

``--backends`` runs the network loop once per ``perception.backend`` named (comma-separated,
in that order; default ``auto``), so backends compare side by side in one process.

Prints episodes/s, sample-steps/s (episodes x samples per second), the ratios, the
agreement of the trajectories, the time share per phase and the load it saw.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import minimize

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from percopt_cli.core.config import DiscObstacle, EnclosureObstacle, load_config  # noqa: E402
from percopt_cli.perception.estimators import ExactEstimator  # noqa: E402
from percopt_cli.runs.experiment import Experiment, make_estimator, streams  # noqa: E402
from percopt_cli.runs.simulate import RunResult, simulate  # noqa: E402

# --------------------------------------------------------------------------- the naive reference


def _wrap(a: float) -> float:
    return math.pi - ((math.pi - a) % (2 * math.pi))


def _rhs(kappa: float, u: tuple[float, float]):
    def f(t, x):
        da, db = u[0] - x[0], u[1] - x[1]
        xi = math.hypot(da, db)
        if xi == 0.0:
            return [0.0, 0.0, 0.0]
        phi = _wrap(math.atan2(db, da) - x[2])
        v = kappa * xi * math.cos(phi)
        w = kappa * ((math.cos(phi) + 1.0) * math.sin(phi) + phi)
        return [v * math.cos(x[2]), v * math.sin(x[2]), w]

    return f


def _halfplanes(cfg, p: np.ndarray, margin: float) -> list[tuple[np.ndarray, float]]:
    """Tangent half-planes (a, b) of the default scene's discs and rectangular enclosure at p."""
    out = []
    for obs in cfg.scene.obstacles:
        if isinstance(obs, DiscObstacle):
            c = np.asarray(obs.center)
            d = p - c
            n = d / np.linalg.norm(d)
            q0 = c + obs.radius * n
            a = -n
        elif isinstance(obs, EnclosureObstacle):
            v = np.asarray(obs.vertices)
            lo, hi = v.min(axis=0), v.max(axis=0)
            gaps = [p[0] - lo[0], hi[0] - p[0], p[1] - lo[1], hi[1] - p[1]]
            j = int(np.argmin(gaps))
            a = [np.array([-1.0, 0]), np.array([1.0, 0]), np.array([0, -1.0]), np.array([0, 1.0])][j]
            q0 = p + gaps[j] * a
        else:
            raise SystemExit("the naive reference handles discs and rectangular enclosures only")
        out.append((a, float(a @ q0) - margin))
    return out


def naive_episode(cfg, x0: np.ndarray, with_optimum: bool) -> tuple[np.ndarray, np.ndarray]:
    """Algorithm 1 for one episode, the plain way. Returns states (K+1, 3) and u* (K+1, 2)."""
    sim, ctl = cfg.simulation, cfg.controller
    margin = cfg.render.vehicle_size / 2 + cfg.cost.safety
    ws = cfg.scene.workspace
    lo, hi = np.array([ws.a[0], ws.b[0]]), np.array([ws.a[1], ws.b[1]])
    wps = np.asarray(cfg.scene.waypoints)
    x = np.array(x0, dtype=float)
    u = np.array(cfg.scene.start[:2], dtype=float)
    u_star = u.copy()
    xs, us = [], []
    for k in range(sim.horizon + 1):
        t = k * sim.tau
        j = min(int(math.floor(t / ctl.schedule.period + 1e-9)), len(wps) - 1)
        r_d = wps[j]
        lam = cfg.cost.lambda0 * math.exp(-cfg.cost.gamma * k)
        p = x[:2].copy()
        hp = _halfplanes(cfg, p, margin)
        grad = p - r_d
        ok = True
        for a, b in hp:
            s = b - a @ p
            if s <= 0:
                ok = False
            grad = grad + lam * a / s
        if ok:
            u = np.clip(u - ctl.eta * grad, lo, hi)
        if with_optimum:
            A = np.array([a for a, _ in hp])
            B = np.array([b for _, b in hp])

            def fobj(v, A=A, B=B, r_d=r_d, lam=lam):
                s = B - A @ v
                if np.any(s <= 0):
                    return 1e10
                return 0.5 * float((v - r_d) @ (v - r_d)) - lam * float(np.log(s).sum())

            res = minimize(fobj, p, method="SLSQP", bounds=list(zip(lo, hi)),
                           constraints=[{"type": "ineq", "fun": lambda v, A=A, B=B: B - A @ v - 1e-12}],
                           options={"ftol": 1e-12, "maxiter": 200})
            u_star = res.x
        xs.append(x.copy())
        us.append(u_star.copy())
        if k < sim.horizon:
            sol = solve_ivp(_rhs(cfg.plant.kappa, (float(u[0]), float(u[1]))), (t, t + sim.tau), x,
                            method="RK45", rtol=1e-10, atol=1e-12)
            x = sol.y[:, -1]
    return np.array(xs), np.array(us)


def objective(cfg, k: int, r: np.ndarray, v: np.ndarray) -> float:
    """The sample's objective at ``v`` with F_k built at the true position ``r`` (for disagreements)."""
    margin = cfg.render.vehicle_size / 2 + cfg.cost.safety
    wps = np.asarray(cfg.scene.waypoints)
    j = min(int(math.floor(k * cfg.simulation.tau / cfg.controller.schedule.period + 1e-9)), len(wps) - 1)
    lam = cfg.cost.lambda0 * math.exp(-cfg.cost.gamma * k)
    s = np.array([b - a @ v for a, b in _halfplanes(cfg, r, margin)])
    return math.inf if np.any(s <= 0) else 0.5 * float((v - wps[j]) @ (v - wps[j])) - lam * float(np.log(s).sum())


# --------------------------------------------------------------------------- driver


def _shares(timings: dict[str, float], extra: dict[str, float] | None = None) -> str:
    t = dict(timings)
    t.update(extra or {})
    total = sum(t.values()) or 1.0
    return "  ".join(f"{k} {100 * v / total:4.1f}%" for k, v in t.items())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, nargs="+", default=[1, 100, 1000])
    ap.add_argument("--naive", type=int, default=3, help="episodes the naive reference runs (time is per episode)")
    ap.add_argument("--horizon", type=int, default=600)
    ap.add_argument("--model", type=Path, default=None, help="trained model dir for the network run")
    ap.add_argument("--network-episodes", type=int, default=100)
    ap.add_argument("--backends", default="auto", help="perception.backend values for the network run, comma-separated")
    args = ap.parse_args()

    cfg = load_config(None, [f"simulation.horizon={args.horizon}"])
    S = cfg.simulation.horizon + 1
    print(f"default scene, {S} samples (horizon {cfg.simulation.horizon}), tau {cfg.simulation.tau} s, "
          f"cores {os.cpu_count()}, load {os.getloadavg()[0]:.2f}")
    n_naive = max(args.naive, 1)
    x0_all = Experiment.from_config(cfg).loop.initial_conditions(max(max(args.episodes), n_naive), np.random.default_rng(streams(cfg)[0]))

    t0 = time.perf_counter()
    naive_x = [naive_episode(cfg, x0_all[e], with_optimum=False)[0] for e in range(n_naive)]
    naive_plain = (time.perf_counter() - t0) / n_naive
    t0 = time.perf_counter()
    naive_opt = [naive_episode(cfg, x0_all[e], with_optimum=True) for e in range(min(n_naive, 2))]
    naive_full = (time.perf_counter() - t0) / len(naive_opt)
    print(f"naive reference: {naive_plain:.3f} s/episode without the optimum, {naive_full:.3f} s/episode with it "
          f"(solve_ivp per interval, one episode at a time)")

    for N in args.episodes:
        t0 = time.perf_counter()
        tr = simulate(cfg, ExactEstimator(), x0=x0_all[:N], keep_dense=False)
        dt = time.perf_counter() - t0
        agree = max(np.abs(tr.x[e] - naive_x[e]).max() for e in range(min(N, n_naive)))
        agree_u = max(np.nanmax(np.abs(tr.u_star[e] - naive_opt[e][1])) for e in range(min(N, len(naive_opt))))
        print(f"exact N={N:5d}: {dt:7.2f} s  {N / dt:9.1f} episodes/s  {N * S / dt:11.0f} sample-steps/s  "
              f"x {naive_plain * N / dt:7.1f}x naive (no optimum), {naive_full * N / dt:8.1f}x naive (with optimum)  "
              f"max|x - x_naive| {agree:.1e}  max|u* - u*_naive| {agree_u:.1e}  load {os.getloadavg()[0]:.2f}")
        print(f"    shares: {_shares(tr.timings)}")
        if N == args.episodes[-1]:
            worse = total = 0
            for e in range(min(N, len(naive_opt))):
                for k in np.flatnonzero(np.abs(tr.u_star[e] - naive_opt[e][1]).max(axis=1) > 1e-6):
                    total += 1
                    worse += objective(cfg, k, tr.r[e, k], tr.u_star[e, k]) > objective(cfg, k, tr.r[e, k],
                                                                                           naive_opt[e][1][k]) + 1e-12
            print(f"    u* differs from SLSQP's by > 1e-6 at {total} samples; percopt's objective is higher at {worse}")

    if args.model is None:
        print("network run skipped: pass --model MODEL_DIR (a trained model directory)")
        return
    for backend in args.backends.split(","):
        _network_run(args, x0_all, S, backend)


def _network_run(args, x0_all, S: int, backend: str) -> None:
    ncfg = load_config(None, [f"simulation.horizon={args.horizon}", "perception.kind=network",
                              f"perception.backend={backend}"])
    est = make_estimator(ncfg, args.model)
    N = args.network_episodes
    t0 = time.perf_counter()
    tr = simulate(ncfg, est, x0=x0_all[:N] if N <= len(x0_all) else None, episodes=N, keep_dense=False)
    t_loop = time.perf_counter() - t0
    t_log = 0.0
    from percopt_cli.io import runlog

    # The oracle twin is logged alongside, as `percopt simulate` does (its loop time is not counted).
    oracle = simulate(ncfg, ExactEstimator(), x0=tr.x0, label="oracle", keep_dense=False)
    with tempfile.TemporaryDirectory() as d:
        t1 = time.perf_counter()
        runlog.write_run(Path(d) / "run.mcap", RunResult(tr, oracle, {}, ncfg.seed), ncfg)
        t_log = time.perf_counter() - t1
    total = t_loop + t_log
    print(f"network N={N}, backend {backend} ({est.backend}): loop {t_loop:.2f} s + logging {t_log:.2f} s -> "
          f"{N * S / total:.0f} sample-steps/s (target >= 3000)  load {os.getloadavg()[0]:.2f}")
    print(f"    shares: {_shares(tr.timings, {'logging': t_log})}")


if __name__ == "__main__":
    main()
