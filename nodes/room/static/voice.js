// The participant's microphone → Oculus viseme weights, in this browser, by @met4citizen/headaudio
// (an AudioWorklet: MFCC features, Gaussian prototypes, its pre-trained English model). Also a
// level meter (RMS of the last 1024 samples) so the page can say whether it hears anything.
import { HeadAudio } from '@met4citizen/headaudio';

const BASE = '/vendor/@met4citizen/headaudio/dist/';

export class Voice {
  constructor(visemeNames) {
    this.values = Object.fromEntries(visemeNames.map((n) => [n, 0]));
    this.running = false;
    this.level = 0;
    this.error = null;
  }

  async start() {
    const ctx = new AudioContext();
    await ctx.audioWorklet.addModule(`${BASE}headworklet.min.mjs`);
    const stream = await navigator.mediaDevices.getUserMedia({
      audio: { echoCancellation: false, noiseSuppression: false, autoGainControl: false } });
    const source = ctx.createMediaStreamSource(stream);
    const node = new HeadAudio(ctx, { processorOptions: {},
      parameterData: { vadGateActiveDb: -40, vadGateInactiveDb: -55 } });
    await node.loadModel(`${BASE}model-en-mixed.bin`);
    node.onvalue = (key, value) => { if (key in this.values) this.values[key] = value; };
    source.connect(node);
    this.analyser = ctx.createAnalyser();
    this.analyser.fftSize = 1024;
    source.connect(this.analyser);
    this.samples = new Float32Array(this.analyser.fftSize);
    if (ctx.state !== 'running') await ctx.resume();
    Object.assign(this, { ctx, stream, node, running: true });
    return this;
  }

  /** Advance the viseme easing by dt milliseconds and measure the level. */
  update(dtMs) {
    if (!this.running) return;
    this.node.update(dtMs);
    this.analyser.getFloatTimeDomainData(this.samples);
    let s = 0;
    for (const x of this.samples) s += x * x;
    this.level = Math.sqrt(s / this.samples.length);
  }
}
