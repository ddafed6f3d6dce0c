"""The control parts of one experiment, built once from its config: :class:`ControlLoop`.

Algorithm 1 needs the plant (``f``, ``h``, ``H``), the cost (``phi_k``, ``psi_k``), the input
set ``U_c`` and the start input ``u_{-1}``, the waypoint schedule, the obstacles that shape
the free space ``F_k`` with their inflation margin, and the loop's ``tau`` and ``eta``.
:meth:`ControlLoop.from_config` builds each of them once and checks that they fit
together (one line per problem); everything below it (the closed loop, the optimum, the
bounds' derivation) takes the built parts, never the raw config.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from percopt_cli.control.controller import Box, Polygon, WaypointSchedule, make_uc
from percopt_cli.control.costs import Cost, make_cost
from percopt_cli.control.plant import LTI, Unicycle, make_plant
from percopt_cli.core.config import ExperimentConfig
from percopt_cli.core.errors import SimulationError
from percopt_cli.world.scene import ObstacleGeometry, Scene

__all__ = ["ControlLoop", "margin_of"]


def margin_of(cfg: ExperimentConfig) -> float:
    """Inflation of the obstacles: the vehicle's half-size plus the safety distance."""
    return cfg.render.vehicle_size / 2 + cfg.cost.safety


@dataclass(frozen=True)
class ControlLoop:
    """Plant, cost, ``U_c``, ``u_{-1}``, schedule, scene and the sampling of one experiment.

    Attributes
    ----------
    plant, cost, uc : the plant ``x' = f(x, u, w)``, ``phi_k + psi_k`` and ``U_c``.
    u0 : ``(m,)`` the start input ``u_{-1}`` (inside ``U_c``).
    start : ``(3,)`` the nominal start state ``scene.start``.
    schedule : which waypoint ``r_d,k`` is active.
    scene : the map; ``F_k`` is built from its obstacles inflated by ``margin``.
    margin : the vehicle's half-size plus ``cost.safety``, metres.
    tau, eta : sampling period and step size of Algorithm 1.
    horizon, substeps, integrator : ``K``, RK4 steps per interval and the integrator's name.
    start_spread : spread of the initial conditions (position, heading).
    """

    plant: Unicycle | LTI
    cost: Cost
    uc: Box | Polygon
    u0: np.ndarray
    start: np.ndarray
    schedule: WaypointSchedule
    scene: Scene
    margin: float
    tau: float
    eta: float
    horizon: int
    substeps: int
    integrator: str
    start_spread: tuple[float, float]

    @classmethod
    def from_config(cls, cfg: ExperimentConfig) -> ControlLoop:
        """Build and check the loop's parts.

        Raises
        ------
        SimulationError
            One line per problem: ``controller.u0`` / ``cost.phi.target`` of the wrong length,
            a disturbance of the wrong size, ``U_c`` empty or not containing ``u_{-1}``.
        """
        plant = make_plant(cfg.plant)
        uc = make_uc(cfg, plant.m)
        start = np.asarray(cfg.scene.start, dtype=np.float64)
        u0, problems = _start_input(cfg, plant, start)
        problems += _shape_problems(cfg, plant)
        if not problems and not bool(uc.contains(u0[None], tol=1e-12)[0]):
            problems.append(
                f"controller.Uc: does not contain the start input u_-1 = {np.round(u0, 6).tolist()}; "
                "enlarge U_c or set controller.u0 inside it"
            )
        if problems:
            raise SimulationError(*problems)
        scene = Scene.from_config(cfg.scene)
        sim = cfg.simulation
        return cls(
            plant=plant, cost=make_cost(cfg.cost, plant.m), uc=uc, u0=u0, start=start,
            schedule=WaypointSchedule.from_config(cfg.controller.schedule, scene.waypoints), scene=scene,
            margin=margin_of(cfg), tau=float(sim.tau), eta=float(cfg.controller.eta), horizon=int(sim.horizon),
            substeps=int(sim.substeps), integrator=sim.integrator,
            start_spread=(float(sim.start_spread[0]), float(sim.start_spread[1])),
        )

    def free_space(self, points: np.ndarray, t: float) -> tuple[ObstacleGeometry, np.ndarray, np.ndarray]:
        """``F_k`` built at ``points (N, 2)``: the geometry and the inflated half-planes ``a (N, M, 2)``, ``b (N, M)``."""
        geo = self.scene.obstacle_geometry(points, t)
        a, b = geo.halfplanes(self.margin)
        return geo, a, b

    def initial_conditions(self, episodes: int, rng: np.random.Generator) -> np.ndarray:
        """``(E, n)`` initial states around the start (episode 0 exactly at the start).

        Unicycle: positions uniform on the disc of radius ``start_spread[0]``, headings
        uniform in ``+- start_spread[1]``; a draw inside an inflated obstacle or outside the
        workspace is replaced by the start. LTI: the state ``plant.x0`` (default: the steady
        state of ``u_{-1}``) plus a uniform perturbation of ``+- start_spread[0]`` per component.
        """
        pos_spread, head_spread = self.start_spread
        start = self.start
        if isinstance(self.plant, Unicycle):
            radius = pos_spread * np.sqrt(rng.random(episodes))
            angle = rng.uniform(-np.pi, np.pi, episodes)
            heading = rng.uniform(-head_spread, head_spread, episodes)
            x0 = np.empty((episodes, 3))
            x0[:, 0] = start[0] + radius * np.cos(angle)
            x0[:, 1] = start[1] + radius * np.sin(angle)
            x0[:, 2] = start[2] + heading
            bad = ~self.scene.in_workspace(x0[:, :2])
            if self.scene.n_obstacles:
                bad |= np.any(self.scene.obstacle_clearance(x0[:, :2]) < self.margin, axis=1)
            x0[bad, :2] = start[:2]
            x0[0] = start
            return x0
        base = self.plant.default_x0(start, self.u0)
        x0 = base[None] + rng.uniform(-pos_spread, pos_spread, (episodes, self.plant.n))
        x0[0] = base
        return x0


