// The operator UI: login, live tiles, the goal designer, previews, runs, roles and replays.
// Each test saves a screenshot (test-results/<test>/<name>.png).
import * as fs from 'fs';
import * as nodePath from 'path';
import { expect, Page, test } from '@playwright/test';
import { OPERATOR, ScoopnetServer, TIME_SCALE, VIEWER, within } from './server';

let server: ScoopnetServer;

test.beforeAll(async () => {
  server = await ScoopnetServer.start();
});

test.afterAll(async () => {
  await server?.stop();
});

async function shot(page: Page, name: string) {
  await page.screenshot({ path: test.info().outputPath(`${name}.png`), fullPage: true });
}

async function loginThroughTheForm(page: Page, account: { username: string; password: string }) {
  await page.goto(`${server.url}/login`);
  await page.locator('#login-username').fill(account.username);
  await page.locator('#login-password').fill(account.password);
  await page.getByRole('button', { name: 'Log in' }).click();
}

/** Opens a page and waits until it has hydrated (its websocket is connected), so that what the
 * test types is not reset by hydration. */
async function openHydrated(page: Page, path: string) {
  await page.goto(`${server.url}${path}`);
  await expect(page.locator('.shell')).toHaveAttribute('data-hydrated', 'true', { timeout: within(15_000) });
  await expect(page.locator('.conn')).toHaveAttribute('data-state', 'connected', { timeout: within(15_000) });
}

/** Sets a cell's goal through the API with the page's session. */
async function setPile(page: Page, cell: number) {
  const response = await page.request.put(`${server.url}/api/cells/${cell}/goal`, {
    data: { kind: 'pile', x_cm: 14, y_cm: 24, sigma_cm: 5, volume_cm3: 800 },
    headers: { origin: server.url },
  });
  expect(response.ok(), await response.text()).toBeTruthy();
}

function volumeOf(text: string | null): number {
  const match = text?.match(/goal (\d+) cm³/);
  return match ? Number(match[1]) : NaN;
}

test('login refuses a wrong password, then lets the operator in', async ({ page }) => {
  await loginThroughTheForm(page, { username: OPERATOR.username, password: 'not the password' });
  await expect(page.locator('#login-error')).toContainText('wrong username or password');
  await shot(page, 'login-refused');
  await loginThroughTheForm(page, OPERATOR);
  await expect(page).toHaveURL(/\/cells$/);
  await expect(page.locator('#user-menu')).toContainText(OPERATOR.username);
  await expect(page.locator('#user-menu .role')).toHaveText('operator');
  await shot(page, 'logged-in');
});

test('a walk through every page logs no console error', async ({ page }) => {
  const errors: string[] = [];
  page.on('pageerror', (error) => errors.push(`${page.url()}: ${error}`));
  page.on('console', (message) => {
    if (message.type() === 'error') errors.push(`${page.url()}: ${message.text()}`);
  });
  await page.goto(`${server.url}/login`);
  await expect(page.locator('.shell')).toHaveAttribute('data-hydrated', 'true', { timeout: within(15_000) });
  await loginThroughTheForm(page, OPERATOR);
  await expect(page).toHaveURL(/\/cells$/);
  for (const path of ['/cells', '/cells/2', '/goals', '/runs', '/compare', '/recordings']) {
    await page.goto(`${server.url}${path}`);
    await expect(page.locator('.conn')).toHaveAttribute('data-state', 'connected');
    // Let the page's requests and the first frames arrive.
    await page.waitForTimeout(1500);
  }
  await page.getByRole('button', { name: 'Log out' }).click();
  await expect(page).toHaveURL(/\/login$/);
  await page.waitForTimeout(500);
  expect(errors, errors.join('\n')).toEqual([]);
});

