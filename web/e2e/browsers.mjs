// The browser of the patient's app journey (e2e/app.mjs): `chromium` is Debian's chromium
// through playwright-core (lib.mjs launchBrowser, its objects returned unchanged);
// `firefox` is Debian's firefox-esr through puppeteer-core over WebDriver BiDi (as
// e2e/firefox.mjs drives it; playwright-core cannot drive a stock Firefox), wrapped in the
// playwright-style subset app.mjs calls:
//   browser.newContext({viewport, deviceScaleFactor, isMobile, hasTouch}), browser.version(),
//   browser.close(); context.newPage(), context.close();
//   page.goto, url, reload, evaluate(fn | source, arg), waitForFunction(fn, arg, {timeout}),
//   waitForSelector(sel, {timeout}) (visible, as playwright's default), focus, keyboard.press
//   and .type, fill, textContent, isDisabled, getAttribute, $$eval, screenshot({path,
//   fullPage}), on('console' | 'pageerror').
// A call outside it is missing on the Firefox page on purpose (a TypeError): add it here,
// with playwright's meaning, rather than a Firefox branch in app.mjs.
// Firefox differences (docs/web.md): every page is its own window (a background tab would
// throttle its timers and animation frames); Firefox turns Enter on a focused button into
// a click only in the focused window (playwright emulates focus for every Chromium page),
// so focus, fill and the keyboard first bring their page's window to the front, as a
// patient clicking into it would; `isMobile` has no BiDi equivalent and Firefox ESR 153
// answers emulation.setTouchOverride with "unknown command" (puppeteer ignores it), so the
// phone page is a plain 390 px window. Run under xvfb-run: headless Firefox finds no GL
// driver without a display.
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { launchBrowser as launchChromium } from './lib.mjs';

export const BROWSERS = ['chromium', 'firefox'];

/** The browser named on the command line: `--browser firefox` (default chromium). */
export function browserArg(argv = process.argv) {
  const i = argv.indexOf('--browser');
  const name = i >= 0 ? argv[i + 1] : 'chromium';
  if (!BROWSERS.includes(name)) throw new Error(`--browser ${name}: one of ${BROWSERS.join(', ')}`);
  return name;
}

/** Resolves with {browser}: playwright's Browser for chromium, the wrapper below for firefox. */
export async function launchBrowser(name = 'chromium') {
  if (name === 'chromium') return launchChromium();
  if (name === 'firefox') return { browser: await launchFirefox() };
  throw new Error(`unknown browser ${name}`);
}

const TIMEOUT = 30000; // playwright's default for actions and waits

/**
 * puppeteer-core's launch options for headless Firefox ESR with a fresh profile: software
 * WebGL (no GPU here), no first-run pages, no updates. Used here and by e2e/firefox.mjs.
 */
export function firefoxLaunchOptions(executablePath, userDataDir) {
  return {
    browser: 'firefox',
    executablePath,
    headless: true,
    userDataDir,
    extraPrefsFirefox: { 'webgl.force-enabled': true, 'browser.shell.checkDefaultBrowser': false, 'app.update.enabled': false },
  };
}

async function launchFirefox() {
  const exe = process.env.FIREFOX || '/usr/bin/firefox-esr';
  if (!fs.existsSync(exe)) throw new Error(`${exe} not found: apt-get install -y firefox-esr`);
  const { default: puppeteer } = await import('puppeteer-core');
  const profile = fs.mkdtempSync(path.join(os.tmpdir(), 'telearm-firefox-'));
  let browser;
  try {
    browser = await puppeteer.launch({ ...firefoxLaunchOptions(exe, profile), defaultViewport: null });
  } catch (e) {
    fs.rmSync(profile, { recursive: true, force: true });
    throw e;
  }
  return new FirefoxBrowser(browser, profile);
}

class FirefoxBrowser {
  constructor(b, profile) {
    this.b = b;
    this.profile = profile;
  }
  version() {
    return this.b.version();
  }
  /** A user context (own cookies and storage, as a playwright context); its pages get `opts`. */
  async newContext(opts = {}) {
    return new FirefoxContext(this, await this.b.createBrowserContext(), opts);
  }
  async close() {
    try {
      await this.b.close();
    } finally {
      fs.rmSync(this.profile, { recursive: true, force: true });
    }
  }
}

