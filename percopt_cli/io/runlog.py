"""Write and read closed-loop runs as MCAP (DESIGN.md section 6).

A run file holds both loops of :class:`percopt_cli.runs.simulate.RunResult`: the loop with
perception under ``/episode_E/...`` and its perfect-state twin under
``/oracle/episode_E/...``. Foxglove's well-known protobuf types
(``foxglove-schemas-protobuf``, schemas registered with ``mcap-protobuf-support``) make a
run open in Foxglove with a 3D scene, the camera and plots; percopt's own records are
JSON with flat JSON schemas (no ``$ref``, no ``anyOf``, one plain ``type`` per field).

Topics (``P`` is ``""`` for the loop with perception and ``"/oracle"`` for the twin):

============================  =========================  ===========================================
topic                         schema                     content
============================  =========================  ===========================================
``/tf``                       foxglove.FrameTransforms   ``map -> [oracle/]episode_E/vehicle``
``/scene``                    foxglove.SceneUpdate       road, obstacles, waypoints; half-planes
``P/episode_E/pose``          foxglove.PoseInFrame       true pose (a, b, theta)
``P/episode_E/pose_estimate`` foxglove.PoseInFrame       estimated position x_hat_k
``P/episode_E/camera``        foxglove.RawImage (rgb8)   image the controller saw (when kept)
``P/episode_E/control``       percopt.Control (JSON)     u_k, u*_k, x*_k, r*_k, lambda_k, waypoint
``P/episode_E/metrics``       percopt.Metrics (JSON)     |z_k|, |r - r*|, |x_hat - r|, clearance
``P/episodes``                percopt.Batch (JSON)       every episode at sample k, compactly
============================  =========================  ===========================================

The per-episode topics exist for the first ``simulation.log_episodes`` episodes (0: all);
``P/episodes`` carries every episode and is what :func:`read_run` rebuilds the
trajectories from, so the figures and ``summary.json`` can be redrawn from the file
alone. Log times are ``EPOCH_NS + round(t * 1e9)``: a fixed epoch plus simulated time,
and nothing else in the file depends on the wall clock, so the same run gives the same
bytes.
"""

from __future__ import annotations

import base64
import io
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CylinderPrimitive_pb2 import CylinderPrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.records import Attachment, Channel, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.schema import register_schema

from percopt_cli import __version__
from percopt_cli.core.atomic import atomic_file
from percopt_cli.core.config import ExperimentConfig, config_to_yaml
from percopt_cli.core.errors import DataError
from percopt_cli.runs.simulate import RunResult, Trajectory
from percopt_cli.world.scene import Scene

__all__ = [
    "EPOCH_NS",
    "FORMAT_VERSION",
    "RunLog",
    "RunWriter",
    "read_run",
    "write_run",
    "topic",
]

#: 2023-01-01T00:00:00Z in nanoseconds: log time of sample ``t = 0``.
EPOCH_NS = 1_672_531_200 * 1_000_000_000
#: Version of the run-file layout (topics, records, metadata keys).
FORMAT_VERSION = 1
LOOPS = ("perception", "oracle")
_PREFIX = {"perception": "", "oracle": "/oracle"}

_ARRAY = {"type": "array", "items": {"type": "number"}}


def _schema(title: str, description: str, fields: dict[str, tuple[dict, str]]) -> bytes:
    props = {name: {**typ, "description": desc} for name, (typ, desc) in fields.items()}
    doc = {"title": title, "description": description, "type": "object", "properties": props,
           "required": list(fields)}
    return json.dumps(doc, separators=(",", ":")).encode()


_B64 = {"type": "string", "contentEncoding": "base64"}

#: Packed arrays of a percopt.Batch record: name -> (numpy dtype, shape after E).
BATCH_FIELDS: dict[str, tuple[str, str]] = {
    "x": ("<f8", "(E, n)"), "r": ("<f8", "(E, 2)"), "x_hat": ("<f8", "(E, 2)"), "u": ("<f8", "(E, m)"),
    "u_star": ("<f8", "(E, m)"), "x_star": ("<f8", "(E, n)"), "r_star": ("<f8", "(E, 2)"),
    "z_norm": ("<f8", "(E,)"), "r_err": ("<f8", "(E,)"), "waypoint": ("<i4", "(E,)"), "fault": ("|b1", "(E,)"),
    "clearance": ("<f8", "(E, n_obs)"), "alive": ("|b1", "(E,)"), "optimum_ok": ("|b1", "(E,)"),
}

_N = {"type": "number"}
_I = {"type": "integer"}
_B = {"type": "boolean"}