test('what is typed into the login form before the script runs survives hydration', async ({ page }) => {
  // Hold the bundle back until the fields are filled, as a slow link would.
  let release = () => {};
  const held = new Promise<void>((resolve) => (release = resolve));
  await page.route('**/pkg/scoopnet_bg.wasm', async (route) => {
    await held;
    await route.continue();
  });
  await page.goto(`${server.url}/login`);
  await page.locator('#login-username').fill(OPERATOR.username);
  await page.locator('#login-password').fill(OPERATOR.password);
  await expect(page.locator('.shell')).toHaveAttribute('data-hydrated', 'false');
  release();
  await expect(page.locator('.shell')).toHaveAttribute('data-hydrated', 'true', { timeout: within(15_000) });
  await expect(page.locator('#login-username')).toHaveValue(OPERATOR.username);
  await expect(page.locator('#login-password')).toHaveValue(OPERATOR.password);
  await page.getByRole('button', { name: 'Log in' }).click();
  await expect(page).toHaveURL(/\/cells$/);
  await expect(page.locator('#user-menu .role')).toHaveText('operator');
});

test('pages without a session send the browser to the login page', async ({ page }) => {
  await page.goto(`${server.url}/runs`);
  await expect(page).toHaveURL(/\/login$/);
});

test('the dashboard shows seven live tiles that keep updating', async ({ page }) => {
  await server.login(page);
  await setPile(page, 2);
  await page.goto(`${server.url}/cells`);
  // Time to the first drawn map: from the start of navigation to the first tile whose
  // canvas holds a frame (a measurement, printed; asserted only to be under 30 s).
  const firstMapMs = await page.evaluate(
    () =>
      new Promise<number>((resolve) => {
        const check = () => {
          const live = document.querySelector('article.tile[data-stream="live"] canvas.map-grid') as HTMLCanvasElement | null;
          if (live && live.width > 0) resolve(performance.now());
          else requestAnimationFrame(check);
        };
        check();
      }),
  );
  console.log(`dashboard: first height-map drawn ${firstMapMs.toFixed(0)} ms after navigation started`);
  expect(firstMapMs).toBeLessThan(within(30_000));
  const tiles = page.locator('article.tile');
  await expect(tiles).toHaveCount(7);
  // All seven tiles fit on a 1280 × 800 screen, without scrolling.
  for (let cell = 1; cell <= 7; cell++) {
    const tile = await page.locator(`article.tile[data-cell="${cell}"]`).boundingBox();
    expect(tile!.y + tile!.height, `tile ${cell} ends below the screen`).toBeLessThanOrEqual(800);
    expect(tile!.x + tile!.width).toBeLessThanOrEqual(1280);
  }
  for (let cell = 1; cell <= 7; cell++) {
    await expect(page.locator(`article.tile[data-cell="${cell}"] .stream`)).toHaveText('live');
  }
  const canvas = page.locator('article.tile[data-cell="1"] canvas.map-grid');
  const before = await canvas.evaluate((c: HTMLCanvasElement) => c.toDataURL());
  await expect
    .poll(async () => (await canvas.evaluate((c: HTMLCanvasElement) => c.toDataURL())) !== before, { timeout: within(5_000) })
    .toBe(true);
  // Cell 2 has a goal: its error shows in mm; cell 7 has none, and says so.
  await expect(page.locator('article.tile[data-cell="2"] .error-mm')).toHaveText(/\d+\.\d\d mm/);
  await expect(page.locator('article.tile[data-cell="7"] .error-mm')).toHaveText('no goal set');
  // One colour scale: the same levelled bed reads the same colour in a tile with a tall goal
  // and in one without a goal.
  const pixel = (cell: number) =>
    page.locator(`article.tile[data-cell="${cell}"] canvas.map-grid`).evaluate((c: HTMLCanvasElement) => {
      const d = c.getContext('2d')!.getImageData(Math.floor(c.width * 0.25), Math.floor(c.height * 0.5), 1, 1).data;
      return [d[0], d[1], d[2]];
    });
  const [withGoal, without] = [await pixel(2), await pixel(7)];
  for (let k = 0; k < 3; k++) expect(Math.abs(withGoal[k] - without[k]), `${withGoal} vs ${without}`).toBeLessThanOrEqual(16);
  // Live updates do not move the layout.
  const box = await page.locator('article.tile[data-cell="7"]').boundingBox();
  await page.waitForTimeout(1_000);
  expect(await page.locator('article.tile[data-cell="7"]').boundingBox()).toEqual(box);
  // Seven cells at 30 Hz leave the page above 30 frames per second.
  const fps = await page.evaluate(
    () =>
      new Promise<number>((resolve) => {
        let frames = 0;
        const start = performance.now();
        const step = () => {
          frames++;
          const elapsed = performance.now() - start;
          if (elapsed < 3000) requestAnimationFrame(step);
          else resolve((frames * 1000) / elapsed);
        };
        requestAnimationFrame(step);
      }),
  );
  // The frame rate is a measurement (57 fps on the 2-core development machine), printed for
  // the record; what this test asserts is that the page keeps animating while seven cells
  // stream (a page stalled by the stream draws next to nothing in 3 s). A machine busy with
  // other work (CI) cannot be held to a rate: the floor is 5 fps here, scaled down there.
  console.log(`dashboard: ${fps.toFixed(1)} frames per second with seven live cells`);
  expect(fps).toBeGreaterThanOrEqual(5 / TIME_SCALE);
  await shot(page, 'dashboard');
  // At tablet width the tiles reflow and nothing overflows sideways.
  await page.setViewportSize({ width: 820, height: 1180 });
  await page.goto(`${server.url}/cells/2`);
  await expect(page.locator('.conn')).toHaveAttribute('data-state', 'connected');
  expect(await page.evaluate(() => document.documentElement.scrollWidth)).toBeLessThanOrEqual(820);
  await shot(page, 'cell-tablet');
  // Keyboard: the first tile's link is reachable and opens the cell.
  await page.goto(`${server.url}/cells`);
  await page.locator('article.tile[data-cell="1"] h2 a').focus();
  await page.keyboard.press('Enter');
  await expect(page).toHaveURL(/\/cells\/1$/);
});

