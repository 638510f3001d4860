// Starts and stops a real `scoopnet serve` process on a free loopback port.
//
// The Makefile passes the binary and the built site in SCOOPNET_BIN and SCOOPNET_SITE_ROOT.
import { ChildProcess, spawn, spawnSync } from 'node:child_process';
import fs from 'node:fs';
import net from 'node:net';
import os from 'node:os';
import path from 'node:path';
import type { Page } from '@playwright/test';

/**
 * How much longer than on the development machine a wait may take: 1 there, 3 under CI, whose
 * machine has run this suite between two and five times as slowly (7.4 and 11.2 min against
 * 2.3 to 3.4). `E2E_TIME_SCALE` overrides it. Every wait in the tests goes through `within`;
 * none of them is a speed check (those are the benches').
 */
export const TIME_SCALE = Number(process.env.E2E_TIME_SCALE ?? (process.env.CI ? 3 : 1));

/** A wait of `ms` milliseconds on the development machine, scaled for this one. */
export function within(ms: number): number {
  return Math.round(ms * TIME_SCALE);
}

/** The accounts every test server has. */
export const OPERATOR = { username: 'e2e-operator', password: 'operator password 1' };
export const VIEWER = { username: 'e2e-viewer', password: 'viewer password 1' };

export async function freePort(): Promise<number> {
  return new Promise((resolve, reject) => {
    const probe = net.createServer();
    probe.once('error', reject);
    probe.listen(0, '127.0.0.1', () => {
      const address = probe.address();
      if (address === null || typeof address === 'string') {
        reject(new Error('no port'));
        return;
      }
      probe.close(() => resolve(address.port));
    });
  });
}

export class ScoopnetServer {
  private child: ChildProcess | null = null;
  private log = '';
  /** Scratch folder: users file, config, recordings, run history, sessions. */
  readonly dir = fs.mkdtempSync(path.join(os.tmpdir(), 'scoopnet-e2e-'));

  constructor(readonly port: number) {}

  /** Logs the page's browser context in (the cookie then rides on every request and /ws). */
  async login(page: Page, account = OPERATOR): Promise<void> {
    const response = await page.request.post(`${this.url}/api/login`, {
      data: account,
      headers: { origin: this.url },
    });
    if (!response.ok()) throw new Error(`login as ${account.username}: ${response.status()} ${await response.text()}`);
  }

  private prepare(bin: string): string {
    const users = path.join(this.dir, 'users.toml');
    // Accounts are made once: a restart keeps them (a new password would end their sessions).
    for (const [account, role] of fs.existsSync(users) ? [] : [[OPERATOR, 'operator'], [VIEWER, 'viewer']] as const) {
      const added = spawnSync(bin, ['users', 'add', account.username, '--role', role, '--replace', '--file', users], {
        input: `${account.password}\n`,
      });
      if (added.status !== 0) throw new Error(`users add: ${added.stderr}`);
    }
    // A finished recording to replay, beside what the cells record.
    const recordings = path.join(this.dir, 'data', 'recordings');
    fs.mkdirSync(recordings, { recursive: true });
    fs.copyFileSync(path.join(__dirname, '..', '..', 'tests', 'fixtures', 'cell1-sim-seed7.mcap'), path.join(recordings, 'cell1-sim-seed7.mcap'));
    const config = path.join(this.dir, 'serve.toml');
    fs.writeFileSync(
      config,
      `[server]\nusers_file = ${JSON.stringify(users)}\ndata_dir = ${JSON.stringify(path.join(this.dir, 'data'))}\n`,
    );
    return config;
  }

  get url(): string {
    return `http://127.0.0.1:${this.port}`;
  }

  static async start(): Promise<ScoopnetServer> {
    const server = new ScoopnetServer(await freePort());
    await server.spawn();
    return server;
  }

  async spawn(): Promise<void> {
    const bin = process.env.SCOOPNET_BIN;
    const siteRoot = process.env.SCOOPNET_SITE_ROOT;
    if (!bin || !siteRoot) {
      throw new Error('SCOOPNET_BIN and SCOOPNET_SITE_ROOT must be set (run the tests with `make test`)');
    }
    const config = this.prepare(bin);
    const child = spawn(bin, ['serve', '--config', config, '--addr', `127.0.0.1:${this.port}`, '--site-root', siteRoot], {
      stdio: ['ignore', 'pipe', 'pipe'],
      env: { ...process.env, RUST_LOG: 'info' },
    });
    child.stdout?.on('data', (chunk) => (this.log += chunk));
    child.stderr?.on('data', (chunk) => (this.log += chunk));
    this.child = child;
    await this.waitUntilHealthy();
  }

  private async waitUntilHealthy(): Promise<void> {
    const deadline = Date.now() + within(20_000);
    while (Date.now() < deadline) {
      if (this.child?.exitCode !== null) {
        throw new Error(`scoopnet exited early:\n${this.log}`);
      }
      try {
        const response = await fetch(`${this.url}/healthz`);
        if (response.ok) return;
      } catch {
        // not listening yet
      }
      await new Promise((resolve) => setTimeout(resolve, 100));
    }
    throw new Error(`scoopnet did not become healthy in ${within(20_000) / 1000} s:\n${this.log}`);
  }

  /** Sends SIGTERM and waits for a clean exit (SIGKILL after 10 s). */
  async stop(): Promise<void> {
    const child = this.child;
    this.child = null;
    if (!child || child.exitCode !== null) return;
    const exited = new Promise<void>((resolve) => child.once('exit', () => resolve()));
    child.kill('SIGTERM');
    const timer = setTimeout(() => child.kill('SIGKILL'), 10_000);
    await exited;
    clearTimeout(timer);
  }

  async restart(): Promise<void> {
    await this.stop();
    await this.spawn();
  }

  output(): string {
    return this.log;
  }
}
