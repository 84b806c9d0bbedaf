// How the project starts a browser for its tests: Debian's Chromium ($CHROMIUM, default
// /usr/bin/chromium) through playwright-core, headless, with a fresh temporary profile (playwright's
// form of --user-data-dir=<tmp>), no background networking (the machine has no network), and WebGL
// by SwiftShader (there is no GPU). One place for these flags; both browser tests use it.
import { createRequire } from 'node:module';
import { mkdtempSync, rmSync } from 'node:fs';
import { tmpdir } from 'node:os';
import { join } from 'node:path';

const { chromium } = createRequire(import.meta.url)('playwright-core');

export const CHROMIUM_ARGS = ['--headless', '--no-sandbox', '--disable-gpu', '--disable-background-networking',
  '--disable-component-update', '--no-first-run',
  '--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--ignore-gpu-blocklist'];

// Returns { browser, page, close }: close() shuts the browser and removes the profile.
// extraArgs: more Chromium flags (e.g. a fake microphone playing a file).
export async function launchChromium({ viewport, profilePrefix = 'avb-chromium-', timeout = 60000, extraArgs = [] }) {
  const profile = mkdtempSync(join(tmpdir(), profilePrefix));
  const browser = await chromium.launchPersistentContext(profile, {
    executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
    headless: true,
    args: [...CHROMIUM_ARGS, ...extraArgs],
    viewport,
    timeout,
  });
  const page = browser.pages()[0] || await browser.newPage();
  const close = async () => {
    await browser.close();
    rmSync(profile, { recursive: true, force: true });
  };
  return { browser, page, close };
}
