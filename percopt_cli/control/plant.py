"""Plants ``x' = f(x, u, w(t))``, their steady-state maps ``h`` and the integrators between samples.

Two plants, one registry (:data:`PLANTS`):

* ``unicycle`` -- the paper's vehicle behind its low-level stabilizer (Sec. 5),

      a' = v cos th + w_a(t),  b' = v sin th + w_b(t),  th' = omega,
      xi = |u - r|,  phi = wrap(atan2(u_b - b, u_a - a) - th),
      v = kappa xi cos phi,  omega = kappa (cos phi + 1) sin phi + kappa phi,

  so that the error obeys ``xi' = -kappa xi cos^2 phi``, ``phi' = -kappa (phi + sin phi)``
  and the position settles at ``h_u(u) = u`` (``H = I``). At the singular point
  ``xi = 0`` the bearing is undefined; there the stabilizer outputs ``v = omega = 0``.
* ``lti`` -- ``x' = A x + B u + E w(t)`` with Hurwitz ``A``, ``h(u, w) = -A^-1 (B u + E w)``,
  the position ``r = C x`` and ``H = C (-A^-1 B)``.

Both have an affine position steady state ``r_ss(u, w) = H u + c(w)``, which is what
the optimum and the controller's chain rule need. The input ``u`` is held constant
between samples (zero-order hold); :data:`INTEGRATORS` maps ``simulation.integrator``
to a fixed-step vectorized RK4 or a tight-tolerance ``scipy.integrate.solve_ivp``
reference.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from percopt_cli.core.config import DisturbanceConfig, ExperimentConfig, PlantConfig
from percopt_cli.core.errors import ConfigError
from percopt_cli.core.plugins import call_factory, check_members

__all__ = [
    "Disturbance",
    "Plant",
    "Unicycle",
    "LTI",
    "PythonPlant",
    "PLANTS",
    "make_plant",
    "rk4_interval",
    "scipy_interval",
    "INTEGRATORS",
    "integrate_interval",
]


# --------------------------------------------------------------------------- disturbance


@dataclass(frozen=True)
class Disturbance:
    """The drift ``w(t)``: none, constant ``amplitude`` or ``amplitude sin(2 pi f t + phase)``."""

    kind: str = "none"
    amplitude: np.ndarray = field(default_factory=lambda: np.zeros(2))
    frequency: float = 0.0
    phase: float = 0.0

    @classmethod
    def from_config(cls, cfg: DisturbanceConfig) -> "Disturbance":
        return cls(kind=cfg.kind, amplitude=np.asarray(cfg.amplitude, dtype=np.float64),
                   frequency=float(cfg.frequency), phase=float(cfg.phase))

    @property
    def dim(self) -> int:
        return int(self.amplitude.shape[0])

    def __call__(self, t: float) -> np.ndarray:
        """``w(t)``, shape ``(p,)``."""
        if self.kind == "none":
            return np.zeros(self.dim)
        if self.kind == "constant":
            return self.amplitude.copy()
        return self.amplitude * np.sin(2 * np.pi * self.frequency * t + self.phase)


def _wrap(angle: np.ndarray) -> np.ndarray:
    """Wrap to (-pi, pi]."""
    return np.pi - np.mod(np.pi - angle, 2 * np.pi)


# --------------------------------------------------------------------------- plants


@dataclass(frozen=True)
class Unicycle:
    """The paper's unicycle behind its stabilizer; state ``(a, b, theta)``, input ``u = (u_a, u_b)``.

    Notes
    -----
    The stabilizer's heading law is discontinuous where the target is exactly behind
    the vehicle (``phi = pi``, where the wrap jumps) and undefined at ``xi = 0``; both
    are measure-zero sets the adaptive reference integrator steps over. With a
    disturbance the position no longer settles exactly at ``u``; ``h`` ignores the
    drift (it is the theorem's unmodelled ``w``).
    """

    kappa: float
    disturbance: Disturbance = field(default_factory=Disturbance)
    n: int = 3
    m: int = 2

    def stabilizer(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(v, omega)`` of the low-level stabilizer, each ``(N,)``.

        ``v = kappa xi cos phi``, ``omega = kappa ((cos phi + 1) sin phi + phi)``; ``0, 0`` at ``xi = 0``.
        With ``d = u - r`` and the heading ``e = (cos th, sin th)``: ``xi cos phi = d . e`` and
        ``xi sin phi = d x e``, so ``phi = atan2(d x e, d . e)`` is already wrapped to (-pi, pi].
        """
        v, omega, _, _ = self._stabilizer(x, u)
        return v, omega

    def _stabilizer(self, x: np.ndarray, u: np.ndarray):
        da = u[:, 0] - x[:, 0]
        db = u[:, 1] - x[:, 1]
        c = np.cos(x[:, 2])
        s = np.sin(x[:, 2])
        dot = da * c + db * s  # xi cos(phi)
        cross = db * c - da * s  # xi sin(phi)
        xi = np.hypot(da, db)
        phi = np.arctan2(cross, dot)
        phi = np.where(phi == -np.pi, np.pi, phi)
        at_target = xi <= 0.0
        safe = np.where(at_target, 1.0, xi)
        v = self.kappa * dot
        omega = np.where(at_target, 0.0, self.kappa * ((dot / safe + 1.0) * (cross / safe) + phi))
        return v, omega, c, s

    @staticmethod
    def kinematics(x: np.ndarray, v: np.ndarray, omega: np.ndarray) -> np.ndarray:
        """The bare unicycle ``(a', b', th') = (v cos th, v sin th, omega)``, ``(N, 3)``."""
        dx = np.empty_like(x)
        dx[:, 0] = v * np.cos(x[:, 2])
        dx[:, 1] = v * np.sin(x[:, 2])
        dx[:, 2] = omega
        return dx

    def f(self, x: np.ndarray, u: np.ndarray, t: float) -> np.ndarray:
        """``x' = f(x, u, w(t))`` for a batch: ``x (N, 3)``, ``u (N, 2)`` -> ``(N, 3)``."""
        v, omega, c, s = self._stabilizer(x, u)
        dx = np.empty_like(x)
        dx[:, 0] = v * c
        dx[:, 1] = v * s
        dx[:, 2] = omega
        if self.disturbance.kind != "none":
            dx[:, :2] += self.disturbance(t)[:2]
        return dx

    def position(self, x: np.ndarray) -> np.ndarray:
        """``r = (a, b)``, ``(N, 2)``."""
        return x[..., :2]

    def pose(self, x: np.ndarray) -> np.ndarray:
        """``(a, b, theta)``, ``(N, 3)``: what the camera sees."""
        return x[..., :3]

    def output_map(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(H (2, m), c (2,))`` of the affine position steady state ``r_ss = H u + c``: ``H = I``, ``c = 0``."""
        return np.eye(2), np.zeros(2)

    def steady_state(self, u: np.ndarray, t: float, x: np.ndarray) -> np.ndarray:
        """``x* = h(u, w)``: the position is ``u``; the heading is not determined, so it is the current one."""
        out = np.array(x, dtype=np.float64, copy=True)
        out[..., :2] = u
        return out

    def state_error(self, x: np.ndarray, x_star: np.ndarray) -> np.ndarray:
        """``|x - x*|`` over the compared components (positions only: the heading has no optimum)."""
        return np.linalg.norm(x[..., :2] - x_star[..., :2], axis=-1)

    def default_u0(self, start: np.ndarray) -> np.ndarray:
        """``u_{-1}``: the start position."""
        return np.asarray(start[:2], dtype=np.float64)

    def displacement_bound(self, r: np.ndarray, u: np.ndarray, tau: float) -> np.ndarray:
        """How far the position can move in ``tau`` with ``u`` held, from ``r``: ``(N,)`` metres.

        The speed is ``|v| = kappa xi |cos phi| <= kappa xi`` and ``xi = |u - r|`` obeys
        ``xi' = -kappa xi cos^2 phi - d.w / xi <= W`` with ``W = sup |w|``, so
        ``xi(t) <= xi_0 + W t``. Hence ``|r(tau) - r(0)| <= kappa (xi_0 tau + W tau^2 / 2) + W tau``
        (the path's length), and ``<= 2 xi_0 + W tau`` (both ends lie within ``xi_0 + W tau`` of
        ``u``), whatever the heading. Without a disturbance: ``min(kappa tau, 2) |u - r|``. The
        perception gate (``perception.gate``) evaluates it at the previous estimate.
        """
        xi = np.linalg.norm(np.asarray(u, dtype=np.float64) - np.asarray(r, dtype=np.float64)[..., :2], axis=-1)
        w = 0.0 if self.disturbance.kind == "none" else float(np.linalg.norm(self.disturbance.amplitude[:2]))
        return np.minimum(self.kappa * (xi * tau + w * tau * tau / 2), 2 * xi) + w * tau

    def default_x0(self, start: np.ndarray, u0: np.ndarray) -> np.ndarray:
        return np.asarray(start, dtype=np.float64)


@dataclass(frozen=True)
class LTI:
    """``x' = A x + B u + E w(t)``, ``r = C x``; ``h(u, w) = -A^-1 (B u + E w)``, ``H = C (-A^-1 B)``."""

    A: np.ndarray
    B: np.ndarray
    E: np.ndarray
    C: np.ndarray
    disturbance: Disturbance = field(default_factory=Disturbance)
    x0: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.A.shape[0])

    @property
    def m(self) -> int:
        return int(self.B.shape[1])

    def f(self, x: np.ndarray, u: np.ndarray, t: float) -> np.ndarray:
        """``A x + B u + E w(t)`` for a batch ``x (N, n)``, ``u (N, m)``."""
        dx = x @ self.A.T + u @ self.B.T
        if self.disturbance.kind != "none":
            dx += self.E @ self.disturbance(t)
        return dx

    def position(self, x: np.ndarray) -> np.ndarray:
        return x @ self.C.T

    def pose(self, x: np.ndarray) -> np.ndarray:
        """``(r_a, r_b, 0)``: an LTI plant has no heading."""
        r = self.position(x)
        return np.concatenate([r, np.zeros(r.shape[:-1] + (1,))], axis=-1)

    def _w(self, t: float) -> np.ndarray:
        return self.disturbance(t) if self.disturbance.kind != "none" else np.zeros(self.E.shape[1])

    def output_map(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``H = C (-A^-1 B)``, ``c = C (-A^-1 E w(t))``."""
        H = self.C @ np.linalg.solve(-self.A, self.B)
        c = self.C @ np.linalg.solve(-self.A, self.E @ self._w(t))
        return H, c

    def steady_state(self, u: np.ndarray, t: float, x: np.ndarray | None = None) -> np.ndarray:
        """``h(u, w(t)) = -A^-1 (B u + E w(t))`` for ``u (..., m)``."""
        rhs = u @ self.B.T + self.E @ self._w(t)
        return np.linalg.solve(-self.A, rhs.reshape(-1, self.n).T).T.reshape(rhs.shape)

    def state_error(self, x: np.ndarray, x_star: np.ndarray) -> np.ndarray:
        return np.linalg.norm(x - x_star, axis=-1)

    def default_u0(self, start: np.ndarray) -> np.ndarray:
        """The least-squares input whose steady position is the start: ``u = H^+ r_start``."""
        H, c = self.output_map(0.0)
        return np.linalg.lstsq(H, np.asarray(start[:2]) - c, rcond=None)[0]

    def displacement_bound(self, r: np.ndarray, u: np.ndarray, tau: float) -> None:
        """None: the position's motion depends on the whole state, which no image shows (no gate)."""
        return None

    def default_x0(self, start: np.ndarray, u0: np.ndarray) -> np.ndarray:
        """``plant.x0`` or the steady state of ``u0``."""
        if self.x0 is not None:
            return np.asarray(self.x0, dtype=np.float64)
        return self.steady_state(np.asarray(u0, dtype=np.float64)[None], 0.0)[0]


class Plant(Protocol):
    """What a plant must provide (``plant.kind: python``: the object ``plant.factory`` returns).

    Batched on the leading axis: ``x (N, n)``, ``u (N, m)``.

    Required
    --------
    n, m : state and input dimensions.
    f(x, u, t) -> (N, n) : the vector field ``x' = f(x, u, w(t))`` (the disturbance is the plant's own).
    h(u, t) -> (N, n) : the steady-state map ``x* = h(u, w(t))``.
    H(t) -> (2, m) : the Jacobian of the steady position ``r(h(u))`` in ``u``. percopt's optimum needs
        the steady position affine in ``u``, ``r(h(u)) = H u + c``; the plant is checked for it.

    Optional
    --------
    position(x) -> (N, 2) : what the cost and the camera see (default ``x[:, :2]``).
    pose(x) -> (N, 3) : ``(a, b, theta)`` for the camera (default the position and heading 0).
    x0() -> (n,) : the initial state (default ``h(u_{-1})``).
    constants() -> dict : any of ``d1, d2, d3, l_hu, sigma_w`` (Theorem 1's plant constants) and
        ``l_r`` (Lipschitz constant of ``position``, default 1) for ``percopt bounds --derive``.
    displacement_bound(r, u, tau) -> (N,) : how far the position can move in ``tau`` with ``u``
        held, starting at position ``r`` (metres); the perception gate (``perception.gate``) holds
        the steps whose estimate moved farther. Without it, no step is gated.
    """

    n: int
    m: int

    def f(self, x: np.ndarray, u: np.ndarray, t: float) -> np.ndarray: ...

    def h(self, u: np.ndarray, t: float) -> np.ndarray: ...

    def H(self, t: float) -> np.ndarray: ...


@dataclass(frozen=True)
class PythonPlant:
    """A user's :class:`Plant` behind the interface the loop uses (shapes and affinity checked at build)."""

    user: Any
    n: int
    m: int
    disturbance: Disturbance = field(default_factory=Disturbance)

    @classmethod
    def build(cls, user: Any, where: str = "plant.factory") -> PythonPlant:
        check_members(user, ("n", "m", "f", "h", "H"), where, "a Plant (docs/api.md)")
        try:
            n, m = int(user.n), int(user.m)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: n and m must be integers (got {user.n!r}, {user.m!r})") from None
        if n < 1 or m < 1:
            raise ConfigError(f"{where}: n and m must be positive (got n = {n}, m = {m})")
        plant = cls(user=user, n=n, m=m)
        plant._check(where)
        return plant

    def _check(self, where: str) -> None:
        """Shapes of f, h, H (and displacement_bound, if given) and the affine steady position, on a small batch."""
        rng = np.random.default_rng(0)
        u = rng.standard_normal((3, self.m))
        x = rng.standard_normal((3, self.n))
        checks = [("f(x, u, t)", lambda: self.user.f(x, u, 0.0), (3, self.n)),
                  ("h(u, t)", lambda: self.user.h(u, 0.0), (3, self.n)),
                  ("H(t)", lambda: self.user.H(0.0), (2, self.m)),
                  ("position(x)", lambda: self.position(x), (3, 2))]
        if hasattr(self.user, "displacement_bound"):
            checks.append(("displacement_bound(r, u, tau)",
                           lambda: self.user.displacement_bound(self.position(x), u, 0.05), (3,)))
        for name, got, want in checks:
            try:
                shape = np.shape(np.asarray(got(), dtype=np.float64))
            except Exception as exc:  # noqa: BLE001 - the user's code failed: one line
                raise ConfigError(f"{where}: {name} raised {type(exc).__name__}: {exc}") from None
            if shape != want:
                raise ConfigError(f"{where}: {name} returned shape {list(shape)}; expected {list(want)}")
        H, c = self.output_map(0.0)
        off = float(np.max(np.abs(self.position(self.user.h(u, 0.0)) - (u @ H.T + c))))
        if not off <= 1e-6 * max(1.0, float(np.max(np.abs(c)))):
            raise ConfigError(f"{where}: the steady position r(h(u)) is not H u + c (off by {off:.3g} at random u); "
                              "percopt's optimum needs it affine in u with the Jacobian H(t)")

    def f(self, x: np.ndarray, u: np.ndarray, t: float) -> np.ndarray:
        return np.asarray(self.user.f(x, u, t), dtype=np.float64)

    def position(self, x: np.ndarray) -> np.ndarray:
        if hasattr(self.user, "position"):
            return np.asarray(self.user.position(x), dtype=np.float64)
        return np.asarray(x, dtype=np.float64)[..., :2]

    def pose(self, x: np.ndarray) -> np.ndarray:
        if hasattr(self.user, "pose"):
            return np.asarray(self.user.pose(x), dtype=np.float64)
        r = self.position(x)
        return np.concatenate([r, np.zeros(r.shape[:-1] + (1,))], axis=-1)

    def output_map(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(H, c)``: the steady position is ``H u + c``."""
        H = np.asarray(self.user.H(t), dtype=np.float64)
        c = self.position(np.asarray(self.user.h(np.zeros((1, self.m)), t), dtype=np.float64))[0]
        return H, c

    def steady_state(self, u: np.ndarray, t: float, x: np.ndarray | None = None) -> np.ndarray:
        u = np.asarray(u, dtype=np.float64)
        return np.asarray(self.user.h(u.reshape(-1, self.m), t), dtype=np.float64).reshape(u.shape[:-1] + (self.n,))

    def state_error(self, x: np.ndarray, x_star: np.ndarray) -> np.ndarray:
        return np.linalg.norm(x - x_star, axis=-1)

    def default_u0(self, start: np.ndarray) -> np.ndarray:
        """The least-squares input whose steady position is the start: ``u = H^+ (r_start - c)``."""
        H, c = self.output_map(0.0)
        return np.linalg.lstsq(H, np.asarray(start[:2]) - c, rcond=None)[0]

    def default_x0(self, start: np.ndarray, u0: np.ndarray) -> np.ndarray:
        """The user's ``x0()`` or the steady state of ``u0``."""
        if hasattr(self.user, "x0"):
            return np.asarray(self.user.x0(), dtype=np.float64).reshape(self.n)
        return self.steady_state(np.asarray(u0, dtype=np.float64)[None], 0.0)[0]

    def displacement_bound(self, r: np.ndarray, u: np.ndarray, tau: float) -> np.ndarray | None:
        """The user's ``displacement_bound(r, u, tau)`` (``(N,)`` metres), else None (no gate)."""
        if not hasattr(self.user, "displacement_bound"):
            return None
        return np.asarray(self.user.displacement_bound(r, u, tau), dtype=np.float64).reshape(-1)

    def constants(self) -> dict[str, float]:
        """Theorem 1's plant constants the user gives (``constants()``), else none."""
        if not hasattr(self.user, "constants"):
            return {}
        return {str(k): float(v) for k, v in dict(self.user.constants()).items()}


def _python(cfg: PlantConfig) -> PythonPlant:
    return PythonPlant.build(call_factory(cfg.factory, "plant.factory", **cfg.params))


def _unicycle(cfg: PlantConfig) -> Unicycle:
    return Unicycle(kappa=float(cfg.kappa), disturbance=Disturbance.from_config(cfg.disturbance))


def _lti(cfg: PlantConfig) -> LTI:
    A = np.asarray(cfg.A, dtype=np.float64)
    B = np.asarray(cfg.B, dtype=np.float64)
    dist = Disturbance.from_config(cfg.disturbance)
    E = np.asarray(cfg.E, dtype=np.float64) if cfg.E is not None else np.zeros((A.shape[0], dist.dim))
    C = np.asarray(cfg.C, dtype=np.float64) if cfg.C is not None else np.eye(2)
    x0 = np.asarray(cfg.x0, dtype=np.float64) if cfg.x0 is not None else None
    return LTI(A=A, B=B, E=E, C=C, disturbance=dist, x0=x0)


PLANTS: dict[str, Callable[[PlantConfig], Unicycle | LTI | PythonPlant]] = {
    "unicycle": _unicycle, "lti": _lti, "python": _python}
"""``plant.kind`` -> builder from the plant section."""


def make_plant(cfg: ExperimentConfig | PlantConfig) -> Unicycle | LTI:
    """The plant of a config (an experiment or its ``plant`` section)."""
    pc = cfg.plant if isinstance(cfg, ExperimentConfig) else cfg
    return PLANTS[pc.kind](pc)


# --------------------------------------------------------------------------- integrators


def rk4_interval(plant, x: np.ndarray, u: np.ndarray, t0: float, tau: float, substeps: int,
                 dense: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Integrate ``x' = f(x, u, w(t))`` over ``[t0, t0 + tau]`` with ``u`` held (zero-order hold).

    Classical fixed-step Runge-Kutta 4 with ``substeps`` steps, vectorized over the batch.

    Returns
    -------
    x_end : (N, n) state at ``t0 + tau``.
    path : (N, substeps, n) states at the end of each substep when ``dense`` (else None).
    """
    h = tau / substeps
    x = np.array(x, dtype=np.float64, copy=True)
    path = np.empty((x.shape[0], substeps, x.shape[1])) if dense else None
    for j in range(substeps):
        t = t0 + j * h
        k1 = plant.f(x, u, t)
        k2 = plant.f(x + 0.5 * h * k1, u, t + 0.5 * h)
        k3 = plant.f(x + 0.5 * h * k2, u, t + 0.5 * h)
        k4 = plant.f(x + h * k3, u, t + h)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        if dense:
            path[:, j] = x
    return x, path


def scipy_interval(plant, x: np.ndarray, u: np.ndarray, t0: float, tau: float, substeps: int,
                   dense: bool = False, rtol: float = 1e-11, atol: float = 1e-12) -> tuple[np.ndarray, np.ndarray | None]:
    """Reference: ``scipy.integrate.solve_ivp`` (DOP853, tight tolerances) over one interval, ``u`` held.

    The whole batch is one flat ODE; ``dense`` evaluates the continuous solution at the
    same substep times as :func:`rk4_interval`.
    """
    from scipy.integrate import solve_ivp

    shape = np.shape(x)
    u = np.asarray(u, dtype=np.float64)

    def rhs(t, y):
        return plant.f(y.reshape(shape), u, t).ravel()

    t_eval = t0 + tau * np.arange(1, substeps + 1) / substeps if dense else None
    sol = solve_ivp(rhs, (t0, t0 + tau), np.asarray(x, dtype=np.float64).ravel(), method="DOP853",
                    rtol=rtol, atol=atol, t_eval=t_eval)
    if not sol.success:
        # A failed reference solve is a divergence of these episodes, reported by the loop.
        return np.full(shape, np.nan), (np.full((shape[0], substeps, shape[1]), np.nan) if dense else None)
    if dense:
        path = sol.y.reshape(shape + (substeps,)).transpose(0, 2, 1)
        return path[:, -1].copy(), path
    return sol.y[:, -1].reshape(shape), None


INTEGRATORS: dict[str, Callable] = {"rk4": rk4_interval, "scipy": scipy_interval}
"""``simulation.integrator`` -> interval integrator ``(plant, x, u, t0, tau, substeps, dense)``."""


def integrate_interval(name: str, plant, x, u, t0, tau, substeps, dense=False):
    """Dispatch through :data:`INTEGRATORS`."""
    return INTEGRATORS[name](plant, x, u, t0, tau, substeps, dense)