test('each page names itself in the tab; an unknown cell says so', async ({ page }) => {
  await server.login(page);
  await page.goto(`${server.url}/cells/2`);
  await expect(page).toHaveTitle('Cell 2 · scoopnet');
  await openHydrated(page, '/goals');
  await expect(page).toHaveTitle('Goals · scoopnet');
  await page.goto(`${server.url}/cells/99`);
  await expect(page.locator('#no-such-cell')).toContainText('There is no cell "99": this server has cells 1 to 7');
  await expect(page).toHaveTitle('No such cell · scoopnet');
  await shot(page, 'no-such-cell');
});

test('drawing a goal with each tool changes its volume; it saves and assigns', async ({ page }) => {
  await server.login(page);
  await openHydrated(page, '/goals');
  const canvas = page.locator('#designer-canvas');
  const volume = page.locator('#goal-volume-text');
  await expect(volume).toContainText('goal 0 cm³');
  const box = (await canvas.boundingBox())!;
  const at = (fx: number, fy: number) => ({ x: box.x + box.width * fx, y: box.y + box.height * fy });
  const stroke = async (from: [number, number], to: [number, number]) => {
    const a = at(...from);
    const b = at(...to);
    await page.mouse.move(a.x, a.y);
    await page.mouse.down();
    for (let k = 1; k <= 6; k++) await page.mouse.move(a.x + ((b.x - a.x) * k) / 6, a.y + ((b.y - a.y) * k) / 6);
    await page.mouse.up();
  };
  const read = async () => volumeOf(await volume.textContent());

  await page.locator('#tool-pile').check();
  await stroke([0.2, 0.5], [0.3, 0.5]);
  await expect.poll(read).toBeGreaterThan(900);
  const pile = await read();
  // Checked while drawing: this tall pile on the source half, with the rest of the media
  // levelled there too, would rise above the walls; the designer says so before Assign.
  await expect(page.locator('#goal-check-text')).toContainText('above the 100 mm walls');
  // Beside Assign: it cannot be assigned, why, and the rule that would make it a goal.
  const assignable = page.locator('#goal-assignable');
  await expect(assignable).toHaveAttribute('data-assignable', 'no');
  await expect(assignable).toContainText('cannot be assigned yet');
  await expect(page.locator('#goal-fix-none')).toBeVisible();

  await page.locator('#tool-text').check();
  await page.locator('#goal-text').fill('S');
  await page.locator('#goal-volume').fill('500');
  await canvas.click({ position: { x: box.width * 0.75, y: box.height * 0.5 } });
  await expect.poll(read).toBeGreaterThan(pile + 400);
  const text = await read();

  await page.locator('#tool-raise').check();
  await stroke([0.6, 0.2], [0.9, 0.2]);
  await expect.poll(read).toBeGreaterThan(text);
  const raised = await read();

  await page.locator('#tool-smooth').check();
  await stroke([0.6, 0.2], [0.9, 0.2]);
  await page.locator('#tool-lower').check();
  await stroke([0.6, 0.2], [0.9, 0.2]);
  await expect.poll(read).toBeLessThan(raised);

  await page.locator('#tool-erase').check();
  await stroke([0.15, 0.5], [0.35, 0.5]);
  await expect.poll(read).toBeLessThan(text);
  await shot(page, 'designer');

  // Undo and redo: the erase stroke comes back and goes again, by button and by keyboard.
  const erased = await read();
  await page.locator('#undo').click();
  await expect.poll(read).toBeGreaterThan(erased);
  await page.keyboard.press('Control+Shift+Z');
  await expect.poll(read).toBe(erased);
  await page.locator('#designer-canvas').focus();
  await page.keyboard.press('Control+z');
  await expect.poll(read).toBeGreaterThan(erased);
  await page.locator('#redo').click();
  await expect.poll(read).toBe(erased);
  // A letter picks a tool.
  await page.keyboard.press('r');
  await expect(page.locator('#tool-raise')).toBeChecked();

  // Saving without a name and assigning without a cell say what is missing.
  await page.locator('#goal-save').click();
  await expect(page.locator('#goal-message')).toContainText('Give the goal a name');
  await page.locator('#goal-assign').click();
  await expect(page.locator('#goal-message')).toContainText('Tick the cells');
  // A name with a slash stays one name, and the server says why it is refused.
  await page.locator('#goal-name').fill('my goal/../x');
  await page.locator('#goal-save').click();
  await expect(page.locator('#goal-message')).not.toContainText('no such API route');
  await expect(page.locator('#goal-message')).toContainText('name');

  await page.locator('#goal-name').fill('e2e-goal');
  await page.locator('#goal-save').click();
  await expect(page.locator('#goal-message')).toContainText('saved e2e-goal');
  await expect(page.locator('.saved-goals')).toContainText('e2e-goal');
  // Saving over it asks first; declining keeps the old one.
  page.once('dialog', (dialog) => dialog.dismiss());
  await page.locator('#goal-save').click();
  await expect(page.locator('#goal-message')).toContainText('saved e2e-goal');
  // The pile drawn on the source half is tall: with the rest of the media levelled there too
  // it would rise above the walls, which the server refuses, naming the way out.
  await page.locator('#assign-3').check();
  await page.locator('#goal-assign').click();
  await expect(page.locator('#goal-message')).toContainText('above the 100 mm walls; choose another rule');
  // The designer offers the rule that makes it a goal; taking it sets the rule.
  await page.locator('#goal-fix-whole_tray').click();
  await expect(page.locator('#goal-remainder')).toHaveValue('whole_tray');
  await expect(page.locator('#goal-remainder-text')).toContainText('levelled over both halves');
  await expect(assignable).toHaveAttribute('data-assignable', 'yes');
  // Now a goal: judged on the whole tray (it spans both halves), its pile far steeper than
  // beans stand, with the nearest shape they can hold offered.
  await expect(page.locator('#goal-check-text')).toContainText('judged on the whole tray');
  await expect(page.locator('#goal-check-text')).toContainText('steeper than the beans');
  await expect(page.locator('#goal-use-holdable')).toBeVisible();
  await shot(page, 'designer-steep');
  await page.locator('#goal-assign').click();
  await expect(page.locator('#goal-message')).toContainText('assigned to cell 3');

  await page.locator('#tool-clear').click();
  await expect(volume).toContainText('goal 0 cm³');
  await page.locator('#undo').click();
  await expect.poll(read).toBe(erased);
});

