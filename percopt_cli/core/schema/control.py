"""The loop: plant, cost, Algorithm 1's controller and the simulation's sampling."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, field_validator, model_validator

from percopt_cli.core import numerics
from percopt_cli.core.schema.base import Section, Vec2, _factory_spec
from percopt_cli.core.schema.scene import _is_convex, _polygon_area


class DisturbanceConfig(Section):
    """Drift velocity w(t) added to the position dynamics (unicycle) or through E (lti)."""

    kind: Literal["none", "constant", "sinusoidal"] = Field("none", description="Shape of w(t).")
    amplitude: list[float] = Field(default_factory=lambda: [0.0, 0.0], description="Amplitude per component.")
    frequency: float = Field(0.0, ge=0, description="Frequency of the sinusoid, Hz.")
    phase: float = Field(0.0, description="Phase of the sinusoid, radians.")


class PlantConfig(Section):
    """The plant x' = f(x, u, w): the stabilized unicycle of the paper, an LTI system, or your own (python)."""

    kind: Literal["unicycle", "lti", "python"] = Field(
        "unicycle", description="Plant model; 'python': the object plant.factory returns (runs that code; docs/api.md)."
    )
    factory: str | None = Field(
        None, description="python: 'package.module:function' returning an object with the Plant protocol (docs/api.md)."
    )
    params: dict[str, Any] = Field(default_factory=dict, description="python: keyword arguments of plant.factory.")
    kappa: float = Field(4.0, gt=0, description="Gain of the unicycle's stabilizer, 1/second (the paper gives none; 4 tracks the default waypoints).")
    A: list[list[float]] | None = Field(None, description="lti: Hurwitz state matrix (n x n).")
    B: list[list[float]] | None = Field(None, description="lti: input matrix (n x m).")
    E: list[list[float]] | None = Field(None, description="lti: disturbance matrix (n x p); default zero.")
    C: list[list[float]] | None = Field(
        None, description="lti: output matrix (2 x n): the position r = C x the cost and camera see; default identity (n = 2)."
    )
    x0: list[float] | None = Field(None, description="lti: initial state; default the steady state of u0.")
    disturbance: DisturbanceConfig = Field(default_factory=DisturbanceConfig, description="w(t).")

    _check_factory = field_validator("factory")(_factory_spec)

    @model_validator(mode="after")
    def _lti(self) -> "PlantConfig":
        if self.kind == "python" and self.factory is None:
            raise ValueError("a python plant needs plant.factory: 'package.module:function'")
        if self.kind != "lti":
            return self
        import numpy as np

        if self.A is None or self.B is None:
            raise ValueError("an lti plant needs A and B")
        try:
            A = np.asarray(self.A, dtype=float)
            B = np.asarray(self.B, dtype=float)
        except ValueError as exc:
            raise ValueError(f"A and B must be rectangular matrices ({exc})") from None
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"A must be square (got shape {list(A.shape)})")
        if B.ndim != 2 or B.shape[0] != A.shape[0]:
            raise ValueError(f"B must have {A.shape[0]} rows like A (got shape {list(B.shape)})")
        if self.E is not None:
            E = np.asarray(self.E, dtype=float)
            if E.ndim != 2 or E.shape[0] != A.shape[0]:
                raise ValueError(f"E must have {A.shape[0]} rows like A (got shape {list(E.shape)})")
        if self.C is not None:
            C = np.asarray(self.C, dtype=float)
            if C.ndim != 2 or C.shape != (2, A.shape[0]):
                raise ValueError(f"C must be 2 x {A.shape[0]} (got shape {list(C.shape)})")
        elif A.shape[0] != 2:
            raise ValueError(f"C (2 x {A.shape[0]}) is required: the default identity output needs n = 2")
        if self.x0 is not None and len(self.x0) != A.shape[0]:
            raise ValueError(f"x0 must have {A.shape[0]} entries (got {len(self.x0)})")
        eig = np.linalg.eigvals(A)
        if not np.all(np.isfinite(eig)) or eig.real.max() >= 0:
            raise ValueError(
                f"A must be Hurwitz (all eigenvalues with negative real part); max real part is {eig.real.max():.4g}"
            )
        return self


class PhiConfig(Section):
    """phi_k(u): zero (the paper) or a quadratic 1/2 weight |u - target|^2."""

    kind: Literal["zero", "quadratic"] = Field("zero", description="Form of phi_k.")
    weight: float = Field(0.0, ge=0, description="Weight of the quadratic.")
    target: list[float] | None = Field(None, description="Target input of the quadratic; default zero.")


class CostConfig(Section):
    """psi_k(r) = 1/2 |r - r_d,k|^2 - lambda_k sum_i log(b_i - a_i^T r), lambda_k = lambda0 exp(-gamma k)."""

    phi: PhiConfig = Field(default_factory=PhiConfig, description="The input cost phi_k.")
    lambda0: float = Field(0.002, ge=0, description="Barrier weight at k = 0, in the map units of cost.units (m^2 when units is 1; the paper: 1 in image pixels, see docs/paper.md).")
    gamma: float = Field(0.002, ge=0, description="Decay rate of the barrier weight per sample (paper: 0.1; see docs/dynamics.md).")
    safety: float = Field(0.02, ge=0, description="Safety distance added to the vehicle half-size, metres.")
    barrier: bool = Field(True, description="Include the obstacle log-barrier.")
    units: float = Field(
        1.0, gt=0, description="Map units per metre in which psi_k is stated (1: metres; the paper's map: image "
        "pixels, camera.size / camera.extent). Algorithm 1 and u*_k with every length in these units are the "
        "metre problem with the barrier weight lambda_k / units^2 (docs/paper.md).")

