"""--scheduler peers that are not what they claim: each fails in one line naming the address, in time.

Every fake peer listens on 127.0.0.1 only, on a port the OS picks, and is stopped by its
fixture; no test connects to any other address.
"""

from __future__ import annotations

import contextlib
import http.server
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from percopt_cli.core.errors import ArgumentError
from percopt_cli.runs import dask_peer


@contextlib.contextmanager
def serving(handle, port=0):
    """A TCP server on 127.0.0.1 that calls ``handle(conn) -> conn to keep or None`` per
    connection in a thread; yields its port, then closes what it kept and itself."""
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", port))
    srv.listen(8)
    srv.settimeout(0.1)
    stop = threading.Event()
    conns = []

    def serve():
        while not stop.is_set():
            try:
                c, _ = srv.accept()
            except OSError:
                continue
            kept = handle(c)
            if kept is not None:
                conns.append(kept)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        yield srv.getsockname()[1]
    finally:
        stop.set()
        t.join(2)
        for c in conns:
            c.close()
        srv.close()


@contextlib.contextmanager
def fake_peer(answer=None, close=False, port=0):
    """A TCP server on 127.0.0.1 that, per connection, sends ``answer`` (bytes), closes at
    once (``close``), or says nothing until the client leaves."""

    def handle(c):
        if answer is not None:
            with contextlib.suppress(OSError):
                c.sendall(answer)
        if close:
            c.close()
            return None
        return c

    with serving(handle, port) as p:
        yield p


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def problem(address: str, timeout: float = 1.0, fn=dask_peer.probe) -> tuple[str, float]:
    """The one line ``fn`` refuses ``address`` with, and how long it took."""
    t0 = time.monotonic()
    with pytest.raises(ArgumentError) as exc:
        fn(address, timeout)
    assert len(exc.value.problems) == 1
    line = exc.value.problems[0]
    assert "\n" not in line and line.startswith(f"--scheduler {address}: ")
    return line, time.monotonic() - t0


def test_a_closed_port_is_not_reachable():
    port = closed_port()
    line, dt = problem(f"tcp://127.0.0.1:{port}")
    assert f"cannot reach a Dask scheduler within 1 s (connection refused: nothing listens on port {port})" in line


def test_a_peer_that_accepts_and_says_nothing_is_refused_within_the_timeout():
    with fake_peer() as port:
        line, dt = problem(f"tcp://127.0.0.1:{port}", timeout=0.5)
    assert "not a Dask scheduler: it accepted the connection but sent no greeting within 0.5 s" in line
    assert dt >= 0.45  # it waited for the greeting (the bound of connect: test_an_http_server_...)


def test_http_bytes_read_as_a_huge_frame_length_are_refused_without_allocating():
    answer = b"HTTP/1.0 400 Bad Request\r\nContent-Type: text/html\r\n\r\n<html></html>"
    (length,) = struct.unpack("<Q", answer[:8])
    assert length > 2**60  # what distributed would have tried to allocate (3.07 EiB)
    with fake_peer(answer) as port:
        line, dt = problem(f"tcp://127.0.0.1:{port}")
    assert line.endswith("not a Dask scheduler: it answered b'HTTP/1.0'... (a web server), which is not Dask's "
                         "protocol (read as a message length: 3.0 EiB)")


@pytest.mark.parametrize("answer, expect", [
    (b"\xff" * 8, "it answered b'\\xff\\xff\\xff\\xff\\xff\\xff\\xff\\xff'..., which is not Dask's protocol"),
    (struct.pack("<Q", 40) + b"\x01" * 40, "its first message is not a Dask handshake"),
    (struct.pack("<Q", 40) + b"\x01" * 10, "its first message is not a Dask handshake"),
    (b"", "it closed the connection without a greeting"),
])
def test_garbage_and_truncated_greetings(answer, expect):
    with fake_peer(answer, close=True) as port:
        line, dt = problem(f"tcp://127.0.0.1:{port}")
    assert f"not a Dask scheduler: {expect}" in line