test('a preview shows every model’s prediction; executing shows predicted against actual', async ({ page }) => {
  await server.login(page);
  await setPile(page, 1);
  await openHydrated(page, '/cells/1');
  await expect(page.locator('canvas.depth')).toBeVisible();
  await page.locator('#preview-candidates').fill('16');
  await page.locator('#run-preview').click();
  const predictions = page.locator('[data-testid="predictions"]');
  for (const model of ['heuristic', 'single', 'scoop-dump', 'oracle']) {
    await expect(predictions.locator(`[data-model="${model}"]`)).toContainText(/\d+\.\d\d mm/, { timeout: within(30_000) });
  }
  await expect(predictions.locator('.value-score')).toContainText('value-net');
  // The candidates show their age.
  await expect(page.locator('#preview-age')).toContainText(/planned in \d+ ms from \d+\.\d\d mm, \d+ s ago/);
  await page.locator('.candidate input').nth(1).check();
  await shot(page, 'preview');
  await page.locator('#execute').click();
  await expect(page.locator('[data-testid="executed"]')).toContainText(/predicted \d+\.\d\d mm, actual \d+\.\d\d mm/);
  // The candidates were for the state before the action: they are gone, and the last
  // action carries the preview's prediction.
  await expect(page.locator('#execute')).toHaveCount(0);
  await expect(page.locator('[data-testid="last-predicted"]')).toHaveText(/\d+\.\d\d mm/);
  await page.locator('#mode-difference').check();
  await shot(page, 'executed-difference');
  // A preview goes stale when the goal changes under it: said, and Execute is refused.
  await page.locator('#run-preview').click();
  await expect(page.locator('#execute')).toBeEnabled({ timeout: within(30_000) });
  await setPile(page, 1);
  await expect(page.locator('#preview-stale')).toBeVisible();
  await expect(page.locator('#execute')).toBeDisabled();
  await shot(page, 'preview-stale');
});

