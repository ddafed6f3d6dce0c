"""Write closed-loop runs as MCAP (DESIGN.md section 6); :func:`read_run` reads them back.

A run file holds both loops of :class:`percopt_cli.runs.simulate.RunResult`: the loop with
perception under ``/episode_E/...`` and its perfect-state twin under
``/oracle/episode_E/...``. Foxglove's well-known protobuf types
(``foxglove-schemas-protobuf``) make a run open in Foxglove with a 3D scene, the camera
and plots; percopt's all-episode record ``percopt.Batch`` is protobuf too (descriptor in
:mod:`percopt_cli.io.records`), its per-episode records are JSON with flat JSON schemas.
Every schema is registered with ``mcap-protobuf-support`` or as ``jsonschema``.

Topics (``P`` is ``""`` for the loop with perception and ``"/oracle"`` for the twin):

============================  =========================  ===========================================
topic                         schema                     content
============================  =========================  ===========================================
``/tf``                       foxglove.FrameTransforms   ``map -> [oracle/]episode_E/vehicle``: true pose
``/scene``                    foxglove.SceneUpdate       road, obstacles, waypoints, vehicle bodies with their
                                                         heading; per sample: estimates x_hat_k (spheres),
                                                         half-planes, r*_k (discs) and u_k (diamonds)
``P/episode_E/camera``        foxglove.CompressedImage   image the controller saw (when kept): png or jpeg,
                              or RawImage (rgb8)         or raw rgb8 (``simulation.image_encoding``)
``P/episode_E/control``       percopt.Control (JSON)     u_k, u*_k, x*_k, r*_k, lambda_k, waypoint
``P/episode_E/metrics``       percopt.Metrics (JSON)     |z_k|, |r - r*|, |x_hat - r|, clearance, held
``P/episodes``                percopt.Batch (protobuf)   every episode at sample k: repeated doubles
``P/poses``                   foxglove.PosesInFrame      every episode's true pose at sample k
============================  =========================  ===========================================

The per-episode topics exist for the first ``simulation.log_episodes`` episodes (0: all);
``P/episodes`` carries every episode and is what :func:`read_run` rebuilds the
trajectories from, so the figures and ``summary.json`` can be redrawn from the file
alone. Log times are ``EPOCH_NS + round(t * 1e9)``: a fixed epoch plus simulated time,
and nothing else in the file depends on the wall clock, so the same run gives the same
bytes.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import register_schema

from percopt_cli import __version__
from percopt_cli.core.atomic import atomic_file
from percopt_cli.core.config import ExperimentConfig, config_to_yaml
from percopt_cli.io import runscene
from percopt_cli.io.records import BATCH, encode_batch, message_class, poses_in_frame
from percopt_cli.io.runformat import (
    EPOCH_NS,
    FORMAT_VERSION,
    JSON_SCHEMAS,
    LOOPS,
    PREFIX,
    frame,
    stamp,
    time_ns,
    topic,
)
from percopt_cli.io.runread import RunLog, read_run
from percopt_cli.runs.simulate import RunResult
from percopt_cli.world.scene import Scene

__all__ = [
    "EPOCH_NS",
    "FORMAT_VERSION",
    "JSON_SCHEMAS",
    "RunLog",
    "RunWriter",
    "read_run",
    "write_run",
    "topic",
]

#: Chunk compression by name. lz4 is the default: on a 1,000-episode run it writes in about
#: 70 % of zstd's CPU time (zstd level 3, all mcap offers, is the largest cost of the write)
#: for files about twice the size (docs/performance-logging.md); pass "zstd" for archives.
COMPRESSION = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}

#: The arrays of one sample that :meth:`RunWriter.write_sample` takes (episodes on the leading axis).
SAMPLE_ARRAYS = ("x", "r", "x_hat", "u", "u_star", "x_star", "r_star", "z_norm", "r_err", "waypoint", "fault",
                 "clearance", "alive", "halfplanes", "images", "optimum_ok", "held", "confidence",
                 "gated")


def _jsonable(a: np.ndarray) -> list:
    """Nested list of ``a`` with non-finite floats as None (JSON has no NaN)."""
    a = np.asarray(a)
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        obj = a.astype(object)
        obj[~np.isfinite(a)] = None
        return obj.tolist()
    return a.tolist()


def _num(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


class RunWriter:
    """Stream a run into an MCAP file; a context manager (``with RunWriter(...) as w:``).

    Schemas and channels are registered once, on first use; chunks (1 MiB by default,
    lz4) are written as they fill, so memory stays flat however long the run. Leaving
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
    compression : ``"lz4"`` (default: fast) or ``"zstd"`` (about half the size, slower).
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
        chunk_size: int = 1 << 20,
        compression: str = "lz4",
    ) -> None:
        if compression not in COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(COMPRESSION)} (got {compression!r})")
        self._compression = compression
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
        self._size = float(config.render.vehicle_size)
        self._heading = config.plant.kind == "unicycle"  # x[:, 2] is the heading theta
        self._image_encoding = config.simulation.image_encoding
        self._moving = any(any(v != 0.0 for v in obs.velocity) for obs in config.scene.obstacles)

    # ------------------------------------------------------------- context

    def __enter__(self) -> "RunWriter":
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in __exit__
        self._writer = McapWriter(
            self._file,
            chunk_size=self._chunk_size,
            compression=COMPRESSION[self._compression],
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
        self._proto("/scene", runscene.static_scene(self.config.scene, self._scene, EPOCH_NS), EPOCH_NS)
        if self.full_episodes:
            bodies = runscene.vehicle_bodies({label: self.full_episodes for label in LOOPS}, self._size, EPOCH_NS,
                                             heading=self._heading)
            self._proto("/scene", bodies, EPOCH_NS)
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

    def _raw(self, name: str, proto: Any, data: bytes, ns: int) -> None:
        """A protobuf message already encoded (``proto``: its generated class, for the schema)."""
        ch = self._channel(name, proto.DESCRIPTOR.full_name, proto)
        self._writer.add_message(channel_id=ch, log_time=ns, publish_time=ns, data=data)

    def _proto(self, name: str, msg: Any, ns: int) -> None:
        self._raw(name, type(msg), msg.SerializeToString(), ns)

    def _json(self, name: str, schema: str, record: dict, ns: int) -> None:
        ch = self._channel(name, schema)
        data = json.dumps(record, separators=(",", ":"), allow_nan=False).encode()
        self._writer.add_message(channel_id=ch, log_time=ns, publish_time=ns, data=data)

    # ------------------------------------------------------------- samples

    def write_sample(self, label: str, k: int, t: float, *, lambda_k: float, **arrays: Any) -> None:
        """Log sample ``k`` of every episode of loop ``label`` ('perception' or 'oracle').

        ``arrays`` are those of :data:`SAMPLE_ARRAYS`, with the episodes on the leading
        axis as in :class:`Trajectory` at one sample: ``x (E, n)``, ``u (E, m)``,
        ``z_norm (E,)``, ``clearance (E, n_obs)``, ``halfplanes (E, n_obs, 3)``; ``images
        (L, H, W, 3)`` uint8 for the first ``L`` episodes (those the run kept). Required:
        ``x`` to ``alive``; ``halfplanes``, ``images``, ``optimum_ok`` (default all True),
        ``held``, ``confidence`` and ``gated`` may be None.
        """
        if label not in PREFIX:
            raise ValueError(f"label must be one of {LOOPS} (got {label!r})")
        unknown = set(arrays) - set(SAMPLE_ARRAYS)
        if unknown:
            raise TypeError(f"write_sample: unknown arrays {sorted(unknown)}")
        ns = time_ns(t)
        a = {name: arrays.get(name) for name in SAMPLE_ARRAYS}
        a["fault"] = np.asarray(a["fault"], dtype=bool)
        a["alive"] = np.asarray(a["alive"], dtype=bool)
        if a["optimum_ok"] is None:
            a["optimum_ok"] = np.ones(self.episodes, dtype=bool)
        faults = self._faults.setdefault(label, np.zeros(self.episodes, dtype=np.int64))
        faults += a["fault"]
        self._write_batch(label, ns, {
            "k": int(k), "t": float(t), "lambda_k": float(lambda_k), "episodes": self.episodes,
            "state_dim": self.state_dim, "input_dim": self.input_dim, "n_obs": self.n_obs,
            **{name: a[name] for name in SAMPLE_ARRAYS if name not in ("halfplanes", "images")}})
        x = np.asarray(a["x"], dtype=np.float64)
        theta = x[:, 2] if self._heading and x.shape[1] >= 3 else np.zeros(self.episodes)
        self._write_poses(label, ns, a["r"], theta)
        if self.full_episodes:
            self._write_episodes(label, k, t, ns, a, theta, float(lambda_k), faults)
        elif self._moving and label == "perception":
            self._proto("/scene", SceneUpdate(entities=[runscene.obstacle_entity(self._scene, t, ns)]), ns)

    def _write_batch(self, label: str, ns: int, values: dict[str, Any]) -> None:
        """``P/episodes``: every episode at one sample, a ``percopt.Batch`` (see :mod:`.records`)."""
        self._raw(topic(label, None, "episodes"), message_class(BATCH), encode_batch(values), ns)

    def _write_poses(self, label: str, ns: int, r: np.ndarray, theta: np.ndarray) -> None:
        """``P/poses``: every episode's true pose at one sample, a ``foxglove.PosesInFrame`` in ``map``."""
        self._raw(topic(label, None, "poses"), PosesInFrame, poses_in_frame(ns, "map", r, theta), ns)

    def _write_episodes(self, label: str, k: int, t: float, ns: int, a: dict, theta: np.ndarray, lambda_k: float,
                        faults: np.ndarray) -> None:
        """The per-episode topics of the first ``full_episodes`` episodes at sample ``k``."""
        E = self.episodes
        r = np.asarray(a["r"], dtype=np.float64)
        x_hat = np.asarray(a["x_hat"], dtype=np.float64)
        clearance = np.asarray(a["clearance"], dtype=np.float64).reshape(E, -1)
        held = np.zeros(E, dtype=bool) if a["held"] is None else np.asarray(a["held"], dtype=bool)
        gated = np.zeros(E, dtype=bool) if a["gated"] is None else np.asarray(a["gated"], dtype=bool)
        conf = a["confidence"]
        perr = np.linalg.norm(x_hat - r, axis=-1)
        L = self.full_episodes
        lists = {name: _jsonable(np.asarray(a[name], dtype=np.float64)[:L].reshape(L, -1))
                 for name in ("u", "u_star", "x_star", "r_star", "clearance", "halfplanes") if a[name] is not None}
        ts = stamp(ns)
        tfs, entities = [], []
        for e in range(L):
            fid = frame(label, e)
            where = Vector3(x=runscene.f0(r[e, 0]), y=runscene.f0(r[e, 1]), z=0.0)
            rot = runscene.quat(float(theta[e]))
            tfs.append(FrameTransform(timestamp=ts, parent_frame_id="map", child_frame_id=fid, translation=where,
                                      rotation=rot))
            entities.append(runscene.estimate_entity(label, e, x_hat[e], self._size, ns))
            images = a["images"]
            if images is not None and e < len(images):
                self._proto(topic(label, e, "camera"), self._image(images[e], ts, fid), ns)
            hp = None if a["halfplanes"] is None else np.asarray(a["halfplanes"][e], dtype=np.float64).reshape(-1, 3)
            self._json(topic(label, e, "control"), "percopt.Control", {
                "k": int(k), "t": float(t), "u": lists["u"][e], "u_star": lists["u_star"][e],
                "x_star": lists["x_star"][e], "r_star": lists["r_star"][e], "lambda_k": _num(lambda_k),
                "waypoint": int(a["waypoint"][e]), "halfplanes": [] if hp is None else lists["halfplanes"][e],
            }, ns)
            cl = clearance[e]
            self._json(topic(label, e, "metrics"), "percopt.Metrics", {
                "k": int(k), "t": float(t), "z_norm": _num(a["z_norm"][e]), "r_err": _num(a["r_err"][e]),
                "perception_error": _num(perr[e]), "clearance": lists["clearance"][e],
                "min_clearance": _num(np.min(cl)) if cl.size else None, "fault": bool(a["fault"][e]),
                "faults": int(faults[e]), "held": bool(held[e]), "confidence": None if conf is None else _num(conf[e]),
                "gated": bool(gated[e]),
                "alive": bool(a["alive"][e]),
            }, ns)
            if hp is not None:
                entities.append(runscene.halfplane_entity(label, e, x_hat[e], hp, ns))
            u_e = np.asarray(a["u"][e], dtype=np.float64)
            entities.append(runscene.markers_entity(label, e, np.asarray(a["r_star"][e], dtype=np.float64),
                                                    u_e if u_e.size == 2 else None, self._size, ns))
        self._proto("/tf", FrameTransforms(transforms=tfs), ns)
        if self._moving and label == "perception":
            entities.append(runscene.obstacle_entity(self._scene, t, ns))
        self._proto("/scene", SceneUpdate(entities=entities), ns)

    def _image(self, image: np.ndarray, ts: Any, fid: str) -> RawImage | CompressedImage:
        """One camera image as ``simulation.image_encoding`` asks: RawImage rgb8, or a png / jpeg CompressedImage."""
        img = np.ascontiguousarray(image, dtype=np.uint8)
        h, w = img.shape[:2]
        if self._image_encoding == "raw":
            return RawImage(timestamp=ts, frame_id=fid, width=w, height=h, encoding="rgb8", step=3 * w,
                            data=img.tobytes())
        import cv2

        params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if self._image_encoding == "jpeg" else \
            [cv2.IMWRITE_PNG_COMPRESSION, 3]
        ok, buf = cv2.imencode(f".{self._image_encoding}", img[..., ::-1], params)  # OpenCV wants BGR
        if not ok:  # pragma: no cover - OpenCV encodes any 8-bit image
            raise RuntimeError(f"cv2 could not encode a {w}x{h} image as {self._image_encoding}")
        return CompressedImage(timestamp=ts, frame_id=fid, format=self._image_encoding, data=buf.tobytes())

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
        ns = time_ns(end_time)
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


JPEG_QUALITY = 90
"""``simulation.image_encoding: jpeg``'s quality (OpenCV's 0-100)."""

_BLOCK = 64  # samples per block of the sample-major copy in write_run


def _block(tr, k0: int, log_images: bool) -> dict[str, np.ndarray | None]:
    """The arrays of samples ``k0 .. k0 + _BLOCK`` sample-major and contiguous, ``(B, E, ...)``.

    A slice ``x[:, k]`` of the episode-major arrays strides across the whole run; copying
    a block at a time makes every sample's rows contiguous (cheap to pack) with bounded memory.
    """
    out: dict[str, np.ndarray | None] = {}
    for name in SAMPLE_ARRAYS:
        arr = getattr(tr, name)
        if arr is None or (name == "images" and not log_images):
            out[name] = None
        else:
            out[name] = np.ascontiguousarray(arr[:, k0:k0 + _BLOCK].swapaxes(0, 1))
    return out


def write_run(
    path: str | Path,
    run: RunResult,
    cfg: ExperimentConfig,
    *,
    model_hash: str | None = None,
    progress: Callable[..., None] | None = None,
    chunk_size: int = 1 << 20,
    compression: str = "lz4",
) -> Path:
    """Write both loops of ``run`` to ``path`` (atomically: a partial file never has its name).

    Episodes ``0 .. L-1`` get the per-episode Foxglove topics, where
    ``L = simulation.log_episodes`` (0: all); every episode is in the compact
    ``/episodes`` and ``/oracle/episodes`` records. ``progress(n)`` is called once per
    sample written (both loops). ``compression``: the chunks' (:data:`COMPRESSION`).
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
                       model_hash=model_hash, chunk_size=chunk_size, compression=compression) as w:
            for k0 in range(0, K1, _BLOCK):
                blocks = {label: _block(tr, k0, log_images) for label, tr in loops.items()}
                for k in range(k0, min(K1, k0 + _BLOCK)):
                    for label, tr in loops.items():
                        w.write_sample(label, k, float(tr.t[k]), lambda_k=float(tr.lambda_k[k]),
                                       **{name: None if v is None else v[k - k0] for name, v in blocks[label].items()})
                    if progress is not None:
                        progress(1)
            dense = {label: (tr.dense_t, tr.dense_x) for label, tr in loops.items()
                     if tr.dense_t is not None and tr.dense_x is not None}
            # No timings: they are wall-clock figures and the same run must give the same bytes.
            w.finish(status={label: tuple(tr.status) for label, tr in loops.items()}, dense=dense,
                     end_time=float(ref.t[-1]), x0={label: tr.x0 for label, tr in loops.items() if tr.x0 is not None})
    return path
