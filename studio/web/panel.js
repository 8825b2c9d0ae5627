// The unit panel: a row per SOU and one per sensor, from the studio's panel messages (≤ 10 Hz).
//
// Everything in a panel came over the network, so the page is built from DOM nodes and text only:
// no string from a message is ever parsed as HTML (and the page's Content Security Policy forbids
// inline script, so a slip would still be inert).
const fmt = (v, d = 0) => (v === null || v === undefined || !Number.isFinite(Number(v)) ? '–' : Number(v).toFixed(d));

// An element with a class and text (or children).
function el(tag, cls, ...children) {
  const e = document.createElement(tag);
  if (cls) e.className = cls;
  for (const c of children) e.append(c instanceof Node ? c : String(c ?? ''));
  return e;
}

function age(ms) {
  if (ms === null || ms === undefined) return '–';
  if (ms < 1000) return `${ms} ms`;
  if (ms < 120000) return `${(ms / 1000).toFixed(1)} s`;
  return `${Math.round(ms / 60000)} min`;
}

function rejected(port) {
  if (!port || !port.rejected) return '';
  const parts = Object.entries(port.rejected).filter(([, n]) => n > 0).map(([k, n]) => `${String(k).replaceAll('_', ' ')} ${fmt(n)}`);
  return parts.length ? parts.join(', ') : '0';
}

// A sensor's fusion state as text pieces, some of them marked.
function fusion(f) {
  if (!f) return [];
  const bits = [];
  if (f.rest === true || f.rest === false) bits.push(f.rest ? 'rest' : 'moving');
  if (Array.isArray(f.bias_dps)) bits.push(`bias ${f.bias_dps.map((b) => fmt(b, 2)).join('/')} °/s`);
  if (f.mag_disturbance) bits.push(el('span', 'warn', 'mag disturbed'));
  if (f.clipped_acc || f.clipped_gyr) bits.push(el('span', 'bad', `clipped acc ${fmt(f.clipped_acc ?? 0)} gyr ${fmt(f.clipped_gyr ?? 0)}`));
  if (f.frame_hz !== undefined && f.frame_hz !== null) bits.push(`${fmt(f.frame_hz, 0)} Hz (mag ${fmt(f.mag_hz, 0)})`);
  const out = [];
  bits.forEach((b, i) => { if (i) out.push(' · '); out.push(b); });
  return out;
}

function spark(canvas, hist) {
  const dpr = window.devicePixelRatio || 1;
  const w = 120, h = 22;
  if (canvas.width !== w * dpr) { canvas.width = w * dpr; canvas.height = h * dpr; }
  const g = canvas.getContext('2d');
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.clearRect(0, 0, w, h);
  const max = Math.max(1, ...hist);
  g.strokeStyle = '#4c9aff';
  g.lineWidth = 1.2;
  g.beginPath();
  hist.forEach((v, i) => {
    const x = (i / (hist.length - 1)) * (w - 2) + 1;
    const y = h - 2 - (v / max) * (h - 4);
    if (i === 0) g.moveTo(x, y); else g.lineTo(x, y);
  });
  g.stroke();
}

export class Panel {
  constructor(tbody, onReset) {
    this.tbody = tbody;
    this.onReset = onReset;
    this.rows = new Map();   // sou → { unit, cells, sensors: [tr, tr], spark }
  }

  row(u) {
    let r = this.rows.get(u.sou);
    if (r) return r;
    const unit = el('tr', 'unit');
    unit.dataset.sou = u.sou;
    const cells = { st: el('td', 'st'), rate: el('td', 'rate'), gaps: el('td', 'gaps'), age: el('td', 'age'), rej: el('td', 'rej') };
    const canvas = el('canvas', 'spark');
    const btn = el('button', 'small-btn reset', 'reset');
    btn.title = "pulse DTR on this unit's port (restarts the Nano)";
    btn.dataset.sou = u.sou;
    btn.addEventListener('click', () => this.onReset(u.sou, btn));
    unit.append(el('td', '', el('span', 'dot'), u.sou), cells.st, cells.rate, el('td', '', canvas), cells.gaps, cells.age, cells.rej, el('td', '', btn));
    const sensors = [0, 1].map(() => {
      const tr = el('tr', 'sensor');
      const mv = el('td', 'mv'); mv.colSpan = 2;
      const fu = el('td', 'fusion'); fu.colSpan = 5;
      tr.append(el('td', 'node'), mv, fu);
      return tr;
    });
    // Keep rows sorted by SOU id.
    const after = [...this.rows.keys()].filter((k) => k < u.sou).sort().pop();
    const anchor = after ? this.rows.get(after).sensors[1].nextSibling : this.tbody.firstChild;
    for (const tr of [unit, ...sensors]) this.tbody.insertBefore(tr, anchor);
    r = { unit, cells, sensors, spark: canvas };
    this.rows.set(u.sou, r);
    return r;
  }

  update(p, bodyNodes) {
    const seen = new Set();
    for (const u of p.units) {
      seen.add(u.sou);
      const r = this.row(u);
      const moving = u.sensors.some((s) => s.moving);
      r.unit.className = `unit ${u.alive ? 'up' : 'down'}${moving ? ' moving' : ''}`;
      r.unit.dataset.alive = String(u.alive);
      let st = u.alive ? 'online' : (u.seen ? 'offline' : 'never seen');
      if (u.drops) st += ` (${fmt(u.drops)} drop${u.drops > 1 ? 's' : ''})`;
      if (u.port && u.port.state && u.port.state !== 'open') st += ` · port ${u.port.state}`;
      r.cells.st.textContent = st;
      r.cells.rate.textContent = fmt(u.rate, 1);
      r.cells.rate.title = u.bridge ? `bridge: ${fmt(u.bridge.lines_per_s, 1)} lines/s, device gaps ${fmt(u.bridge.device_seq_gaps)}` : '';
      r.cells.gaps.textContent = u.received === null ? '–' : `${fmt(u.gaps)} / ${fmt(u.lost)}`;
      r.cells.age.textContent = age(u.age_ms);
      r.cells.rej.textContent = rejected(u.port);
      r.cells.rej.title = u.port ? `${u.port.path ?? ''}, opened ${fmt(u.port.opens)}×${u.port.last_error ? ', ' + u.port.last_error : ''}` : '';
      spark(r.spark, u.rate_hist);
      u.sensors.forEach((s, k) => {
        const tr = r.sensors[k];
        tr.className = `sensor${s.moving ? ' moving' : ''}`;
        tr.dataset.node = s.node;
        const seg = bodyNodes.get(s.node);
        tr.querySelector('.node').textContent = `${s.node}${seg ? ' ' + seg.segment.replaceAll('_', ' ') : ''}`;
        tr.querySelector('.mv').textContent = !s.present ? (u.seen ? 'no sensor' : '') : (s.moving ? `moving ${fmt(s.speed_dps, 0)} °/s` : 'still');
        tr.querySelector('.fusion').replaceChildren(...fusion(s.fusion));
      });
    }
    for (const [sou, r] of this.rows) {
      if (!seen.has(sou)) {
        for (const tr of [r.unit, ...r.sensors]) tr.remove();
        this.rows.delete(sou);
      }
    }
  }
}

export { el, fmt };