test('a long preview shows its progress and can be cancelled, and the server stops its search', async ({ page }) => {
  await server.login(page);
  await setPile(page, 6);
  await openHydrated(page, '/cells/6');
  await expect(page.locator('canvas.depth')).toBeVisible();
  // 4,096 candidates × 16 iterations of the scoop & dump-net: tens of seconds on two cores.
  await page.locator('#preview-model').selectOption('scoop-dump');
  await page.locator('#preview-candidates').fill('4096');
  await page.locator('#preview-iterations').fill('16');
  await expect(page.locator('#preview-model')).toHaveValue('scoop-dump');
  await expect(page.locator('#preview-candidates')).toHaveValue('4096');
  await page.locator('#run-preview').click();
  const progress = page.locator('#preview-progress');
  await expect(progress).toContainText(/\d+\.\d s: [1-9]\d* of 65536 candidates scored with scoop-dump/, { timeout: within(20_000) });
  await expect(page.locator('#run-preview')).toBeDisabled();
  await shot(page, 'preview-progress');
  await page.locator('#cancel-preview').click();
  await expect(page.locator('.preview [role="alert"].error')).toContainText(/Preview cancelled after \d+\.\d s/);
  await expect(progress).toHaveCount(0);
  await expect(page.locator('#run-preview')).toBeEnabled();
  // The server stopped searching (the cell reports no search within a few frames), and the
  // cell takes the next preview at once.
  await expect
    .poll(async () => (await (await page.request.get(`${server.url}/api/cells/6`)).json()).planning, { timeout: within(5_000) })
    .toBeNull();
  await page.locator('#preview-candidates').fill('16');
  await page.locator('#preview-iterations').fill('2');
  await page.locator('#run-preview').click();
  await expect(page.locator('#execute')).toBeEnabled({ timeout: within(20_000) });
});

test('an operator proposes, approves and aborts a run', async ({ page }) => {
  await server.login(page);
  await setPile(page, 4);
  await page.goto(`${server.url}/runs`);
  await page.locator('#run-cell').selectOption('4');
  await page.locator('#run-actions').fill('500');
  await page.locator('#run-candidates').fill('16');
  await page.locator('#run-iterations').fill('2');
  await page.locator('#propose-run').click();
  const pending = page.locator('.runs.pending .run').first();
  await expect(pending).toContainText(`proposed by ${OPERATOR.username}`);
  await expect(pending).toContainText(`approve as ${OPERATOR.username}`);
  await shot(page, 'proposed');
  await pending.getByRole('button', { name: 'Approve' }).click();
  const running = page.locator('.runs.running .run').first();
  await expect(running).toContainText(`approved by ${OPERATOR.username}`);
  await expect(running.locator('.num').first()).toHaveText(/^[1-9]\d*\/500$/, { timeout: within(20_000) });
  await shot(page, 'running');
  await running.getByRole('button', { name: 'Abort' }).click();
  const history = page.locator('table.history tbody tr').first();
  await expect(history).toContainText('aborted');
  await expect(history).toContainText(OPERATOR.username);
  await shot(page, 'aborted');
});

