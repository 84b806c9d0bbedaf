// Khronos glTF Validator on each file named on the command line; prints one JSON array of reports.
// Usage: node tools/js/validate.mjs FILE... (install the package first: npm ci --prefix tools/js)
import { readFile } from 'node:fs/promises';
import { basename } from 'node:path';
import validator from 'gltf-validator';

const reports = [];
for (const file of process.argv.slice(2)) {
  try {
    const bytes = new Uint8Array(await readFile(file));
    const report = await validator.validateBytes(bytes, {
      uri: basename(file),
      maxIssues: 200,
      externalResourceFunction: () => Promise.reject(new Error('external resources are not allowed')),
    });
    reports.push({ file, report });
  } catch (err) {
    reports.push({ file, error: String(err && err.message ? err.message : err) });
  }
}
process.stdout.write(JSON.stringify({ validatorVersion: validator.version(), reports }) + '\n');
