"""A closed-loop run's results: one loop's :class:`Trajectory` and the pair :class:`RunResult`
(the perception loop and its perfect-state twin), as :func:`percopt_cli.runs.simulate.simulate`
returns them."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["Trajectory", "RunResult"]


@dataclass(frozen=True)
class Trajectory:
    """One closed loop over ``E`` episodes and ``K + 1`` samples ``k = 0..K``.

    Sample ``k`` is taken at ``t_k = k tau``; ``u[:, k]`` is the input computed from that
    sample and held on ``[t_k, t_{k+1})`` (zero-order hold).

    Attributes
    ----------
    t : (K+1,) sample times, seconds.
    x : (E, K+1, n) plant state at the samples (unicycle: a, b, theta).
    r : (E, K+1, 2) the position the cost and camera see (unicycle: x[..., :2]).
    x_hat : (E, K+1, 2) estimated position used by the controller at sample k.
    u : (E, K+1, m) input u_k.
    u_star : (E, K+1, m) optimal input u*_k of the time-varying problem at sample k.
    x_star : (E, K+1, n) optimal state x*_k = h(u*_k, w_k).
    r_star : (E, K+1, 2) position of the optimum.
    z_norm : (E, K+1) |z_k| = |(x_k - x*_k, u_k - u*_k)| (positions only for the unicycle's x).
    r_err : (E, K+1) |r_k - r*_k|.
    lambda_k : (K+1,) barrier weight.
    waypoint : (E, K+1) int index of the active waypoint.
    fault : (E, K+1) bool: the step was skipped (estimate where the barrier is undefined).
    held : optional (E, K+1) bool: the step was held because the estimator's confidence was below
        ``perception.reject_below`` or the motion gate rejected it (the estimate was treated
        as missing; not a fault).
    gated : optional (E, K+1) bool: the held steps that the motion gate rejected (:func:`gate`).
    predicted : optional (E, K+1) bool: steps taken from the prediction ``h(u_{k-1})`` after
        ``perception.max_held`` holds in a row (:func:`decide`); with ``max_held`` set, ``held``
        includes the faults (an estimate outside ``F_k``).
    confidence : optional (E, K+1) the estimator's confidence in ``x_hat_k`` (estimators that give one).
    backend : the inference backend the estimator ran on (a network's ``perception.backend``, as
        ``auto`` chose it), else None; like ``timings``, a fact of this run not kept in run.mcap.
    clearance : (E, K+1, n_obs) signed distance of the true position to each obstacle.
    alive : (E, K+1) bool: the episode is still running at sample k.
    status : (E,) 'ok' or the reason the episode ended ('diverged: ...', 'left workspace').
    dense_t, dense_x : optional continuous-time path: ``dense_t (K*substeps+1,)`` and
        ``dense_x (L, K*substeps+1, n)`` for the first ``L = min(E, DENSE_EPISODES)`` episodes.
    halfplanes : optional (E, K+1, n_obs, 3) free-space half-planes (a_1, a_2, b) at sample k.
    images : optional (L, K+1, H, W, 3) uint8 camera images of the first L episodes.
    label : 'perception' or 'oracle' (the perfect-state twin).
    timings : seconds spent per phase (render, inference, control, dynamics, optimum, ...).
    optimum_ok : (E, K+1) bool: the optimum was found (False: infeasible sample, u* nan).
    x0 : (E, n) initial states.
    """

    def __repr__(self) -> str:
        ok = sum(s == "ok" for s in self.status)
        return (f"<Trajectory {self.label}: {self.episodes} episodes x {self.samples} samples "
                f"(t = 0..{float(self.t[-1]) if self.samples else 0.0:.4g} s), {ok} ok, "
                f"{int(self.fault.sum())} faults, {int(self.held.sum()) if self.held is not None else 0} held>")

    def to_pandas(self) -> Any:
        """A long table, one row per episode and sample (columns: :func:`percopt_cli.runs.table.trajectory_frame`)."""
        from percopt_cli.runs.table import trajectory_frame

        return trajectory_frame(self)

    t: np.ndarray
    x: np.ndarray
    r: np.ndarray
    x_hat: np.ndarray
    u: np.ndarray
    u_star: np.ndarray
    x_star: np.ndarray
    r_star: np.ndarray
    z_norm: np.ndarray
    r_err: np.ndarray
    lambda_k: np.ndarray
    waypoint: np.ndarray
    fault: np.ndarray
    clearance: np.ndarray
    alive: np.ndarray
    status: tuple[str, ...]
    label: str = "perception"
    dense_t: np.ndarray | None = None
    dense_x: np.ndarray | None = None
    halfplanes: np.ndarray | None = None
    images: np.ndarray | None = None
    timings: dict[str, float] = field(default_factory=dict)
    optimum_ok: np.ndarray | None = None
    x0: np.ndarray | None = None
    held: np.ndarray | None = None
    confidence: np.ndarray | None = None
    backend: str | None = None
    gated: np.ndarray | None = None
    predicted: np.ndarray | None = None

    @property
    def episodes(self) -> int:
        return int(self.x.shape[0])

    @property
    def samples(self) -> int:
        return int(self.t.shape[0])


@dataclass(frozen=True)
class RunResult:
    """A perception loop and its perfect-state twin from the same initial conditions (the paper's Fig. 2)."""

    def __repr__(self) -> str:
        p = self.perception
        name = self.config.get("name", "?") if isinstance(self.config, dict) else "?"
        return (f"<RunResult {name!r} seed {self.seed}: {p.episodes} episodes x {p.samples} samples; "
                f"{self.perception!r}, {self.oracle!r}>")

    def to_pandas(self) -> Any:
        """Both loops as one long table, one row per loop, episode and sample
        (columns: :func:`percopt_cli.runs.table.trajectory_frame`; needs pandas: ``pip install 'percopt[pandas]'``)."""
        from percopt_cli.runs.table import run_frame

        return run_frame(self)

    perception: Trajectory
    oracle: Trajectory
    config: dict
    seed: int