class FirefoxContext {
  constructor(browser, ctx, { viewport = { width: 1280, height: 720 }, deviceScaleFactor = 1, isMobile = false, hasTouch = false } = {}) {
    this.browser = browser;
    this.ctx = ctx;
    this.viewport = { width: viewport.width, height: viewport.height, deviceScaleFactor, isMobile, hasTouch };
  }
  async newPage() {
    // a window of its own: a second tab would sit in the background, its timers and
    // animation frames throttled
    const p = await this.ctx.newPage({ type: 'window' });
    await p.setViewport(this.viewport);
    const page = new FirefoxPage(p, this.browser);
    this.browser.front = page; // a new window opens in front
    return page;
  }
  close() {
    return this.ctx.close();
  }
}

class FirefoxPage {
  constructor(p, browser) {
    this.p = p;
    this.browser = browser;
    this.keyboard = {
      press: async (key) => { await this.#toFront(); await p.keyboard.press(key); },
      type: async (text) => { await this.#toFront(); await p.keyboard.type(text); },
    };
  }
  /** This page's window to the front (browsingContext.activate) unless it is there already. */
  async #toFront() {
    if (this.browser.front === this) return;
    await this.p.bringToFront();
    this.browser.front = this;
  }
  goto(url) {
    return this.p.goto(url, { waitUntil: 'load', timeout: TIMEOUT });
  }
  url() {
    return this.p.url();
  }
  reload() {
    return this.p.reload({ waitUntil: 'load', timeout: TIMEOUT });
  }
  /** A function with one argument, or a script's source (evaluated as it stands). */
  evaluate(fn, arg) {
    return typeof fn === 'string' || arg === undefined ? this.p.evaluate(fn) : this.p.evaluate(fn, arg);
  }
  /** playwright's argument order (fn, arg, options); polled every 100 ms. */
  waitForFunction(fn, arg, { timeout = TIMEOUT } = {}) {
    return this.p.waitForFunction(fn, { timeout, polling: 100 }, arg);
  }
  /** Visible, as playwright's default state. */
  waitForSelector(sel, { timeout = TIMEOUT } = {}) {
    return this.p.waitForSelector(sel, { visible: true, timeout });
  }
  // playwright's element actions wait for the element to be there
  async #attached(sel) {
    await this.p.waitForSelector(sel, { timeout: TIMEOUT });
  }
  async focus(sel) {
    await this.#attached(sel);
    await this.#toFront();
    await this.p.focus(sel);
  }
  /** Waits for the field visible and enabled, focuses it and replaces its value. */
  async fill(sel, value) {
    await this.#toFront();
    await this.p.locator(sel).setTimeout(TIMEOUT).fill(value);
  }
  async textContent(sel) {
    await this.#attached(sel);
    return this.p.$eval(sel, (e) => e.textContent);
  }
  /** playwright's meaning: a disabled native control (or in a disabled fieldset), or under aria-disabled=true. */
  async isDisabled(sel) {
    await this.#attached(sel);
    return this.p.$eval(sel, (e) => e.matches(':disabled') || e.closest('[aria-disabled="true"]') !== null);
  }
  async getAttribute(sel, name) {
    await this.#attached(sel);
    return this.p.$eval(sel, (e, n) => e.getAttribute(n), name);
  }
  $$eval(sel, fn, arg) {
    return arg === undefined ? this.p.$$eval(sel, fn) : this.p.$$eval(sel, fn, arg);
  }
  screenshot({ path: file, fullPage = false } = {}) {
    return this.p.screenshot({ path: file, fullPage });
  }
  close() {
    if (this.browser.front === this) this.browser.front = null;
    return this.p.close();
  }
  /** 'console' (message.type(), message.text()) and 'pageerror' (an Error) as in playwright. */
  on(event, fn) {
    if (event !== 'console' && event !== 'pageerror') throw new Error(`page.on('${event}') not adapted for Firefox`);
    this.p.on(event, fn);
    return this;
  }
}
