// What a Foxglove-family viewer makes of each channel of a log: Foxglove Studio's own
// parseJsonSchema (its mcap-support package, as @foxglove/studio-base ships it compiled; see
// foxglove_family.py) run on each channel's schema, then on its first message, as the JSON branch of
// its parseChannel does. A channel it throws on is one the viewer drops, with its error.
//
// node parse_channels.js PARSER.js < [{topic, messageEncoding, schemaName, schemaEncoding, schema, message}]
// prints {topic: {ok: true, fields: [...]}, or {ok: false, error: "..."}}
"use strict";

const { parseJsonSchema } = require(process.argv[2]);

function parse(channel) {
  if (channel.messageEncoding !== "json" || channel.schemaEncoding !== "jsonschema") {
    throw new Error(`not a JSON channel with a JSON Schema: ${channel.messageEncoding}, ${channel.schemaEncoding}`);
  }
  const { datatypes, postprocessValue } = parseJsonSchema(JSON.parse(channel.schema), channel.schemaName);
  if (channel.message !== null) {
    postprocessValue(JSON.parse(channel.message));
  }
  return datatypes.get(channel.schemaName).definitions.map((field) => field.name);
}

const channels = JSON.parse(require("fs").readFileSync(0, "utf8"));
const verdicts = {};
for (const channel of channels) {
  try {
    verdicts[channel.topic] = { ok: true, fields: parse(channel) };
  } catch (err) {
    verdicts[channel.topic] = { ok: false, error: String(err.message) };
  }
}
process.stdout.write(JSON.stringify(verdicts));
