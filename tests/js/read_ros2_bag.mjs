// Reads a ROS 2 bag's MCAP file with the readers the Foxglove app uses: @mcap/core for the
// file, @foxglove/rosmsg for its ros2msg schemas, @foxglove/rosmsg2-serialization for the CDR.
// Prints, as one JSON object, the header's profile, each channel's schema and encodings, and
// every message decoded (numbers as numbers, 64-bit integers as strings).
// Usage: node read_ros2_bag.mjs FILE.mcap
import { parse } from "@foxglove/rosmsg";
import { MessageReader } from "@foxglove/rosmsg2-serialization";

import { openMcap } from "./open_mcap.mjs";

const { reader, close } = await openMcap(process.argv[2]);
const readers = new Map();
const channels = {};
for (const ch of reader.channelsById.values()) {
  const schema = reader.schemasById.get(ch.schemaId);
  channels[ch.topic] = {
    schema: schema.name,
    schemaEncoding: schema.encoding,
    messageEncoding: ch.messageEncoding,
  };
  const text = new TextDecoder().decode(schema.data);
  readers.set(ch.id, new MessageReader(parse(text, { ros2: true })));
}
const messages = {};
for await (const msg of reader.readMessages()) {
  const ch = reader.channelsById.get(msg.channelId);
  const value = readers.get(msg.channelId).readMessage(msg.data);
  (messages[ch.topic] ??= []).push(value);
}
await close();
const replacer = (_k, v) =>
  typeof v === "bigint" ? v.toString() : ArrayBuffer.isView(v) ? Array.from(v) : v;
console.log(JSON.stringify({ profile: reader.header.profile, channels, messages }, replacer));
