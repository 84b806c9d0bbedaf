// Headless Chromium (Debian's /usr/bin/chromium via playwright-core) opens viewer.html on a local
// server and prints the page's JSON result; screenshots are written to OUT_DIR as PNG.
// Usage: node browser_check.mjs BASE_URL FILES(comma-separated, relative to BASE_URL) OUT_DIR
import { launchChromium } from './chromium.mjs';
import { writeFileSync } from 'node:fs';
import { join } from 'node:path';

const [base, files, outDir] = process.argv.slice(2);
const { page, close } = await launchChromium({ viewport: { width: 480, height: 640 } });
let result;
try {
  const logs = [];
  page.on('console', (m) => logs.push(`${m.type()}: ${m.text()}`));
  page.on('pageerror', (e) => logs.push(`pageerror: ${e.message}`));
  await page.goto(`${base}/js/viewer.html?files=${encodeURIComponent(files)}`, { timeout: 60000 });
  await page.waitForFunction(() => window.__done === true, null, { timeout: 120000 });
  result = await page.evaluate(() => window.__result);
  result.logs = logs.slice(0, 50);
  for (const [i, r] of (result.results || []).entries()) {
    for (const key of ['shotBody', 'shotPosed', 'shotFace', 'shotViseme']) {
      if (r[key] && outDir) {
        const path = join(outDir, `${i}_${key}.png`);
        writeFileSync(path, Buffer.from(r[key].split(',')[1], 'base64'));
        r[key] = path;
      }
    }
  }
} finally {
  await close();
}
process.stdout.write(JSON.stringify(result) + '\n');
