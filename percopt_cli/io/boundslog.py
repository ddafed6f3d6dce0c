"""``bounds.mcap``: Theorem 1's report as MCAP, on the same time axis as ``run.mcap`` (docs/theory.md).

Written by ``percopt bounds`` beside the run (``--log``) or in ``--out DIR``:

=================================  ======================  ==============================================
topic / record                     schema                  content
=================================  ======================  ==============================================
metadata ``percopt.bounds``        --                      format, version, config_yaml, run (the log's
                                                           path), variant, verdicts, constants (value and
                                                           source), conditions, eps, region, violations,
                                                           run constants, tightness, dense checks
``/bounds/NAME``                   percopt.Bound (JSON)    the bound ``NAME`` at each sample time t_k:
                                                           ``bound``, ``between`` (on ``[t_k, t_k+1)``)
``/bounds/episode_E/NAME``         percopt.Bound (JSON)    an a posteriori bound of episode ``E``
``/bounds/simulated``              percopt.BoundZ (JSON)   the largest simulated ``|z_k|`` over episodes
=================================  ======================  ==============================================

``NAME`` is ``printed``, ``corrected`` or ``tight`` (a priori), ``scheduled`` (a priori, the
tight recursion driven by a time schedule's drift), ``run_corrected`` / ``run_tight`` (the
constants of the region the run visited) and ``a_posteriori`` (the recursion with the drift and
perception error the run measured; ``/bounds/a_posteriori`` is the largest over episodes). Log times are ``EPOCH_NS + round(t_k * 1e9)``, as in ``run.mcap``,
so Foxglove's Plot panel draws ``/episode_0/metrics.z_norm`` and ``/bounds/tight.bound`` on one
axis when both files are open. The file is written atomically and holds no wall-clock value.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from percopt_cli import __version__
from percopt_cli.control.bounds.region import RunArrays
from percopt_cli.core.atomic import atomic_file
from percopt_cli.core.errors import DataError, PercoptError
from percopt_cli.io.runlog import EPOCH_NS, RunLog

__all__ = ["BOUNDS_FILE", "read_log", "run_arrays", "write_bounds", "read_bounds", "BoundsLog"]

BOUNDS_FILE = "bounds.mcap"
FORMAT_VERSION = 1

def read_log(path: Path) -> RunLog:
    """The run log of ``percopt simulate``; DataError for a file that is not a percopt run."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file; --log takes RUN_DIR/run.mcap written by percopt simulate")
    from percopt_cli.io.runlog import read_run

    try:
        return read_run(path)
    except PercoptError:
        raise
    except Exception as exc:  # noqa: BLE001 - any parser failure means: not a percopt run
        raise DataError(f"{path}: not a percopt run log ({exc.__class__.__name__}: {exc})") from None


_N = {"type": ["number", "null"]}
_SCHEMAS = {
    "percopt.Bound": {"title": "percopt.Bound", "type": "object",
                      "description": "A bound on |z_k| of Theorem 1 at sample k (null: no bound there).",
                      "properties": {"k": {"type": "integer", "description": "sample index"},
                                     "t": {"type": "number", "description": "sample time, seconds"},
                                     "bound": {**_N, "description": "bound on |z_k|"},
                                     "between": {**_N, "description": "bound on |z(t)| for t in [t_k, t_k+1)"}},
                      "required": ["k", "t", "bound", "between"]},
    "percopt.BoundZ": {"title": "percopt.BoundZ", "type": "object",
                       "description": "The simulated |z_k| the bounds are checked against.",
                       "properties": {"k": {"type": "integer", "description": "sample index"},
                                      "t": {"type": "number", "description": "sample time, seconds"},
                                      "z_max": {**_N, "description": "largest |z_k| over episodes"}},
                       "required": ["k", "t", "z_max"]},
}


def run_arrays(path: Path, log: RunLog) -> tuple[RunArrays, np.ndarray]:
    """The perception loop of a read run as :class:`RunArrays`, and ``x*_k (E, K1, n)``.

    Raises DataError (exit 2) for a run without the optimal trajectory ``u*_k`` or ``|z_k|``.
    """
    tr = log.run.perception
    if tr.z_norm is None or not np.isfinite(tr.z_norm).any():
        raise DataError(f"{path}: has no |z_k| (metrics z_norm); --log needs a run.mcap written by percopt simulate")
    u = None if tr.u_star is None else np.asarray(tr.u_star, dtype=np.float64)
    if u is None or u.shape[:2] != tr.z_norm.shape or not np.isfinite(u).any():
        raise DataError(f"{path}: lacks the optimal trajectory u*_k; --log needs a run.mcap written by percopt simulate")
    ok = tr.optimum_ok if tr.optimum_ok is not None else np.isfinite(u).all(axis=-1)
    arrays = RunArrays(t=tr.t, r=tr.r, x_hat=tr.x_hat, u=tr.u, u_star=u, z_norm=tr.z_norm, waypoint=tr.waypoint,
                       alive=tr.alive, fault=tr.fault, optimum_ok=ok, lam=tr.lambda_k,
                       dense_t=tr.dense_t, dense_x=tr.dense_x)
    return arrays, np.asarray(tr.x_star, dtype=np.float64)


