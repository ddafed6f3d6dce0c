"""Is the peer at ``--scheduler tcp://HOST:PORT`` a Dask scheduler? Asked before distributed talks to it.

distributed trusts the first 8 bytes a peer sends as the length of its first message:
an HTTP server's ``HTTP/1.0`` reads as 3 EiB and ends in ``MemoryError`` inside
``distributed.comm.tcp``, and a server that accepts and says nothing (``python -m
http.server``, the dashboard on 8787 waiting for a request) hangs the connect past its
timeout. So :func:`probe` opens the connection itself, within one deadline, and reads the
greeting a Dask scheduler sends as soon as it accepts (its handshake, a small msgpack
mapping with the peer's ``python`` version), refusing anything else with one line that
names the address. :func:`connect` then runs ``distributed.Client`` under the rest of the
same deadline and turns any failure of it into such a line too.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import math
import socket
import struct
import sys
import threading
import time
from typing import Any
from urllib.parse import urlsplit

from percopt_cli.core.errors import ArgumentError
from percopt_cli.core.resources import format_bytes

__all__ = ["probe", "connect", "split_address", "MAX_GREETING"]

MAX_GREETING = 1 << 20
"""A scheduler's greeting is a few hundred bytes; a longer claimed length is not Dask's protocol."""

DASHBOARD_PORT = 8787
SCHEDULER_PORT = 8786


def split_address(address: str) -> tuple[str, str, int]:
    """``tcp://HOST:PORT`` -> ``(scheme, host, port)``; IPv6 hosts in brackets."""
    parts = urlsplit(address)
    try:
        port = parts.port
    except ValueError:
        port = None
    if not parts.hostname or port is None:
        raise ArgumentError(f"--scheduler {address}: expected tcp://HOST:PORT (the Dask scheduler's address)")
    return parts.scheme, parts.hostname, port


def _hint(port: int) -> str:
    if port == DASHBOARD_PORT:
        return (f"; port {DASHBOARD_PORT} is the Dask dashboard (a web page), the scheduler is usually on port "
                f"{SCHEDULER_PORT}")
    return ""


class _Deadline:
    def __init__(self, seconds: float) -> None:
        self.seconds = seconds
        self.end = time.monotonic() + seconds

    def left(self) -> float:
        return max(0.001, self.end - time.monotonic())


def _read(sock: socket.socket, n: int, deadline: _Deadline) -> bytes:
    """Exactly ``n`` bytes (fewer only if the peer closes), by the deadline (``TimeoutError``)."""
    buf = bytearray()
    while len(buf) < n:
        sock.settimeout(deadline.left())
        chunk = sock.recv(min(n - len(buf), 1 << 16))
        if not chunk:
            break
        buf += chunk
    return bytes(buf)


def _looks_like_greeting(payload: bytes) -> bool:
    """distributed's frames of a handshake: a mapping with the peer's ``python`` version."""
    try:
        from distributed.protocol.core import loads
        from distributed.protocol.utils import unpack_frames

        frames, more = unpack_frames(payload, partial=True)
        if more:
            return False
        msg = loads(frames, deserialize=False)
    except Exception:  # noqa: BLE001 - whatever the bytes were, they are not a greeting
        return False
    return isinstance(msg, dict) and "python" in msg


def _unreachable(address: str, port: int, seconds: float, why: str) -> ArgumentError:
    return ArgumentError(f"--scheduler {address}: cannot reach a Dask scheduler within {seconds:g} s ({why}); check "
                         f"the address or start one with `dask scheduler`{_hint(port)}")


def _not_dask(address: str, port: int, what: str) -> ArgumentError:
    return ArgumentError(f"--scheduler {address}: not a Dask scheduler: {what}{_hint(port)}")


def probe(address: str, timeout: float) -> None:
    """Connect to ``address`` and read a Dask scheduler's greeting within ``timeout`` seconds.

    Raises
    ------
    ArgumentError
        One line naming the address: not reachable (refused, no answer, unknown host), or
        reachable but not a Dask scheduler (silent, closed, other bytes, a huge frame
        length). ``tls://`` peers are only checked for reachability here (their greeting
        comes after the TLS handshake, which :func:`connect` bounds).
    """
    check_timeout(timeout)
    scheme, host, port = split_address(address)
    deadline = _Deadline(timeout)
    try:
        sock = socket.create_connection((host, port), timeout=deadline.left())
    except socket.gaierror:
        raise _unreachable(address, port, timeout, f"unknown host {host}") from None
    except ConnectionRefusedError:
        raise _unreachable(address, port, timeout, f"connection refused: nothing listens on port {port}") from None
    except TimeoutError:
        raise _unreachable(address, port, timeout, f"no answer from {host}") from None
    except OSError as exc:
        raise _unreachable(address, port, timeout, exc.strerror or type(exc).__name__) from None
    with contextlib.closing(sock):
        if scheme != "tcp":
            return
        try:
            head = _read(sock, 8, deadline)
            if len(head) < 8:
                raise _not_dask(address, port, "it closed the connection without a greeting")
            (length,) = struct.unpack("<Q", head)
            if not 16 <= length <= MAX_GREETING:
                web = " (a web server)" if head.startswith(b"HTTP/") else ""
                raise _not_dask(address, port, f"it answered {head!r}...{web}, which is not Dask's protocol (read "
                                f"as a message length: {format_bytes(length)})")
            payload = _read(sock, length, deadline)
        except TimeoutError:
            raise _not_dask(address, port, f"it accepted the connection but sent no greeting within {timeout:g} s "
                            "(a scheduler greets at once; a TLS one needs tls://)") from None
        except OSError as exc:
            raise _unreachable(address, port, timeout, exc.strerror or type(exc).__name__) from None
    if len(payload) < length or not _looks_like_greeting(payload):
        raise _not_dask(address, port, f"its first message is not a Dask handshake ({payload[:24]!r}...)")