def _start_input(cfg: ExperimentConfig, plant, start: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """``u_{-1}``: ``controller.u0`` or the plant's default for the start, and the problems found."""
    if cfg.controller.u0 is None:
        return plant.default_u0(start), []
    u0 = np.asarray(cfg.controller.u0, dtype=np.float64)
    if u0.shape != (plant.m,):
        return plant.default_u0(start), [f"controller.u0: has {u0.size} entries but the plant has {plant.m} inputs"]
    return u0, []


def _shape_problems(cfg: ExperimentConfig, plant) -> list[str]:
    """Sizes that must agree with the plant's: ``cost.phi.target`` and the disturbance."""
    problems = []
    tgt = cfg.cost.phi.target
    if cfg.cost.phi.kind == "quadratic" and tgt is not None and len(tgt) != plant.m:
        problems.append(f"cost.phi.target: has {len(tgt)} entries but the plant has {plant.m} inputs")
    dist = plant.disturbance
    if dist.kind != "none" and getattr(plant, "E", None) is not None and plant.E.shape[1] != dist.dim:
        problems.append(f"plant.disturbance.amplitude: has {dist.dim} entries but plant.E has "
                        f"{plant.E.shape[1]} columns")
    if dist.kind != "none" and getattr(plant, "E", None) is None and dist.dim != 2:
        problems.append(f"plant.disturbance.amplitude: the unicycle's drift is a 2-D velocity (got {dist.dim} entries)")
    return problems


def into_free_space(loop: ControlLoop, p: np.ndarray, t: float, delta: float, rounds: int = 4) -> np.ndarray:
    """``(N, 2)`` the points ``p`` moved into ``F`` built at them, shrunk by ``delta`` (those inside: unchanged).

    Each round moves a point along its most violated half-plane's normal to slack ``delta``, ``F``
    rebuilt at the new point (for a convex obstacle the nearest boundary point stays the same along
    its normal, so one round suffices for one obstacle). The hold policy's prediction uses it
    (``perception.max_held``, :func:`percopt_cli.runs.simulate.prediction`).
    """
    p = np.array(p, dtype=np.float64, copy=True)
    rows = np.arange(p.shape[0])
    for _ in range(rounds):
        _, a, b = loop.free_space(p, t)
        if a.shape[1] == 0:
            break
        excess = np.einsum("nmj,nj->nm", a, p) - (b - delta)
        i = np.argmax(excess, axis=1)
        worst = excess[rows, i]
        move = worst > 0
        if not move.any():
            break
        p = np.where(move[:, None], p - worst[:, None] * a[rows, i], p)
    return p