#: JSON schemas of percopt's records (flat: one plain type per field; ``null`` stands
#: for a value that is not finite, e.g. after a divergence).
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
            "alive": (_B, "the episode is still running"),
        },
    ),
    "percopt.Batch": _schema(
        "percopt.Batch",
        "Every episode of one loop at sample k, packed: each array field is the base64 of the "
        "little-endian bytes of a row-major (E, dim) array (f8: float64, i4: int32, b1: bool as one byte).",
        {
            "k": (_I, "sample index"),
            "t": (_N, "sample time, seconds"),
            "lambda_k": (_N, "barrier weight lambda_k"),
            "episodes": (_I, "number of episodes E"),
            **{name: (_B64, f"{what}; {BATCH_FIELDS[name][0]} {BATCH_FIELDS[name][1]}")
               for name, what in (
                   ("x", "plant state x_k"), ("r", "position r_k, metres"), ("x_hat", "estimated position"),
                   ("u", "input u_k"), ("u_star", "optimal input u*_k"), ("x_star", "optimal state x*_k"),
                   ("r_star", "optimal position r*_k"), ("z_norm", "|z_k|"), ("r_err", "|r_k - r*_k|"),
                   ("waypoint", "active waypoint"), ("fault", "step skipped"),
                   ("clearance", "signed clearance per obstacle"), ("alive", "episode still running"),
                   ("optimum_ok", "the optimum u*_k was found (false: infeasible sample)"))},
        },
    ),
}


def topic(label: str, episode: int | None, name: str) -> str:
    """Topic of a loop's record: ``topic('oracle', 0, 'pose') == '/oracle/episode_0/pose'``.

    ``episode=None`` gives the loop's batch topic (``/episodes``, ``/oracle/episodes``).
    """
    prefix = _PREFIX[label]
    if episode is None:
        return f"{prefix}/{name}"
    return f"{prefix}/episode_{episode}/{name}"


def _frame(label: str, episode: int) -> str:
    return f"{_PREFIX[label].lstrip('/') + '/' if _PREFIX[label] else ''}episode_{episode}/vehicle"


def _time_ns(t: float) -> int:
    return EPOCH_NS + int(round(float(t) * 1e9))


def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def _jsonable(a: np.ndarray) -> list:
    """Nested list of ``a`` with non-finite floats as None (JSON has no NaN)."""
    a = np.asarray(a)
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        obj = a.astype(object)
        obj[~np.isfinite(a)] = None
        return obj.tolist()
    return a.tolist()


def _pack(a: np.ndarray, dtype: str) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=dtype).tobytes()).decode("ascii")


def _unpack(text: str, dtype: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(text, validate=True), dtype=dtype)


