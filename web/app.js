// dacoop dashboard: plain JS, no build step. Talks only to /api/v1 (docs/api.md).
'use strict';

(function () {
  const TOKEN = new URLSearchParams(location.search).get('token');
  const SVGNS = 'http://www.w3.org/2000/svg';
  const TRAIL_S = 10;             // trail length (s)
  const FORCE_LEN = 0.35;         // normalised force arrow length (m)
  const HEADING_LEN = 0.28;       // heading arrow length (m)
  const STALL_MS = 2000;          // no frame for this long: the stream is stalled
  const PURSUER_COLOURS = ['#1971c2', '#2b8a3e', '#6741d9', '#a0522d', '#0b7285', '#5f3dc4', '#d9480f', '#364fc7'];

  const $ = (id) => document.getElementById(id);
  const el = (tag, attrs, text) => {
    const e = document.createElement(tag);
    if (attrs) for (const k in attrs) if (attrs[k] != null) e.setAttribute(k, attrs[k]);
    if (text != null) e.textContent = text;
    return e;
  };
  const sv = (tag, attrs, text) => {
    const e = document.createElementNS(SVGNS, tag);
    if (attrs) for (const k in attrs) if (attrs[k] != null) e.setAttribute(k, attrs[k]);
    if (text != null) e.textContent = text;
    return e;
  };
  const isNum = (v) => typeof v === 'number' && Number.isFinite(v);
  const fmt = (v, d = 2) => (isNum(v) ? v.toFixed(d) : '—');
  const r3 = (v) => Math.round(v * 1000) / 1000;

  // ------------------------------------------------------------------ state
  const S = {
    arena: null,            // {name, boundary:{min,max}, obstacles}
    fleet: [],              // Drone objects from GET /api/v1/fleet (fleet order)
    fleetAt: 0,
    frame: null,            // last live frame
    frameAt: 0,             // performance.now() of the last frame
    trails: new Map(),      // name -> [[t, x, y], …]
    lastT: null,
    missions: [],
    missionsKey: '',
    recordingsKey: '',
    campaign: null,         // the latest campaign's report (GET /api/v1/campaigns/{id})
    campaignKey: '',
    currentMission: null,   // {id, phase} we know of most recently (frame or REST)
    liveState: 'connecting',
    mode: 'live',           // 'live' | 'replay'
    replay: null,
    renderPending: false,
    tableAt: 0,
  };

  // ------------------------------------------------------------------ errors
  class ApiError extends Error {
    constructor(status, code, message) {
      super(message);
      this.status = status;
      this.code = code;
    }
  }

  const errorItems = new Map(); // text -> {node, count}
  function showError(context, err) {
    let text;
    if (err instanceof ApiError) {
      text = `${context}: ${err.status ? err.status + ' ' : ''}${err.code}: ${err.message}`;
    } else {
      text = `${context}: ${err && err.message ? err.message : String(err)}`;
    }
    console.error(text);
    const box = $('errors');
    const known = errorItems.get(text);
    if (known) {
      known.count += 1;
      known.countNode.textContent = `×${known.count}`;
      known.timeNode.textContent = new Date().toLocaleTimeString();
      box.prepend(known.node);
      return;
    }
    const node = el('div', { class: 'error', role: 'alert', 'data-testid': 'error' });
    const timeNode = el('span', { class: 'error-time' }, new Date().toLocaleTimeString());
    const msg = el('span', { class: 'error-msg' }, text);
    const countNode = el('span', { class: 'error-count' }, '');
    const close = el('button', { type: 'button', class: 'error-close', 'aria-label': 'Dismiss' }, '×');
    close.addEventListener('click', () => { node.remove(); errorItems.delete(text); });
    node.append(timeNode, msg, countNode, close);
    box.prepend(node);
    errorItems.set(text, { node, count: 1, countNode, timeNode });
    while (box.children.length > 4) {
      const last = box.lastElementChild;
      for (const [k, v] of errorItems) if (v.node === last) errorItems.delete(k);
      last.remove();
    }
  }

  function actionResult(text, ok = true) {
    const box = $('action-result');
    box.textContent = `${new Date().toLocaleTimeString()} — ${text}`;
    box.className = 'action-result ' + (ok ? 'ok' : 'bad');
  }

  // ------------------------------------------------------------------ API
  async function api(method, path, body) {
    const headers = { Accept: 'application/json' };
    const opts = { method, headers, cache: 'no-store' };
    // The server refuses state-changing requests that do not say JSON, even with no body
    // (what keeps other sites' forms from flying the fleet).
    if (method !== 'GET') headers['Content-Type'] = 'application/json';
    if (body !== undefined) opts.body = JSON.stringify(body);
    // Mutations and heavy reads (a counterfactual replay) need the token; reads take it.
    if (TOKEN) headers.Authorization = 'Bearer ' + TOKEN;
    let res;
    try {
      res = await fetch(path, opts);
    } catch (e) {
      throw new ApiError(0, 'network', `${method} ${path}: ${e.message}`);
    }
    const text = await res.text();
    let data = null;
    if (text) {
      try {
        data = JSON.parse(text);
      } catch (e) {
        if (res.ok) throw new ApiError(res.status, 'bad_response', `${method} ${path}: not JSON`);
      }
    }
    if (!res.ok) {
      const e = data && data.error;
      throw new ApiError(res.status, (e && e.code) || 'http_' + res.status,
        (e && e.message) || `${method} ${path}: ${res.statusText || 'error'}${text && !e ? ' — ' + text.slice(0, 200) : ''}`);
    }
    return data;
  }

  // ------------------------------------------------------------------ arena geometry
  const svg = $('arena');
  const gStatic = $('g-static');
  const gTrails = $('g-trails');
  const gAtt = $('g-attention');
  const gForces = $('g-forces');
  const gHead = $('g-headings');
  const gDrones = $('g-drones');
  const gStarts = $('g-starts');

  function toSvg(x, y) {
    const b = S.arena.boundary;
    return [r3(x - b.min[0]), r3(b.max[1] - y)];
  }

  function drawArena(a) {
    S.arena = a;
    $('arena-name').textContent = `arena ${a.name}`;
    const b = a.boundary;
    const w = b.max[0] - b.min[0];
    const h = b.max[1] - b.min[1];
    const pad = 0.25;
    svg.setAttribute('viewBox', `${-pad} ${-pad} ${r3(w + 2 * pad)} ${r3(h + 2 * pad)}`);
    svg.dataset.width = w;
    svg.dataset.height = h;
    gStatic.replaceChildren();
    // grid every 0.5 m, labels every 1 m
    const grid = sv('g', { class: 'grid' });
    for (let x = Math.ceil(b.min[0] * 2) / 2; x <= b.max[0] + 1e-9; x += 0.5) {
      const [sx] = toSvg(x, 0);
      grid.append(sv('line', { x1: sx, y1: 0, x2: sx, y2: r3(h), class: Math.abs(x % 1) < 1e-9 ? 'major' : '' }));
      if (Math.abs(x % 1) < 1e-9) grid.append(sv('text', { x: sx, y: r3(h + 0.16), class: 'axis-label' }, `${x}`));
    }
    for (let y = Math.ceil(b.min[1] * 2) / 2; y <= b.max[1] + 1e-9; y += 0.5) {
      const [, sy] = toSvg(0, y);
      grid.append(sv('line', { x1: 0, y1: sy, x2: r3(w), y2: sy, class: Math.abs(y % 1) < 1e-9 ? 'major' : '' }));
      if (Math.abs(y % 1) < 1e-9) grid.append(sv('text', { x: -0.08, y: r3(sy + 0.04), class: 'axis-label axis-y' }, `${y}`));
    }
    gStatic.append(grid);
    gStatic.append(sv('rect', { x: 0, y: 0, width: r3(w), height: r3(h), class: 'boundary', 'data-testid': 'boundary' }));
    (a.obstacles || []).forEach((o, i) => {
      let node;
      if (o.kind === 'rect') {
        const [x0, y1] = toSvg(o.min[0], o.min[1]);
        const [x1, y0] = toSvg(o.max[0], o.max[1]);
        node = sv('rect', { x: x0, y: y0, width: r3(x1 - x0), height: r3(y1 - y0) });
      } else if (o.kind === 'circle') {
        const [cx, cy] = toSvg(o.center[0], o.center[1]);
        node = sv('circle', { cx, cy, r: o.radius });
      } else {
        showError('arena', new Error(`unknown obstacle kind '${o.kind}'`));
        return;
      }
      node.setAttribute('class', 'obstacle');
      node.setAttribute('data-testid', 'obstacle');
      node.setAttribute('data-kind', o.kind);
      node.setAttribute('data-index', i);
      node.append(sv('title', null, `obstacle ${i} (${o.kind})`));
      gStatic.append(node);
    });
    $('arena-empty').hidden = true;
    scheduleRender();
  }

  async function loadArena() {
    try {
      drawArena(await api('GET', '/api/v1/arena'));
    } catch (e) {
      showError('GET /api/v1/arena', e);
      $('arena-empty').textContent = 'Arena not available — retrying…';
      setTimeout(loadArena, 3000);
    }
  }

  // ------------------------------------------------------------------ layers
  const LAYER_KEY = 'dacoop.layers';
  function initLayers() {
    let saved = {};
    try { saved = JSON.parse(localStorage.getItem(LAYER_KEY) || '{}'); } catch (e) { saved = {}; }
    document.querySelectorAll('input[data-layer]').forEach((cb) => {
      const layer = cb.dataset.layer;
      if (layer in saved) cb.checked = !!saved[layer];
      const apply = () => {
        svg.classList.toggle('hide-' + layer, !cb.checked);
        saved[layer] = cb.checked;
        try { localStorage.setItem(LAYER_KEY, JSON.stringify(saved)); } catch (e) { /* private mode */ }
      };
      cb.addEventListener('change', apply);
      apply();
    });
  }

  // ------------------------------------------------------------------ scene rendering
  // A view is {t, drones: [{name, role, position, setpoint, stale}], pursuers: [{name, heading,
  // attention: [{to, score}], f_inter, f_inter_plain, status}], trails: Map name -> [[x, y]…]}.
  const pursuerColour = new Map();
  function colourFor(name, role) {
    if (role && role.startsWith('evader')) return '#e03131';
    if (!pursuerColour.has(name)) pursuerColour.set(name, PURSUER_COLOURS[pursuerColour.size % PURSUER_COLOURS.length]);
    return pursuerColour.get(name);
  }

  const markers = new Map(); // name -> {g, label}
  function markerFor(name, role) {
    let m = markers.get(name);
    if (m && m.role === role) return m;
    if (m) m.g.remove();
    const evader = role && role.startsWith('evader');
    const g = sv('g', { class: 'drone ' + (evader ? 'evader' : 'pursuer'), 'data-drone': name, 'data-role': role || '', 'data-testid': 'drone-' + name });
    const c = colourFor(name, role);
    if (evader) {
      g.append(sv('path', { d: 'M0,-0.1 L0.1,0 L0,0.1 L-0.1,0 Z', class: 'body', fill: c }));
    } else {
      g.append(sv('circle', { r: 0.085, class: 'body', fill: c }));
    }
    const label = sv('text', { x: 0.11, y: -0.1, class: 'label layer-labels' }, name);
    const title = sv('title', null, name);
    g.append(label, title);
    gDrones.append(g);
    m = { g, role, title, label };
    markers.set(name, m);
    return m;
  }

  function unit(v) {
    if (!v || !isNum(v[0]) || !isNum(v[1])) return null;
    const n = Math.hypot(v[0], v[1]);
    return n > 1e-12 ? [v[0] / n, v[1] / n, n] : null;
  }

  function arrow(parent, from, to, cls, marker, extra) {
    const [x1, y1] = toSvg(from[0], from[1]);
    const [x2, y2] = toSvg(to[0], to[1]);
    const line = sv('line', Object.assign({ x1, y1, x2, y2, class: cls, 'marker-end': `url(#${marker})` }, extra || {}));
    parent.append(line);
    return line;
  }

  function renderScene(view) {
    if (!S.arena || !view) return;
    svg.dataset.t = isNum(view.t) ? view.t.toFixed(2) : '';
    svg.dataset.mode = S.mode;
    const pos = new Map();
    const seen = new Set();
    for (const d of view.drones || []) {
      seen.add(d.name);
      const m = markerFor(d.name, d.role);
      const p = d.position;
      if (p && isNum(p[0]) && isNum(p[1])) {
        pos.set(d.name, p);
        const [x, y] = toSvg(p[0], p[1]);
        m.g.setAttribute('transform', `translate(${x},${y})`);
        m.g.dataset.x = p[0].toFixed(3);
        m.g.dataset.y = p[1].toFixed(3);
        m.g.dataset.z = isNum(p[2]) ? p[2].toFixed(3) : '';
        m.g.classList.remove('no-pose');
        // The name stays inside the drawing: to the left of a drone near the east wall,
        // below one near the north wall.
        const b = S.arena.boundary;
        if (b && b.max) {
          const east = p[0] > b.max[0] - 0.45;
          const north = p[1] > b.max[1] - 0.25;
          m.label.setAttribute('x', east ? -0.11 : 0.11);
          m.label.setAttribute('text-anchor', east ? 'end' : 'start');
          m.label.setAttribute('y', north ? 0.2 : -0.1);
        }
        m.title.textContent = `${d.name} (${d.role || '?'}) x ${fmt(p[0])} y ${fmt(p[1])} z ${fmt(p[2])}`;
      } else {
        m.g.classList.add('no-pose');
      }
      m.g.classList.toggle('stale', !!d.stale);
      m.g.classList.toggle('captured', d.status === 'captured');
    }
    for (const [name, m] of markers) {
      if (!seen.has(name)) { m.g.remove(); markers.delete(name); }
    }

    // starts, while positioning: a ring of the 5 cm tolerance and the way there
    gStarts.replaceChildren();
    for (const d of view.drones || []) {
      const st = d.start;
      if (!st || !isNum(st[0]) || !isNum(st[1])) continue;
      const [x, y] = toSvg(st[0], st[1]);
      const c = colourFor(d.name, d.role);
      gStarts.append(sv('circle', { cx: x, cy: y, r: 0.05, class: 'start-ring', stroke: c, 'data-start': d.name }));
      const p = pos.get(d.name);
      if (p) {
        const [px, py] = toSvg(p[0], p[1]);
        gStarts.append(sv('line', { x1: px, y1: py, x2: x, y2: y, class: 'start-line', stroke: c }));
      }
    }

    // trails
    gTrails.replaceChildren();
    if (view.trails) {
      for (const [name, pts] of view.trails) {
        if (pts.length < 2 || !seen.has(name)) continue;
        const role = (view.drones.find((d) => d.name === name) || {}).role;
        gTrails.append(sv('polyline', {
          points: pts.map((q) => toSvg(q[0], q[1]).join(',')).join(' '),
          class: 'trail', stroke: colourFor(name, role), 'data-drone': name,
        }));
      }
    }

    // headings: pursuers from the policy heading, others from the setpoint direction
    gHead.replaceChildren();
    const headingOf = new Map();
    for (const p of view.pursuers || []) if (unit(p.heading)) headingOf.set(p.name, unit(p.heading));
    for (const d of view.drones || []) {
      const p = pos.get(d.name);
      if (!p) continue;
      const u = headingOf.get(d.name) || unit(d.setpoint);
      if (!u) continue;
      arrow(gHead, p, [p[0] + u[0] * HEADING_LEN, p[1] + u[1] * HEADING_LEN], 'heading-arrow', 'head-heading', { 'data-drone': d.name });
    }

    // another policy's headings (replay, after Compare): dashed
    for (const c of view.counterfactual || []) {
      const p = pos.get(c.pursuer);
      const u = unit(c.heading);
      if (!p || !u) continue;
      arrow(gHead, p, [p[0] + u[0] * HEADING_LEN, p[1] + u[1] * HEADING_LEN], 'cf-arrow' + (c.same_action === false ? ' cf-differs' : ''), 'head-heading', { 'data-cf': c.pursuer });
    }

    // attention arrows, one lane each way
    gAtt.replaceChildren();
    gForces.replaceChildren();
    for (const p of view.pursuers || []) {
      const from = pos.get(p.name);
      if (!from) continue;
      for (const a of p.attention || []) {
        const to = pos.get(a.to);
        if (!to || !isNum(a.score)) continue;
        const dx = to[0] - from[0];
        const dy = to[1] - from[1];
        const len = Math.hypot(dx, dy);
        if (len < 1e-6) continue;
        const ux = dx / len;
        const uy = dy / len;
        const lane = 0.03;
        const ox = -uy * lane;
        const oy = ux * lane;
        const s0 = Math.min(0.11, len * 0.25);
        const s1 = Math.min(0.13, len * 0.3);
        const score = Math.max(0, Math.min(1, a.score));
        const line = arrow(gAtt,
          [from[0] + ux * s0 + ox, from[1] + uy * s0 + oy],
          [to[0] - ux * s1 + ox, to[1] - uy * s1 + oy],
          'attention-arrow', 'head-attention',
          { 'data-from': p.name, 'data-to': a.to, 'data-score': a.score.toFixed(3),
            'stroke-width': r3(0.006 + 0.05 * score), 'stroke-opacity': (0.35 + 0.65 * score).toFixed(2) });
        line.append(sv('title', null, `attention ${p.name} → ${a.to}: ${a.score.toFixed(3)}`));
      }
      // normalised inter-robot forces (APF-A weighted by attention, plain APF)
      for (const [key, cls, mk] of [['f_inter', 'force-apfa layer-apfa', 'head-apfa'], ['f_inter_plain', 'force-plain layer-plain', 'head-plain']]) {
        const u = unit(p[key]);
        if (!u) continue;
        const line = arrow(gForces, from, [from[0] + u[0] * FORCE_LEN, from[1] + u[1] * FORCE_LEN], cls, mk,
          { 'data-from': p.name, 'data-magnitude': u[2].toPrecision(4) });
        line.append(sv('title', null, `${key === 'f_inter' ? 'APF-A' : 'plain APF'} inter-robot force of ${p.name}: |f| = ${u[2].toPrecision(4)}`));
      }
    }
  }

  function scheduleRender() {
    if (S.renderPending) return;
    S.renderPending = true;
    requestAnimationFrame(() => {
      S.renderPending = false;
      if (S.mode === 'live') renderScene(liveView());
      else renderScene(replayView());
      const now = performance.now();
      if (now - S.tableAt > 250) { S.tableAt = now; renderFleetTable(); }
    });
  }

  // ------------------------------------------------------------------ live stream
  function liveView() {
    const f = S.frame;
    if (!f) {
      // no frame yet: show the fleet's positions from REST
      return { t: null, drones: S.fleet.map((d) => ({ name: d.name, role: d.role, position: d.position })), pursuers: [], trails: null };
    }
    const stale = new Set((f.mocap && f.mocap.stale) || []);
    const status = new Map((f.pursuers || []).map((p) => [p.name, p.status]));
    const trails = new Map();
    for (const [name, pts] of S.trails) trails.set(name, pts.map((q) => [q[1], q[2]]));
    return {
      t: f.t_s,
      drones: (f.drones || []).map((d) => Object.assign({}, d, { stale: stale.has(d.name), status: status.get(d.name) })),
      pursuers: f.pursuers || [],
      trails,
    };
  }

  function onFrame(f) {
    S.frameAt = performance.now();
    if (S.liveState !== 'open') setLiveState('open');
    if (S.lastT != null && isNum(f.t_s) && f.t_s < S.lastT - 0.5) S.trails.clear(); // server restarted
    S.lastT = f.t_s;
    for (const d of f.drones || []) {
      const p = d.position;
      if (!p || !isNum(p[0]) || !isNum(p[1])) continue;
      let tr = S.trails.get(d.name);
      if (!tr) { tr = []; S.trails.set(d.name, tr); }
      const last = tr[tr.length - 1];
      if (!last || Math.hypot(last[1] - p[0], last[2] - p[1]) > 0.005 || f.t_s - last[0] > 1) tr.push([f.t_s, p[0], p[1]]);
      while (tr.length && tr[0][0] < f.t_s - TRAIL_S) tr.shift();
    }
    const hadMission = S.frame && S.frame.mission;
    S.frame = f;
    $('live-clock').textContent = `t = ${fmt(f.t_s, 1)} s`;
    if (f.mocap) {
      const st = (f.mocap.stale || []).length ? ` · stale: ${f.mocap.stale.join(', ')}` : '';
      $('mocap-state').textContent = `mocap ${fmt(f.mocap.rate_hz, 0)} Hz · ${f.mocap.frames} frames${st}`;
      $('mocap-state').classList.toggle('warn', (f.mocap.stale || []).length > 0);
    }
    if (f.mission) {
      S.currentMission = { id: f.mission.id, phase: f.mission.phase };
      showPhase(f.mission.phase, f.mission.id, isNum(f.mission.step) ? `step ${f.mission.step}` : '');
    } else {
      if (hadMission) refreshMissions(); // the mission just ended: fetch its final phase now
      showPhaseFromMissions();
    }
    scheduleRender();
  }

  let es = null;
  let reconnectTimer = null;
  function setLiveState(state, detail) {
    S.liveState = state;
    const node = $('live-state');
    node.dataset.state = state;
    const text = { connecting: 'connecting…', open: 'connected', reconnecting: 'reconnecting…', stalled: 'no frames', closed: 'disconnected' }[state] || state;
    node.textContent = `live: ${text}${detail ? ' — ' + detail : ''}`;
  }

  function connectLive() {
    if (es) es.close();
    clearTimeout(reconnectTimer);
    setLiveState('connecting');
    const url = '/api/v1/live' + (TOKEN ? '?token=' + encodeURIComponent(TOKEN) : '');
    es = new EventSource(url);
    es.addEventListener('open', () => setLiveState('open'));
    es.addEventListener('frame', (e) => {
      let f;
      try {
        f = JSON.parse(e.data);
      } catch (err) {
        showError('live frame', new Error('not JSON: ' + String(e.data).slice(0, 120)));
        return;
      }
      onFrame(f);
    });
    es.addEventListener('error', () => {
      if (es.readyState === EventSource.CLOSED) {
        // the server refused the stream (e.g. 401) or it is gone: find out why, retry ourselves
        setLiveState('closed', 'retrying in 3 s');
        reconnectTimer = setTimeout(connectLive, 3000);
        diagnoseLive(url);
      } else {
        setLiveState('reconnecting');
      }
    });
  }

  async function diagnoseLive(url) {
    const ctl = new AbortController();
    try {
      const res = await fetch(url, { headers: { Accept: 'text/event-stream' }, signal: ctl.signal, cache: 'no-store' });
      if (!res.ok) {
        let e = null;
        try { e = JSON.parse(await res.text()).error; } catch (err) { e = null; }
        const err = new ApiError(res.status, (e && e.code) || 'http_' + res.status, (e && e.message) || res.statusText);
        showError('live stream GET /api/v1/live', err);
        setLiveState('closed', `${err.status} ${err.code}; retrying`);
      }
    } catch (e) {
      if (e.name !== 'AbortError') setLiveState('closed', 'server unreachable; retrying');
    } finally {
      ctl.abort();
    }
  }

  setInterval(() => {
    if (S.liveState === 'open' && S.frameAt && performance.now() - S.frameAt > STALL_MS) setLiveState('stalled', `last frame ${((performance.now() - S.frameAt) / 1000).toFixed(0)} s ago`);
  }, 500);

  // ------------------------------------------------------------------ mission phase
  function showPhase(phase, id, detail) {
    const node = $('mission-phase');
    if (node.textContent !== phase) node.textContent = phase;
    node.dataset.phase = phase;
    $('mission-detail').textContent = [id, detail].filter(Boolean).join(' · ');
  }

  function showPhaseFromMissions() {
    if (S.frame && S.frame.mission) return;
    const m = S.missions[0];
    if (m) {
      S.currentMission = { id: m.id, phase: m.phase };
      showPhase(m.phase, m.id, m.outcome ? `outcome ${m.outcome}` : '');
    } else if (S.currentMission) {
      showPhase(S.currentMission.phase, S.currentMission.id, '');
    } else {
      showPhase('idle', '', 'no mission');
    }
  }

  // ------------------------------------------------------------------ fleet table
  let fleetBusy = false;
  async function refreshFleet() {
    if (fleetBusy) return;
    fleetBusy = true;
    try {
      const data = await api('GET', '/api/v1/fleet');
      S.fleet = data.drones || [];
      S.fleetAt = performance.now();
      showLatch(data.emergency_stop_latched === true);
      $('fleet-updated').textContent = `updated ${new Date().toLocaleTimeString()}`;
      renderFleetTable();
      if (!S.frame) scheduleRender();
    } catch (e) {
      showError('GET /api/v1/fleet', e);
    } finally {
      fleetBusy = false;
    }
  }

  // ------------------------------------------------------------------ pre-flight
  // The checks every takeoff must pass (GET /api/v1/preflight): all clear, or each
  // failing drone and check with what was found.
  let preflightBusy = false;
  async function refreshPreflight() {
    if (preflightBusy) return;
    preflightBusy = true;
    try {
      const data = await api('GET', '/api/v1/preflight');
      const box = $('preflight');
      const failing = (data.drones || []).flatMap((d) => (d.checks || []).filter((c) => !c.ok).map((c) => ({ drone: d.name, ...c })));
      box.dataset.ok = data.ok ? 'true' : 'false';
      box.classList.toggle('bad', !data.ok);
      $('preflight-text').textContent = data.ok
        ? `all clear (${(data.drones || []).length} drones: tracked, link, battery, ready)`
        : `${failing.length} check${failing.length === 1 ? '' : 's'} failing: takeoff is refused`;
      const list = $('preflight-list');
      list.replaceChildren(...failing.map((c) => {
        const li = document.createElement('li');
        li.dataset.drone = c.drone;
        li.dataset.check = c.check;
        li.textContent = `${c.drone}: ${c.check} — ${c.detail}`;
        return li;
      }));
    } catch (e) {
      showError('GET /api/v1/preflight', e);
    } finally {
      preflightBusy = false;
    }
  }

  const fleetRows = new Map();
  const COLS = ['name', 'role', 'connected', 'link_quality', 'battery_v', 'mode', 'armed', 'position', 'pose_age_ms', 'pose_rate_hz'];
  function renderFleetTable() {
    const body = $('fleet-body');
    const live = new Map();
    if (S.frame && performance.now() - S.frameAt < 1500) for (const d of S.frame.drones || []) live.set(d.name, d);
    const names = S.fleet.map((d) => d.name);
    for (const n of live.keys()) if (!names.includes(n)) names.push(n);
    const rest = new Map(S.fleet.map((d) => [d.name, d]));
    names.forEach((name, i) => {
      const d = Object.assign({}, rest.get(name) || { name });
      const l = live.get(name);
      if (l) {
        for (const k of ['role', 'position', 'pose_age_ms', 'connected', 'link_quality']) if (k in l) d[k] = l[k];
      }
      let row = fleetRows.get(name);
      if (!row) {
        row = { tr: el('tr', { 'data-drone': name }), cells: {} };
        for (const c of COLS) {
          const td = el('td', { 'data-col': c });
          row.tr.append(td);
          row.cells[c] = td;
        }
        fleetRows.set(name, row);
      }
      if (body.children[i] !== row.tr) body.insertBefore(row.tr, body.children[i] || null);
      const set = (c, text, cls) => {
        const td = row.cells[c];
        if (td.textContent !== text) td.textContent = text;
        td.className = cls || '';
      };
      set('name', name, 'name');
      set('role', d.role || '—');
      set('connected', d.connected == null ? '—' : d.connected ? 'yes' : 'NO', d.connected === false ? 'bad' : d.connected ? 'good' : '');
      set('link_quality', isNum(d.link_quality) ? `${Math.round(d.link_quality * 100)} %` : '—',
        isNum(d.link_quality) && d.link_quality < 0.8 ? 'warn' : '');
      set('battery_v', isNum(d.battery_v) ? `${d.battery_v.toFixed(2)} V` : '—');
      // A drone lost to the mission is its vehicle's (a failsafe, a disarm, its pilot):
      // say so where the operator reads its mode, with the vehicle's own words.
      if (d.lost) {
        set('mode', `LOST: ${d.lost.reason}`, 'bad lost');
        row.cells.mode.title = `${d.lost.words} (the gateway sends it nothing until it is taken off on its own)`;
      } else {
        set('mode', d.mode || '—');
        row.cells.mode.title = '';
      }
      row.tr.classList.toggle('lost', !!d.lost);
      set('armed', d.armed == null ? '—' : d.armed ? 'ARMED' : 'no', d.armed ? 'armed' : '');
      const p = d.position;
      set('position', p && isNum(p[0]) ? `${fmt(p[0])}, ${fmt(p[1])}, ${fmt(p[2])}` : '—', 'num');
      set('pose_age_ms', isNum(d.pose_age_ms) ? `${d.pose_age_ms.toFixed(0)} ms` : '—',
        'num' + (isNum(d.pose_age_ms) && d.pose_age_ms > 100 ? ' warn' : ''));
      set('pose_rate_hz', isNum(d.pose_rate_hz) ? `${d.pose_rate_hz.toFixed(0)} Hz` : '—', 'num');
    });
    for (const [name, row] of fleetRows) {
      if (!names.includes(name)) { row.tr.remove(); fleetRows.delete(name); }
    }
  }

  // ------------------------------------------------------------------ missions
  let missionsBusy = false;
  async function refreshMissions() {
    if (missionsBusy) return;
    missionsBusy = true;
    try {
      const data = await api('GET', '/api/v1/missions');
      S.missions = data.missions || [];
      const key = JSON.stringify(S.missions.map((m) => [m.id, m.phase, m.outcome, m.summary && m.summary.capture_time_s, m.summary && m.summary.reason, m.error, m.recording, m.campaign]));
      if (key !== S.missionsKey) {
        S.missionsKey = key;
        renderMissions();
        refreshRecordings();
      }
      showPhaseFromMissions();
    } catch (e) {
      showError('GET /api/v1/missions', e);
    } finally {
      missionsBusy = false;
    }
  }

  function renderMissions() {
    const body = $('missions-body');
    body.replaceChildren();
    if (!S.missions.length) {
      const tr = el('tr', null);
      tr.append(el('td', { colspan: 5, class: 'muted' }, 'none yet'));
      body.append(tr);
      return;
    }
    for (const m of S.missions.slice(0, 30)) {
      const tr = el('tr', { 'data-mission': m.id });
      const s = m.summary || {};
      const name = el('td', { class: 'name', title: m.campaign ? `${m.id}: a trial of campaign ${m.campaign}` : m.id });
      if (m.recording) {
        name.append(el('a', { href: '/api/v1/recordings/' + encodeURIComponent(m.recording), download: m.recording + '.jsonl', 'data-testid': 'mission-recording-' + m.id }, m.id));
      } else {
        name.append(document.createTextNode(m.id));
      }
      if (m.campaign) name.append(el('span', { class: 'tag', 'data-testid': 'mission-campaign' }, 'campaign ' + m.campaign));
      tr.append(
        name,
        el('td', { 'data-col': 'phase' }, m.phase),
        el('td', { 'data-col': 'outcome', class: m.outcome ? 'outcome-' + m.outcome : 'muted', title: s.reason || m.error || '' },
          (m.outcome || '—') + (s.reason ? ` (${s.reason})` : '') + (m.error ? ` — ${typeof m.error === 'string' ? m.error : JSON.stringify(m.error)}` : '')),
        el('td', { 'data-col': 'capture', class: 'num' }, isNum(s.capture_time_s) ? `${s.capture_time_s.toFixed(1)} s` : '—'),
        el('td', { 'data-col': 'duration', class: 'num' }, isNum(s.duration_s) ? `${s.duration_s.toFixed(1)} s` : '—'),
      );
      body.append(tr);
    }
  }

  function formParams() {
    const form = $('mission-form');
    const params = {};
    const policy = form.elements.policy.value.trim();
    if (policy) params.policy = policy;
    for (const k of ['max_duration_s', 'seed', 'pursuer_speed_mps', 'evader_speed_mps', 'altitude_m', 'rate_hz']) {
      const raw = form.elements[k].value.trim();
      if (raw === '') continue;
      const v = Number(raw);
      if (!Number.isFinite(v)) throw new Error(`${k}: '${raw}' is not a number`);
      if (k === 'seed' && !Number.isInteger(v)) throw new Error(`seed: '${raw}' is not an integer`);
      params[k] = v;
    }
    return params;
  }

  async function startMission(ev) {
    ev.preventDefault();
    const btn = document.querySelector('[data-testid="mission-start"]');
    let params;
    try {
      params = formParams();
    } catch (e) {
      showError('mission parameters', e);
      return;
    }
    btn.disabled = true;
    try {
      const m = await api('POST', '/api/v1/missions', params);
      S.currentMission = { id: m.id, phase: m.phase };
      if (!(S.frame && S.frame.mission)) showPhase(m.phase, m.id, 'created');
      const started = await api('POST', `/api/v1/missions/${encodeURIComponent(m.id)}/start`);
      S.currentMission = { id: started.id || m.id, phase: started.phase };
      if (!(S.frame && S.frame.mission) && started.phase) showPhase(started.phase, m.id, 'started');
      actionResult(`mission ${m.id} started`);
    } catch (e) {
      showError('start mission', e);
      actionResult(`start failed: ${e.message}`, false);
    } finally {
      btn.disabled = false;
      refreshMissions();
    }
  }

  async function abortMission() {
    const id = (S.frame && S.frame.mission && S.frame.mission.id) || (S.currentMission && S.currentMission.id);
    if (!id) {
      showError('abort', new Error('no mission to abort'));
      return;
    }
    try {
      await api('POST', `/api/v1/missions/${encodeURIComponent(id)}/abort`);
      actionResult(`mission ${id}: abort requested`);
    } catch (e) {
      showError(`abort ${id}`, e);
      actionResult(`abort failed: ${e.message}`, false);
    }
    refreshMissions();
  }

  async function fleetCommand(what) {
    const path = `/api/v1/fleet/${what}`;
    try {
      let body;
      if (what === 'takeoff') {
        const alt = $('mission-form').elements.altitude_m.value.trim();
        if (alt !== '') body = { altitude_m: Number(alt) };
      }
      await api('POST', path, body);
      actionResult(what === 'land' ? 'land all: sent' : 'take off all: sent');
    } catch (e) {
      showError(`POST ${path}`, e);
      actionResult(`${what} failed: ${e.message}`, false);
    }
    refreshFleet();
    refreshMissions();
  }

  async function emergencyStop() {
    const out = $('estop-result');
    out.className = 'estop-result pending';
    out.textContent = 'E-STOP: sending…';
    try {
      const r = await api('POST', '/api/v1/emergency-stop');
      const list = (r && r.stopped) || [];
      out.className = 'estop-result ok';
      out.textContent = `E-STOP ${new Date().toLocaleTimeString()}: motors off on ${list.length ? list.join(', ') : '(no drone)'}`;
    } catch (e) {
      out.className = 'estop-result bad';
      out.textContent = `E-STOP FAILED: ${e.code || ''} ${e.message}`;
      showError('POST /api/v1/emergency-stop', e);
    }
    refreshFleet();
    refreshMissions();
  }

  // While an emergency stop is latched nothing takes off; the operator releases it here,
  // after checking every drone.
  function showLatch(latched) {
    $('estop-release').hidden = !latched;
    $('estop-latched').hidden = !latched;
  }

  async function releaseEmergencyStop() {
    const ok = window.confirm('Release the emergency stop?\n\nOnly after checking every drone: '
      + 'a Crazyflie must be restarted after an emergency stop. Missions and takeoffs are allowed again.');
    if (!ok) return;
    try {
      const r = await api('DELETE', '/api/v1/emergency-stop');
      showLatch(!!(r && r.emergency_stop_latched));
      actionResult('emergency stop released');
    } catch (e) {
      showError('DELETE /api/v1/emergency-stop', e);
      actionResult(`release failed: ${e.message}`, false);
    }
    refreshFleet();
  }

  async function loadPolicyAndDefaults() {
    try {
      const p = await api('GET', '/api/v1/policy');
      $('policy-desc').textContent = p.description || p.spec || '';
      $('mission-policy').placeholder = p.spec || 'default';
    } catch (e) {
      showError('GET /api/v1/policy', e);
    }
    try {
      const c = await api('GET', '/api/v1/config');
      const form = $('mission-form');
      const src = Object.assign({}, c && c.mission, c);
      for (const k of ['max_duration_s', 'seed', 'pursuer_speed_mps', 'evader_speed_mps', 'altitude_m', 'rate_hz']) {
        if (isNum(src[k])) form.elements[k].placeholder = String(src[k]);
      }
      if (typeof src.policy === 'string') form.elements.policy.placeholder = src.policy;
    } catch (e) {
      showError('GET /api/v1/config', e);
    }
  }

  // ------------------------------------------------------------------ recordings
  let recordingsBusy = false;
  async function refreshRecordings(force) {
    if (recordingsBusy) return;
    recordingsBusy = true;
    try {
      const data = await api('GET', '/api/v1/recordings');
      const recs = (data.recordings || []).slice().sort((a, b) => (b.modified_unix_s || 0) - (a.modified_unix_s || 0));
      const key = JSON.stringify(recs);
      if (force || key !== S.recordingsKey) {
        S.recordingsKey = key;
        renderRecordings(recs);
      }
    } catch (e) {
      showError('GET /api/v1/recordings', e);
    } finally {
      recordingsBusy = false;
    }
  }

  function sizeText(b) {
    if (!isNum(b)) return '—';
    if (b < 1024) return `${b} B`;
    if (b < 1024 * 1024) return `${(b / 1024).toFixed(1)} KiB`;
    return `${(b / 1024 / 1024).toFixed(1)} MiB`;
  }

  function renderRecordings(recs) {
    const body = $('recordings-body');
    body.replaceChildren();
    if (!recs.length) {
      const tr = el('tr', null);
      tr.append(el('td', { colspan: 4, class: 'muted' }, 'none yet'));
      body.append(tr);
      return;
    }
    for (const r of recs) {
      const tr = el('tr', { 'data-recording': r.id });
      const when = isNum(r.modified_unix_s) ? new Date(r.modified_unix_s * 1000).toLocaleString() : '—';
      const name = el('td', { class: 'name', title: r.mission ? `mission ${r.mission}` : '' }, r.id);
      const actions = el('td', { class: 'actions' });
      const replay = el('button', { type: 'button', class: 'btn btn-small btn-go', 'data-testid': 'replay-' + r.id }, 'Replay');
      replay.addEventListener('click', () => startReplay(r.id));
      const dl = el('a', { class: 'btn btn-small', href: '/api/v1/recordings/' + encodeURIComponent(r.id), download: /\.jsonl?$/.test(r.id) ? r.id : r.id + '.jsonl', 'data-testid': 'download-' + r.id }, 'Download');
      const del = el('button', { type: 'button', class: 'btn btn-small btn-warn', 'data-testid': 'delete-' + r.id }, 'Delete');
      del.addEventListener('click', () => deleteRecording(r.id));
      actions.append(replay, dl);
      if (isNum(r.mcap_bytes)) {
        // The MCAP copy, for Foxglove (docs/operating.md, "Recordings in Foxglove").
        actions.append(el('a', {
          class: 'btn btn-small', href: '/api/v1/recordings/' + encodeURIComponent(r.id) + '/mcap',
          download: r.id + '.mcap', title: `MCAP for Foxglove, ${sizeText(r.mcap_bytes)}`, 'data-testid': 'mcap-' + r.id,
        }, 'MCAP'));
      }
      actions.append(del);
      tr.append(name, el('td', { class: 'num' }, sizeText(r.bytes)), el('td', null, when), actions);
      body.append(tr);
    }
  }

  async function deleteRecording(id) {
    if (!window.confirm(`Delete recording ${id}?`)) return;
    try {
      await api('DELETE', '/api/v1/recordings/' + encodeURIComponent(id));
      actionResult(`recording ${id} deleted`);
      if (S.replay && S.replay.id === id) stopReplay();
    } catch (e) {
      showError(`DELETE recording ${id}`, e);
      actionResult(`delete failed: ${e.message}`, false);
    }
    refreshRecordings(true);
  }

  // ------------------------------------------------------------------ replay
  function parseRecording(id, text) {
    const lines = text.split('\n');
    let last = lines.length - 1;
    while (last >= 0 && !lines[last].trim()) last--;
    let header = null;
    let summary = null;
    const ticks = [];
    const events = [];
    let bad = 0;
    for (let i = 0; i <= last; i++) {
      const l = lines[i].trim();
      if (!l) continue;
      let o;
      try {
        o = JSON.parse(l);
      } catch (e) {
        if (i === last) break; // a truncated last line, as a kill leaves
        bad++;
        continue;
      }
      if (o.kind === 'header') header = o;
      else if (o.kind === 'tick') ticks.push(o);
      else if (o.kind === 'event') events.push(o);
      else if (o.kind === 'summary') summary = o.summary || o;
    }
    if (bad) showError(`recording ${id}`, new Error(`${bad} line(s) are not JSON and were skipped`));
    let drones = header && Array.isArray(header.drones) ? header.drones.map((d) => ({ name: d.name, role: d.role })) : null;
    if (!drones) {
      showError(`recording ${id}`, new Error('no header line: roles taken from the current fleet'));
      const roles = new Map(S.fleet.map((d) => [d.name, d.role]));
      drones = ((ticks[0] && ticks[0].drones) || []).map((d) => ({ name: d.name, role: roles.get(d.name) || 'pursuer' }));
    }
    const role = new Map(drones.map((d) => [d.name, d.role]));
    const pursuers = drones.filter((d) => d.role === 'pursuer').map((d) => d.name);
    const evader = (drones.find((d) => d.role && d.role.startsWith('evader')) || {}).name || null;
    const frames = ticks.map((t) => ({
      t: t.t_s,
      step: t.step,
      drones: (t.drones || []).map((d) => ({ name: d.name, role: role.get(d.name), position: d.position, setpoint: d.setpoint, command: d.command })),
      pursuers: (t.pursuers || []).map((p, i) => {
        const name = pursuers[i] || `pursuer${i}`;
        const others = pursuers.filter((_, j) => j !== i);
        return {
          name, heading: p.heading, status: p.status, action: p.action, lambda: p.lambda, eta: p.eta,
          f_inter: p.f_inter, f_inter_plain: p.f_inter_plain,
          attention: (p.attention || []).map((s, k) => ({ to: others[k], score: s })).filter((a) => a.to != null),
        };
      }),
    }));
    return { id, header, summary, events, frames, drones, pursuers, evader };
  }

  async function compareReplay() {
    const r = S.replay;
    const policy = $('replay-compare').value.trim();
    if (!r || !policy) {
      showError('compare', new Error(r ? 'name a policy to compare with' : 'no replay open'));
      return;
    }
    const path = `/api/v1/recordings/${encodeURIComponent(r.id)}/counterfactual?policy=${encodeURIComponent(policy)}`;
    try {
      const c = await api('GET', path);
      const byStep = new Map();
      for (const d of c.decisions || []) {
        if (!byStep.has(d.step)) byStep.set(d.step, []);
        byStep.get(d.step).push(d);
      }
      r.cf = { policy, byStep };
      const agree = isNum(c.action_agreement) ? `${(100 * c.action_agreement).toFixed(1)} % same actions` : 'no actions compared';
      $('replay-cf').textContent = `${policy}: ${agree}, headings differ ${isNum(c.heading_diff_mean_deg) ? c.heading_diff_mean_deg.toFixed(1) : '—'}° on average`;
      seekIndex(r.idx);
    } catch (e) {
      showError(`GET ${path}`, e);
    }
  }

  async function startReplay(id) {
    const path = '/api/v1/recordings/' + encodeURIComponent(id);
    let text;
    try {
      const res = await fetch(path, { cache: 'no-store' });
      text = await res.text();
      if (!res.ok) {
        let err;
        try { err = JSON.parse(text).error; } catch (e) { err = null; }
        throw new ApiError(res.status, (err && err.code) || 'http_' + res.status, (err && err.message) || text.slice(0, 200));
      }
    } catch (e) {
      showError(`GET ${path}`, e instanceof ApiError ? e : new ApiError(0, 'network', e.message));
      return;
    }
    const rec = parseRecording(id, text);
    if (!rec.frames.length) {
      showError(`replay ${id}`, new Error('the recording has no tick lines'));
      return;
    }
    pauseReplay();
    S.replay = Object.assign(rec, { idx: 0, playing: false, t: rec.frames[0].t, cf: null });
    $('replay-cf').textContent = '';
    S.mode = 'replay';
    const slider = $('replay-slider');
    slider.max = String(rec.frames.length - 1);
    slider.value = '0';
    $('replay-bar').hidden = false;
    $('plots').hidden = false;
    $('replay-id').textContent = `${id}${rec.summary && rec.summary.outcome ? ' · ' + rec.summary.outcome : ''}${rec.summary && isNum(rec.summary.capture_time_s) ? ' at ' + rec.summary.capture_time_s.toFixed(1) + ' s' : ''}`;
    $('view-title').textContent = 'Replay';
    document.body.classList.add('replaying');
    renderEvents(rec);
    drawPlots();
    seekIndex(0);
    window.scrollTo({ top: 0 });
  }

  function replayView() {
    const r = S.replay;
    if (!r) return null;
    const f = r.frames[r.idx];
    const trails = new Map();
    for (let i = r.idx; i >= 0 && r.frames[i].t >= f.t - TRAIL_S; i--) {
      for (const d of r.frames[i].drones) {
        const p = d.position;
        if (!p || !isNum(p[0])) continue;
        if (!trails.has(d.name)) trails.set(d.name, []);
        trails.get(d.name).push([p[0], p[1]]);
      }
    }
    for (const pts of trails.values()) pts.reverse();
    const status = new Map(f.pursuers.map((p) => [p.name, p.status]));
    const cf = r.cf && r.cf.byStep.get(f.step);
    return { t: f.t, drones: f.drones.map((d) => Object.assign({}, d, { status: status.get(d.name) })), pursuers: f.pursuers, trails, counterfactual: cf || [] };
  }

  function seekIndex(i) {
    const r = S.replay;
    if (!r) return;
    r.idx = Math.max(0, Math.min(r.frames.length - 1, i));
    r.t = r.frames[r.idx].t;
    const slider = $('replay-slider');
    if (slider.value !== String(r.idx)) slider.value = String(r.idx);
    $('replay-time').textContent = `t ${fmt(r.frames[r.idx].t, 1)} s of ${fmt(r.frames[r.frames.length - 1].t, 1)} · step ${r.frames[r.idx].step}`;
    updatePlotCursors();
    scheduleRender();
  }

  function indexAt(t) {
    const fr = S.replay.frames;
    let lo = 0;
    let hi = fr.length - 1;
    while (lo < hi) {
      const mid = (lo + hi + 1) >> 1;
      if (fr[mid].t <= t) lo = mid; else hi = mid - 1;
    }
    return lo;
  }

  let playHandle = 0;
  function playReplay() {
    const r = S.replay;
    if (!r) return;
    if (r.idx >= r.frames.length - 1) seekIndex(0);
    r.playing = true;
    $('replay-play').textContent = '❚❚ Pause';
    let prev = performance.now();
    const step = (now) => {
      if (!S.replay || !S.replay.playing) return;
      const speed = Number($('replay-speed').value) || 1;
      const t = S.replay.t + ((now - prev) / 1000) * speed;
      prev = now;
      const i = indexAt(t);
      S.replay.idx = i;
      seekIndex(i);
      S.replay.t = t;
      if (i >= S.replay.frames.length - 1) { pauseReplay(); return; }
      playHandle = requestAnimationFrame(step);
    };
    playHandle = requestAnimationFrame(step);
  }

  function pauseReplay() {
    cancelAnimationFrame(playHandle);
    if (S.replay) S.replay.playing = false;
    $('replay-play').textContent = '▶ Play';
  }

  function stopReplay() {
    pauseReplay();
    S.replay = null;
    S.mode = 'live';
    $('replay-bar').hidden = true;
    $('plots').hidden = true;
    $('view-title').textContent = 'Live arena';
    document.body.classList.remove('replaying');
    scheduleRender();
  }

  function renderEvents(rec) {
    const box = $('replay-events');
    box.replaceChildren();
    for (const e of rec.events) {
      const chip = el('button', { type: 'button', class: 'chip', title: JSON.stringify(e.detail || {}) }, `${fmt(e.t_s, 1)} s ${e.event}`);
      chip.addEventListener('click', () => { pauseReplay(); seekIndex(indexAt(e.t_s)); });
      box.append(chip);
    }
  }

  // ------------------------------------------------------------------ plots
  const plotState = { distance: null, attention: null };

  function niceStep(v) {
    if (!(v > 0)) return 1;
    const p = Math.pow(10, Math.floor(Math.log10(v)));
    for (const m of [1, 2, 5, 10]) if (v <= m * p + 1e-12) return m * p;
    return 10 * p;
  }
  const decimals = (step) => {
    for (let d = 0; d < 4; d++) if (Math.abs(step * 10 ** d - Math.round(step * 10 ** d)) < 1e-6) return d;
    return 4;
  };

  // series: [{name, colour, dash, value(frame)}]; y from 0 to yMax with ticks every yStep.
  function drawPlot(svgNode, legendNode, series, yMax, yStep) {
    const r = S.replay;
    const W = Math.max(200, Math.round(svgNode.clientWidth || 600));
    const H = Math.max(120, Math.round(svgNode.clientHeight || 170));
    svgNode.setAttribute('viewBox', `0 0 ${W} ${H}`);
    svgNode.replaceChildren();
    const m = { l: 44, r: 10, t: 10, b: 24 };
    const t0 = r.frames[0].t;
    const t1 = Math.max(r.frames[r.frames.length - 1].t, t0 + 1e-3);
    const X = (t) => m.l + ((t - t0) / (t1 - t0)) * (W - m.l - m.r);
    const Y = (v) => H - m.b - (v / yMax) * (H - m.t - m.b);
    const axes = sv('g', { class: 'plot-axes' });
    const yd = decimals(yStep);
    for (let v = 0; v <= yMax + 1e-9; v += yStep) {
      const y = Y(v).toFixed(1);
      axes.append(sv('line', { x1: m.l, x2: W - m.r, y1: y, y2: y, class: v === 0 ? 'axis' : 'gridline' }));
      axes.append(sv('text', { x: m.l - 6, y: Number(y) + 4, class: 'tick tick-y' }, v.toFixed(yd)));
    }
    const dt = niceStep((t1 - t0) / 6);
    const td = decimals(dt);
    for (let t = Math.ceil(t0 / dt - 1e-9) * dt; t <= t1 + 1e-9; t += dt) {
      const x = X(t).toFixed(1);
      axes.append(sv('line', { x1: x, x2: x, y1: m.t, y2: H - m.b, class: 'gridline' }));
      axes.append(sv('text', { x, y: H - 6, class: 'tick tick-x' }, t.toFixed(td)));
    }
    svgNode.append(axes);
    // event markers
    for (const e of r.events) {
      if (!isNum(e.t_s) || e.t_s < t0 || e.t_s > t1) continue;
      const x = X(e.t_s).toFixed(1);
      const ln = sv('line', { x1: x, x2: x, y1: m.t, y2: H - m.b, class: 'event-mark' });
      ln.append(sv('title', null, `${e.event} at ${e.t_s.toFixed(1)} s`));
      svgNode.append(ln);
    }
    legendNode.replaceChildren();
    const stride = Math.max(1, Math.ceil(r.frames.length / 1500));
    for (const s of series) {
      let d = '';
      let n = 0;
      let pen = false;
      for (let i = 0; i < r.frames.length; i += stride) {
        const v = s.value(r.frames[i]);
        if (!isNum(v)) { pen = false; continue; }
        d += `${pen ? 'L' : 'M'}${X(r.frames[i].t).toFixed(1)},${Y(Math.min(v, yMax)).toFixed(1)}`;
        pen = true;
        n++;
      }
      const path = sv('path', { d, class: 'plot-line', stroke: s.colour, 'stroke-dasharray': s.dash || null, 'data-series': s.name, 'data-points': n });
      path.append(sv('title', null, s.name));
      svgNode.append(path);
      const item = el('span', { class: 'plot-key' });
      const sw = el('span', { class: 'plot-sw' + (s.dash ? ' dashed' : '') });
      sw.style.borderColor = s.colour;
      item.append(sw, document.createTextNode(s.name));
      legendNode.append(item);
    }
    const cursor = sv('line', { x1: m.l, x2: m.l, y1: m.t, y2: H - m.b, class: 'plot-cursor' });
    svgNode.append(cursor);
    svgNode.onclick = (ev) => {
      const rect = svgNode.getBoundingClientRect();
      const x = ((ev.clientX - rect.left) / rect.width) * W;
      const t = t0 + ((x - m.l) / (W - m.l - m.r)) * (t1 - t0);
      pauseReplay();
      seekIndex(indexAt(t));
    };
    return { cursor, X };
  }

  function drawPlots() {
    const r = S.replay;
    if (!r) return;
    const posOf = (f, name) => {
      const d = f.drones.find((q) => q.name === name);
      return d && d.position && isNum(d.position[0]) ? d.position : null;
    };
    const distSeries = r.pursuers.map((name) => ({
      name: `${name} – ${r.evader || 'evader'}`,
      colour: colourFor(name, 'pursuer'),
      value: (f) => {
        if (!r.evader) return null;
        const a = posOf(f, name);
        const b = posOf(f, r.evader);
        return a && b ? Math.hypot(a[0] - b[0], a[1] - b[1]) : null;
      },
    }));
    let dMax = 0;
    for (const f of r.frames) for (const s of distSeries) { const v = s.value(f); if (isNum(v) && v > dMax) dMax = v; }
    if (!r.evader) showError(`replay ${r.id}`, new Error('no evader in the recording: no distance plot'));
    const dStep = niceStep((dMax || 1) / 4);
    plotState.distance = drawPlot($('plot-distance'), $('plot-distance-legend'), distSeries, Math.ceil((dMax || 1) / dStep - 1e-9) * dStep, dStep);

    const dashes = [null, '6 3', '2 3', '8 3 2 3'];
    const attSeries = [];
    r.pursuers.forEach((name, i) => {
      const others = r.pursuers.filter((_, j) => j !== i);
      others.forEach((to, k) => {
        attSeries.push({
          name: `${name} → ${to}`,
          colour: colourFor(name, 'pursuer'),
          dash: dashes[k % dashes.length],
          value: (f) => {
            const p = f.pursuers.find((q) => q.name === name);
            const a = p && p.attention.find((q) => q.to === to);
            return a ? a.score : null;
          },
        });
      });
    });
    plotState.attention = drawPlot($('plot-attention'), $('plot-attention-legend'), attSeries, 1, 0.25);
    updatePlotCursors();
  }

  function updatePlotCursors() {
    const r = S.replay;
    if (!r) return;
    for (const p of [plotState.distance, plotState.attention]) {
      if (!p) continue;
      const x = p.X(r.frames[r.idx].t).toFixed(1);
      p.cursor.setAttribute('x1', x);
      p.cursor.setAttribute('x2', x);
    }
  }

  if (window.ResizeObserver) {
    let pending = 0;
    new ResizeObserver(() => {
      if (!S.replay) return;
      clearTimeout(pending);
      pending = setTimeout(drawPlots, 100);
    }).observe($('plots'));
  }

  // ------------------------------------------------------------------ campaigns
  // The latest campaign: its trials beside their predictions, and the rates of each.
  let campaignBusy = false;
  async function refreshCampaign() {
    if (campaignBusy) return;
    campaignBusy = true;
    try {
      const list = await api('GET', '/api/v1/campaigns');
      const latest = (list.campaigns || [])[0];
      if (!latest) return;
      const key = JSON.stringify(latest);
      // A campaign over and already drawn needs no new fetch.
      if (key === S.campaignKey && S.campaign && S.campaign.status !== 'flying' && S.campaign.status !== 'predicting' && S.campaign.status !== 'landing') return;
      S.campaignKey = key;
      S.campaign = await api('GET', `/api/v1/campaigns/${encodeURIComponent(latest.id)}`);
      renderCampaign();
    } catch (e) {
      showError('GET /api/v1/campaigns', e);
    } finally {
      campaignBusy = false;
    }
  }

  const pctText = (x) => (isNum(x) ? `${(100 * x).toFixed(1)} %` : '—');
  const ciText = (c) => (c && isNum(c[0]) ? ` [${(100 * c[0]).toFixed(0)}–${(100 * c[1]).toFixed(0)}]` : '');

  function renderCampaign() {
    const c = S.campaign;
    if (!c) return;
    const flying = c.trials.find((t) => !t.outcome);
    const status = c.status === 'flying' && flying
      ? `trial ${flying.trial + 1} of ${c.trials_planned} flying`
      : c.status.replace('_', ' ');
    $('campaign-status').textContent = `${c.id} · ${status}`;
    $('campaign-status').dataset.status = c.status;
    const rates = $('campaign-rates-body');
    rates.replaceChildren();
    const row = (name, r, agreement) => {
      const tr = el('tr', { 'data-row': name });
      tr.append(
        el('td', { class: 'name' }, name),
        el('td', { 'data-col': 'trials', class: 'num' }, String(r.counted)),
        el('td', { 'data-col': 'success', class: 'num' }, pctText(r.success_rate) + ciText(r.success_ci95)),
        el('td', { 'data-col': 'collisions', class: 'num' }, pctText(r.collision_rate)),
        el('td', { 'data-col': 'timeouts', class: 'num' }, pctText(r.timeout_rate)),
        el('td', { 'data-col': 'capture', class: 'num' }, isNum(r.mean_capture_time_s) ? `${r.mean_capture_time_s.toFixed(1)} s` : '—'),
        el('td', { 'data-col': 'agrees', class: 'num' }, agreement === undefined ? '' : pctText(agreement)),
      );
      rates.append(tr);
    };
    row('flown', c);
    row('ideal', c.predictions.ideal, c.predictions.ideal.agreement);
    row(c.vehicle.name, c.predictions.lagged, c.predictions.lagged.agreement);
    const body = $('campaign-trials-body');
    body.replaceChildren();
    const predicted = (p) => (p ? p.outcome + (isNum(p.capture_time_s) ? ` ${p.capture_time_s.toFixed(1)} s` : '') : '—');
    for (const t of c.trials) {
      const tr = el('tr', { 'data-trial': String(t.trial) });
      tr.append(
        el('td', { class: 'num' }, String(t.trial)),
        el('td', { 'data-col': 'flown', class: t.outcome ? 'outcome-' + t.outcome : 'muted', title: t.reason || '' },
          t.outcome || (flying && flying.trial === t.trial && c.status === 'flying' ? 'flying…' : '—')),
        el('td', { 'data-col': 'capture', class: 'num' }, isNum(t.capture_time_s) ? `${t.capture_time_s.toFixed(1)} s` : '—'),
        el('td', { 'data-col': 'ideal', class: t.predicted ? 'outcome-' + t.predicted.ideal.outcome : 'muted' }, predicted(t.predicted && t.predicted.ideal)),
        el('td', { 'data-col': 'lagged', class: t.predicted ? 'outcome-' + t.predicted.lagged.outcome : 'muted' }, predicted(t.predicted && t.predicted.lagged)),
      );
      body.append(tr);
    }
  }

  async function startCampaign(ev) {
    ev.preventDefault();
    const form = $('campaign-form');
    const params = {};
    try {
      for (const k of ['trials', 'seed']) {
        const raw = form.elements[k].value.trim();
        if (raw === '') continue;
        const v = Number(raw);
        if (!Number.isInteger(v) || v < 0) throw new Error(`${k}: '${raw}' is not a whole number`);
        params[k] = v;
      }
      const policy = form.elements.policy.value.trim();
      if (policy) params.policy = policy;
    } catch (e) {
      showError('campaign parameters', e);
      return;
    }
    const btn = document.querySelector('[data-testid="campaign-start"]');
    btn.disabled = true;
    try {
      const c = await api('POST', '/api/v1/campaigns', params);
      S.campaign = c;
      renderCampaign();
      actionResult(`campaign ${c.id} started: ${c.trials_planned} trials`);
    } catch (e) {
      showError('start campaign', e);
      actionResult(`campaign start failed: ${e.message}`, false);
    } finally {
      btn.disabled = false;
      refreshCampaign();
    }
  }

  async function abortCampaign() {
    const id = S.campaign && S.campaign.id;
    if (!id) {
      showError('abort campaign', new Error('no campaign to abort'));
      return;
    }
    try {
      await api('POST', `/api/v1/campaigns/${encodeURIComponent(id)}/abort`);
      actionResult(`campaign ${id}: abort requested, the fleet lands`);
    } catch (e) {
      showError(`abort ${id}`, e);
      actionResult(`campaign abort failed: ${e.message}`, false);
    }
    refreshCampaign();
  }

  // ------------------------------------------------------------------ wiring
  $('mission-form').addEventListener('submit', startMission);
  $('mission-abort').addEventListener('click', abortMission);
  $('campaign-form').addEventListener('submit', startCampaign);
  $('campaign-abort').addEventListener('click', abortCampaign);
  $('fleet-land').addEventListener('click', () => fleetCommand('land'));
  $('fleet-takeoff').addEventListener('click', () => fleetCommand('takeoff'));
  $('estop').addEventListener('click', emergencyStop);
  $('estop-release').addEventListener('click', releaseEmergencyStop);
  $('recordings-refresh').addEventListener('click', () => refreshRecordings(true));
  $('replay-play').addEventListener('click', () => (S.replay && S.replay.playing ? pauseReplay() : playReplay()));
  $('replay-close').addEventListener('click', stopReplay);
  $('replay-compare-go').addEventListener('click', compareReplay);
  $('replay-slider').addEventListener('input', (e) => { pauseReplay(); seekIndex(Number(e.target.value)); });
  window.addEventListener('unhandledrejection', (e) => showError('unexpected', e.reason));

  // keep the sticky offsets below the header, whose height changes as it wraps
  const topbar = document.querySelector('.topbar');
  const setHeaderH = () => document.documentElement.style.setProperty('--header-h', topbar.offsetHeight + 'px');
  if (window.ResizeObserver) new ResizeObserver(setHeaderH).observe(topbar);
  setHeaderH();

  initLayers();
  showPhase('idle', '', 'no mission');
  loadArena();
  loadPolicyAndDefaults();
  refreshFleet();
  refreshPreflight();
  refreshMissions();
  refreshRecordings();
  refreshCampaign();
  connectLive();
  setInterval(refreshFleet, 1000);
  setInterval(refreshPreflight, 2000);
  setInterval(refreshMissions, 2000);
  setInterval(refreshRecordings, 5000);
  setInterval(refreshCampaign, 2000);
})();
