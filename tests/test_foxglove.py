"""Foxglove: image encodings (size and decoding), the heading and r*/u markers, and --live over WebSocket."""

from __future__ import annotations

import base64
import json
import re
import socket
import struct
import threading
import time
from dataclasses import replace

import cv2
import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from test_runlog import synthetic_config, synthetic_run
from typer.testing import CliRunner

from percopt_cli.cli.main import app
from percopt_cli.io.live import SUBPROTOCOL, LiveServer
from percopt_cli.io.runlog import read_run, write_run


def _camera(path):
    decoders = DecoderFactory()
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[decoders])
        return [(s.name, m) for s, _, _, m in reader.iter_decoded_messages(topics=["/episode_0/camera"])]


@pytest.mark.parametrize("encoding", ["raw", "png", "jpeg"])
def test_each_image_encoding_reads_back(tmp_path, encoding):
    run, _ = synthetic_run()
    imgs = run.perception.images  # smooth images (JPEG's case): a gradient per episode and sample
    L, S, H, W, _ = imgs.shape
    ramp = np.linspace(0, 1, H)[:, None] * np.linspace(0, 1, W)[None, :]
    smooth = (ramp[None, None, :, :, None] * np.arange(1, 4) * 60 + np.arange(S)[None, :, None, None, None]
              + 20 * np.arange(L)[:, None, None, None, None]).clip(0, 255).astype(np.uint8)
    run = replace(run, perception=replace(run.perception, images=smooth))
    cfg = synthetic_config(image_encoding=encoding)
    path = write_run(tmp_path / "run.mcap", run, cfg)
    (name, msg), *_ = _camera(path)
    assert name == ("foxglove.RawImage" if encoding == "raw" else "foxglove.CompressedImage")
    back = read_run(path).run.perception.images
    want = run.perception.images[: back.shape[0]]
    if encoding == "jpeg":  # lossy: close, and exactly what OpenCV decodes from the stored bytes
        assert msg.format == "jpeg" and np.abs(back.astype(int) - want).mean() < 3
        again = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        np.testing.assert_array_equal(back[0, 0], again)
    else:
        np.testing.assert_array_equal(back, want)


def test_the_scene_has_the_heading_arrow_and_the_markers(tmp_path):
    run, cfg = synthetic_run()
    path = write_run(tmp_path / "run.mcap", run, cfg)
    with open(path, "rb") as fh:
        msgs = [m for _, _, _, m in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=["/scene"])]
    ents = {e.id: e for m in msgs for e in m.entities}
    body = ents["episode_0/vehicle/body"]
    assert body.frame_locked and len(body.arrows) == 1 and body.arrows[0].pose.orientation.w == 1.0  # along +x
    k = 5
    step = [m for m in msgs if any(e.id == "episode_1/markers" for e in m.entities)][k]
    (marks,) = [e for e in step.entities if e.id == "episode_1/markers"]
    (disc,), (diamond,) = marks.cylinders, marks.cubes
    np.testing.assert_allclose([disc.pose.position.x, disc.pose.position.y], run.perception.r_star[1, k], atol=1e-12)
    np.testing.assert_allclose([diamond.pose.position.x, diamond.pose.position.y], run.perception.u[1, k], atol=1e-12)


def _decoder(channel):
    if channel["encoding"] == "json":
        return json.loads
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"])).FromString