class UcConfig(Section):
    """The input constraint set U_c: a box or a convex polygon."""

    kind: Literal["box", "polygon"] = Field("box", description="Shape of U_c.")
    lower: list[float] | None = Field(None, description="box: lower corner; default the workspace's.")
    upper: list[float] | None = Field(None, description="box: upper corner; default the workspace's.")
    vertices: list[Vec2] | None = Field(None, description="polygon: convex vertices (2-D inputs only).")

    @model_validator(mode="after")
    def _shape(self) -> "UcConfig":
        if self.kind == "box" and self.lower is not None and self.upper is not None:
            if len(self.lower) != len(self.upper):
                raise ValueError("lower and upper must have the same length")
            bad = [i for i, (lo, hi) in enumerate(zip(self.lower, self.upper)) if not lo <= hi]
            if bad:
                raise ValueError(f"U_c is empty: lower > upper in components {bad}")
        if self.kind == "polygon":
            if not self.vertices or len(self.vertices) < 3:
                raise ValueError("a polygon U_c needs at least 3 vertices")
            if _polygon_area(self.vertices) == 0.0 or not _is_convex(self.vertices):
                raise ValueError("U_c vertices must form a convex polygon with non-zero area and no repeated vertex")
        return self


class ScheduleConfig(Section):
    """When the active waypoint advances: on a timer or on arrival."""

    kind: Literal["time", "arrival"] = Field("time", description="Switching rule.")
    period: float = Field(6.0, gt=0, description="time: seconds per waypoint.")
    radius: float = Field(0.05, gt=0, description="arrival: distance that counts as arrived, metres.")


class ControllerConfig(Section):
    """Algorithm 1: u_k = Proj_Uc{u_{k-1} - eta (grad phi_k + H^T grad psi_k(x_hat_k))}; or your own controller."""

    kind: Literal["algorithm1", "python"] = Field(
        "algorithm1", description="The controller; 'python': the object controller.factory returns, with reset(E) "
        "and step(x_hat, k) -> u (runs that code; docs/api.md). Theorem 1 covers Algorithm 1 only.")
    factory: str | None = Field(
        None, description="python: 'package.module:function' called as factory(experiment, **params).")
    params: dict[str, Any] = Field(default_factory=dict, description="python: keyword arguments of controller.factory.")
    eta: float = Field(0.05, gt=0, description="Step size of the projected-gradient update (eta / tau = kappa / 4: critically damped).")
    Uc: UcConfig = Field(default_factory=UcConfig, description="Input constraint set.")
    u0: list[float] | None = Field(None, description="Initial input u_{-1}; default the start position.")
    schedule: ScheduleConfig = Field(default_factory=ScheduleConfig, description="Waypoint schedule.")

    _check_factory = field_validator("factory")(_factory_spec)

    @model_validator(mode="after")
    def _python(self) -> "ControllerConfig":
        if self.kind == "python" and self.factory is None:
            raise ValueError("a python controller needs controller.factory: 'package.module:function'")
        return self


class SimulationConfig(Section):
    """Sampling and integration of the closed loop."""

    tau: float = Field(0.05, gt=0, description="Sampling period, seconds.")
    horizon: int = Field(600, ge=1, description="Number of samples.")
    substeps: int = Field(4, ge=1, le=10_000, description="RK4 steps per sampling interval.")
    integrator: Literal["rk4", "scipy"] = Field("rk4", description="Integrator between samples.")
    episodes: int = Field(1, ge=1, description="Episodes simulated as one batch.")
    start_spread: Vec2 = Field(
        (0.02, 0.2), description="Spread of the initial conditions: position (metres) and heading (radians)."
    )

    @field_validator("start_spread")
    @classmethod
    def _spread_nonnegative(cls, v: Vec2) -> Vec2:
        if not all(x >= 0 for x in v):  # a uniform draw in +- spread: a negative width has no meaning
            raise ValueError(f"both spreads must be >= 0 (position metres, heading radians), got {list(v)}")
        return v
    log_images: bool = Field(True, description="Log the camera images to run.mcap.")
    image_encoding: Literal["raw", "png", "jpeg"] = Field(
        "png", description="How run.mcap stores the camera images: raw (foxglove.RawImage), png (lossless) or jpeg "
        "(quality 90; read_run gives the decoded, not the original, pixels) as foxglove.CompressedImage.")
    log_episodes: int = Field(4, ge=0, description="Episodes logged in full to run.mcap (0: all).")

    @model_validator(mode="after")
    def _arithmetic(self) -> "SimulationConfig":
        problems = numerics.time_problems(self.tau, self.horizon, self.substeps)
        if problems:
            raise ValueError("; ".join(problems))
        return self
