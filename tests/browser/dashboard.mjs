// Browser end-to-end test of the dashboard against a running `dacoop serve --sim`.
//
//   node tests/browser/dashboard.mjs http://127.0.0.1:PORT SCREENSHOT_DIR
//
// Prints "dashboard e2e: ok" and exits 0 when every check passes; otherwise prints what
// failed and exits 1. Synchronises only by polling for conditions, never by fixed sleeps.
// It emergency-stops, which a (simulated) Crazyflie keeps latched until it is restarted,
// then releases the server's latch and starts another mission, then hands a PX4 to its
// safety pilot: run it against a freshly started `dacoop serve --sim`.
import fs from 'node:fs';
import path from 'node:path';
import { chromium } from 'playwright-core';

const CHROMIUM = '/usr/bin/chromium';
const LAPTOP = { width: 1366, height: 768 };
const TABLET = { width: 768, height: 1024 };
const TERMINAL = ['captured', 'timeout', 'collision', 'aborted', 'landing', 'landed', 'emergency_stopped'];

const [base0, shotDir] = process.argv.slice(2);
if (!base0 || !shotDir) {
  console.error('usage: node tests/browser/dashboard.mjs http://127.0.0.1:PORT SCREENSHOT_DIR');
  process.exit(2);
}
const ORIGIN = new URL(base0).origin;
// a token (for a server bound to a non-loopback address) goes in the page URL, as a user would
const TOKEN = new URL(base0).searchParams.get('token') || process.env.DACOOP_TOKEN || null;
const PAGE_URL = ORIGIN + '/' + (TOKEN ? '?token=' + encodeURIComponent(TOKEN) : '');
fs.mkdirSync(shotDir, { recursive: true });

class CheckFailed extends Error {}
const fail = (msg) => { throw new CheckFailed(msg); };
const log = (msg) => console.log(`  - ${msg}`);
const sleepTick = (ms) => new Promise((r) => setTimeout(r, ms)); // polling interval only

// Polls fn until it returns {ok: true, value}; fails with desc and the last detail after timeoutMs.
async function poll(desc, fn, timeoutMs, intervalMs = 200) {
  const t0 = Date.now();
  let last = '';
  for (;;) {
    let r;
    try {
      r = await fn();
    } catch (e) {
      if (e instanceof CheckFailed) throw e;
      r = { ok: false, detail: e.message };
    }
    if (r && r.ok) return r.value;
    if (r && r.detail != null) last = String(r.detail);
    if (Date.now() - t0 > timeoutMs) fail(`${desc}: not within ${(timeoutMs / 1000).toFixed(0)} s${last ? ` (last seen: ${last})` : ''}`);
    await sleepTick(intervalMs);
  }
}

async function postJson(p, body) {
  let res;
  try {
    res = await fetch(ORIGIN + p, { method: 'POST', headers: { 'Content-Type': 'application/json', Accept: 'application/json' }, body: JSON.stringify(body) });
  } catch (e) {
    fail(`POST ${p}: ${e.message}`);
  }
  const text = await res.text();
  if (res.status !== 200 && res.status !== 202) fail(`POST ${p}: HTTP ${res.status}: ${text.slice(0, 300)}`);
  return JSON.parse(text);
}

async function getJson(p) {
  let res;
  try {
    res = await fetch(ORIGIN + p, { headers: { Accept: 'application/json' } });
  } catch (e) {
    fail(`GET ${p}: ${e.message} (is \`dacoop serve --sim\` running at ${ORIGIN}?)`);
  }
  const text = await res.text();
  if (res.status !== 200) fail(`GET ${p}: HTTP ${res.status}: ${text.slice(0, 300)}`);
  try {
    return JSON.parse(text);
  } catch (e) {
    return fail(`GET ${p}: not JSON: ${text.slice(0, 200)}`);
  }
}

const pageErrors = [];
let page;

async function uiErrors() {
  try {
    return (await page.locator('[data-testid="errors"] [data-testid="error"] .error-msg').allTextContents()).join(' | ');
  } catch (e) {
    return '';
  }
}

async function shot(name) {
  const file = path.join(shotDir, name);
  await page.screenshot({ path: file });
  log(`screenshot ${file}`);
}

async function phaseText() {
  return (await page.getByTestId('mission-phase').textContent() || '').trim();
}

async function markerPositions(names) {
  return page.evaluate((names) => {
    const svg = document.querySelector('[data-testid="arena"]');
    const out = { t: Number(svg.dataset.t), pos: {} };
    for (const n of names) {
      const g = svg.querySelector(`g.drone[data-drone="${CSS.escape(n)}"]`);
      out.pos[n] = g && g.dataset.x !== undefined ? [Number(g.dataset.x), Number(g.dataset.y)] : null;
    }
    return out;
  }, names);
}

