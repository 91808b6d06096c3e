// Opens the page of a running `micelle serve` in headless Chromium (Debian's
// /usr/bin/chromium, driven by playwright-core), waits for the fluid to settle
// for a while, tilts the box, drops a body of fluid, pushes the sphere
// through the pool, and saves screenshots along the way.
//
//   node screenshot.mjs URL OUT_DIR
import { chromium } from 'playwright-core';

const [url, out] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM ?? '/usr/bin/chromium',
  args: ['--no-sandbox', '--disable-gpu', '--use-angle=swiftshader', '--enable-unsafe-swiftshader',
    '--disable-quic', '--no-first-run', '--disable-background-networking',
    '--disable-component-update', '--disable-sync'],
});
const page = await browser.newPage({ viewport: { width: 1280, height: 800 } });
page.on('console', (m) => console.log(`page: ${m.text()}`));
page.on('pageerror', (e) => { console.error(`page error: ${e.message}`); process.exitCode = 1; });
await page.goto(url);

// The frame number from the panel.
const frameAt = async () => Number((await page.locator('#stats tr:nth-child(2) td:last-child')
  .textContent({ timeout: 30000 })).split(' ')[0]);
const waitFrames = async (n) => {
  const f0 = await frameAt();
  const t0 = Date.now();
  while ((await frameAt()) < f0 + n) {
    if (Date.now() - t0 > 120000) throw new Error(`fewer than ${n} frames in 2 minutes`);
    await page.waitForTimeout(200);
  }
};
const panel = async () => (await page.locator('#stats').innerText()).replace(/\t/g, ': ');

await waitFrames(150);
await page.screenshot({ path: `${out}/serve_pool.png` });
console.log(`pool:\n${await panel()}`);

await page.locator('#tiltx').fill('30');
await page.locator('#tiltx').dispatchEvent('input');
await waitFrames(50);
await page.locator('#emit').click();
await waitFrames(25);
await page.screenshot({ path: `${out}/serve_tilt_drop.png` });
console.log(`tilted, fluid dropped:\n${await panel()}`);

await page.locator('#level').click();
await waitFrames(100);
// Push: tick the box, drag across the middle of the view.
await page.locator('#push').check();
await page.mouse.move(520, 640);
await page.mouse.down();
for (let k = 0; k <= 20; k++) {
  await page.mouse.move(520 + 9 * k, 640 - 2 * k);
  await page.waitForTimeout(150);
}
await page.screenshot({ path: `${out}/serve_push.png` });
console.log(`pushing:\n${await panel()}`);
await page.mouse.up();
await browser.close();
