// The operator console page: polls /api/status, posts commands as JSON (the session cookie carries the token).
'use strict';
const $ = id => document.getElementById(id);
const who = $('who'), text = $('text'), robotsBox = $('robots');
const DRIVE = {ArrowUp: 'up', KeyW: 'up', ArrowDown: 'down', KeyS: 'down', ArrowLeft: 'left', KeyA: 'left',
               ArrowRight: 'right', KeyD: 'right'};
const VEC = {up: [-1, 0], down: [1, 0], left: [0, -1], right: [0, 1]};  // board axes: "up" is -x
let teleop = false, held = new Set(), boxes = {};

async function cmd(verb, body) {
  let j;
  try {
    const r = await fetch('/api/' + verb, {method: 'POST', body: JSON.stringify(body),
                                           headers: {'Content-Type': 'application/json'}});
    j = await r.json();
  } catch (e) { j = {error: 'console unreachable: ' + e}; }
  if (j.error) showBanner(j.error); else if (j.reply && verb !== 'teleop') showBanner(j.reply, !j.ok);
  return j;
}
function showBanner(msg, bad = true) {
  const b = $('banner'); b.textContent = msg; b.hidden = false; b.className = bad ? 'banner' : 'banner note';
  clearTimeout(showBanner.t); showBanner.t = setTimeout(() => { b.hidden = true; }, 6000);
}
const selected = () => who.value;
const typing = () => ['INPUT', 'TEXTAREA', 'SELECT'].includes((document.activeElement || {}).tagName);

function showFocus() {
  const f = $('focus');
  if (document.activeElement === text) {
    f.className = 'focus typing';
    f.textContent = 'typing an instruction: Enter sends, Tab leaves' + (teleop ? ' (drive keys type here)' : '');
  } else if (teleop) {
    f.className = 'focus drive';
    f.textContent = 'keys drive ' + (selected() === 'all' ? 'every robot' : selected()) + ' (W A S D / arrows)';
  } else { f.className = 'focus'; f.textContent = 'press i to type an instruction'; }
}

$('f').onsubmit = e => {
  e.preventDefault();
  if (text.value.trim()) cmd('instruct', {robot: selected(), text: text.value});
  text.value = ''; text.blur();  // back to the page: the drive keys work again
};
$('estop').onclick = () => cmd('estop', {});
$('stop').onclick = () => cmd('stop', {robot: selected()});
$('resume').onclick = () => cmd('resume', {robot: selected()});
$('new-prompt').onclick = () => cmd('prompt', {});
who.onchange = () => { who.blur(); showFocus(); markSelected(); };
text.onfocus = text.onblur = showFocus;

function pick(i) {
  if (i < who.options.length) { who.selectedIndex = i; showFocus(); markSelected(); }
}
document.addEventListener('keydown', e => {
  if (e.key === 'Escape') { e.preventDefault(); cmd('estop', {}); return; }  // from anywhere, even the text box
  if (typing() || e.ctrlKey || e.metaKey || e.altKey) return;
  if (teleop && DRIVE[e.code]) { e.preventDefault(); held.add(DRIVE[e.code]); showPad(); return; }
  if (e.key === 'i' || e.key === '/') { e.preventDefault(); text.focus(); }
  else if (e.key === 'x') cmd('stop', {robot: selected()});
  else if (e.key === 'r') cmd('resume', {robot: selected()});
  else if (e.key === 'p' && !$('new-prompt').hidden) cmd('prompt', {});
  else if (/^[0-9]$/.test(e.key)) pick(Number(e.key));
});
document.addEventListener('keyup', e => { if (DRIVE[e.code]) { held.delete(DRIVE[e.code]); showPad(); } });
window.addEventListener('blur', () => { held.clear(); showPad(); });  // a key released elsewhere must not drive on
function showPad() {
  for (const s of document.querySelectorAll('#pad span')) s.classList.toggle('held', held.has(s.dataset.d));
}
function drive() {  // resent every 100 ms while a key is held; the server treats silence as "released"
  if (!teleop || !held.size) return;
  const v = [0, 0];
  held.forEach(d => { v[0] += VEC[d][0]; v[1] += VEC[d][1]; });
  cmd('teleop', {robot: selected(), vx: v[0], vy: v[1]});
}
setInterval(drive, 100);

const fmt = v => v == null ? '–' : v.map(x => x.toFixed(3)).join(', ');
function robotState(r) {  // [css class, word]: what the operator must see first
  if (r.halt === 'e-stopped') return ['bad', 'E-STOP'];
  if (r.halt === 'fault' || r.fault) return ['bad', 'FAULT'];
  if (r.halt === 'stopped') return ['warn', 'stopped'];
  if (r.holding) return ['warn', 'holding'];
  return ['ok', 'running'];
}
function el(tag, cls, txt) { const e = document.createElement(tag); if (cls) e.className = cls;
                             if (txt != null) e.textContent = txt; return e; }
