"""Benchmark: the batched vector env against Gymnasium's SyncVectorEnv of the single env, steps per second.

    python benchmarks/bench_envs.py [--num-envs 64] [--steps 50] [--config roundabout]

Both run the same config with ``num_envs`` sub-environments and the same inputs (a fixed
command to the first waypoint plus uniform noise, inside ``U_c``) for ``--steps`` steps
after a warm-up step; a step of either is ``num_envs`` environment steps. The batched one
(:class:`percopt_cli.envs.LoopVectorEnv`) renders every image in one call and runs each
stage of the loop once per step; SyncVectorEnv runs ``num_envs`` single environments one
after another. Prints the CPU model, the load before and after, both rates and their ratio
(target >= 10x).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import gymnasium as gym  # noqa: E402

import percopt_cli as pc  # noqa: E402
from percopt_cli.core.machine import cpu_model  # noqa: E402
from percopt_cli.envs import LoopEnv, LoopVectorEnv  # noqa: E402


def _rate(env, n: int, steps: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    target = np.array([-0.55, -0.14])
    actions = np.clip(target + rng.uniform(-0.2, 0.2, (steps + 1, n, 2)), -1.0, 1.0)
    env.reset(seed=seed)
    env.step(actions[0])  # warm-up: the first step compiles nothing now, but fills caches
    t0 = time.perf_counter()
    for a in actions[1:]:
        env.step(a)
    return n * steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--config", default="roundabout")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print(f"CPU: {cpu_model()}, load before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    exp = pc.experiment(pc.load_config(args.config))
    exp.renderer.render(exp.loop.start[None], None)  # compile (or load) the kernels before timing
    n = args.num_envs
    batched = _rate(LoopVectorEnv(n, exp), n, args.steps, args.seed)
    sync = _rate(gym.vector.SyncVectorEnv([lambda: LoopEnv(exp) for _ in range(n)]), n, args.steps, args.seed)
    print(f"{n} sub-envs, {args.steps} steps, config {args.config}:")
    print(f"  LoopVectorEnv (one batch):   {batched:10,.0f} env steps/s")
    print(f"  SyncVectorEnv of LoopEnv:    {sync:10,.0f} env steps/s")
    print(f"  ratio: {batched / sync:.1f}x (target >= 10x)")
    print(f"load after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
