"""Gymnasium environments of the closed loop; importing this module registers them.

- ``gymnasium.make("percopt/Roundabout-v0")``: the shipped roundabout (``configs/roundabout.yaml``);
- ``gymnasium.make("percopt/Loop-v0", config=...)``: any config (a shipped name, a YAML
  path, an ExperimentConfig or an Experiment);
- ``gymnasium.make_vec(ID, num_envs=N, vectorization_mode="vector_entry_point")``: the
  batched :class:`LoopVectorEnv` (one render call per step for all ``N``).

``gymnasium.make("percopt_cli.envs:percopt/Roundabout-v0")`` imports this module itself.
Spaces, reward and ``info``: :mod:`percopt_cli.envs.single` and :mod:`percopt_cli.envs.core`.

Owns: the environments (single, vector), their batch of the loop (core) and what ``config=`` may be.
Paper: the closed loop of Algorithm 1 (Sec. 3), with the agent's input in place of the controller's step.
May import: core, world, imaging, control, perception, runs.
"""

from __future__ import annotations

import gymnasium as gym

from percopt_cli.envs.single import LoopEnv
from percopt_cli.envs.vector import LoopVectorEnv

__all__ = ["LoopEnv", "LoopVectorEnv", "ENV_IDS", "register_envs"]

ENV_IDS = ("percopt/Roundabout-v0", "percopt/Loop-v0")


def register_envs() -> None:
    """Register both ids with Gymnasium (idempotent)."""
    for env_id, kwargs in zip(ENV_IDS, ({"config": "roundabout"}, {})):
        if env_id in gym.registry:
            continue
        gym.register(id=env_id, entry_point="percopt_cli.envs.single:LoopEnv",
                     vector_entry_point="percopt_cli.envs.vector:LoopVectorEnv", kwargs=kwargs)


register_envs()
