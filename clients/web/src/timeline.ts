// The aligned words along a timeline under the head; the word being spoken is highlighted, a click seeks to it.
import type { Word } from './api';

export class Timeline {
  private spans: HTMLElement[] = [];
  private words: Word[] = [];
  private current = -1;

  constructor(
    private readonly container: HTMLElement,
    private readonly seek: (seconds: number) => void,
  ) {}

  show(words: Word[], duration: number, note = ''): void {
    this.words = words;
    this.current = -1;
    this.container.replaceChildren();
    this.spans = words.map((w) => {
      const span = document.createElement('button');
      span.type = 'button';
      span.className = 'word';
      span.textContent = w.word;
      span.title = `${w.start.toFixed(2)}–${w.end.toFixed(2)} s`;
      span.style.left = `${(100 * w.start) / duration}%`;
      span.style.width = `${(100 * (w.end - w.start)) / duration}%`;
      span.addEventListener('click', () => this.seek(w.start + 1e-3));
      return span;
    });
    if (words.length === 0) {
      const empty = document.createElement('span');
      empty.className = 'muted';
      empty.textContent = note || 'no word timings (animated from the audio alone)';
      this.container.append(empty);
    }
    this.container.append(...this.spans);
  }

  /** The index of the word spoken at `seconds`, or -1 between words. */
  wordAt(seconds: number): number {
    return this.words.findIndex((w) => w.start <= seconds && seconds < w.end);
  }

  update(seconds: number): void {
    const index = this.wordAt(seconds);
    if (index === this.current) return;
    this.spans[this.current]?.classList.remove('current');
    this.spans[index]?.classList.add('current');
    this.current = index;
  }
}
