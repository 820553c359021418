// Feeds glb files to two third-party readers and prints what they saw, as JSON, for tests/test_exporters.py.
//
// stdin:  {"files": [{"path": "/tmp/a.glb", "times": [0.0, 0.52]}, ...]}
// stdout: [{"path", "validator": {numErrors, numWarnings, numInfos, numHints, messages}, "three": {...}}, ...]
//
// "three" holds what three.js's GLTFLoader built: every clip (name, duration, tracks), every mesh with its
// morph target names, and, for each requested time, the morph target influences that an AnimationMixer
// playing the first clip gives every mesh at that time.
import { readFileSync } from 'node:fs';
import validator from 'gltf-validator';
import * as THREE from 'three';
import { GLTFLoader } from 'three/examples/jsm/loaders/GLTFLoader.js';

// three's FileLoader (used for buffers embedded as data: URIs) reports progress with the browser's ProgressEvent.
if (typeof globalThis.ProgressEvent === 'undefined') {
  globalThis.ProgressEvent = class ProgressEvent extends Event {
    constructor(type, init = {}) {
      super(type);
      this.lengthComputable = Boolean(init.lengthComputable);
      this.loaded = init.loaded || 0;
      this.total = init.total || 0;
    }
  };
}

function parseGlb(bytes) {
  const buffer = bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.byteLength);
  return new Promise((resolve, reject) => new GLTFLoader().parse(buffer, '', resolve, reject));
}

function describeScene(gltf, times) {
  const meshes = [];
  gltf.scene.traverse((obj) => {
    if (obj.isMesh && obj.morphTargetInfluences) {
      const names = Object.entries(obj.morphTargetDictionary || {})
        .sort((a, b) => a[1] - b[1])
        .map(([name]) => name);
      meshes.push({ name: obj.name, object: obj, morphTargetNames: names });
    }
  });
  const clips = gltf.animations.map((clip) => ({
    name: clip.name,
    duration: clip.duration,
    tracks: clip.tracks.map((t) => ({ name: t.name, keys: t.times.length, valueSize: t.getValueSize() })),
  }));
  const samples = [];
  if (gltf.animations.length > 0 && times.length > 0) {
    const mixer = new THREE.AnimationMixer(gltf.scene);
    const action = mixer.clipAction(gltf.animations[0]);
    action.setLoop(THREE.LoopOnce, 1);
    action.clampWhenFinished = true;
    action.play();
    for (const t of times) {
      mixer.setTime(t);
      const influences = {};
      for (const m of meshes) influences[m.name] = Array.from(m.object.morphTargetInfluences);
      samples.push({ time: t, influences });
    }
  }
  return {
    clips,
    meshes: meshes.map((m) => ({
      name: m.name,
      morphTargetNames: m.morphTargetNames,
      vertexCount: m.object.geometry.attributes.position.count,
      morphPositionCount: (m.object.geometry.morphAttributes.position || []).length,
    })),
    samples,
  };
}

async function check(file) {
  const bytes = new Uint8Array(readFileSync(file.path));
  const report = await validator.validateBytes(bytes, { uri: file.path, maxIssues: 100 });
  const issues = report.issues;
  const out = {
    path: file.path,
    validator: {
      numErrors: issues.numErrors,
      numWarnings: issues.numWarnings,
      numInfos: issues.numInfos,
      numHints: issues.numHints,
      messages: issues.messages.map((m) => ({ code: m.code, severity: m.severity, pointer: m.pointer, message: m.message })),
    },
  };
  try {
    out.three = describeScene(await parseGlb(bytes), file.times || []);
  } catch (err) {
    out.three = { error: String(err && err.stack ? err.stack : err) };
  }
  return out;
}

const request = JSON.parse(readFileSync(0, 'utf8'));
const results = [];
for (const file of request.files) results.push(await check(file));
process.stdout.write(JSON.stringify(results));
