// The demo page: pick speech, a transcript and a style, animate, and watch the head speak in sync with the audio.
import './style.css';
import {
  animate, ApiError, describeEmotion, fetchStyles, styleField,
  type AnimateInputs, type Backend, type EmotionReport, type Format, type Word,
} from './api';
import { Recorder } from './audio';
import { CURVE_NAMES, CurvesPlot } from './curves';
import { Timeline } from './timeline';
import { Viewer } from './viewer';

const $ = <T extends HTMLElement>(id: string) => document.getElementById(id) as T;

const ui = {
  form: $<HTMLFormElement>('controls'),
  audioFile: $<HTMLInputElement>('audio-file'),
  audioName: $('audio-name'),
  record: $<HTMLButtonElement>('record'),
  text: $<HTMLTextAreaElement>('text'),
  backend: $<HTMLSelectElement>('backend'),
  styleA: $<HTMLSelectElement>('style-a'),
  styleB: $<HTMLSelectElement>('style-b'),
  mixRow: $('mix-row'),
  mix: $<HTMLInputElement>('mix'),
  mixValue: $('mix-value'),
  emotion: $<HTMLSelectElement>('emotion'),
  emotionStrength: $<HTMLInputElement>('emotion-strength'),
  emotionStrengthValue: $('emotion-strength-value'),
  emotionReport: $('emotion-report'),
  avatarFile: $<HTMLInputElement>('avatar-file'),
  avatarClear: $<HTMLButtonElement>('avatar-clear'),
  animate: $<HTMLButtonElement>('animate'),
  status: $('status'),
  error: $('error'),
  downloads: $('downloads'),
  avatarReport: $('avatar-report'),
  play: $<HTMLButtonElement>('play'),
  scrub: $<HTMLInputElement>('scrub'),
  clock: $('clock'),
  audio: $<HTMLAudioElement>('audio'),
};

/** What the page shows; also what the browser test reads through window.speechmesh. */
interface DemoState {
  status: 'idle' | 'animating' | 'ready' | 'error';
  error: string | null;
  requests: number;
  duration: number;
  fps: number;
  words: Word[];
  notes: string[];
  emotion: EmotionReport | null; // what the server reports it used
  avatar: { name: string; unmatched: string[]; missing: string[] } | null;
}

const state: DemoState = {
  status: 'idle', error: null, requests: 0, duration: 0, fps: 0, words: [], notes: [], emotion: null, avatar: null,
};
let audio: { blob: Blob; name: string } | null = null;
let avatar: File | null = null;
let shown: { inputs: AnimateInputs; glb: ArrayBuffer; filename: string } | null = null;
let recorder: Recorder | null = null;
let scrubbing = false;
let posedAt = 0; // the audio time the last frame showed

const viewer = new Viewer($('viewer'));
const timeline = new Timeline($('timeline'), seek);
const curves = new CurvesPlot($<HTMLCanvasElement>('curves'));

function seek(seconds: number): void {
  ui.audio.currentTime = Math.min(Math.max(0, seconds), state.duration);
}

function setStatus(text: string): void {
  ui.status.textContent = text;
}

function showError(err: unknown): void {
  const message = err instanceof ApiError ? `${err.title} (${err.status}): ${err.detail}` : String((err as Error)?.message ?? err);
  Object.assign(state, { status: 'error', error: message });
  ui.error.textContent = message;
  ui.error.hidden = false;
  setStatus('');
}

function setAudio(blob: Blob, name: string): void {
  audio = { blob, name };
  ui.audioName.textContent = `${name} (${(blob.size / 1024).toFixed(0)} kB)`;
  ui.animate.disabled = false;
}

function inputs(): AnimateInputs {
  return {
    audio: audio!.blob,
    audioName: audio!.name,
    text: ui.text.value,
    style: styleField(ui.styleA.value, ui.styleB.value, Number(ui.mix.value)),
    backend: ui.backend.value as Backend,
    emotion: ui.emotion.value,
    emotionStrength: Number(ui.emotionStrength.value),
    avatar,
  };
}

