// Runs contract cases through the TypeScript client (clients/typescript, built dist) and prints one JSON object:
// { [caseId]: { ok: true, fps, frameCount, ..., arrays: { weights: { shape, data (base64 float32 LE) } } }
//             | { ok: false, status, kind, detail } }
// Usage: node ts_client.mjs <clients/typescript/dist/index.js> <cases.json>  (cases.json: { url, cases: [...] })
import { readFile } from "node:fs/promises";
import { pathToFileURL } from "node:url";

const [, , clientPath, casesPath] = process.argv;
const { SpeechmeshClient, ApiError } = await import(pathToFileURL(clientPath).href);
const { url, cases } = JSON.parse(await readFile(casesPath, "utf8"));
const client = new SpeechmeshClient({ baseUrl: url });

function f32(array, shape) {
  const bytes = Buffer.from(array.buffer, array.byteOffset, array.byteLength);
  return { shape, data: bytes.toString("base64") };
}

const out = {};
for (const c of cases) {
  const options = { audio: new Uint8Array(Buffer.from(c.audio_b64, "base64")), format: c.format, content: c.content,
                    transcribe: c.transcribe }; // prettier-ignore
  for (const key of ["text", "words", "style", "backend"]) if (c[key] !== undefined) options[key] = c[key];
  try {
    const r = await client.animate(options);
    const arrays = {};
    for (const key of ["weights", "offsets"]) if (r[key]) arrays[key] = f32(r[key], r.shapes[key]);
    out[c.id] = { ok: true, fps: r.fps, frameCount: r.frameCount, duration: r.duration, names: r.blendshapeNames,
                  words: r.words, wordSource: r.wordSource, backend: r.backend, modelId: r.modelId, notes: r.notes,
                  arrays }; // prettier-ignore
  } catch (err) {
    if (!(err instanceof ApiError)) throw err;
    out[c.id] = { ok: false, status: err.status, kind: err.kind, detail: err.detail };
  }
}
process.stdout.write(JSON.stringify(out));
