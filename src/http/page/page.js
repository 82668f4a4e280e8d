// deeptrack live map (served by src/http/page.rs). Reads /v1/map, /v1/status, /v1/predictions and
// the prediction stream with the read token given as /#token=...; draws the lanes, every predicted
// vehicle with its path and 95 % ellipses at 1..5 s (fading with the horizon), the vehicles not
// predicted and why, and a clicked vehicle's details and recent trail.
// Vehicle ids come from clients: they are written with textContent and attributes only.
'use strict';

const NS = 'http://www.w3.org/2000/svg';
const CHI2_95 = 5.991; // chi-square quantile, 2 degrees of freedom, 95 %
const HORIZONS = [4, 9, 14, 19, 24]; // point indices of 1..5 s at 5 Hz
const TRAIL = 15; // positions kept per vehicle: 3 s of ticks
const MODELS = new Set(['network', 'cv', 'decay']);

const token = (() => {
  const given = new URLSearchParams(location.hash.slice(1)).get('token');
  if (given) {
    sessionStorage.setItem('deeptrack_token', given);
    history.replaceState(null, '', location.pathname);
  }
  return sessionStorage.getItem('deeptrack_token');
})();
const headers = token ? { Authorization: 'Bearer ' + token } : {};

const $ = (id) => document.getElementById(id);
const svg = $('map');
const st = {
  frame: 'road', map: null, tick: null, trails: new Map(), selected: null,
  view: null, exag: 1, pending: null, drawn: false,
};

function el(name, attrs, parent) {
  const e = document.createElementNS(NS, name);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, String(v));
  if (parent) parent.appendChild(e);
  return e;
}

function clear(node) {
  while (node.firstChild) node.removeChild(node.firstChild);
}

function say(text) {
  const m = $('message');
  m.textContent = text || '';
  m.hidden = !text;
}

async function getJSON(path) {
  const r = await fetch(path, { headers });
  if (!r.ok) {
    let why = r.status + ' ' + r.statusText;
    try {
      const b = await r.json();
      why = b.code + ': ' + b.reason;
    } catch (_) { /* not JSON */ }
    throw new Error(path + ' answered ' + why);
  }
  return r.json();
}

// --- geometry: world (road x/y or site e/n) to screen units, and covariances with them ---

function project(x, y, m) {
  if (st.frame === 'site' && m) return [m.e, -m.n];
  return [y, x * st.exag];
}

function pointPos(p) {
  return project(p.x, p.y, p.map);
}

function startPos(p) {
  return project(p.x0, p.y0, p.map0);
}

/** The 2x2 covariance of a point in screen units: [uu, vv, uv]. */
function covariance(p) {
  if (st.frame === 'site' && p.map) {
    const m = p.map;
    return [m.sigma_e ** 2, m.sigma_n ** 2, -m.rho * m.sigma_e * m.sigma_n];
  }
  const k = st.exag;
  return [p.sigma_y ** 2, (k * p.sigma_x) ** 2, k * p.rho * p.sigma_x * p.sigma_y];
}

/** Semi-axes of the 95 % ellipse and its angle in degrees. */
function ellipse([a, c, b]) {
  const mid = (a + c) / 2;
  const r = Math.sqrt(((a - c) / 2) ** 2 + b * b);
  const l1 = Math.max(mid + r, 0);
  const l2 = Math.max(mid - r, 0);
  const angle = (0.5 * Math.atan2(2 * b, a - c) * 180) / Math.PI;
  return [Math.sqrt(CHI2_95 * l1), Math.sqrt(CHI2_95 * l2), angle];
}

// --- view: fit the lanes and vehicles, zoom with the wheel, pan by dragging ---

function bounds(tick) {
  const us = [];
  const vs = [];
  const add = ([u, v]) => {
    if (Number.isFinite(u) && Number.isFinite(v)) { us.push(u); vs.push(v); }
  };
  if (st.frame === 'site') {
    for (const c of st.map.carriageways) for (const e of c.edges) for (const [x, y] of e) add([x, -y]);
  }
  for (const p of tick ? tick.predictions : []) {
    add(startPos(p));
    add(pointPos(p.points[p.points.length - 1]));
  }
  if (!us.length) return null;
  return [Math.min(...us), Math.max(...us), Math.min(...vs), Math.max(...vs)];
}

