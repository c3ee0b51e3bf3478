"""Live view: the Foxglove SDK's WebSocket server, fed with the messages the MCAP writers write.

``vsplan servo --live`` / ``vsplan run --live`` open a :func:`live_view`; every
:class:`~vsplan.logging.writer.McapLogWriter` opened inside it sends each message it writes, with the same
topic, schema, encoding, bytes and log time, to the server as well. Foxglove connects with
"Open connection -> Foxglove WebSocket -> ws://localhost:8765" and shows the run while the file is being
written. Nothing waits for a viewer: with no client connected the SDK drops the messages.

The server has its own ``foxglove.Context`` (nothing else logged in the process reaches it). The active
server is held in a :class:`contextvars.ContextVar` for the duration of the ``with`` block only.
"""

from __future__ import annotations

import contextvars
from collections.abc import Iterator
from contextlib import contextmanager

import foxglove

from vsplan.errors import LiveViewError  # noqa: F401  (re-exported under the old name)

DEFAULT_PORT = 8765

BACKLOG = 8192
"""Messages buffered per client (the SDK's default is 1024; a plan stage writes thousands in a second)."""

_ACTIVE: contextvars.ContextVar[LiveServer | None] = contextvars.ContextVar("vsplan_live_server", default=None)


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
        try:
            self._server = foxglove.start_server(
                name="vsplan", host=host, port=int(port), context=self._context,
                message_backlog_size=BACKLOG,  # per client; the oldest messages go first when a viewer lags
            )  # fmt: skip
        except Exception as exc:  # the SDK raises its own error type for a port in use
            raise LiveViewError(f"cannot start the Foxglove WebSocket server on {host}:{port}: {exc} "
                                "(choose another --port)") from exc
        self._channels: dict[str, foxglove.Channel] = {}

    @property
    def port(self) -> int:
        """The port the server listens on."""
        return int(self._server.port)

    def log(self, topic: str, schema: tuple[str, str, bytes], message_encoding: str, data: bytes,
            log_time_ns: int) -> None:
        """Send one encoded message; the channel is advertised on a topic's first message.

        Parameters
        ----------
        schema : tuple of (str, str, bytes)
            ``(name, encoding, data)`` of the topic's schema, as written to the MCAP file.
        """
        ch = self._channels.get(topic)
        if ch is None:
            name, encoding, schema_data = schema
            ch = foxglove.Channel(
                topic, schema=foxglove.Schema(name=name, encoding=encoding, data=schema_data),
                message_encoding=message_encoding, context=self._context,
            )  # fmt: skip
            self._channels[topic] = ch
        ch.log(data, log_time=int(log_time_ns))

    def stop(self) -> None:
        """Close the channels and stop the server."""
        for ch in self._channels.values():
            ch.close()
        self._channels.clear()
        self._server.stop()


def active_live_server() -> LiveServer | None:
    """The server of the enclosing :func:`live_view`, or None."""
    return _ACTIVE.get()


@contextmanager
def live_view(port: int = DEFAULT_PORT, host: str = "127.0.0.1") -> Iterator[LiveServer]:
    """Run the block with a live Foxglove WebSocket server that the MCAP writers also feed."""
    server = LiveServer(port, host)
    token = _ACTIVE.set(server)
    try:
        yield server
    finally:
        _ACTIVE.reset(token)
        server.stop()
