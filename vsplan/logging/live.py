"""Live view: the Foxglove SDK's WebSocket server, fed with the messages the MCAP writers write.

``vsplan servo --live`` / ``vsplan run --live`` open a :func:`live_view`; every
:class:`~vsplan.logging.writer.McapLogWriter` opened inside it sends each message it writes, with the same
topic, schema, encoding, bytes and log time, to the server as well (subprotocol ``foxglove.sdk.v1``).
Foxglove connects with "Open connection -> Foxglove WebSocket -> ws://localhost:8765" and shows the run while
the file is being written. Nothing waits for a viewer.

The view is complete whenever a viewer connects, because the server keeps what it would otherwise drop:

* **held until subscribed**: a channel's messages logged while no client is subscribed to it (the SDK would
  drop them: a channel is advertised with its first message, and a client subscribes a round trip later)
  are kept and sent to the next client that subscribes, in order, before anything newer. A viewer present
  from the start so receives every message of every channel it subscribes to, first ones included; one
  connecting after the plan stage receives every plan message that nobody watched. At most
  :data:`HOLD_MESSAGES` messages and :data:`HOLD_BYTES` bytes are held per channel (the oldest go first).
* **latched**: a client subscribing to a channel that another client already receives gets the channel's
  latest message (e.g. the calibration the image panel needs, the plan's path, scene and result, the
  servo's outcome). The Python SDK can send to all subscribers only (:class:`foxglove.websocket.Client`
  exposes no sink id), so the clients already subscribed receive that message a second time.
* **linger**: the SDK's ``stop`` drops what a client has not read yet, so after the run the server stays
  up (:meth:`LiveServer.linger`, ``--linger``) until every client that subscribed has disconnected, or at
  most :data:`LINGER_S` seconds.

The server has its own ``foxglove.Context`` (nothing else logged in the process reaches it). The active
server is held in a :class:`contextvars.ContextVar` for the duration of the ``with`` block only.
"""

from __future__ import annotations

import contextvars
import threading
import time
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import foxglove
from foxglove.websocket import ChannelView, Client, ServerListener

from vsplan.errors import LiveViewError

DEFAULT_PORT = 8765

BACKLOG = 16384
"""Messages queued per client (the SDK's default is 1024; a plan stage writes thousands in a second, and
a late subscriber receives the held messages of every channel at once)."""

HOLD_MESSAGES = 4096
"""Messages held per channel while no client is subscribed to it."""

HOLD_BYTES = 32 * 1024 * 1024
"""Bytes held per channel while no client is subscribed to it."""

LINGER_S = 5.0
"""Seconds the server stays up after the run at most (``--linger``), for viewers to receive the rest."""

_ACTIVE: contextvars.ContextVar[LiveServer | None] = contextvars.ContextVar("vsplan_live_server", default=None)


@dataclass
class _Channel:
    """A channel, its subscribers (client ids), its latest message and the messages held for the next one."""

    channel: foxglove.Channel
    subscribers: set[int] = field(default_factory=set)
    latest: tuple[bytes, int] | None = None
    held: deque[tuple[bytes, int]] = field(default_factory=deque)
    held_bytes: int = 0

    def hold(self, data: bytes, log_time_ns: int) -> None:
        self.held.append((data, log_time_ns))
        self.held_bytes += len(data)
        while len(self.held) > HOLD_MESSAGES or (self.held_bytes > HOLD_BYTES and len(self.held) > 1):
            self.held_bytes -= len(self.held.popleft()[0])

    def take_held(self) -> list[tuple[bytes, int]]:
        out = list(self.held)
        self.held.clear()
        self.held_bytes = 0
        return out


class _Listener(ServerListener):
    """The SDK's callbacks (called on its threads) forwarded to the :class:`LiveServer`."""

    def __init__(self, server: LiveServer) -> None:
        self._server = server

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        self._server._subscribed(client.id, channel.topic)

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        self._server._unsubscribed(client.id, channel.topic)