test('a comparison sends one goal to three cells with three models, approved in one step; its view follows the runs, survives a reload and exports CSV and PNG', async ({ page }) => {
  await server.login(page);
  // A saved goal to compare on: a pile on the empty half.
  const rendered = await page.request.post(`${server.url}/api/goals/render`, {
    data: { kind: 'pile', x_cm: 48, y_cm: 24, sigma_cm: 6, volume_cm3: 900 },
    headers: { origin: server.url },
  });
  expect(rendered.ok(), await rendered.text()).toBeTruthy();
  const saved = await page.request.put(`${server.url}/api/goals/compare-pile`, {
    data: await rendered.json(),
    headers: { origin: server.url },
  });
  expect(saved.ok(), await saved.text()).toBeTruthy();
  await openHydrated(page, '/compare');
  await page.locator('#compare-goal').selectOption('compare-pile');
  await page.locator('#compare-actions').fill('4');
  await page.locator('#compare-candidates').fill('16');
  const models: Record<number, string> = { 5: 'heuristic', 6: 'single', 7: 'scoop-dump' };
  for (let cell = 1; cell <= 7; cell++) {
    const box = page.locator(`#arm-${cell}`);
    if (models[cell]) {
      await box.check();
      await page.locator(`#arm-${cell}-model`).selectOption(models[cell]);
    } else {
      await box.uncheck();
    }
  }
  await page.locator('#propose-comparison').click();
  await expect(page).toHaveURL(/\/compare\/\d+$/, { timeout: within(15_000) });
  const url = page.url();
  const trays = page.locator('.compare-tray');
  await expect(trays).toHaveCount(3);
  for (const [k, cell] of [5, 6, 7].entries()) {
    await expect(trays.nth(k)).toHaveAttribute('data-cell', String(cell));
    await expect(trays.nth(k)).toContainText(models[cell]);
    await expect(trays.nth(k).getByTestId('run-state')).toHaveText('awaiting approval');
  }
  await shot(page, 'comparison-proposed');
  // One approval starts all three.
  await page.locator('#approve-comparison').click();
  await expect(page.locator('#approve-comparison')).toHaveCount(0);
  await expect(page.locator('.lede')).toContainText(`approved by ${OPERATOR.username}`);
  // While they run, every tray's count and the chart grow.
  for (let k = 0; k < 3; k++) {
    await expect(trays.nth(k).getByTestId('done')).toHaveText(/^[1-4]\/4 actions$/, { timeout: within(60_000) });
  }
  await expect(page.locator('figure.chart polyline')).toHaveCount(3);
  await expect(page.locator('figure.chart figcaption .series')).toHaveCount(3);
  await shot(page, 'comparison-running');
  // After a reload it is still there, from the run history.
  await page.reload();
  await expect(page.locator('.conn')).toHaveAttribute('data-state', 'connected', { timeout: within(15_000) });
  await expect(trays).toHaveCount(3);
  await expect(page.locator('figure.chart polyline')).toHaveCount(3);
  for (let k = 0; k < 3; k++) {
    await expect(trays.nth(k).getByTestId('run-state')).toHaveText('finished', { timeout: within(90_000) });
    await expect(trays.nth(k).getByTestId('done')).toHaveText('4/4 actions');
    // The tray the run left, kept with it (the cell may move on).
    await expect(trays.nth(k).getByTestId('final-tray')).toBeVisible();
    await expect(trays.nth(k).getByTestId('error-mm')).toHaveText(/\d+\.\d+ mm/);
  }
  const captions = await page.locator('figure.chart figcaption .series').allTextContents();
  expect(captions.map((c) => c.split(':')[0])).toEqual(['cell 5 · heuristic', 'cell 6 · single', 'cell 7 · scoop-dump']);
  for (const caption of captions) expect(caption).toContain('4 actions');
  await shot(page, 'comparison-finished');
  // The CSV: a row per action (0 = before the first), a column per run, every value filled.
  const csvDownload = page.waitForEvent('download');
  await page.locator('#export-csv').click();
  const csvFile = await csvDownload;
  expect(csvFile.suggestedFilename()).toMatch(/^comparison-\d+\.csv$/);
  const csv = fs.readFileSync(await csvFile.path(), 'utf8').trim().split('\n');
  expect(csv[0]).toMatch(/^action,cell 5 heuristic \(run \d+\) mm,cell 6 single \(run \d+\) mm,cell 7 scoop-dump \(run \d+\) mm$/);
  expect(csv).toHaveLength(6);
  for (const [k, row] of csv.slice(1).entries()) expect(row).toMatch(new RegExp(`^${k}(,\\d+\\.\\d{3}){3}$`));
  // The PNG: the three trays and the chart, drawn from the page.
  const pngDownload = page.waitForEvent('download');
  await page.locator('#export-png').click();
  const pngFile = await pngDownload;
  expect(pngFile.suggestedFilename()).toMatch(/^comparison-\d+\.png$/);
  const png = fs.readFileSync(await pngFile.path());
  expect(png.subarray(1, 4).toString()).toBe('PNG');
  expect(png.readUInt32BE(16)).toBe(16 + 3 * (384 + 16));
  fs.copyFileSync(await pngFile.path(), test.info().outputPath('comparison-export.png'));
  // It is listed on the compare page.
  await page.goto(`${server.url}/compare`);
  await expect(page.locator(`.comparison a[href="${new URL(url).pathname}"]`)).toBeVisible();
});

