"""Your own controller in the loop: ``controller.kind: python`` and the protocol it follows.

A config names a factory ``controller.factory: 'package.module:function'``; the experiment
calls it once, as ``factory(experiment, **controller.params)`` (the built
:class:`~percopt_cli.runs.experiment.Experiment`: its ``loop`` has the plant, cost, ``U_c``,
schedule and scene), and the object it returns must have

- ``reset(episodes: int) -> None``: called at the start of every loop (the perception loop
  and its perfect-state twin each start from a reset), with the batch size ``E``;
- ``step(x_hat, k) -> u``: ``x_hat (E, 2)`` the estimated positions at sample ``k`` (a row
  is nan where the estimate is missing), ``u (E, m)`` the inputs, inside ``U_c``.

The loop around it is the one of Algorithm 1 (:mod:`percopt_cli.runs.simulate`): the same
images, estimator, hold rule, optimum and logs. Where the estimate is held, ``u_k =
u_{k-1}`` as for Algorithm 1; a *fault* is recorded where ``x_hat`` is outside ``F_k`` (the
barrier is undefined there), but the controller's ``u`` is applied: it decides what to do.
Theorem 1 (``percopt bounds``) is a statement about Algorithm 1 only.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from percopt_cli.core.errors import SimulationError
from percopt_cli.core.plugins import call_factory, check_members

__all__ = ["Controller", "PROTOCOL", "THEOREM_SCOPE", "make_controller", "reset_controller", "controller_step", "describe_uc",
           "uc_problem"]

THEOREM_SCOPE = ("controller.kind is python: Theorem 1 covers Algorithm 1 only; what follows is about Algorithm 1 "
                 "with this config's parameters, not about your controller")
"""What ``percopt bounds`` says, in one line, when the config names your controller."""

PROTOCOL = ("reset", "step")
"""The members a controller object must have."""

U_TOL = 1e-9
"""How far outside ``U_c`` an input may be (rounding) before it is refused; it is then projected."""


@runtime_checkable
class Controller(Protocol):
    """What ``controller.factory`` returns (module docstring)."""

    def reset(self, episodes: int) -> None: ...

    def step(self, x_hat: np.ndarray, k: int) -> np.ndarray: ...


def make_controller(exp: Any) -> Controller | None:
    """The controller ``controller.kind`` names: None for Algorithm 1 (``algorithm1``), else the factory's object.

    Raises ConfigError (one line) for a factory that does not import, fails, or returns an
    object that lacks a protocol member (named).
    """
    c = exp.config.controller
    if c.kind != "python":
        return None
    obj = call_factory(c.factory, "controller.factory", exp, **c.params)
    check_members(obj, PROTOCOL, "controller.factory", "a controller (reset, step; docs/api.md)")
    return obj


def reset_controller(controller: Any, episodes: int) -> None:
    """``controller.reset(episodes)``; whatever it raises is one SimulationError line."""
    try:
        controller.reset(int(episodes))
    except Exception as exc:  # noqa: BLE001 - the user's controller failed: one line naming it
        raise SimulationError(f"controller: reset({episodes}) raised {type(exc).__name__}: {exc}") from None


def describe_uc(uc: Any) -> str:
    """``U_c`` in words, for messages."""
    if hasattr(uc, "lower"):
        return f"U_c is the box lower {np.round(uc.lower, 6).tolist()}, upper {np.round(uc.upper, 6).tolist()}"
    return f"U_c is the polygon with vertices {np.round(uc.vertices, 6).tolist()}"


def uc_problem(uc: Any, u: np.ndarray, m: int, rows: int | None = None) -> str | None:
    """What is wrong with inputs ``u`` (``(rows, m)``, or ``(m,)`` when ``rows`` is None), else None."""
    want = (m,) if rows is None else (rows, m)
    if u.shape != want:
        return f"u has shape {list(u.shape)}; expected {list(want)}"
    flat = u.reshape(-1, m)
    if not np.all(np.isfinite(flat)):
        return "u is not finite"
    out = ~uc.contains(flat, tol=U_TOL)
    if np.any(out):
        return f"u = {np.round(flat[np.argmax(out)], 6).tolist()} is outside U_c: {describe_uc(uc)}"
    return None


def controller_step(controller: Any, loop: Any, u_prev: np.ndarray, x_hat: np.ndarray, k: int,
                    a_hat: np.ndarray, b_hat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(u (E, m), fault (E,))`` of a controller at sample ``k`` (:func:`percopt_cli.runs.simulate.act`'s hook).

    ``u`` is checked (shape, finite, inside ``U_c`` up to :data:`U_TOL`, then projected onto
    it); ``fault`` is True where ``x_hat`` is outside ``F_k`` (``a_hat``, ``b_hat``).

    Raises
    ------
    SimulationError
        The controller raised, or returned an input of the wrong shape, not finite or outside ``U_c``.
    """
    E, m = u_prev.shape
    try:
        u = np.asarray(controller.step(x_hat.copy(), k), dtype=np.float64)
    except Exception as exc:  # noqa: BLE001 - the user's controller failed: one line naming it
        raise SimulationError(f"controller: step(x_hat, {k}) raised {type(exc).__name__}: {exc}") from None
    problem = uc_problem(loop.uc, u, m, rows=E)
    if problem is not None:
        raise SimulationError(f"controller: step(x_hat, {k}) returned an input the loop cannot apply: {problem}")
    fault = ~loop.cost.psi.defined(x_hat, a_hat, b_hat)
    return loop.uc.project(u), fault
