// The studio page: one WebSocket to the studio (JSON messages, see studio/README.md), the 3D view,
// the unit panel, and the controls. Every control is a round trip whose reply is shown.
import { Skeleton } from './skeleton.js';
import { Panel, el, fmt } from './panel.js';

const $ = (id) => document.getElementById(id);
const state = {
  rig: null, rigs: [], body: null, bodyNodes: new Map(), frame: null, shown: null, panel: null,
  nextId: 1, waiting: new Map(), replies: [], errors: [], rttMs: null, ws: null, connected: false,
  recording: false,
};
// For people debugging and for the end-to-end test: the page's state and its drawn bones.
window.studio = {
  state,
  replies: state.replies,
  errors: state.errors,
  bones: () => skeleton.bones(),
  shown: () => state.shown,
  panel: () => state.panel,
};

const skeleton = new Skeleton($('c'), $('tip'));
const panel = new Panel(document.querySelector('#units tbody'), confirmReset);

function send(msg) {
  if (!state.ws || state.ws.readyState !== WebSocket.OPEN) {
    log({ cmd: msg.cmd, ok: false, error: 'not connected to the studio' });
    return null;
  }
  const id = state.nextId++;
  state.ws.send(JSON.stringify({ id, ...msg }));
  return new Promise((resolve) => state.waiting.set(id, resolve));
}

function log(r) {
  const li = document.createElement('li');
  li.className = r.ok ? 'ok' : 'err';
  const bodies = (r.replies || []).map((x) => `${x.key}: ${JSON.stringify(x.body)}`).join(' | ');
  const t = new Date().toLocaleTimeString();
  li.textContent = `${t} ${r.cmd || r.type}${r.rig ? ' @' + r.rig : ''}: ${r.ok ? 'ok' : (r.error || 'failed')}${bodies ? ' — ' + bodies.slice(0, 400) : ''}`;
  $('log').prepend(li);
  while ($('log').children.length > 50) $('log').lastChild.remove();
}

function connect() {
  const proto = location.protocol === 'https:' ? 'wss:' : 'ws:';
  // The access token travels in the studio's HttpOnly cookie, never in this URL (the studio took
  // it out of the address bar with a redirect on the first visit).
  const params = new URLSearchParams(location.search);
  const q = new URLSearchParams();
  if (params.get('rig')) q.set('rig', params.get('rig'));
  const ws = new WebSocket(`${proto}//${location.host}/ws${q.toString() ? '?' + q : ''}`);
  state.ws = ws;
  let handled = 0;
  ws.onopen = () => {
    state.connected = true; $('conn').textContent = 'connected'; $('conn').className = 'conn up';
    // Flow control: the studio keeps at most 6 messages in flight, so a page that renders slowly
    // sees the newest frame instead of a backlog waiting in the socket buffers.
    ws.send(JSON.stringify({ cmd: 'flow', window: 6 }));
  };
  ws.onclose = () => {
    state.connected = false;
    $('conn').textContent = 'disconnected — retrying'; $('conn').className = 'conn down';
    setTimeout(connect, 1500);
  };
  ws.onmessage = (e) => {
    handled++;
    if (ws.readyState === WebSocket.OPEN) ws.send(`{"cmd":"ack","n":${handled}}`);
    let m;
    try { m = JSON.parse(e.data); } catch { return; }
    m.receivedAt = performance.now();
    switch (m.type) {
      case 'hello':
        state.body = m.body;
        state.bodyNodes = new Map(m.body.nodes.map((n) => [n.id, n]));
        skeleton.setBody(m.body);
        setRigs(m.rigs, m.rig);
        break;
      case 'selected': setRigs(m.rigs, m.rig); finish(m); break;
      case 'pose': state.frame = m; break;
      case 'panel': state.panel = m; showPanel(m); break;
      case 'pong': state.rttMs = performance.now() - m.t; break;
      case 'reply': state.replies.push(m); log(m); finish(m); break;
      case 'error': state.errors.push(m); log({ cmd: 'error', ok: false, error: m.error }); finish(m); break;
    }
  };
}

function finish(m) {
  if (m.id && state.waiting.has(m.id)) { state.waiting.get(m.id)(m); state.waiting.delete(m.id); }
}

