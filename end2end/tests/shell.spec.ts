// The app shell: server-side rendering, hydration, the heartbeat and reconnection.
import { expect, test } from '@playwright/test';
import { ScoopnetServer, within } from './server';

let server: ScoopnetServer;

test.beforeAll(async () => {
  server = await ScoopnetServer.start();
});

test.afterAll(async () => {
  await server?.stop();
});

test('the shell is rendered on the server, before any script runs', async ({ browser }) => {
  // With JavaScript off, only server-rendered HTML can show up.
  const context = await browser.newContext({ javaScriptEnabled: false });
  const page = await context.newPage();
  await server.login(page);
  await page.goto(`${server.url}/goals`);
  await expect(page.locator('header .brand')).toHaveText('scoopnet');
  for (const name of ['Cells', 'Goals', 'Runs', 'Recordings']) {
    await expect(page.getByRole('navigation').getByRole('link', { name })).toBeVisible();
  }
  await expect(page.getByRole('heading', { level: 1 })).toHaveText('Goals');
  await expect(page.locator('.conn')).toHaveAttribute('data-state', 'connecting');
  await page.screenshot({ path: test.info().outputPath('ssr-no-js.png') });
  await context.close();
});

test('the bundle is served gzipped, with revalidation', async ({ request }) => {
  for (const [file, type] of [
    ['scoopnet_bg.wasm', 'application/wasm'],
    ['scoopnet.js', 'javascript'],
    ['scoopnet.css', 'text/css'],
  ]) {
    const answer = await request.get(`${server.url}/pkg/${file}`, { headers: { 'accept-encoding': 'gzip' } });
    expect(answer.status(), file).toBe(200);
    expect(answer.headers()['content-encoding'], file).toBe('gzip');
    expect(answer.headers()['content-type'], file).toContain(type);
    expect(answer.headers()['cache-control'], file).toBe('no-cache');
    console.log(`${file}: ${answer.headers()['content-length']} bytes gzipped, ${(await answer.body()).length} raw`);
  }
});

test('the page hydrates: client-side interactions work', async ({ page }) => {
  const errors: string[] = [];
  page.on('pageerror', (error) => errors.push(String(error)));
  // The Content-Security-Policy must let the app's own scripts (and its wasm) run.
  page.on('console', (message) => {
    if (/Content Security Policy/i.test(message.text())) errors.push(message.text());
  });
  await server.login(page);
  await page.goto(`${server.url}/`);
  const shell = page.locator('.shell');
  await expect(shell).toHaveAttribute('data-theme', 'light');
  // Hydration is done once the websocket effect has run and connected.
  await expect(page.locator('.conn')).toHaveAttribute('data-state', 'connected');
  const toggle = page.locator('#theme-toggle');
  await toggle.click();
  await expect(shell).toHaveAttribute('data-theme', 'dark');
  await expect(toggle).toHaveAttribute('aria-pressed', 'true');
  // The choice persists: a new page load is dark from its first server-rendered byte.
  await page.reload();
  await expect(shell).toHaveAttribute('data-theme', 'dark');
  await expect(page.locator('.conn')).toHaveAttribute('data-state', 'connected');
  await expect(toggle).toHaveAttribute('aria-pressed', 'true');
  // Client-side navigation: the router swaps the page without a reload.
  await page.evaluate(() => ((window as unknown as { marker: number }).marker = 42));
  await page.getByRole('link', { name: 'Runs' }).click();
  await expect(page.getByRole('heading', { level: 1 })).toHaveText('Runs');
  await expect(page).toHaveURL(/\/runs$/);
  expect(await page.evaluate(() => (window as unknown as { marker?: number }).marker)).toBe(42);
  await page.screenshot({ path: test.info().outputPath('hydrated-dark.png') });
  expect(errors).toEqual([]);
});

test('heartbeats arrive over the websocket', async ({ page }) => {
  await server.login(page);
  await page.goto(`${server.url}/cells`);
  await expect(page.locator('.conn')).toHaveAttribute('data-state', 'connected');
  const beat = page.locator('#last-heartbeat');
  await expect(beat).toContainText('heartbeat #');
  const first = await beat.textContent();
  // A second beat with a higher sequence number arrives about a second later.
  await expect(beat).not.toHaveText(first ?? '', { timeout: within(5_000) });
  await expect(page.locator('.conn-uptime')).toContainText(/up \d+ s/);
});

test('the client reconnects by itself after the server restarts', async ({ page }) => {
  await server.login(page);
  await page.goto(`${server.url}/cells`);
  const indicator = page.locator('.conn');
  await expect(indicator).toHaveAttribute('data-state', 'connected');
  const before = await page.locator('#last-heartbeat').textContent();
  const bootBefore = before?.match(/server ([0-9a-f]{16})/)?.[1];
  expect(bootBefore).toBeTruthy();
  // A goal set now outlives the restart.
  const goal = await page.request.put(`${server.url}/api/cells/3/goal`, {
    data: { kind: 'pile', x_cm: 48, y_cm: 24, sigma_cm: 5, volume_cm3: 700 },
    headers: { origin: server.url },
  });
  expect(goal.ok(), await goal.text()).toBeTruthy();
  const tileError = page.locator('article.tile[data-cell="3"] .error-mm');
  await expect(tileError).toHaveText(/\d+\.\d\d mm/);

  await server.stop();
  await expect(indicator).toHaveAttribute('data-state', 'reconnecting');
  await expect(indicator).toContainText('reconnecting');
  // While disconnected the tiles are dimmed and no frozen uptime is shown.
  await expect(page.locator('article.tile[data-cell="1"]')).not.toHaveAttribute('data-stream', 'live');
  await expect(page.locator('.conn-uptime')).toHaveText('');
  await page.screenshot({ path: test.info().outputPath('reconnecting.png') });

  await server.spawn();
  await expect(indicator).toHaveAttribute('data-state', 'connected', { timeout: within(15_000) });
  // The heartbeats now come from the new server process, and the page says the server
  // restarted.
  await expect(page.locator('#last-heartbeat')).not.toContainText(bootBefore!, { timeout: within(5_000) });
  await expect(page.locator('#last-heartbeat')).toContainText(/server [0-9a-f]{16}/);
  await expect(page.locator('#server-restarted')).toContainText('The server restarted');
  await expect(tileError).toHaveText(/\d+\.\d\d mm/);
  const kept = await page.request.get(`${server.url}/api/cells/3`);
  expect((await kept.json()).goal_seq).toBeGreaterThan(0);
  await page.locator('#server-restarted button').click();
  await expect(page.locator('#server-restarted')).toHaveCount(0);
});
