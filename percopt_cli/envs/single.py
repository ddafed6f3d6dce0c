"""``percopt/Loop-v0``: one episode of the closed loop as a :class:`gymnasium.Env`.

- observation: the camera image ``q(x_k)`` ``(H, W, 3)`` uint8; with ``observe_estimate``
  a dict ``{"image": ..., "estimate": x_hat_k (2,)}`` (the config's estimator);
- action: the commanded input ``u_k`` in ``U_c`` (a box: the action space is ``U_c``; a
  polygon: its bounding box, and a draw outside the polygon is refused like any other
  input outside ``U_c``: ``ValueError`` naming the bound);
- reward, termination, truncation: :mod:`percopt_cli.envs.core` (minus ``phi_k + psi_k`` at
  the true state reached; an obstacle entered ends the episode; the horizon truncates it);
- ``info``: ``x`` the true state, ``r_star``/``u_star`` the sample's optimum, ``slack`` the
  barrier slacks ``b_i - a_i^T r`` at the true position, ``fault`` (``x_hat_k`` outside
  ``F_k``), ``k``, ``x_hat``, ``waypoint``, ``status``, and ``confidence`` where the estimator gives one.

``reset(seed=...)`` seeds the initial state's draw and the render randomization;
``options={"x0": x}`` starts from a given state instead.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from percopt_cli.envs.config import experiment_of
from percopt_cli.envs.core import LoopBatch

__all__ = ["LoopEnv", "action_space_of", "observation_space_of"]


def action_space_of(exp: Any) -> spaces.Box:
    """The action space of one episode: ``U_c``'s box (a polygon's bounding box), float64."""
    uc = exp.loop.uc
    lo, hi = (uc.lower, uc.upper) if hasattr(uc, "lower") else (uc.vertices.min(axis=0), uc.vertices.max(axis=0))
    return spaces.Box(low=np.asarray(lo, dtype=np.float64), high=np.asarray(hi, dtype=np.float64), dtype=np.float64)


def observation_space_of(exp: Any, observe_estimate: bool) -> spaces.Space:
    """The camera image, and with ``observe_estimate`` the estimate beside it."""
    s = int(exp.config.camera.size)
    image = spaces.Box(low=0, high=255, shape=(s, s, 3), dtype=np.uint8)
    if not observe_estimate:
        return image
    return spaces.Dict({"image": image, "estimate": spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)})


class LoopEnv(gym.Env):
    """One episode of a config's closed loop, stepped by the agent's input (module docstring).

    Parameters
    ----------
    config : a shipped config's name, a YAML path, an ExperimentConfig or a built Experiment.
    overrides, seed : ``--set``-style overrides and the seed of a config loaded here.
    model_dir : the network's model directory (``perception.kind: network``).
    observe_estimate : observe ``{"image", "estimate"}`` instead of the image alone.
    collision_penalty : subtracted from the reward of the step that ends in an obstacle.
    render_mode : None or ``"rgb_array"`` (the camera image).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, config: Any = "roundabout", *, overrides: list[str] | None = None, seed: int | None = None,
                 model_dir: str | Path | None = None, observe_estimate: bool = False,
                 collision_penalty: float = 100.0, render_mode: str | None = None) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: {render_mode!r} is not one of None, 'rgb_array'")
        self.experiment = experiment_of(config, overrides=overrides, seed=seed, model_dir=model_dir)
        self.batch = LoopBatch(self.experiment, 1, collision_penalty=collision_penalty)
        self.observe_estimate = bool(observe_estimate)
        self.action_space = action_space_of(self.experiment)
        self.observation_space = observation_space_of(self.experiment, self.observe_estimate)
        self.render_mode = render_mode
        self.metadata = dict(self.metadata, render_fps=int(round(1.0 / self.experiment.loop.tau)))

    def __repr__(self) -> str:
        c = self.experiment.config
        return f"<LoopEnv {c.name!r}: {c.camera.size}x{c.camera.size} images, horizon {c.simulation.horizon}>"

    def _obs(self) -> Any:
        image = self.batch.frames[0].copy()
        if not self.observe_estimate:
            return image
        return {"image": image, "estimate": self.batch.x_hat[0].copy()}

    def _info(self, out: Any = None) -> dict[str, Any]:
        b = self.batch
        if out is None:
            info = {"x": b.state.x[0].copy(), "k": 0, "x_hat": b.x_hat[0].copy()}
            if b.confidence is not None:
                info["confidence"] = float(b.confidence[0])
            return info
        info = {name: v[0].copy() if isinstance(v[0], np.ndarray) else v[0].item() for name, v in out.info.items()}
        info["k"] = int(b.k[0])
        info["status"] = b.state.status[0]
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        options = options or {}
        x0 = options.get("x0")
        x0 = self.batch.draw_x0(1, self.np_random) if x0 is None else np.asarray(x0, dtype=np.float64)[None]
        self.batch.reset(np.array([0]), x0)
        self.batch.observe(self.np_random)
        return self._obs(), self._info()

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        b = self.batch
        if not b.state.alive[0] and b.k[0] == 0:
            raise RuntimeError("call reset() before step()")
        u = b.check_action(action, rows=None)
        out = b.step(u, np.ones(1, dtype=bool))
        b.observe(self.np_random)
        return self._obs(), float(out.reward[0]), bool(out.terminated[0]), bool(out.truncated[0]), self._info(out)

    def render(self) -> np.ndarray | None:
        """The camera image of the current state (``render_mode="rgb_array"``)."""
        return self.batch.frames[0].copy() if self.render_mode == "rgb_array" else None
