// The operators' page (server/web, served at / by odufinder-server --http-listen) in headless
// Chromium, driven by playwright-core: the page loads, shows the model and lists the catalog,
// shows a view's thumbnail, answers a dropped photo with the right label, retrains while
// showing progress, and deletes an object only once the confirmation is accepted.
// Screenshots go to $ODU_WEB_ARTIFACTS. Exit 77 (ctest: skipped) when Chromium is absent, and
// only then.
import { spawn } from 'node:child_process';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { fileURLToPath } from 'node:url';

const CHROMIUM = '/usr/bin/chromium';
const here = path.dirname(fileURLToPath(import.meta.url));
const server = process.env.ODU_SERVER_BIN;
const samples = process.env.ODU_OPENCV_SAMPLES || '/usr/share/doc/opencv-doc/examples/data';
const artifacts = process.env.ODU_WEB_ARTIFACTS || path.join(os.tmpdir(), 'odu-web-artifacts');

if (!fs.existsSync(CHROMIUM)) {
  console.log(`SKIP: ${CHROMIUM} is absent (Debian package chromium; scripts/install-web-test.sh)`);
  process.exit(77);
}
let chromium;
try {
  ({ chromium } = await import(path.join(here, 'node_modules', 'playwright-core', 'index.mjs')));
} catch (e) {
  // Chromium is here, so the test must run: a missing driver is a failed install, not a skip.
  console.error(`FAILED: playwright-core is not installed in tests/web (run scripts/install-web-test.sh): ${e.message}`);
  process.exit(1);
}

function check(cond, what) {
  if (!cond) throw new Error('FAILED: ' + what);
  console.log('ok: ' + what);
}

async function waitForFile(file, proc) {
  for (let i = 0; i < 300; ++i) {
    if (proc.exitCode !== null) throw new Error(`odufinder-server exited ${proc.exitCode}`);
    if (fs.existsSync(file) && fs.statSync(file).size > 0) {
      return Number(fs.readFileSync(file, 'utf8').trim());
    }
    await new Promise((r) => setTimeout(r, 100));
  }
  throw new Error(`odufinder-server wrote no ${file} in 30 s`);
}

