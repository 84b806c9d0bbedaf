// Renders every avatar of a likeness run in ONE headless Chromium session (viewer.html?page=likeness): reads the
// jobs (JSON array, see likeness_page.mjs) from JOBS_FILE, writes OUT_DIR/<i>_{front,three_quarter,id}.png
// and prints one JSON object {renderer, results: [{front, threeQuarter, id, head} | {error}]}.
// Usage: node likeness.mjs BASE_URL JOBS_FILE OUT_DIR
import { launchChromium } from './chromium.mjs';
import { readFileSync, writeFileSync } from 'node:fs';
import { join } from 'node:path';

const [base, jobsFile, outDir] = process.argv.slice(2);
const jobs = JSON.parse(readFileSync(jobsFile, 'utf8'));
const { page, close } = await launchChromium({ viewport: { width: 640, height: 640 }, profilePrefix: 'avb-likeness-' });
const results = [];
const logs = [];
try {
  page.on('pageerror', (e) => logs.push(`pageerror: ${e.message}`));
  await page.goto(`${base}/js/viewer.html?page=likeness`, { timeout: 60000 });
  await page.waitForFunction(() => window.__ready === true, null, { timeout: 60000 });
  for (const [i, job] of jobs.entries()) {
    try {
      const r = await page.evaluate((j) => window.renderAvatar(j), job);
      for (const [key, name] of [['front', 'front'], ['threeQuarter', 'three_quarter'], ['id', 'id']]) {
        const path = join(outDir, `${i}_${name}.png`);
        writeFileSync(path, Buffer.from(r[key].split(',')[1], 'base64'));
        r[key] = path;
      }
      results.push(r);
    } catch (err) {
      results.push({ url: job.url, error: String(err && err.message ? err.message : err) });
    }
  }
} finally {
  await close();
}
process.stdout.write(JSON.stringify({ results, logs: logs.slice(0, 20) }) + '\n');