async function run(request: AnimateInputs): Promise<void> {
  ui.error.hidden = true;
  Object.assign(state, { status: 'animating', error: null });
  ui.animate.disabled = true;
  const started = performance.now();
  const ticker = setInterval(() => setStatus(`Animating… ${((performance.now() - started) / 1000).toFixed(0)} s`), 250);
  setStatus('Animating…');
  try {
    const result = await animate(request, 'glb');
    await viewer.load(result.body);
    shown = { inputs: request, glb: result.body, filename: result.filename };
    const audioUrl = URL.createObjectURL(request.audio);
    if (ui.audio.src) URL.revokeObjectURL(ui.audio.src);
    ui.audio.src = audioUrl;
    const duration = viewer.clip?.duration ?? result.duration;
    Object.assign(state, {
      duration,
      fps: result.fps,
      words: result.words,
      notes: result.notes,
      emotion: result.emotion,
      avatar: request.avatar
        ? { name: request.avatar.name, unmatched: result.avatarUnmatched ?? [], missing: result.avatarMissing ?? [] }
        : null,
    });
    timeline.show(result.words, duration, result.wordsOmitted ?? '');
    curves.show(CURVE_NAMES.map((n) => viewer.curve(n)), duration);
    showAvatarReport();
    ui.emotionReport.textContent = result.emotion ? describeEmotion(result.emotion) : '';
    ui.emotionReport.hidden = !result.emotion;
    ui.scrub.max = String(duration);
    ui.scrub.disabled = ui.play.disabled = false;
    ui.downloads.hidden = false;
    const seconds = ((performance.now() - started) / 1000).toFixed(1);
    const notes = result.notes.length ? ` — ${result.notes.join(' ')}` : '';
    setStatus(`${result.words.length} words, ${duration.toFixed(2)} s at ${result.fps} fps, in ${seconds} s${notes}`);
    state.status = 'ready';
    state.requests += 1;
  } catch (err) {
    showError(err);
  } finally {
    clearInterval(ticker);
    ui.animate.disabled = audio === null;
  }
}

function showAvatarReport(): void {
  const a = state.avatar;
  ui.avatarReport.hidden = a === null;
  if (!a) return;
  const list = (names: string[]) => (names.length ? names.join(', ') : 'none');
  ui.avatarReport.replaceChildren();
  const title = document.createElement('strong');
  title.textContent = a.name;
  const unmatched = document.createElement('div');
  unmatched.className = 'unmatched';
  unmatched.textContent = `Morph targets nothing drives: ${list(a.unmatched)}`;
  const missing = document.createElement('div');
  missing.className = 'missing';
  missing.textContent = `Blendshapes the avatar lacks: ${list(a.missing)}`;
  ui.avatarReport.append(title, unmatched, missing);
}

async function loadStyles(): Promise<void> {
  const backend = ui.backend.value as Backend;
  const names = await fetchStyles(backend);
  const keep = [ui.styleA.value, ui.styleB.value];
  const options = (first: string) =>
    [new Option(first, ''), ...names.map((n) => new Option(n, n))];
  ui.styleA.replaceChildren(...options(backend === 'model' ? '(even mix of all)' : '(neutral)'));
  ui.styleB.replaceChildren(...options('(none)'));
  [ui.styleA.value, ui.styleB.value] = keep.map((k) => (names.includes(k) ? k : ''));
  updateMix();
}

function updateMix(): void {
  ui.mixRow.hidden = !ui.styleB.value || !ui.styleA.value || ui.styleA.value === ui.styleB.value;
  const style = styleField(ui.styleA.value, ui.styleB.value, Number(ui.mix.value));
  ui.mixValue.textContent = typeof style === 'object' && style ? JSON.stringify(style) : '';
}

async function download(format: Format): Promise<void> {
  if (!shown) return;
  let body = shown.glb;
  let filename = shown.filename;
  if (format !== 'glb') {
    setStatus(`Preparing ${format}…`);
    try {
      const result = await animate({ ...shown.inputs, avatar: null }, format);
      ({ body, filename } = result);
      setStatus('');
    } catch (err) {
      showError(err);
      return;
    }
  }
  const link = document.createElement('a');
  link.href = URL.createObjectURL(new Blob([body]));
  link.download = filename;
  link.click();
  setTimeout(() => URL.revokeObjectURL(link.href), 10_000);
}

// --- events -----------------------------------------------------------------------------------------------------

ui.audioFile.addEventListener('change', () => {
  const file = ui.audioFile.files?.[0];
  if (file) setAudio(file, file.name);
});

