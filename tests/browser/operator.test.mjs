// The operator page against a running simulated mission (sim + rt-control
// --operator --sensors + processing serve --operator, started by run.sh):
// progress advances, the pipeline's counters and cloud arrive live, Pause
// stops the robot (rt-control reports held), Resume finishes the mission,
// the inspection report shows with its histogram, region table and a
// clickable colour map, and a screenshot is kept.
import { launch, check, summary, assert } from './browser.mjs';
import { writeFileSync, statSync } from 'node:fs';

const url = process.env.OPERATOR_URL;
const artifacts = process.env.ARTIFACTS;
assert(url && artifacts, 'OPERATOR_URL and ARTIFACTS must be set');

const { context, close } = await launch();
const page = context.pages()[0] || await context.newPage();
const errors = [];
page.on('pageerror', e => errors.push(String(e)));
const text = (sel) => page.locator(sel).innerText();
const attr = (name) => page.evaluate((n) => document.body.dataset[n], name);
const stepsDone = async () => Number(await page.locator('#steps').getAttribute('data-done'));

await check('the page loads before the mission and shows it running', async () => {
  await page.goto(url);
  await page.waitForFunction(() => document.querySelector('#rt-status').textContent.length > 0, null, { timeout: 60000 });
  // rt-control starts now (run.sh waits for this file).
  if (process.env.READY_FILE) writeFileSync(process.env.READY_FILE, 'ready\n');
  await page.waitForFunction(() => document.body.dataset.phase === 'running', null, { timeout: 120000 });
  assert((await text('#rt-status')).includes('connected'), 'rt-control not connected');
});

await check('progress advances', async () => {
  const first = await stepsDone();
  await page.waitForFunction((f) => Number(document.querySelector('#steps').dataset.done) > f, first, { timeout: 120000 });
  // Wait until the base drives to the second goal (step 3 of 5).
  await page.waitForFunction(() => Number(document.querySelector('#steps').dataset.done) >= 2, null, { timeout: 120000 });
});

await check('the live pipeline feeds the page: frames counted, the cloud grows', async () => {
  // processing serve publishes its counters and the decimated cloud as
  // the frames arrive (not a finished report).
  await page.waitForFunction(() => Number(document.querySelector('#frames').textContent) > 0, null, { timeout: 60000 });
  const first = Number(await text('#frames'));
  await page.waitForFunction((f) => Number(document.querySelector('#frames').textContent) > f, first, { timeout: 60000 });
  await page.waitForFunction(() => Number(document.body.dataset.cloudPoints) > 0, null, { timeout: 60000 });
  assert(Number(await text('#frames')) > first, 'frames did not advance');
});

await check('pause stops the robot and rt-control reports it held', async () => {
  await page.click('#btn-pause');
  await page.waitForFunction(() => document.querySelector('#ack').dataset.command === 'pause', null, { timeout: 30000 });
  const ack = await text('#ack');
  assert(ack.includes('pause accepted'), `pause not acknowledged: ${ack}`);
  await page.waitForFunction(() => document.body.dataset.pause === 'held', null, { timeout: 60000 });
  assert((await text('#pause')) === 'held', 'pause badge is not "held"');
  const pose = await text('#pose');
  const steps = await stepsDone();
  const cycles = Number(await text('#cycles'));
  await page.waitForTimeout(1500);
  assert((await text('#pose')) === pose, `the robot moved while held: ${pose} -> ${await text('#pose')}`);
  assert((await stepsDone()) === steps, 'a step finished while held');
  assert(Number(await text('#cycles')) > cycles, 'the control cycle stopped');
});

await check('a second pause is refused with the reason', async () => {
  await page.click('#btn-pause');
  await page.waitForFunction(() => document.querySelector('#ack').textContent.includes('already paused'), null, { timeout: 30000 });
});

await check('resume continues to the end of the mission', async () => {
  await page.click('#btn-resume');
  await page.waitForFunction(() => document.querySelector('#ack').dataset.command === 'resume', null, { timeout: 30000 });
  assert((await text('#ack')).includes('resume accepted'), `resume not acknowledged: ${await text('#ack')}`);
  await page.waitForFunction(() => document.body.dataset.phase === 'done', null, { timeout: 240000 });
  const [done, total] = (await text('#steps')).split('/').map(s => Number(s.trim()));
  assert(done === total && total > 0, `steps ${done} / ${total}`);
});

await check('the report is shown: verdict, histogram, regions, colour map with local deviation', async () => {
  await page.waitForFunction(() => document.body.dataset.report === 'loaded', null, { timeout: 60000 });
  const verdict = await text('#verdict');
  assert(verdict === 'PASS' || verdict === 'FAIL', `verdict ${verdict}`);
  assert(await page.locator('#regions tbody tr').count() > 0, 'no region rows');
  const inked = await page.evaluate(() => {
    const count = (id) => {
      const c = document.getElementById(id);
      const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
      let n = 0;
      for (let i = 0; i < d.length; i += 4) if (d[i] < 250 || d[i + 1] < 250 || d[i + 2] < 250) n++;
      return n;
    };
    return { histogram: count('histogram'), map: count('devmap') };
  });
  assert(inked.histogram > 500 && inked.map > 2000, `charts look empty: ${JSON.stringify(inked)}`);
  // Click the first drawn point of the map: its deviation is shown.
  const target = await page.evaluate(() => {
    const c = document.getElementById('devmap');
    const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
    for (let y = Math.floor(c.height / 2); y < c.height; y++)
      for (let x = 0; x < c.width; x++) {
        const i = 4 * (y * c.width + x);
        if (d[i] < 250 || d[i + 1] < 250 || d[i + 2] < 250) {
          const r = c.getBoundingClientRect();
          return { x: x * r.width / c.width, y: y * r.height / c.height };
        }
      }
    return null;
  });
  assert(target, 'no point drawn on the map');
  await page.locator('#devmap').click({ position: target });
  const pick = await text('#devpick');
  assert(/deviation [+-]\d+\.\d{3} mm at/.test(pick), `no local deviation shown: ${pick}`);
});

await check('a full-page screenshot is written and not empty', async () => {
  const file = `${artifacts}/operator.png`;
  const png = await page.screenshot({ fullPage: true });
  writeFileSync(file, png);
  assert(statSync(file).size > 20000, `screenshot only ${statSync(file).size} bytes`);
  assert(errors.length === 0, `errors on the page: ${errors.join('; ')}`);
});

await close();
process.exit(summary());