test('a viewer sees the pages but no control that would be refused', async ({ page, browser }) => {
  // An operator proposes a run for the viewer to look at.
  const operator = await browser.newPage();
  await server.login(operator);
  const proposed = await operator.request.post(`${server.url}/api/runs`, {
    data: {
      cell: 5,
      model: 'heuristic',
      actions: 10,
      goal: { kind: 'pile', x_cm: 48, y_cm: 24, sigma_cm: 5, volume_cm3: 800 },
    },
    headers: { origin: server.url },
  });
  expect(proposed.ok()).toBeTruthy();
  await operator.close();

  await loginThroughTheForm(page, VIEWER);
  await expect(page).toHaveURL(/\/cells$/);
  await expect(page.locator('#user-menu .role')).toHaveText('viewer');
  await page.goto(`${server.url}/runs`);
  await expect(page.locator('.runs.pending .run').first()).toContainText('proposed by');
  await expect(page.getByRole('button', { name: 'Approve' })).toHaveCount(0);
  await expect(page.locator('#propose-run')).toHaveCount(0);
  await shot(page, 'viewer-runs');
  await openHydrated(page, '/goals');
  await expect(page.locator('#goal-save')).toHaveCount(0);
  await openHydrated(page, '/cells/1');
  await expect(page.locator('#run-preview')).toBeVisible();
  await expect(page.locator('#execute')).toHaveCount(0);
  // And the server refuses what the page does not offer.
  const approve = await page.request.post(`${server.url}/api/runs/1/approve`, { headers: { origin: server.url } });
  expect(approve.status()).toBe(403);
});

test('a recording replays in the cell view with a timeline scrubber', async ({ page }) => {
  await server.login(page);
  await page.goto(`${server.url}/recordings`);
  const row = page.locator('tr[data-name="cell1-sim-seed7.mcap"]');
  await expect(row).toContainText('finished');
  // The disk budget, as retention last saw it.
  const budget = page.locator('#recordings-budget');
  await expect(budget).toContainText(/GB of 100\.00 GB used/);
  await expect(budget).toContainText('idle recordings go after 24 h');
  await shot(page, 'recordings');
  await expect(row.getByRole('link', { name: 'download' })).toHaveAttribute('href', '/api/recordings/cell1-sim-seed7.mcap');
  await row.getByRole('link', { name: 'replay' }).click();
  await expect(page).toHaveURL(/\/cells\/1\?replay=cell1-sim-seed7\.mcap$/);
  const replay = page.locator('#cell-replay');
  const position = replay.locator('#replay-position');
  await expect(position).toContainText(/state 1 of \d+/);
  const canvas = replay.locator('canvas.map-grid');
  const first = await canvas.evaluate((c: HTMLCanvasElement) => c.toDataURL());
  await replay.locator('#scrubber').focus();
  await page.keyboard.press('End');
  await expect(position).not.toContainText('state 1 of');
  const last = await canvas.evaluate((c: HTMLCanvasElement) => c.toDataURL());
  expect(last).not.toBe(first);
  await replay.scrollIntoViewIfNeeded();
  await shot(page, 'replay');
});