def test_an_http_server_is_refused_through_the_whole_connect(tmp_path):
    """python -m http.server waits for a request: distributed used to hang past --connect-timeout."""
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), http.server.SimpleHTTPRequestHandler)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    try:
        line, dt = problem(f"tcp://127.0.0.1:{srv.server_address[1]}", timeout=1.0, fn=dask_peer.connect)
    finally:
        srv.shutdown()
        srv.server_close()
    assert "not a Dask scheduler" in line
    assert dt < 1.0 + 5.0  # --connect-timeout bounds the whole handshake (generous: a busy machine)


def test_tls_to_a_plain_peer_fails_in_one_line_within_the_timeout():
    with fake_peer() as port:
        line, dt = problem(f"tls://127.0.0.1:{port}", timeout=1.0, fn=dask_peer.connect)
    assert line.endswith("tls:// needs the TLS settings of the Dask config (distributed.comm.tls.*), and none are set")
    assert dt < 1.0 + 5.0


@pytest.fixture
def tls_peer(tmp_path):
    """A TLS server on 127.0.0.1 (self-signed certificate, made with the openssl tool) that
    completes the TLS handshake and then says nothing."""
    import shutil
    import ssl
    import subprocess

    if shutil.which("openssl") is None:
        pytest.skip("no openssl tool to make a test certificate")
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    other = tmp_path / "other.pem"  # a CA that signed nothing of the peer's
    for k, c in ((key, cert), (tmp_path / "other-key.pem", other)):
        subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(k), "-out",
                        str(c), "-days", "1", "-subj", "/CN=127.0.0.1"], check=True, capture_output=True)
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.load_cert_chain(cert, key)

    def handle(c):
        c.settimeout(2)
        with contextlib.suppress(OSError, ssl.SSLError):
            return ctx.wrap_socket(c, server_side=True)
        return None

    with serving(handle) as port:
        yield port, other


def test_tcp_to_a_tls_server_is_a_silent_peer(tls_peer):
    # A TLS server waits for the client's hello: to a tcp:// client it says nothing.
    line, _ = problem(f"tcp://127.0.0.1:{tls_peer[0]}", timeout=0.5)
    assert "it accepted the connection but sent no greeting" in line and "a TLS one needs tls://" in line


def test_tls_to_a_tls_server_that_is_not_dask(tls_peer):
    port, other_ca = tls_peer
    line, dt = problem(f"tls://127.0.0.1:{port}", timeout=1.0, fn=dask_peer.connect)
    assert line.endswith("tls:// needs the TLS settings of the Dask config (distributed.comm.tls.*), and none are set")
    assert dt < 1.0 + 5.0
    # with TLS settings (a CA that did not sign the peer's certificate): the handshake fails, in one line
    import dask

    tls = {"ca-file": str(other_ca), "client": {"cert": str(other_ca),
                                                "key": str(other_ca.with_name("other-key.pem"))}}
    with dask.config.set({"distributed.comm.tls": tls}):
        line, dt = problem(f"tls://127.0.0.1:{port}", timeout=1.0, fn=dask_peer.connect)
    assert "not a Dask scheduler" in line and dt < 1.0 + 5.0


def test_the_dashboard_port_gets_the_hint():
    try:
        ctx = fake_peer(port=dask_peer.DASHBOARD_PORT)
        port = ctx.__enter__()
    except OSError:
        pytest.skip("port 8787 is taken on this machine")
    try:
        line, _ = problem(f"tcp://127.0.0.1:{port}", timeout=0.3)
    finally:
        ctx.__exit__(None, None, None)
    assert line.endswith("; port 8787 is the Dask dashboard (a web page), the scheduler is usually on port 8786")


@pytest.mark.parametrize("address", ["tcp://127.0.0.1", "tcp://:80", "tcp://127.0.0.1:notaport"])
def test_malformed_addresses(address):
    with pytest.raises(ArgumentError, match="expected tcp://HOST:PORT"):
        dask_peer.split_address(address)


