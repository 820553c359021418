// The REST API of speechmesh (service/speechmesh/server/app.py): POST /v1/animate and GET /v1/styles.

export type Backend = 'model' | 'procedural';
export type Format = 'glb' | 'usdz' | 'npz' | 'json';
export type Style = string | Record<string, number> | null;

/** The emotion field: 'auto', 'neutral', one of the ten names, a mix, or time codes (what the server reports back). */
export type EmotionSpec = string | Record<string, number> | EmotionKey[];

/** One time code of an emotion track: from `time` seconds on, this mix (`{}`: neutral). */
export interface EmotionKey {
  time: number;
  emotion: string | Record<string, number>;
}

/** The emotion the server used (its X-Emotion header). */
export interface EmotionReport {
  source: 'auto' | 'request' | 'neutral';
  strength: number;
  track: EmotionKey[];
  applied_by: 'network' | 'rig' | null;
}

export interface Word {
  word: string;
  start: number;
  end: number;
}

/** Everything one animation is made from: re-sent as is for the downloads, so they match what is shown. */
export interface AnimateInputs {
  audio: Blob;
  audioName: string;
  text: string;
  style: Style;
  backend: Backend;
  emotion: EmotionSpec;
  /** 0–1: scales every emotion weight. */
  emotionStrength: number;
  avatar: File | null;
}

export interface AnimateResult {
  body: ArrayBuffer;
  fps: number;
  duration: number;
  words: Word[];
  wordsOmitted: string | null;
  notes: string[];
  blendshapeNames: string[];
  /** The avatar's morph targets that no channel drives, and the channels the avatar has no target for. */
  avatarUnmatched: string[] | null;
  avatarMissing: string[] | null;
  /** What the server used; null when it did not say (an older server, or too many time codes for a header). */
  emotion: EmotionReport | null;
  filename: string;
}

/** An RFC 9457 problem from the server; `detail` says what to change. */
export class ApiError extends Error {
  constructor(
    readonly status: number,
    readonly title: string,
    readonly detail: string,
  ) {
    super(detail || title || `HTTP ${status}`);
  }
}

async function problem(response: Response): Promise<ApiError> {
  const text = await response.text();
  try {
    const doc = JSON.parse(text) as { title?: string; detail?: string };
    return new ApiError(response.status, doc.title ?? response.statusText, doc.detail ?? text);
  } catch {
    return new ApiError(response.status, response.statusText, text.slice(0, 300));
  }
}

function jsonHeader<T>(headers: Headers, name: string, fallback: T): T {
  const value = headers.get(name);
  if (!value) return fallback;
  try {
    return JSON.parse(value) as T;
  } catch {
    return fallback;
  }
}

export async function fetchStyles(backend: Backend): Promise<string[]> {
  const response = await fetch(`v1/styles?backend=${backend}`);
  if (!response.ok) throw await problem(response);
  return ((await response.json()) as { styles: string[] }).styles;
}

/** The style field: a name, or JSON weights of a two-style mix (`mix` is the second style's share). */
export function styleField(first: string, second: string, mix: number): Style {
  if (!first) return null;
  if (!second || second === first || mix <= 0) return first;
  if (mix >= 1) return second;
  const weights: Record<string, number> = {};
  weights[first] = Math.round((1 - mix) * 1000) / 1000;
  weights[second] = Math.round((1 - weights[first]) * 1000) / 1000; // the two sum to exactly 1
  return weights;
}

/** A short text of an emotion report: where it came from and each time code's mix, e.g. "auto: 0.5 s joy 0.3". */
export function describeEmotion(report: EmotionReport): string {
  const mix = (m: string | Record<string, number>) => {
    if (typeof m === 'string') return m;
    const parts = Object.entries(m).map(([name, weight]) => `${name} ${weight.toFixed(2)}`);
    return parts.length ? parts.join(' + ') : 'neutral';
  };
  const keys = report.track.map((k) => (report.track.length > 1 ? `${k.time.toFixed(2)} s ${mix(k.emotion)}` : mix(k.emotion)));
  const by = report.applied_by ? `, drawn by the ${report.applied_by}` : '';
  return `Emotion (${report.source}, strength ${report.strength.toFixed(2)}${by}): ${keys.join('; ')}`;
}

export function animateForm(inputs: AnimateInputs, format: Format): FormData {
  const form = new FormData();
  form.append('audio', inputs.audio, inputs.audioName);
  if (inputs.text.trim()) form.append('text', inputs.text.trim());
  if (inputs.style !== null) {
    form.append('style', typeof inputs.style === 'string' ? inputs.style : JSON.stringify(inputs.style));
  }
  form.append('backend', inputs.backend);
  form.append('emotion', typeof inputs.emotion === 'string' ? inputs.emotion : JSON.stringify(inputs.emotion));
  form.append('emotion_strength', String(inputs.emotionStrength));
  form.append('format', format);
  // glb: morph targets of the 52 blendshapes (small, and what an avatar is driven by); other formats: all arrays.
  form.append('content', format === 'glb' ? 'weights' : 'all');
  if (inputs.avatar && format === 'glb') form.append('avatar', inputs.avatar, inputs.avatar.name);
  return form;
}

export async function animate(inputs: AnimateInputs, format: Format, signal?: AbortSignal): Promise<AnimateResult> {
  const response = await fetch('v1/animate', { method: 'POST', body: animateForm(inputs, format), signal });
  if (!response.ok) throw await problem(response);
  const h = response.headers;
  const disposition = h.get('Content-Disposition') ?? '';
  const unmatched = h.get('X-Avatar-Unmatched');
  return {
    body: await response.arrayBuffer(),
    fps: Number(h.get('X-FPS') ?? 0),
    duration: Number(h.get('X-Duration') ?? 0),
    words: jsonHeader<Word[]>(h, 'X-Words', []),
    wordsOmitted: h.get('X-Words-Omitted'),
    notes: jsonHeader<string[]>(h, 'X-Notes', []),
    blendshapeNames: (h.get('X-Blendshape-Names') ?? '').split(',').filter(Boolean),
    avatarUnmatched: unmatched === null ? null : jsonHeader<string[]>(h, 'X-Avatar-Unmatched', []),
    avatarMissing: unmatched === null ? null : jsonHeader<string[]>(h, 'X-Avatar-Missing', []),
    emotion: jsonHeader<EmotionReport | null>(h, 'X-Emotion', null),
    filename: /filename="([^"]+)"/.exec(disposition)?.[1] ?? `speechmesh.${format}`,
  };
}
