"""The layout of run.mcap shared by its writer and its reader: versions, topics, times, JSON schemas.

Format versions: 1 packed ``/episodes`` as base64 strings inside JSON (``percopt.Batch``
as JSON; still read), 2 writes it as protobuf (:mod:`percopt_cli.io.records`) and adds
``held``/``confidence``, the vehicle bodies, the estimate markers and ``/poses``.
"""

from __future__ import annotations

import json

from google.protobuf.timestamp_pb2 import Timestamp

__all__ = ["EPOCH_NS", "FORMAT_VERSION", "LOOPS", "JSON_SCHEMAS", "V1_BATCH_FIELDS", "topic", "frame", "time_ns",
           "stamp"]

#: 2023-01-01T00:00:00Z in nanoseconds: log time of sample ``t = 0``.
EPOCH_NS = 1_672_531_200 * 1_000_000_000
#: Version of the run-file layout (topics, records, metadata keys).
FORMAT_VERSION = 2
LOOPS = ("perception", "oracle")
PREFIX = {"perception": "", "oracle": "/oracle"}


def topic(label: str, episode: int | None, name: str) -> str:
    """Topic of a loop's record: ``topic('oracle', 0, 'pose') == '/oracle/episode_0/pose'``.

    ``episode=None`` gives the loop's all-episode topics (``/episodes``, ``/oracle/poses``).
    """
    prefix = PREFIX[label]
    if episode is None:
        return f"{prefix}/{name}"
    return f"{prefix}/episode_{episode}/{name}"


def frame(label: str, episode: int) -> str:
    """The vehicle's frame: ``episode_E/vehicle`` (``oracle/episode_E/vehicle`` for the twin)."""
    return f"{PREFIX[label].lstrip('/') + '/' if PREFIX[label] else ''}episode_{episode}/vehicle"


def time_ns(t: float) -> int:
    """Log time of simulated time ``t``: ``EPOCH_NS + round(t * 1e9)``."""
    return EPOCH_NS + int(round(float(t) * 1e9))


def stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


_ARRAY = {"type": "array", "items": {"type": "number"}}
_N = {"type": "number"}
_I = {"type": "integer"}
_B = {"type": "boolean"}


def _schema(title: str, description: str, fields: dict[str, tuple[dict, str]]) -> bytes:
    props = {name: {**typ, "description": desc} for name, (typ, desc) in fields.items()}
    doc = {"title": title, "description": description, "type": "object", "properties": props,
           "required": list(fields)}
    return json.dumps(doc, separators=(",", ":")).encode()


#: JSON schemas of percopt's per-episode records (flat: one plain type per field; ``null``
#: stands for a value that is not finite, e.g. after a divergence).
JSON_SCHEMAS: dict[str, bytes] = {
    "percopt.Control": _schema(
        "percopt.Control",
        "Algorithm 1 at sample k of one episode: u_k = Proj_Uc{u_{k-1} - eta (grad phi_k + H^T grad psi_k(x_hat_k))}.",
        {
            "k": (_I, "sample index"),
            "t": (_N, "sample time k tau, seconds"),
            "u": (_ARRAY, "input u_k held on [t_k, t_k+1)"),
            "u_star": (_ARRAY, "optimal input u*_k"),
            "x_star": (_ARRAY, "optimal state x*_k = h(u*_k, w_k)"),
            "r_star": (_ARRAY, "position of the optimum r*_k, metres"),
            "lambda_k": (_N, "barrier weight lambda_k"),
            "waypoint": (_I, "index of the active waypoint"),
            "halfplanes": (_ARRAY, "free-space half-planes a_1, a_2, b per obstacle, row-major (n_obs, 3)"),
        },
    ),
    "percopt.Metrics": _schema(
        "percopt.Metrics",
        "Errors of one episode at sample k.",
        {
            "k": (_I, "sample index"),
            "t": (_N, "sample time, seconds"),
            "z_norm": (_N, "|z_k| = |(x_k - x*_k, u_k - u*_k)|"),
            "r_err": (_N, "|r_k - r*_k|, metres"),
            "perception_error": (_N, "|x_hat_k - r_k|, metres"),
            "clearance": (_ARRAY, "signed clearance of the true position to each obstacle, metres"),
            "min_clearance": (_N, "smallest clearance, metres"),
            "fault": (_B, "the controller skipped the step at this sample"),
            "faults": (_I, "faults so far in this episode"),
            "held": (_B, "the step was held: the estimator's confidence was below perception.reject_below, "
                         "or the motion gate rejected the estimate"),
            "confidence": (_N, "the estimator's confidence in x_hat_k (null: it gives none)"),
            "gated": (_B, "the step was held by the motion gate: the estimate moved farther than the plant can"),
            "alive": (_B, "the episode is still running"),
        },
    ),
}

#: Format 1's packed arrays of a JSON ``percopt.Batch``: name -> (numpy dtype, shape after E).
V1_BATCH_FIELDS: dict[str, tuple[str, str]] = {
    "x": ("<f8", "(E, n)"), "r": ("<f8", "(E, 2)"), "x_hat": ("<f8", "(E, 2)"), "u": ("<f8", "(E, m)"),
    "u_star": ("<f8", "(E, m)"), "x_star": ("<f8", "(E, n)"), "r_star": ("<f8", "(E, 2)"),
    "z_norm": ("<f8", "(E,)"), "r_err": ("<f8", "(E,)"), "waypoint": ("<i4", "(E,)"), "fault": ("|b1", "(E,)"),
    "clearance": ("<f8", "(E, n_obs)"), "alive": ("|b1", "(E,)"), "optimum_ok": ("|b1", "(E,)"),
}