def test_a_real_scheduler_passes_the_probe():
    distributed = pytest.importorskip("distributed")
    import asyncio

    async def main():
        async with distributed.Scheduler(host="127.0.0.1", port=0, dashboard=False) as s:
            await asyncio.get_running_loop().run_in_executor(None, dask_peer.probe, s.address, 5.0)
            return s.address

    assert asyncio.run(main()).startswith("tcp://127.0.0.1:")


def test_sweep_against_an_http_server_is_one_line_exit_2_and_leaves_nothing(tmp_path):
    """The issue's case: `percopt sweep --scheduler tcp://...` where a web server answers."""
    from typer.testing import CliRunner

    from percopt_cli.cli.main import app

    base = Path(__file__).resolve().parents[1] / "configs" / "roundabout.yaml"
    grid = tmp_path / "tiny.yaml"
    grid.write_text(f"name: tiny\nbase: {base}\nset: {{simulation.horizon: 6}}\naxes:\n  controller.eta: [0.1, 0.3]\n"
                    "compute:\n  simulate: {episodes: 2}\n")
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), http.server.SimpleHTTPRequestHandler)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    address = f"tcp://127.0.0.1:{srv.server_address[1]}"
    try:
        res = CliRunner().invoke(app, ["sweep", str(grid), "--out", str(tmp_path / "o"), "--scheduler", address,
                                       "--connect-timeout", "1"])
    finally:
        srv.shutdown()
        srv.server_close()
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert lines == [f"error: --scheduler {address}: not a Dask scheduler: it accepted the connection but sent no "
                     "greeting within 1 s (a scheduler greets at once; a TLS one needs tls://)"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny.yaml"]


# ------------------------------------------------------------------ quiet peers (issue 33)


def _greeting() -> bytes:
    """A Dask-like handshake frame, as a scheduler sends it first: it passes the probe."""
    from distributed.protocol.core import dumps
    from distributed.protocol.utils import pack_frames

    payload = pack_frames(dumps({"op": "handshake", "python": (3, 12, 0), "pickle-protocol": 5}))
    return struct.pack("<Q", len(payload)) + payload


@pytest.mark.parametrize("timeout", ["inf", "nan", "-inf"])
def test_a_non_finite_connect_timeout_is_bad_input(timeout):
    for fn in (dask_peer.probe, dask_peer.connect):
        with pytest.raises(ArgumentError, match=rf"--connect-timeout: must be a finite number of seconds > 0 \(got "
                                                 rf"{timeout}\)"):
            fn("tcp://127.0.0.1:1", float(timeout))


@pytest.mark.slow
@pytest.mark.parametrize("after", ["junk", "huge"])
def test_a_peer_that_greets_then_misbehaves_gets_one_line_and_no_library_log(after, tmp_path):
    """After a good greeting, junk or a 1 TiB frame length: distributed's own WARNING or logged
    CRITICAL traceback used to follow the line. A subprocess: distributed logs to the real stderr."""
    pytest.importorskip("distributed")
    tail = b"\x07junk that is no msgpack frame" * 4 if after == "junk" else struct.pack("<Q", 1 << 40)
    base = Path(__file__).resolve().parents[1] / "configs" / "roundabout.yaml"
    grid = tmp_path / "tiny.yaml"
    grid.write_text(f"name: tiny\nbase: {base}\nset: {{simulation.horizon: 6}}\naxes:\n  controller.eta: [0.1, 0.3]\n")
    with fake_peer(_greeting() + tail) as port:
        res = subprocess.run([sys.executable, "-m", "percopt_cli", "sweep", str(grid), "--out", str(tmp_path / "o"),
                              "--scheduler", f"tcp://127.0.0.1:{port}", "--connect-timeout", "2"],
                             capture_output=True, text=True, timeout=120)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2, res.stderr
    assert len(lines) == 1 and lines[0].startswith(f"error: --scheduler tcp://127.0.0.1:{port}: "), res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny.yaml"]
