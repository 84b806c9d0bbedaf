// avatarbooth operator console: the capture form, the queue, the QA advice of the selected capture
// (polled every 500 ms from /api/status), retakes, and the 3-D preview (preview.js, loaded on demand
// so the rest of the page works even where three.js is missing). All text goes in via textContent.

const POLL_MS = 500;
const SLOW_POLL_MS = 3000;
const $ = (id) => document.getElementById(id);

const ui = {
  captures: [],          // latest /api/status captures, newest first
  selected: null,        // capture id whose advice is shown
  follow: true,          // select each new capture automatically
  previewId: null,
  preview: null,         // the Preview instance (preview.js)
  rows: new Map(),       // capture id -> {tr, sig}
  currentSig: '',
  landmarkImg: null,     // {url, figure}: the landmark preview of the shown capture (kept across re-renders)
  lastAvatars: '',
};
window.__console = ui;   // for tests and for the curious operator

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === 'class') node.className = v;
    else if (k === 'text') node.textContent = v;
    else if (k.startsWith('on')) node.addEventListener(k.slice(2), v);
    else if (k === 'dataset') Object.assign(node.dataset, v);
    else node.setAttribute(k, v === true ? '' : v);
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return node;
}

async function api(path, body) {
  const opts = body === undefined ? {} : {
    method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify(body),
  };
  let res;
  try {
    res = await fetch(path, { cache: 'no-store', ...opts });
  } catch (e) {
    return { ok: false, status: 0, data: { error: 'the console server does not answer; is `avatarbooth console` running?' } };
  }
  let data = {};
  try { data = await res.json(); } catch (e) { data = { error: `${res.status} ${res.statusText}` }; }
  return { ok: res.ok, status: res.status, data };
}

function fmt(v) {
  if (typeof v === 'number') return Math.abs(v) >= 100 ? v.toFixed(0) : Math.abs(v) >= 1 ? v.toFixed(2) : v.toFixed(3);
  if (v && typeof v === 'object') return Object.entries(v).map(([k, x]) => `${k} ${fmt(x)}`).join(', ');
  return v === undefined || v === null ? '–' : String(v);
}

function say(id, text, isError = false) {
  const p = $(id);
  p.textContent = text;
  p.classList.toggle('error', isError);
}

// ------------------------------------------------------------------ form
async function loadConfig() {
  const { ok, data } = await api('/api/config');
  if (!ok) return;
  const sel = $('recording');
  sel.replaceChildren();
  if (data.recordings && data.recordings.length) {
    for (const r of data.recordings) sel.append(el('option', { value: r.name, text: r.name }));
    sel.append(el('option', { value: '', text: 'none: capture from the devices' }));
    $('recording-field').hidden = false;
  }
  $('presets').replaceChildren(...(data.body_presets || []).map((n) => el('option', { value: n })));
}

async function submitCapture(ev) {
  ev.preventDefault();
  const subject = $('subject').value.trim();
  if (!subject) {
    say('form-message', 'Enter the subject name first.', true);
    $('subject').setAttribute('aria-invalid', 'true');
    $('subject').focus();
    return;
  }
  $('subject').removeAttribute('aria-invalid');
  const body = {
    subject,
    gender: $('gender').value || undefined,
    body_preset: $('body_preset').value.trim() || undefined,
    generic_face: $('generic_face').checked,
    helmet: $('helmet').checked,
  };
  if (!$('recording-field').hidden && $('recording').value) body.recording = $('recording').value;
  const button = $('capture-button');
  button.disabled = true;
  say('form-message', 'Requesting the capture…');
  const { ok, data } = await api('/api/capture', body);
  button.disabled = false;
  if (!ok) {
    say('form-message', `Not captured: ${data.error}`, true);
    return;
  }
  say('form-message', `Capture ${data.capture_id} of ${data.subject} requested.`);
  ui.selected = data.capture_id;
  ui.follow = true;
  $('subject').value = '';
  poll.now();
}

