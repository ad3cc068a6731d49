"""The labelling page's HTML, style sheet and script (served by :mod:`labelling.app`; nothing inline, so the
page's CSP can forbid inline scripts and styles)."""

PAGE = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>flora: which is better?</title>
<link rel="stylesheet" href="/app.css">
</head>
<body>
<header>
  <h1>Which segment shows the style better?</h1>
  <div id="stats">study <b id="study">-</b><span>remaining budget <b id="remaining">-</b></span>
    <span>waiting <b id="queue">-</b></span><span>answered <b id="answered">-</b></span></div>
</header>
<div id="style"><b id="style-name">-</b> <span id="style-desc"></span></div>
<div id="who">labelling as <b id="annotator">?</b> <a href="#" id="rename">change</a></div>
<div id="name-form" class="hidden">
  <label>Your name (stored with every answer): <input id="name" maxlength="100" autocomplete="name"></label>
  <button id="save-name">Start labelling</button>
</div>
<div id="waiting" class="hidden">Nothing to label right now: waiting for the trial's next round…</div>
<div id="task" class="hidden">
  <div class="pair">
    <div class="side"><h2>Left</h2><div id="left-view"></div></div>
    <div class="side"><h2>Right</h2><div id="right-view"></div></div>
  </div>
  <div class="answers">
    <button id="btn-left" data-label="left"><kbd>&larr;</kbd> Left is better</button>
    <button id="btn-equal" data-label="equal"><kbd>&darr;</kbd>/<kbd>=</kbd> Equal</button>
    <button id="btn-right" data-label="right">Right is better <kbd>&rarr;</kbd></button>
    <button id="btn-skip" data-label="skip"><kbd>s</kbd> Skip (can't tell)</button>
  </div>
  <div id="pair-info"></div>
</div>
<div id="error"></div>
<script src="/app.js"></script>
</body>
</html>
"""

SCRIPT = """'use strict';
let current = null, busy = false, timer = null;
const $ = (id) => document.getElementById(id);
const annotator = () => localStorage.getItem('flora-annotator') || '';

function showName(ask) {
  $('name-form').classList.toggle('hidden', !ask);
  $('annotator').textContent = annotator() || '?';
}

function view(side, pair) {
  const box = $(side + '-view');
  box.textContent = '';
  if (!pair.clips) {
    const d = document.createElement('div');
    d.className = 'noclip';
    d.textContent = 'No clip: this bank stores no physics states, so this segment cannot be rendered.';
    box.appendChild(d);
    return;
  }
  const v = document.createElement('video');
  v.src = '/clip/' + pair.pair_id + '/' + (side === 'left' ? 'first' : 'second') + '.mp4';
  v.autoplay = true; v.loop = true; v.muted = true; v.playsInline = true; v.controls = true;
  box.appendChild(v);
}

async function refresh() {
  clearTimeout(timer);
  try {
    const r = await fetch('/api/state?annotator=' + encodeURIComponent(annotator()), {credentials: 'same-origin'});
    if (!r.ok) throw new Error((await r.json()).error || r.statusText);
    const s = await r.json();
    $('error').textContent = '';
    $('study').textContent = s.study || '(none yet)';
    $('remaining').textContent = s.remaining ?? '-';
    $('queue').textContent = s.waiting ?? '-';
    $('answered').textContent = s.answered ?? '-';
    $('style-name').textContent = s.style ? s.env + ': ' + s.style : '';
    $('style-desc').textContent = s.description || '';
    const same = current && s.pair && current.pair_id === s.pair.pair_id;
    current = s.pair;
    $('task').classList.toggle('hidden', !current || !annotator());
    $('waiting').classList.toggle('hidden', !!current || !annotator());
    if (current && !same) {
      view('left', current); view('right', current);
      $('pair-info').textContent = 'round ' + current.round + ', pair ' + (current.index + 1);
    }
    document.querySelectorAll('.answers button').forEach((b) => { b.disabled = !current; });
  } catch (e) {
    $('error').textContent = 'Cannot reach the labelling server: ' + e.message;
  }
  if (!current) timer = setTimeout(refresh, 1000);
}

async function answer(label) {
  if (busy || !current || !annotator()) return;
  busy = true;
  document.querySelectorAll('.answers button').forEach((b) => { b.disabled = true; });
  try {
    const r = await fetch('/api/answer', {
      method: 'POST', credentials: 'same-origin', headers: {'Content-Type': 'application/json'},
      body: JSON.stringify({pair_id: current.pair_id, label: label, annotator: annotator()}),
    });
    if (!r.ok && r.status !== 409) $('error').textContent = (await r.json()).error || r.statusText;
  } finally {
    busy = false;
    current = null;
    await refresh();
  }
}

document.querySelectorAll('.answers button').forEach((b) => b.addEventListener('click', () => answer(b.dataset.label)));
document.addEventListener('keydown', (e) => {
  if (e.target && e.target.tagName === 'INPUT') return;
  const key = {ArrowLeft: 'left', ArrowRight: 'right', ArrowDown: 'equal', '=': 'equal', s: 'skip', S: 'skip'}[e.key];
  if (key) { e.preventDefault(); answer(key); }
});
$('save-name').addEventListener('click', () => {
  const n = $('name').value.trim();
  if (!n) return;
  localStorage.setItem('flora-annotator', n);
  showName(false);
  refresh();
});
$('rename').addEventListener('click', (e) => { e.preventDefault(); $('name').value = annotator(); showName(true); });
showName(!annotator());
refresh();
"""

STYLE = """  body { font-family: system-ui, sans-serif; margin: 1.5rem auto; max-width: 1100px; color: #222; }
  header { display: flex; justify-content: space-between; align-items: baseline; flex-wrap: wrap; gap: 1rem; }
  h1 { font-size: 1.3rem; margin: 0; }
  #style { background: #f3f0ff; border-left: 4px solid #6a4cff; padding: .6rem .9rem; margin: 1rem 0; }
  #stats span { margin-left: 1rem; }
  .pair { display: flex; gap: 1.5rem; justify-content: center; }
  .side { flex: 1; text-align: center; }
  .side h2 { font-size: 1rem; margin: .3rem 0; }
  video, .noclip { width: 100%; aspect-ratio: 4 / 3; background: #111; border-radius: 6px; }
  .noclip { display: flex; align-items: center; justify-content: center; color: #ddd; background: #444;
            padding: 1rem; box-sizing: border-box; }
  .answers { display: flex; gap: .8rem; justify-content: center; margin: 1.2rem 0; }
  button { font-size: 1rem; padding: .6rem 1.1rem; border-radius: 6px; border: 1px solid #888; cursor: pointer;
           background: #fff; }
  button:disabled { opacity: .5; cursor: default; }
  kbd { border: 1px solid #aaa; border-radius: 3px; padding: 0 .3rem; font-size: .85rem; background: #f6f6f6; }
  #who { font-size: .9rem; }
  #waiting { text-align: center; font-size: 1.1rem; color: #555; margin: 3rem 0; }
  #error { color: #b00020; text-align: center; }
  #pair-info { text-align: center; color: #777; font-size: .85rem; }
  .hidden { display: none !important; }
"""