class LiveServer:
    """A running Foxglove WebSocket server and the channels advertised on it.

    Parameters
    ----------
    port : int, optional
        TCP port (0 picks a free one; :attr:`port` tells which).
    host : str, optional
        Interface to bind (default loopback only).
    """

    def __init__(self, port: int = DEFAULT_PORT, host: str = "127.0.0.1") -> None:
        self._context = foxglove.Context()
        self._changed = threading.Condition()  # guards the channels' state; notified on (un)subscription
        self._channels: dict[str, _Channel] = {}
        self._ever_subscribed = False
        try:
            self._server = foxglove.start_server(
                name="vsplan", host=host, port=int(port), context=self._context, server_listener=_Listener(self),
                message_backlog_size=BACKLOG,  # per client; the oldest messages go first when a viewer lags
            )  # fmt: skip
        except Exception as exc:  # the SDK raises its own error type for a port in use
            raise LiveViewError(
                f"cannot start the Foxglove WebSocket server on {host}:{port}: {exc} (choose another --port)"
            ) from exc

    @property
    def port(self) -> int:
        """The port the server listens on."""
        return int(self._server.port)

    def log(
        self, topic: str, schema: tuple[str, str, bytes], message_encoding: str, data: bytes, log_time_ns: int
    ) -> None:
        """Send one encoded message (or hold it while nobody is subscribed); a topic's first message
        advertises its channel.

        Parameters
        ----------
        schema : tuple of (str, str, bytes)
            ``(name, encoding, data)`` of the topic's schema, as written to the MCAP file.
        """
        data, log_time_ns = bytes(data), int(log_time_ns)
        with self._changed:
            ch = self._channels.get(topic)
            if ch is None:
                name, encoding, schema_data = schema
                ch = self._channels[topic] = _Channel(foxglove.Channel(
                    topic, schema=foxglove.Schema(name=name, encoding=encoding, data=schema_data),
                    message_encoding=message_encoding, context=self._context,
                ))  # fmt: skip
            ch.latest = (data, log_time_ns)
            if ch.subscribers:
                ch.channel.log(data, log_time=log_time_ns)
            else:
                ch.hold(data, log_time_ns)

    def _subscribed(self, client_id: int, topic: str) -> None:
        """A client subscribed: send it the held messages, or else the latest one (latch)."""
        with self._changed:
            ch = self._channels.get(topic)
            if ch is None:  # pragma: no cover - the SDK advertises only channels created in log()
                return
            ch.subscribers.add(client_id)
            self._ever_subscribed = True
            replay = ch.take_held() or ([ch.latest] if ch.latest is not None else [])
            for data, log_time_ns in replay:  # the SDK has subscribed the client's sink before calling back
                ch.channel.log(data, log_time=log_time_ns)
            self._changed.notify_all()

    def _unsubscribed(self, client_id: int, topic: str) -> None:
        with self._changed:
            ch = self._channels.get(topic)
            if ch is not None:
                ch.subscribers.discard(client_id)
            self._changed.notify_all()

    def subscribed_clients(self) -> set[int]:
        """Ids of the clients subscribed to at least one channel now."""
        with self._changed:
            return set().union(*(ch.subscribers for ch in self._channels.values()))

    def linger(self, seconds: float = LINGER_S) -> float:
        """Keep serving until every client that subscribed has disconnected, at most ``seconds`` (s).

        With no client ever subscribed it waits the whole time (a viewer may still connect and receive the
        held and latched messages). Ctrl-C ends the wait.

        Returns
        -------
        float
            Seconds waited.
        """
        t0 = time.monotonic()

        def viewers_left() -> bool:
            return self._ever_subscribed and not any(ch.subscribers for ch in self._channels.values())

        try:
            with self._changed:
                self._changed.wait_for(viewers_left, timeout=max(0.0, float(seconds)))
        except KeyboardInterrupt:
            pass
        return time.monotonic() - t0

    def stop(self) -> None:
        """Close the channels and stop the server."""
        with self._changed:
            channels = list(self._channels.values())
            self._channels.clear()
        for ch in channels:
            ch.channel.close()
        self._server.stop()


def active_live_server() -> LiveServer | None:
    """The server of the enclosing :func:`live_view`, or None."""
    return _ACTIVE.get()


@contextmanager
def live_view(port: int = DEFAULT_PORT, host: str = "127.0.0.1", linger_s: float | None = None) -> Iterator[LiveServer]:
    """Run the block with a live Foxglove WebSocket server that the MCAP writers also feed.

    When the block ends without an error the server lingers (:meth:`LiveServer.linger`, ``linger_s``,
    default :data:`LINGER_S`) before it stops.
    """
    server = LiveServer(port, host)
    token = _ACTIVE.set(server)
    try:
        yield server
        server.linger(LINGER_S if linger_s is None else linger_s)
    finally:
        _ACTIVE.reset(token)
        server.stop()