async function retake(captureId) {
  say('form-message', `Retaking ${captureId}…`);
  const { ok, data } = await api('/api/retake', { capture_id: captureId });
  if (!ok) {
    say('form-message', `Retake refused: ${data.error}`, true);
    return;
  }
  say('form-message', `Retake of ${captureId} requested as ${data.capture_id}.`);
  ui.selected = data.capture_id;
  ui.follow = true;
  poll.now();
}

// ------------------------------------------------------------------ status
function renderStation(data) {
  const p = $('station');
  const st = data.station || {};
  p.classList.toggle('up', !!st.running);
  const text = st.running
    ? `Station ${st.name || ''} running`
    : data.source === 'catalogue' ? 'No station running — showing the catalogue (read only)' : 'No station running';
  if (p.dataset.text !== text) {
    p.dataset.text = text;
    p.replaceChildren(el('span', { class: 'dot', 'aria-hidden': 'true' }), text);
    p.title = st.error || '';
  }
  $('capture-button').title = st.running ? '' : 'start a station first: avatarbooth launch FILE';
}

function stateBadge(c) {
  return el('span', { class: `badge ${c.state}`, text: c.state });
}

function rowDetails(c) {
  // two lines at most here (the full text is in the QA panel and the tooltip)
  if (c.state === 'failed') {
    const text = `${c.stage || 'station'}: ${c.reason}`;
    return el('span', { class: 'reason', title: text }, text);
  }
  const parts = [];
  if (c.state === 'exported' && c.height_m) parts.push(`${c.height_m.toFixed(2)} m`);
  if (c.advice.length) parts.push(el('span', { class: 'tip', title: c.advice.join('\n') },
    `${parts.length ? ' · ' : ''}${c.advice.length === 1 ? '1 advice' : `${c.advice.length} advices`}: ${c.advice[0]}`));
  if (!parts.length) parts.push(c.stage || (c.state === 'exported' ? 'avatar ready' : 'in progress'));
  return el('span', {}, ...parts);
}

function rowActions(c) {
  const out = [];
  if (c.state === 'exported' && c.urls && (c.urls.vrm || c.urls.glb)) {
    out.push(el('button', { type: 'button', 'data-action': 'preview', 'aria-label': `Preview the avatar of ${c.subject}`,
      onclick: () => showPreview(c.capture_id, c.urls, c.subject) }, 'Preview'));
  }
  if (c.state === 'failed' || c.state === 'exported') {
    out.push(el('button', { type: 'button', 'data-action': 'retake', class: c.state === 'failed' ? 'danger' : '',
      'aria-label': `Retake ${c.subject} (${c.capture_id})`, onclick: () => retake(c.capture_id) }, 'Retake'));
  }
  return out;
}

function renderQueue(captures) {
  const body = $('queue-body');
  const seen = new Set();
  captures.forEach((c, i) => {
    seen.add(c.capture_id);
    const sig = JSON.stringify([c.state, c.stage, c.reason, c.advice, c.urls, c.height_m, ui.selected === c.capture_id]);
    let row = ui.rows.get(c.capture_id);
    if (!row) {
      row = { tr: el('tr', { dataset: { captureId: c.capture_id } }), sig: '' };
      ui.rows.set(c.capture_id, row);
    }
    if (row.sig !== sig) {
      const focused = row.tr.contains(document.activeElement) ? document.activeElement.dataset.action || 'select' : null;
      row.tr.dataset.state = c.state;
      row.tr.classList.toggle('selected', ui.selected === c.capture_id);
      row.tr.replaceChildren(
        el('td', {}, el('button', { type: 'button', class: 'subject-button', 'data-action': 'select',
          'aria-label': `Show the QA advice of ${c.subject} (${c.capture_id})`,
          onclick: () => { ui.selected = c.capture_id; ui.follow = false; render(); } }, c.subject),
          el('span', { class: 'cid', text: c.capture_id })),
        el('td', {}, stateBadge(c)),
        el('td', { class: 'details' }, rowDetails(c)),
        el('td', { class: 'row-actions' }, rowActions(c)),
      );
      row.sig = sig;
      if (focused) { const b = row.tr.querySelector(`[data-action="${focused}"]`); if (b) b.focus(); }
    }
    if (body.children[i] !== row.tr) body.insertBefore(row.tr, body.children[i] || null);
  });
  for (const [id, row] of ui.rows) if (!seen.has(id)) { row.tr.remove(); ui.rows.delete(id); }
  $('queue-empty').hidden = captures.length > 0;
}

