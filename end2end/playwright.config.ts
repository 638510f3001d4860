// Playwright drives Debian's Chromium (/usr/bin/chromium); no browser is downloaded.
// Each test file starts its own scoopnet server on a free loopback port (see tests/server.ts).
import { defineConfig } from '@playwright/test';
import { within } from './tests/server';

export default defineConfig({
  testDir: './tests',
  outputDir: './test-results',
  // Guards against hangs, not speed checks, scaled by TIME_SCALE (3 under CI: its machine ran
  // the suite two to five times as slowly as the development one, and tests ran out of fixed
  // budgets there). The longest test takes about a minute here on one core.
  timeout: within(150_000),
  expect: { timeout: within(10_000) },
  // The whole suite, so that a hang cannot eat CI's time: about 3 min here, 7 on one of its two cores.
  globalTimeout: within(12 * 60_000),
  fullyParallel: false,
  workers: 1,
  retries: 0,
  reporter: process.env.CI ? [['list'], ['html', { open: 'never', outputFolder: 'playwright-report' }]] : 'list',
  use: {
    browserName: 'chromium',
    viewport: { width: 1280, height: 800 },
    screenshot: 'only-on-failure',
    trace: 'retain-on-failure',
    launchOptions: {
      executablePath: process.env.CHROMIUM ?? '/usr/bin/chromium',
      args: [
        '--headless',
        '--no-sandbox',
        '--disable-gpu',
        '--disable-quic',
        '--no-first-run',
        '--disable-background-networking',
        '--disable-component-update',
        '--disable-sync',
        // Containers often give /dev/shm 64 MB; Chromium then stalls or crashes its renderers
        // (full-page screenshots need more). Its shared memory goes to /tmp instead.
        '--disable-dev-shm-usage',
      ],
    },
  },
});
