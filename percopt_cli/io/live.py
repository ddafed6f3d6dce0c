"""``--live PORT``: serve a run.mcap or train.mcap over the Foxglove WebSocket protocol (``foxglove-sdk``).

:class:`LiveServer` listens on ``127.0.0.1:PORT`` from the start of the command (a port in
use is bad input before anything runs); when the file is written, :meth:`LiveServer.serve`
advertises every channel of it with its own schema (protobuf descriptors, JSON schemas),
waits for a client to subscribe (Foxglove: *Open connection* -> ``ws://127.0.0.1:PORT``),
and sends every message in log-time order, paced in the file's own time, sped up so that
the whole replay takes at most ``longest`` seconds. It returns when the replay is done.
Needs ``pip install 'percopt[live]'``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from percopt_cli.core.errors import ArgumentError

__all__ = ["LiveServer", "SUBPROTOCOL"]

SUBPROTOCOL = "foxglove.sdk.v1"
"""The WebSocket subprotocol a client asks for (foxglove-sdk 0.30)."""


class LiveServer:
    """A Foxglove WebSocket server on ``host:port`` (port 0: any free one; :attr:`port` says which)."""

    def __init__(self, port: int, host: str = "127.0.0.1", name: str = "percopt") -> None:
        try:
            import foxglove
        except ImportError:
            raise ArgumentError("--live needs foxglove-sdk: pip install 'percopt[live]'") from None
        if not 0 <= int(port) <= 65535:
            raise ArgumentError(f"--live {port}: not a port number (0-65535)")
        self._fg = foxglove
        self.context = foxglove.Context()
        self.subscribed: set[str] = set()
        self._first = threading.Event()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=int(port), context=self.context,
                                                server_listener=self)
        except RuntimeError as exc:
            reason = str(exc).split(": ", 1)[-1]
            raise ArgumentError(f"--live {port}: cannot listen on {host}:{port} ({reason})") from None
        self.host, self.port = host, int(self.server.port)
        self._channels: list[Any] = []

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    # ServerListener: the SDK calls these from its own thread
    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.subscribed.add(channel.topic)
        self._first.set()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        self.subscribed.discard(channel.topic)

    def on_client_advertise(self, client: Any, channel: Any) -> None:  # pragma: no cover - no client publishing
        pass

    def on_client_unadvertise(self, client: Any, client_channel_id: int) -> None:  # pragma: no cover
        pass

    def serve(self, path: Path, *, wait: float | None = None, settle: float = 2.0, longest: float = 30.0,
              linger: float = 1.0,
              announce: Callable[[str], None] | None = None) -> int:
        """Replay ``path`` to the clients (module docstring); the number of messages sent.

        ``wait``: seconds to wait for a first subscription (None: until one comes); ``settle``:
        at most this many seconds for the client's other subscriptions after the first (less
        when it has subscribed to every topic); ``longest``: the replay's
        longest duration (0: no pacing); ``linger``: seconds to keep serving after the last message.
        """
        from mcap.reader import make_reader

        with open(path, "rb") as fh:
            reader = make_reader(fh)
            summary = reader.get_summary()
            channels = {}
            for cid, ch in summary.channels.items():
                sch = summary.schemas.get(ch.schema_id)
                schema = None if sch is None else self._fg.Schema(name=sch.name, encoding=sch.encoding, data=sch.data)
                channels[cid] = self._fg.Channel(ch.topic, schema=schema, message_encoding=ch.message_encoding,
                                                 context=self.context)
            self._channels = list(channels.values())
            if announce is not None:
                announce(f"live: serving {path.name} ({len(channels)} topics) on {self.url}; waiting for a client "
                         "(Foxglove: Open connection)")
            if not self._first.wait(wait):
                return 0
            topics = {ch.topic for ch in summary.channels.values()}
            until = time.monotonic() + settle  # the client's other subscriptions (all, or what its panels show)
            while time.monotonic() < until and not topics <= self.subscribed:
                time.sleep(0.02)
            time.sleep(0.05)
            stats = summary.statistics
            span = (stats.message_end_time - stats.message_start_time) / 1e9 if stats else 0.0
            speed = max(1.0, span / longest) if longest > 0 and span > 0 else None
            start, t0, sent = None, time.monotonic(), 0
            for _, ch, msg in reader.iter_messages(log_time_order=True):
                if speed is not None:
                    start = msg.log_time if start is None else start
                    ahead = (msg.log_time - start) / 1e9 / speed - (time.monotonic() - t0)
                    if ahead > 0:
                        time.sleep(ahead)
                channels[ch.id].log(msg.data, log_time=msg.log_time)
                sent += 1
        time.sleep(linger)  # the server sends from its own queue: let it drain before the command closes it
        return sent

    def close(self) -> None:
        for ch in self._channels:
            ch.close()
        self.server.stop()

    def __enter__(self) -> LiveServer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