async function main() {
  if (!fs.existsSync(CHROMIUM)) fail(`${CHROMIUM} does not exist (apt-get install chromium)`);
  const health = await getJson('/api/v1/health');
  if (health.status !== 'ok') fail(`GET /api/v1/health: status ${JSON.stringify(health.status)}, expected "ok"`);
  const arena = await getJson('/api/v1/arena');
  const fleet0 = await getJson('/api/v1/fleet');
  const drones = fleet0.drones || [];
  if (!drones.length) fail('GET /api/v1/fleet lists no drone');
  const pursuers = drones.filter((d) => d.role === 'pursuer').map((d) => d.name);
  if (pursuers.length < 2) fail(`the fleet has ${pursuers.length} pursuer(s); the test needs at least 2`);
  const running = ((await getJson('/api/v1/missions')).missions || []).filter((m) => !['created', ...TERMINAL].includes(m.phase));
  if (running.length) fail(`a mission is already running (${running[0].id}, ${running[0].phase}); start the test on an idle server`);

  const browser = await chromium.launch({
    executablePath: CHROMIUM,
    args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
      '--disable-background-networking', '--disable-component-update', '--disable-sync'],
  });
  try {
    const context = await browser.newContext({ viewport: LAPTOP });
    page = await context.newPage();
    page.on('pageerror', (e) => pageErrors.push(e.message));
    page.setDefaultTimeout(15000);

    // ---------------------------------------------------------------- 1. dashboard
    console.log('1. dashboard');
    await page.goto(PAGE_URL, { waitUntil: 'domcontentloaded' });
    const nObs = (arena.obstacles || []).length;
    await poll(`arena SVG shows the ${nObs} obstacles of GET /api/v1/arena`, async () => {
      const n = await page.locator('[data-testid="arena"] .obstacle').count();
      return { ok: n === nObs, detail: `${n} obstacle(s) drawn` };
    }, 10000);
    const kinds = await page.locator('[data-testid="arena"] .obstacle').evaluateAll((ns) => ns.map((n) => n.dataset.kind));
    const want = (arena.obstacles || []).map((o) => o.kind);
    if (JSON.stringify(kinds) !== JSON.stringify(want)) fail(`obstacle kinds drawn ${JSON.stringify(kinds)}, arena has ${JSON.stringify(want)}`);
    log(`arena '${arena.name}': ${nObs} obstacles drawn`);
    for (const d of drones) {
      const row = page.locator(`[data-testid="fleet-table"] tbody tr[data-drone="${d.name}"]`);
      try {
        await row.waitFor({ state: 'visible', timeout: 10000 });
      } catch (e) {
        fail(`fleet table has no row for drone '${d.name}' of GET /api/v1/fleet (UI errors: ${await uiErrors() || 'none'})`);
      }
      const role = (await row.locator('td[data-col="role"]').textContent()).trim();
      if (role !== d.role) fail(`fleet table row '${d.name}': role '${role}', API says '${d.role}'`);
    }
    log(`fleet table: ${drones.map((d) => d.name).join(', ')}`);
    await poll('live stream connected', async () => {
      const s = await page.getByTestId('live-state').getAttribute('data-state');
      return { ok: s === 'open', detail: await page.getByTestId('live-state').textContent() };
    }, 10000);
    // The pre-flight checks, under the Fleet table: all clear on an idle simulated fleet,
    // as GET /api/v1/preflight says.
    await poll('the pre-flight line says all clear, as the API', async () => {
      const ok = await page.getByTestId('preflight').getAttribute('data-ok');
      const api = await getJson('/api/v1/preflight');
      return { ok: ok === 'true' && api.ok === true, detail: `shown ${ok}: ${await page.getByTestId('preflight-text').textContent()}; API ${api.ok}` };
    }, 15000, 200);
    if (!(await page.getByTestId('estop').isVisible())) fail('emergency-stop button is not visible');
    if (await page.getByTestId('estop-release').isVisible()) fail("'Release emergency stop' is shown though nothing is latched");
    await shot('01-dashboard.png');

    // ---------------------------------------------------------------- 2. a campaign
    // (before the emergency stop: a Crazyflie flies again only once restarted after one)
    console.log('2. campaign');
    const cform = page.getByTestId('campaign-form');
    await cform.getByTestId('campaign-trials').fill('2');
    await cform.getByTestId('campaign-seed').fill('20');
    await page.getByTestId('campaign-start').click();
    const camp = await poll('the campaign shows as flying, both trials predicted', async () => {
      const status = await page.getByTestId('campaign-status').getAttribute('data-status');
      const rows = await page.locator('[data-testid="campaign-trials-table"] tbody tr').count();
      const ideal = await page.locator('[data-testid="campaign-trials-table"] tbody tr td[data-col="ideal"]').allTextContents();
      const list = (await getJson('/api/v1/campaigns')).campaigns || [];
      return { ok: status === 'flying' && rows === 2 && ideal.every((t) => /^(captured|timeout|collision)/.test(t)) && list.length === 1,
        value: list[0], detail: `status ${status}, ${rows} rows, ideal ${ideal.join('/')}` };
    }, 20000, 200);
    log(`campaign ${camp.id} flying`);
    // Its trial is in the Missions list as it flies, with the campaign's name.
    const trial0 = `${camp.id}-trial-000`;
    await poll('the flying trial is listed among the missions with its campaign', async () => {
      const tag = page.locator(`[data-testid="missions-table"] tr[data-mission="${trial0}"] [data-testid="mission-campaign"]`);
      const text = (await tag.count()) ? await tag.textContent() : '';
      return { ok: text.includes(camp.id), detail: text || 'no row' };
    }, 20000, 200);
    log(`trial ${trial0} listed with its campaign`);
    // The predictions shown are the report's.
    const rep = await getJson(`/api/v1/campaigns/${encodeURIComponent(camp.id)}`);
    const shownLagged = await page.locator('[data-testid="campaign-trials-table"] tbody tr td[data-col="lagged"]').allTextContents();
    rep.trials.forEach((t, k) => {
      if (!shownLagged[k].startsWith(t.predicted.lagged.outcome)) fail(`trial ${k}: lagged shown '${shownLagged[k]}', report ${t.predicted.lagged.outcome}`);
    });
    // While positioning, the arena marks every drone's start.
    const starts = await poll('start markers drawn while positioning', async () => {
      const n = await page.locator('#g-starts [data-start]').count();
      const f = await getJson('/api/v1/fleet');
      return { ok: n === f.drones.length, value: n, detail: `${n} markers` };
    }, 90000, 100);
    log(`${starts} start markers shown while positioning`);
    await shot('07-campaign.png');
    await page.getByTestId('campaign-abort').click();
    await poll('the campaign ends aborted on the ground, shown as such', async () => {
      const r = await getJson(`/api/v1/campaigns/${encodeURIComponent(camp.id)}`);
      const status = await page.getByTestId('campaign-status').getAttribute('data-status');
      const flown = await page.locator('[data-testid="campaign-trials-table"] tbody tr[data-trial="0"] td[data-col="flown"]').textContent();
      return { ok: r.status === 'aborted' && r.landing === 'landed' && status === 'aborted' && flown === 'aborted',
        detail: `report ${r.status}/${r.landing} (${JSON.stringify(r.ended_by)}), shown ${status}, trial 0 ${flown}` };
    }, 90000, 200);
    if ((await page.locator('#g-starts [data-start]').count()) !== 0) fail('start markers still drawn after positioning');
    log('campaign aborted: the fleet landed, the panel says so');

    // ---------------------------------------------------------------- 3. mission
    console.log('3. mission');
    const before = new Set(((await getJson('/api/v1/missions')).missions || []).map((m) => m.id));
    await page.getByTestId('mission-max-duration').fill('60');
    // The server's default policy (the project's own) has attention; DACOOP_TEST_POLICY
    // names another model to fly.
    const policy = process.env.DACOOP_TEST_POLICY;
    if (policy) await page.getByTestId('mission-policy').fill(policy);
    await page.getByTestId('mission-start').click();
    const mission = await poll('the new mission appears in GET /api/v1/missions', async () => {
      const ms = (await getJson('/api/v1/missions')).missions || [];
      const m = ms.find((x) => !before.has(x.id));
      const errs = await uiErrors();
      if (!m && errs) fail(`starting the mission failed in the UI: ${errs}`);
      return { ok: !!m, value: m };
    }, 10000);
    if (!mission.params || mission.params.max_duration_s !== 60) fail(`mission ${mission.id}: params.max_duration_s is ${JSON.stringify(mission.params && mission.params.max_duration_s)}, the form said 60`);
    log(`mission ${mission.id} created with max_duration_s 60`);
    await poll("mission phase shows 'pursuing'", async () => {
      const p = await phaseText();
      if (TERMINAL.includes(p)) {
        const ds = (await getJson('/api/v1/fleet')).drones || [];
        fail(`mission phase became '${p}' before 'pursuing' (UI errors: ${await uiErrors() || 'none'}; fleet: ${ds.map((d) => `${d.name} mode ${d.mode} armed ${d.armed}`).join(', ')})`);
      }
      return { ok: p === 'pursuing', detail: p };
    }, 90000, 100);
    log('phase: pursuing');

    // pursuers move between two frames a second apart
    const a = await poll('arena shows pursuer markers with positions', async () => {
      const m = await markerPositions(pursuers);
      const missing = pursuers.filter((n) => !m.pos[n]);
      return { ok: !missing.length && Number.isFinite(m.t), value: m, detail: `missing ${missing.join(', ')}` };
    }, 10000, 100);
    const b = await poll('a live frame one second later', async () => {
      const m = await markerPositions(pursuers);
      return { ok: m.t >= a.t + 1.0, value: m, detail: `t ${a.t} → ${m.t}` };
    }, 10000, 50);
    const still = pursuers.filter((n) => !b.pos[n] || Math.hypot(b.pos[n][0] - a.pos[n][0], b.pos[n][1] - a.pos[n][1]) < 0.01);
    if (still.length) fail(`pursuers did not move between t=${a.t} s and t=${b.t} s: ${still.map((n) => `${n} ${JSON.stringify(a.pos[n])} → ${JSON.stringify(b.pos[n])}`).join('; ')}`);
    log(`pursuers moved in ${(b.t - a.t).toFixed(2)} s: ${pursuers.map((n) => `${n} ${Math.hypot(b.pos[n][0] - a.pos[n][0], b.pos[n][1] - a.pos[n][1]).toFixed(3)} m`).join(', ')}`);

    // attention arrows: at least one per pursuer, each to a teammate
    await poll('at least one .attention-arrow per pursuer', async () => {
      const arrows = await page.locator('[data-testid="arena"] .attention-arrow').evaluateAll((ns) => ns.map((n) => [n.dataset.from, n.dataset.to]));
      const lacking = pursuers.filter((p) => !arrows.some(([f]) => f === p));
      const wrong = arrows.filter(([f, t]) => !pursuers.includes(f) || !pursuers.includes(t) || f === t);
      if (wrong.length) fail(`attention arrows not between two different pursuers: ${JSON.stringify(wrong)}`);
      return { ok: !lacking.length, detail: `no arrow from ${lacking.join(', ')}; ${arrows.length} arrow(s)` };
    }, 10000, 100);
    if (policy) {
      await poll('attention arrows carry non-zero scores from the policy', async () => {
        const scores = await page.locator('[data-testid="arena"] .attention-arrow').evaluateAll((ns) => ns.map((n) => Number(n.dataset.score)));
        return { ok: scores.length > 0 && scores.some((x) => x > 0.01), detail: JSON.stringify(scores) };
      }, 10000, 100);
    }
    const counts = await page.evaluate(() => ['attention-arrow', 'force-apfa', 'force-plain', 'heading-arrow']
      .map((c) => `${c} ${document.querySelectorAll('[data-testid="arena"] .' + c).length}`).join(', '));
    log(`arrows drawn: ${counts}`);
    // the attention layer toggle hides and shows the arrows
    await page.getByTestId('layer-attention').uncheck();
    await poll('attention layer hidden by its toggle', async () => ({ ok: !(await page.locator('[data-testid="arena"] .attention-arrow').first().isVisible()) }), 5000, 100);
    await page.getByTestId('layer-attention').check();
    await poll('attention layer shown again by its toggle', async () => ({ ok: await page.locator('[data-testid="arena"] .attention-arrow').first().isVisible() }), 5000, 100);
    // Every drone's name is drawn inside the arena's drawing, wherever the drone is.
    const outside = await page.evaluate(() => {
      const svg = document.querySelector('svg[data-testid="arena"]') || document.querySelector('svg');
      const box = svg.getBoundingClientRect();
      return [...svg.querySelectorAll('g.drone text.label')].map((t) => [t.textContent, t.getBoundingClientRect()])
        .filter(([, r]) => r.left < box.left - 0.5 || r.right > box.right + 0.5 || r.top < box.top - 0.5 || r.bottom > box.bottom + 0.5)
        .map(([n, r]) => `${n} at ${Math.round(r.left)}..${Math.round(r.right)} (drawing ${Math.round(box.left)}..${Math.round(box.right)})`);
    });
    if (outside.length) fail(`drone names outside the arena drawing: ${outside.join(', ')}`);
    await shot('02-pursuit.png');

    await page.setViewportSize(TABLET);
    await poll('tablet layout: arena fits the width', async () => {
      const box = await page.getByTestId('arena').boundingBox();
      return { ok: box && box.width <= TABLET.width && box.width > TABLET.width * 0.6, detail: JSON.stringify(box) };
    }, 5000, 100);
    const ebox = await page.getByTestId('estop').boundingBox();
    if (!ebox || ebox.x < 0 || ebox.y < 0 || ebox.x + ebox.width > TABLET.width || ebox.y + ebox.height > TABLET.height) fail(`tablet layout: the emergency stop is not fully in view: ${JSON.stringify(ebox)}`);
    const sw = await page.evaluate(() => document.documentElement.scrollWidth);
    if (sw > TABLET.width + 1) fail(`tablet layout: the page scrolls sideways (scrollWidth ${sw} px)`);
    await shot('03-tablet.png');
    await page.setViewportSize(LAPTOP);

    // ---------------------------------------------------------------- 4. emergency stop
    console.log('4. emergency stop');
    const tStop = Date.now();
    await page.getByTestId('estop').click();
    await poll('emergency-stop result shown', async () => {
      const cls = await page.getByTestId('estop-result').getAttribute('class');
      const text = await page.getByTestId('estop-result').textContent();
      if (/\bbad\b/.test(cls || '')) fail(`emergency stop failed in the UI: ${text}`);
      return { ok: /\bok\b/.test(cls || ''), detail: text };
    }, 5000, 50);
    log(`UI: ${(await page.getByTestId('estop-result').textContent()).trim()}`);
    await poll("mission phase shows 'emergency_stopped'", async () => {
      const p = await phaseText();
      return { ok: p === 'emergency_stopped', detail: p };
    }, 10000, 100);
    const down = await poll('every drone disarmed (armed false, or null for a tracked evader) and below z 0.05 m', async () => {
      const ds = (await getJson('/api/v1/fleet')).drones || [];
      const bad = ds.filter((d) => {
        const armedOk = d.armed === false || (d.armed === null && d.role === 'evader-tracked');
        const zOk = Array.isArray(d.position) && d.position[2] < 0.05;
        return !armedOk || !zOk;
      });
      return { ok: !bad.length, value: ds, detail: bad.map((d) => `${d.name} armed ${d.armed} position ${JSON.stringify(d.position)}`).join('; ') };
    }, Math.max(500, 5000 - (Date.now() - tStop)), 100);
    log(`within ${((Date.now() - tStop) / 1000).toFixed(1)} s: ${down.map((d) => `${d.name} armed ${d.armed} z ${d.position[2].toFixed(3)}`).join(', ')}`);
    await poll('fleet table shows every drone disarmed', async () => {
      const armed = await page.locator('[data-testid="fleet-table"] tbody td[data-col="armed"]').allTextContents();
      return { ok: armed.length === drones.length && armed.every((a) => a.trim() !== 'ARMED'), detail: armed.join(', ') };
    }, 5000, 100);
    // an API error is shown to the user: aborting a mission that is not running is a 409
    await page.getByTestId('mission-abort').click();
    await poll('the 409 of aborting a stopped mission is shown in the errors panel', async () => {
      const errs = await uiErrors();
      return { ok: /409 conflict/.test(errs), detail: errs || 'no error shown' };
    }, 5000, 100);
    log(`API error shown: ${(await uiErrors()).split(' | ').find((e) => /409/.test(e))}`);
    const after = await getJson(`/api/v1/missions/${encodeURIComponent(mission.id)}`);
    if (after.phase !== 'emergency_stopped') fail(`GET /api/v1/missions/${mission.id}: phase '${after.phase}', expected 'emergency_stopped'`);
    await shot('04-estopped.png');

    // ---------------------------------------------------------------- 5. replay
    console.log('5. replay');
    const recs = await poll('a recording in GET /api/v1/recordings', async () => {
      const r = ((await getJson('/api/v1/recordings')).recordings || []).slice();
      return { ok: r.length > 0, value: r };
    }, 10000);
    recs.sort((x, y) => (y.modified_unix_s || 0) - (x.modified_unix_s || 0));
    const rec = recs[0];
    if (after.recording && rec.id !== after.recording) log(`note: newest recording ${rec.id}, the mission's is ${after.recording}`);
    log(`newest recording ${rec.id} (${rec.bytes} bytes)`);
    await page.getByTestId('recordings-refresh').click();
    const replayBtn = page.getByTestId(`replay-${rec.id}`);
    try {
      await replayBtn.waitFor({ state: 'visible', timeout: 10000 });
    } catch (e) {
      fail(`no Replay button [data-testid="replay-${rec.id}"] in the recordings list`);
    }
    // Its MCAP copy, offered beside the lines: the link fetches an MCAP file.
    const mcapLink = page.getByTestId(`mcap-${rec.id}`);
    if (!(await mcapLink.count())) fail(`no MCAP link [data-testid="mcap-${rec.id}"] for a recording with mcap_bytes ${rec.mcap_bytes}`);
    const magic = await page.evaluate(async (href) => {
      const b = new Uint8Array(await (await fetch(href)).arrayBuffer());
      return Array.from(b.slice(0, 8));
    }, await mcapLink.getAttribute('href'));
    if (magic.join(',') !== '137,77,67,65,80,48,13,10') fail(`the MCAP link gave bytes ${magic} (not the MCAP magic)`);
    log(`MCAP link: ${rec.mcap_bytes} bytes, magic ok`);
    await replayBtn.click();
    await poll('replay mode on the arena', async () => {
      const mode = await page.getByTestId('arena').getAttribute('data-mode');
      const errs = await uiErrors();
      if (mode !== 'replay' && /recording|replay/.test(errs)) fail(`replay failed: ${errs}`);
      return { ok: mode === 'replay' && (await page.getByTestId('replay-slider').isVisible()), detail: `data-mode ${mode}` };
    }, 15000);
    const slider = page.getByTestId('replay-slider');
    const max = Number(await slider.getAttribute('max'));
    if (!(max >= 2)) fail(`replay slider has ${max + 1} position(s); the recording should have many ticks`);
    const t0 = await page.getByTestId('arena').getAttribute('data-t');
    const sbox = await slider.boundingBox();
    await slider.click({ position: { x: sbox.width * 0.6, y: sbox.height / 2 } });
    const value = await poll('the slider moved', async () => {
      const v = Number(await slider.inputValue());
      return { ok: v > 0, value: v, detail: `value ${v}` };
    }, 5000, 100);
    await poll('the arena shows the replayed time', async () => {
      const t = await page.getByTestId('arena').getAttribute('data-t');
      return { ok: t !== t0, detail: `data-t ${t0} → ${t}` };
    }, 5000, 100);
    log(`slider at ${value}/${max}: ${(await page.getByTestId('replay-time').textContent()).trim()}`);
    const names = drones.map((d) => d.name);
    await poll('the replay draws every drone', async () => {
      const m = await markerPositions(names);
      const missing = names.filter((n) => !m.pos[n]);
      return { ok: !missing.length, detail: `missing ${missing.join(', ')}` };
    }, 5000, 100);
    for (const [id, what, min] of [['plot-distance', 'distance plot', pursuers.length], ['plot-attention', 'attention plot', pursuers.length]]) {
      await poll(`${what} has data (${min} path(s) with points)`, async () => {
        const ds = await page.locator(`[data-testid="${id}"] path.plot-line`).evaluateAll((ns) => ns.map((n) => n.getAttribute('d') || ''));
        const withPoints = ds.filter((d) => (d.match(/L/g) || []).length >= 1);
        return { ok: withPoints.length >= min, detail: `${withPoints.length} of ${ds.length} path(s) with points` };
      }, 5000, 100);
    }
    log('distance and attention plots drawn');
    // Compare with the policy that flew it: its headings drawn dashed, every action the same.
    await page.getByTestId('replay-compare').fill('default');
    await page.getByTestId('replay-compare-go').click();
    const cfText = await poll('the counterfactual headings drawn', async () => {
      const n = await page.locator('#g-headings .cf-arrow').count();
      const t = (await page.getByTestId('replay-cf').textContent()) || '';
      return { ok: n === 3 && /100\.0 % same actions/.test(t), value: t, detail: `${n} dashed headings, '${t}'` };
    }, 15000, 100);
    log(`compared: ${cfText}`);
    await shot('05-replay.png');

    // ---------------------------------------------------------------- 6. release the latch
    console.log('6. release the emergency stop');
    await page.getByTestId('replay-close').click();
    // At a laptop's width, with recordings listed, nothing scrolls sideways.
    await page.setViewportSize(LAPTOP);
    await poll('the page fits 1366 px with the recordings listed', async () => {
      const sw = await page.evaluate(() => document.documentElement.scrollWidth);
      const t = await page.getByTestId('recordings-table').boundingBox();
      const rows = await page.locator('[data-testid="recordings-table"] tbody tr[data-recording]').count();
      return { ok: rows > 0 && sw <= LAPTOP.width && t && t.x + t.width <= LAPTOP.width,
        detail: `scrollWidth ${sw}, recordings table ${JSON.stringify(t)}, ${rows} rows` };
    }, 10000, 200);
    log('the page fits 1366 px: no sideways scroll');
    const latchedNow = await getJson('/api/v1/fleet');
    if (latchedNow.emergency_stop_latched !== true) fail(`GET /api/v1/fleet: emergency_stop_latched ${latchedNow.emergency_stop_latched} after the emergency stop`);
    await poll("'Release emergency stop' shown while latched", async () => ({
      ok: await page.getByTestId('estop-release').isVisible() && await page.getByTestId('estop-latched').isVisible(),
    }), 5000, 100);
    // starting a mission now is refused with the latch's 409, shown to the user
    const ids0 = new Set(((await getJson('/api/v1/missions')).missions || []).map((m) => m.id));
    await page.getByTestId('mission-start').click();
    await poll('the 409 emergency_stop_latched of a start is shown', async () => {
      const errs = await uiErrors();
      return { ok: /409 emergency_stop_latched/.test(errs), detail: errs || 'no error shown' };
    }, 5000, 100);
    log(`latched start refused: ${(await uiErrors()).split(' | ').find((e) => /emergency_stop_latched/.test(e))}`);
    // dismissing the confirmation keeps the latch
    let asked = '';
    page.once('dialog', (d) => { asked = d.message(); d.dismiss(); });
    await page.getByTestId('estop-release').click();
    await poll('the confirmation was asked', async () => ({ ok: asked !== '', detail: 'no dialog' }), 5000, 50);
    if ((await getJson('/api/v1/fleet')).emergency_stop_latched !== true) fail('dismissing the confirmation released the latch');
    log(`confirmation asked: ${JSON.stringify(asked.split('\n')[0])}; dismissed, still latched`);
    page.once('dialog', (d) => d.accept());
    await page.getByTestId('estop-release').click();
    await poll('the latch released (GET /api/v1/fleet) and the control hidden', async () => {
      const f = await getJson('/api/v1/fleet');
      const shown = await page.getByTestId('estop-release').isVisible();
      return { ok: f.emergency_stop_latched === false && !shown, detail: `latched ${f.emergency_stop_latched}, control shown ${shown}` };
    }, 5000, 100);
    log('released with the confirmation accepted');
    // The Crazyflie's supervisor stays locked until it is restarted: the pre-flight check
    // refuses the next start, and the page says why.
    await page.getByTestId('mission-start').click();
    await poll('the 409 preflight_failed of a start is shown, naming the locked Crazyflie', async () => {
      const errs = await uiErrors();
      return { ok: /409 preflight_failed/.test(errs) && /p3: ready/.test(errs) && /restart the Crazyflie/.test(errs), detail: errs || 'no error shown' };
    }, 10000, 100);
    log(`start refused: ${(await uiErrors()).split(' | ').find((e) => /preflight_failed/.test(e))}`);
    const pf = await getJson('/api/v1/preflight');
    if (pf.ok !== false) fail(`GET /api/v1/preflight: ok ${pf.ok} with p3 locked`);
    // The pre-flight line lists exactly the API's failing checks.
    const apiFailing = pf.drones.flatMap((d) => d.checks.filter((c) => !c.ok).map((c) => `${d.name}/${c.check}`)).sort();
    await poll('the pre-flight line lists the failing checks, p3 ready among them', async () => {
      const ok = await page.getByTestId('preflight').getAttribute('data-ok');
      const shown = (await page.locator('[data-testid="preflight-list"] li').evaluateAll((ls) => ls.map((l) => `${l.dataset.drone}/${l.dataset.check}`))).sort();
      return { ok: ok === 'false' && shown.includes('p3/ready') && JSON.stringify(shown) === JSON.stringify(apiFailing), detail: `shown ${ok} ${shown.join(', ')}; API ${apiFailing.join(', ')}` };
    }, 10000, 200);
    log(`pre-flight line: ${(await page.getByTestId('preflight-list').textContent()).trim()}`);
    const ms = (await getJson('/api/v1/missions')).missions || [];
    if (ms.some((x) => !ids0.has(x.id) && x.phase !== 'created')) fail('a mission started though the pre-flight check failed');
    await shot('06-released.png');

    // ---------------------------------------------------------------- 7. a drone lost to its pilot
    console.log('7. a drone taken by its safety pilot');
    const px4 = drones.find((d) => d.role === 'pursuer' && /^(udpout|udpin|udpbcast|tcpout|tcpin|serial):/.test(d.link || ''));
    if (!px4) fail(`no MAVLink pursuer in the fleet (${drones.map((d) => `${d.name} ${d.link}`).join(', ')})`);
    await postJson(`/api/v1/fleet/${encodeURIComponent(px4.name)}/takeoff`, {});
    await poll(`${px4.name} airborne after its own takeoff`, async () => {
      const d = ((await getJson('/api/v1/fleet')).drones || []).find((x) => x.name === px4.name);
      return { ok: d.airborne === true && d.position[2] > 0.3, detail: `airborne ${d.airborne}, position ${JSON.stringify(d.position)}` };
    }, 30000, 100);
    await postJson('/api/v1/sim/faults', { pilot_takeover: [px4.name] });
    const lostCell = page.locator(`[data-testid="fleet-table"] tbody tr[data-drone="${px4.name}"] td[data-col="mode"]`);
    const lost = await poll(`the Fleet table shows ${px4.name} lost to its pilot, with the vehicle's words`, async () => {
      const api = ((await getJson('/api/v1/fleet')).drones || []).find((x) => x.name === px4.name).lost;
      const text = ((await lostCell.textContent()) || '').trim();
      const title = (await lostCell.getAttribute('title')) || '';
      const rowLost = await page.locator(`[data-testid="fleet-table"] tbody tr[data-drone="${px4.name}"]`).evaluate((tr) => tr.classList.contains('lost'));
      return { ok: !!api && text === `LOST: ${api.reason}` && api.reason === 'pilot_takeover' && title.includes(api.words) && rowLost,
        value: { text, title }, detail: `API lost ${JSON.stringify(api)}, cell '${text}' title '${title}', row lost ${rowLost}` };
    }, 15000, 100);
    log(`fleet table: ${px4.name} '${lost.text}' (${lost.title})`);
    // Every cell of the marked row stays readable: text against its background (blended
    // down the ancestors) at a contrast ratio of at least 3.
    const unreadable = await page.locator(`[data-testid="fleet-table"] tbody tr[data-drone="${px4.name}"] td`).evaluateAll((tds) => {
      const parse = (c) => { const m = c.match(/[\d.]+/g).map(Number); return [m[0], m[1], m[2], m.length > 3 ? m[3] : 1]; };
      const over = (top, under) => [0, 1, 2].map((k) => top[k] * top[3] + under[k] * (1 - top[3]));
      const lum = (c) => { const l = c.map((v) => { v /= 255; return v <= 0.03928 ? v / 12.92 : ((v + 0.055) / 1.055) ** 2.4; }); return 0.2126 * l[0] + 0.7152 * l[1] + 0.0722 * l[2]; };
      return tds.filter((td) => td.textContent.trim()).map((td) => {
        const layers = [];
        for (let e = td; e; e = e.parentElement) layers.push(parse(getComputedStyle(e).backgroundColor));
        let bg = [255, 255, 255];
        for (const l of layers.reverse()) bg = over(l, bg);
        const fg = over(parse(getComputedStyle(td).color), bg);
        const [a, b] = [lum(fg), lum(bg)].sort((x, y) => y - x);
        return [td.dataset.col, (a + 0.05) / (b + 0.05)];
      }).filter(([, r]) => r < 3).map(([c, r]) => `${c} ${r.toFixed(2)}`);
    });
    if (unreadable.length) fail(`cells of the lost row ${px4.name} unreadable (contrast): ${unreadable.join(', ')}`);
    // The rows marked are exactly the drones the API calls lost.
    await poll('the rows marked lost are the API\'s lost drones', async () => {
      const marked = await page.locator('[data-testid="fleet-table"] tbody tr.lost').evaluateAll((trs) => trs.map((tr) => tr.dataset.drone).sort());
      const apiLost = ((await getJson('/api/v1/fleet')).drones || []).filter((d) => d.lost).map((d) => d.name).sort();
      return { ok: JSON.stringify(marked) === JSON.stringify(apiLost), detail: `marked ${marked.join(', ')}; API ${apiLost.join(', ')}` };
    }, 5000, 100);
    // At 1280 px, nothing scrolls sideways either.
    await page.setViewportSize({ width: 1280, height: 800 });
    await poll('the page fits 1280 px', async () => {
      const sw = await page.evaluate(() => document.documentElement.scrollWidth);
      return { ok: sw <= 1280, detail: `scrollWidth ${sw}` };
    }, 5000, 100);
    log('the page fits 1280 px: no sideways scroll');
    await lostCell.scrollIntoViewIfNeeded();
    await shot('08-lost.png');


    if (pageErrors.length) fail(`uncaught errors in the page: ${pageErrors.join(' | ')}`);
  } catch (e) {
    try {
      await page.screenshot({ path: path.join(shotDir, 'failure.png') });
      console.error(`  (screenshot of the failure: ${path.join(shotDir, 'failure.png')})`);
    } catch (e2) { /* no page */ }
    throw e;
  } finally {
    await browser.close();
  }
}

try {
  await main();
  console.log('dashboard e2e: ok');
  process.exit(0);
} catch (e) {
  const msg = e instanceof CheckFailed ? e.message : (e && e.stack) || String(e);
  console.error(`dashboard e2e: FAILED: ${msg}`);
  if (pageErrors.length) console.error(`page errors: ${pageErrors.join(' | ')}`);
  process.exit(1);
}
