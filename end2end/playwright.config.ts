// Playwright drives Debian's Chromium (/usr/bin/chromium); no browser is downloaded.
// Each test file starts its own scoopnet server on a free loopback port (see tests/server.ts).
import { defineConfig } from '@playwright/test';

export default defineConfig({
  testDir: './tests',
  outputDir: './test-results',
  // A guard against hangs, not a speed check: CI's machine ran the suite about twice as slowly
  // as the development one (7.4 against 3.4 min), and the longest test (twelve page loads with
  // full-page screenshots) took 36 s on the latter and ran out of a 60 s budget on the former.
  timeout: 150_000,
  expect: { timeout: 10_000 },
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
      ],
    },
  },
});
