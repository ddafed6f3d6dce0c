"""The closed loop as Gymnasium environments: a single env, Gymnasium's checker, and the batched vector env.

    python examples/gym_env.py     # checks the env, drives it to the first waypoint, steps 16 sub-envs at once

``import percopt_cli.envs`` registers ``percopt/Roundabout-v0`` and ``percopt/Loop-v0``
(docs/api.md, "Gymnasium environments"). The observation is the camera image; the action
is the commanded position ``u`` in ``U_c``; the reward is minus ``phi_k + psi_k`` at the
true position reached.
"""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

import percopt_cli.envs  # noqa: F401 - registers the ids


def main() -> None:
    small = os.environ.get("PERCOPT_EXAMPLE_SMALL") == "1"
    horizon = 20 if small else 200
    env = gym.make("percopt/Loop-v0", config="roundabout", overrides=[f"simulation.horizon={horizon}"])
    check_env(env.unwrapped)
    obs, info = env.reset(seed=0)
    target = np.asarray(env.unwrapped.experiment.config.scene.waypoints[0])
    total, steps = 0.0, 0
    while True:  # a naive policy: command the first waypoint
        obs, reward, terminated, truncated, info = env.step(target)
        total, steps = total + reward, steps + 1
        if terminated or truncated:
            break
    print(f"single env: {steps} steps, return {total:.3f}, final |r - r_d| "
          f"{np.linalg.norm(info['x'][:2] - target):.3f} m, {'terminated' if terminated else 'truncated'}")
    vec = gym.make_vec("percopt/Roundabout-v0", num_envs=16, vectorization_mode="vector_entry_point")
    obs, info = vec.reset(seed=1)
    rng = np.random.default_rng(1)
    for _ in range(5):
        obs, reward, terminated, truncated, info = vec.step(target + rng.uniform(-0.05, 0.05, (16, 2)))
    print(f"vector env: {obs.shape[0]} images {obs.shape[1:]} per step, mean reward {reward.mean():.4f}")


if __name__ == "__main__":
    main()
