"""The sampled-data closed loop (Algorithm 1), batched over episodes -> Trajectory.

(The loop itself is added by the simulate issue; this module fixes the result type
that logging, report, bounds and sweep read.)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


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
    clearance : (E, K+1, n_obs) signed distance of the true position to each obstacle.
    alive : (E, K+1) bool: the episode is still running at sample k.
    status : (E,) 'ok' or the reason the episode ended ('diverged: ...', 'left workspace').
    dense_t, dense_x : optional continuous-time path between samples for figures.
    halfplanes : optional (E, K+1, n_obs, 3) free-space half-planes (a_1, a_2, b) at sample k.
    images : optional (L, K+1, H, W, 3) uint8 camera images of the first L episodes.
    label : 'perception' or 'oracle' (the perfect-state twin).
    timings : seconds spent per phase (render, inference, control, dynamics, optimum, ...).
    """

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

    @property
    def episodes(self) -> int:
        return int(self.x.shape[0])

    @property
    def samples(self) -> int:
        return int(self.t.shape[0])
