// The operators' page of odufinder-server (docs/HTTP.md): the HTTP/JSON API, nothing else.
'use strict';

const $ = (id) => document.getElementById(id);
let token = sessionStorage.getItem('odufinder-token') || '';
let retrainTimer = null;

function setStatus(text, error) {
  $('status').textContent = text;
  $('status').className = error ? 'error' : '';
}

// fetch with the bearer token; a JSON error body becomes an Error naming its code.
async function api(path, options) {
  const o = Object.assign({ headers: {} }, options || {});
  if (token) o.headers['Authorization'] = 'Bearer ' + token;
  const res = await fetch(path, o);
  const type = res.headers.get('Content-Type') || '';
  if (!res.ok) {
    let message = res.status + ' ' + res.statusText;
    if (type.startsWith('application/json')) {
      const body = await res.json();
      if (body.error) message = body.error.code + ': ' + body.error.message;
    }
    throw new Error(message);
  }
  return type.startsWith('application/json') ? res.json() : res.blob();
}

function formatBytes(n) {
  if (n >= 1e9) return (n / 1e9).toFixed(1) + ' GB';
  if (n >= 1e6) return (n / 1e6).toFixed(1) + ' MB';
  if (n >= 1e3) return (n / 1e3).toFixed(1) + ' kB';
  return n + ' B';
}

async function refreshStats() {
  const s = await api('/v1/stats');
  $('model-version').textContent = s.model_version;
  $('objects-count').textContent = s.objects;
  $('views-count').textContent = s.views;
  $('words-count').textContent = s.words;
  $('index-size').textContent = formatBytes(s.index_memory_bytes);
  return s;
}

async function refreshObjects() {
  const objects = await api('/v1/objects');
  const body = $('objects');
  body.replaceChildren();
  for (const o of objects) {
    const tr = document.createElement('tr');
    tr.className = 'object';
    tr.dataset.label = o.label;
    const label = document.createElement('td');
    label.textContent = o.label;
    const views = document.createElement('td');
    views.textContent = o.views;
    const actions = document.createElement('td');
    const del = document.createElement('button');
    del.className = 'danger';
    del.textContent = 'delete';
    del.addEventListener('click', (e) => {
      e.stopPropagation();
      deleteObject(o.label, o.views);
    });
    actions.append(del);
    tr.append(label, views, actions);
    tr.addEventListener('click', () => showViews(o.label));
    body.append(tr);
  }
}

async function showViews(label) {
  const r = await api('/v1/objects/' + encodeURIComponent(label));
  $('views-title').style.display = '';
  $('views-title').textContent = 'Views of ' + label;
  const box = $('views');
  box.replaceChildren();
  for (const v of r.views) {
    const div = document.createElement('div');
    div.className = 'view';
    div.dataset.viewId = v.view_id;
    const img = document.createElement('img');
    img.alt = 'view ' + v.view_id;
    const text = document.createElement('div');
    text.textContent = 'view ' + v.view_id + ', ' + v.width + 'x' + v.height + ', ' +
        v.keypoints + ' keypoints' + (v.source ? ', ' + v.source : '');
    const del = document.createElement('button');
    del.className = 'danger';
    del.textContent = 'delete view';
    del.addEventListener('click', () => deleteView(label, v.view_id));
    div.append(img, text, del);
    box.append(div);
    api('/v1/views/' + v.view_id + '/image?max_side=160')
        .then((blob) => { img.src = URL.createObjectURL(blob); })
        .catch((e) => { text.textContent += ' (no thumbnail: ' + e.message + ')'; });
  }
}

async function deleteObject(label, views) {
  if (!confirm('Delete "' + label + '" and its ' + views + ' views? This cannot be undone.')) {
    return;
  }
  try {
    const r = await api('/v1/objects/' + encodeURIComponent(label), { method: 'DELETE' });
    setStatus('deleted "' + label + '" with ' + r.views_deleted + ' views');
    $('views').replaceChildren();
    $('views-title').style.display = 'none';
    await Promise.all([refreshObjects(), refreshStats()]);
  } catch (e) {
    setStatus(e.message, true);
  }
}

async function deleteView(label, id) {
  if (!confirm('Delete view ' + id + ' of "' + label + '"? This cannot be undone.')) return;
  try {
    const r = await api('/v1/views/' + id, { method: 'DELETE' });
    setStatus('deleted view ' + id + (r.object_deleted ? ' and its object' : ''));
    await Promise.all([refreshObjects(), refreshStats()]);
    if (!r.object_deleted) {
      await showViews(label);
    } else {
      $('views').replaceChildren();
    }
  } catch (e) {
    setStatus(e.message, true);
  }
}

