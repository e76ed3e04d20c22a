"""The MCAP is one Foxglove opens and plots: JSON messages, object schemas, flat number arrays."""

import json
from pathlib import Path

from mcap.reader import make_reader

from ctm.common.messages import MESSAGES
from ctm.runtime.views import VIEW_TOPICS
from ctm.common.scenario import load_scenario
from ctm.apps.pool import record_inproc


def test_every_channel_is_json_with_an_object_schema_of_flat_arrays(tmp_path: Path) -> None:
    path = record_inproc(load_scenario("paper-2link", ["duration=0.05"]), tmp_path / "run.mcap", "fmt")
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == {f"/{kind}" for kind in MESSAGES} | set(VIEW_TOPICS)  # the viewers' too (ctm.runtime.views)
        for channel in channels.values():
            schema = summary.schemas[channel.schema_id]
            body = json.loads(schema.data)
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            assert body["type"] == "object" and "$ref" not in json.dumps(body)
        q = json.loads(summary.schemas[channels["/state"].schema_id].data)["properties"]["q"]
        assert q["type"] == "array" and q["items"]["type"] == "number"  # plottable as /state.q[0]
        _, _, first = next(reader.iter_messages(topics=["/state"]))
        assert isinstance(json.loads(first.data)["q"][0], float)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        assert json.loads(metadata["ctm.run"]["scenario"])["name"] == "paper-2link"
        assert metadata["ctm.run"]["version.eclipse-zenoh"] != "absent"
