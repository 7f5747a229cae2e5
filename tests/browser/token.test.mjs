// The page bound to a non-loopback address (0.0.0.0, reached over
// loopback) with a token: without it every request is refused, with it the
// page works.
import { launch, check, summary, assert } from './browser.mjs';

const base = process.env.OPERATOR_URL;
const token = process.env.OPERATOR_TOKEN;
assert(base && token, 'OPERATOR_URL and OPERATOR_TOKEN must be set');

const { context, close } = await launch();
const page = context.pages()[0] || await context.newPage();

await check('without the token the page is refused', async () => {
  const response = await page.goto(base);
  assert(response.status() === 401, `status ${response.status()}`);
  assert((await page.content()).includes('token'), 'no reason given');
  const api = await page.request.get(base + 'api/state');
  assert(api.status() === 401, `api status ${api.status()}`);
  const cmd = await page.request.post(base + 'api/command/pause');
  assert(cmd.status() === 401, `command status ${cmd.status()}`);
  const wrong = await page.request.get(base + 'api/state', { headers: { Authorization: 'Bearer not-the-token-0123456789' } });
  assert(wrong.status() === 401, `wrong token status ${wrong.status()}`);
});

await check('with the token the page loads and polls the state', async () => {
  const response = await page.goto(`${base}?token=${token}`);
  assert(response.status() === 200, `status ${response.status()}`);
  await page.waitForFunction(() => document.querySelector('#rt-status').textContent.length > 0, null, { timeout: 30000 });
  const status = await page.locator('#rt-status').innerText();
  assert(!status.includes('token missing'), status);
  await page.waitForFunction(() => document.body.dataset.report === 'loaded', null, { timeout: 60000 });
});

await close();
process.exit(summary());
