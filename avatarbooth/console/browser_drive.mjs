// Drives the operator console in headless Chromium like an operator (the console's browser test).
// Usage: node browser_drive.mjs BASE_URL OUT_DIR TOOLS_DIR RECORDING
//   1. a capture of "Grace Hopper" from the devices (a replay station has none: a player fails it, the page
//      shows the stage, the reason and a Retake button), then its Retake (a new capture, failing alike);
//   2. a capture of "Ada Lovelace" replaying RECORDING: the QA advice appears, the queue reaches
//      "exported" (the advice panel shows the landmark preview image); the page's Preview button loads the .vrm into the 3-D preview, which turns until
//      its "Front view" toggle (pressed from the keyboard) stops it facing the camera;
//   3. a full-page screenshot OUT_DIR/console.png.
// Prints one JSON object (what the page showed, with times in ms); exits 1 on a failed step.
// playwright-core is loaded from TOOLS_DIR/node_modules (tools/js), Chromium from $CHROMIUM.
import { join } from 'node:path';
import { pathToFileURL } from 'node:url';

const [base, outDir, toolsDir, recording] = process.argv.slice(2);
const { launchChromium } = await import(pathToFileURL(join(toolsDir, 'chromium.mjs')).href);
const report = { steps: [], logs: [] };
const step = (name, extra = {}) => report.steps.push({ name, ms: Date.now() - t0, ...extra });
const t0 = Date.now();

const { page, close } = await launchChromium({ viewport: { width: 1280, height: 860 }, profilePrefix: 'avb-console-' });
let code = 0;
try {
  page.setDefaultTimeout(30000);
  page.on('console', (m) => { if (report.logs.length < 50) report.logs.push(`${m.type()}: ${m.text()}`); });
  page.on('pageerror', (e) => report.logs.push(`pageerror: ${e.message}`));
  await page.goto(base, { timeout: 30000 });
  await page.waitForFunction(() => document.getElementById('station').classList.contains('up'), null, { timeout: 30000 });
  step('station up', { station: await page.textContent('#station') });

  // 1. a capture without a recording on a replay station: fails at the player, with a Retake button
  await page.getByLabel('Subject name').fill('Grace Hopper');
  await page.getByLabel('Recording to replay').selectOption('');
  await page.getByRole('button', { name: 'Capture', exact: true }).click();
  await page.waitForSelector('#current[data-state="failed"] #retake-current', { timeout: 60000 });
  report.failed = {
    capture_id: await page.getAttribute('#current', 'data-capture-id'),
    failure: (await page.textContent('#failure')).trim(),
    queueRetake: await page.locator('#queue-body tr[data-state="failed"] button[data-action="retake"]').count(),
  };
  step('failed capture shown', report.failed);
  // Retake from the advice panel: a new capture of the same subject (it fails the same way here)
  await page.click('#retake-current');
  await page.waitForFunction((old) => window.__console.selected && window.__console.selected !== old,
    report.failed.capture_id, { timeout: 15000 });
  report.retake = { capture_id: await page.evaluate(() => window.__console.selected) };
  await page.waitForSelector(`#current[data-capture-id="${report.retake.capture_id}"][data-state="failed"]`, { timeout: 60000 });
  report.retake.subject = (await page.textContent('#current .current-title strong')).trim();
  report.retake.message = (await page.textContent('#form-message')).trim();
  step('retake shown', report.retake);

  // 2. a capture replaying the recording, submitted with Enter in the name field
  await page.getByLabel('Subject name').fill('Ada Lovelace');
  await page.getByLabel('Recording to replay').selectOption(recording);
  await page.getByLabel('Gender').selectOption('female');
  await page.getByLabel('Subject name').press('Enter');
  await page.waitForFunction((old) => window.__console.selected && window.__console.selected !== old,
    report.retake.capture_id, { timeout: 15000 });
  const cid = await page.evaluate(() => window.__console.selected);
  const tSubmit = Date.now();
  await page.waitForSelector(`#current[data-capture-id="${cid}"] .passed`, { timeout: 120000 });
  report.adviceMs = Date.now() - tSubmit;
  // the landmark preview is written before the landmarks are published: it is named with the first advice
  report.landmarks = { withAdvice: await page.evaluate((id) => {
    const c = window.__console.captures.find((x) => x.capture_id === id);
    return !!(c && c.preview_url);
  }, cid) };
  await page.waitForSelector(`#current[data-capture-id="${cid}"] #landmark-preview[data-loaded="true"]`, { timeout: 30000 });
  report.landmarksMs = Date.now() - tSubmit;
  Object.assign(report.landmarks, await page.evaluate(() => {
    const img = document.getElementById('landmark-preview');
    return { src: img.getAttribute('src'), naturalWidth: img.naturalWidth, naturalHeight: img.naturalHeight,
      shownWidth: img.getBoundingClientRect().width, alt: img.alt };
  }));
  step('landmark preview shown', report.landmarks);
  await page.waitForSelector(`#queue-body tr[data-capture-id="${cid}"][data-state="exported"]`, { timeout: 120000 });
  report.exportedMs = Date.now() - tSubmit;
  report.exported = {
    capture_id: cid,
    queueState: await page.textContent(`#queue-body tr[data-capture-id="${cid}"] .badge`),
    advice: await page.locator('#advice-list li').allTextContents(),
    passed: await page.textContent('#current .passed'),
    roomCode: await page.textContent('#current #room-code', { timeout: 10000 }),
  };
  step('exported', report.exported);

  // 3. the 3-D preview of that avatar
  await page.click('#preview-current');
  await page.waitForSelector('#preview[data-state="ready"]', { timeout: 90000 });
  await page.waitForFunction(() => window.__consolePreview.frames > 20, null, { timeout: 60000 });
  report.preview = await page.evaluate(() => {
    const p = window.__consolePreview;
    return { url: p.url, isVrm: p.isVrm, height: p.height, bones: p.bones, expressions: p.expressions,
      frames: p.frames, ...p.preview.foregroundPixels() };
  });
  const r0 = await page.evaluate(() => window.__consolePreview.preview.turntable.rotation.y);
  await page.waitForTimeout(500);
  report.preview.turned = (await page.evaluate(() => window.__consolePreview.preview.turntable.rotation.y)) - r0;
  report.preview.status = await page.textContent('#preview-status');
  // stop the turntable from the keyboard: the avatar faces the camera for the screenshot
  await page.focus('#rotate-button');
  await page.keyboard.press('Enter');
  report.preview.frontView = await page.getAttribute('#rotate-button', 'aria-pressed');
  const framesNow = await page.evaluate(() => window.__consolePreview.frames);
  await page.waitForFunction((n) => window.__consolePreview.frames > n + 2, framesNow, { timeout: 30000 });
  step('preview ready', report.preview);
  report.screenshot = join(outDir, 'console.png');
  await page.screenshot({ path: report.screenshot, fullPage: true });
  step('screenshot');
} catch (e) {
  report.error = String(e.stack || e);
  code = 1;
  try {
    report.screenshot = join(outDir, 'console-error.png');
    await page.screenshot({ path: report.screenshot, fullPage: true });
  } catch (e2) { /* nothing more to show */ }
} finally {
  await close();
}
process.stdout.write(JSON.stringify(report) + '\n');
process.exit(code);
