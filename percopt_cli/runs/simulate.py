"""The sampled-data closed loop (Algorithm 1), batched over episodes -> Trajectory.

At every sample ``t_k = k tau`` (``k = 0..K``, ``K = simulation.horizon``):

1. *perceive*: the camera sees the true state, ``zeta_k = q(x(t_k))`` (rendered only when
   the estimator reads images), and the estimator returns ``x_hat_k``; an image estimate is
   treated as missing (the step is *held*) when its confidence is below
   ``perception.reject_below`` or when it moved farther than the plant can (:func:`gate`);
2. *act*: the waypoint schedule picks ``r_d,k``; the free space ``F_k`` is built from the
   obstacles at ``x_hat_k`` (inflated by ``render.vehicle_size / 2 + cost.safety``);
   Algorithm 1's step gives ``u_k`` (a fault, and no step, where ``x_hat_k`` is outside ``F_k``);
3. *optimum*: ``u*_k`` of the sample's problem, with ``F_k`` built at the true position
   (see :mod:`percopt_cli.control.optimum`);
4. *flow*: the plant flows over ``[t_k, t_{k+1})`` with ``u_k`` held (zero-order hold).

Each step is a function of the built :class:`~percopt_cli.runs.experiment.Experiment` and
the loop's :class:`LoopState` (as Gymnasium separates ``reset`` from ``step``); a
:class:`_Recorder` keeps what each sample produced. All episodes run as one batch. An
episode whose state becomes non-finite or leaves the workspace stops there (its state is
frozen, ``alive`` False, ``status`` says why); the others go on.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from percopt_cli.control.controller import step
from percopt_cli.control.optimum import build_problem, solve_optimum
from percopt_cli.control.plant import integrate_interval
from percopt_cli.control.plugin import controller_step, reset_controller
from percopt_cli.core import numerics, resources
from percopt_cli.core.config import ExperimentConfig, config_to_dict
from percopt_cli.core.errors import SimulationError
from percopt_cli.perception.estimators import Estimator, ExactEstimator, resolve_reject_below
from percopt_cli.runs import footprint as footprints
from percopt_cli.runs.experiment import STREAM_RENDER, Experiment
from percopt_cli.runs.results import RunResult, Trajectory

__all__ = [
    "Trajectory",
    "RunResult",
    "LoopState",
    "reset",
    "perceive",
    "gate",
    "decide",
    "act",
    "optimum",
    "flow",
    "simulate",
    "run_experiment",
    "as_experiment",
    "DENSE_EPISODES",
    "footprint",
    "check_integrator",
]

DENSE_EPISODES = footprints.DENSE_EPISODES
"""The continuous-time path (``dense_x``) is kept for at most this many leading episodes."""


# --------------------------------------------------------------------------- the loop's state


@dataclass
class LoopState:
    """What the loop carries from one sample to the next, for a batch of ``E`` episodes."""

    x: np.ndarray  # (E, n) state at t_k
    u_prev: np.ndarray  # (E, m) u_{k-1}
    u_star_prev: np.ndarray  # (E, m) the last optimum found (warm start)
    waypoint: np.ndarray  # (E,) active waypoint
    alive: np.ndarray  # (E,) still running
    status: list[str]
    x_hat_prev: np.ndarray | None = None  # (E, 2) the previous sample's estimate, as the estimator gave it
    run_held: np.ndarray | None = None  # (E,) int: held steps in a row up to the previous sample (perception.max_held)


@dataclass
class _Sample:
    """What one sample produced (one entry per recorded array)."""

    x_hat: np.ndarray
    u: np.ndarray
    fault: np.ndarray
    held: np.ndarray
    gated: np.ndarray
    confidence: np.ndarray | None
    halfplanes: tuple[np.ndarray, np.ndarray]
    u_star: np.ndarray
    x_star: np.ndarray
    r_star: np.ndarray
    ok: np.ndarray
    clearance: np.ndarray


class _Recorder:
    """The output arrays of a run, filled sample by sample."""

    def __init__(self, E: int, S: int, n: int, m: int, n_obs: int, dense: int, substeps: int) -> None:
        # the arrays the memory estimate adds up (runs/footprint.recorder_arrays), allocated from its list
        arrays = footprints.recorder_arrays(E, S, n, m, n_obs, confidence=True)
        self._confidence_spec = arrays.pop("confidence")  # allocated when an estimator gives one
        for name, (shape, dtype, fill) in arrays.items():
            setattr(self, name, np.empty(shape, dtype) if fill is None else np.full(shape, fill, dtype))
        self.confidence: np.ndarray | None = None
        self.dense = np.empty((dense, (S - 1) * substeps + 1, n)) if dense else None
        self.images: np.ndarray | None = None

    def keep_images(self, k: int, frames: np.ndarray, count: int) -> None:
        if self.images is None:
            self.images = np.empty((count, self.x.shape[1]) + frames.shape[1:], dtype=np.uint8)
        self.images[:, k] = frames[:count]

    def store(self, k: int, plant, state: LoopState, r: np.ndarray, s: _Sample) -> None:
        self.x[:, k], self.r[:, k], self.x_hat[:, k], self.u[:, k] = state.x, r, s.x_hat, s.u
        self.u_star[:, k], self.x_star[:, k], self.r_star[:, k] = s.u_star, s.x_star, s.r_star
        de = plant.state_error(state.x, s.x_star)
        du = s.u - s.u_star
        self.z[:, k] = np.sqrt(de * de + np.einsum("ni,ni->n", du, du))
        self.r_err[:, k] = np.linalg.norm(r - s.r_star, axis=1)
        self.waypoint[:, k], self.fault[:, k], self.clearance[:, k] = state.waypoint, s.fault, s.clearance
        self.alive[:, k] = state.alive
        self.halfplanes[:, k, :, :2], self.halfplanes[:, k, :, 2] = s.halfplanes
        self.ok[:, k] = s.ok
        self.held[:, k] = s.held
        self.gated[:, k] = s.gated
        if s.confidence is not None:
            if self.confidence is None:
                shape, dtype, fill = self._confidence_spec
                self.confidence = np.full(shape, fill, dtype)
            self.confidence[:, k] = s.confidence

    def trajectory(self, exp: Experiment, state: LoopState, x0: np.ndarray, label: str,
                   timings: dict[str, float]) -> Trajectory:
        loop = exp.loop
        S = self.x.shape[1]
        dense_t = (np.arange((S - 1) * loop.substeps + 1) * (loop.tau / loop.substeps)) if self.dense is not None else None
        return Trajectory(
            t=np.arange(S) * loop.tau, x=self.x, r=self.r, x_hat=self.x_hat, u=self.u, u_star=self.u_star,
            x_star=self.x_star, r_star=self.r_star, z_norm=self.z, r_err=self.r_err,
            lambda_k=loop.cost.lam(np.arange(S)), waypoint=self.waypoint, fault=self.fault,
            clearance=self.clearance, alive=self.alive, status=tuple(state.status), label=label, dense_t=dense_t,
            dense_x=self.dense, halfplanes=self.halfplanes, images=self.images, timings=timings,
            optimum_ok=self.ok, x0=x0.copy(), held=self.held, confidence=self.confidence, gated=self.gated,
            predicted=self.predicted,
        )


# --------------------------------------------------------------------------- the steps


def reset(exp: Experiment, x0: np.ndarray) -> LoopState:
    """The loop's state at ``k = 0``: ``x_0``, ``u_{-1}``, the first waypoint, every episode alive."""
    E, m = x0.shape[0], exp.loop.plant.m
    return LoopState(x=x0.copy(), u_prev=np.broadcast_to(exp.loop.u0, (E, m)).copy(),
                     u_star_prev=np.full((E, m), np.nan), waypoint=np.zeros(E, dtype=np.int64),
                     alive=np.ones(E, dtype=bool), status=["ok"] * E)


