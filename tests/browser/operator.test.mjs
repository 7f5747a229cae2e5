// The operator page against a running simulated mission (sim + rt-control
// --operator --sensors + processing serve --operator, started by run.sh):
// progress advances, the pipeline's counters and cloud arrive live, Pause
// stops the robot (rt-control reports held), Resume finishes the mission,
// the design surface turns covered where the scanner swept it, the LiDAR
// map lies where the walls are, the inspection report shows with its
// histogram, region table and a clickable colour map, and a screenshot is
// kept.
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
  // The phase can come from rt-control's robot state before the command
  // link's first status poll (every 250 ms) says it is connected.
  await page
    .waitForFunction(() => document.querySelector('#rt-status').textContent.includes('connected'), null, { timeout: 10000 })
    .catch(() => {});
  assert((await text('#rt-status')).includes('connected'), 'rt-control not connected');
});

await check('the LiDAR is drawn in the world: the latest scan lies on the hall walls, the map accumulates', async () => {
  // Early, while the base has hardly moved: odometry (what the page places
  // scans by) is then still close to the simulator's truth. The same scan
  // drawn in the base frame would miss the walls as soon as the base has
  // moved or turned.
  await page.waitForFunction(() => Number(document.body.dataset.lidarMapPoints) > 20, null, { timeout: 60000 });
  const m = await page.evaluate(async () => {
    const token = new URLSearchParams(location.search).get('token');
    const r = await fetch('/api/lidar', { headers: token ? { Authorization: 'Bearer ' + token } : {} });
    const buf = await r.arrayBuffer(), dv = new DataView(buf);
    const ns = dv.getUint32(4, true), nm = dv.getUint32(8, true);
    const p = new Float32Array(buf, 12, 3 * ns);
    // The simulator's hall (tools/sim/src/world.rs): walls at x -6 and 18,
    // y -7 and 7; the blade footprint near (5..11, 2.8..3.5).
    let on = 0;
    for (let i = 0; i < ns; i++) {
      const x = p[3 * i], y = p[3 * i + 1];
      const wall = Math.min(Math.abs(x + 6), Math.abs(x - 18), Math.abs(y + 7), Math.abs(y - 7)) < 0.25;
      const blade = x > 4.8 && x < 11.2 && y > 2.6 && y < 3.7;
      if (wall || blade) on++;
    }
    return { ns, nm, on };
  });
  assert(m.ns > 100 && m.nm > 20, `LiDAR view empty: ${JSON.stringify(m)}`);
  assert(m.on >= 0.9 * m.ns, `the latest LiDAR scan is off the walls (drawn in the wrong frame?): ${m.on} of ${m.ns} on them`);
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

await check('coverage on the design surface: the plate drawn, regions turn covered as frames fuse', async () => {
  // run.sh's plate is the mission's design surface: the scanner sweeps it
  // as the base drives to its first goal.
  await page.waitForFunction(() => Number(document.body.dataset.coverageRegions) > 0, null, { timeout: 60000 });
  await page.waitForFunction(() => Number(document.body.dataset.coveredRegions) > 0, null, { timeout: 180000 });
  const c = await page.evaluate(() => ({
    regions: Number(document.body.dataset.coverageRegions),
    covered: Number(document.body.dataset.coveredRegions),
    fromRegions: Number(document.body.dataset.coverageFromRegions),
    shown: document.querySelector('#coverage').textContent,
  }));
  assert(c.covered < c.regions, `every region covered already: ${JSON.stringify(c)}`);
  // The page's area-weighted sum of the per-region bytes agrees with the
  // fraction serve computed (report definition), to the byte quantisation
  // and the display's 0.1 %.
  const served = parseFloat(c.shown) / 100;
  assert(Math.abs(served - c.fromRegions) < 0.006, `page ${c.fromRegions} vs served ${c.shown}`);
  // Both colours are on the screen: covered (green) and not yet (red).
  const px = await page.evaluate(() => {
    const gl = document.querySelector('#view canvas').getContext('webgl2') || document.querySelector('#view canvas').getContext('webgl');
    const w = gl.drawingBufferWidth, h = gl.drawingBufferHeight, d = new Uint8Array(4 * w * h);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, d);
    let green = 0, red = 0;
    for (let i = 0; i < d.length; i += 4) {
      if (d[i + 1] > 110 && d[i + 1] > d[i] + 50 && d[i + 1] > d[i + 2] + 30) green++;
      if (d[i] > 90 && d[i] > d[i + 1] + 50 && d[i] > d[i + 2] + 50) red++;
    }
    return { green, red };
  });
  assert(px.green > 50 && px.red > 50, `coverage colours not drawn: ${JSON.stringify(px)}`);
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
