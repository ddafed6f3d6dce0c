"""Your own plant in the loop: a first-order lag ``x' = (u - x) / T`` per axis, as ``plant.kind: python``.

percopt calls ``make_plant(**plant.params)`` and checks the object it returns against the
Plant protocol (docs/api.md): ``n``, ``m``, ``f``, the steady-state map ``h`` and the
Jacobian ``H`` of the steady position; ``constants()`` is optional and lets
``percopt bounds --derive`` certify the loop (without it ``pc.bounds`` returns an
uncertified report naming the missing constants).

    python examples/custom_plant.py          # simulates, prints the tracking error and Theorem 1's verdict,
                                             # its radius against the map and the measured |z_k|
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np


class FirstOrderLag:
    """``x' = (u - x) / T`` (two axes): the position settles at ``u``, so ``h(u) = u`` and ``H = I``."""

    def __init__(self, time_constant: float = 0.2) -> None:
        self.T = float(time_constant)
        self.n, self.m = 2, 2

    def f(self, x: np.ndarray, u: np.ndarray, t: float) -> np.ndarray:
        return (u - x) / self.T

    def h(self, u: np.ndarray, t: float) -> np.ndarray:
        return np.array(u, dtype=np.float64, copy=True)

    def H(self, t: float) -> np.ndarray:
        return np.eye(2)

    def constants(self) -> dict[str, float]:
        # V = |x - h(u)|^2 decays as exp(-2 t / T): d1 = d2 = 1, d3 = 2 / T; h is 1-Lipschitz.
        return {"d1": 1.0, "d2": 1.0, "d3": 2.0 / self.T, "l_hu": 1.0, "sigma_w": 0.0}


def make_plant(time_constant: float = 0.2) -> FirstOrderLag:
    return FirstOrderLag(time_constant)


def main() -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent))  # so that 'custom_plant:make_plant' imports
    import percopt_cli as pc

    small = os.environ.get("PERCOPT_EXAMPLE_SMALL") == "1"
    cfg = pc.load_config(Path(__file__).resolve().parents[1] / "configs" / "roundabout.yaml", overrides=[
        "plant.kind=python", "plant.factory=custom_plant:make_plant", "plant.params={time_constant: 0.2}",
        "simulation.tau=0.5", "controller.eta=0.3", "cost.barrier=false", "scene.obstacles=[]",
        f"simulation.horizon={20 if small else 120}", "simulation.episodes=2",
    ])
    run = pc.simulate(cfg)
    print(f"final |r - r*|: {run.perception.r_err[:, -1].max():.2e} m over {run.perception.episodes} episodes")
    report = pc.bounds(cfg, derive=True, log=run)
    v = report.variants["corrected"]
    if not v.certified:
        print(f"Theorem 1 (corrected): not certified: {v.reason}")
        return
    ws = cfg.scene.workspace
    size = float(np.hypot(ws.a[1] - ws.a[0], ws.b[1] - ws.b[0]))
    measured = float(np.nanmax(run.perception.z_norm))
    print(f"Theorem 1 (corrected): certified, rho(M1) = {v.rho:.3f}; asymptotic radius {v.asymptotic:.3g} "
          f"against the map's diagonal {size:.3g} m and the measured max |z_k| {measured:.3g}")
    if v.asymptotic > size:
        inp = report.inputs  # what drives the radius: the drift of the optimum (the waypoints switch) and eps
        print(f"  the radius is larger than the map: the certificate holds but bounds nothing useful here; its driver "
              f"is the drift sup |u*_(k+1) - u*_k| = {inp.drift:.3g} m of the switching waypoints (eps = "
              f"{inp.eps:.3g}, sigma_w = {inp.sigma_w:.3g}), through the gain b = {v.b:.3g} (docs/theory.md)")


if __name__ == "__main__":
    main()