def perceive(estimator: Estimator, frames: np.ndarray | None, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """``x_hat_k (E, 2)`` from the camera images (or the true poses, for a state estimator), and its confidence.

    The confidence ``(E,)`` is the estimator's ``estimate_with_confidence`` where it has one, else None.
    """
    obs = frames if bool(getattr(estimator, "needs_images", False)) else pose
    with_conf = getattr(estimator, "estimate_with_confidence", None)
    if with_conf is not None:
        x_hat, conf = with_conf(obs)
        conf = np.asarray(conf, dtype=np.float64)
    else:
        x_hat, conf = estimator.estimate(obs), None
    x_hat = np.asarray(x_hat, dtype=np.float64)
    E = pose.shape[0]
    if x_hat.shape != (E, 2):
        raise SimulationError(f"the estimator returned shape {list(x_hat.shape)}; expected [{E}, 2]")
    if conf is not None and conf.shape != (E,):
        raise SimulationError(f"the estimator returned a confidence of shape {list(conf.shape)}; expected [{E}]")
    return x_hat, conf


def gate(exp: Experiment, state: LoopState, x_hat: np.ndarray) -> np.ndarray:
    """``(E,)`` True where ``x_hat_k`` moved farther than the plant can: the motion gate.

    ``|x_hat_k - x_hat_{k-1}| > plant.displacement_bound(x_hat_{k-1}, u_{k-1}, tau) +
    perception.gate``: the plant cannot have moved that far in one sample, so one of the two
    estimates is a misreading. Such steps are held (``u_k = u_{k-1}``). The previous estimate is
    the one the estimator gave, held or not, so a one-frame misreading holds its own step and
    the next one, and nothing is carried further. All False at ``k = 0``, with
    ``perception.gate`` null, or for a plant without a displacement bound.
    """
    slack = exp.config.perception.gate
    E = x_hat.shape[0]
    if slack is None or state.x_hat_prev is None:
        return np.zeros(E, dtype=bool)
    reach = exp.loop.plant.displacement_bound(state.x_hat_prev, state.u_prev, exp.loop.tau)
    if reach is None:
        return np.zeros(E, dtype=bool)
    jump = np.linalg.norm(x_hat - state.x_hat_prev, axis=1)
    with np.errstate(invalid="ignore"):
        return state.alive & (jump > reach + float(slack))  # a non-finite estimate is never gated (it is a fault)


def prediction(exp: Experiment, state: LoopState, k: int, rounds: int = 4) -> np.ndarray:
    """``(E, 2)`` ``h(u_{k-1})``, where the held input leads the plant (the steady position ``H u + c``),
    moved into ``F_k`` shrunk by ``bounds.delta`` where it lies outside.

    Inside the a priori tube ``h(u_{k-1})`` keeps slack ``>= delta`` (the tube checks it) and is
    used as it is; outside it (a loop the certificate does not cover) a prediction inside an
    inflated obstacle would be a fault again and the loop could stop there
    (:func:`~percopt_cli.control.loop.into_free_space`).
    """
    from percopt_cli.control.loop import into_free_space

    t = k * exp.loop.tau
    H, c = exp.loop.plant.output_map(t)
    return into_free_space(exp.loop, state.u_prev @ H.T + c, t, float(exp.config.bounds.delta), rounds)


def decide(exp: Experiment, state: LoopState, x_hat: np.ndarray, held: np.ndarray, k: int, controller=None):
    """Algorithm 1's step with the hold policy ``perception.max_held = H`` (docs/theory.md).

    ``max_held`` null: :func:`act` as it is (a rejected estimate holds the step; an estimate
    outside ``F_k`` is a fault, and the step is not taken). With ``H``: a fault is a hold too,
    and after ``H`` holds in a row a rejected estimate is replaced by the prediction
    :func:`prediction`, a gradient step from ``x_hat_k = h(u_{k-1})``, so no run of holds is
    longer than ``H`` and the input keeps moving (no deadlock: the image changes because the
    vehicle does; a prediction outside ``F_k`` is moved into it, :func:`prediction`). Returns
    ``(u, fault, held, predicted, x_used, geo_hat, halfplanes)``.
    """
    H = exp.config.perception.max_held
    E = x_hat.shape[0]
    if H is None:
        u, fault, geo_hat, hp = act(exp, state, x_hat, held, k, controller=controller)
        return u, fault, held, np.zeros(E, dtype=bool), x_hat, geo_hat, hp
    if state.run_held is None:
        state.run_held = np.zeros(E, dtype=np.int64)
    due = state.alive & (state.run_held >= H)
    pred = prediction(exp, state, k)
    predicted = held & due
    x_used = np.where(predicted[:, None], pred, x_hat)
    waypoint = state.waypoint.copy()
    u, fault, geo_hat, hp = act(exp, state, x_used, held & ~predicted, k, blind=predicted, controller=controller)
    redo = fault & ~predicted & due
    if redo.any():  # an estimate outside F_k after H holds: the prediction instead
        predicted = predicted | redo
        x_used = np.where(predicted[:, None], pred, x_hat)
        state.waypoint = waypoint
        u, fault, geo_hat, hp = act(exp, state, x_used, held & ~predicted, k, blind=predicted, controller=controller)
    held = (held & ~predicted) | fault  # a fault takes no step: a hold (also a failed prediction)
    state.run_held = np.where(held & state.alive, state.run_held + 1, 0)
    return u, fault, held, predicted, x_used, geo_hat, hp


def act(exp: Experiment, state: LoopState, x_hat: np.ndarray, held: np.ndarray, k: int,
        blind: np.ndarray | None = None, controller=None):
    """Algorithm 1 at sample ``k``: the waypoint, ``F_k`` at ``x_hat``, the projected-gradient step.

    Where ``held`` (the estimate was rejected), the estimate counts as missing: the waypoint
    does not advance on it and ``u_k = u_{k-1}`` (not a fault). Returns ``(u, fault, geo_hat,
    (a_hat, b_hat))``; ``geo_hat`` is None where an estimate is not finite (such an estimate
    has no free space: nan half-planes make its step a fault). ``blind``: steps taken from a
    prediction, on which the waypoint does not advance either. ``controller`` (an object with
    ``step(x_hat, k) -> u``: ``controller.kind: python``, an environment's action) replaces
    Algorithm 1's step (:func:`percopt_cli.control.plugin.controller_step`).
    """
    loop = exp.loop
    t_k = k * loop.tau
    unseen = held if blind is None else (held | blind)
    seen = np.where(unseen[:, None], np.nan, x_hat) if unseen.any() else x_hat
    state.waypoint = loop.schedule.update(state.waypoint, t_k, seen)
    r_d = loop.schedule.target(state.waypoint)
    if np.all(np.isfinite(x_hat)):
        geo_hat, a_hat, b_hat = loop.free_space(x_hat, t_k)
    else:
        geo_hat = None
        _, a_hat, b_hat = loop.free_space(np.nan_to_num(x_hat), t_k)
        b_hat[~np.all(np.isfinite(x_hat), axis=1)] = np.nan
    H, _ = loop.plant.output_map(t_k)
    if controller is None:
        u, fault = step(state.u_prev, x_hat, k, loop.cost, loop.uc, loop.eta, r_d=r_d, a=a_hat, b=b_hat, H=H)
    else:
        u, fault = controller_step(controller, loop, state.u_prev, x_hat, k, a_hat, b_hat)
    u = np.where((state.alive & ~held)[:, None], u, state.u_prev)
    return u, fault & state.alive & ~held, geo_hat, (a_hat, b_hat)


def optimum(exp: Experiment, state: LoopState, r: np.ndarray, x_hat: np.ndarray, geo_hat, u: np.ndarray, k: int):
    """``u*_k``, ``x*_k``, ``r*_k`` and ``ok`` with ``F_k`` built at the true position ``r``, and that geometry."""
    loop = exp.loop
    t_k = k * loop.tau
    if geo_hat is not None and np.array_equal(x_hat, r):
        geo = geo_hat  # perfect state: F_k at the estimate is F_k at the true position
    else:
        geo = loop.scene.obstacle_geometry(r, t_k)
    a_true, b_true = geo.halfplanes(loop.margin)
    H, c = loop.plant.output_map(t_k)
    uc_G, uc_g = loop.uc.halfspaces()
    problem = build_problem(loop.cost, k, loop.schedule.target(state.waypoint), a_true, b_true, H, c, uc_G, uc_g)
    u_at_r = (r - c) @ np.linalg.pinv(H).T
    u_star, ok = solve_optimum(problem, [state.u_star_prev, u_at_r, u], warm=True)
    x_star = loop.plant.steady_state(u_star, t_k, state.x)
    return u_star, x_star, u_star @ H.T + c, ok, geo


def flow(exp: Experiment, state: LoopState, u: np.ndarray, k: int, rec: _Recorder | None = None) -> None:
    """The plant over ``[t_k, t_{k+1})`` with ``u_k`` held; episodes that diverge or leave the workspace stop.

    ``rec`` (None: nothing recorded) keeps the substep path of its leading episodes."""
    loop, plant = exp.loop, exp.loop.plant
    x, alive = state.x, state.alive
    L = rec.dense.shape[0] if rec is not None and rec.dense is not None else 0
    x_next, path = integrate_interval(loop.integrator, plant, x, u, k * loop.tau, loop.tau, loop.substeps,
                                      dense=bool(L))
    with np.errstate(invalid="ignore"):
        finite = np.all(np.isfinite(x_next), axis=1)
        inside = loop.scene.in_workspace(np.where(finite[:, None], plant.position(x_next), 0.0)) & finite
    t_end = (k + 1) * loop.tau
    for e in np.flatnonzero(alive & ~inside):
        state.status[e] = (f"diverged: non-finite state at t = {t_end:.4g} s" if not finite[e]
                           else f"left workspace at t = {t_end:.4g} s")
    newly_dead = alive & ~inside
    x_next[newly_dead] = x[newly_dead]
    if L:
        path = path[:L]
        path[newly_dead[:L]] = x[:L][newly_dead[:L], None]
        path[~alive[:L]] = x[:L][~alive[:L], None]
        rec.dense[:, 1 + k * loop.substeps: 1 + (k + 1) * loop.substeps] = path
    x_next[~alive] = x[~alive]
    state.alive = alive & inside
    state.x = x_next


# --------------------------------------------------------------------------- the loop


def _estimator_traits(est: Estimator) -> dict:
    """What the memory estimate needs to know of an estimator (:func:`footprints.loop_parts`)."""
    infer = 0
    model = getattr(est, "model", None)
    if model is not None and hasattr(model, "arch"):
        from percopt_cli.perception.footprint import model_footprint

        infer = model_footprint(model).infer_per_image
    return {"confidence": hasattr(est, "estimate_with_confidence"),
            "needs_images": bool(getattr(est, "needs_images", False)), "inference_per_image": infer}


def _dims(exp: Experiment) -> tuple[int, int]:
    return int(exp.loop.plant.n), int(exp.loop.plant.m)


def check_integrator(exp: Experiment) -> None:
    """Refuse a plant whose modes are past RK4's stability limit at ``tau / substeps``
    (:func:`percopt_cli.core.numerics.rk4_problems`): the integrator, not the loop, would blow up."""
    cfg = exp.config
    if cfg.simulation.integrator != "rk4":
        return
    problems = numerics.rk4_problems(cfg.plant.kind, cfg.plant.kappa, cfg.plant.A, cfg.simulation.tau,
                                     cfg.simulation.substeps)
    if problems:
        raise SimulationError(*problems)


def footprint(exp: Experiment, *, keep_images: int = 0, out=None) -> resources.Footprint:
    """Memory and disk of :func:`run_experiment` plus its run directory (``percopt simulate``)."""
    return footprints.simulate_footprint(exp.config, keep_images=keep_images, out=out, dims=_dims(exp),
                                         **_estimator_traits(exp.estimator))


def as_experiment(obj: Experiment | ExperimentConfig, estimator: Estimator | None = None) -> Experiment:
    """An :class:`Experiment` from a built one or a config (built with ``estimator`` when given)."""
    if isinstance(obj, Experiment):
        return obj if estimator is None else obj.with_estimator(estimator)
    return Experiment.from_config(obj, estimator=estimator)


def _initial_states(exp: Experiment, x0: np.ndarray | None, episodes: int | None) -> np.ndarray:
    """``(E, n)`` float64 initial states: the given ones (checked) or the experiment's."""
    if x0 is None:
        x0 = exp.initial_conditions(int(episodes if episodes is not None else exp.config.simulation.episodes))
    x0 = np.asarray(x0, dtype=np.float64)
    n = exp.loop.plant.n
    if x0.ndim != 2 or x0.shape[1] != n:
        raise SimulationError(f"initial states must be (E, {n}) (got shape {list(x0.shape)})")
    return x0


def _check_loop_fits(exp: Experiment, episodes: int, keep_images: int, label: str) -> None:
    """Before anything is allocated: a stable integrator, and one loop of this size must fit
    (a sweep point, the API: the CLI checks the whole command before)."""
    check_integrator(exp)
    plant = exp.loop.plant
    parts = footprints.loop_parts(exp.config, episodes=episodes, keep_images=keep_images, dims=(plant.n, plant.m),
                                  **_estimator_traits(exp.estimator))
    samples = exp.loop.horizon + 1
    resources.check(resources.Footprint(f"the {label} loop", f"{episodes:,} episodes x {samples:,} samples",
                                        tuple(parts)))


def _perceive_and_gate(exp: Experiment, state: LoopState, est: Estimator, frames, pose: np.ndarray, reject: float,
                       needs_images: bool):
    """``x_hat_k`` and its confidence, and which estimates are held: below ``reject_below``, or
    gated by the plant's displacement bound (:func:`gate`); returns ``(x_hat, conf, held, gated)``."""
    E = pose.shape[0]
    x_hat, conf = perceive(est, frames, pose)
    held = (conf < reject) & state.alive if (conf is not None and reject > 0) else np.zeros(E, dtype=bool)
    gated = gate(exp, state, x_hat) if needs_images else np.zeros(E, dtype=bool)
    state.x_hat_prev = x_hat.copy()
    return x_hat, conf, held | gated, gated


def simulate(exp: Experiment | ExperimentConfig, estimator: Estimator | None = None, *, episodes: int | None = None,
             label: str = "perception", keep_images: int = 0, keep_dense: bool = True, progress=None,
             rng: np.random.Generator | None = None, x0: np.ndarray | None = None) -> Trajectory:
    """Run Algorithm 1 in closed loop for a batch of episodes.

    Parameters
    ----------
    exp : the built experiment (or a config, built here).
    estimator : ``x_hat_k = estimator.estimate(q(x_k))`` (images when ``needs_images``,
        else the true poses ``(E, 3)``); default the experiment's.
    episodes : batch size (default ``simulation.episodes``); ignored when ``x0`` is given.
    label : ``'perception'`` or ``'oracle'``.
    keep_images : keep the camera images of the first ``keep_images`` episodes.
    keep_dense : keep the RK4 substep path of the first ``DENSE_EPISODES`` episodes.
    progress : optional ``progress(n)`` called once per sample.
    rng : the render randomization stream (default: from ``cfg.seed``).
    x0 : ``(E, n)`` initial states (default the experiment's initial conditions).

    Returns
    -------
    Trajectory

    Raises
    ------
    SimulationError
        Inconsistent plant/controller/cost settings, or an estimator of the wrong shape.
    """
    exp = as_experiment(exp, estimator)
    est, plant = exp.estimator, exp.loop.plant
    x0 = _initial_states(exp, x0, episodes)
    E, S = x0.shape[0], exp.loop.horizon + 1
    reject = resolve_reject_below(exp.config.perception.reject_below, est)
    needs_images = bool(getattr(est, "needs_images", False))
    keep_images = int(min(max(keep_images, 0), E))
    renderer = exp.renderer if (needs_images or keep_images) else None
    if rng is None:
        rng = np.random.default_rng(exp.streams()[STREAM_RENDER])
    _check_loop_fits(exp, E, keep_images, label)
    rec = _Recorder(E, S, plant.n, plant.m, exp.loop.scene.n_obstacles,
                    min(E, DENSE_EPISODES) if keep_dense else 0, exp.loop.substeps)
    timings = {"render": 0.0, "inference": 0.0, "control": 0.0, "optimum": 0.0, "dynamics": 0.0}
    state = reset(exp, x0)
    controller = exp.controller  # None: Algorithm 1
    if controller is not None:
        reset_controller(controller, E)
    if rec.dense is not None:
        rec.dense[:, 0] = state.x[:rec.dense.shape[0]]
    for k in range(S):
        pose, r = plant.pose(state.x), plant.position(state.x)
        t0 = time.perf_counter()
        frames = None
        if renderer is not None:
            frames = renderer.render(pose if needs_images else pose[:keep_images], rng)
            if keep_images:
                rec.keep_images(k, frames, keep_images)
        t1 = time.perf_counter()
        x_hat, conf, held, gated = _perceive_and_gate(exp, state, est, frames, pose, reject, needs_images)
        t2 = time.perf_counter()
        u, fault, held, predicted, x_used, geo_hat, halfplanes = decide(exp, state, x_hat, held, k, controller)
        t3 = time.perf_counter()
        u_star, x_star, r_star, ok, geo = optimum(exp, state, r, x_used, geo_hat, u, k)
        t4 = time.perf_counter()
        rec.predicted[:, k] = predicted
        rec.store(k, plant, state, r, _Sample(x_hat=x_hat, u=u, fault=fault, held=held, gated=gated, confidence=conf,
                                              halfplanes=halfplanes, u_star=u_star,
                                              x_star=x_star, r_star=r_star, ok=ok, clearance=geo.clearance))
        state.u_prev = u
        state.u_star_prev = np.where(ok[:, None], u_star, state.u_star_prev)
        if progress is not None:
            progress(1)
        if k < S - 1:
            flow(exp, state, u, k, rec)
        for name, dt in (("render", t1 - t0), ("inference", t2 - t1), ("control", t3 - t2), ("optimum", t4 - t3),
                         ("dynamics", time.perf_counter() - t4)):
            timings[name] += dt
    tr = rec.trajectory(exp, state, x0, label, timings)
    backend = getattr(est, "backend", None)
    return replace(tr, backend=backend) if isinstance(backend, str) else tr


def run_experiment(exp: Experiment | ExperimentConfig, estimator: Estimator | None = None, *,
                   episodes: int | None = None, progress=None, keep_images: int = 0) -> RunResult:
    """The perception loop and its perfect-state twin (``ExactEstimator``) from the same initial conditions.

    ``progress(n)`` advances once per sample of each loop (``2 (K + 1)`` in all).
    """
    exp = as_experiment(exp, estimator)
    n_ep = int(episodes if episodes is not None else exp.config.simulation.episodes)
    x0 = exp.initial_conditions(n_ep)
    perception = simulate(exp, label="perception", keep_images=keep_images, progress=progress, x0=x0)
    oracle = simulate(exp.with_estimator(ExactEstimator()), label="oracle", progress=progress, x0=x0)
    return RunResult(perception=perception, oracle=oracle, config=config_to_dict(exp.config), seed=int(exp.config.seed))
