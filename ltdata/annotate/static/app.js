// ltdata annotate / view: one page over the API of ltdata/annotate/app.py. No framework, no build step.
'use strict';
const $ = id => document.getElementById(id);
const S = {
  session: null, episodes: [], ep: null, steps: null, items: [], n: 0, cur: 0, playing: false,
  draft: {start: null, end: null}, selected: null, annotate: false, maxAction: 1e-9,
};

// ---------------------------------------------------------------- API
async function api(path, body) {
  const opt = body === undefined ? {} :
    {method: 'POST', body: JSON.stringify(body), headers: {'Content-Type': 'application/json'}};
  const r = await fetch('/api/' + path, opt);
  const j = await r.json();
  if (!r.ok) throw new Error(j.error || r.statusText);
  return j;
}
function say(text, error) {
  const s = $('status'); s.textContent = text; s.className = error ? 'error' : '';
}
const fmtTime = s => { const m = Math.floor(s / 60); return m + ':' + (s - 60 * m).toFixed(2).padStart(5, '0'); };
const esc = t => String(t).replace(/[&<>"]/g, c => ({'&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;'}[c]));

// ---------------------------------------------------------------- positions: video frames (annotate) or steps (view)
const framesMode = () => S.annotate;
function frameOf(pos) { return framesMode() ? pos : S.steps.frame[pos]; }
function timeOf(pos) { return framesMode() ? S.ep.video_ms[pos] / 1000 : S.steps.t_s[pos]; }
function rate() {
  if (framesMode()) return S.ep.fps;
  const t = S.steps.t_s; return t.length > 1 ? (t.length - 1) / Math.max(t[t.length - 1] - t[0], 1e-6) : 5;
}

// ---------------------------------------------------------------- the list
function horizonBars(p) {
  const q = S.session.quota;
  const bar = (n, of, cls) => `<span class="bar ${cls}" title="${cls} ${n}/${of}">` +
    `<i style="width:${Math.min(100, 100 * n / of)}%"></i></span>`;
  const mine = p[S.session.annotator] || {short: 0, medium: 0, long: 0};
  const others = Object.entries(p).filter(([a]) => a !== S.session.annotator)
    .map(([a, c]) => `${esc(a)} ${c.short}+${c.medium}`).join(', ');
  return `S ${mine.short}/${q.short_quota} ${bar(mine.short, q.short_quota, 'short')}` +
    `M ${mine.medium}/${q.medium_quota} ${bar(mine.medium, q.medium_quota, 'medium')}` +
    (others ? `<div class="others">${others}</div>` : '');
}
async function loadList() {
  S.episodes = await api('episodes');
  const body = $('episodes').querySelector('tbody');
  body.innerHTML = S.episodes.map(e => `<tr data-id="${esc(e.id)}"><td>${esc(e.id)}</td>` +
    `<td>${fmtTime(e.duration_s)}</td><td class="instr" title="${esc(e.instruction)}">${esc(e.instruction)}` +
    `${e.segments ? ' (' + e.segments + ' seg.)' : ''}</td>` +
    `<td class="prog">${S.annotate ? horizonBars(e.progress) : e.n_steps + ' steps'}</td></tr>`).join('');
  body.querySelectorAll('tr').forEach(tr => tr.onclick = () => openEpisode(tr.dataset.id, 0));
  markCurrentRow();
}
function markCurrentRow() {
  document.querySelectorAll('#episodes tbody tr')
    .forEach(tr => tr.classList.toggle('current', S.ep && tr.dataset.id === S.ep.id));
}

// ---------------------------------------------------------------- one episode
let opening = 0;
async function openEpisode(id, pos) {  // the last episode asked for wins, however the answers interleave
  stop();
  const mine = ++opening;
  $('player').dataset.ready = '';
  const ep = await api('episodes/' + encodeURIComponent(id));
  const steps = S.annotate ? null : await api(`episodes/${encodeURIComponent(id)}/steps`);
  if (mine !== opening) return;
  S.ep = ep; S.steps = steps;
  S.n = S.annotate ? S.ep.n_frames : S.steps.t_s.length;
  S.selected = null; S.draft = {start: null, end: null};
  $('player').hidden = false; $('side').hidden = false;
  $('ep-title').textContent =
    `${id}  ·  ${fmtTime(S.ep.duration_s)}  ·  ${S.ep.n_frames} frames  ·  ${S.ep.n_steps} steps`;
  $('frame').dataset.frame = '-1';
  S.items = []; S.labels = [];
  // the position is set before the labels appear: a label clicked (or a key pressed) as soon as they are
  // on screen is never overridden by this episode's opening position
  if (S.annotate) { show(Math.min(pos || 0, S.n - 1)); await refreshLabels(); } else { await loadViewData(id); }
  if (mine !== opening) return;
  markCurrentRow();
  if (!S.annotate) show(Math.min(pos || 0, S.n - 1));
  videoStatus();
  $('player').dataset.ready = id;
}
let hashTimer = null;
function saveHash() {  // debounced: browsers throttle history updates
  clearTimeout(hashTimer);
  hashTimer = setTimeout(() => S.ep &&
    history.replaceState(null, '', `#episode=${encodeURIComponent(S.ep.id)}&pos=${S.cur}`), 250);
}
function videoStatus() {
  const v = (S.ep && S.ep.video) || {};
  $('video').textContent = v.serving === 'proxy' ? 'fast seek' : v.building != null ?
    `preparing fast seek ${Math.round(100 * v.building)}%` : v.failed ? 'no fast seek: ' + v.failed : '';
}

// ---------------------------------------------------------------- frames: one request at a time, the latest wins
// A failed request (a busy server, a proxy swapped in mid-seek) is tried again, up to 3 times, unless a newer
// frame is wanted by then; only then does the player say so. The frame on screen never lags the position.
let wanted = -1, loading = false, failures = 0;
function requestFrame() {
  const img = $('frame');
  if (loading || wanted < 0 || +img.dataset.frame === wanted) return;
  loading = true;
  const k = wanted, url = `/api/episodes/${encodeURIComponent(S.ep.id)}/frames/${k}.jpg`;
  const probe = new Image();
  probe.onload = () => {
    img.src = probe.src; img.dataset.frame = String(k); loading = false; failures = 0; drawOverlay(); requestFrame();
  };
  probe.onerror = () => {
    loading = false;
    if (wanted !== k) { failures = 0; requestFrame(); return; }
    if (++failures <= 3) { setTimeout(requestFrame, 200 * failures); return; }
    failures = 0; say(`frame ${k} could not be loaded`, true);
  };
  probe.src = url;
}
function show(pos) {
  if (!S.ep || S.n === 0) return;
  S.cur = Math.max(0, Math.min(S.n - 1, pos));
  wanted = frameOf(S.cur);
  requestFrame();
  const t = timeOf(S.cur);
  $('pos').textContent = framesMode() ? `frame ${S.cur} / ${S.n - 1}  ${fmtTime(t)}` :
    `step ${S.cur} / ${S.n - 1}  ${fmtTime(t)}  (frame ${wanted})`;
  drawTimeline(); drawPlots(); stepInfo(); saveHash();
}

// ---------------------------------------------------------------- playback
let playFrom = null;
function play() {
  if (S.cur >= S.n - 1) S.cur = 0;
  S.playing = true; $('b-play').innerHTML = '||';
  playFrom = {t: performance.now(), pos: S.cur};
  requestAnimationFrame(tick);
}
function stop() { S.playing = false; $('b-play').innerHTML = '&#x25B6;'; }
function tick() {
  if (!S.playing) return;
  const p = playFrom.pos + Math.floor((performance.now() - playFrom.t) / 1000 * rate());
  if (p >= S.n - 1) { show(S.n - 1); stop(); return; }
  if (p !== S.cur) show(p);
  requestAnimationFrame(tick);
}
const toggle = () => (S.playing ? stop() : play());
const stepBy = d => { stop(); show(S.cur + d); };
const second = () => Math.max(1, Math.round(rate()));

// ---------------------------------------------------------------- timeline
const LANE = 16, AXIS = 18;
function hue(name) { let h = 0; for (const c of name) h = (h * 31 + c.charCodeAt(0)) % 360; return h; }
function lanes(items) {
  const ends = [];
  return items.map(it => {
    let lane = ends.findIndex(e => e < it.start);
    if (lane < 0) { lane = ends.length; ends.push(it.end); } else ends[lane] = it.end;
    return lane;
  });
}
function drawTimeline() {
  const c = $('timeline'), items = [...S.items].sort((a, b) => a.start - b.start || a.end - b.end);
  const lane = lanes(items), nl = Math.max(1, ...lane.map(l => l + 1));
  const w = c.clientWidth, h = AXIS + nl * LANE + 8;
  if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
  const g = c.getContext('2d'), x = p => (p / Math.max(1, S.n - 1)) * (w - 2) + 1;
  g.clearRect(0, 0, w, h);
  g.fillStyle = '#888'; g.font = '10px sans-serif';
  const total = timeOf(S.n - 1) || 1, stepS = [1, 2, 5, 10, 15, 30, 60, 120, 300].find(s => total / s < w / 60) || 600;
  for (let s = 0; s <= total; s += stepS) {
    const p = posAtTime(s); g.fillRect(x(p), 0, 1, 5); g.fillText(fmtTime(s).replace(/\.00$/, ''), x(p) + 2, 12);
  }
  S.hit = [];
  items.forEach((it, i) => {
    const y = AXIS + lane[i] * LANE, x0 = x(it.start), x1 = Math.max(x(it.end), x0 + 3);
    g.fillStyle = `hsla(${hue(it.annotator)},55%,${it.mine ? 50 : 70}%,0.85)`;
    g.fillRect(x0, y, x1 - x0, LANE - 3);
    if (it.id === S.selected) { g.strokeStyle = '#000'; g.lineWidth = 2; g.strokeRect(x0, y, x1 - x0, LANE - 3); }
    g.fillStyle = '#fff'; g.save(); g.beginPath(); g.rect(x0, y, x1 - x0, LANE - 3); g.clip();
    g.fillText(it.text, x0 + 3, y + 10); g.restore();
    S.hit.push({x0, x1, y0: y, y1: y + LANE - 3, it});
  });
  const d = S.draft;
  if (d.start != null) {
    const x0 = x(d.start), x1 = d.end != null ? x(d.end) : x(S.cur);
    g.fillStyle = 'rgba(255,200,0,0.25)'; g.fillRect(Math.min(x0, x1), AXIS - 4, Math.abs(x1 - x0), h - AXIS + 4);
    g.fillStyle = '#2a2'; g.fillRect(x0 - 1, AXIS - 6, 2, h);
    if (d.end != null) { g.fillStyle = '#c22'; g.fillRect(x1 - 1, AXIS - 6, 2, h); }
  }
  g.fillStyle = '#e00'; g.fillRect(x(S.cur) - 1, 0, 2, h);
}
function posAtTime(s) {
  let lo = 0, hi = S.n - 1;
  while (lo < hi) { const m = (lo + hi + 1) >> 1; if (timeOf(m) <= s) lo = m; else hi = m - 1; }
  return lo;
}
function timelineEvent(e, drag) {
  const c = $('timeline'), r = c.getBoundingClientRect(), px = e.clientX - r.left, py = e.clientY - r.top;
  if (!drag) {
    const hit = S.hit.find(b => px >= b.x0 && px <= b.x1 && py >= b.y0 && py <= b.y1);
    if (hit) { select(hit.it.id); return; }
  }
  stop(); show(Math.round((px - 1) / (c.width - 2) * (S.n - 1)));
}

// ---------------------------------------------------------------- annotate: labels, marks, quota
async function refreshLabels(labels) {
  const all = labels || await api(`episodes/${encodeURIComponent(S.ep.id)}/labels`);
  S.labels = all;
  S.items = all.map(l => ({id: l.label_id, start: l.start_frame, end: l.end_frame, text: l.instruction,
    annotator: l.annotator, mine: l.mine}));
  if (S.selected && !all.some(l => l.label_id === S.selected)) S.selected = null;
  renderLabels(); drawTimeline();
}
function renderLabels() {
  const q = S.session.quota, mine = S.labels.filter(l => l.mine);
  const count = h => mine.filter(l => l.horizon === h).length;
  const row = (h, of) => `<div>${h} horizon: <b>${count(h)}</b> / ${of} <span class="bar ${h}">` +
    `<i style="width:${Math.min(100, 100 * count(h) / of)}%"></i></span></div>`;
  $('quota').innerHTML = row('short', q.short_quota) + row('medium', q.medium_quota) +
    `<div class="others">short: up to ${q.short_max_s} s, medium: up to ${q.medium_max_s} s; ` +
    `longer ones count for neither (${count('long')})</div>`;
  const body = $('labels').querySelector('tbody');
  body.innerHTML = [...S.labels].sort((a, b) => a.start_frame - b.start_frame).map(l =>
    `<tr data-id="${esc(l.label_id)}" class="${l.mine ? 'mine' : ''} ${l.label_id === S.selected ? 'selected' : ''}">` +
    `<td>${l.start_frame}&ndash;${l.end_frame}</td><td>${l.duration_s.toFixed(1)}</td>` +
    `<td class="h-${l.horizon}">${l.horizon}</td><td>${esc(l.annotator)}</td>` +
    `<td>${esc(l.instruction)}<div class="stored">${esc(l.cleaned)}</div></td></tr>`).join('');
  body.querySelectorAll('tr.mine').forEach(tr => tr.onclick = () => select(tr.dataset.id));
  $('b-delete').disabled = !S.selected;
  updateMarks();
}
function selectedLabel() { return S.labels && S.labels.find(l => l.label_id === S.selected); }
function select(id) {
  const l = S.labels && S.labels.find(x => x.label_id === id);
  if (!S.annotate || !l || !l.mine) { if (l) { stop(); show(l.start_frame); } return; }
  S.selected = id; S.draft = {start: l.start_frame, end: l.end_frame};
  $('command').value = l.instruction; preview();
  stop(); show(l.start_frame); renderLabels();
}
function deselect() {
  S.selected = null; S.draft = {start: null, end: null}; $('command').value = '';
  preview(); renderLabels(); drawTimeline();
}
function horizonOf(start, end) {
  const s = (S.ep.video_ms[end] - S.ep.video_ms[start]) / 1000, q = S.session.quota;
  return [s, s <= q.short_max_s ? 'short' : s <= q.medium_max_s ? 'medium' : 'long'];
}
function updateMarks() {
  const d = S.draft;
  $('mark-start').textContent = d.start == null ? '-' : d.start;
  $('mark-end').textContent = d.end == null ? '-' : d.end;
  if (d.start != null && d.end != null) {
    const [s, h] = horizonOf(d.start, d.end);
    $('draft-horizon').innerHTML = `${s.toFixed(2)} s: counts as <b class="h-${h}">${h}</b>`;
  } else $('draft-horizon').textContent = '';
  $('b-save').textContent = S.selected ? 'save changes (Enter)' : 'add label (Enter)';
}
async function putLabel(fields) {
  try {
    const r = await api(`episodes/${encodeURIComponent(S.ep.id)}/labels`, fields);
    say('saved ' + new Date().toLocaleTimeString());
    await refreshLabels(r.labels);
    loadList();
    return true;
  } catch (err) { say(err.message, true); return false; }
}
async function markStart() {
  const l = selectedLabel();
  if (l) {
    if (S.cur >= l.end_frame) { say('start must be before the end mark', true); return; }
    S.draft.start = S.cur;
    await putLabel({label_id: l.label_id, start_frame: S.cur, end_frame: l.end_frame, instruction: l.instruction});
  } else {
    S.draft = {start: S.cur, end: S.draft.end != null && S.draft.end > S.cur ? S.draft.end : null};
  }
  updateMarks(); drawTimeline();
}
async function markEnd() {
  const l = selectedLabel(), d = S.draft;
  if (d.start == null) { say('mark the start first ( [ )', true); return; }
  if (S.cur <= d.start) { say('the end must come after the start', true); return; }
  d.end = S.cur;
  if (l) {
    await putLabel({label_id: l.label_id, start_frame: l.start_frame, end_frame: S.cur, instruction: l.instruction});
  }
  updateMarks(); drawTimeline();
  if (!l) $('command').focus();
}
async function commit() {
  const d = S.draft, text = $('command').value, l = selectedLabel();
  if (d.start == null || d.end == null) { say('mark start ( [ ) and end ( ] ) first', true); return; }
  const ok = await putLabel({label_id: l ? l.label_id : undefined, start_frame: d.start, end_frame: d.end,
    instruction: text});
  if (ok) { $('command').blur(); deselect(); }
}
async function deleteSelected() {
  const l = selectedLabel();
  if (!l) return;
  try {
    const r = await api(`episodes/${encodeURIComponent(S.ep.id)}/labels/delete`, {label_id: l.label_id});
    say('deleted'); deselect(); await refreshLabels(r.labels); loadList();
  } catch (err) { say(err.message, true); }
}
let previewTimer = null, autosaveTimer = null;
function preview() {
  clearTimeout(previewTimer);
  const text = $('command').value;
  if (!text) { $('cleaned').textContent = ''; $('text-problem').textContent = ''; return; }
  previewTimer = setTimeout(async () => {
    const r = await api('clean', {text});
    if ($('command').value !== text) return;  // typed on (or cleared) meanwhile: a newer preview follows
    $('cleaned').textContent = r.cleaned; $('text-problem').textContent = r.problem;
  }, 120);
}
function autosaveText() {  // an edit of one's own label is saved when typing pauses
  clearTimeout(autosaveTimer);
  const l = selectedLabel();
  if (!l) return;
  autosaveTimer = setTimeout(() => {
    const text = $('command').value;
    if (text && text !== l.instruction && S.selected === l.label_id)
      putLabel({label_id: l.label_id, start_frame: l.start_frame, end_frame: l.end_frame, instruction: text});
  }, 700);
}

// ---------------------------------------------------------------- view: action arrow, plots, sync decisions
async function loadViewData(id) {
  const a = S.steps.action;
  S.maxAction = Math.max(1e-9, ...a.map(v => Math.hypot(v[0], v[1])));
  const segs = await api(`episodes/${encodeURIComponent(id)}/segments`);
  S.items = segs.map(s => ({id: s.label_id, start: s.start_pos, end: s.end_pos, text: s.instruction,
    annotator: s.annotator || '', mine: false}));
  $('plots').hidden = false;
  const sync = S.session.kind === 'store' ? await api(`episodes/${encodeURIComponent(id)}/sync`) : null;
  $('sync').innerHTML = sync ? syncTable(sync, id) : '<p>LeRobot dataset: no sync decisions recorded.</p>';
}
function syncTable(s, id) {
  const lat = s.latency || {}, c = s.clock || {}, n = s.counts || {}, m = s.margin_ms;
  const row = (k, v) => `<tr><td>${k}</td><td>${v}</td></tr>`;
  const ms = (v, d) => (1000 * (v || 0)).toFixed(d);
  const err = lat.estimate_stderr_s ?? lat.stderr_s;
  const est = (lat.estimate_s != null ? ` (estimate ${ms(lat.estimate_s, 1)} &plusmn; ${ms(err, 1)} ms)` : '') +
    (lat.why ? `<div class="others">${esc(lat.why)}</div>` : '');
  let html = '<h3>sync decisions</h3><table>' +
    row('camera', esc(s.camera)) +
    row('latency used', `<b>${(1000 * lat.latency_s).toFixed(1)} ms</b>, source: <b>${esc(lat.method)}</b>${est}`) +
    row('frame clock', `${(c.fps || 0).toFixed(3)} fps from ${esc(c.source || '?')}, residual ` +
      `${(c.residual_std_ms || 0).toFixed(2)} ms std / ${(c.residual_max_ms || 0).toFixed(2)} max, ` +
      `${c.dropped_frames ?? '?'} dropped frames`) +
    row('frame choice', `tolerance ${s.frame_tolerance_ms} ms; margin min ${m.min} / p5 ${m.p05} / ` +
      `median ${m.median} ms`) +
    row('steps', `${n.steps} of ${n.grid_ticks} grid ticks in ${n.runs} run(s); ` +
      `<b>${n.dropped_steps}</b> dropped tick(s)`) + '</table>';
  const why = r => `${esc(r.record)}: ${esc(r.message)}`;
  if (s.dropped_ticks.length) {
    html += '<h3>dropped ticks</h3><table>' +
      s.dropped_ticks.map(r => row(esc(r.record), `${esc(r.reason)}: ${esc(r.message)}`)).join('') + '</table>';
  }
  html += `<h3>rejects (${s.rejects.length})</h3><table>` +
    (s.rejects.map(r => row(esc(r.stage) + ' ' + esc(r.reason), why(r))).join('') || row('none', '')) + '</table>';
  if (s.qa_png) html += `<img alt="sync QA" src="/api/episodes/${encodeURIComponent(id)}/sync_qa.png">`;
  return html;
}
function stepInfo() {
  if (S.annotate || !S.steps) return;
  const k = S.cur, a = S.steps.action[k] || [0, 0], st = S.steps.state[k] || [0, 0];
  $('step-info').innerHTML = `step ${k} (run ${S.steps.run[k]}, tick ${S.steps.tick[k]}): ` +
    `action (${a[0].toFixed(4)}, ${a[1].toFixed(4)}), state (${st[0].toFixed(4)}, ${st[1].toFixed(4)})` +
    (S.steps.offset_ms.length ? `, frame offset ${S.steps.offset_ms[k]} ms` : '');
}
function drawOverlay() {  // the step's action as an arrow from the frame's centre (image right = +y, down = +x)
  const c = $('overlay'), img = $('frame');
  c.width = c.clientWidth; c.height = c.clientHeight;
  const g = c.getContext('2d'); g.clearRect(0, 0, c.width, c.height);
  if (S.annotate || !S.steps || !img.naturalWidth) return;
  const a = S.steps.action[S.cur] || [0, 0];
  const scale = Math.min(c.width / img.naturalWidth, c.height / img.naturalHeight);
  const w = img.naturalWidth * scale, h = img.naturalHeight * scale, cx = c.width / 2, cy = c.height / 2;
  const len = 0.4 * Math.min(w, h) / S.maxAction, dx = a[1] * len, dy = a[0] * len;
  const L = Math.hypot(dx, dy);
  g.lineCap = 'round';
  for (const [col, wd] of [['#000', 7], ['#ffd400', 4]]) {
    g.strokeStyle = col; g.lineWidth = wd; g.beginPath(); g.moveTo(cx, cy); g.lineTo(cx + dx, cy + dy);
    if (L > 4) {
      const ux = dx / L, uy = dy / L, hl = Math.min(14, L / 2);
      g.moveTo(cx + dx, cy + dy); g.lineTo(cx + dx - hl * (ux - 0.5 * uy), cy + dy - hl * (uy + 0.5 * ux));
      g.moveTo(cx + dx, cy + dy); g.lineTo(cx + dx - hl * (ux + 0.5 * uy), cy + dy - hl * (uy - 0.5 * ux));
    }
    g.stroke();
  }
  g.fillStyle = '#ffd400'; g.beginPath(); g.arc(cx, cy, 4, 0, 7); g.fill();
}
function drawPlot(id, series, names, title) {
  const c = $(id), w = c.clientWidth, h = c.height;
  if (c.width !== w) c.width = w;
  const g = c.getContext('2d'); g.clearRect(0, 0, w, h);
  const flat = series.flat(), lo = Math.min(...flat), hi = Math.max(...flat), span = hi - lo || 1;
  const x = i => 1 + (i / Math.max(1, series.length - 1)) * (w - 2);  // as the timeline
  const y = v => h - 14 - (v - lo) / span * (h - 28);
  g.fillStyle = '#555'; g.font = '10px sans-serif';
  g.fillText(title, 44, 10); g.fillText(hi.toPrecision(3), 2, 16); g.fillText(lo.toPrecision(3), 2, h - 14);
  ['#c0392b', '#2471a3'].forEach((col, d) => {
    g.strokeStyle = col; g.lineWidth = 1.2; g.beginPath();
    series.forEach((v, i) => (i ? g.lineTo(x(i), y(v[d])) : g.moveTo(x(i), y(v[d]))));
    g.stroke(); g.fillStyle = col; g.fillText(names[d] || ['x', 'y'][d], w - 60 + 26 * d, 10);
  });
  g.fillStyle = '#e00'; g.fillRect(x(S.cur) - 1, 12, 2, h - 24);
}
function drawPlots() {
  if (S.annotate || !S.steps || !S.steps.state.length) return;
  drawPlot('plot-state', S.steps.state, S.steps.names.state, 'state (effector xy)');
  if (S.steps.action.length) drawPlot('plot-action', S.steps.action, S.steps.names.action, 'action (delta target)');
}
function plotClick(e) {
  const c = e.currentTarget, r = c.getBoundingClientRect();
  stop(); show(Math.round((e.clientX - r.left - 1) / (c.width - 2) * (S.n - 1)));
}

// ---------------------------------------------------------------- keyboard
const HELP_ANNOTATE = '<kbd>Space</kbd> play/pause · <kbd>&larr;</kbd>/<kbd>&rarr;</kbd> frame · ' +
  '<kbd>Shift</kbd>+arrows second · <kbd>Home</kbd>/<kbd>End</kbd> first/last · <kbd>[</kbd> mark start · ' +
  '<kbd>]</kbd> mark end · <kbd>{</kbd>/<kbd>}</kbd> jump to start/end mark · ' +
  '<kbd>Enter</kbd> type / save · <kbd>Esc</kbd> clear · <kbd>Del</kbd> delete own label · click a bar to edit it';
const HELP_VIEW = '<kbd>Space</kbd> play/pause · <kbd>&larr;</kbd>/<kbd>&rarr;</kbd> step · ' +
  '<kbd>Shift</kbd>+arrows second · ' +
  '<kbd>Home</kbd>/<kbd>End</kbd> first/last · click the timeline or a plot to seek';
function onKey(e) {
  if (!S.ep) return;
  if (e.target.tagName === 'INPUT') {
    if (e.key === 'Enter') { e.preventDefault(); commit(); } else if (e.key === 'Escape') { e.target.blur(); }
    return;
  }
  const k = e.key, d = S.draft;
  const act = {
    ' ': toggle, ArrowRight: () => stepBy(e.shiftKey ? second() : 1),
    ArrowLeft: () => stepBy(e.shiftKey ? -second() : -1),
    Home: () => { stop(); show(0); }, End: () => { stop(); show(S.n - 1); },
  };
  if (S.annotate) Object.assign(act, {
    '[': markStart, ']': markEnd,
    '{': () => d.start != null && (stop(), show(d.start)), '}': () => d.end != null && (stop(), show(d.end)),
    Enter: () => $('command').focus(), Escape: deselect, Delete: deleteSelected,
  });
  if (act[k]) { e.preventDefault(); act[k](); }
}

// ---------------------------------------------------------------- start
async function main() {
  S.session = await api('session');
  S.annotate = S.session.mode === 'annotate';
  $('title').textContent = S.annotate ? 'ltdata annotate' : 'ltdata view';
  $('source').textContent = `${S.session.kind} ${S.session.name}`;
  $('who').textContent = S.annotate ? 'annotator: ' + S.session.annotator : 'read-only';
  $('progress-head').textContent = S.annotate ? 'your labels' : 'steps';
  $('annotate-panel').hidden = !S.annotate; $('view-panel').hidden = S.annotate;
  $('help').innerHTML = S.annotate ? HELP_ANNOTATE : HELP_VIEW;
  document.addEventListener('keydown', onKey);
  $('b-start').onclick = () => { stop(); show(0); }; $('b-end').onclick = () => { stop(); show(S.n - 1); };
  $('b-back').onclick = () => stepBy(-1); $('b-fwd').onclick = () => stepBy(1);
  $('b-back-s').onclick = () => stepBy(-second()); $('b-fwd-s').onclick = () => stepBy(second());
  $('b-play').onclick = toggle;
  $('b-save').onclick = commit; $('b-cancel').onclick = deselect; $('b-delete').onclick = deleteSelected;
  $('command').addEventListener('input', () => { preview(); autosaveText(); });
  let dragging = false;
  $('timeline').onmousedown = e => { dragging = true; timelineEvent(e, false); };
  window.addEventListener('mousemove', e => dragging && timelineEvent(e, true));
  window.addEventListener('mouseup', () => { dragging = false; });
  ['plot-state', 'plot-action'].forEach(id => $(id).onclick = plotClick);
  window.addEventListener('resize', () => { drawTimeline(); drawPlots(); drawOverlay(); });
  window.addEventListener('hashchange', () => {  // a link or the address bar: #episode=ID&pos=N
    const q = new URLSearchParams(location.hash.slice(1)), id = q.get('episode'), pos = +(q.get('pos') || 0);
    if (id && (!S.ep || id !== S.ep.id || $('player').dataset.ready !== id)) openEpisode(id, pos);
    else if (S.ep && pos !== S.cur) { stop(); show(pos); }
  });
  await loadList();
  const h = new URLSearchParams(location.hash.slice(1));
  const first = h.get('episode') || (S.episodes[0] && S.episodes[0].id);
  if (first) await openEpisode(first, +(h.get('pos') || 0));
  setInterval(async () => {  // other annotators' labels, and the proxy's progress
    if (!S.ep) return;
    try {
      if (S.annotate && document.activeElement !== $('command')) await refreshLabels();
      if (S.ep.video && S.ep.video.serving === 'source') {
        S.ep.video = (await api('episodes/' + encodeURIComponent(S.ep.id))).video;
        videoStatus();
      }
    } catch (err) { say(err.message, true); }
  }, 2500);
}
main().catch(err => say(err.message, true));