def _num(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def _npy_load(data: bytes) -> np.ndarray:
    return np.lib.format.read_array(io.BytesIO(data), allow_pickle=False)


_WHITE = Color(r=1.0, g=1.0, b=1.0, a=1.0)
_ROAD = Color(r=0.45, g=0.45, b=0.45, a=1.0)
_OBST = Color(r=0.2, g=0.55, b=0.2, a=0.8)
_WAYPOINT = Color(r=0.9, g=0.1, b=0.1, a=1.0)
_HALFPLANE = {"perception": Color(r=0.1, g=0.4, b=1.0, a=0.9), "oracle": Color(r=1.0, g=0.8, b=0.0, a=0.9)}


def _p3(a: float, b: float, z: float = 0.0) -> Point3:
    return Point3(x=float(a), y=float(b), z=z)


def _quat(theta: float) -> Quaternion:
    """Rotation by ``theta`` about the world z axis (the map is the a-b plane)."""
    if not math.isfinite(theta):
        theta = 0.0
    return Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def _theta(q: Quaternion) -> float:
    return 2.0 * math.atan2(q.z, q.w)


# --------------------------------------------------------------------------- writer


class RunWriter:
    """Stream a run into an MCAP file; a context manager (``with RunWriter(...) as w:``).

    Schemas and channels are registered once, on first use; chunks (256 KiB by default,
    zstd) are written as they fill, so memory stays flat however long the run. Leaving
    the block by an exception closes the file without its summary: it then reads as
    truncated, never as complete (write it inside :func:`percopt_cli.core.atomic.atomic_dir`
    or :func:`atomic_file` so it does not even look present).

    Parameters
    ----------
    path : output file.
    config : the resolved experiment (stored as YAML in the ``percopt`` metadata record
        and as the ``config.yaml`` attachment).
    seed : the root seed of the run.
    episodes, samples : ``E`` and ``K + 1`` of the run.
    state_dim, input_dim, n_obs : ``n``, ``m`` and the number of obstacles.
    full_episodes : how many leading episodes get the per-episode topics.
    model_hash : SHA-256 of the perception model, if any.
    chunk_size : bytes per chunk before compression.
    """

    def __init__(
        self,
        path: str | Path,
        config: ExperimentConfig,
        seed: int,
        *,
        episodes: int,
        samples: int,
        state_dim: int,
        input_dim: int,
        n_obs: int,
        full_episodes: int,
        model_hash: str | None = None,
        chunk_size: int = 1 << 18,
    ) -> None:
        self.path = Path(path)
        self.config = config
        self.seed = int(seed)
        self.episodes = int(episodes)
        self.samples = int(samples)
        self.state_dim = int(state_dim)
        self.input_dim = int(input_dim)
        self.n_obs = int(n_obs)
        self.full_episodes = int(min(full_episodes, episodes))
        self.model_hash = model_hash
        self._chunk_size = chunk_size
        self._file: Any = None
        self._writer: McapWriter | None = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._faults: dict[str, np.ndarray] = {}
        self._finished = False
        self._scene = Scene.from_config(config.scene)
        self._heading = config.plant.kind == "unicycle"  # x[:, 2] is the heading theta
        self._moving = any(any(v != 0.0 for v in obs.velocity) for obs in config.scene.obstacles)

    # ------------------------------------------------------------- context

    def __enter__(self) -> "RunWriter":
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in __exit__
        self._writer = McapWriter(
            self._file,
            chunk_size=self._chunk_size,
            compression=CompressionType.ZSTD,
            enable_crcs=True,
            enable_data_crcs=True,
        )
        self._writer.start(profile="", library=f"percopt {__version__}")
        cfg_yaml = config_to_yaml(self.config)
        self._writer.add_metadata(
            "percopt",
            {
                "format": str(FORMAT_VERSION),
                "version": __version__,
                "config_yaml": cfg_yaml,
                "seed": str(self.seed),
                "model_hash": self.model_hash or "",
                "episodes": str(self.episodes),
                "samples": str(self.samples),
                "state_dim": str(self.state_dim),
                "input_dim": str(self.input_dim),
                "n_obs": str(self.n_obs),
                "full_episodes": str(self.full_episodes),
                "epoch_ns": str(EPOCH_NS),
            },
        )
        self._writer.add_attachment(EPOCH_NS, EPOCH_NS, "config.yaml", "application/yaml", cfg_yaml.encode())
        self._write_static_scene()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None and not self._finished:
                raise RuntimeError("RunWriter.finish() was not called before leaving the block")
        finally:
            if self._file is not None:
                self._file.close()
                self._file = None

    # ------------------------------------------------------------- channels

    def _channel(self, name: str, schema: str, proto: Any = None) -> int:
        ch = self._channels.get(name)
        if ch is not None:
            return ch
        assert self._writer is not None
        sid = self._schemas.get(schema)
        if sid is None:
            if proto is not None:
                sid = register_schema(self._writer, proto)
            else:
                sid = self._writer.register_schema(name=schema, encoding="jsonschema", data=JSON_SCHEMAS[schema])
            self._schemas[schema] = sid
        ch = self._writer.register_channel(topic=name, message_encoding="protobuf" if proto else "json",
                                           schema_id=sid)
        self._channels[name] = ch
        return ch

    def _proto(self, name: str, msg: Any, ns: int) -> None:
        ch = self._channel(name, type(msg).DESCRIPTOR.full_name, type(msg))
        self._writer.add_message(channel_id=ch, log_time=ns, publish_time=ns, data=msg.SerializeToString())

    def _json(self, name: str, schema: str, record: dict, ns: int) -> None:
        ch = self._channel(name, schema)
        data = json.dumps(record, separators=(",", ":"), allow_nan=False).encode()
        self._writer.add_message(channel_id=ch, log_time=ns, publish_time=ns, data=data)

    # ------------------------------------------------------------- scene

    def _obstacle_entity(self, t: float, ns: int) -> SceneEntity:
        cyl, lines = [], []
        for obs in self._scene.obstacle_arrays(t):
            if obs["kind"] == "disc":
                c, r = obs["center"], float(obs["radius"])
                cyl.append(CylinderPrimitive(
                    pose=Pose(position=Vector3(x=float(c[0]), y=float(c[1]), z=0.0), orientation=_quat(0.0)),
                    size=Vector3(x=2 * r, y=2 * r, z=0.01), bottom_scale=1.0, top_scale=1.0, color=_OBST))
            else:
                v = obs["vertices"]
                pts = [_p3(p[0], p[1], 0.01) for p in v] + [_p3(v[0][0], v[0][1], 0.01)]
                lines.append(LinePrimitive(type=LinePrimitive.LINE_STRIP, thickness=0.01, scale_invariant=False,
                                           points=pts, color=_OBST, pose=Pose(orientation=_quat(0.0))))
        return SceneEntity(timestamp=_stamp(ns), frame_id="map", id="obstacles", cylinders=cyl, lines=lines)

    def _write_static_scene(self) -> None:
        cfg = self.config.scene
        ns = EPOCH_NS
        ident = Pose(orientation=_quat(0.0))
        roads = [
            LinePrimitive(type=LinePrimitive.LINE_STRIP, thickness=float(road.width), scale_invariant=False,
                          points=[_p3(p[0], p[1], -0.01) for p in road.points], color=_ROAD, pose=ident)
            for road in cfg.roads
        ]
        if cfg.roundabout is not None:
            ring = cfg.roundabout
            mid = 0.5 * (ring.island_radius + ring.outer_radius)
            ang = np.linspace(0.0, 2 * np.pi, 97)
            roads.append(LinePrimitive(
                type=LinePrimitive.LINE_STRIP, thickness=float(ring.outer_radius - ring.island_radius),
                scale_invariant=False, color=_ROAD, pose=ident,
                points=[_p3(ring.center[0] + mid * math.cos(a), ring.center[1] + mid * math.sin(a), -0.01)
                        for a in ang]))
        spheres = [SpherePrimitive(pose=Pose(position=Vector3(x=float(w[0]), y=float(w[1]), z=0.02),
                                             orientation=_quat(0.0)),
                                   size=Vector3(x=0.04, y=0.04, z=0.04), color=_WAYPOINT) for w in cfg.waypoints]
        texts = [TextPrimitive(pose=Pose(position=Vector3(x=float(w[0]), y=float(w[1]) + 0.04, z=0.05),
                                         orientation=_quat(0.0)),
                               billboard=True, font_size=14.0, scale_invariant=True, color=_WHITE, text=f"r_d,{i}")
                 for i, w in enumerate(cfg.waypoints)]
        update = SceneUpdate(entities=[
            SceneEntity(timestamp=_stamp(ns), frame_id="map", id="road", lines=roads),
            self._obstacle_entity(0.0, ns),
            SceneEntity(timestamp=_stamp(ns), frame_id="map", id="waypoints", spheres=spheres, texts=texts),
        ])
        self._proto("/scene", update, ns)

    def _halfplane_entity(self, label: str, e: int, pos: np.ndarray, hp: np.ndarray, ns: int) -> SceneEntity:
        """Boundary segments ``a^T r = b`` of the half-planes, 0.6 m long, centred at the
        foot of the perpendicular from the position used to build them."""
        pts = []
        for a1, a2, b in hp:
            nrm = math.hypot(a1, a2)
            if not (math.isfinite(nrm) and nrm > 0 and math.isfinite(b)) or not np.isfinite(pos).all():
                continue
            n1, n2 = a1 / nrm, a2 / nrm
            off = (b / nrm) - (n1 * pos[0] + n2 * pos[1])
            fa, fb = pos[0] + off * n1, pos[1] + off * n2
            pts += [_p3(fa - 0.3 * n2, fb + 0.3 * n1, 0.005), _p3(fa + 0.3 * n2, fb - 0.3 * n1, 0.005)]
        line = LinePrimitive(type=LinePrimitive.LINE_LIST, thickness=0.006, scale_invariant=False, points=pts,
                             color=_HALFPLANE[label], pose=Pose(orientation=_quat(0.0)))
        return SceneEntity(timestamp=_stamp(ns), frame_id="map", id=f"{_frame(label, e)}/halfplanes", lines=[line])

    # ------------------------------------------------------------- samples

    def write_sample(
        self,
        label: str,
        k: int,
        t: float,
        *,
        x: np.ndarray,
        r: np.ndarray,
        x_hat: np.ndarray,
        u: np.ndarray,
        u_star: np.ndarray,
        x_star: np.ndarray,
        r_star: np.ndarray,
        z_norm: np.ndarray,
        r_err: np.ndarray,
        lambda_k: float,
        waypoint: np.ndarray,
        fault: np.ndarray,
        clearance: np.ndarray,
        alive: np.ndarray,
        halfplanes: np.ndarray | None = None,
        images: np.ndarray | None = None,
        optimum_ok: np.ndarray | None = None,
    ) -> None:
        """Log sample ``k`` of every episode of loop ``label`` ('perception' or 'oracle').

        Arrays have the episodes on the leading axis, as in :class:`Trajectory` at one
        sample: ``x (E, n)``, ``u (E, m)``, ``z_norm (E,)``, ``clearance (E, n_obs)``,
        ``halfplanes (E, n_obs, 3)``; ``images (L, H, W, 3)`` uint8 for the first ``L``
        episodes (those the run kept).
        """
        if label not in _PREFIX:
            raise ValueError(f"label must be one of {LOOPS} (got {label!r})")
        ns = _time_ns(t)
        E = self.episodes
        fault = np.asarray(fault, dtype=bool)
        alive = np.asarray(alive, dtype=bool)
        faults = self._faults.setdefault(label, np.zeros(E, dtype=np.int64))
        faults += fault
        packed = {
            "x": x, "r": r, "x_hat": x_hat, "u": u, "u_star": u_star, "x_star": x_star, "r_star": r_star,
            "z_norm": z_norm, "r_err": r_err, "waypoint": waypoint, "fault": fault, "clearance": clearance,
            "alive": alive, "optimum_ok": np.ones(E, dtype=bool) if optimum_ok is None else optimum_ok,
        }
        record = {"k": int(k), "t": float(t), "lambda_k": _num(lambda_k), "episodes": E}
        for name, value in packed.items():
            record[name] = _pack(value, BATCH_FIELDS[name][0])
        self._json(topic(label, None, "episodes"), "percopt.Batch", record, ns)
        L = self.full_episodes
        if L == 0:
            return
        x = np.asarray(x, dtype=np.float64)
        r = np.asarray(r, dtype=np.float64)
        x_hat = np.asarray(x_hat, dtype=np.float64)
        clearance = np.asarray(clearance, dtype=np.float64).reshape(E, -1)
        perr = np.linalg.norm(x_hat - r, axis=-1)
        stamp = _stamp(ns)
        tfs = []
        for e in range(L):
            theta = float(x[e, 2]) if self._heading and x.shape[1] >= 3 else 0.0
            frame = _frame(label, e)
            tfs.append(FrameTransform(timestamp=stamp, parent_frame_id="map", child_frame_id=frame,
                                      translation=Vector3(x=_f0(r[e, 0]), y=_f0(r[e, 1]), z=0.0),
                                      rotation=_quat(theta)))
            self._proto(topic(label, e, "pose"), PoseInFrame(
                timestamp=stamp, frame_id="map",
                pose=Pose(position=Vector3(x=_f0(r[e, 0]), y=_f0(r[e, 1]), z=0.0), orientation=_quat(theta))), ns)
            self._proto(topic(label, e, "pose_estimate"), PoseInFrame(
                timestamp=stamp, frame_id="map",
                pose=Pose(position=Vector3(x=_f0(x_hat[e, 0]), y=_f0(x_hat[e, 1]), z=0.0),
                          orientation=_quat(theta))), ns)
            if images is not None and e < len(images):
                img = np.ascontiguousarray(images[e], dtype=np.uint8)
                h, w = img.shape[:2]
                self._proto(topic(label, e, "camera"), RawImage(
                    timestamp=stamp, frame_id=frame, width=w, height=h, encoding="rgb8", step=3 * w,
                    data=img.tobytes()), ns)
            hp = None if halfplanes is None else np.asarray(halfplanes[e], dtype=np.float64).reshape(-1, 3)
            self._json(topic(label, e, "control"), "percopt.Control", {
                "k": int(k), "t": float(t), "u": _jsonable(u[e]), "u_star": _jsonable(u_star[e]),
                "x_star": _jsonable(x_star[e]), "r_star": _jsonable(r_star[e]), "lambda_k": _num(lambda_k),
                "waypoint": int(waypoint[e]), "halfplanes": [] if hp is None else _jsonable(hp.reshape(-1)),
            }, ns)
            cl = clearance[e]
            self._json(topic(label, e, "metrics"), "percopt.Metrics", {
                "k": int(k), "t": float(t), "z_norm": _num(z_norm[e]), "r_err": _num(r_err[e]),
                "perception_error": _num(perr[e]), "clearance": _jsonable(cl),
                "min_clearance": _num(np.min(cl)) if cl.size else None,
                "fault": bool(fault[e]), "faults": int(faults[e]), "alive": bool(alive[e]),
            }, ns)
            if hp is not None:
                self._proto("/scene", SceneUpdate(entities=[self._halfplane_entity(label, e, x_hat[e], hp, ns)]), ns)
        self._proto("/tf", FrameTransforms(transforms=tfs), ns)
        if self._moving and label == "perception":
            self._proto("/scene", SceneUpdate(entities=[self._obstacle_entity(t, ns)]), ns)

    def finish(
        self,
        status: dict[str, tuple[str, ...]],
        timings: dict[str, dict[str, float]] | None = None,
        dense: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
        end_time: float = 0.0,
        x0: dict[str, np.ndarray] | None = None,
    ) -> None:
        """Close the data: the ``percopt.result`` metadata (status and timings per loop),
        the continuous-time paths as ``.npy`` attachments, then the summary and footer.

        The result record comes after every message, so its presence in a file means
        the data is complete.
        """
        assert self._writer is not None
        self._writer.flush()
        ns = _time_ns(end_time)
        for label, (dt, dx) in (dense or {}).items():
            self._writer.add_attachment(ns, ns, f"{label}/dense_t.npy", "application/x-npy", _npy_bytes(dt))
            self._writer.add_attachment(ns, ns, f"{label}/dense_x.npy", "application/x-npy", _npy_bytes(dx))
        meta = {f"status_{k}": json.dumps(list(v)) for k, v in status.items()}
        meta.update({f"timings_{k}": json.dumps({n: float(s) for n, s in v.items()}, sort_keys=True)
                     for k, v in (timings or {}).items()})
        meta.update({f"x0_{k}": json.dumps(_jsonable(np.asarray(v, dtype=np.float64))) for k, v in (x0 or {}).items()})
        self._writer.add_metadata("percopt.result", meta)
        self._writer.finish()
        self._finished = True


def _f0(v: float) -> float:
    v = float(v)
    return v if math.isfinite(v) else 0.0


def write_run(
    path: str | Path,
    run: RunResult,
    cfg: ExperimentConfig,
    *,
    model_hash: str | None = None,
    progress: Callable[..., None] | None = None,
    chunk_size: int = 1 << 18,
) -> Path:
    """Write both loops of ``run`` to ``path`` (atomically: a partial file never has its name).

    Episodes ``0 .. L-1`` get the per-episode Foxglove topics, where
    ``L = simulation.log_episodes`` (0: all); every episode is in the compact
    ``/episodes`` and ``/oracle/episodes`` records. ``progress(n)`` is called once per
    sample written (both loops).
    """
    loops = {"perception": run.perception, "oracle": run.oracle}
    ref = run.perception
    K1 = ref.samples
    for label, traj in loops.items():
        if traj.samples != K1 or traj.episodes != ref.episodes:
            raise ValueError(f"{label} trajectory has shape ({traj.episodes}, {traj.samples}); "
                             f"expected ({ref.episodes}, {K1}) like the perception loop")
    L = cfg.simulation.log_episodes or ref.episodes
    log_images = cfg.simulation.log_images
    path = Path(path)
    with atomic_file(path) as tmp:
        with RunWriter(tmp, cfg, run.seed, episodes=ref.episodes, samples=K1, state_dim=ref.x.shape[-1],
                       input_dim=ref.u.shape[-1], n_obs=ref.clearance.shape[-1], full_episodes=L,
                       model_hash=model_hash, chunk_size=chunk_size) as w:
            for k in range(K1):
                for label, tr in loops.items():
                    images = tr.images[:, k] if (log_images and tr.images is not None) else None
                    w.write_sample(
                        label, k, float(tr.t[k]), x=tr.x[:, k], r=tr.r[:, k], x_hat=tr.x_hat[:, k], u=tr.u[:, k],
                        u_star=tr.u_star[:, k], x_star=tr.x_star[:, k], r_star=tr.r_star[:, k],
                        z_norm=tr.z_norm[:, k], r_err=tr.r_err[:, k], lambda_k=float(tr.lambda_k[k]),
                        waypoint=tr.waypoint[:, k], fault=tr.fault[:, k], clearance=tr.clearance[:, k],
                        alive=tr.alive[:, k], halfplanes=None if tr.halfplanes is None else tr.halfplanes[:, k],
                        images=images, optimum_ok=None if tr.optimum_ok is None else tr.optimum_ok[:, k])
                if progress is not None:
                    progress(1)
            dense = {label: (tr.dense_t, tr.dense_x) for label, tr in loops.items()
                     if tr.dense_t is not None and tr.dense_x is not None}
            # No timings: they are wall-clock figures and the same run must give the same bytes.
            w.finish(status={label: tuple(tr.status) for label, tr in loops.items()}, dense=dense, end_time=float(ref.t[-1]),
                     x0={label: tr.x0 for label, tr in loops.items() if tr.x0 is not None})
    return path


# --------------------------------------------------------------------------- reader


@dataclass(frozen=True)
class RunLog:
    """What :func:`read_run` gives back.

    Attributes
    ----------
    run : both trajectories (``halfplanes`` only for the episodes logged in full, NaN
        for the others; ``images`` for the episodes whose camera was logged).
    config_yaml : the resolved experiment as written.
    version : percopt version that wrote the file.
    model_hash : SHA-256 of the perception model, or None.
    samples_read : samples ``k`` present for both loops (from 0, contiguous).
    samples_total : ``K + 1`` the writer announced.
    complete : the file ended properly and every CRC matched.
    problem : why the file is incomplete ('' when complete).
    """

    run: RunResult
    config_yaml: str
    version: str
    model_hash: str | None
    samples_read: int
    samples_total: int
    complete: bool
    problem: str = ""

    def config(self) -> ExperimentConfig:
        """The experiment the run was made with (raises DataError if it no longer validates)."""
        try:
            return ExperimentConfig.model_validate(yaml.safe_load(self.config_yaml))
        except Exception as exc:  # noqa: BLE001 - pydantic or YAML: both mean the same to a user
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise DataError(f"the config stored in the run does not validate with percopt {__version__}: {first}"
                            ) from None


class _Collect:
    def __init__(self) -> None:
        self.meta: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, bytes] = {}
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.batch: dict[str, dict[int, dict]] = {"perception": {}, "oracle": {}}
        self.control: dict[tuple[str, int], dict[int, list]] = {}
        self.images: dict[tuple[str, int], dict[int, np.ndarray]] = {}
        self.ended = False


