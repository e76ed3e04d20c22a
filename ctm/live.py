"""A live view of a run in Foxglove: a WebSocket server with the log's channels and schemas.

The recorder logs every message it writes to the MCAP here too, so Foxglove (Open connection →
Foxglove WebSocket → ws://HOST:PORT) plots `/telemetry.dq_hat[0]` while the run goes on. The
server has a context of its own, so nothing else logged through foxglove-sdk in the process
reaches it.
"""

from __future__ import annotations

import foxglove

from common.messages import MESSAGES, json_schema_bytes
from ctm.log import topic


class LiveView:
    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self.context = foxglove.Context()
        # Channels first: a client that connects at once is then told of all of them in one go.
        self.channels = {
            kind: foxglove.Channel(
                topic(kind),
                schema=foxglove.Schema(name=struct.__name__, encoding="jsonschema", data=json_schema_bytes(struct)),
                message_encoding="json",
                context=self.context,
            )
            for kind, struct in MESSAGES.items()
        }
        self.server = foxglove.start_server(name="ctm", host=host, port=port, context=self.context)

    def log(self, kind: str, data: bytes, log_time_ns: int) -> None:
        """Forward one JSON-encoded message, as the MCAP got it."""
        self.channels[kind].log(data, log_time=log_time_ns)

    def close(self) -> None:
        self.server.stop()
