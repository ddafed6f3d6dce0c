"""percopt's own protobuf records: descriptors built in Python, and a fast packed encoder.

The messages (``percopt.Batch`` of run.mcap, the training curves of train.mcap) are
described by a ``FileDescriptorProto`` built here -- there is no ``.proto`` file to
compile -- and registered in the MCAP file with ``mcap-protobuf-support`` like the
Foxglove types, so any protobuf reader (Foxglove, ``mcap_protobuf.decoder``, protobuf's
``descriptor_pool`` from the schema bytes) decodes them.

Why an own encoder: a ``percopt.Batch`` of 1,000 episodes holds about 22,000 doubles, and
filling protobuf's generated classes with them (``msg.x.extend(array)``) takes most of a
large log's time budget (docs/performance-logging.md). Packed repeated fields are, on the wire, a tag, a length
and the little-endian bytes of the array, so :func:`encode_batch` writes them straight from
numpy (``tobytes``) and writes the scalar fields by hand. It follows the message's
descriptor (field numbers, types) and the tests decode its output with protobuf's own
parser. Reading uses protobuf's parser (:func:`message_class`), which is fast.

:func:`poses_in_frame` encodes a ``foxglove.PosesInFrame`` of every episode the same
way: each pose is a fixed-size record (the four doubles that are not always zero),
built for all episodes at once as a numpy structured array.
"""

from __future__ import annotations

import functools
import struct
from typing import Any

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

__all__ = ["BATCH", "BATCH_FIELDS", "message_class", "encode_batch", "poses_in_frame", "curve_message_class", "FILE"]

FILE = "percopt/records.proto"
_F = descriptor_pb2.FieldDescriptorProto

#: name -> (protobuf type, numpy dtype of the packed array or None for a scalar, meaning).
#: The arrays are row-major ``(E, dim)``: episode ``e``'s component ``j`` is ``field[e * dim + j]``.
BATCH_FIELDS: dict[str, tuple[int, str | None, str]] = {
    "k": (_F.TYPE_UINT32, None, "sample index"),
    "t": (_F.TYPE_DOUBLE, None, "sample time k tau, seconds"),
    "lambda_k": (_F.TYPE_DOUBLE, None, "barrier weight lambda_k"),
    "episodes": (_F.TYPE_UINT32, None, "number of episodes E"),
    "state_dim": (_F.TYPE_UINT32, None, "n: entries of x per episode"),
    "input_dim": (_F.TYPE_UINT32, None, "m: entries of u per episode"),
    "n_obs": (_F.TYPE_UINT32, None, "number of obstacles: entries of clearance per episode"),
    "x": (_F.TYPE_DOUBLE, "<f8", "plant state x_k, (E, n)"),
    "r": (_F.TYPE_DOUBLE, "<f8", "position r_k, (E, 2), metres"),
    "x_hat": (_F.TYPE_DOUBLE, "<f8", "estimated position, (E, 2), metres"),
    "u": (_F.TYPE_DOUBLE, "<f8", "input u_k, (E, m)"),
    "u_star": (_F.TYPE_DOUBLE, "<f8", "optimal input u*_k, (E, m)"),
    "x_star": (_F.TYPE_DOUBLE, "<f8", "optimal state x*_k, (E, n)"),
    "r_star": (_F.TYPE_DOUBLE, "<f8", "optimal position r*_k, (E, 2), metres"),
    "z_norm": (_F.TYPE_DOUBLE, "<f8", "|z_k|, (E,)"),
    "r_err": (_F.TYPE_DOUBLE, "<f8", "|r_k - r*_k|, (E,), metres"),
    "waypoint": (_F.TYPE_SFIXED32, "<i4", "active waypoint, (E,)"),
    "fault": (_F.TYPE_BOOL, "|u1", "the step was skipped, (E,)"),
    "clearance": (_F.TYPE_DOUBLE, "<f8", "signed clearance per obstacle, (E, n_obs), metres"),
    "alive": (_F.TYPE_BOOL, "|u1", "the episode is still running, (E,)"),
    "optimum_ok": (_F.TYPE_BOOL, "|u1", "the optimum u*_k was found, (E,)"),
    "held": (_F.TYPE_BOOL, "|u1", "the step was held: confidence below perception.reject_below or gated, (E,)"),
    "confidence": (_F.TYPE_DOUBLE, "<f8", "the estimator's confidence, (E,); absent when it gives none"),
    "gated": (_F.TYPE_BOOL, "|u1", "the step was held by the motion gate (perception.gate), (E,)"),
}
BATCH = "percopt.Batch"

def _message(fd: descriptor_pb2.FileDescriptorProto, name: str, fields: list[tuple[str, int, bool]]) -> None:
    msg = fd.message_type.add(name=name)
    for number, (fname, ftype, repeated) in enumerate(fields, start=1):
        msg.field.add(name=fname, number=number, type=ftype,
                      label=_F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL)


