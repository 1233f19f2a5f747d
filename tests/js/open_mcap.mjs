// Opens an MCAP file with the TypeScript MCAP reader (@mcap/core), as Foxglove does: an indexed
// reader over the file, with the decompressors of @mcap/support. Used by read_export.mjs and
// read_ros2_bag.mjs. Returns { reader, close }.
import { open } from "node:fs/promises";

import { McapIndexedReader } from "@mcap/core";
import { loadDecompressHandlers } from "@mcap/support";

export async function openMcap(path) {
  const handle = await open(path, "r");
  const readable = {
    size: async () => BigInt((await handle.stat()).size),
    read: async (offset, length) => {
      const buffer = new Uint8Array(Number(length));
      await handle.read(buffer, 0, Number(length), Number(offset));
      return buffer;
    },
  };
  const reader = await McapIndexedReader.Initialize({
    readable,
    decompressHandlers: await loadDecompressHandlers(),
  });
  return { reader, close: () => handle.close() };
}