function setRigs(rigs, rig) {
  state.rigs = rigs || [];
  if (rig) state.rig = rig;
  const sel = $('rig');
  const want = [...new Set([...(state.rigs), ...(state.rig ? [state.rig] : [])])].sort();
  if ([...sel.options].map((o) => o.value).join() !== want.join()) {
    sel.replaceChildren(...want.map((r) => { const o = el('option', '', r); o.value = r; return o; }));
  }
  if (state.rig) sel.value = state.rig;
}

$('rig').addEventListener('change', (e) => {
  state.frame = null;
  send({ cmd: 'select', rig: e.target.value });
});

function showPanel(p) {
  if (p.rig !== state.rig) return;
  setRigs(p.rigs, p.rig);
  const on = $('online');
  on.textContent = `${p.online} of ${p.expected} units online`;
  on.className = `online${p.online < p.expected ? ' alert' : ''}`;
  panel.update(p, state.bodyNodes);
  $('ports').replaceChildren(...(p.ports || []).map((x) => el('div', '', `port ${x.path ?? '?'}: ${x.state ?? '?'}, rejected ${JSON.stringify(x.rejected ?? {})}`)));
  // Status replies the studio refused: shown as text, never as what they contained.
  $('malformed').replaceChildren(...(p.malformed || []).map((m) => el('div', 'bad', `malformed status from ${m.key}: ${m.error}`)));
  $('bridge').textContent = p.bridge
    ? `bridge: up ${fmt(p.bridge.uptime_s, 0)} s, published ${fmt(p.bridge.published)}, overflow ${fmt(p.bridge.publish_overflow)}` +
      (p.clock_offset_ms !== null ? `, clock offset ${fmt(p.clock_offset_ms, 1)} ms` : '')
    : 'bridge: no status answer';
  const pr = p.processors || [];
  $('processors').replaceChildren(...(pr.length
    ? pr.map((x) => el('div', '', `${x.name} → ${x.output ?? '?'}${x.publishes_pose ? ' (the pose shown)' : ''}: ${x.calibrated ? 'calibrated' : 'not calibrated'}${x.collecting_tpose ? ', collecting T-pose' : ''}, ${fmt(x.frames)} frames`))
    : ["no processor answers (the view shows each unit's own orientation)"]));
  const recs = p.recorders || [];
  state.recording = recs.some((r) => r.recording);
  $('recorders').replaceChildren(...(recs.length
    ? recs.map((r) => {
      const d = el('div', 'rec', el('b', '', r.name), ' ');
      d.dataset.recorder = r.name;
      if (r.recording) {
        d.append(el('span', 'on', '● REC'), ` ${r.session ?? ''} ${fmt(r.duration_s, 1)} s — received ${fmt(r.received)}, recovered ${fmt(r.recovered)}, lost ${fmt(r.lost)}, marks ${fmt(r.annotations ?? 0)}`);
      } else {
        d.append('idle');
      }
      return d;
    })
    : [el('span', 'small', 'no recorder answers for this rig')]));
  $('rec-start').disabled = !recs.length || state.recording;
  $('rec-stop').disabled = !state.recording;
  $('rec-mark').disabled = !state.recording;
  $('tpose').disabled = tposeBusy || !pr.some((x) => x.publishes_pose);
}

// T-pose: a visible countdown to get into the pose, then the processor collects for `hold` seconds.
let tposeBusy = false;
$('tpose').addEventListener('click', async () => {
  const count = Math.max(0, Math.min(10, Number($('tpose-countdown').value) || 0));
  const hold = Math.max(0.5, Math.min(10, Number($('tpose-seconds').value) || 2));
  const st = $('tpose-state');
  tposeBusy = true;
  $('tpose').disabled = true;
  st.className = 'state';
  const cd = $('countdown');
  for (let n = count; n > 0; n--) {
    cd.hidden = false; cd.textContent = `T-pose in ${n}`;
    st.textContent = `get into the T-pose: ${n}…`;
    await new Promise((r) => setTimeout(r, 1000));
  }
  cd.textContent = 'hold still'; cd.hidden = false;
  st.textContent = 'asking the processor…';
  const r = await send({ cmd: 'tpose', seconds: hold });
  if (r && r.ok) {
    const who = r.replies.map((x) => x.key.split('/').slice(-2, -1)[0]).join(', ');
    st.textContent = `acknowledged by ${who}: hold still for ${hold} s`;
    st.dataset.ack = 'true';
    const t0 = performance.now();
    while (performance.now() - t0 < hold * 1000) {
      cd.textContent = `hold ${((hold * 1000 - (performance.now() - t0)) / 1000).toFixed(1)} s`;
      await new Promise((res) => setTimeout(res, 100));
    }
    st.textContent = `T-pose done (acknowledged by ${who})`;
  } else {
    st.className = 'state bad';
    st.textContent = `T-pose failed: ${r ? r.error : 'not connected'}`;
    st.dataset.ack = 'false';
  }
  cd.hidden = true;
  tposeBusy = false;
  $('tpose').disabled = false;
});