ui.record.addEventListener('click', async () => {
  try {
    if (recorder) {
      const wav = await recorder.stop();
      recorder = null;
      ui.record.textContent = '● Record';
      setAudio(wav, 'recording.wav');
    } else {
      recorder = await Recorder.start();
      ui.record.textContent = '■ Stop';
      ui.audioName.textContent = 'recording…';
    }
  } catch (err) {
    recorder = null;
    ui.record.textContent = '● Record';
    showError(err);
  }
});

ui.backend.addEventListener('change', () => loadStyles().catch(showError));
ui.styleA.addEventListener('change', updateMix);
ui.styleB.addEventListener('change', updateMix);
ui.mix.addEventListener('input', updateMix);
ui.emotionStrength.addEventListener('input', () => {
  ui.emotionStrengthValue.textContent = Number(ui.emotionStrength.value).toFixed(2);
});

ui.form.addEventListener('submit', (event) => {
  event.preventDefault();
  if (audio) void run(inputs());
});

ui.avatarFile.addEventListener('change', () => {
  avatar = ui.avatarFile.files?.[0] ?? null;
  ui.avatarClear.disabled = avatar === null;
  if (shown && audio) void run({ ...shown.inputs, avatar }); // the same result, shown on the new avatar
});

ui.avatarClear.addEventListener('click', () => {
  avatar = null;
  ui.avatarFile.value = '';
  ui.avatarClear.disabled = true;
  if (shown) void run({ ...shown.inputs, avatar: null });
});

ui.downloads.addEventListener('click', (event) => {
  const format = (event.target as HTMLElement).dataset.format as Format | undefined;
  if (format) void download(format);
});

ui.play.addEventListener('click', () => {
  if (ui.audio.paused) {
    if (ui.audio.currentTime >= state.duration - 1e-3) ui.audio.currentTime = 0;
    ui.audio.play().catch(showError);
  } else ui.audio.pause();
});
ui.audio.addEventListener('play', () => (ui.play.textContent = '❚❚'));
ui.audio.addEventListener('pause', () => (ui.play.textContent = '▶'));
ui.scrub.addEventListener('pointerdown', () => (scrubbing = true));
ui.scrub.addEventListener('pointerup', () => (scrubbing = false));
ui.scrub.addEventListener('input', () => seek(Number(ui.scrub.value)));

// --- the frame loop: everything follows the audio's clock ----------------------------------------------------------

function tick(): void {
  const t = ui.audio.currentTime;
  viewer.setTime(t);
  posedAt = t;
  viewer.render();
  timeline.update(t);
  curves.draw(t);
  if (!scrubbing) ui.scrub.value = String(t);
  ui.clock.textContent = `${t.toFixed(2)} / ${state.duration.toFixed(2)} s`;
  requestAnimationFrame(tick);
}

async function start(): Promise<void> {
  try {
    let response = await fetch('readyz');
    for (let i = 0; i < 60 && response.status === 503; i++) {
      setStatus('The server is starting…');
      await new Promise((resolve) => setTimeout(resolve, 1000));
      response = await fetch('readyz');
    }
    setStatus('');
    const ready = (await response.json()) as { backends?: string[]; default_backend?: string };
    const backends = ready.backends ?? ['procedural'];
    for (const option of Array.from(ui.backend.options)) option.disabled = !backends.includes(option.value);
    ui.backend.value = backends.includes(ready.default_backend ?? '') ? ready.default_backend! : backends[0];
    await loadStyles();
  } catch (err) {
    showError(err);
  }
  requestAnimationFrame(tick);
}

// A small hook for the browser test (tests/web/demo.mjs) and for poking at the demo from the console.
Object.assign(window, {
  speechmesh: {
    state,
    viewer,
    audio: ui.audio,
    get mixer() {
      return viewer.mixer;
    },
    get posedAt() {
      return posedAt;
    },
    morphInfluences: () => viewer.morphInfluences(),
    curve: (name: string) => viewer.curve(name),
    wordAt: (seconds: number) => timeline.wordAt(seconds),
    /** The audio that Animate would send: its name, type and bytes in base64. */
    async audioFile() {
      if (!audio) return null;
      const bytes = new Uint8Array(await audio.blob.arrayBuffer());
      let binary = '';
      for (let i = 0; i < bytes.length; i += 0x8000) binary += String.fromCharCode(...bytes.subarray(i, i + 0x8000));
      return { name: audio.name, type: audio.blob.type, base64: btoa(binary) };
    },
  },
});

void start();