const work = fs.mkdtempSync(path.join(os.tmpdir(), 'odu-web-'));
fs.mkdirSync(artifacts, { recursive: true });
const log = fs.openSync(path.join(work, 'server.log'), 'a');
const proc = spawn(server, [
  '--listen', '127.0.0.1:0', '--db', path.join(work, 'lib.db'),
  '--port-file', path.join(work, 'port'),
  '--http-listen', '127.0.0.1:0', '--http-port-file', path.join(work, 'http-port'),
  '--branching', '8', '--levels', '4', '--max-keypoints', '600',
  '--upsample-first-octave', 'false', '--calibration-queries', '40',
], { stdio: ['ignore', log, log] });
let browser;
let failed = false;
try {
  const port = await waitForFile(path.join(work, 'http-port'), proc);
  const base = `http://127.0.0.1:${port}`;
  // The catalog, over the API (what `odufinder import` does over gRPC).
  const catalog = { box: 'box.png', graf1: 'graf1.png', baboon: 'baboon.jpg', building: 'building.jpg' };
  for (const [label, file] of Object.entries(catalog)) {
    const res = await fetch(`${base}/v1/views?label=${label}&source=${file}`, {
      method: 'POST', headers: { 'Content-Type': 'application/octet-stream' },
      body: fs.readFileSync(path.join(samples, file)),
    });
    check(res.status === 201, `view of ${label} added (${res.status})`);
  }
  let res = await fetch(`${base}/v1/retrain`, {
    method: 'POST', headers: { 'Content-Type': 'application/json' }, body: '{}',
  });
  check(res.status === 202, 'first retrain started');
  for (let i = 0; i < 1200; ++i) {
    const r = await (await fetch(`${base}/v1/retrain`)).json();
    if (!r.running && r.model_version > 0) break;
    await new Promise((r) => setTimeout(r, 100));
  }

  browser = await chromium.launch({
    executablePath: CHROMIUM,
    args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
           '--disable-background-networking', '--disable-component-update', '--disable-sync'],
  });
  const page = await browser.newPage({ viewport: { width: 1280, height: 900 } });
  const errors = [];
  page.on('pageerror', (e) => errors.push(e.message));
  await page.goto(base + '/');
  await page.waitForSelector('body[data-loaded="true"]', { timeout: 30000 });
  check(await page.textContent('#model-version') === '1', 'the page shows model 1');
  check(await page.textContent('#objects-count') === '4', 'the page shows 4 objects');
  const labels = await page.$$eval('#objects tr', (rows) => rows.map((r) => r.dataset.label));
  check(JSON.stringify(labels.sort()) === JSON.stringify(Object.keys(catalog).sort()),
        `the catalog is listed: ${labels}`);
  await page.screenshot({ path: path.join(artifacts, 'catalog.png'), fullPage: true });

  // A view's thumbnail.
  await page.click('#objects tr[data-label="box"] td');
  await page.waitForFunction(() => {
    const img = document.querySelector('#views .view img');
    return img && img.complete && img.naturalWidth > 0;
  }, null, { timeout: 30000 });
  const thumb = await page.$eval('#views .view img', (img) => [img.naturalWidth, img.naturalHeight]);
  check(Math.max(...thumb) === 160, `the thumbnail is 160 px on its longer side (${thumb})`);
  await page.screenshot({ path: path.join(artifacts, 'views.png'), fullPage: true });

  // A photo dropped on the drop zone.
  const photo = fs.readFileSync(path.join(samples, 'box_in_scene.png')).toString('base64');
  const dataTransfer = await page.evaluateHandle((b64) => {
    const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
    const dt = new DataTransfer();
    dt.items.add(new File([bytes], 'box_in_scene.png', { type: 'image/png' }));
    return dt;
  }, photo);
  await page.dispatchEvent('#drop', 'drop', { dataTransfer });
  await page.waitForSelector('body[data-recognized="true"]', { timeout: 30000 });
  const answer = await page.$$eval('#result-labels li.result-label', (li) => li.map((l) => l.textContent));
  check(answer.length >= 1 && answer[0].startsWith('box '), `the dropped photo is "box": ${answer}`);
  const drawn = await page.$eval('#canvas', (c) => [c.width, c.height]);
  check(drawn[0] === 512 && drawn[1] === 384, `the annotated photo is drawn at its size (${drawn})`);
  await page.screenshot({ path: path.join(artifacts, 'recognized.png'), fullPage: true });

  // Retrain from the page and watch it.
  await page.evaluate(() => {
    window.phases = [];
    new MutationObserver(() => window.phases.push(document.querySelector('#retrain-phase').textContent))
        .observe(document.querySelector('#retrain-phase'), { childList: true, characterData: true, subtree: true });
  });
  await page.click('#retrain-start');
  await page.waitForFunction(() => document.querySelector('#retrain-phase').textContent
      .startsWith('idle (model 2)'), null, { timeout: 120000 });
  await page.waitForFunction(() => document.querySelector('#model-version').textContent === '2',
                             null, { timeout: 30000 });
  check(true, 'the retrain made model 2, shown in the header');
  const phases = await page.evaluate(() => window.phases);
  check(phases.some((p) => p.startsWith('running: ')), `the page showed the retrain running: ${[...new Set(phases)]}`);
  await page.screenshot({ path: path.join(artifacts, 'retrained.png'), fullPage: true });

  // Delete: dismissed first (nothing happens), then accepted.
  let asked = '';
  page.once('dialog', (d) => { asked = d.message(); d.dismiss(); });
  await page.click('#objects tr[data-label="baboon"] button.danger');
  await page.waitForTimeout(300);
  check(asked.includes('"baboon"'), `the page asks before deleting: ${asked}`);
  check((await page.$$('#objects tr')).length === 4, 'a dismissed confirmation deletes nothing');
  page.once('dialog', (d) => d.accept());
  await page.click('#objects tr[data-label="baboon"] button.danger');
  await page.waitForFunction(() => document.querySelectorAll('#objects tr').length === 3, null,
                             { timeout: 30000 });
  check(await page.textContent('#objects-count') === '3', 'an accepted confirmation deletes it');
  await page.screenshot({ path: path.join(artifacts, 'deleted.png'), fullPage: true });
  check(errors.length === 0, `no script errors (${errors.join('; ')})`);
  console.log(`screenshots in ${artifacts}`);
} catch (e) {
  failed = true;
  console.error(e.stack || e.message);
  console.error('--- server log:\n' + fs.readFileSync(path.join(work, 'server.log'), 'utf8').slice(-4000));
} finally {
  if (browser) await browser.close();
  proc.kill('SIGTERM');
  await new Promise((r) => (proc.exitCode !== null ? r() : proc.on('exit', r)));
  fs.rmSync(work, { recursive: true, force: true });
}
process.exit(failed ? 1 : 0);
