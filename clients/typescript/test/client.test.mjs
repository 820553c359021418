// The TypeScript client against a live server: SPEECHMESH_URL (tests/test_client_typescript.py starts one).
// Real speech from ../shared/speech (or SPEECHMESH_SPEECH_DIR).
import assert from "node:assert/strict";
import { readFile } from "node:fs/promises";
import { dirname, join } from "node:path";
import { test } from "node:test";
import { fileURLToPath } from "node:url";

import { ApiError, SpeechmeshClient, TransportError, animate, frameOf } from "../dist/index.js";

const URL_ = process.env.SPEECHMESH_URL;
const SPEECH = process.env.SPEECHMESH_SPEECH_DIR ?? join(dirname(fileURLToPath(import.meta.url)), "../../../../shared/speech");
const skip = URL_ ? false : "SPEECHMESH_URL is not set (run tests/test_client_typescript.py, which starts a server)";
const CLIP = "cmusphinx_cards_001.wav";
const TEXT = "ten of clubs";

const audio = async () => new Blob([await readFile(join(SPEECH, CLIP))], { type: "audio/wav" });
const client = new SpeechmeshClient({ baseUrl: URL_ });

function maxDiff(a, b) {
  assert.equal(a.length, b.length);
  let m = 0;
  for (let i = 0; i < a.length; i++) m = Math.max(m, Math.abs(a[i] - b[i]));
  return m;
}

test("json weights come back as a Float32Array with names, words and metadata", { skip }, async () => {
  const r = await client.animate({ audio: await audio(), text: TEXT, format: "json" });
  assert.equal(r.fps, 25);
  assert.equal(r.blendshapeNames.length, 52);
  assert.ok(r.blendshapeNames.includes("jawOpen"));
  assert.ok(r.frameCount >= 26 && r.frameCount <= 29, `frames ${r.frameCount}`);
  assert.ok(r.weights instanceof Float32Array);
  assert.equal(r.weights.length, r.frameCount * 52);
  assert.deepEqual(r.shapes.weights, [r.frameCount, 52]);
  assert.deepEqual(r.words.map((w) => w.word), TEXT.split(" "));
  assert.ok(r.words.every((w) => w.start < w.end));
  assert.equal(r.wordSource, "alignment");
  assert.equal(r.modelId, "server-test");
  assert.ok(Array.isArray(r.notes) && r.requestId.length > 0);
  assert.equal(r.notesOmitted, 0);
  assert.equal(r.bilabialsClosed, 1); // the B of "clubs", shut by the server's lip-closure constraint
  assert.equal(frameOf(r.weights, 52, 1).length, 52);
  assert.equal(r.mediaType, "application/json");
});

test("f32, npy and npz decode to the same weights as json; npz carries offsets too", { skip }, async () => {
  const blob = await audio();
  const json = await client.animate({ audio: blob, text: TEXT, format: "json" });
  const f32 = await client.animate({ audio: blob, text: TEXT, format: "f32", content: "weights" });
  const npy = await client.animate({ audio: await blob.arrayBuffer(), text: TEXT, format: "npy", content: "weights" });
  const npz = await client.animate({ audio: blob, text: TEXT, format: "npz" });
  assert.ok(maxDiff(f32.weights, json.weights) <= 6e-7, "json rounds to 6 decimals");
  assert.equal(maxDiff(npy.weights, f32.weights), 0);
  assert.equal(maxDiff(npz.weights, f32.weights), 0);
  assert.deepEqual(npz.blendshapeNames, json.blendshapeNames);
  assert.deepEqual(npz.words, json.words);
  assert.ok(npz.vertexCount > 100);
  assert.equal(npz.offsets.length, npz.frameCount * npz.vertexCount * 3);
  assert.deepEqual(npz.shapes.offsets, [npz.frameCount, npz.vertexCount, 3]);
  const offsets = await client.animate({ audio: blob, text: TEXT, format: "f32", content: "offsets" });
  assert.equal(maxDiff(offsets.offsets, npz.offsets), 0);
  assert.equal(npz.metadata.word_source, "alignment");
});

test("Live Link Face CSV and Audio2Face JSON decode to the same weights as f32", { skip }, async () => {
  const blob = await audio();
  const f32 = await client.animate({ audio: blob, text: TEXT, format: "f32", content: "weights" });
  const csv = await client.animate({ audio: blob, text: TEXT, format: "csv", content: "weights" });
  const a2f = await client.animate({ audio: blob, text: TEXT, format: "a2f.json", content: "weights" });
  assert.equal(maxDiff(csv.weights, f32.weights), 0, "9 significant digits: float32 exactly");
  assert.ok(maxDiff(a2f.weights, f32.weights) <= 6e-7, "a2f.json rounds to 6 decimals");
  assert.deepEqual(csv.blendshapeNames, f32.blendshapeNames);
  assert.deepEqual(a2f.blendshapeNames, f32.blendshapeNames);
  assert.deepEqual(csv.shapes.weights, [f32.frameCount, 52]);
  assert.equal(a2f.fps, 25);
  assert.equal(csv.mediaType, "text/csv");
  assert.ok(new TextDecoder().decode(csv.file).startsWith("Timecode,BlendShapeCount,EyeBlinkLeft,"));
});

