"""Read a run.mcap back into both trajectories (:func:`read_run`), formats 1 and 2.

The trajectories are rebuilt from the all-episode records ``/episodes`` and
``/oracle/episodes`` (format 2: protobuf ``percopt.Batch``; format 1: JSON with base64
arrays, still read), the half-planes from the per-episode ``control`` records, the
images from the ``camera`` records, the continuous-time paths from the attachments.
"""

from __future__ import annotations

import base64
import io
import json
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.records import Attachment, Channel, DataEnd, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap_protobuf.decoder import DecoderFactory

from percopt_cli import __version__
from percopt_cli.core.config import ExperimentConfig
from percopt_cli.core.errors import DataError
from percopt_cli.core.reprs import short_repr
from percopt_cli.io.records import BATCH, BATCH_FIELDS, message_class
from percopt_cli.io.runformat import FORMAT_VERSION, LOOPS, V1_BATCH_FIELDS, time_ns, topic
from percopt_cli.runs.simulate import RunResult, Trajectory

__all__ = ["RunLog", "read_run"]

_ARRAYS = [name for name, (_, dtype, _) in BATCH_FIELDS.items() if dtype is not None]
_SCALARS = ("k", "t", "lambda_k")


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
    format : the run-file format version (1 or 2).
    """

    __repr__ = short_repr

    run: RunResult
    config_yaml: str
    version: str
    model_hash: str | None
    samples_read: int
    samples_total: int
    complete: bool
    problem: str = ""
    format: int = FORMAT_VERSION

    def config(self) -> ExperimentConfig:
        """The experiment the run was made with (raises DataError if it no longer validates)."""
        try:
            return ExperimentConfig.model_validate(yaml.safe_load(self.config_yaml))
        except Exception as exc:  # noqa: BLE001 - pydantic or YAML: both mean the same to a user
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise DataError(f"the config stored in the run does not validate with percopt {__version__}: {first}"
                            ) from None


def _batch_v2(data: bytes) -> dict[str, Any]:
    """One protobuf ``percopt.Batch`` as scalars and flat numpy arrays (absent fields: empty)."""
    msg = message_class(BATCH).FromString(data)
    rec: dict[str, Any] = {name: getattr(msg, name) for name in _SCALARS}
    for name in _ARRAYS:
        rec[name] = np.asarray(getattr(msg, name), dtype=BATCH_FIELDS[name][1].replace("|u1", "bool"))
    return rec


def _batch_v1(data: bytes) -> dict[str, Any]:
    """One format-1 JSON ``percopt.Batch``: base64 of little-endian arrays."""
    d = json.loads(data)
    rec: dict[str, Any] = {"k": d["k"], "t": d["t"], "lambda_k": np.nan if d["lambda_k"] is None else d["lambda_k"]}
    for name, (code, _) in V1_BATCH_FIELDS.items():
        rec[name] = np.frombuffer(base64.b64decode(d[name], validate=True), dtype=code)
    return rec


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
        self.end = self.stopped_at = 0  # file size; where the reader stopped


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


class _Scanner:
    """Routes each message of the file to what :func:`read_run` keeps of it."""

    def __init__(self, col: _Collect) -> None:
        self.col = col
        self.batch_topics = {topic(label, None, "episodes"): label for label in LOOPS}
        self.decoders = DecoderFactory()
        self.image_decoder: dict[int, Callable] = {}

    def message(self, rec: Message) -> None:
        col = self.col
        ch = col.channels.get(rec.channel_id)
        if ch is None:
            return
        if ch.topic in self.batch_topics:
            d = _batch_v2(rec.data) if ch.message_encoding == "protobuf" else _batch_v1(rec.data)
            col.batch[self.batch_topics[ch.topic]][int(d["k"])] = d
            return
        parsed = _parse_episode_topic(ch.topic)
        if parsed is None:
            return
        label, e, name = parsed
        if name == "control":
            d = json.loads(rec.data)
            col.control.setdefault((label, e), {})[int(d["k"])] = d["halfplanes"]
        elif name == "camera":
            dec = self.image_decoder.get(ch.id)
            if dec is None:
                dec = self.decoders.decoder_for(ch.message_encoding, col.schemas.get(ch.schema_id))
                if dec is None:
                    return
                self.image_decoder[ch.id] = dec
            img = dec(rec.data)
            col.images.setdefault((label, e), {})[rec.log_time] = _pixels(img)


def _pixels(img) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB of a foxglove RawImage (rgb8) or CompressedImage (png, jpeg)."""
    if hasattr(img, "format"):
        import cv2

        bgr = cv2.imdecode(np.frombuffer(img.data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"a camera image ({img.format}) does not decode")
        return np.ascontiguousarray(bgr[..., ::-1])
    return np.frombuffer(img.data, dtype=np.uint8).reshape(img.height, img.width, 3)


def _records(path: Path, col: _Collect) -> None:
    """Route every record of the file; raises what the stream reader raises on damaged bytes."""
    scanner = _Scanner(col)
    with open(path, "rb") as fh:
        col.end = path.stat().st_size
        reader = StreamReader(fh, validate_crcs=True, record_size_limit=1 << 31)
        try:
            for rec in reader.records:
                if isinstance(rec, Message):
                    scanner.message(rec)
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
        finally:
            col.stopped_at = fh.tell()


def _scan(path: Path, col: _Collect) -> str:
    """Read every record; returns '' or the reason the file stops early."""
    try:
        _records(path, col)
    except InvalidMagic as exc:
        if not col.meta and not col.channels:
            raise DataError(f"{path}: not an MCAP file (bad magic {exc.args[0]!r} at the start); "
                            "pass the run.mcap that percopt simulate wrote") from None
        return "truncated (bad magic at the end)"
    except EndOfFile:
        return "truncated"
    except struct.error as exc:  # a record cut short: at the end of the file, the file was cut
        return "truncated" if col.stopped_at >= col.end else f"corrupt ({exc})"
    except CRCValidationError as exc:
        return f"corrupt ({exc})"
    except (McapError, ValueError, KeyError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        return f"corrupt ({type(exc).__name__}: {exc})"
    except Exception as exc:  # noqa: BLE001 - lz4/zstd/protobuf decoding errors of damaged bytes
        return f"corrupt ({type(exc).__name__}: {exc})"
    return ""


def _stack(records: list[dict], key: str, shape: tuple[int, ...], dtype: Any = np.float64) -> np.ndarray:
    """``(E, K1, ...)`` array of one packed field over the samples."""
    size = int(np.prod(shape))
    for rec in records:
        if rec[key].size != size:
            raise DataError(f"percopt.Batch sample {rec['k']}: field {key} has {rec[key].size} values, "
                            f"expected {size} for shape {list(shape)}")
    arr = np.concatenate([rec[key] for rec in records]) if records else np.zeros(0)
    return arr.reshape((len(records),) + shape).swapaxes(0, 1).astype(dtype)


def _optional(records: list[dict], key: str, E: int, dtype: Any) -> np.ndarray | None:
    """A field that older files or estimators without it leave out: None where no record has it."""
    if not records or not any(key in rec and rec[key].size for rec in records):
        return None
    return _stack(records, key, (E,), dtype)


def _halfplanes(label: str, col: _Collect, E: int, K1: int, n_obs: int) -> np.ndarray | None:
    if not col.control:
        return None
    halfplanes = np.full((E, K1, n_obs, 3), np.nan)
    for (lab, e), per_k in col.control.items():
        if lab != label or e >= E:
            continue
        for k, hp in per_k.items():
            if k < K1 and len(hp) == n_obs * 3:
                halfplanes[e, k] = np.array(hp, dtype=np.float64).reshape(n_obs, 3)
    return halfplanes


def _images(label: str, col: _Collect, E: int, t: np.ndarray) -> np.ndarray | None:
    """The leading episodes whose every image is there, ``(L, K1, H, W, 3)``."""
    stamps = [time_ns(tk) for tk in t]
    kept = []
    for e in range(E):
        per = col.images.get((label, e))
        if per is None or not stamps or any(ns not in per for ns in stamps):
            break
        kept.append(np.stack([per[ns] for ns in stamps]))
    return np.stack(kept) if kept else None


def _npy_load(data: bytes | None) -> np.ndarray | None:
    return None if data is None else np.lib.format.read_array(io.BytesIO(data), allow_pickle=False)


def _trajectory(label: str, col: _Collect, K1: int, meta: dict[str, str], status: tuple[str, ...] | None,
                timings: dict[str, float], x0: list | None) -> Trajectory:
    E = int(meta["episodes"])
    n, m, n_obs = int(meta["state_dim"]), int(meta["input_dim"]), int(meta["n_obs"])
    recs = [col.batch[label][k] for k in range(K1)]
    t = np.array([rec["t"] for rec in recs], dtype=np.float64)
    alive = _stack(recs, "alive", (E,), bool)
    if status is None:
        status = tuple("truncated" if (K1 and alive[e, -1]) else "ended (truncated)" for e in range(E))
    return Trajectory(
        t=t, x=_stack(recs, "x", (E, n)), r=_stack(recs, "r", (E, 2)), x_hat=_stack(recs, "x_hat", (E, 2)),
        u=_stack(recs, "u", (E, m)), u_star=_stack(recs, "u_star", (E, m)), x_star=_stack(recs, "x_star", (E, n)),
        r_star=_stack(recs, "r_star", (E, 2)), z_norm=_stack(recs, "z_norm", (E,)),
        r_err=_stack(recs, "r_err", (E,)), lambda_k=np.array([rec["lambda_k"] for rec in recs], dtype=np.float64),
        waypoint=_stack(recs, "waypoint", (E,), np.int64), fault=_stack(recs, "fault", (E,), bool),
        clearance=_stack(recs, "clearance", (E, n_obs)), alive=alive, status=tuple(status), label=label,
        dense_t=_npy_load(col.attachments.get(f"{label}/dense_t.npy")),
        dense_x=_npy_load(col.attachments.get(f"{label}/dense_x.npy")),
        halfplanes=_halfplanes(label, col, E, K1, n_obs), images=_images(label, col, E, t), timings=dict(timings),
        optimum_ok=_stack(recs, "optimum_ok", (E,), bool),
        x0=None if x0 is None else np.array(x0, dtype=np.float64).reshape(E, n),
        held=_optional(recs, "held", E, bool), confidence=_optional(recs, "confidence", E, np.float64),
        gated=_optional(recs, "gated", E, bool),
    )


def _checked_path(path: Path) -> None:
    if not path.exists():
        raise DataError(f"{path}: no such file; pass a run directory written by percopt simulate")
    if path.is_dir():
        raise DataError(f"{path}: is a directory; expected an MCAP file (RUN_DIR/run.mcap)")
    if path.stat().st_size == 0:
        raise DataError(f"{path}: is empty (0 bytes); not an MCAP file")


def read_run(path: str | Path, *, salvage: bool = False) -> RunLog:
    """Read a run file written by :func:`percopt_cli.io.runlog.write_run` back into both trajectories.

    Reads format 2 and the format 1 of percopt before it (``/episodes`` as JSON; no
    ``held``/``confidence``: those read back as None). Every chunk CRC and the
    data-section CRC are checked. A file that stops early (truncated: the writer was
    killed) or whose CRCs do not match (corrupt) raises :class:`DataError` saying how
    many samples could be salvaged, unless ``salvage``: then the readable samples
    ``0 .. samples_read - 1`` are returned with ``complete=False`` and status
    'truncated' for the episodes alive at the last readable sample ('ended (truncated)'
    for the others: the reason was in the lost part).

    Raises
    ------
    DataError
        Missing file, not an MCAP file, not a percopt run, a newer format, truncated or
        corrupt (unless ``salvage``), or nothing salvageable.
    """
    path = Path(path)
    _checked_path(path)
    col = _Collect()
    problem = _scan(path, col)
    meta = col.meta.get("percopt")
    if meta is None:
        if problem:
            raise DataError(f"{path}: {problem} before the percopt metadata record; nothing can be salvaged")
        raise DataError(f"{path}: an MCAP file but not a percopt run (no 'percopt' metadata record)")
    try:
        fmt = int(meta.get("format", "0"))
        if fmt > FORMAT_VERSION:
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
                  complete=not problem, problem=problem, format=fmt)
