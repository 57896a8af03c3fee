// Spoken cues with the Web Speech API where the browser has it (every cue is also written
// on screen, so a browser without speech or a muted voice loses nothing).
import { speechLang } from './logic.js';

const VOICE_KEY = 'telearm.app.voice';

export class Speaker {
  constructor(win = globalThis) {
    this.synth = win.speechSynthesis && typeof win.SpeechSynthesisUtterance === 'function' ? win.speechSynthesis : null;
    this.Utterance = win.SpeechSynthesisUtterance;
    this.storage = win.localStorage || null;
    let on = true;
    try { on = this.storage?.getItem(VOICE_KEY) !== 'off'; } catch { on = true; }
    this.on = on;
    this.spoken = []; // the last cues sent to the synthesiser (the e2e reads them)
  }

  get available() {
    return this.synth !== null;
  }

  setOn(on) {
    this.on = on;
    try { this.storage?.setItem(VOICE_KEY, on ? 'on' : 'off'); } catch { /* not kept */ }
    if (!on && this.synth) this.synth.cancel();
  }

  /** Speaks `text` in the app's language; a count cancels what is still queued (it is stale). */
  say(text, lang, { urgent = false } = {}) {
    if (!this.on || !this.synth || !text) return false;
    if (urgent) this.synth.cancel();
    const u = new this.Utterance(text);
    u.lang = speechLang(lang);
    u.rate = 0.95;
    this.synth.speak(u);
    this.spoken.push(text);
    if (this.spoken.length > 50) this.spoken.shift();
    return true;
  }
}
