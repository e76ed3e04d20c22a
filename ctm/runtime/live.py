"""A live view of a run in Foxglove: a WebSocket server with the log's channels and schemas.

The recorder logs every message it writes to the MCAP here too, the views (ctm.runtime.views) included,
so Foxglove or Lichtblick (Open connection → Foxglove WebSocket → ws://HOST:PORT) plots
`/telemetry.dq_hat[0]` and shows the arm in 3D while the run goes on. The
server has a context of its own, so nothing else logged through foxglove-sdk in the process
reaches it.
"""

from __future__ import annotations

import foxglove

from ctm.runtime.log import channel_schemas


class LiveView:
    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self.context = foxglove.Context()
        # Channels first: a client that connects at once is then told of all of them in one go.
        self.channels = {
            topic: foxglove.Channel(
                topic,
                schema=foxglove.Schema(name=name, encoding="jsonschema", data=data),
                message_encoding="json",
                context=self.context,
            )
            for topic, (name, data) in channel_schemas().items()
        }
        self.server = foxglove.start_server(name="ctm", host=host, port=port, context=self.context)

    def log(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """Forward one JSON-encoded message, as the MCAP got it."""
        self.channels[topic].log(data, log_time=log_time_ns)

    def close(self) -> None:
        self.server.stop()
