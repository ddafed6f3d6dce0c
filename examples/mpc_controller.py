"""Your own controller in the loop: a receding-horizon controller beside Algorithm 1, same images and seeds.

``controller.kind: python`` with ``controller.factory: mpc_controller:make_mpc``: percopt
calls ``make_mpc(experiment, **controller.params)`` and the loop calls the object's
``reset(E)`` and ``step(x_hat, k) -> u`` (docs/api.md). This one is a small MPC on the
steady-state map ``r = H u + c`` (scipy only): over ``horizon`` samples it chooses inputs
``u_0..u_{N-1}`` minimising

    sum_j  1/2 |H u_j + c - r_d(t_{k+j})|^2 + phi(u_j) + move/2 |u_j - u_{j-1}|^2

subject to ``U_c`` and the free space ``F_k`` built at the estimate (the half-planes
``a_i^T r <= b_i``, inflated as for Algorithm 1, with a small margin), and applies ``u_0``.
Both controllers then run on the same config and seed: the same initial conditions and the
same render stream, perception by the colour centroid on the paper's easy images.

    python examples/mpc_controller.py      # prints a table: Algorithm 1 against the MPC
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import minimize


class SteadyStateMPC:
    """Receding horizon on the steady-state map (module docstring); one small SLSQP problem per episode and sample."""

    def __init__(self, experiment, horizon: int = 5, move: float = 2.0, margin: float = 1e-3) -> None:
        self.loop = experiment.loop
        self.N, self.move, self.margin = int(horizon), float(move), float(margin)
        self.m = int(self.loop.plant.m)

    def reset(self, episodes: int) -> None:
        self.u_last = np.broadcast_to(self.loop.u0, (episodes, self.m)).copy()
        self.waypoint = np.zeros(episodes, dtype=np.int64)
        self.plans = np.repeat(self.u_last[:, None], self.N, axis=1)

    def _targets(self, index: int, k: int) -> np.ndarray:
        """``r_d`` at the next ``N`` samples (a time schedule looks ahead; an arrival one keeps the active waypoint)."""
        s, tau = self.loop.schedule, self.loop.tau
        if s.kind != "time":
            return np.repeat(s.waypoints[index][None], self.N, axis=0)
        return np.stack([s.target(s.update(np.array([index]), (k + j) * tau, None))[0] for j in range(self.N)])

    def _solve(self, e: int, k: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        loop, N, m = self.loop, self.N, self.m
        H, c = loop.plant.output_map(k * loop.tau)
        r_d = self._targets(int(self.waypoint[e]), k)
        G, g = loop.uc.halfspaces()
        phi = loop.cost.phi

        def cost(z):
            u = z.reshape(N, m)
            d = u @ H.T + c - r_d
            du = np.diff(np.vstack([self.u_last[e], u]), axis=0)
            value = 0.5 * np.sum(d * d) + 0.5 * self.move * np.sum(du * du) + float(np.sum(phi.value(u)))
            grad_du = self.move * du
            grad = d @ H + phi.grad(u) + grad_du - np.vstack([grad_du[1:], np.zeros((1, m))])
            return value, grad.ravel()

        A_r = np.kron(np.eye(N), a @ H)  # a_i^T (H u_j + c) <= b_i - margin, every j
        rows = [(np.tile(b - a @ c - self.margin, N), A_r), (np.tile(g, N), np.kron(np.eye(N), G))]
        cons = [{"type": "ineq", "fun": (lambda z, h=h, M=M: h - M @ z), "jac": (lambda z, M=M: -M)}
                for h, M in rows]
        res = minimize(cost, self.plans[e].ravel(), jac=True, method="SLSQP", constraints=cons,
                       options={"maxiter": 100, "ftol": 1e-10})
        if not res.success or not np.all(np.isfinite(res.x)):
            return np.repeat(self.u_last[e][None], N, axis=0)  # no plan: hold the last input
        return res.x.reshape(N, m)

    def step(self, x_hat: np.ndarray, k: int) -> np.ndarray:
        loop = self.loop
        seen = np.all(np.isfinite(x_hat), axis=1)
        self.waypoint = loop.schedule.update(self.waypoint, k * loop.tau, np.where(seen[:, None], x_hat, np.nan))
        _, a, b = loop.free_space(np.nan_to_num(x_hat), k * loop.tau)
        for e in np.flatnonzero(seen):
            plan = self._solve(e, k, a[e], b[e])
            self.plans[e] = np.vstack([plan[1:], plan[-1:]])  # warm start: the plan shifted by one sample
            self.u_last[e] = plan[0]
        return loop.uc.project(self.u_last.copy())


def make_mpc(experiment, horizon: int = 5, move: float = 2.0) -> SteadyStateMPC:
    return SteadyStateMPC(experiment, horizon=horizon, move=move)


def main() -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent))  # so that 'mpc_controller:make_mpc' imports
    import percopt_cli as pc

    small = os.environ.get("PERCOPT_EXAMPLE_SMALL") == "1"
    base = ["render.difficulty=paper", "perception.kind=centroid", "simulation.episodes=2",
            f"simulation.horizon={40 if small else 600}"]
    rows = []
    for name, extra in (("Algorithm 1", []),
                        ("MPC (N=5)", ["controller.kind=python", "controller.factory=mpc_controller:make_mpc",
                                       "controller.params={horizon: 5, move: 2.0}"])):
        cfg = pc.load_config("roundabout", base + extra)
        t0 = time.perf_counter()
        run = pc.simulate(cfg)
        wall = time.perf_counter() - t0
        agg = pc.summarize(run)["loops"]["perception"]["aggregate"]
        tr = run.perception
        to_waypoint = np.linalg.norm(tr.r - np.asarray(cfg.scene.waypoints)[tr.waypoint], axis=-1).mean()
        clear = min(v for v in agg["min_clearance"].values() if v is not None)
        rows.append((name, agg["r_err_rms"]["mean"], to_waypoint, clear, agg["faults"], agg["ok"], wall))
    print(f"{'controller':<12} {'rms |r-r*|':>11} {'mean |r-r_d|':>13} {'min clear':>10} {'faults':>7} {'ok':>4} "
          f"{'wall s':>7}")
    for name, rms, to_wp, clear, faults, ok, wall in rows:
        print(f"{name:<12} {rms:>11.4f} {to_wp:>13.4f} {clear:>10.4f} {faults:>7d} {ok:>4d} {wall:>7.2f}")
    print("same config, seed, initial conditions and render stream; Theorem 1 (percopt bounds) covers Algorithm 1 only")


if __name__ == "__main__":
    main()