def connect(address: str, timeout: float) -> Any:
    """A ``distributed.Client`` of the scheduler at ``address``, the whole handshake within ``timeout`` s.

    Raises
    ------
    ArgumentError
        From :func:`probe`, or any failure of the client (TLS errors included) in one line.
    """
    check_timeout(timeout)
    from distributed import Client  # before the clock starts: importing it takes a second or two

    deadline = _Deadline(timeout)
    probe(address, timeout)
    got: dict[str, Any] = {}

    def attempt() -> None:
        try:
            got["client"] = Client(address, timeout=deadline.left())
        except BaseException as exc:  # noqa: BLE001 - every failure becomes one line below
            got["error"] = (type(exc).__name__, str(exc))

    # A daemon thread: a peer that stalls distributed past its own timeout cannot hold the exit.
    # distributed's and asyncio's own reports of a failing peer (a WARNING, a logged CRITICAL
    # traceback) are silenced while it runs: the user gets the one line below. They stay
    # silenced if the thread outlives the deadline (it may still log on its way out).
    quiet = _QuietLoggers()
    with _quiet_client_del():
        t = threading.Thread(target=attempt, name="percopt-dask-connect", daemon=True)
        t.start()
        t.join(deadline.left() + 1.0)
    if not t.is_alive():
        quiet.restore()
    _, _, port = split_address(address)
    if t.is_alive():
        raise _not_dask(address, port, f"the Dask handshake did not finish within {timeout:g} s")
    if "error" in got:
        raise _client_error(address, port, timeout, *got["error"])
    return got["client"]


def _client_error(address: str, port: int, timeout: float, what: str, text: str) -> ArgumentError:
    if "ssl_context" in text:
        return ArgumentError(f"--scheduler {address}: tls:// needs the TLS settings of the Dask config "
                             "(distributed.comm.tls.*), and none are set")
    if "SSL" in what or "ssl" in text.lower() or "certificate" in text.lower():
        return _not_dask(address, port, f"the TLS handshake failed ({what}: {text[:120]})")
    if what in ("OSError", "TimeoutError", "ConnectionRefusedError", "CommClosedError"):
        return _unreachable(address, port, timeout, f"{what}: {text[:120]}" if text else what)
    return _not_dask(address, port, f"the Dask handshake failed ({what}: {text[:120]})")


def check_timeout(timeout: float) -> None:
    """A connect timeout is a finite number of seconds > 0 (inf or nan are bad input, not a hang)."""
    if not isinstance(timeout, (int, float)) or not math.isfinite(timeout) or timeout <= 0:
        raise ArgumentError(f"--connect-timeout: must be a finite number of seconds > 0 (got {timeout})")


QUIET = ("distributed", "asyncio", "tornado")


class _QuietLoggers:
    """Disable the loggers under :data:`QUIET` (each existing child too: a disabled parent
    still passes its children's records to its handlers) until :meth:`restore`."""

    def __init__(self) -> None:
        names = [n for n in logging.root.manager.loggerDict if n.split(".")[0] in QUIET] + list(QUIET)
        self.saved = [(lg, lg.disabled) for lg in map(logging.getLogger, set(names))]
        for lg, _ in self.saved:
            lg.disabled = True

    def restore(self) -> None:
        for lg, was in self.saved:
            lg.disabled = was


@contextlib.contextmanager
def _quiet_client_del():
    """A Client whose constructor failed is closed again by its ``__del__`` when collected,
    which times out on a dead peer and prints a traceback ("Exception ignored in ...").
    Collect it here, with that one report silenced."""
    previous = sys.unraisablehook

    def hook(unraisable) -> None:
        if "Client.__del__" not in repr(getattr(unraisable, "object", "")):
            previous(unraisable)

    sys.unraisablehook = hook
    try:
        yield
    finally:
        gc.collect()
        sys.unraisablehook = previous