def _subscribe_all(port, deadline):
    """Connect, subscribe to every channel as it is advertised, decode one message of each; {topic: decoded}.

    The server creates every channel before it sends (io/live.py), and the socket keeps order: by the
    first data message every advertisement has arrived."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    got, channels, subs = {}, {}, {}
    with connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=10) as ws:
        while not (got and len(got) == len(channels)) and time.monotonic() < deadline:
            try:
                frame = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            except ConnectionClosed:  # the server ended its replay: what came is what the test judges
                break
            if isinstance(frame, str):
                m = json.loads(frame)
                gone = re.fullmatch(r"Unknown channel ID: (\d+)", m.get("message", "")) if m["op"] == "status" else None
                if gone:  # foxglove-sdk 0.30 may refuse a subscription sent the instant a channel is advertised
                    time.sleep(0.05)
                    sid = next(i for i, c in subs.items() if c == int(gone.group(1)))
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": sid, "channelId": subs[sid]}]}))
                if m["op"] == "advertise":
                    new = [c for c in m["channels"] if c["id"] not in channels]
                    channels.update({c["id"]: c for c in new})
                    start = len(subs)
                    subs.update({start + i: c["id"] for i, c in enumerate(new)})
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": start + i, "channelId": c["id"]} for i, c in enumerate(new)]}))
                continue
            assert frame[0] == 1  # message data
            sub, _ts = struct.unpack("<IQ", frame[1:13])
            ch = channels[subs[sub]]
            got.setdefault(ch["topic"], _decoder(ch)(frame[13:]))
    return got, {c["topic"] for c in channels.values()}


@pytest.mark.slow
def test_a_websocket_client_decodes_a_message_of_every_topic(tmp_path):
    run, cfg = synthetic_run()
    path = write_run(tmp_path / "run.mcap", run, cfg)
    with open(path, "rb") as fh:
        topics = {c.topic for c in make_reader(fh).get_summary().channels.values()}
    with LiveServer(0) as server:
        sent = []
        t = threading.Thread(target=lambda: sent.append(server.serve(path, wait=20, longest=2.0)))
        t.start()
        got, advertised = _subscribe_all(server.port, time.monotonic() + 30)
        t.join(30)
    assert advertised == topics and set(got) == topics
    assert got["/episodes"].k == 0 and list(got["/episodes"].z_norm) == list(run.perception.z_norm[:, 0])
    assert got["/episode_0/metrics"]["z_norm"] == run.perception.z_norm[0, 0]
    assert got["/episode_0/camera"].format == "png" and {tf.child_frame_id for tf in got["/tf"].transforms} >= {
        "episode_0/vehicle"}


def _busy_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    return s, s.getsockname()[1]


def test_live_on_a_port_in_use_is_one_line_and_writes_nothing(tmp_path):
    sock, port = _busy_port()
    try:
        from percopt_cli.core.shipped import shipped_path

        for cmd in (["simulate", str(shipped_path("roundabout")), "--out", str(tmp_path / "run"),
                     "--set", "simulation.horizon=5"],
                    ["train", str(shipped_path("paper")), "--out", str(tmp_path / "model"), "--epochs", "1"]):
            r = CliRunner().invoke(app, cmd + ["--live", str(port)], catch_exceptions=False)
            assert r.exit_code == 2, r.stderr
            lines = r.stderr.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith(f"error: --live {port}: cannot listen on 127.0.0.1:{port}")
            assert "in use" in lines[0]
        assert not list(tmp_path.iterdir())
    finally:
        sock.close()


@pytest.mark.slow
def test_simulate_live_serves_the_run_it_wrote(tmp_path):
    """The command as a user runs it (a subprocess), a client on 127.0.0.1 that retries until the file is served."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from percopt_cli.core.shipped import shipped_path

    sock, port = _busy_port()
    sock.close()  # a free port (the race with another process is accepted in a test)
    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, "-m", "percopt_cli", "simulate", str(shipped_path("roundabout")), "--out",
           str(tmp_path / "run"), "--set", "simulation.horizon=10", "--live", str(port)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONPATH=str(root)))
    try:
        deadline = time.monotonic() + 120
        got = advertised = None
        while time.monotonic() < deadline and got is None:
            try:
                got, advertised = _subscribe_all(port, deadline)
            except (OSError, TimeoutError):
                time.sleep(0.5)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert got is not None and set(got) == advertised and "/episode_0/camera" in got, (sorted(got), advertised)
    assert "live: serving run.mcap" in err