function sessionName() {
  const v = $('session').value.trim();
  if (v) return v;
  const d = new Date(), p = (n) => String(n).padStart(2, '0');
  const name = `session-${d.getFullYear()}${p(d.getMonth() + 1)}${p(d.getDate())}-${p(d.getHours())}${p(d.getMinutes())}${p(d.getSeconds())}`;
  $('session').value = name;
  return name;
}
$('rec-start').addEventListener('click', () => send({ cmd: 'record_start', session: sessionName() }));
$('rec-stop').addEventListener('click', () => send({ cmd: 'record_stop' }));
$('rec-mark').addEventListener('click', () => {
  const t = $('mark-text').value.trim() || `mark ${new Date().toLocaleTimeString()}`;
  send({ cmd: 'record_mark', text: t });
});

// Reset asks once more before it pulses DTR (a reset restarts the unit and its calibration).
function confirmReset(sou, btn) {
  if (btn.classList.contains('confirm')) {
    btn.classList.remove('confirm');
    btn.textContent = sou === 'all' ? 'reset all' : 'reset';
    clearTimeout(btn._timer);
    send({ cmd: 'reset', sou });
    return;
  }
  btn.classList.add('confirm');
  btn.textContent = sou === 'all' ? 'confirm: reset every unit?' : `confirm reset ${sou}?`;
  btn._timer = setTimeout(() => { btn.classList.remove('confirm'); btn.textContent = sou === 'all' ? 'reset all' : 'reset'; }, 4000);
}
$('reset-all').addEventListener('click', (e) => confirmReset('all', e.target));

// Render loop: the latest frame only, drawn only when something changed (a new frame, the camera,
// the mouse, the window) so a page left open costs little; frame rate and the shown frame's age on screen.
let frames = 0, fpsAt = performance.now(), fps = 0, dirty = true;
skeleton.controls.addEventListener('change', () => { dirty = true; });
$('c').addEventListener('pointermove', () => { dirty = true; });
window.addEventListener('resize', () => { dirty = true; });
function loop() {
  const f = state.frame;
  if (f && state.body && f !== state.shown && f.rig === state.rig) {
    skeleton.apply(f);
    state.shown = f;
    dirty = true;
  }
  if (dirty) {
    skeleton.render();
    frames++;
    dirty = false;
  }
  const now = performance.now();
  if (now - fpsAt >= 1000) { fps = frames * 1000 / (now - fpsAt); frames = 0; fpsAt = now; }
  $('fps').textContent = `${fps.toFixed(0)} fps`;
  const s = state.shown;
  if (s && s.age_ms !== null && s.age_ms !== undefined) {
    const age = s.age_ms + (now - s.receivedAt) + (state.rttMs ? state.rttMs / 2 : 0);
    $('age').textContent = `age ${age.toFixed(0)} ms`;
  } else {
    $('age').textContent = 'age –';
  }
  const src = s ? (s.source === 'pose' ? `pose mocap/${s.rig}/pose #${s.seq}` : `units' own orientation (no processor)`) : 'no data';
  $('source').textContent = src;
  $('banner').hidden = !(s && s.source === 'sou');
  $('banner').textContent = "No processor publishes mocap/" + (state.rig || '…') + "/pose: each segment shows its unit's own orientation, uncalibrated.";
  requestAnimationFrame(loop);
}
requestAnimationFrame(loop);
setInterval(() => { if (state.connected) state.ws.send(JSON.stringify({ cmd: 'ping', t: performance.now() })); }, 2000);
connect();
