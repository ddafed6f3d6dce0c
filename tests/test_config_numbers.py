"""Numbers validated once, at the config: every float field is finite, and sums of valid fields do not overflow.

The walker below reads the schema itself (the pydantic models' annotations), so a float
field added later is covered by the test without anyone listing it.
"""

from __future__ import annotations

import copy
import math
import typing
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import BaseModel, ValidationError
from typer.testing import CliRunner

from percopt_cli.cli.main import app
from percopt_cli.core import numerics
from percopt_cli.core.config import ExperimentConfig, config_to_dict, load_config
from percopt_cli.core.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "roundabout.yaml"

ACCEPTS_NON_FINITE: set[str] = set()  # fields that say they accept NaN/inf (AllowInfNan(True)): none


def _strip(ann: Any) -> Any:
    while typing.get_origin(ann) is typing.Annotated:
        ann = typing.get_args(ann)[0]
    return ann


def _placements(ann: Any) -> list[tuple[tuple, Any, list]]:
    """Ways to put one non-finite float into a value of type ``ann``: ``(path inside the
    value, a value holding the marker NAN, variant tags)``; [] when no float is inside."""
    ann = _strip(ann)
    origin, args = typing.get_origin(ann), typing.get_args(ann)
    if ann is float:
        return [((), "NAN", [])]
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        out = []
        for name, f in ann.model_fields.items():
            for path, value, tags in _placements(f.annotation):
                out.append(((name, *path), (ann, name, value), tags))
        return out
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        out = []
        for a in args:
            if a is type(None):
                continue
            for path, value, tags in _placements(a):
                sa = _strip(a)
                tag = [sa.model_fields["kind"].default] if isinstance(sa, type) and issubclass(sa, BaseModel) \
                    and "kind" in sa.model_fields and len(args) > 2 else []
                out.append((path, value, tags + tag))
        return out
    if origin is tuple:
        out = []
        for i, a in enumerate(args):
            for path, value, tags in _placements(a):
                out.append(((i, *path), ("tuple", i, len(args), value), tags))
        return out
    if origin is list:
        return [((0, *path), ("list", value), tags) for path, value, tags in _placements(args[0])]
    return []  # int, str, bool, Literal, dict[str, Any] (a plugin's free-form params)


def _filler(ann: Any) -> Any:
    """A plain valid-looking value of ``ann`` (the rest of a tuple or list around the marker)."""
    ann = _strip(ann)
    if ann is float:
        return 0.5
    if typing.get_origin(ann) is tuple:
        return [_filler(a) for a in typing.get_args(ann)]
    return 0.5


def _build(value: Any, current: Any) -> Any:
    """The concrete value of a placement, reusing ``current`` (the default) where it has one."""
    if value == "NAN":
        return math.nan
    kind = value[0]
    if kind == "tuple":
        _, i, n, inner = value
        base = list(current) if isinstance(current, (list, tuple)) and len(current) == n else [0.5] * n
        base[i] = _build(inner, base[i])
        return base
    if kind == "list":
        base = copy.deepcopy(current) if isinstance(current, list) and current else [None]
        base[0] = _build(value[1], base[0])
        return base
    model, name, inner = value
    kind = model.model_fields["kind"].default if "kind" in model.model_fields else None
    same = isinstance(current, dict) and (kind is None or current.get("kind", kind) == kind)
    base = copy.deepcopy(current) if same else {}
    if kind is not None:
        base["kind"] = kind  # a union's variant (an obstacle kind): its own fields
    base[name] = _build(inner, base.get(name))
    return base


def float_fields() -> list[tuple[tuple, Any]]:
    """Every float leaf of the experiment schema: its path and a whole config with NaN there."""
    default = config_to_dict(ExperimentConfig())
    out = []
    for path, value, _ in _placements(ExperimentConfig):
        out.append((path, _build(value, default)))
    return out


FIELDS = float_fields()


def _label(path: tuple) -> str:
    return ".".join(str(p) for p in path)


def test_the_walker_finds_the_float_fields_of_every_section():
    paths = {_label(p) for p, _ in FIELDS}
    for expected in ("simulation.tau", "plant.kappa", "controller.schedule.period", "controller.schedule.radius",
                     "controller.eta", "bounds.constants.d1", "bounds.constants.eps", "scene.start.0",
                     "scene.roads.0.width", "scene.obstacles.0.radius", "camera.extent", "train.lr",
                     "train.split.2", "plant.A.0.0", "controller.Uc.vertices.0.1", "cost.phi.target.0",
                     "simulation.start_spread.1", "perception.noise", "scene.workspace.a.1"):
        assert expected in paths, expected
    assert len(FIELDS) >= 60


