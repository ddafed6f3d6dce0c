"""``num_envs`` episodes of the loop as one :class:`gymnasium.vector.VectorEnv`: one render call per step.

The sub-environments are :class:`~percopt_cli.envs.single.LoopEnv`'s (same spaces, reward,
``info`` keys as arrays with Gymnasium's ``_key`` masks), run as one batch
(:class:`~percopt_cli.envs.core.LoopBatch`): every step renders all images in one batched
call and runs the estimator once. Autoreset is Gymnasium's default, ``NEXT_STEP``: the
step after a sub-environment ended resets it (its reward 0, not terminated or truncated).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from percopt_cli.envs.config import experiment_of
from percopt_cli.envs.core import LoopBatch
from percopt_cli.envs.single import action_space_of, observation_space_of

__all__ = ["LoopVectorEnv"]


class LoopVectorEnv(VectorEnv):
    """``num_envs`` independent episodes of a config's loop, stepped as one batch (module docstring).

    Parameters as :class:`~percopt_cli.envs.single.LoopEnv`, plus ``num_envs``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 8, config: Any = "roundabout", *, overrides: list[str] | None = None,
                 seed: int | None = None, model_dir: str | Path | None = None, observe_estimate: bool = False,
                 collision_penalty: float = 100.0, render_mode: str | None = None) -> None:
        if int(num_envs) < 1:
            raise ValueError(f"num_envs: must be at least 1 (got {num_envs})")
        self.num_envs = int(num_envs)
        self.experiment = experiment_of(config, overrides=overrides, seed=seed, model_dir=model_dir)
        self.batch = LoopBatch(self.experiment, self.num_envs, collision_penalty=collision_penalty)
        self.observe_estimate = bool(observe_estimate)
        self.single_action_space = action_space_of(self.experiment)
        self.single_observation_space = observation_space_of(self.experiment, self.observe_estimate)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.render_mode = render_mode
        self.metadata = dict(self.metadata, render_fps=int(round(1.0 / self.experiment.loop.tau)))
        self._autoreset = np.zeros(self.num_envs, dtype=bool)

    def __repr__(self) -> str:
        return f"<LoopVectorEnv {self.experiment.config.name!r}: {self.num_envs} sub-envs>"

    def _obs(self) -> Any:
        images = self.batch.frames.copy()
        if not self.observe_estimate:
            return images
        return {"image": images, "estimate": self.batch.x_hat.copy()}

    def reset(self, *, seed: int | list[int] | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        """Reset every sub-environment (``options={"x0": (num_envs, n)}`` gives the initial states)."""
        if isinstance(seed, list):
            seed = seed[0] if seed else None
        super().reset(seed=seed)
        options = options or {}
        x0 = options.get("x0")
        x0 = self.batch.draw_x0(self.num_envs, self.np_random) if x0 is None else np.asarray(x0, dtype=np.float64)
        self.batch.reset(np.arange(self.num_envs), x0)
        self._autoreset[:] = False
        self.batch.observe(self.np_random)
        b = self.batch
        return self._obs(), {"x": b.state.x.copy(), "k": b.k.copy(), "x_hat": b.x_hat.copy()}

    def step(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict]:
        b = self.batch
        u = b.check_action(actions, rows=self.num_envs)
        again = np.flatnonzero(self._autoreset)
        active = ~self._autoreset
        out = b.step(u, active)
        if again.size:
            b.reset(again, b.draw_x0(again.size, self.np_random))
        b.observe(self.np_random)
        self._autoreset = out.terminated | out.truncated
        info: dict[str, Any] = dict(out.info)
        info["k"] = b.k.copy()
        for name in list(info):
            info[f"_{name}"] = active.copy()
        return self._obs(), out.reward, out.terminated, out.truncated, info

    def render(self) -> tuple[np.ndarray, ...] | None:
        """Every sub-environment's camera image (``render_mode="rgb_array"``)."""
        return tuple(self.batch.frames.copy()) if self.render_mode == "rgb_array" else None