def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fd = descriptor_pb2.FileDescriptorProto(name=FILE, package="percopt", syntax="proto3")
    _message(fd, "Batch", [(name, ftype, dtype is not None) for name, (ftype, dtype, _) in BATCH_FIELDS.items()])
    return fd


_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(_file_descriptor())


@functools.cache
def message_class(full_name: str) -> Any:
    """The generated class of one of percopt's messages (``message_class("percopt.Batch")``)."""
    return message_factory.GetMessageClass(_POOL.FindMessageTypeByName(full_name))


def curve_message_class(name: str, fields: list[str]) -> Any:
    """A message ``percopt.train.<name>`` with one ``double`` field per name, in that order.

    The training curves' records are whatever numbers the trainer logs; each history list
    gets its own message type, built here (in a pool of its own) from its keys.
    """
    fd = descriptor_pb2.FileDescriptorProto(name=f"percopt/train/{name}.proto", package="percopt.train",
                                            syntax="proto3")
    _message(fd, name, [(f, _F.TYPE_DOUBLE, False) for f in fields])
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(f"percopt.train.{name}"))


# --------------------------------------------------------------------------- the encoder


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _tag(number: int, wire: int) -> bytes:
    return _varint((number << 3) | wire)


#: (name, tag bytes, numpy dtype or None, protobuf type) per field of percopt.Batch, in field order.
_BATCH_LAYOUT = [
    (name, _tag(number, 2 if dtype else (1 if ftype == _F.TYPE_DOUBLE else 0)), dtype, ftype)
    for number, (name, (ftype, dtype, _)) in enumerate(BATCH_FIELDS.items(), start=1)
]


def encode_batch(values: dict[str, Any]) -> bytes:
    """The wire bytes of a ``percopt.Batch`` with ``values`` (one per field; None or empty: absent).

    Scalars are written even when zero (a proto3 reader takes them as they are); repeated
    fields are packed from the array's bytes in the field's dtype (:data:`BATCH_FIELDS`).
    Fields come in field-number order, so the same values give the same bytes.
    """
    parts: list[bytes] = []
    for name, tag, dtype, ftype in _BATCH_LAYOUT:
        v = values.get(name)
        if v is None:
            continue
        if dtype is not None:
            data = np.ascontiguousarray(v, dtype=dtype).tobytes()
            if data:
                parts += [tag, _varint(len(data)), data]
        elif ftype == _F.TYPE_DOUBLE:
            parts += [tag, struct.pack("<d", float(v))]
        else:
            parts += [tag, _varint(int(v))]
    return b"".join(parts)


# --------------------------------------------------------------------------- PosesInFrame

# One pose inside foxglove.PosesInFrame.poses (field 3): tag, length, then Pose{position
# (1): Vector3{x (1), y (2)}, orientation (2): Quaternion{z (3), w (4)}}. The fields that
# are always 0 here (position z, orientation x and y) are left out, as proto3 does with zeros.
_POSE = np.dtype([
    ("tag", "u1"), ("len", "u1"),
    ("p_tag", "u1"), ("p_len", "u1"), ("px_t", "u1"), ("px", "<f8"), ("py_t", "u1"), ("py", "<f8"),
    ("q_tag", "u1"), ("q_len", "u1"), ("qz_t", "u1"), ("qz", "<f8"), ("qw_t", "u1"), ("qw", "<f8"),
])
assert _POSE.itemsize == 42 and not _POSE.isalignedstruct
_POSE_CONST = {"tag": 0x1A, "len": 40, "p_tag": 0x0A, "p_len": 18, "px_t": 0x09, "py_t": 0x11,
               "q_tag": 0x12, "q_len": 18, "qz_t": 0x19, "qw_t": 0x21}


def poses_in_frame(ns: int, frame_id: str, position: np.ndarray, theta: np.ndarray) -> bytes:
    """``foxglove.PosesInFrame`` bytes: one pose per row, ``(a, b, 0)`` turned by ``theta`` about z.

    ``position (E, 2)``; ``theta (E,)``. Non-finite values are written as 0 (a pose with
    NaN would not draw); the all-episode ``percopt.Batch`` keeps them.
    """
    pos = np.nan_to_num(np.asarray(position, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    th = np.nan_to_num(np.asarray(theta, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    rec = np.empty(pos.shape[0], dtype=_POSE)
    for name, value in _POSE_CONST.items():
        rec[name] = value
    rec["px"], rec["py"] = pos[:, 0], pos[:, 1]
    rec["qz"], rec["qw"] = np.sin(th / 2), np.cos(th / 2)
    frame = frame_id.encode()
    stamp = _tag(1, 0) + _varint(ns // 1_000_000_000) + _tag(2, 0) + _varint(ns % 1_000_000_000)
    return b"".join([_tag(1, 2), _varint(len(stamp)), stamp, _tag(2, 2), _varint(len(frame)), frame,
                     rec.tobytes()])