@pytest.mark.parametrize("path, data", FIELDS, ids=[_label(p) for p, _ in FIELDS])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
def test_every_float_field_rejects_non_finite_values(path, data, bad):
    if _label(path) in ACCEPTS_NON_FINITE:
        pytest.skip("this field says it accepts non-finite values")

    def put(node):
        if isinstance(node, float) and math.isnan(node):
            return bad
        if isinstance(node, dict):
            return {k: put(v) for k, v in node.items()}
        if isinstance(node, list):
            return [put(v) for v in node]
        return node

    with pytest.raises(ValidationError) as exc:
        ExperimentConfig.model_validate(put(data))
    locs = [tuple(p for p in e["loc"] if p not in ("disc", "polygon", "enclosure")) for e in exc.value.errors()
            if e["type"] == "finite_number"]
    assert tuple(path) in locs, exc.value.errors()


@pytest.mark.parametrize("setting, expect", [
    ("simulation.tau=.inf", "--set: simulation.tau: must be a finite number (got inf)"),
    ("plant.kappa=.inf", "--set: plant.kappa: must be a finite number (got inf)"),
    ("scene.start=[0, .nan, 0]", "--set: scene.start[1]: must be a finite number (got nan)"),
    ("bounds.constants.d1=-.inf", "--set: bounds.constants.d1: must be a finite number (got -inf)"),
])
def test_the_issues_settings_are_exit_2_with_one_line(tmp_path, setting, expect):
    res = CliRunner().invoke(app, ["simulate", str(CONFIG), "--out", str(tmp_path / "r"), "--set", setting])
    assert res.exit_code == 2
    assert res.stderr.strip().splitlines() == [f"error: {expect}"]
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ arithmetic of valid values


def problems(*sets: str) -> tuple[str, ...]:
    with pytest.raises(ConfigError) as exc:
        load_config(CONFIG, list(sets))
    return exc.value.problems


def test_sample_times_that_overflow_are_refused():
    (p,) = problems("simulation.tau=1e308", "simulation.horizon=600")
    assert "tau * horizon = 1e+308 * 600 overflows" in p
    (p,) = problems("simulation.horizon=10000000000000000", "simulation.substeps=10000")
    assert "horizon * substeps = 100,000,000,000,000,000,000 integration steps is more than 2^53" in p
    (p,) = problems("simulation.tau=5e-324", "simulation.substeps=4")
    assert "underflows to 0" in p
    (p,) = problems("controller.schedule.period=1e-310")
    assert "controller.schedule.period: 1e-310 s is too small for a run of 30 s" in p
    load_config(CONFIG, ["simulation.tau=1e300", "simulation.horizon=10", "controller.schedule.period=1e300",
                         "plant.kappa=1e-300"])  # large but representable: accepted


def test_rk4_gain_is_the_stability_polynomial():
    z = np.array([-2.785293563405282, -1.0, -0.1, 2.8j, -1 + 1j])
    R = np.polynomial.Polynomial([1, 1, 1 / 2, 1 / 6, 1 / 24])(z)
    np.testing.assert_allclose([numerics.rk4_gain(complex(v)) for v in z], np.abs(R), rtol=1e-12)
    assert numerics.rk4_gain(complex(-numerics.RK4_REAL_LIMIT)) == pytest.approx(1.0, abs=1e-12)


def _final_state(plant_cfg, x0, u, substeps: int, samples: int = 20) -> np.ndarray:
    from percopt_cli.control.plant import integrate_interval, make_plant

    plant = make_plant(plant_cfg)
    x = np.array([x0], dtype=float)
    with np.errstate(all="ignore"):
        for k in range(samples):
            x, _ = integrate_interval("rk4", plant, x, np.array([u], dtype=float), 0.05 * k, 0.05, substeps)
    return x[0]