test("glb comes back as bytes with the header metadata", { skip }, async () => {
  const r = await client.animate({ audio: await audio(), text: TEXT, format: "glb" });
  assert.equal(new TextDecoder().decode(r.file.subarray(0, 4)), "glTF");
  assert.equal(r.mediaType, "model/gltf-binary");
  assert.equal(r.weights, undefined);
  assert.equal(r.blendshapeNames.length, 52);
  assert.ok(r.frameCount > 0 && r.timings.model >= 0);
});

test("a JSON body (base64 audio) gives the same numbers as multipart", { skip }, async () => {
  const blob = await audio();
  const viaJson = await new SpeechmeshClient({ baseUrl: URL_, body: "json" }).animate({ audio: blob, text: TEXT });
  const viaForm = await animate({ audio: blob, text: TEXT }, { baseUrl: URL_ });
  assert.equal(maxDiff(viaJson.weights, viaForm.weights), 0);
  const given = await client.animate({ audio: blob, words: viaForm.words, format: "json" });
  assert.equal(given.wordSource, "caller");
});

test("errors are ApiErrors with the problem's status, kind and detail", { skip }, async () => {
  const blob = await audio();
  await assert.rejects(client.animate({ audio: blob, text: TEXT, style: "grumpy" }), (err) => {
    assert.ok(err instanceof ApiError);
    assert.equal(err.status, 400);
    assert.equal(err.kind, "unknown-style");
    assert.match(err.detail, /grumpy/);
    assert.deepEqual(err.valid, ["calm", "lively"]);
    assert.equal(err.message, err.detail);
    return true;
  });
  await assert.rejects(client.animate({ audio: new TextEncoder().encode("not audio"), transcribe: false }), (err) => {
    assert.equal(err.status, 415);
    assert.equal(err.kind, "unreadable-audio");
    return true;
  });
  const words = [{ word: "x", start: 0.5, end: 0.2 }];
  await assert.rejects(client.animate({ audio: blob, words }), { status: 400, kind: "invalid-words" });
  await assert.rejects(client.animate({ audio: blob, text: TEXT, format: "json", content: "offsets" }), {
    kind: "unsupported-content",
  });
  await assert.rejects(new SpeechmeshClient({ baseUrl: "http://127.0.0.1:9" }).styles(), TransportError);
});

test("emotion and emotionStrength reach the server; the emotion used comes back", { skip }, async () => {
  // needs the REST form fields `emotion` and `emotion_strength` (issue #18)
  const blob = await audio();
  const smile = (r) => {
    const cols = r.blendshapeNames.flatMap((n, i) => (n.startsWith("mouthSmile") ? [i] : []));
    let sum = 0;
    for (let f = 0; f < r.frameCount; f++) for (const c of cols) sum += frameOf(r.weights, r.blendshapeNames.length, f)[c];
    return sum / (r.frameCount * cols.length);
  };
  const neutral = await client.animate({ audio: blob, text: TEXT, format: "json", emotion: "neutral" });
  const joy = await client.animate({ audio: blob, text: TEXT, format: "json", emotion: { joy: 1 }, emotionStrength: 0.5 });
  assert.equal(neutral.emotion.source, "neutral");
  assert.equal(joy.emotion.source, "request");
  assert.equal(joy.emotion.strength, 0.5);
  assert.deepEqual(joy.emotion.track, [{ time: 0, emotion: { joy: 1 } }]);
  assert.ok(smile(joy) > smile(neutral) + 0.05, `${smile(joy)} vs ${smile(neutral)}`);
  const coded = await client.animate({ audio: blob, text: TEXT, format: "npz", emotion: [{ time: 0, emotion: "sadness" }] });
  assert.deepEqual(coded.emotion.track, [{ time: 0, emotion: { sadness: 1 } }]);
  const viaJson = await new SpeechmeshClient({ baseUrl: URL_, body: "json" })
    .animate({ audio: blob, text: TEXT, format: "json", emotion: { joy: 1 }, emotionStrength: 0.5 });
  assert.equal(maxDiff(viaJson.weights, joy.weights), 0);
  await assert.rejects(client.animate({ audio: blob, text: TEXT, emotion: { rage: 1 } }), (err) => {
    assert.ok(err instanceof ApiError);
    assert.equal(err.status, 400);
    assert.equal(err.kind, "invalid-emotion");
    assert.match(err.detail, /unknown emotion 'rage'/);
    return true;
  });
});

test("styles, model card and readiness", { skip }, async () => {
  assert.deepEqual((await client.styles()).styles, ["calm", "lively"]);
  assert.equal((await client.model()).id, "server-test");
  assert.equal((await client.ready()).status, "ready");
});