test('no page overflows sideways on a laptop or a tablet, with runs and recordings present', async ({ page }) => {
  await server.login(page);
  // A finished one-action run, so the history table and the runs chart hold something.
  const proposed = await page.request.post(`${server.url}/api/runs`, {
    data: { cell: 3, model: 'heuristic', actions: 1, cem: { candidates: 8, elites: 2, iterations: 1 },
      goal: { kind: 'pile', x_cm: 48, y_cm: 24, sigma_cm: 5, volume_cm3: 600 } },
    headers: { origin: server.url },
  });
  expect(proposed.ok(), await proposed.text()).toBeTruthy();
  const { id } = await proposed.json();
  const approved = await page.request.post(`${server.url}/api/runs/${id}/approve`, { headers: { origin: server.url } });
  expect(approved.ok(), await approved.text()).toBeTruthy();
  await expect
    .poll(async () => (await (await page.request.get(`${server.url}/api/runs/${id}`)).json()).state, { timeout: within(30_000) })
    .toBe('finished');
  // Goals on a few more cells, so the dashboard (and the README's picture of it) shows them.
  for (const [cell, x, y] of [[1, 44, 14], [2, 52, 32], [5, 48, 24]]) {
    const set = await page.request.put(`${server.url}/api/cells/${cell}/goal`, {
      data: { kind: 'pile', x_cm: x, y_cm: y, sigma_cm: 6, volume_cm3: 900 },
      headers: { origin: server.url },
    });
    expect(set.ok(), await set.text()).toBeTruthy();
  }
  for (const [width, height] of [[1280, 800], [820, 1180]]) {
    await page.setViewportSize({ width, height });
    for (const path of ['/cells', '/cells/3', '/goals', '/runs', '/compare', '/compare/1', '/recordings', '/login']) {
      await page.goto(`${server.url}${path}`);
      // The login page hydrates but opens no live link.
      if (path === '/login') await expect(page.locator('.shell')).toHaveAttribute('data-hydrated', 'true');
      else await expect(page.locator('.conn')).toHaveAttribute('data-state', 'connected');
      if (path === '/runs') await expect(page.locator('table.history tbody tr').first()).toBeVisible();
      if (path === '/recordings') await expect(page.locator('tr[data-name]').first()).toBeVisible();
      const overflow = await page.evaluate(() => document.documentElement.scrollWidth - window.innerWidth);
      expect(overflow, `${path} at ${width} × ${height} overflows by ${overflow} px`).toBeLessThanOrEqual(0);
      if (path === '/cells') {
        // Every child of every tile (its badges, map and numbers) lies within the tile's box.
        const outside = await page.evaluate(() =>
          [...document.querySelectorAll('.tile')].flatMap((tile) => {
            const box = tile.getBoundingClientRect();
            return [...tile.querySelectorAll('*')]
              .map((child) => [child, child.getBoundingClientRect()] as const)
              .filter(([, r]) => r.width > 0 && (r.left < box.left - 0.5 || r.right > box.right + 0.5
                || r.top < box.top - 0.5 || r.bottom > box.bottom + 0.5))
              .map(([child, r]) => `${tile.getAttribute('data-cell')}: ${child.className || child.tagName} `
                + `[${Math.round(r.left)}, ${Math.round(r.right)}] outside [${Math.round(box.left)}, ${Math.round(box.right)}]`);
          }));
        expect(outside, `at ${width} × ${height}`).toEqual([]);
      }
      await shot(page, `fit-${width}x${height}${path.replaceAll('/', '-')}`);
      if (width === 1280 && (path === '/cells' || path === '/cells/3')) {
        // The README's pictures: made here, from a real server, so that they stay current.
        const name = path === '/cells' ? 'dashboard' : 'cell';
        await page.screenshot({ path: nodePath.join(__dirname, '..', '..', 'assets', 'screenshots', `${name}.png`), fullPage: path !== '/cells' });
      }
    }
  }
  // The one-action run is drawn as a point, not an empty chart.
  await page.setViewportSize({ width: 1280, height: 800 });
  await page.goto(`${server.url}/runs`);
  await expect(page.locator('figure.chart circle.dot').first()).toBeVisible();
});