function renderCurrent() {
  const c = ui.captures.find((x) => x.capture_id === ui.selected);
  const box = $('current');
  const sig = JSON.stringify(c ? [c.capture_id, c.state, c.stage, c.reason, c.qa, c.warnings, c.urls, c.preview_url] : null);
  if (sig === ui.currentSig) return;
  ui.currentSig = sig;
  const body = $('current-body');
  box.className = 'current';
  if (!c) {
    body.replaceChildren(el('p', { class: 'hint', text: 'The advice for a capture appears here as soon as its photos are checked.' }));
    return;
  }
  box.dataset.captureId = c.capture_id;
  box.dataset.state = c.state;
  box.classList.add(`is-${c.state}`, c.advice.length ? 'has-advice' : 'no-advice');
  const parts = [el('div', { class: 'current-title' }, el('strong', { text: c.subject }), stateBadge(c),
    el('span', { class: 'hint', text: c.capture_id }))];
  if (c.state === 'failed') {
    parts.push(el('div', { class: 'failure', id: 'failure' },
      el('p', {}, el('strong', { text: `Failed at ${c.stage || 'the station'}: ` }), c.reason),
      el('div', { class: 'actions' }, el('button', { type: 'button', class: 'primary', id: 'retake-current',
        onclick: () => retake(c.capture_id) }, `Retake ${c.subject}`))));
  }
  if (c.preview_url) parts.push(landmarkFigure(c));
  const bad = c.qa.filter((q) => !q.ok);
  if (bad.length) {
    parts.push(el('ul', { class: 'advice', id: 'advice-list' }, bad.map((q) => el('li', { dataset: { check: q.check } },
      el('span', { class: 'check-name', text: `${q.check}: ` }), q.advice || `${fmt(q.value)} is outside the limit ${fmt(q.limit)}`))));
  }
  if (c.qa.length) {
    const passed = c.qa.length - bad.length;
    parts.push(el('p', { class: 'passed', text: bad.length ? `${passed} of ${c.qa.length} checks passed.` : `All ${c.qa.length} checks passed.` }));
    parts.push(el('details', {}, el('summary', { text: 'Every check' }),
      el('table', { class: 'qa-table' },
        el('thead', {}, el('tr', {}, ['check', 'value', 'limit', 'result'].map((h) => el('th', { scope: 'col', text: h })))),
        el('tbody', {}, c.qa.map((q) => el('tr', {}, el('td', { text: q.check }), el('td', { text: fmt(q.value) }),
          el('td', { text: fmt(q.limit) }), el('td', { text: q.ok ? 'ok' : 'advice' })))))));
  } else if (c.state !== 'failed') {
    parts.push(el('p', { class: 'hint', text: 'Waiting for the photos to be checked…' }));
  }
  if (c.warnings.length) parts.push(el('ul', { class: 'warnings' }, c.warnings.map((w) => el('li', { text: w }))));
  if (c.state === 'exported') {
    // ± one standard deviation where the sidecar carries it (stereo and depth geometry)
    const pm = (v, k, d) => (v != null ? ` ± ${(v * k).toFixed(d)}` : '');
    const facts = [c.height_m ? `height ${c.height_m.toFixed(2)} m${pm(c.height_uncertainty_m, 100, 1)}${c.height_uncertainty_m != null ? ' cm' : ''}` : '',
      c.ipd_mm ? `IPD ${c.ipd_mm.toFixed(1)}${pm(c.ipd_uncertainty_mm, 1, 1)} mm` : '']
      .filter(Boolean).join(', ');
    parts.push(el('div', { class: 'actions' },
      el('span', { text: `Avatar ready${facts ? ` (${facts})` : ''}.` }),
      // the code the visitor types in the VR room (avatarbooth.web.room_code of the capture id)
      c.room_code ? el('span', { class: 'room-code' }, 'Room code ', el('code', { id: 'room-code', text: c.room_code })) : null,
      c.urls && (c.urls.vrm || c.urls.glb) ? el('button', { type: 'button', id: 'preview-current',
        onclick: () => showPreview(c.capture_id, c.urls, c.subject) }, 'Preview') : null));
  }
  body.replaceChildren(...parts);
}