def _batch_topics() -> dict[str, str]:
    return {topic(label, None, "episodes"): label for label in LOOPS}


def _parse_episode_topic(name: str) -> tuple[str, int, str] | None:
    label = "perception"
    rest = name
    if name.startswith("/oracle/"):
        label, rest = "oracle", name[len("/oracle"):]
    parts = rest.split("/")
    if len(parts) != 3 or not parts[1].startswith("episode_"):
        return None
    try:
        e = int(parts[1][len("episode_"):])
    except ValueError:
        return None
    return label, e, parts[2]


def _scan(path: Path, col: _Collect) -> str:
    """Read every record; returns '' or the reason the file stops early."""
    batch_topics = _batch_topics()
    decoders = DecoderFactory()
    image_decoder: dict[int, Callable] = {}
    try:
        with open(path, "rb") as fh:
            reader = StreamReader(fh, validate_crcs=True, record_size_limit=1 << 31)
            for rec in reader.records:
                if isinstance(rec, Message):
                    ch = col.channels.get(rec.channel_id)
                    if ch is None:
                        continue
                    if ch.topic in batch_topics:
                        d = json.loads(rec.data)
                        col.batch[batch_topics[ch.topic]][int(d["k"])] = d
                        continue
                    parsed = _parse_episode_topic(ch.topic)
                    if parsed is None:
                        continue
                    label, e, name = parsed
                    if name == "control":
                        d = json.loads(rec.data)
                        col.control.setdefault((label, e), {})[int(d["k"])] = d["halfplanes"]
                    elif name == "camera":
                        dec = image_decoder.get(ch.id)
                        if dec is None:
                            dec = decoders.decoder_for(ch.message_encoding, col.schemas.get(ch.schema_id))
                            if dec is None:
                                continue
                            image_decoder[ch.id] = dec
                        img = dec(rec.data)
                        col.images.setdefault((label, e), {})[rec.log_time] = (
                            np.frombuffer(img.data, dtype=np.uint8).reshape(img.height, img.width, 3))
                elif isinstance(rec, Channel):
                    col.channels[rec.id] = rec
                elif isinstance(rec, Schema):
                    col.schemas[rec.id] = rec
                elif isinstance(rec, Metadata):
                    col.meta[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Attachment):
                    col.attachments[rec.name] = rec.data
                elif isinstance(rec, DataEnd):
                    col.ended = True
                elif isinstance(rec, Footer):
                    pass
    except InvalidMagic as exc:
        if not col.meta and not col.channels:
            raise DataError(f"{path}: not an MCAP file (bad magic {exc.args[0]!r} at the start); "
                            "pass the run.mcap that percopt simulate wrote") from None
        return "truncated (bad magic at the end)"
    except EndOfFile:
        return "truncated"
    except CRCValidationError as exc:
        return f"corrupt ({exc})"
    except (McapError, ValueError, KeyError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        return f"corrupt ({type(exc).__name__}: {exc})"
    except Exception as exc:  # noqa: BLE001 - zstd/protobuf decoding errors of damaged bytes
        return f"corrupt ({type(exc).__name__}: {exc})"
    return ""


def _stack(records: list[dict], key: str, shape: tuple[int, ...], dtype: Any = np.float64) -> np.ndarray:
    """``(E, K1, ...)`` array of one packed field over the samples."""
    code = BATCH_FIELDS[key][0]
    flat = [_unpack(rec[key], code) for rec in records]
    size = int(np.prod(shape))
    for k, a in enumerate(flat):
        if a.size != size:
            raise DataError(f"percopt.Batch sample {records[k]['k']}: field {key} has {a.size} values, "
                            f"expected {size} for shape {list(shape)}")
    arr = np.concatenate(flat) if flat else np.zeros(0, dtype=code)
    return arr.reshape((len(records),) + shape).swapaxes(0, 1).astype(dtype)


def _trajectory(label: str, col: _Collect, K1: int, meta: dict[str, str], status: tuple[str, ...] | None,
                timings: dict[str, float], x0: list | None) -> Trajectory:
    E = int(meta["episodes"])
    n, m, n_obs = int(meta["state_dim"]), int(meta["input_dim"]), int(meta["n_obs"])
    recs = [col.batch[label][k] for k in range(K1)]
    t = np.array([rec["t"] for rec in recs], dtype=np.float64)
    lam = np.array([np.nan if rec["lambda_k"] is None else rec["lambda_k"] for rec in recs], dtype=np.float64)
    alive = _stack(recs, "alive", (E,), bool)
    if status is None:
        status = tuple("truncated" if (K1 and alive[e, -1]) else "ended (truncated)" for e in range(E))
    halfplanes = None
    if col.control:
        halfplanes = np.full((E, K1, n_obs, 3), np.nan)
        for (lab, e), per_k in col.control.items():
            if lab != label or e >= E:
                continue
            for k, hp in per_k.items():
                if k < K1 and len(hp) == n_obs * 3:
                    halfplanes[e, k] = np.array(hp, dtype=np.float64).reshape(n_obs, 3)
    images = None
    stamps = [_time_ns(tk) for tk in t]
    kept = []
    for e in range(E):  # the leading episodes whose every image is there
        per = col.images.get((label, e))
        if per is None or not K1 or any(ns not in per for ns in stamps):
            break
        kept.append(np.stack([per[ns] for ns in stamps]))
    if kept:
        images = np.stack(kept)
    dense_t = col.attachments.get(f"{label}/dense_t.npy")
    dense_x = col.attachments.get(f"{label}/dense_x.npy")
    return Trajectory(
        t=t, x=_stack(recs, "x", (E, n)), r=_stack(recs, "r", (E, 2)), x_hat=_stack(recs, "x_hat", (E, 2)),
        u=_stack(recs, "u", (E, m)), u_star=_stack(recs, "u_star", (E, m)), x_star=_stack(recs, "x_star", (E, n)),
        r_star=_stack(recs, "r_star", (E, 2)), z_norm=_stack(recs, "z_norm", (E,)),
        r_err=_stack(recs, "r_err", (E,)), lambda_k=lam, waypoint=_stack(recs, "waypoint", (E,), np.int64),
        fault=_stack(recs, "fault", (E,), bool), clearance=_stack(recs, "clearance", (E, n_obs)), alive=alive,
        status=tuple(status), label=label,
        dense_t=None if dense_t is None else _npy_load(dense_t),
        dense_x=None if dense_x is None else _npy_load(dense_x),
        halfplanes=halfplanes, images=images, timings=dict(timings),
        optimum_ok=_stack(recs, "optimum_ok", (E,), bool),
        x0=None if x0 is None else np.array(x0, dtype=np.float64).reshape(E, n),
    )


def read_run(path: str | Path, *, salvage: bool = False) -> RunLog:
    """Read a run file written by :func:`write_run` back into both trajectories.

    Every chunk CRC and the data-section CRC are checked. A file that stops early
    (truncated: the writer was killed) or whose CRCs do not match (corrupt) raises
    :class:`DataError` saying how many samples could be salvaged, unless ``salvage``:
    then the readable samples ``0 .. samples_read - 1`` are returned with
    ``complete=False`` and status 'truncated' for the episodes alive at the last readable
    sample ('ended (truncated)' for the others: the reason was in the lost part).

    Raises
    ------
    DataError
        Missing file, not an MCAP file, not a percopt run, truncated or corrupt (unless
        ``salvage``), or nothing salvageable.
    """
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such file; pass a run directory written by percopt simulate")
    if path.is_dir():
        raise DataError(f"{path}: is a directory; expected an MCAP file (RUN_DIR/run.mcap)")
    if path.stat().st_size == 0:
        raise DataError(f"{path}: is empty (0 bytes); not an MCAP file")
    col = _Collect()
    problem = _scan(path, col)
    meta = col.meta.get("percopt")
    if meta is None:
        if problem:
            raise DataError(f"{path}: {problem} before the percopt metadata record; nothing can be salvaged")
        raise DataError(f"{path}: an MCAP file but not a percopt run (no 'percopt' metadata record)")
    try:
        if int(meta.get("format", "0")) > FORMAT_VERSION:
            raise DataError(f"{path}: run format {meta['format']} is newer than this percopt reads "
                            f"({FORMAT_VERSION}); upgrade percopt")
        total = int(meta["samples"])
        seed = int(meta["seed"])
        cfg_yaml = meta["config_yaml"]
    except (KeyError, ValueError) as exc:
        raise DataError(f"{path}: the percopt metadata record is incomplete ({exc})") from None
    K1 = 0
    while K1 < total and K1 in col.batch["perception"] and K1 in col.batch["oracle"]:
        K1 += 1
    result = col.meta.get("percopt.result")
    if not problem and (result is None or K1 < total or not col.ended):
        problem = "incomplete (the writer stopped before the end of the run)"
    if problem:
        msg = (f"{path}: {problem}: {K1} of {total} samples (both loops) could be salvaged")
        if not salvage:
            raise DataError(msg + ("; percopt report --salvage redraws from them" if K1 else ""))
        if K1 == 0:
            raise DataError(msg)
    result = result or {}
    trajs = {}
    try:
        for label in LOOPS:
            status = result.get(f"status_{label}")
            timings = result.get(f"timings_{label}")
            x0 = result.get(f"x0_{label}")
            trajs[label] = _trajectory(label, col, K1, meta, None if status is None else tuple(json.loads(status)),
                                       json.loads(timings) if timings else {}, None if x0 is None else json.loads(x0))
    except DataError as exc:
        raise DataError(f"{path}: {exc.problems[0]}") from None
    except (KeyError, ValueError, TypeError) as exc:
        raise DataError(f"{path}: a percopt record is malformed ({type(exc).__name__}: {exc})") from None
    try:
        config = yaml.safe_load(cfg_yaml)
    except yaml.YAMLError as exc:
        raise DataError(f"{path}: the stored config is not valid YAML ({exc})") from None
    run = RunResult(perception=trajs["perception"], oracle=trajs["oracle"], config=config, seed=seed)
    return RunLog(run=run, config_yaml=cfg_yaml, version=meta.get("version", "?"),
                  model_hash=meta.get("model_hash") or None, samples_read=K1, samples_total=total,
                  complete=not problem, problem=problem)
