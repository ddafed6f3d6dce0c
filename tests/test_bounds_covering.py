"""eps on a covering of the tube (bounds.eps.kind covering): Clopper-Pearson limits, the count, bad input."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import binomtest
from typer.testing import CliRunner

from percopt_cli.cli.main import app
from percopt_cli.control.bounds.covering import (
    clopper_pearson_upper,
    covering_states,
    renderings_needed,
    verify_eps,
)

CFG = Path(__file__).resolve().parents[1] / "configs" / "certified.yaml"


@pytest.mark.parametrize("x, n", [(0, 10), (0, 2995), (3, 1000), (17, 50), (50, 50)])
def test_clopper_pearson_matches_scipys_exact_interval(x, n):
    # scipy's two-sided exact interval at 1 - 2 alpha has the one-sided upper limit at 1 - alpha as its top.
    ref = binomtest(x, n).proportion_ci(confidence_level=0.9, method="exact").high
    assert float(clopper_pearson_upper(x, n, 0.95)) == pytest.approx(ref, rel=1e-9, abs=1e-12)


def test_renderings_needed_is_the_zero_failure_rule():
    n = renderings_needed(1e-3, 0.95)
    assert clopper_pearson_upper(0, n, 0.95) <= 1e-3 < clopper_pearson_upper(0, n - 1, 0.95)
    assert n == math.ceil(math.log(0.05) / math.log(1 - 1e-3))


class _Tube:
    balls = ((np.array([[0.0, 0.0], [0.1, 0.0]]), np.array([0.03, 0.03])),)


def test_the_covering_covers_the_tube_within_its_radius():
    spacing = 0.01
    st = covering_states(_Tube(), spacing, 2)
    assert st.shape[1] == 3 and set(np.round(st[:, 2], 6)) == {round(-math.pi / 2, 6), round(math.pi / 2, 6)}
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.03, 0.13, (4000, 2))
    inside = np.any(np.linalg.norm(pts[:, None] - _Tube.balls[0][0][None], axis=-1) <= 0.03, axis=1)
    d = np.min(np.linalg.norm(pts[inside][:, None] - st[None, :, :2], axis=-1), axis=1)
    assert d.max() <= spacing / math.sqrt(2) + 1e-12


def _estimator(bad_state: np.ndarray | None, p_bad: float, conf_bad: float = 1.0):
    def estimate(poses, rng):
        x = poses[:, :2].copy()
        conf = np.ones(len(poses))
        if bad_state is not None:
            at = np.all(np.isclose(poses, bad_state), axis=1) & (rng.random(len(poses)) < p_bad)
            x[at] += 0.5
            conf[at] = conf_bad
        return x, conf
    return estimate


def test_an_exact_estimator_is_verified_and_a_bad_state_is_named():
    st = covering_states(_Tube(), 0.01, 1)
    n = renderings_needed(0.01, 0.95)
    ok = verify_eps(_estimator(None, 0), st, eps=0.02, spacing=0.01, renderings=n, delta=0.01, confidence=0.95,
                    reject_below=0.5, rng=np.random.default_rng(1))
    assert ok.verified and ok.worst_failures == 0 and ok.max_accepted_error == 0
    bad = st[7]
    res = verify_eps(_estimator(bad, 0.05), st, eps=0.02, spacing=0.01, renderings=n, delta=0.01, confidence=0.95,
                     reject_below=0.5, rng=np.random.default_rng(1))
    assert not res.verified and np.allclose(res.worst_state, bad) and res.worst_failures > 0
    assert res.worst_upper == pytest.approx(float(clopper_pearson_upper(res.worst_failures, n, 0.95)))
    # The same gross errors with a low confidence are rejected by the gate: eps is over accepted estimates.
    gated = verify_eps(_estimator(bad, 0.05, conf_bad=0.1), st, eps=0.02, spacing=0.01, renderings=n, delta=0.01,
                       confidence=0.95, reject_below=0.5, rng=np.random.default_rng(1))
    assert gated.verified and gated.accepted_share < 1


def test_a_covering_too_small_or_too_coarse_is_bad_input_nothing_written(tmp_path):
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["bounds", str(CFG), "--derive", "--out", str(out),
                                   "--set", "perception.kind=noisy", "--set", "perception.noise=0.02",
                                   "--set", "bounds.eps.kind=covering", "--set", "bounds.constants.eps=0.02",
                                   "--set", "bounds.eps.delta=0.001", "--set", "bounds.eps.covering.renderings=300",
                                   "--set", "bounds.eps.covering.spacing=0.05"])
    assert res.exit_code == 2, res.output
    errors = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 2 and "Traceback" not in res.output
    assert "too few for delta = 0.001" in errors[0] and "it needs 2995" in errors[0]
    assert "too coarse" in errors[1]
    assert not out.exists()