function fit() {
  const rect = svg.getBoundingClientRect();
  const aspect = rect.height > 0 && rect.width > 0 ? rect.height / rect.width : 0.5;
  if (st.frame === 'road') {
    st.exag = 1;
    const edges = st.map.lane_edges_m;
    const width = edges[edges.length - 1] - edges[0];
    const b = bounds(st.tick) || [0, 200, 0, width];
    const span = Math.max(b[1] - b[0], 50) * 1.06;
    // the road across a third of the pane: lateral distances are drawn larger than longitudinal
    st.exag = Math.max(1, (0.35 * span * aspect) / width);
    const mid = ((edges[0] + edges[edges.length - 1]) / 2) * st.exag;
    setView([b[0] - 0.03 * span, mid - (span * aspect) / 2, span, span * aspect]);
  } else {
    const b = bounds(st.tick);
    if (!b) return;
    const w = Math.max(b[1] - b[0], 50) * 1.1;
    const h = Math.max(b[3] - b[2], 50) * 1.1;
    const [vw, vh] = w * aspect > h ? [w, w * aspect] : [h / aspect, h];
    setView([(b[0] + b[1]) / 2 - vw / 2, (b[2] + b[3]) / 2 - vh / 2, vw, vh]);
  }
  draw();
}

function setView(v) {
  st.view = v;
  svg.setAttribute('viewBox', v.map((x) => x.toFixed(2)).join(' '));
}

function screenToWorld(evt) {
  const r = svg.getBoundingClientRect();
  const [x, y, w, h] = st.view;
  const s = Math.max(w / r.width, h / r.height);
  return [x + (evt.clientX - r.left) * s, y + (evt.clientY - r.top) * s, s];
}

svg.addEventListener('wheel', (evt) => {
  if (!st.view) return;
  evt.preventDefault();
  const [wx, wy] = screenToWorld(evt);
  const f = evt.deltaY > 0 ? 1.2 : 1 / 1.2;
  const [x, y, w, h] = st.view;
  setView([wx - (wx - x) * f, wy - (wy - y) * f, w * f, h * f]);
  draw();
}, { passive: false });

let drag = null;
svg.addEventListener('pointerdown', (evt) => { if (st.view) drag = screenToWorld(evt); });
window.addEventListener('pointerup', () => { drag = null; });
svg.addEventListener('pointermove', (evt) => {
  if (!drag) return;
  const [wx, wy] = screenToWorld(evt);
  const [x, y, w, h] = st.view;
  setView([x - (wx - drag[0]), y - (wy - drag[1]), w, h]);
});
$('fit').addEventListener('click', fit);

// --- drawing ---

function drawLanes() {
  const g = $('lanes');
  clear(g);
  const cls = (i, n) => 'lane ' + (i === 0 || i === n - 1 ? 'edge' : 'inner');
  if (st.frame === 'road') {
    const edges = st.map.lane_edges_m;
    const [x, , w] = st.view;
    edges.forEach((d, i) => {
      const v = d * st.exag;
      el('line', { class: cls(i, edges.length), x1: x - w, x2: x + 2 * w, y1: v, y2: v }, g);
    });
    return;
  }
  for (const c of st.map.carriageways) {
    const cg = el('g', { class: 'carriageway', 'data-name': c.name }, g);
    c.edges.forEach((e, i) => {
      const pts = e.map(([x, y]) => x.toFixed(2) + ',' + (-y).toFixed(2)).join(' ');
      el('polyline', { class: cls(i, c.edges.length), points: pts }, cg);
    });
  }
}

function drawVehicle(parent, p, dot) {
  const model = MODELS.has(p.model) ? p.model : 'network';
  const g = el('g', {
    class: 'vehicle ' + model + (p.id === st.selected ? ' selected' : ''),
    'data-id': p.id,
    'data-model': model,
  }, parent);
  el('title', {}, g).textContent = p.id + ' (' + model + ')';
  const pts = [startPos(p), ...p.points.map(pointPos)];
  el('polyline', { class: 'path', points: pts.map((q) => q[0].toFixed(2) + ',' + q[1].toFixed(2)).join(' ') }, g);
  HORIZONS.forEach((k, i) => {
    const q = p.points[k];
    if (!q) return;
    const [cx, cy] = pointPos(q);
    const [rx, ry, angle] = ellipse(covariance(q));
    el('ellipse', {
      class: 'e95', 'data-h': i + 1, cx: cx.toFixed(2), cy: cy.toFixed(2),
      rx: rx.toFixed(2), ry: ry.toFixed(2),
      transform: 'rotate(' + angle.toFixed(1) + ' ' + cx.toFixed(2) + ' ' + cy.toFixed(2) + ')',
      'fill-opacity': (0.22 - 0.04 * i).toFixed(2), 'stroke-opacity': (0.8 - 0.14 * i).toFixed(2),
    }, g);
  });
  el('circle', { class: 'now', cx: pts[0][0].toFixed(2), cy: pts[0][1].toFixed(2), r: dot }, g);
  g.addEventListener('click', (evt) => { evt.stopPropagation(); select(p.id); });
}