def test_the_rk4_limit_is_where_the_integrator_itself_blows_up():
    """An LTI mode x' = -lam x: RK4 multiplies it by R(-lam h) per step, so just inside the
    limit it decays and just outside it grows, whatever the loop does; the config refuses
    exactly the second."""
    tau, substeps = 0.05, 4
    h = tau / substeps
    base = load_config(CONFIG).plant
    for factor, grows in ((0.95, False), (1.05, True)):
        lam = factor * numerics.RK4_REAL_LIMIT / h
        A = [[-lam, 0.0], [0.0, -1.0]]
        cfg = base.model_copy(update={"kind": "lti", "A": A, "B": [[1.0, 0.0], [0.0, 1.0]]})
        x = _final_state(cfg, [1.0, 0.0], [0.0, 0.0], substeps)
        expect = numerics.rk4_gain(complex(-lam * h)) ** (20 * substeps)  # the polynomial, independently
        assert abs(x[0]) == pytest.approx(expect, rel=1e-9)
        assert bool(abs(x[0]) > 1.0) is grows
        refused = numerics.rk4_problems("lti", 0.0, A, tau, substeps)
        assert bool(refused) is grows
    (p,) = refused
    assert "plant.A's fastest mode" in p and "raise simulation.substeps to 5 or more" in p


def test_a_unicycle_past_the_limit_is_refused_and_grows_in_its_first_sample():
    """Past RK4's limit the unicycle's path is chaotic from its second sample on (an RK4 stage
    overshoots the target and turns the heading: a 1e-12 m change of the start moves the
    distance after 2 samples from 0.56 to 1.02 m, and after 20 anywhere from 0.4 m to 1e6 m,
    with the CPU's vector instructions). So the test asserts the refusal, the calm path's
    convergence (an attractor: robust), and only the first sample's growth, whose rounding
    is amplified about a thousand times, far below its margin; it checks that itself."""
    h = 0.05 / 4
    limit = numerics.RK4_REAL_LIMIT / h  # its distance's rate is up to kappa (core/numerics.rk4_problems)
    unicycle = load_config(CONFIG).plant
    assert numerics.rk4_problems("unicycle", 0.9 * limit, None, 0.05, 4) == []
    assert numerics.rk4_problems("unicycle", 1.05 * limit, None, 0.05, 4)
    start = [-0.1, 0.0, 0.3]  # 0.1 m from the target (0, 0)
    calm = _final_state(unicycle.model_copy(update={"kappa": 0.9 * limit}), start, [0.0, 0.0], 4)
    assert np.hypot(*calm[:2]) < 1e-6
    wild = unicycle.model_copy(update={"kappa": 1.5 * limit})
    first = np.hypot(*_final_state(wild, start, [0.0, 0.0], 4, samples=1)[:2])
    nudged = np.hypot(*_final_state(wild, [-0.1 + 1e-12, 0.0, 0.3], [0.0, 0.0], 4, samples=1)[:2])
    assert abs(nudged - first) < 1e-6  # not chaotic yet: a 1e-12 change stays tiny
    assert first > 1.3 * 0.1  # 0.155 m: one sample moved it away from the target


def simulate_lines(tmp_path, *sets: str) -> tuple[int, list[str]]:
    res = CliRunner().invoke(app, ["simulate", str(CONFIG), "--out", str(tmp_path / "r"),
                                   *[a for s in sets for a in ("--set", s)]])
    assert list(tmp_path.iterdir()) == []
    return res.exit_code, res.stderr.strip().splitlines()


def test_simulate_refuses_a_plant_past_the_limit_before_it_starts(tmp_path):
    """The issue's plant.kappa=.inf, finite: it was 'diverged at the first sample', exit 1, as a verdict."""
    code, lines = simulate_lines(tmp_path, "plant.kappa=1e6")
    assert code == 2 and len(lines) == 1
    assert lines[0].startswith("error: plant.kappa = 1e+06 is past RK4's stability limit at the step tau / "
                               "substeps = 0.0125 s") and lines[0].endswith("lower plant.kappa")
    lti = ["plant.kind=lti", "plant.A=[[-400.0, 0.0], [0.0, -1.0]]", "plant.B=[[400.0, 0.0], [0.0, 1.0]]",
           "cost.barrier=false"]
    code, lines = simulate_lines(tmp_path, *lti)
    assert code == 2 and "plant.A's fastest mode |lambda| = 400/s is past RK4's stability limit" in lines[0]
    assert "raise simulation.substeps to 8 or more" in lines[0]
    load_config(CONFIG, ["plant.kappa=1e6"])  # the config itself is fine: bounds, config show, gen-data use it
    from percopt_cli.runs.experiment import Experiment
    from percopt_cli.runs.simulate import check_integrator

    check_integrator(Experiment.from_config(load_config(CONFIG, [*lti, "simulation.substeps=10"])))  # 400 h = 2
    check_integrator(Experiment.from_config(load_config(CONFIG, ["plant.kappa=1e6", "simulation.integrator=scipy"])))