function landmarkFigure(c) {
  // the landmark detector's JPEG (face crop + 68 points), one <img> per URL so a re-render does not reload it
  const img = ui.landmarkImg;
  if (img && img.url === c.preview_url) return img.figure;
  const image = el('img', { id: 'landmark-preview', src: c.preview_url, width: 160, alt:
    `Face crop of ${c.subject} with the 68 detected landmarks` });
  image.addEventListener('load', () => { image.dataset.loaded = 'true'; });
  image.addEventListener('error', () => { image.dataset.loaded = 'error'; });
  const figure = el('figure', { class: 'landmarks' }, image, el('figcaption', { class: 'hint', text: 'landmarks' }));
  ui.landmarkImg = { url: c.preview_url, figure };
  return figure;
}

function render() {
  if (ui.follow && ui.captures.length) {
    // follow the capture the operator asked for last; else the newest
    if (!ui.captures.some((c) => c.capture_id === ui.selected)) ui.selected = ui.captures[0].capture_id;
  }
  renderQueue(ui.captures);
  renderCurrent();
}

function poller(fn, ms) {
  // one chain of polls: now() during a poll asks for another right after it, never a second chain
  let timer = null, busy = false, again = false;
  const run = async () => {
    if (busy) { again = true; return; }
    clearTimeout(timer);
    busy = true;
    try { await fn(); } finally {
      busy = false;
      timer = setTimeout(run, again ? 0 : ms);
      again = false;
    }
  };
  return { start: run, now: run };
}

const poll = poller(async () => {
  const { ok, data } = await api('/api/status');
  if (!ok && !data.captures) {
    renderStation({ station: { running: false, error: data.error } });
    return;
  }
  renderStation(data);
  const before = new Set(ui.captures.filter((c) => c.state === 'exported').map((c) => c.capture_id));
  ui.captures = data.captures || [];
  render();
  if (ui.captures.some((c) => c.state === 'exported' && !before.has(c.capture_id))) avatarsPoll.now();
}, POLL_MS);

const nodesPoll = poller(async () => {
  const { ok, data } = await api('/api/nodes');
  const body = $('nodes-body');
  if (!ok) {
    body.replaceChildren();
    $('nodes-summary').textContent = '(no station)';
    return;
  }
  const nodes = data.nodes || [];
  const up = nodes.filter((n) => ['ready', 'busy'].includes(n.state)).length;
  $('nodes-summary').textContent = `(${up} of ${nodes.length} up)`;
  body.replaceChildren(...nodes.map((n) => el('tr', {},
    el('td', { text: `${n.name}${n.replica ? ` [${n.replica}]` : ''}` }), el('td', { text: n.state }),
    el('td', { text: n.processed ?? '' }), el('td', { text: n.failed ?? '' }))));
}, SLOW_POLL_MS);

