"""The sampled-data closed loop (Algorithm 1), batched over episodes -> Trajectory.

At every sample ``t_k = k tau`` (``k = 0..K``, ``K = simulation.horizon``):

1. the camera sees the true state: ``zeta_k = q(x(t_k))`` (rendered only when the
   estimator reads images), and the estimator returns ``x_hat_k``;
2. the waypoint schedule picks ``r_d,k``; the free space ``F_k`` is built from the
   obstacles at ``x_hat_k`` (inflated by ``render.vehicle_size / 2 + cost.safety``);
3. Algorithm 1's step gives ``u_k`` (a fault, and no step, where ``x_hat_k`` is outside ``F_k``);
4. the optimum ``u*_k`` of the sample's problem is solved with ``F_k`` built at the true
   position (see :mod:`percopt_cli.control.optimum`);
5. the plant flows over ``[t_k, t_{k+1})`` with ``u_k`` held (zero-order hold).

All episodes run as one batch. An episode whose state becomes non-finite or leaves the
workspace stops there (its state is frozen, ``alive`` False, ``status`` says why); the
others go on.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from percopt_cli.control.controller import WaypointSchedule, make_uc, step
from percopt_cli.control.costs import make_cost
from percopt_cli.control.optimum import build_problem, solve_optimum
from percopt_cli.control.plant import Unicycle, integrate_interval, make_plant
from percopt_cli.core.config import ExperimentConfig, config_to_dict
from percopt_cli.core.errors import SimulationError
from percopt_cli.perception.estimators import Estimator, ExactEstimator, NoisyEstimator
from percopt_cli.world.scene import Scene

__all__ = [
    "Trajectory",
    "RunResult",
    "simulate",
    "run_experiment",
    "make_estimator",
    "initial_conditions",
    "streams",
    "validate_setup",
    "DENSE_EPISODES",
]

DENSE_EPISODES = 32
"""The continuous-time path (``dense_x``) is kept for at most this many leading episodes."""

# Children of SeedSequence(cfg.seed).spawn(N_STREAMS), by purpose.
N_STREAMS = 4
STREAM_INITIAL, STREAM_RENDER, STREAM_NOISE, STREAM_SPARE = range(N_STREAMS)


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
    dense_t, dense_x : optional continuous-time path: ``dense_t (K*substeps+1,)`` and
        ``dense_x (L, K*substeps+1, n)`` for the first ``L = min(E, DENSE_EPISODES)`` episodes.
    halfplanes : optional (E, K+1, n_obs, 3) free-space half-planes (a_1, a_2, b) at sample k.
    images : optional (L, K+1, H, W, 3) uint8 camera images of the first L episodes.
    label : 'perception' or 'oracle' (the perfect-state twin).
    timings : seconds spent per phase (render, inference, control, dynamics, optimum, ...).
    optimum_ok : (E, K+1) bool: the optimum was found (False: infeasible sample, u* nan).
    x0 : (E, n) initial states.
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
    optimum_ok: np.ndarray | None = None
    x0: np.ndarray | None = None

    @property
    def episodes(self) -> int:
        return int(self.x.shape[0])

    @property
    def samples(self) -> int:
        return int(self.t.shape[0])


@dataclass(frozen=True)
class RunResult:
    """A perception loop and its perfect-state twin from the same initial conditions (the paper's Fig. 2)."""

    perception: Trajectory
    oracle: Trajectory
    config: dict
    seed: int


# --------------------------------------------------------------------------- set-up


def streams(cfg: ExperimentConfig) -> list[np.random.SeedSequence]:
    """The run's independent random streams: ``SeedSequence(cfg.seed).spawn(N_STREAMS)``."""
    return np.random.SeedSequence(cfg.seed).spawn(N_STREAMS)


def margin_of(cfg: ExperimentConfig) -> float:
    """Inflation of the obstacles: the vehicle's half-size plus the safety distance."""
    return cfg.render.vehicle_size / 2 + cfg.cost.safety


def validate_setup(cfg: ExperimentConfig):
    """Build plant, cost, ``U_c``, ``u_{-1}`` and check they fit together.

    Raises
    ------
    SimulationError
        One line per problem: ``controller.u0`` / ``cost.phi.target`` of the wrong length,
        ``U_c`` empty or not containing ``u_{-1}``.
    """
    plant = make_plant(cfg)
    problems = []
    uc = make_uc(cfg, plant.m)
    start = np.asarray(cfg.scene.start, dtype=np.float64)
    if cfg.controller.u0 is not None:
        u0 = np.asarray(cfg.controller.u0, dtype=np.float64)
        if u0.shape != (plant.m,):
            problems.append(f"controller.u0: has {u0.size} entries but the plant has {plant.m} inputs")
            u0 = plant.default_u0(start)
    else:
        u0 = plant.default_u0(start)
    tgt = cfg.cost.phi.target
    if cfg.cost.phi.kind == "quadratic" and tgt is not None and len(tgt) != plant.m:
        problems.append(f"cost.phi.target: has {len(tgt)} entries but the plant has {plant.m} inputs")
    if plant.disturbance.kind != "none" and getattr(plant, "E", None) is not None:
        if plant.E.shape[1] != plant.disturbance.dim:
            problems.append(
                f"plant.disturbance.amplitude: has {plant.disturbance.dim} entries but plant.E has "
                f"{plant.E.shape[1]} columns"
            )
    if plant.disturbance.kind != "none" and getattr(plant, "E", None) is None and plant.disturbance.dim != 2:
        problems.append(
            f"plant.disturbance.amplitude: the unicycle's drift is a 2-D velocity (got {plant.disturbance.dim} entries)"
        )
    if not problems and not bool(uc.contains(u0[None], tol=1e-12)[0]):
        problems.append(
            f"controller.Uc: does not contain the start input u_-1 = {np.round(u0, 6).tolist()}; "
            "enlarge U_c or set controller.u0 inside it"
        )
    if problems:
        raise SimulationError(*problems)
    cost = make_cost(cfg.cost, plant.m)
    return plant, cost, uc, u0


def initial_conditions(cfg: ExperimentConfig, episodes: int, rng: np.random.Generator) -> np.ndarray:
    """``(E, n)`` initial states around ``scene.start`` (episode 0 exactly at the start).

    Unicycle: positions uniform on the disc of radius ``start_spread[0]``, headings
    uniform in ``+- start_spread[1]``; a draw inside an inflated obstacle or outside the
    workspace is replaced by the start. LTI: the state ``plant.x0`` (default: the steady
    state of ``u_{-1}``) plus a uniform perturbation of ``+- start_spread[0]`` per component.
    """
    plant = make_plant(cfg)
    start = np.asarray(cfg.scene.start, dtype=np.float64)
    pos_spread, head_spread = cfg.simulation.start_spread
    if isinstance(plant, Unicycle):
        radius = pos_spread * np.sqrt(rng.random(episodes))
        angle = rng.uniform(-np.pi, np.pi, episodes)
        heading = rng.uniform(-head_spread, head_spread, episodes)
        x0 = np.empty((episodes, 3))
        x0[:, 0] = start[0] + radius * np.cos(angle)
        x0[:, 1] = start[1] + radius * np.sin(angle)
        x0[:, 2] = start[2] + heading
        scene = Scene.from_config(cfg.scene)
        bad = ~scene.in_workspace(x0[:, :2])
        if scene.n_obstacles:
            bad |= np.any(scene.obstacle_clearance(x0[:, :2]) < margin_of(cfg), axis=1)
        x0[bad, :2] = start[:2]
        x0[0] = start
        return x0
    _, _, _, u0 = validate_setup(cfg)
    base = plant.default_x0(start, u0)
    x0 = base[None] + rng.uniform(-pos_spread, pos_spread, (episodes, plant.n))
    x0[0] = base
    return x0


def make_estimator(cfg: ExperimentConfig, model_dir: Path | None = None) -> Estimator:
    """The estimator ``perception.kind`` names.

    ``exact``; ``noisy`` (seeded from ``cfg.seed``); ``network`` (``NetworkEstimator.load``:
    needs ``model_dir``, raises ModelError for a bad model); ``centroid``.

    Raises
    ------
    SimulationError
        ``network`` without a model directory, or an estimator this install lacks.
    """
    kind = cfg.perception.kind
    if kind == "exact":
        return ExactEstimator()
    if kind == "noisy":
        rng = np.random.default_rng(streams(cfg)[STREAM_NOISE])
        return NoisyEstimator(cfg.perception.noise, cfg.perception.noise_kind, rng=rng)
    from percopt_cli.perception import estimators

    if kind == "network":
        if model_dir is None:
            raise SimulationError("perception.kind is network: pass --model MODEL_DIR")
        if not hasattr(estimators, "NetworkEstimator"):
            raise SimulationError("perception.kind network: this install has no NetworkEstimator")
        return estimators.NetworkEstimator.load(Path(model_dir), cfg)
    if kind == "centroid":
        cls = getattr(estimators, "CentroidEstimator", None)
        if cls is None:
            raise SimulationError("perception.kind centroid: this install has no CentroidEstimator; "
                                  "use exact, noisy or network")
        return cls.from_config(cfg) if hasattr(cls, "from_config") else cls(cfg)
    raise SimulationError(f"perception.kind: unknown estimator {kind!r}")


def _renderer(cfg: ExperimentConfig):
    try:
        from percopt_cli.imaging.render import Renderer
    except ImportError:
        return None
    return Renderer.from_config(cfg)


# --------------------------------------------------------------------------- the loop


def simulate(cfg: ExperimentConfig, estimator: Estimator, *, episodes: int | None = None, label: str = "perception",
             keep_images: int = 0, keep_dense: bool = True, progress=None, rng: np.random.Generator | None = None,
             x0: np.ndarray | None = None) -> Trajectory:
    """Run Algorithm 1 in closed loop for a batch of episodes.

    Parameters
    ----------
    cfg : the experiment.
    estimator : ``x_hat_k = estimator.estimate(q(x_k))`` (images when ``needs_images``,
        else the true poses ``(E, 3)``).
    episodes : batch size (default ``simulation.episodes``); ignored when ``x0`` is given.
    label : ``'perception'`` or ``'oracle'``.
    keep_images : keep the camera images of the first ``keep_images`` episodes.
    keep_dense : keep the RK4 substep path of the first ``DENSE_EPISODES`` episodes.
    progress : optional ``progress(n)`` called once per sample.
    rng : the render randomization stream (default: from ``cfg.seed``).
    x0 : ``(E, n)`` initial states (default :func:`initial_conditions` from ``cfg.seed``).

    Returns
    -------
    Trajectory

    Raises
    ------
    SimulationError
        Inconsistent plant/controller/cost settings, or images needed but no renderer.
    """
    plant, cost, uc, u_init = validate_setup(cfg)
    sim = cfg.simulation
    scene = Scene.from_config(cfg.scene)
    st = streams(cfg)
    if x0 is None:
        n_ep = int(episodes if episodes is not None else sim.episodes)
        x0 = initial_conditions(cfg, n_ep, np.random.default_rng(st[STREAM_INITIAL]))
    x0 = np.asarray(x0, dtype=np.float64)
    if x0.ndim != 2 or x0.shape[1] != plant.n:
        raise SimulationError(f"initial states must be (E, {plant.n}) (got shape {list(x0.shape)})")
    E, n, m = x0.shape[0], plant.n, plant.m
    K = sim.horizon
    tau = sim.tau
    margin = margin_of(cfg)
    n_obs = scene.n_obstacles
    schedule = WaypointSchedule.from_config(cfg.controller.schedule, scene.waypoints)
    uc_G, uc_g = uc.halfspaces()

    needs_images = bool(getattr(estimator, "needs_images", False))
    keep_images = int(min(max(keep_images, 0), E))
    renderer = _renderer(cfg) if (needs_images or keep_images) else None
    if needs_images and renderer is None:
        raise SimulationError("the estimator reads camera images but percopt_cli.imaging.render is not available")
    if rng is None:
        rng = np.random.default_rng(st[STREAM_RENDER])

    S = K + 1
    out_x = np.empty((E, S, n))
    out_r = np.empty((E, S, 2))
    out_xhat = np.empty((E, S, 2))
    out_u = np.empty((E, S, m))
    out_ustar = np.empty((E, S, m))
    out_xstar = np.empty((E, S, n))
    out_rstar = np.empty((E, S, 2))
    out_z = np.empty((E, S))
    out_rerr = np.empty((E, S))
    out_wp = np.empty((E, S), dtype=np.int64)
    out_fault = np.zeros((E, S), dtype=bool)
    out_clear = np.empty((E, S, n_obs))
    out_alive = np.ones((E, S), dtype=bool)
    out_hp = np.empty((E, S, n_obs, 3))
    out_ok = np.zeros((E, S), dtype=bool)
    lam = cost.lam(np.arange(S))
    images = None
    L_dense = min(E, DENSE_EPISODES) if keep_dense else 0
    dense_x = np.empty((L_dense, K * sim.substeps + 1, n)) if L_dense else None
    timings = {"render": 0.0, "inference": 0.0, "control": 0.0, "optimum": 0.0, "dynamics": 0.0}
    status = ["ok"] * E

    x = x0.copy()
    u_prev = np.broadcast_to(u_init, (E, m)).copy()
    u_star_prev = np.full((E, m), np.nan)
    wp = np.zeros(E, dtype=np.int64)
    alive = np.ones(E, dtype=bool)
    if L_dense:
        dense_x[:, 0] = x[:L_dense]

    for k in range(S):
        t_k = k * tau
        pose = plant.pose(x)
        r = plant.position(x)
        # ---- perception
        t0 = time.perf_counter()
        frames = None
        if renderer is not None:
            frames = renderer.render(pose if needs_images else pose[:keep_images], rng)
            if keep_images:
                if images is None:
                    images = np.empty((keep_images, S) + frames.shape[1:], dtype=np.uint8)
                images[:, k] = frames[:keep_images]
        t1 = time.perf_counter()
        x_hat = np.asarray(estimator.estimate(frames if needs_images else pose), dtype=np.float64)
        if x_hat.shape != (E, 2):
            raise SimulationError(f"the estimator returned shape {list(x_hat.shape)}; expected [{E}, 2]")
        t2 = time.perf_counter()
        timings["render"] += t1 - t0
        timings["inference"] += t2 - t1
        # ---- Algorithm 1
        wp = schedule.update(wp, t_k, x_hat)
        r_d = schedule.target(wp)
        geo_hat = scene.obstacle_geometry(x_hat, t_k) if np.all(np.isfinite(x_hat)) else None
        if geo_hat is not None:
            a_hat, b_hat = geo_hat.halfplanes(margin)
        else:
            # A non-finite estimate has no free space: nan half-planes make the step a fault.
            a_hat, b_hat = scene.obstacle_geometry(np.nan_to_num(x_hat), t_k).halfplanes(margin)
            bad = ~np.all(np.isfinite(x_hat), axis=1)
            b_hat[bad] = np.nan
        H, c = plant.output_map(t_k)
        u, fault = step(u_prev, x_hat, k, cost, uc, cfg.controller.eta, r_d=r_d, a=a_hat, b=b_hat, H=H)
        u = np.where(alive[:, None], u, u_prev)
        fault &= alive
        t3 = time.perf_counter()
        timings["control"] += t3 - t2
        # ---- the optimum, with F_k at the true position
        if geo_hat is not None and np.array_equal(x_hat, r):
            geo = geo_hat  # perfect state: F_k at the estimate is F_k at the true position
        else:
            geo = scene.obstacle_geometry(r, t_k)
        a_true, b_true = geo.halfplanes(margin)
        problem = build_problem(cost, k, r_d, a_true, b_true, H, c, uc_G, uc_g)
        u_at_r = (r - c) @ np.linalg.pinv(H).T
        u_star, ok = solve_optimum(problem, [u_star_prev, u_at_r, u], warm=True)
        x_star = plant.steady_state(u_star, t_k, x)
        r_star = u_star @ H.T + c
        t4 = time.perf_counter()
        timings["optimum"] += t4 - t3
        # ---- record
        out_x[:, k] = x
        out_r[:, k] = r
        out_xhat[:, k] = x_hat
        out_u[:, k] = u
        out_ustar[:, k] = u_star
        out_xstar[:, k] = x_star
        out_rstar[:, k] = r_star
        de = plant.state_error(x, x_star)
        du = u - u_star
        out_z[:, k] = np.sqrt(de * de + np.einsum("ni,ni->n", du, du))
        out_rerr[:, k] = np.linalg.norm(r - r_star, axis=1)
        out_wp[:, k] = wp
        out_fault[:, k] = fault
        out_clear[:, k] = geo.clearance
        out_alive[:, k] = alive
        out_hp[:, k, :, :2] = a_hat
        out_hp[:, k, :, 2] = b_hat
        out_ok[:, k] = ok
        u_prev = u
        u_star_prev = np.where(ok[:, None], u_star, u_star_prev)
        if progress is not None:
            progress(1)
        if k == K:
            break
        # ---- the plant flows with u_k held
        x_next, path = integrate_interval(sim.integrator, plant, x, u, t_k, tau, sim.substeps, dense=bool(L_dense))
        with np.errstate(invalid="ignore"):
            finite = np.all(np.isfinite(x_next), axis=1)
            inside = scene.in_workspace(np.where(finite[:, None], plant.position(x_next), 0.0)) & finite
        for e in np.flatnonzero(alive & ~inside):
            t_end = (k + 1) * tau
            status[e] = (f"diverged: non-finite state at t = {t_end:.4g} s" if not finite[e]
                         else f"left workspace at t = {t_end:.4g} s")
        newly_dead = alive & ~inside
        x_next[newly_dead] = x[newly_dead]
        if L_dense:
            path = path[:L_dense]
            path[newly_dead[:L_dense]] = x[:L_dense][newly_dead[:L_dense], None]
            path[~alive[:L_dense]] = x[:L_dense][~alive[:L_dense], None]
            dense_x[:, 1 + k * sim.substeps: 1 + (k + 1) * sim.substeps] = path
        x_next[~alive] = x[~alive]
        alive = alive & inside
        x = x_next
        timings["dynamics"] += time.perf_counter() - t4

    dense_t = (np.arange(K * sim.substeps + 1) * (tau / sim.substeps)) if L_dense else None
    return Trajectory(
        t=np.arange(S) * tau, x=out_x, r=out_r, x_hat=out_xhat, u=out_u, u_star=out_ustar, x_star=out_xstar,
        r_star=out_rstar, z_norm=out_z, r_err=out_rerr, lambda_k=lam, waypoint=out_wp, fault=out_fault,
        clearance=out_clear, alive=out_alive, status=tuple(status), label=label, dense_t=dense_t, dense_x=dense_x,
        halfplanes=out_hp, images=images, timings=timings, optimum_ok=out_ok, x0=x0.copy(),
    )


def run_experiment(cfg: ExperimentConfig, estimator: Estimator, *, episodes: int | None = None, progress=None,
                   keep_images: int = 0) -> RunResult:
    """The perception loop and its perfect-state twin (``ExactEstimator``) from the same initial conditions.

    ``progress(n)`` advances once per sample of each loop (``2 (K + 1)`` in all).
    """
    validate_setup(cfg)
    n_ep = int(episodes if episodes is not None else cfg.simulation.episodes)
    x0 = initial_conditions(cfg, n_ep, np.random.default_rng(streams(cfg)[STREAM_INITIAL]))
    perception = simulate(cfg, estimator, label="perception", keep_images=keep_images, progress=progress, x0=x0)
    oracle = simulate(cfg, ExactEstimator(), label="oracle", progress=progress, x0=x0)
    return RunResult(perception=perception, oracle=oracle, config=config_to_dict(cfg), seed=int(cfg.seed))
