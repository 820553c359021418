// Drives the web demo in Debian's headless chromium (playwright-core from clients/web) for tests/test_web_demo.py.
//
// argv[2]: JSON {url, audio, text, probes: [seconds], screenshot, screenshotAt, avatar?, downloadDir}
// stdout:  JSON of what the page did: console errors, the timeline's words, the morph influences at each probe
//          (after scrubbing there) and while playing, each with the audio's currentTime, a download, the avatar run.
// The assertions live in the Python test; this script only acts like a user and reports.
import { readFileSync } from 'node:fs';
import { join } from 'node:path';

const { chromium } = await import(new URL('../../clients/web/node_modules/playwright-core/index.mjs', import.meta.url));
const args = JSON.parse(process.argv[2]);
const LAUNCH_ARGS = ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
  '--disable-background-networking', '--disable-component-update', '--disable-sync',
  '--autoplay-policy=no-user-gesture-required',
  '--use-fake-device-for-media-stream', '--use-fake-ui-for-media-stream']; // a fake microphone (a beep), no prompt

const browser = await chromium.launch({ executablePath: process.env.CHROMIUM ?? '/usr/bin/chromium', args: LAUNCH_ARGS });
const report = { consoleErrors: [], pageErrors: [], timings: {} };
const t0 = Date.now();
const mark = (name) => (report.timings[name] = (Date.now() - t0) / 1000);
try {
  // Software WebGL is slow per pixel: a small window while acting, the full size only for the screenshot.
  const page = await browser.newPage({ viewport: { width: 900, height: 640 }, acceptDownloads: true });
  page.on('console', (m) => m.type() === 'error' && report.consoleErrors.push(m.text()));
  page.on('pageerror', (e) => report.pageErrors.push(String(e)));
  page.setDefaultTimeout(150_000);
  // A click event on the element itself: page.click's actionability checks wait for several software-rendered frames.
  const press = (selector) => page.dispatchEvent(selector, 'click');

  await page.goto(args.url);
  await page.waitForFunction(() => document.querySelectorAll('#style-a option').length > 1);
  mark('loaded');
  report.styles = await page.$$eval('#style-a option', (o) => o.map((x) => x.value).filter(Boolean));

  await page.setInputFiles('#audio-file', args.audio);
  await page.fill('#text', args.text);
  await press('#animate');
  await page.waitForFunction(() => ['ready', 'error'].includes(window.speechmesh.state.status));
  mark('animated');
  report.state = await page.evaluate(() => JSON.parse(JSON.stringify(window.speechmesh.state)));
  if (report.state.status !== 'ready') throw new Error(`animate failed: ${report.state.error}`);
  report.emotionReport = await page.textContent('#emotion-report');
  report.timelineWords = await page.$$eval('#timeline .word', (w) => w.map((x) => x.textContent));
  report.hasMixer = await page.evaluate(() => window.speechmesh.mixer !== null);
  report.curves = await page.evaluate(() => ['jawOpen', 'mouthClose', 'browInnerUp'].map((n) => window.speechmesh.curve(n)?.times.length ?? 0));

  // The next frame, right after the page's own frame loop posed the head at this very currentTime.
  const sample = () => page.evaluate(() => new Promise((resolve) => requestAnimationFrame(() => resolve({
    currentTime: window.speechmesh.audio.currentTime,
    posedAt: window.speechmesh.posedAt,
    paused: window.speechmesh.audio.paused,
    influences: window.speechmesh.morphInfluences(),
    word: document.querySelector('#timeline .word.current')?.textContent ?? null,
  }))));

  // Play: the influences move while the audio's clock runs. Three read-outs, about 0.4 s of a 1.1 s clip: a slow
  // page must not reach the end first, or the press below (meant to pause) would start it again.
  await press('#play');
  report.playing = [];
  for (let i = 0; i < 3; i++) {
    await page.waitForTimeout(100);
    report.playing.push(await sample());
  }
  if (!(await page.evaluate(() => window.speechmesh.audio.paused))) await press('#play'); // pause

  mark('played');
  // Scrub like a user dragging the slider, then read the pose.
  report.probes = [];
  for (const t of args.probes) {
    await page.$eval('#scrub', (el, value) => {
      el.value = String(value);
      el.dispatchEvent(new Event('input', { bubbles: true }));
    }, t);
    report.probes.push({ requested: t, ...(await sample()) });
  }

  await page.$eval('#scrub', (el, value) => {
    el.value = String(value);
    el.dispatchEvent(new Event('input', { bubbles: true }));
  }, args.screenshotAt);
  await page.evaluate(() => document.activeElement?.blur());
  await page.setViewportSize({ width: 1280, height: 860 });
  await sample();
  await sample(); // the resized canvas has drawn
  await page.screenshot({ path: args.screenshot });
  await page.setViewportSize({ width: 900, height: 640 });

  mark('screenshot');
  // Download: npz of the same inputs.
  const [download] = await Promise.all([page.waitForEvent('download'), press('#downloads [data-format=npz]')]);
  const saved = join(args.downloadDir, download.suggestedFilename());
  await download.saveAs(saved);
  const bytes = readFileSync(saved);
  report.download = { path: saved, size: bytes.length, magic: bytes.subarray(0, 2).toString('latin1') };

  mark('downloaded');
  if (args.avatar) {
    await page.setInputFiles('#avatar-file', args.avatar);
    await page.waitForFunction(() => window.speechmesh.state.requests >= 2 || window.speechmesh.state.status === 'error');
    report.avatarState = await page.evaluate(() => JSON.parse(JSON.stringify(window.speechmesh.state)));
    report.avatarReport = await page.textContent('#avatar-report');
    report.avatarProbes = [];
    for (const t of args.probes) {
      await page.$eval('#scrub', (el, value) => {
        el.value = String(value);
        el.dispatchEvent(new Event('input', { bubbles: true }));
      }, t);
      report.avatarProbes.push({ requested: t, ...(await sample()) });
    }
  }
  mark('avatar');

  // Mix two styles: the style field goes out as JSON weights; with it, an emotion picked and its intensity set.
  const [a, b] = report.styles;
  await page.selectOption('#emotion', 'joy');
  await page.$eval('#emotion-strength', (el) => {
    el.value = '0.6';
    el.dispatchEvent(new Event('input', { bubbles: true }));
  });
  await page.selectOption('#style-a', a);
  await page.selectOption('#style-b', b);
  await page.$eval('#mix', (el) => {
    el.value = '0.3';
    el.dispatchEvent(new Event('input', { bubbles: true }));
  });
  await page.evaluate(() => { // note the style field of the next form the page sends (its Blob body is opaque)
    const send = window.fetch;
    window.fetch = (url, init) => {
      if (init?.body instanceof FormData) {
        window.sentStyle = init.body.get('style');
        window.sentEmotion = [init.body.get('emotion'), init.body.get('emotion_strength')];
      }
      return send(url, init);
    };
  });
  const before = await page.evaluate(() => window.speechmesh.state.requests);
  await press('#animate');
  report.mix = { styles: [a, b], style: await page.evaluate(() => window.sentStyle ?? null),
    emotionSent: await page.evaluate(() => window.sentEmotion ?? null) };
  await page.waitForFunction((n) => window.speechmesh.state.requests > n || window.speechmesh.state.status === 'error', before);
  report.mix.status = await page.evaluate(() => window.speechmesh.state.status);
  report.mix.emotion = await page.evaluate(() => window.speechmesh.state.emotion);
  report.mix.emotionReport = await page.textContent('#emotion-report');
  mark('mixed');

  // Record from the (fake) microphone: what Animate would send must be a WAV.
  await press('#record');
  await page.waitForFunction(() => document.querySelector('#record').textContent.includes('Stop'));
  await page.waitForTimeout(1200);
  await press('#record');
  await page.waitForFunction(() => document.querySelector('#audio-name').textContent.startsWith('recording.wav'));
  report.recording = await page.evaluate(() => window.speechmesh.audioFile());
  mark('recorded');

  // A file that is not audio: the problem's detail is shown.
  report.consoleErrorsBeforeBadUpload = report.consoleErrors.length;
  await page.setInputFiles('#audio-file', args.notAudio);
  await press('#animate');
  await page.waitForFunction(() => window.speechmesh.state.status === 'error');
  report.errorShown = await page.textContent('#error');
  report.errorHidden = await page.$eval('#error', (el) => el.hidden);
  mark('bad upload');
} catch (err) {
  report.failure = String(err?.stack ?? err);
} finally {
  await browser.close();
}
process.stdout.write(JSON.stringify(report));
