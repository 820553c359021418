// Microphone recording, sent as WAV: MediaRecorder gives WebM or OGG/Opus depending on the browser, and the
// server reads OGG but not WebM, so the recording is decoded here and re-encoded as 16-bit PCM WAV.

/** A mono 16-bit PCM WAV file of `samples` (floats in [-1, 1]). */
export function encodeWav(samples: Float32Array, sampleRate: number): Blob {
  const buffer = new ArrayBuffer(44 + samples.length * 2);
  const view = new DataView(buffer);
  const ascii = (offset: number, text: string) => {
    for (let i = 0; i < text.length; i++) view.setUint8(offset + i, text.charCodeAt(i));
  };
  ascii(0, 'RIFF');
  view.setUint32(4, 36 + samples.length * 2, true);
  ascii(8, 'WAVE');
  ascii(12, 'fmt ');
  view.setUint32(16, 16, true); // fmt chunk size
  view.setUint16(20, 1, true); // PCM
  view.setUint16(22, 1, true); // mono
  view.setUint32(24, sampleRate, true);
  view.setUint32(28, sampleRate * 2, true); // bytes per second
  view.setUint16(32, 2, true); // block align
  view.setUint16(34, 16, true); // bits per sample
  ascii(36, 'data');
  view.setUint32(40, samples.length * 2, true);
  for (let i = 0; i < samples.length; i++) {
    const s = Math.max(-1, Math.min(1, samples[i]));
    view.setInt16(44 + i * 2, s < 0 ? s * 0x8000 : s * 0x7fff, true);
  }
  return new Blob([buffer], { type: 'audio/wav' });
}

/** Any audio the browser can decode, as a mono WAV at its own sample rate. */
export async function toWav(blob: Blob): Promise<Blob> {
  const context = new AudioContext();
  try {
    const decoded = await context.decodeAudioData(await blob.arrayBuffer());
    const mono = new Float32Array(decoded.length);
    for (let c = 0; c < decoded.numberOfChannels; c++) {
      const channel = decoded.getChannelData(c);
      for (let i = 0; i < mono.length; i++) mono[i] += channel[i] / decoded.numberOfChannels;
    }
    return encodeWav(mono, decoded.sampleRate);
  } finally {
    await context.close();
  }
}

/** Records the microphone until `stop()`, which resolves to the recording as WAV. */
export class Recorder {
  private constructor(
    private readonly recorder: MediaRecorder,
    private readonly stream: MediaStream,
    private readonly chunks: Blob[],
  ) {}

  static async start(): Promise<Recorder> {
    if (!navigator.mediaDevices?.getUserMedia) {
      throw new Error('this browser cannot record here (the microphone needs https or localhost)');
    }
    const stream = await navigator.mediaDevices.getUserMedia({ audio: { channelCount: 1 } });
    const recorder = new MediaRecorder(stream);
    const chunks: Blob[] = [];
    recorder.ondataavailable = (event) => chunks.push(event.data);
    recorder.start();
    return new Recorder(recorder, stream, chunks);
  }

  stop(): Promise<Blob> {
    return new Promise((resolve, reject) => {
      this.recorder.onstop = () => {
        this.stream.getTracks().forEach((track) => track.stop());
        const recorded = new Blob(this.chunks, { type: this.recorder.mimeType });
        toWav(recorded).then(resolve, reject);
      };
      this.recorder.stop();
    });
  }
}
