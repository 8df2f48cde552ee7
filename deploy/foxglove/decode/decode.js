// Reads a MAO-Pose MCAP session the way the Foxglove app does (@mcap/core with @mcap/support's
// decompression, protobuf channels decoded by protobufjs from the FileDescriptorSet each schema
// carries) and prints, per topic, its schema, message encoding, message count and what the drawn
// messages hold. Exit 1 on a message or schema it cannot read.
//   npm ci && node decode.js SESSION.mcap
const fs = require("fs/promises");
const { McapIndexedReader } = require("@mcap/core");
const { FileHandleReadable } = require("@mcap/nodejs");
const { loadDecompressHandlers } = require("@mcap/support");
const protobuf = require("protobufjs");
const { FileDescriptorSet } = require("protobufjs/ext/descriptor");

const PRIMITIVES = ["arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"];

function summarise(topic, schemaName, message) {
  if (schemaName === "foxglove.SceneUpdate") {
    for (const entity of message.entities ?? []) {
      for (const kind of PRIMITIVES) topic[kind] = (topic[kind] ?? 0) + (entity[kind]?.length ?? 0);
    }
  } else if (schemaName === "foxglove.FrameTransform") {
    topic.child_frames = [...new Set([...(topic.child_frames ?? []), message.childFrameId])].sort();
  } else if (schemaName === "foxglove.ImageAnnotations") {
    topic.points = (topic.points ?? 0) + (message.points ?? []).reduce((n, a) => n + (a.points?.length ?? 0), 0);
  }
}

async function main(path) {
  const handle = await fs.open(path, "r");
  const reader = await McapIndexedReader.Initialize({
    readable: new FileHandleReadable(handle), decompressHandlers: await loadDecompressHandlers() });
  const decoders = new Map();  // channel id -> protobuf type
  for (const [id, channel] of reader.channelsById) {
    const schema = reader.schemasById.get(channel.schemaId);
    if (schema?.encoding === "protobuf") {
      decoders.set(id, protobuf.Root.fromDescriptor(FileDescriptorSet.decode(schema.data)).lookupType(schema.name));
    }
  }
  const topics = {};
  for await (const record of reader.readMessages()) {
    const channel = reader.channelsById.get(record.channelId);
    const schemaName = reader.schemasById.get(channel.schemaId)?.name ?? "";
    const topic = topics[channel.topic] ??= { schema: schemaName, encoding: channel.messageEncoding, messages: 0 };
    topic.messages += 1;
    const type = decoders.get(record.channelId);
    if (type) summarise(topic, schemaName, type.toObject(type.decode(record.data)));
    else if (channel.messageEncoding === "json") JSON.parse(Buffer.from(record.data).toString("utf8"));
  }
  await handle.close();
  console.log(JSON.stringify(topics, null, 1));
}

main(process.argv[2]).catch((error) => {
  console.error(`decode.js: ${process.argv[2]}: ${error.message}`);
  process.exit(1);
});
