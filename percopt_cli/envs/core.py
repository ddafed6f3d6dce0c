"""``E`` episodes of the closed loop driven by actions: the batch behind both environments.

The steps are those of :mod:`percopt_cli.runs.simulate` over its :class:`LoopState`
(``reset``, ``perceive``, ``act`` with the action as the controller, ``optimum``, ``flow``);
only their order per step lives here. One step of an episode at sample ``k``:

1. ``act``: the waypoint ``r_d,k`` advances on the estimate ``x_hat_k`` (as Algorithm 1's
   does), ``F_k`` is built at ``x_hat_k`` (``fault``: ``x_hat_k`` outside it), and the
   action is ``u_k`` (checked: inside ``U_c``, else ``ValueError`` naming the bound);
2. ``optimum``: ``u*_k``, ``r*_k`` with ``F_k`` at the true position;
3. ``flow``: the plant over ``[t_k, t_{k+1})`` with ``u_k`` held;
4. the reward ``-(phi_k(u_k) + psi_k(r_{k+1}))``: the sample's cost at the true position
   reached, with ``lambda_k`` and ``r_d,k``, and ``F`` built at ``r_{k+1}`` (time ``t_{k+1}``).
   Where ``psi_k`` is undefined there (the vehicle came within ``render.vehicle_size / 2 +
   cost.safety`` of an obstacle: it *entered* an obstacle inflated as the controller sees
   it) or the episode diverged or left the workspace, the episode terminates and the reward
   is ``-(phi_k(u_k) + |r_{k+1} - r_d,k|^2 / 2) - collision_penalty``;
5. the next image ``q(x_{k+1})`` of every episode in one batched render, and its estimate.

Truncation: at ``k + 1 = simulation.horizon``. Episodes at different samples (after a reset
of some) step in groups of equal ``k``; the render and the estimator always see the whole batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from percopt_cli.control.plugin import uc_problem
from percopt_cli.runs import simulate as sim
from percopt_cli.runs.experiment import Experiment

__all__ = ["LoopBatch", "StepOut", "given_actions"]


class given_actions:  # noqa: N801 - a tiny adapter: the controller protocol over fixed inputs
    """The controller protocol (``step(x_hat, k) -> u``) returning given inputs (an environment's action)."""

    def __init__(self, u: np.ndarray) -> None:
        self.u = u

    def reset(self, episodes: int) -> None:  # pragma: no cover - the protocol's member, unused here
        pass

    def step(self, x_hat: np.ndarray, k: int) -> np.ndarray:
        return self.u


@dataclass
class StepOut:
    """What one step of the batch gave, ``(E, ...)`` arrays."""

    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    info: dict[str, np.ndarray]


class LoopBatch:
    """The loop's state for ``E`` episodes, each at its own sample ``k``, stepped by given inputs."""

    def __init__(self, exp: Experiment, episodes: int, *, collision_penalty: float = 100.0) -> None:
        self.exp = exp
        self.E = int(episodes)
        self.penalty = float(collision_penalty)
        loop = exp.loop
        self.n, self.m = int(loop.plant.n), int(loop.plant.m)
        self.estimator = exp.estimator
        self.renderer = exp.renderer
        self.state = sim.reset(exp, np.zeros((self.E, self.n)))  # placeholders until reset()
        self.state.alive[:] = False
        self.k = np.zeros(self.E, dtype=np.int64)
        self.frames = np.zeros((self.E,) + self.image_shape, dtype=np.uint8)
        self.x_hat = np.full((self.E, 2), np.nan)
        self.confidence: np.ndarray | None = None

    @property
    def image_shape(self) -> tuple[int, int, int]:
        s = int(self.exp.config.camera.size)
        return (s, s, 3)

    # ----------------------------------------------------------------- reset and observe

    def draw_x0(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """``(count, n)`` initial states drawn as the experiment's (:meth:`ControlLoop.initial_conditions`),
        from ``rng``; its first row is always the nominal start, so the draws are its rows after that."""
        return self.exp.loop.initial_conditions(count + 1, rng)[1:]

    def reset(self, idx: np.ndarray, x0: np.ndarray) -> None:
        """Episodes ``idx`` start again from ``x0 (len(idx), n)`` at ``k = 0``."""
        fresh = sim.reset(self.exp, np.asarray(x0, dtype=np.float64).reshape(len(idx), self.n))
        st = self.state
        for name in ("x", "u_prev", "u_star_prev", "waypoint", "alive"):
            getattr(st, name)[idx] = getattr(fresh, name)
        for i in idx:
            st.status[i] = "ok"
        self.k[idx] = 0

    def observe(self, rng: np.random.Generator) -> None:
        """``q(x_k)`` of every episode in one render call, and the estimator's ``x_hat_k``."""
        plant = self.exp.loop.plant
        pose = plant.pose(self.state.x)
        self.frames = self.renderer.render(pose, rng)
        x_hat, conf = sim.perceive(self.estimator, self.frames, pose)
        self.x_hat = x_hat
        self.confidence = conf

    # ----------------------------------------------------------------- step

    def check_action(self, u: np.ndarray, rows: int | None) -> np.ndarray:
        """``u`` as float64, or ValueError naming the bound it breaks (Gymnasium's checker expects a ValueError)."""
        arr = np.asarray(u, dtype=np.float64)
        problem = uc_problem(self.exp.loop.uc, arr, self.m, rows=rows)
        if problem is not None:
            raise ValueError(f"action: {problem}")
        return arr.reshape(-1, self.m)

    def step(self, u: np.ndarray, active: np.ndarray) -> StepOut:
        """Step the ``active`` episodes with inputs ``u (E, m)`` (checked by :meth:`check_action`)."""
        E = self.E
        out = StepOut(reward=np.zeros(E), terminated=np.zeros(E, dtype=bool), truncated=np.zeros(E, dtype=bool),
                      info={"x": self.state.x.copy(), "r_star": np.full((E, 2), np.nan),
                            "u_star": np.full((E, self.m), np.nan),
                            "slack": np.full((E, self.exp.loop.scene.n_obstacles), np.nan),
                            "fault": np.zeros(E, dtype=bool), "k": self.k.copy(), "x_hat": self.x_hat.copy(),
                            "waypoint": self.state.waypoint.copy()})
        if self.confidence is not None:
            out.info["confidence"] = self.confidence.copy()
        for k in np.unique(self.k[active]):
            idx = np.flatnonzero(active & (self.k == k))
            self._step_group(int(k), idx, u[idx], out)
        return out

    def _sub(self, idx: np.ndarray) -> sim.LoopState:
        st = self.state
        return sim.LoopState(x=st.x[idx], u_prev=st.u_prev[idx], u_star_prev=st.u_star_prev[idx],
                             waypoint=st.waypoint[idx], alive=st.alive[idx], status=[st.status[i] for i in idx])

    def _step_group(self, k: int, idx: np.ndarray, u: np.ndarray, out: StepOut) -> None:
        exp, loop, st = self.exp, self.exp.loop, self.state
        sub = self._sub(idx)
        x_hat = self.x_hat[idx]
        held = np.zeros(len(idx), dtype=bool)
        u, fault, geo_hat, _ = sim.act(exp, sub, x_hat, held, k, controller=given_actions(u))
        r = loop.plant.position(sub.x)
        u_star, _x_star, r_star, ok, _geo = sim.optimum(exp, sub, r, x_hat, geo_hat, u, k)
        sim.flow(exp, sub, u, k, None)
        st.x[idx], st.alive[idx], st.waypoint[idx], st.u_prev[idx] = sub.x, sub.alive, sub.waypoint, u
        st.u_star_prev[idx] = np.where(ok[:, None], u_star, sub.u_star_prev)
        for j, i in enumerate(idx):
            st.status[i] = sub.status[j]
        self.k[idx] = k + 1
        reward, entered, slack = self._reward(k, sub, u)
        out.reward[idx] = reward
        out.terminated[idx] = entered
        out.truncated[idx] = ~entered & (k + 1 >= loop.horizon)
        out.info["x"][idx], out.info["r_star"][idx], out.info["u_star"][idx] = sub.x, r_star, u_star
        out.info["slack"][idx], out.info["fault"][idx], out.info["waypoint"][idx] = slack, fault, sub.waypoint

    def _reward(self, k: int, sub: sim.LoopState, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``-(phi_k(u_k) + psi_k(r_{k+1}))``, whether the episode ended (module docstring), and the slacks there."""
        loop = self.exp.loop
        r_next = loop.plant.position(sub.x)
        _, a, b = loop.free_space(r_next, (k + 1) * loop.tau)
        r_d = loop.schedule.target(sub.waypoint)
        lam = loop.cost.lam(k)
        psi, phi = loop.cost.psi, loop.cost.phi.value(u)
        ended = ~psi.defined(r_next, a, b) | ~sub.alive
        d = r_next - r_d
        tracking = 0.5 * np.einsum("ni,ni->n", d, d)
        with np.errstate(invalid="ignore", over="ignore"):
            value = np.where(ended, tracking + self.penalty, psi.value(r_next, r_d, lam, a, b))
        return -(phi + value), ended, psi.slack(r_next, a, b)