function robotBox(name) {
  const d = el('article', 'robot'); d.dataset.robot = name;
  const head = el('div', 'head');
  head.append(el('span', 'name', name), el('span', 'badge rec-badge'), el('span', 'badge dry', 'DRY-RUN'),
              el('span', 'badge state'));
  const clear = el('button', 'clear', 'clear error'); clear.type = 'button';
  clear.onclick = () => { if (confirm('clean_error and re-enable ' + name + '? The arm may move on resume.'))
                            cmd('clear', {robot: name, confirm: true}); };
  const info = el('dl');
  for (const [k, label] of [['instruction', 'instruction'], ['target', 'target (m)'], ['delta', 'last delta (m)'],
                            ['counts', 'ticks / actions']]) {
    info.append(el('dt', null, label)); const dd = el('dd'); dd.dataset.k = k; info.append(dd);
  }
  const img = el('img'); img.alt = 'camera of ' + name;
  d.append(head, img, el('p', 'why'), info, clear);
  robotsBox.appendChild(d);
  const o = el('option', null, name); o.value = name; who.appendChild(o);
  return d;
}
function markSelected() {
  for (const [n, d] of Object.entries(boxes)) d.classList.toggle('selected', selected() === 'all' || selected() === n);
}
function showRobot(d, r, rec) {
  const [cls, word] = robotState(r);
  d.className = 'robot ' + cls + ((selected() === 'all' || selected() === r.name) ? ' selected' : '');
  d.dataset.state = word;
  const st = d.querySelector('.state'); st.className = 'badge state ' + cls; st.textContent = word;
  const dry = d.querySelector('.dry'); dry.className = 'badge dry info'; dry.hidden = !r.dry_run;
  const rb = d.querySelector('.rec-badge'); rb.hidden = !rec; rb.className = 'badge rec-badge recording';
  if (rec) rb.textContent = '● REC ' + rec.frames + ' frames' + (rec.dropped ? ', ' + rec.dropped + ' dropped' : '');
  const fault = r.fault && !(r.reason || '').includes(r.fault) ? r.fault : '';
  d.querySelector('.why').textContent = [r.reason, fault].filter(Boolean).join('; ');
  const set = (k, v) => { d.querySelector(`dd[data-k=${k}]`).textContent = v; };
  set('instruction', r.instruction || '(none yet)'); set('target', fmt(r.target)); set('delta', fmt(r.last_delta));
  set('counts', r.ticks + ' / ' + r.actions + (r.watchdog ? ', watchdog ' + r.watchdog : ''));
  d.querySelector('.clear').hidden = !(r.halt === 'fault' || r.halt === 'e-stopped' || r.fault);
  d.querySelector('img').src = '/frame/' + encodeURIComponent(r.name) + '.jpg?' + Date.now();
}
function showSession(s) {
  const bad = s.robots.filter(r => robotState(r)[0] === 'bad').length;
  const warn = s.robots.filter(r => robotState(r)[0] === 'warn').length;
  const p = $('session');
  p.className = 'pill ' + (bad ? 'bad' : warn ? 'warn' : 'ok');
  p.textContent = bad ? `${bad} of ${s.robots.length} robot(s) need attention`
    : warn ? `${warn} of ${s.robots.length} robot(s) stopped or holding` : `${s.robots.length} robot(s) running`;
  const rec = $('rec'), on = s.recording.on;
  rec.className = 'rec ' + (on ? 'on' : 'off');
  const t = Math.floor(s.recording.elapsed_s || 0);
  $('rec-text').textContent = on ? `REC ${Math.floor(t / 60)}:${String(t % 60).padStart(2, '0')}` : 'not recording';
}
function showLog(events) {
  const log = $('log'), atEnd = log.scrollTop + log.clientHeight >= log.scrollHeight - 4;
  log.replaceChildren(...events.map(e => {
    const li = el('li', 'k-' + e.kind, `${e.age}  ${e.robot ? '[' + e.robot + '] ' : ''}${e.kind}: ${e.message}`);
    return li;
  }));
  if (atEnd) log.scrollTop = log.scrollHeight;
}
async function tick() {
  let s;
  try {
    const r = await fetch('/api/status');
    s = await r.json();
    if (!r.ok) { showBanner('console refused: ' + s.error); return; }
  } catch (e) { $('session').className = 'pill bad'; $('session').textContent = 'console unreachable'; return; }
  teleop = s.teleop;
  const title = s.mode === 'collect' ? 'ltdata collect: teleoperation' : 'ltdata run: policy ' + s.policy;
  if ($('title').textContent !== title) { $('title').textContent = title; document.title = title; }
  $('keys-drive').hidden = $('pad').hidden = !teleop;
  $('keys-prompt').hidden = $('new-prompt').hidden = !s.prompts;
  $('prompt').hidden = !s.prompt; $('prompt').textContent = s.prompt ? 'prompt: ' + s.prompt : '';
  for (const r of s.robots) showRobot(boxes[r.name] || (boxes[r.name] = robotBox(r.name)), r, s.recording.robots[r.name]);
  showSession(s); showLog(s.events);
  document.body.dataset.ready = '1';
  if (!tick.focused) { tick.focused = true; showFocus(); }
}
tick(); setInterval(tick, 250);
