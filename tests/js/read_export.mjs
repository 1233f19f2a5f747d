// Reads an MCAP file with the TypeScript MCAP reader (@mcap/core) and prints, as one JSON
// object, what a Foxglove user would get from it: its schemas and channels, and the content of
// the well-known messages, decoded with the protobuf descriptors the file carries.
// Usage: node read_export.mjs FILE.mcap
import { protobufFromBinaryDescriptor } from "@mcap/support";

import { openMcap } from "./open_mcap.mjs";

const { reader, close } = await openMcap(process.argv[2]);

const schemas = [...reader.schemasById.values()].map((s) => ({ name: s.name, encoding: s.encoding }));
const types = new Map();
for (const s of reader.schemasById.values()) {
  if (s.encoding === "protobuf") {
    types.set(s.id, protobufFromBinaryDescriptor(s.data).lookupType(s.name));
  }
}
const channels = {};
for (const c of reader.channelsById.values()) {
  channels[c.topic] = {
    schema: reader.schemasById.get(c.schemaId)?.name ?? "",
    messageEncoding: c.messageEncoding,
    count: 0,
  };
}
const entities = {}; // topic -> entity id -> counts of primitives of its last update
const transforms = {}; // child frame -> [first, last] translation
const logs = [];
const decoded = {}; // topic -> messages that decoded
for await (const msg of reader.readMessages()) {
  const channel = reader.channelsById.get(msg.channelId);
  const topic = channel.topic;
  channels[topic].count += 1;
  let obj;
  if (channel.messageEncoding === "json") {
    obj = JSON.parse(new TextDecoder().decode(msg.data));
  } else {
    const type = types.get(channel.schemaId);
    obj = type.toObject(type.decode(msg.data), { longs: Number, enums: String, defaults: true });
  }
  decoded[topic] = (decoded[topic] ?? 0) + 1;
  const schema = channels[topic].schema;
  if (schema === "foxglove.SceneUpdate") {
    for (const e of obj.entities) {
      (entities[topic] ??= {})[e.id] = {
        frame_id: e.frame_id,
        lines: e.lines.length,
        line_points: e.lines.map((l) => l.points.length),
        cubes: e.cubes.length,
        spheres: e.spheres.length,
        arrows: e.arrows.length,
        updates: ((entities[topic] ?? {})[e.id]?.updates ?? 0) + 1,
      };
    }
  } else if (schema === "foxglove.FrameTransforms") {
    for (const t of obj.transforms) {
      const key = `${t.parent_frame_id}->${t.child_frame_id}`;
      const xyz = [t.translation.x, t.translation.y, t.translation.z];
      transforms[key] = [transforms[key]?.[0] ?? xyz, xyz, (transforms[key]?.[2] ?? 0) + 1];
    }
  } else if (schema === "foxglove.Log") {
    logs.push({ name: obj.name, level: obj.level, message: obj.message.slice(0, 80) });
  }
}
await close();
console.log(JSON.stringify({ schemas, channels, decoded, entities, transforms, logs }));
