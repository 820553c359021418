// A few blendshape curves of the current clip on a canvas, with a playhead at the audio's time.
import type { Curve } from './viewer';

export const CURVE_NAMES = ['jawOpen', 'mouthClose', 'browInnerUp'] as const;
const COLORS = ['#ff9f68', '#6cc3ff', '#b7e36b'];

export class CurvesPlot {
  private curves: Curve[] = [];
  private duration = 1;

  constructor(private readonly canvas: HTMLCanvasElement) {}

  show(curves: (Curve | null)[], duration: number): void {
    this.curves = curves.filter((c): c is Curve => c !== null);
    this.duration = Math.max(duration, 1e-3);
    this.draw(0);
  }

  draw(seconds: number): void {
    const canvas = this.canvas;
    const ratio = window.devicePixelRatio || 1;
    const width = Math.max(1, Math.round(canvas.clientWidth * ratio));
    const height = Math.max(1, Math.round(canvas.clientHeight * ratio));
    if (canvas.width !== width || canvas.height !== height) Object.assign(canvas, { width, height });
    const g = canvas.getContext('2d')!;
    g.clearRect(0, 0, width, height);
    const pad = 6 * ratio;
    const x = (t: number) => (t / this.duration) * width;
    const y = (v: number) => height - pad - Math.min(1, Math.max(0, v)) * (height - 2 * pad - 14 * ratio);
    g.lineWidth = 1.5 * ratio;
    this.curves.forEach((curve, k) => {
      g.strokeStyle = COLORS[k % COLORS.length];
      g.beginPath();
      curve.times.forEach((t, i) => (i === 0 ? g.moveTo(x(t), y(curve.values[i])) : g.lineTo(x(t), y(curve.values[i]))));
      g.stroke();
      g.fillStyle = COLORS[k % COLORS.length];
      g.font = `${11 * ratio}px system-ui, sans-serif`;
      g.fillText(curve.name, pad + k * 90 * ratio, 12 * ratio);
    });
    g.strokeStyle = 'rgba(255,255,255,0.7)';
    g.lineWidth = ratio;
    g.beginPath();
    g.moveTo(x(seconds), 0);
    g.lineTo(x(seconds), height);
    g.stroke();
  }
}
