"""One experiment, built once: :class:`Experiment`.

``Experiment.from_config(cfg)`` builds every part a run needs from a validated config,
checking as it goes: the control loop (plant, cost, ``U_c``, ``u_{-1}``, waypoint schedule,
scene and free space; :class:`~percopt_cli.control.loop.ControlLoop`), the camera, the
estimator that ``perception.kind`` names, and -- on first use, because it compiles the
drawing kernels -- the renderer ``q(x)``. The closed loop, the sweep's points, the bounds'
derivation and the report start from it and take its parts; none of them goes back to
the raw config.

Random streams: ``SeedSequence(cfg.seed).spawn(4)``: initial conditions, rendering,
perception noise, spare (:data:`STREAM_INITIAL` ...).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from percopt_cli.control.loop import ControlLoop
from percopt_cli.core.config import ExperimentConfig
from percopt_cli.core.errors import SimulationError
from percopt_cli.core.plugins import call_factory, check_members
from percopt_cli.perception.estimators import Estimator, ExactEstimator, NoisyEstimator
from percopt_cli.world.camera import Camera

__all__ = ["Experiment", "make_estimator", "streams", "N_STREAMS", "STREAM_INITIAL", "STREAM_RENDER",
           "STREAM_NOISE", "STREAM_SPARE"]

# Children of SeedSequence(cfg.seed).spawn(N_STREAMS), by purpose.
N_STREAMS = 4
STREAM_INITIAL, STREAM_RENDER, STREAM_NOISE, STREAM_SPARE = range(N_STREAMS)


def streams(cfg: ExperimentConfig) -> list[np.random.SeedSequence]:
    """The run's independent random streams: ``SeedSequence(cfg.seed).spawn(N_STREAMS)``."""
    return np.random.SeedSequence(cfg.seed).spawn(N_STREAMS)


def make_estimator(cfg: ExperimentConfig, model_dir: Path | None = None) -> Estimator:
    """The estimator ``perception.kind`` names.

    ``exact``; ``noisy`` (seeded from ``cfg.seed``); ``network`` (``NetworkEstimator.load``:
    needs ``model_dir``, raises ModelError for a bad model); ``centroid``; ``python``
    (``perception.factory(cfg, **perception.params)``: runs the user's code).

    Raises
    ------
    SimulationError
        ``network`` without a model directory.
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
        return estimators.NetworkEstimator.load(Path(model_dir), cfg)
    if kind == "centroid":
        return estimators.CentroidEstimator.from_config(cfg)
    if kind == "python":
        est = call_factory(cfg.perception.factory, "perception.factory", cfg, **cfg.perception.params)
        check_members(est, ("estimate", "needs_images"), "perception.factory", "an Estimator (docs/api.md)")
        return est
    raise SimulationError(f"perception.kind: unknown estimator {kind!r}")


@dataclass(frozen=True)
class Experiment:
    """Everything a run needs, built once from a validated config.

    Attributes
    ----------
    config : the validated experiment file (kept for logs and provenance).
    loop : the control parts (:class:`~percopt_cli.control.loop.ControlLoop`).
    camera : the camera of ``q(x)``.
    model_dir : the model directory of a network estimator, if any.
    estimator : ``x_hat_k = estimator(zeta_k)`` (built on first use: a network loads torch).
    renderer : ``q(x)`` (built on first use: it compiles the drawing kernels).
    controller : your controller (``controller.kind: python``), else None: Algorithm 1.
    """

    config: ExperimentConfig
    loop: ControlLoop
    camera: Camera
    model_dir: Path | None = None
    given_estimator: Estimator | None = field(default=None, repr=False)

    @classmethod
    def from_config(cls, cfg: ExperimentConfig, *, model_dir: Path | None = None,
                    estimator: Estimator | None = None) -> Experiment:
        """Build the experiment's parts from ``cfg``.

        Parameters
        ----------
        cfg : the validated config.
        model_dir : the model directory (``perception.kind: network``).
        estimator : use this estimator instead of the one ``perception.kind`` names.

        Raises
        ------
        SimulationError
            Parts that do not fit together (one line each).
        """
        return cls(config=cfg, loop=ControlLoop.from_config(cfg), camera=Camera.from_config(cfg.camera),
                   model_dir=Path(model_dir) if model_dir is not None else None, given_estimator=estimator)

    @functools.cached_property
    def estimator(self) -> Estimator:
        """The estimator given to :meth:`from_config`, else the one ``perception.kind`` names (ModelError: bad model)."""
        if self.given_estimator is not None:
            return self.given_estimator
        return make_estimator(self.config, self.model_dir)

    def with_estimator(self, estimator: Estimator) -> Experiment:
        """The same experiment seen through another estimator (the perfect-state twin, say)."""
        twin = replace(self, given_estimator=estimator)
        for part in ("renderer", "controller"):
            if part in self.__dict__:
                twin.__dict__[part] = self.__dict__[part]  # built once, shared
        return twin

    @functools.cached_property
    def controller(self) -> Any:
        """None for Algorithm 1, else the object ``controller.factory`` returns (``controller.kind: python``;
        :mod:`percopt_cli.control.plugin`); built on first use, shared with :meth:`with_estimator`'s twin."""
        from percopt_cli.control.plugin import make_controller

        return make_controller(self)

    @functools.cached_property
    def renderer(self) -> Any:
        """``q(x)``: the renderer of the scene, camera and render sections (built on first use)."""
        from percopt_cli.imaging.render import Renderer

        return Renderer(self.loop.scene, self.camera, self.config.render)

    def streams(self) -> list[np.random.SeedSequence]:
        return streams(self.config)

    def initial_conditions(self, episodes: int) -> np.ndarray:
        """``(E, n)`` initial states from the config's seed (the initial-conditions stream)."""
        rng = np.random.default_rng(self.streams()[STREAM_INITIAL])
        return self.loop.initial_conditions(int(episodes), rng)
