// A second, independent MCAP reader for the tests: TypeScript @mcap/core (npm), CRCs validated.
// Usage: node mcap_counts.mjs FILE.mcap  -> prints one JSON object:
//   {indexed: {topic: count}, stream: {topic: count}, schemas: [[name, encoding]], metadata: [names],
//    attachments: [names], profile}
// "indexed" reads through the summary and chunk indexes (McapIndexedReader), "stream" reads every
// record in order (McapStreamReader, which also checks the data section CRC).
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { decompress } from "fzstd";
import { open, readFile } from "node:fs/promises";

const path = process.argv[2];
const decompressHandlers = {
  zstd: (data, size) => decompress(data, new Uint8Array(Number(size))),
};

const fh = await open(path, "r");
const { size } = await fh.stat();
const readable = {
  size: async () => BigInt(size),
  read: async (offset, length) => {
    const buf = Buffer.alloc(Number(length));
    await fh.read(buf, 0, Number(length), Number(offset));
    return new Uint8Array(buf.buffer, buf.byteOffset, buf.byteLength);
  },
};
const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
const indexed = {};
for await (const msg of reader.readMessages({ validateCrcs: true })) {
  const topic = reader.channelsById.get(msg.channelId).topic;
  indexed[topic] = (indexed[topic] ?? 0) + 1;
}
const metadata = [];
for await (const m of reader.readMetadata()) metadata.push(m.name);
const attachments = [];
for await (const a of reader.readAttachments({ validateCrcs: true })) attachments.push(a.name);
await fh.close();

const stream = new McapStreamReader({ decompressHandlers, validateCrcs: true });
stream.append(new Uint8Array(await readFile(path)));
const topics = new Map();
const counts = {};
let footer = false;
for (let rec; (rec = stream.nextRecord()); ) {
  if (rec.type === "Channel") topics.set(rec.id, rec.topic);
  else if (rec.type === "Message") {
    const t = topics.get(rec.channelId);
    counts[t] = (counts[t] ?? 0) + 1;
  } else if (rec.type === "Footer") footer = true;
}
console.log(JSON.stringify({
  indexed, stream: counts, footer, done: stream.done(),
  schemas: [...reader.schemasById.values()].map((s) => [s.name, s.encoding]),
  metadata, attachments, profile: reader.header.profile,
}));