// Label rectangles that stay inside the picture and overlap no other (as the CLI's
// PlaceLabels: above the anchor, else inside its top; moved down, then up, until free).
function placeLabels(anchors, sizes, width, height) {
  const placed = [];
  const overlaps = (a, b) => a.x < b.x + b.w && b.x < a.x + a.w && a.y < b.y + b.h && b.y < a.y + a.h;
  const free = (r) => placed.every((p) => !overlaps(p, r));
  anchors.forEach((a, i) => {
    const s = sizes[i];
    const y0 = a.y - s.h - 4 >= 0 ? a.y - s.h - 4 : a.y + 4;
    const first = {
      x: Math.min(Math.max(a.x, 0), Math.max(0, width - s.w)),
      y: Math.min(Math.max(y0, 0), Math.max(0, height - s.h)),
      w: s.w, h: s.h,
    };
    let chosen = first;
    if (!free(first)) {
      const step = s.h + 4;
      search: for (let k = 1; k <= height / step + 1; ++k) {
        for (const dir of [1, -1]) {
          const r = { x: first.x, y: first.y + dir * k * step, w: s.w, h: s.h };
          if (r.y < 0 || r.y + r.h > height) continue;
          if (free(r)) { chosen = r; break search; }
        }
      }
    }
    placed.push(chosen);
  });
  return placed;
}

function drawRecognition(img, r) {
  const canvas = $('canvas');
  canvas.width = img.naturalWidth;
  canvas.height = img.naturalHeight;
  canvas.style.display = 'block';
  const g = canvas.getContext('2d');
  g.drawImage(img, 0, 0);
  const thick = Math.max(1, Math.round(Math.hypot(canvas.width, canvas.height) / 600));
  const ev = r.evidence;
  if (ev) {
    const clustered = new Set();
    ev.clusters.forEach((c, ci) => {
      g.strokeStyle = 'hsl(' + ((ci * 94) % 360) + ', 90%, 55%)';
      g.lineWidth = thick;
      for (const k of c) {
        const p = ev.keypoints[k];
        if (!p) continue;
        clustered.add(k);
        g.beginPath();
        g.arc(p[0], p[1], Math.max(3, p[2] / 2), 0, 2 * Math.PI);
        g.stroke();
      }
    });
    g.fillStyle = 'rgb(128, 128, 128)';
    ev.keypoints.forEach((p, k) => {
      if (clustered.has(k)) return;
      g.fillRect(p[0] - 1, p[1] - 1, 2, 2);
    });
  }
  const anchors = [];
  const sizes = [];
  const texts = [];
  const font = (12 * thick) + 'px system-ui, sans-serif';
  g.font = font;
  for (const d of r.objects) {
    if (!d.accepted || !d.box) continue;
    if (ev && d.matched_keypoints) {
      g.fillStyle = 'rgb(0, 255, 0)';
      for (const k of d.matched_keypoints) {
        const p = ev.keypoints[k];
        if (!p) continue;
        g.beginPath();
        g.arc(p[0], p[1], 2 + thick, 0, 2 * Math.PI);
        g.fill();
      }
    }
    let anchor = { x: d.box.x, y: d.box.y };
    if (d.outline) {
      g.strokeStyle = 'rgb(0, 255, 0)';
      g.lineWidth = 2 * thick;
      g.beginPath();
      d.outline.forEach((p, i) => (i ? g.lineTo(p[0], p[1]) : g.moveTo(p[0], p[1])));
      g.closePath();
      g.stroke();
      anchor = {
        x: Math.min(...d.outline.map((p) => p[0])),
        y: Math.min(...d.outline.map((p) => p[1])),
      };
    }
    g.strokeStyle = 'rgb(255, 200, 0)';
    g.lineWidth = thick;
    g.strokeRect(d.box.x, d.box.y, d.box.width, d.box.height);
    const text = d.label + ' ' + d.confidence.toFixed(2);
    texts.push(text);
    anchors.push(anchor);
    sizes.push({ w: g.measureText(text).width + 6, h: 16 * thick });
  }
  placeLabels(anchors, sizes, canvas.width, canvas.height).forEach((p, i) => {
    g.fillStyle = 'rgba(0, 0, 0, 0.7)';
    g.fillRect(p.x, p.y, p.w, p.h);
    g.fillStyle = '#fff';
    g.textBaseline = 'middle';
    g.fillText(texts[i], p.x + 3, p.y + p.h / 2);
  });
  if (r.unknown) {
    g.fillStyle = 'rgb(255, 0, 0)';
    g.font = (20 * thick) + 'px system-ui, sans-serif';
    g.textBaseline = 'top';
    g.fillText('unknown', 10, 10);
  }
}