function drawTrail() {
  const g = $('trails');
  clear(g);
  const trail = st.selected && st.trails.get(st.selected);
  if (!trail || trail.length < 2) return;
  const pts = trail.map((q) => q[0].toFixed(2) + ',' + q[1].toFixed(2)).join(' ');
  el('polyline', { class: 'trail', points: pts }, g);
}

function drawNotPredicted(tick) {
  const ul = $('not-predicted');
  clear(ul);
  for (const n of tick.not_predicted) {
    const li = document.createElement('li');
    li.dataset.id = n.id;
    li.textContent = n.id;
    const r = document.createElement('span');
    r.className = 'reason';
    r.textContent = n.reason;
    li.appendChild(r);
    ul.appendChild(li);
  }
  $('np-count').textContent = '(' + tick.not_predicted.length + ')';
}

const SEVERITIES = new Set(['critical', 'warning', 'info']);

/** The tick's alerts (those not cleared): a ring around each of its vehicles drawn now, a line
 * joining them, and a list entry (click: the alert's first vehicle). */
function drawAlerts(tick, dot) {
  const g = $('alerts');
  clear(g);
  const ul = $('alerts-list');
  clear(ul);
  const alerts = (tick.alerts || []).filter((a) => a.state !== 'cleared');
  const at = new Map(tick.predictions.map((p) => [p.id, startPos(p)]));
  for (const a of alerts) {
    const sev = SEVERITIES.has(a.severity) ? a.severity : 'info';
    const ag = el('g', { class: 'alert ' + sev, 'data-alert': a.id, 'data-kind': a.kind }, g);
    const pts = a.vehicles.map((id) => at.get(id)).filter(Boolean);
    if (pts.length > 1) {
      el('polyline', { class: 'link', points: pts.map((q) => q[0].toFixed(2) + ',' + q[1].toFixed(2)).join(' ') }, ag);
    }
    for (const q of pts) el('circle', { class: 'ring', cx: q[0].toFixed(2), cy: q[1].toFixed(2), r: 4 * dot }, ag);
    const li = document.createElement('li');
    li.className = sev;
    li.dataset.alert = a.id;
    const kind = document.createElement('span');
    kind.className = 'kind';
    kind.textContent = a.kind.replaceAll('_', ' ');
    const when = a.time_to_event_s > 0 ? 'in ' + fmt(a.time_to_event_s, 1) + ' s' : 'now';
    const what = fmt(100 * a.probability, 0) + ' % ' + when + ': ' + a.vehicles.join(', ') + (a.zone ? ' → ' + a.zone : '');
    li.append(kind, document.createTextNode(what));
    if (a.vehicles.length) li.addEventListener('click', () => select(a.vehicles[0]));
    ul.appendChild(li);
  }
  $('al-count').textContent = '(' + alerts.length + ')';
}

function draw() {
  if (!st.map || !st.view || !st.tick) return;
  drawLanes();
  const g = $('vehicles');
  clear(g);
  const dot = (st.view[2] / 250).toFixed(2);
  for (const p of st.tick.predictions) drawVehicle(g, p, dot);
  drawTrail();
  drawAlerts(st.tick, Number(dot));
  drawNotPredicted(st.tick);
  document.body.dataset.tick = st.tick.tick;
  st.drawn = true;
}

function remember(tick) {
  const seen = new Set();
  for (const p of tick.predictions) {
    seen.add(p.id);
    const t = st.trails.get(p.id) || [];
    t.push(startPos(p));
    if (t.length > TRAIL) t.shift();
    st.trails.set(p.id, t);
  }
  for (const id of st.trails.keys()) if (!seen.has(id)) st.trails.delete(id);
}

function show(tick) {
  st.tick = tick;
  remember(tick);
  if (!st.drawn) fit(); else draw();
  $('s-tick').textContent = tick.tick;
  $('s-clock').textContent = tick.t0.toFixed(1) + ' s';
  $('s-vehicles').textContent = tick.predictions.length + ' predicted / ' + tick.tracked + ' tracked';
  if (st.selected) details(st.selected, false);
}

// --- details of the selected vehicle ---

function row(dl, name, value) {
  const dt = document.createElement('dt');
  dt.textContent = name;
  const dd = document.createElement('dd');
  dd.textContent = value;
  dl.append(dt, dd);
}

