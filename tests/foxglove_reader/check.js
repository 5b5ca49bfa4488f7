// Read an MCAP file with Foxglove's own TypeScript MCAP reader (@mcap/core's McapIndexedReader,
// zstd chunks through @foxglove/wasm-zstd, as the Foxglove app does) and report, per channel, the
// problems the Foxglove app's channel parser raises: unsupported message encodings, schemas it
// cannot turn into datatypes, messages that do not parse.
//
// The channel rules follow the Foxglove app's mcap-support parseChannel / parseJsonSchema (not
// published on npm, so written out here): "json" with a "jsonschema" schema (or none); the schema
// an object whose fields are boolean, string (contentEncoding none or base64), number, integer,
// object, array of those, or a oneOf of numeric consts (an enum); anything else is a problem.
//
// Usage: node check.js FILE.mcap  -> one JSON object on stdout:
//   {"channels": [{"topic", "encoding", "schema", "messages", "problems": [...]}], "messages": N}
"use strict";

const fs = require("fs");
const { McapIndexedReader } = require("@mcap/core");
const zstd = require("@foxglove/wasm-zstd");

class FileReadable {
  constructor(path) {
    this.fd = fs.openSync(path, "r");
    this.sizeBytes = fs.fstatSync(this.fd).size;
  }
  async size() {
    return BigInt(this.sizeBytes);
  }
  async read(offset, length) {
    const buf = Buffer.alloc(Number(length));
    fs.readSync(this.fd, buf, 0, Number(length), Number(offset));
    return new Uint8Array(buf.buffer, buf.byteOffset, buf.byteLength);
  }
}

function fieldProblems(schema, path, out) {
  if (schema === null || typeof schema !== "object" || schema.type !== "object") {
    out.push(`Expected "type": "object" for ${path}, got ${JSON.stringify(schema && schema.type)}`);
    return;
  }
  for (const [name, field] of Object.entries(schema.properties || {})) {
    const at = `${path}.${name}`;
    if (Array.isArray(field.oneOf)) {
      if (!field.oneOf.every((alt) => typeof alt.const === "number")) {
        out.push(`Unsupported type for ${at}: oneOf alternatives must have number values`);
      }
      continue;
    }
    switch (field.type) {
      case "boolean":
      case "number":
      case "integer":
        break;
      case "string":
        if (field.contentEncoding !== undefined && field.contentEncoding !== "base64") {
          out.push(`Unsupported contentEncoding ${JSON.stringify(field.contentEncoding)} for ${at}`);
        }
        break;
      case "object":
        fieldProblems(field, at, out);
        break;
      case "array": {
        const items = field.items || {};
        switch (items.type) {
          case "boolean":
          case "string":
          case "number":
          case "integer":
            break;
          case "object":
            fieldProblems(items, `${at}[]`, out);
            break;
          default:
            if (!(Array.isArray(items.oneOf) && items.oneOf.every((alt) => typeof alt.const === "number"))) {
              out.push(`Unsupported type ${JSON.stringify(items.type)} for array items at ${at}`);
            }
        }
        break;
      }
      default:
        out.push(`Unsupported type ${JSON.stringify(field.type)} for ${at}`);
    }
  }
}

function channelParser(channel, schema) {
  const problems = [];
  if (channel.messageEncoding !== "json") {
    problems.push(`Unsupported encoding ${channel.messageEncoding}`);
    return { problems, deserialize: null };
  }
  if (schema !== undefined && schema.encoding !== "jsonschema") {
    problems.push(`Message encoding json with schema encoding '${schema.encoding}' is not supported`);
    return { problems, deserialize: null };
  }
  const text = new TextDecoder();
  if (schema !== undefined && schema.data.length > 0) {
    let parsed;
    try {
      parsed = JSON.parse(text.decode(schema.data));
    } catch (err) {
      problems.push(`Invalid schema: ${err.message}`);
      return { problems, deserialize: null };
    }
    fieldProblems(parsed, schema.name, problems);
  }
  return { problems, deserialize: (data) => JSON.parse(text.decode(data)) };
}

async function main() {
  await zstd.isLoaded;
  const reader = await McapIndexedReader.Initialize({
    readable: new FileReadable(process.argv[2]),
    decompressHandlers: { zstd: (buffer, size) => zstd.decompress(buffer, Number(size)) },
  });
  const report = new Map();
  for (const [id, channel] of reader.channelsById) {
    const schema = channel.schemaId === 0 ? undefined : reader.schemasById.get(channel.schemaId);
    const parser = channelParser(channel, schema);
    report.set(id, {
      topic: channel.topic, encoding: channel.messageEncoding, schema: schema ? schema.name : null,
      messages: 0, problems: parser.problems, deserialize: parser.deserialize,
    });
  }
  let messages = 0;
  for await (const msg of reader.readMessages()) {
    messages += 1;
    const ch = report.get(msg.channelId);
    ch.messages += 1;
    if (ch.deserialize !== null) {
      try {
        ch.deserialize(msg.data);
      } catch (err) {
        if (ch.problems.length < 5) ch.problems.push(`message at ${msg.logTime}: ${err.message}`);
      }
    }
  }
  const channels = [...report.values()].map(({ deserialize, ...rest }) => rest);
  const metadata = [];
  for await (const m of reader.readMetadata()) metadata.push({ name: m.name, metadata: Object.fromEntries(m.metadata) });
  process.stdout.write(JSON.stringify({ channels, messages, metadata }) + "\n");
}

main().catch((err) => {
  process.stderr.write(`check.js: ${err.stack || err}\n`);
  process.exit(1);
});