def _num(v: Any) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if np.isfinite(v) else None


def _register(w: McapWriter, schemas: dict, name: str) -> int:
    if name not in schemas:
        schemas[name] = w.register_schema(name=name, encoding="jsonschema",
                                          data=json.dumps(_SCHEMAS[name], separators=(",", ":")).encode())
    return schemas[name]


def write_bounds(path: Path, *, meta: dict[str, Any], t: np.ndarray, sequences: dict[str, np.ndarray],
                 betas: dict[str, float], z_max: np.ndarray | None = None,
                 per_episode: dict[str, np.ndarray] | None = None, episodes: int = 0) -> Path:
    """Write ``bounds.mcap`` (atomically): ``meta`` as the ``percopt.bounds`` record, one topic per sequence.

    ``sequences`` maps a name to ``(K1,)``; ``betas`` gives each name's between-samples term;
    ``per_episode`` maps a name to ``(E, K1)``, written for the first ``episodes`` episodes.
    """
    path = Path(path)
    record = {"format": str(FORMAT_VERSION), "version": __version__, "epoch_ns": str(EPOCH_NS)}
    record.update({k: v if isinstance(v, str) else json.dumps(v, allow_nan=False, sort_keys=True)
                   for k, v in meta.items()})
    ns = [EPOCH_NS + int(round(float(tk) * 1e9)) for tk in t]
    with atomic_file(path) as tmp, open(tmp, "wb") as fh:
        w = McapWriter(fh, chunk_size=1 << 18, compression=CompressionType.ZSTD, enable_crcs=True)
        w.start(profile="", library=f"percopt {__version__}")
        w.add_metadata("percopt.bounds", record)
        schemas: dict[str, int] = {}
        channels = []
        for name, seq in sequences.items():
            channels.append((f"/bounds/{name}", seq, betas.get(name, 0.0)))
        for name, arr in (per_episode or {}).items():
            for e in range(min(episodes, arr.shape[0])):
                channels.append((f"/bounds/episode_{e}/{name}", arr[e], betas.get(name, 0.0)))
        ids = [w.register_channel(topic=top, message_encoding="json", schema_id=_register(w, schemas, "percopt.Bound"))
               for top, _, _ in channels]
        zid = None if z_max is None else w.register_channel(
            topic="/bounds/simulated", message_encoding="json", schema_id=_register(w, schemas, "percopt.BoundZ"))
        for k, stamp in enumerate(ns):
            for cid, (_, seq, beta) in zip(ids, channels, strict=True):
                b = _num(seq[k]) if k < seq.shape[0] else None
                rec = {"k": k, "t": float(t[k]), "bound": b, "between": None if b is None else b + beta}
                w.add_message(cid, log_time=stamp, publish_time=stamp, data=json.dumps(rec, separators=(",", ":")).encode())
            if zid is not None:
                rec = {"k": k, "t": float(t[k]), "z_max": _num(z_max[k])}
                w.add_message(zid, log_time=stamp, publish_time=stamp, data=json.dumps(rec, separators=(",", ":")).encode())
        w.finish()
    return path


class BoundsLog(dict):
    """What :func:`read_bounds` gives back: ``meta`` (decoded), ``t`` and ``sequences`` (name -> array)."""


def read_bounds(path: Path) -> BoundsLog:
    """Read ``bounds.mcap`` back: the metadata (JSON values decoded) and every sequence (``/bounds/...``).

    Raises DataError for a file that is not a percopt bounds file or is damaged.
    """
    path = Path(path)
    meta: dict[str, Any] | None = None
    seqs: dict[str, dict[int, float]] = {}
    times: dict[int, float] = {}
    try:
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            for rec in reader.iter_metadata():
                if rec.name == "percopt.bounds":
                    meta = dict(rec.metadata)
            for _schema, channel, msg in reader.iter_messages():
                d = json.loads(msg.data)
                name = channel.topic[len("/bounds/"):]
                key = "bound" if "bound" in d else "z_max"
                seqs.setdefault(name, {})[int(d["k"])] = np.nan if d[key] is None else float(d[key])
                times[int(d["k"])] = float(d["t"])
    except Exception as exc:  # noqa: BLE001 - any parser failure: not a readable bounds file
        raise DataError(f"{path}: not a readable percopt bounds file ({type(exc).__name__}: {exc})") from None
    if meta is None:
        raise DataError(f"{path}: an MCAP file but not percopt bounds (no 'percopt.bounds' metadata record)")
    decoded: dict[str, Any] = {}
    for k, v in meta.items():
        try:
            decoded[k] = json.loads(v) if k not in ("version", "config_yaml", "run") else v
        except json.JSONDecodeError:
            decoded[k] = v
    K1 = len(times)
    t = np.array([times[k] for k in range(K1)]) if K1 else np.zeros(0)
    arrays = {n: np.array([v.get(k, np.nan) for k in range(K1)]) for n, v in seqs.items()}
    return BoundsLog(meta=decoded, t=t, sequences=arrays)