const avatarsPoll = poller(async () => {
  const { ok, data } = await api('/api/avatars');
  if (!ok) return;
  const list = data.avatars || [];
  const sig = JSON.stringify(list.map((a) => [a.capture_id, a.exported_at]));
  if (sig === ui.lastAvatars) return;
  ui.lastAvatars = sig;
  const newest = [...list].sort((a, b) => String(b.exported_at).localeCompare(String(a.exported_at)));
  $('avatars').replaceChildren(...(newest.length ? newest.map((a) => el('li', { 'data-capture-id': a.capture_id },
    faceComparison(a),
    el('span', {}, el('strong', { text: a.subject || '?' }), ` ${a.height_m ? a.height_m.toFixed(2) + ' m' : ''} `,
      el('span', { class: 'cid', text: a.capture_id }), a.room_code ? el('code', { class: 'room-code', text: ` ${a.room_code}` }) : null),
    el('button', { type: 'button', 'aria-label': `Preview the avatar of ${a.subject || a.capture_id}`,
      onclick: () => showPreview(a.capture_id, a.urls, a.subject) }, 'Preview')))
    : [el('li', { class: 'hint', text: 'None yet.' })]));
}, SLOW_POLL_MS * 2);

function faceComparison(a) {
  // the subject's photo (the landmark detector's face crop, /api/preview/<id>) beside the avatar's
  // face (face.jpg, the .vrm's thumbnail, from the avatar folder); a missing picture is hidden
  const who = a.subject || a.capture_id;
  const pic = (src, cls, alt, caption) => {
    const image = el('img', { class: cls, src, width: 64, height: 64, alt, loading: 'lazy' });
    const figure = el('figure', { class: `face-pic ${cls}` }, image, el('figcaption', { class: 'hint', text: caption }));
    image.addEventListener('load', () => { image.dataset.loaded = 'true'; });
    image.addEventListener('error', () => { image.dataset.loaded = 'error'; figure.hidden = true; });
    return figure;
  };
  const parts = [pic(`/api/preview/${encodeURIComponent(a.capture_id)}`, 'photo', `Photo of ${who}`, 'photo')];
  if (a.face) parts.push(pic(`/out/${a.face.split('/').map(encodeURIComponent).join('/')}`, 'avatar-face',
    `Face of the avatar of ${who}`, 'avatar'));
  return el('span', { class: 'faces' }, ...parts);
}

// ------------------------------------------------------------------ preview
async function showPreview(captureId, urls, subject) {
  const url = (urls && (urls.vrm || urls.glb)) || '';
  const box = $('preview');
  if (!url) return;
  ui.previewId = captureId;
  box.setAttribute('aria-label', `3-D preview of the avatar of ${subject || captureId}`);
  say('preview-status', `Loading the avatar of ${subject || captureId}…`);
  $('preview-files').replaceChildren(...['vrm', 'glb', 'json'].filter((k) => urls[k]).map((k) =>
    el('a', { href: urls[k], download: `${captureId}.${k === 'json' ? 'json' : k}` }, `avatar.${k}`)));
  try {
    if (!ui.preview) {
      const { Preview } = await import('./preview.js');
      ui.preview = new Preview(box);
    }
    const info = await ui.preview.show(url);
    if (ui.previewId !== captureId) return;   // another preview was asked for meanwhile
    say('preview-status', `${subject || captureId}: ${info.isVrm ? `VRM, ${info.bones} humanoid bones, ${info.expressions} expressions`
      : 'glTF (no VRM data)'}.`);
    $('rotate-button').disabled = false;
    syncRotateButton();
  } catch (e) {
    box.dataset.state = 'error';
    say('preview-status', `3-D preview unavailable: ${e.message || e}`, true);
  }
}

function syncRotateButton() {
  // a toggle with a fixed label: pressed = stopped, facing the operator (to look at the face)
  $('rotate-button').setAttribute('aria-pressed', String(!ui.preview.rotating));
}

function toggleRotation() {
  if (!ui.preview) return;
  ui.preview.setRotating(!ui.preview.rotating);
  syncRotateButton();
}

// ------------------------------------------------------------------ start
$('capture-form').addEventListener('submit', submitCapture);
$('rotate-button').addEventListener('click', toggleRotation);
loadConfig();
poll.start();
nodesPoll.start();
avatarsPoll.start();