async function recognizeFile(file) {
  setStatus('recognizing ' + file.name + ' ...');
  const list = $('result-labels');
  list.replaceChildren();
  try {
    const r = await api('/v1/recognize?evidence=1&name=' + encodeURIComponent(file.name), {
      method: 'POST',
      headers: { 'Content-Type': file.type || 'application/octet-stream' },
      body: file,
    });
    const accepted = r.objects.filter((d) => d.accepted);
    for (const d of accepted) {
      const li = document.createElement('li');
      li.className = 'result-label';
      li.textContent = d.label + ' (confidence ' + d.confidence.toFixed(2) + ', ' + d.inliers +
          ' inliers)';
      list.append(li);
    }
    if (r.unknown) {
      const li = document.createElement('li');
      li.className = 'result-unknown';
      li.textContent = 'unknown' +
          (r.objects.length ? ' (best guess ' + r.objects[0].label + ', confidence ' +
                              r.objects[0].confidence.toFixed(2) + ')' : '');
      list.append(li);
    }
    const img = new Image();
    img.onload = () => {
      drawRecognition(img, r);
      document.body.dataset.recognized = 'true';
    };
    img.src = URL.createObjectURL(file);
    setStatus(file.name + ': ' + (r.unknown ? 'unknown' : accepted.map((d) => d.label).join(', ')) +
              ' (model ' + r.model_version + ', ' + r.keypoints + ' keypoints, ' +
              r.times_ms.total.toFixed(0) + ' ms)');
  } catch (e) {
    setStatus(file.name + ': ' + e.message, true);
  }
}

async function pollRetrain() {
  try {
    const r = await api('/v1/retrain');
    const p = r.progress;
    $('progress').max = Math.max(1, p.total);
    $('progress').value = p.done;
    $('retrain-cancel').disabled = !r.running;
    $('retrain-start').disabled = r.running;
    $('retrain-phase').textContent = r.running
        ? 'running: ' + p.phase + ' ' + p.done + '/' + p.total
        : 'idle (model ' + r.model_version + ')';
    if (!r.running && retrainTimer) {
      clearInterval(retrainTimer);
      retrainTimer = null;
      await Promise.all([refreshStats(), refreshObjects()]);
      setStatus('retrain finished: model ' + r.model_version);
    }
  } catch (e) {
    setStatus(e.message, true);
  }
}

function watchRetrain() {
  if (!retrainTimer) retrainTimer = setInterval(pollRetrain, 500);
  pollRetrain();
}

async function startRetrain() {
  try {
    await api('/v1/retrain', {
      method: 'POST', headers: { 'Content-Type': 'application/json' }, body: '{}',
    });
    setStatus('retrain started');
    watchRetrain();
  } catch (e) {
    setStatus(e.message, true);
  }
}

async function cancelRetrain() {
  try {
    const r = await api('/v1/retrain/cancel', {
      method: 'POST', headers: { 'Content-Type': 'application/json' }, body: '{}',
    });
    setStatus(r.cancelled ? 'retrain cancelled' : 'no retrain was running');
  } catch (e) {
    setStatus(e.message, true);
  }
}

async function load() {
  try {
    const s = await refreshStats();
    await refreshObjects();
    if (s.retrain_running) {
      watchRetrain();
    } else {
      await pollRetrain();
    }
    document.body.dataset.loaded = 'true';
    setStatus('');
  } catch (e) {
    setStatus(e.message, true);
  }
}

$('token').value = token;
$('token-use').addEventListener('click', () => {
  token = $('token').value.trim();
  sessionStorage.setItem('odufinder-token', token);
  load();
});
$('retrain-start').addEventListener('click', startRetrain);
$('retrain-cancel').addEventListener('click', cancelRetrain);
$('file').addEventListener('change', (e) => {
  if (e.target.files.length) recognizeFile(e.target.files[0]);
});
const drop = $('drop');
drop.addEventListener('dragover', (e) => { e.preventDefault(); drop.classList.add('over'); });
drop.addEventListener('dragleave', () => drop.classList.remove('over'));
drop.addEventListener('drop', (e) => {
  e.preventDefault();
  drop.classList.remove('over');
  if (e.dataTransfer.files.length) recognizeFile(e.dataTransfer.files[0]);
});
load();