const fmt = (x, d = 2) => (x === null || x === undefined ? '–' : Number(x).toFixed(d));

async function details(id, fetchTrack) {
  const p = st.tick && st.tick.predictions.find((q) => q.id === id);
  const dl = $('details-list');
  clear(dl);
  row(dl, 'id', id);
  if (p) {
    const last = p.points[p.points.length - 1];
    row(dl, 'model', p.model);
    row(dl, 'now', 'x ' + fmt(p.x0) + ' m, y ' + fmt(p.y0) + ' m' + (p.carriageway ? ' (' + p.carriageway + ')' : ''));
    row(dl, 'in 5 s', 'x ' + fmt(last.x) + ' ± ' + fmt(last.sigma_x) + ', y ' + fmt(last.y) + ' ± ' + fmt(last.sigma_y) + ' m');
    const trail = st.trails.get(id) || [];
    row(dl, 'history', trail.length + ' ticks drawn (dotted)');
    if (p.coasted_s) row(dl, 'coasted', fmt(p.coasted_s, 1) + ' s');
  } else {
    const n = st.tick && st.tick.not_predicted.find((q) => q.id === id);
    row(dl, 'predicted', n ? 'no: ' + n.reason : 'no longer in the tick');
  }
  $('details').querySelector('.hint').hidden = true;
  if (!fetchTrack) return;
  try {
    const path = '/v1/vehicles/' + id.split('/').map(encodeURIComponent).join('/');
    const v = await getJSON(path);
    const t = v.track;
    if (t) {
      st.track = t;
      row(dl, 'samples', t.samples + ' over ' + fmt(t.buffered_s, 1) + ' s');
      if (t.last) row(dl, 'last sample', 't ' + fmt(t.last.t) + ' s, lane ' + t.last.lane);
      row(dl, 'source', t.source || '(local)');
      if (t.class) row(dl, 'class', t.class);
      if (t.length) row(dl, 'length', fmt(t.length, 1) + ' m');
    }
    if (v.not_predicted_reason) row(dl, 'reason', v.not_predicted_reason);
  } catch (e) {
    row(dl, 'track', e.message);
  }
}

function select(id) {
  st.selected = id;
  draw();
  details(id, true);
}

// --- status strip, stream ---

function setConn(on, text) {
  const c = $('s-conn');
  c.className = 'conn ' + (on ? 'on' : 'off');
  c.textContent = text || (on ? 'live' : 'disconnected');
}

function showStatus(s) {
  const ms = s.last_tick_duration_s;
  $('s-latency').textContent = ms === null || ms === undefined ? '–' : (ms * 1000).toFixed(1) + ' ms';
  $('s-drops').textContent = s.stream_dropped_messages;
  $('s-model').textContent = s.model_version;
  if (s.clock_s === null) $('s-clock').textContent = 'waiting for updates';
}

async function pollStatus() {
  try {
    showStatus(await getJSON('/v1/status'));
  } catch (e) {
    setConn(false, 'status: ' + e.message);
  }
}

let backoff = 500;
function connect() {
  const u = new URL('/v1/predictions/stream', location.href);
  u.protocol = location.protocol === 'https:' ? 'wss:' : 'ws:';
  if (token) u.searchParams.set('access_token', token);
  const ws = new WebSocket(u);
  ws.onopen = () => { setConn(true); backoff = 500; };
  ws.onmessage = (m) => {
    // at most one drawing a frame: a fast replay coalesces into the latest tick
    const first = st.pending === null;
    st.pending = m.data;
    if (first) {
      requestAnimationFrame(() => {
        const text = st.pending;
        st.pending = null;
        try { show(JSON.parse(text)); } catch (e) { say('bad tick: ' + e.message); }
      });
    }
  };
  ws.onclose = () => {
    setConn(false);
    setTimeout(connect, backoff);
    backoff = Math.min(backoff * 2, 10000);
  };
}

async function start() {
  try {
    const [map, status, tick] = await Promise.all([
      getJSON('/v1/map'), getJSON('/v1/status'), getJSON('/v1/predictions'),
    ]);
    st.map = map;
    st.frame = map.frame;
    showStatus(status);
    show(tick);
  } catch (e) {
    setConn(false, 'no data');
    say(e.message + (token ? '' : '. With tokens, open this page as /#token=<a read token>.'));
    return;
  }
  connect();
  setInterval(pollStatus, 1000);
}

svg.addEventListener('click', () => { st.selected = null; draw(); });
start();
