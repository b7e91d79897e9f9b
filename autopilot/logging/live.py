"""The live view: a Foxglove WebSocket server (foxglove-sdk) publishing the flight as it happens,
on the same topics and schemas as its MCAP log, so a layout made for a log works live too.

`LiveView` is the sink a `FoxgloveAdapter` writes to (json_channel, write_encoded, write_later, time_ns: the
FlightLog interface the adapter uses), so the Foxglove topics (/tf, /pose/*, /mission/path,
/nmpc/horizon, /location, /log) are encoded once, by the adapter; the plain bus topics (/power,
/nmpc/status, /reference, ...) are encoded as FlightLog encodes them, and only while a client
subscribes to their channel (the truth alone is 400 Hz); the adapter's topics, decimated to 50 Hz
and less, are encoded either way and dropped by the SDK when nobody listens. Messages are stamped
with sim time, as in the log. The mission path and the static
transform are published once per plan: they are sent again to each client that subscribes later.

Bound to 127.0.0.1 only; `quadpilot sitl --foxglove [PORT]` and `quadpilot fly --foxglove [PORT]`
start it (default port 8765, Foxglove's), and Foxglove connects to ws://localhost:PORT.
"""

from __future__ import annotations

import json
from typing import Any

import foxglove
from foxglove.websocket import ServerListener

from autopilot.logging.flight_log import NOT_LOGGED, FlightLog
from autopilot.logging.foxglove import FoxgloveAdapter
from autopilot.logging.schema import json_schema, to_json_bytes

DEFAULT_PORT = 8765
HOST = "127.0.0.1"
LATCHED = frozenset({"/mission/path", "/tf_static"})  # published once, re-sent to late subscribers


class LiveView(ServerListener):
    """The server and the sink. A ServerListener (on_subscribe re-sends what is latched); the SDK's
    class gives the other callbacks, which the server calls too (on_unsubscribe at every disconnect)."""

    def __init__(self, port: int = DEFAULT_PORT, name: str = "quadpilot"):
        self._context = foxglove.Context()
        self._channels: dict[str, Any] = {}
        self._latched: dict[str, tuple[Any, int, bytes]] = {}
        try:
            self.server = foxglove.start_server(name=name, host=HOST, port=port, context=self._context,
                                                server_listener=self)
        except Exception as exc:  # noqa: BLE001  (the SDK raises its own error types for a taken port)
            raise OSError(f"Foxglove live view: cannot serve on {HOST}:{port}: {exc}") from None
        self.port = self.server.port

    # --- the sink FoxgloveAdapter writes to -----------------------------------------------------

    time_ns = staticmethod(FlightLog.time_ns)

    def json_channel(self, topic: str, schema_name: str, schema: Any) -> Any:
        ch = self._channels.get(topic)
        if ch is None:
            data = schema if isinstance(schema, bytes) else json.dumps(schema, separators=(",", ":")).encode()
            ch = self._channels[topic] = foxglove.Channel(
                topic, schema=foxglove.Schema(name=schema_name, encoding="jsonschema", data=data),
                message_encoding="json", context=self._context)
        return ch

    def write_encoded(self, channel: Any, t_ns: int, data: bytes) -> None:
        topic = channel.topic()
        if topic in LATCHED:
            self._latched[topic] = (channel, t_ns, data)
        if channel.has_sinks():
            channel.log(data, log_time=t_ns)

    def write_later(self, channel: Any, t_ns: int, encode: Any, arg: Any) -> None:
        """FlightLog.write_later's: here at once (nothing here waits for the step's answer)."""
        for data in encode(arg):
            self.write_encoded(channel, t_ns, data)

    # --- the plain bus topics -------------------------------------------------------------------

    def _on_message(self, topic: str, msg: Any) -> None:
        if topic in NOT_LOGGED:
            return
        ch = self._channels.get(topic)
        if ch is None:
            ch = self.json_channel(topic, type(msg).__name__, json_schema(type(msg)))
        t_ns = self.time_ns(msg.t)
        if t_ns is not None and ch.has_sinks():
            ch.log(to_json_bytes(msg), log_time=t_ns)

    def attach(self, bus: Any, projection: Any = None) -> None:
        """Publish what `bus` carries: the plain topics and, through a FoxgloveAdapter, Foxglove's."""
        bus.subscribe_all(self._on_message)
        FoxgloveAdapter(self, projection).attach(bus)

    # --- foxglove.websocket.ServerListener --------------------------------------------------------

    def on_subscribe(self, _client: Any, channel: Any) -> None:
        latched = self._latched.get(channel.topic)
        if latched is not None:
            ch, t_ns, data = latched
            ch.log(data, log_time=t_ns)

    def close(self) -> None:
        self.server.stop()


def serve(bus: Any, projection: Any, port: int, log=print) -> LiveView:
    """Start the live view of `bus` on 127.0.0.1:`port` and say where it is."""
    view = LiveView(port)
    view.attach(bus, projection)
    log(f"autopilot: Foxglove live view on ws://localhost:{view.port} (Foxglove: Open connection, "
        "Foxglove WebSocket)")
    return view
