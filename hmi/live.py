"""A live view of a run in Foxglove: the run log's topics streamed as they are written, over
Foxglove's WebSocket protocol (foxglove-sdk, the `live` extra). Open Foxglove, "Open connection",
ws://localhost:PORT. The messages and their schemas are the run log's (hmi.runlog), the rig in 3D
among them (hmi.scene3d), so a layout made on a live run opens a saved one too.
"""

from __future__ import annotations

import json

from models.errors import InvalidValue

DEFAULT_PORT = 8765  # Foxglove's own default


class LiveView:
    """A Foxglove WebSocket server on `port` (0: any free one; `port` says which after) with one
    channel a topic, each with its JSON schema; `log(topic, message, stamp_ns)` streams a message."""

    def __init__(self, schemas: dict[str, tuple[str, dict]], port: int = DEFAULT_PORT, host: str = "127.0.0.1"):
        try:
            import foxglove
        except ImportError:
            raise InvalidValue("--live needs foxglove-sdk: install the live extra (pip install -e '.[live]')") from None
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name="mimir", host=host, port=port, context=self._context)
        except RuntimeError as error:
            raise InvalidValue(f"cannot serve the live view on {host}:{port} ({error}); give --live another port") from None
        self.port = self._server.port
        self._channels = {topic: foxglove.Channel(topic, message_encoding="json", context=self._context,
                                                  schema=foxglove.Schema(name=name, encoding="jsonschema",
                                                                         data=json.dumps(schema).encode()))
                          for topic, (name, schema) in schemas.items()}

    def log(self, topic: str, data: bytes, stamp_ns: int) -> None:
        """One message, as the run log's JSON bytes, at `stamp_ns` (the run's time)."""
        self._channels[topic].log(data, log_time=stamp_ns)

    def close(self) -> None:
        self._server.stop()
