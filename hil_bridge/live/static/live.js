// The live view's page: strip charts (uPlot), the run's state and counters, the clock and the
// parameter panel. Everything comes over one websocket (hil_bridge/live/server.py); a request is
// checked by the server, which answers "refused" with the reason or "sent".
"use strict";

const ROLES = ["plant", "controller"];
const COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf"];
const hil = {
  mode: "live", meta: {}, state: {}, stats: {}, rows: {plant: [], controller: []}, applied: [], thd: [],
  panels: null, charts: [], cursorT: null, lastStats: null, rtf: null, dirty: true,
};
window.hil = hil;
const KEEP = 3000;

function $(id) { return document.getElementById(id); }

function columnIndex(role) {
  const m = hil.meta[role];
  if (!m) return null;
  if (!m._index) m._index = Object.fromEntries(m.columns.map((c, i) => [c, i]));
  return m._index;
}

function expand(series) {  // "plant.*state" -> every column of that group
  const out = [];
  for (const s of series) {
    const [role, col] = s.split(".");
    if (col.startsWith("*")) {
      const g = (hil.meta[role] && hil.meta[role].groups || {})[col.slice(1)] || [];
      g.slice(0, 8).forEach(c => out.push(`${role}.${c}`));
    } else out.push(s);
  }
  return out.filter(s => { const [r, c] = s.split("."); const ix = columnIndex(r); return ix && c in ix; });
}

function rateHz() { return (hil.meta.plant || hil.meta.controller || {}).rate_hz || 1; }

function alignedData(series) {
  // x: the time of each plant row (or controller row when there is no plant record)
  const base = hil.rows.plant.length ? "plant" : "controller";
  const baseRows = hil.rows[base];
  const byTick = {};
  for (const role of ROLES) {
    if (role === base) continue;
    const m = new Map();
    for (const [tick, row] of hil.rows[role]) m.set(tick, row);
    byTick[role] = m;
  }
  const xs = baseRows.map(([, row]) => row[1]);
  const cols = series.map(s => {
    const [role, col] = s.split(".");
    const i = columnIndex(role)[col];
    if (role === base) return baseRows.map(([, row]) => row[i]);
    return baseRows.map(([tick]) => { const r = byTick[role].get(tick); return r ? r[i] : null; });
  });
  return [xs, ...cols];
}

function markersPlugin() {
  return {hooks: {draw: [u => {
    const ctx = u.ctx;
    ctx.save();
    ctx.lineWidth = 1;
    for (const a of hil.applied) {
      const x = u.valToPos(a.tick / rateHz(), "x", true);
      if (x < u.bbox.left || x > u.bbox.left + u.bbox.width) continue;
      ctx.strokeStyle = "#a0a"; ctx.setLineDash([4, 3]);
      ctx.beginPath(); ctx.moveTo(x, u.bbox.top); ctx.lineTo(x, u.bbox.top + u.bbox.height); ctx.stroke();
    }
    if (hil.cursorT !== null) {
      const x = u.valToPos(hil.cursorT, "x", true);
      ctx.strokeStyle = "#000"; ctx.setLineDash([]);
      ctx.beginPath(); ctx.moveTo(x, u.bbox.top); ctx.lineTo(x, u.bbox.top + u.bbox.height); ctx.stroke();
    }
    ctx.restore();
  }]}};
}

function thdData(index, series, limit) {
  // x: the end of each window (s); one THD series (%) per signal, then the limit line
  const entries = hil.thd.filter(e => e.panel === index);
  return [entries.map(e => e.t_s), ...series.map(s => entries.map(e => e.values[s] ?? null)),
          entries.map(() => limit)];
}

function showTHD(ch) {
  const last = hil.thd.filter(e => e.panel === ch.index).pop();
  ch.numbers.innerHTML = ch.series.map(s => {
    const v = last ? last.values[s] : null;
    const over = v !== null && v !== undefined && v > ch.limit;
    return `<span class="thd-value${over ? " over" : ""}" data-signal="${s}">${s}: ` +
      `<b>${v === null || v === undefined ? "-" : v.toFixed(2)}</b> %</span>`;
  }).join(" ") + (last ? ` <span class="thd-window">(ticks ${last.from_tick}..${last.tick})</span>` : "");
}

function buildCharts() {
  if (!hil.panels || !Object.keys(hil.meta).length || hil.charts.length) return;
  const host = $("charts");
  hil.panels.forEach((p, index) => {
    const series = p.kind === "thd" ? p.signals : expand(p.signals);
    if (!series.length) return;
    const div = document.createElement("div");
    div.className = "chart";
    div.innerHTML = `<h3>${p.title}</h3>`;
    host.appendChild(div);
    if (p.kind === "thd") {
      const numbers = document.createElement("div");
      numbers.className = "thd";
      div.appendChild(numbers);
      const opts = {
        width: 420, height: 160, legend: {show: true}, scales: {x: {time: false}},
        series: [{label: "t (s)"}, ...series.map((s, i) => ({label: `THD ${s} (%)`, stroke: COLORS[i % COLORS.length],
                                                             width: 1, points: {show: true}})),
                 {label: `limit ${p.limit_pct} %`, stroke: "#b00", dash: [5, 4], width: 1}],
      };
      const u = new uPlot(opts, thdData(index, series, p.limit_pct), div);
      hil.charts.push({kind: "thd", u, series, index, numbers, limit: p.limit_pct});
      return;
    }
    if (p.kind === "xy") {
      const c = document.createElement("canvas");
      c.width = 420; c.height = 200; div.appendChild(c);
      hil.charts.push({kind: "xy", canvas: c, series});
      return;
    }
    const opts = {
      width: 420, height: 180, legend: {show: true}, scales: {x: {time: false}},
      series: [{label: "t (s)"}, ...series.map((s, i) => ({label: s, stroke: COLORS[i % COLORS.length],
                                                           width: 1}))],
      plugins: [markersPlugin()],
    };
    const u = new uPlot(opts, alignedData(series), div);
    hil.charts.push({kind: "line", u, series});
  });
}

function drawXY(ch) {
  const d = alignedData(ch.series);
  const ctx = ch.canvas.getContext("2d");
  const W = ch.canvas.width, H = ch.canvas.height;
  ctx.clearRect(0, 0, W, H);
  const pts = [];
  for (let k = 1; k + 1 < d.length; k += 2) pts.push([d[k], d[k + 1]]);
  let lo = Infinity, hi = -Infinity;
  for (const [xs, ys] of pts) for (const v of [...xs, ...ys]) if (v !== null) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  if (!isFinite(lo)) return;
  const span = (hi - lo) || 1, s = Math.min(W, H) / span * 0.9;
  const px = v => W / 2 + (v - (lo + hi) / 2) * s, py = v => H / 2 - (v - (lo + hi) / 2) * s;
  pts.forEach(([xs, ys], j) => {
    ctx.strokeStyle = COLORS[j]; ctx.beginPath();
    xs.forEach((x, i) => { if (x === null || ys[i] === null) return; i ? ctx.lineTo(px(x), py(ys[i])) : ctx.moveTo(px(x), py(ys[i])); });
    ctx.stroke();
  });
}

function histogram(canvasId, values, label) {
  const c = $(canvasId), ctx = c.getContext("2d");
  ctx.clearRect(0, 0, c.width, c.height);
  const v = values.filter(x => x !== null && x >= 0);
  ctx.fillStyle = "#333"; ctx.font = "11px sans-serif";
  if (!v.length) { ctx.fillText(`${label}: no samples`, 4, 12); return; }
  const lo = Math.min(...v), hi = Math.max(...v), bins = 30, n = new Array(bins).fill(0);
  for (const x of v) n[Math.min(bins - 1, Math.floor((x - lo) / ((hi - lo) || 1) * bins))]++;
  const top = Math.max(...n), w = c.width / bins;
  ctx.fillStyle = "#69c";
  n.forEach((k, i) => ctx.fillRect(i * w, c.height - 14 - k / top * (c.height - 28), w - 1, k / top * (c.height - 28)));
  ctx.fillStyle = "#333";
  ctx.fillText(`${label}: ${lo.toFixed(1)} .. ${hi.toFixed(1)} µs, n = ${v.length}`, 4, 12);
}

function redraw() {
  if (!hil.dirty) return;
  hil.dirty = false;
  buildCharts();
  for (const ch of hil.charts) {
    if (ch.kind === "xy") drawXY(ch);
    else if (ch.kind === "thd") { ch.u.setData(thdData(ch.index, ch.series, ch.limit)); showTHD(ch); }
    else ch.u.setData(alignedData(ch.series));
  }
  const ix = columnIndex("plant");
  if (ix) {
    const rows = hil.rows.plant;
    histogram("hist-rtt", rows.map(([, r]) => r[ix.rtt_ns] / 1000), "round trip");
    histogram("hist-late", rows.map(([, r]) => r[ix.lateness_ns] / 1000), "lateness");
  }
  showStatus();
  if (hil.mode === "view") showCursorValues();
}

function lastTick() {
  const r = hil.rows.plant.length ? hil.rows.plant : hil.rows.controller;
  const st = (hil.state.plant || {}).tick;
  return Math.max(r.length ? r[r.length - 1][0] : 0, st || 0);
}

function showStatus() {
  const m = hil.meta.plant || hil.meta.controller || {};
  $("title").textContent = `${m.name || "run"} (${m.plant || "?"}, ${m.mode || "?"}, ${m.rate_hz || "?"} Hz)` +
    (hil.mode === "view" ? ` - finished run ${hil.run}` : "");
  for (const role of ROLES) {
    const s = hil.state[role];
    $(`state-${role}`).textContent = s ? s.state + (s.reason ? `: ${s.reason}` : "") : "waiting";
  }
  const tick = lastTick();
  $("tick").textContent = tick;
  $("time").textContent = (tick / rateHz()).toFixed(3);
  $("rtf").textContent = hil.rtf === null ? "-" : hil.rtf.toFixed(2);
  $("missed").textContent = (hil.stats.plant || {}).missed || 0;
  const c = {};
  for (const role of ROLES) {
    const s = hil.stats[role];
    if (s) c[role] = {link: s.link, chains: s.chains, tap: s.tap};
  }
  $("counters").textContent = JSON.stringify(c, null, 1);
}

function showParams() {
  // The controller's meta comes again and again: the table is built once per set of names, and
  // after that only the values no one is editing are brought up to date.
  const body = $("params").querySelector("tbody");
  const tun = (hil.meta.controller || {}).tunables || [];
  const names = tun.map(t => t.name).join(",") + "|" + hil.mode;
  if (body.dataset.names === names) {
    for (const t of tun) {
      const input = body.querySelector(`tr[data-name="${t.name}"] .pvalue`);
      if (input && !input.dataset.edited && document.activeElement !== input) input.value = t.value;
    }
    return;
  }
  body.dataset.names = names;
  body.innerHTML = "";
  const row = (name, value, limits, fixed, nameEditable) => {
    const tr = document.createElement("tr");
    if (fixed) tr.className = "fixed";
    tr.innerHTML = `<td>${nameEditable ? '<input class="pname" placeholder="name">' : name}</td>` +
      `<td><input class="pvalue" value="${value}"></td><td>${limits}</td><td><button>Set</button></td>`;
    tr.dataset.name = name;
    tr.querySelector(".pvalue").oninput = ev => { ev.target.dataset.edited = "1"; };
    tr.querySelector("button").onclick = () => {
      delete tr.querySelector(".pvalue").dataset.edited;
      const n = nameEditable ? tr.querySelector(".pname").value : name;
      const text = tr.querySelector(".pvalue").value.trim();
      const num = /^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$/.test(text) ? Number(text) : text;
      send({op: "set", name: n, value: num});
    };
    body.appendChild(tr);
  };
  for (const t of tun) row(t.name, t.value, `[${t.low}, ${t.high}] ${t.unit}` + (t.live ? "" : " (fixed)"), !t.live, false);
  if (hil.mode === "live") row("", "", "", false, true);
}

function showApplied() {
  $("applied").innerHTML = hil.applied.map(a => `<li>tick ${a.tick}: ${a.name} ${a.old ?? ""} &rarr; ${a.value}</li>`).join("");
}

function message(text, kind) { const m = $("message"); m.textContent = text; m.className = kind; }

let ws = null;
function send(req) {
  if (!ws || ws.readyState !== 1) { message("refused: the page is not connected", "refused"); return; }
  ws.send(JSON.stringify(req));
}

function take(msg) {
  const role = msg.role;
  switch (msg.t) {
    case "meta": {
      const had = !!hil.meta[role];
      hil.meta[role] = msg;
      if (role === "controller") showParams();
      if (!had && !hil.panels) loadPanels();
      break;
    }
    case "state": hil.state[role] = msg; break;
    case "stats": {
      if (role === "plant") {
        const now = performance.now();
        if (hil.lastStats && msg.tick > hil.lastStats.tick && now > hil.lastStats.at) {
          hil.rtf = (msg.tick - hil.lastStats.tick) / rateHz() / ((now - hil.lastStats.at) / 1000);
        }
        hil.lastStats = {tick: msg.tick, at: now};
      }
      hil.stats[role] = msg;
      break;
    }
    case "rows": {
      const r = hil.rows[role];
      for (const row of msg.rows) r.push([row[0], row]);
      if (r.length > KEEP * 1.2) r.splice(0, r.length - KEEP);
      break;
    }
    case "applied": hil.applied.push(msg); showApplied(); break;
    case "thd": hil.thd.push(msg); if (hil.thd.length > KEEP) hil.thd.shift(); break;
    case "refused": message(`refused by the ${role}: ${msg.reason}`, "refused"); break;
  }
  hil.dirty = true;
}

async function loadPanels() {
  hil.panels = await (await fetch("/panels")).json();
  hil.dirty = true;
}

function showCursorValues() {
  const rows = hil.rows.plant.length ? hil.rows.plant : hil.rows.controller;
  if (!rows.length) return;
  const t0 = rows[0][1][1], t1 = rows[rows.length - 1][1][1];
  const f = Number($("cursor").value) / 1000;
  hil.cursorT = t0 + f * (t1 - t0);
  $("cursor-t").textContent = `t = ${hil.cursorT.toFixed(3)} s`;
  const seen = new Set(), out = [];
  for (const ch of hil.charts) for (const s of ch.series) {
    if (seen.has(s)) continue;
    seen.add(s);
    const [role, col] = s.split(".");
    const rr = hil.rows[role];
    if (!rr.length) continue;
    let best = rr[0];
    for (const r of rr) { if (Math.abs(r[1][1] - hil.cursorT) < Math.abs(best[1][1] - hil.cursorT)) best = r; }
    out.push(`<tr><td>${s}</td><td>${best[1][columnIndex(role)[col]]?.toPrecision(5)}</td></tr>`);
  }
  $("cursor-values").innerHTML = out.join("");
  for (const ch of hil.charts) if (ch.u) ch.u.redraw(false);
}

function hello(msg) {
  hil.mode = msg.mode;
  hil.meta = msg.meta || {};
  hil.state = msg.state || {};
  hil.stats = msg.stats || {};
  hil.applied = msg.applied || [];
  hil.thd = msg.thd || [];
  hil.run = msg.run;
  for (const role of ROLES) hil.rows[role] = ((msg.rows || {})[role] || []).map(([tick, row]) => [row[0], row]);
  if (msg.mode === "view") {
    hil.panels = msg.panels;
    $("clock").hidden = true;
    $("cursor-box").hidden = false;
    $("cursor").oninput = () => { hil.dirty = true; };
  } else if (Object.keys(hil.meta).length) loadPanels();
  showParams();
  showApplied();
  hil.dirty = true;
}

function connect() {
  ws = new WebSocket(`ws://${location.host}/ws`);
  ws.onmessage = ev => {
    const msg = JSON.parse(ev.data);
    if (msg.t === "hello") hello(msg);
    else if (msg.t === "batch") msg.messages.forEach(take);
    else if (msg.t === "refused") message(`refused: ${msg.reason}`, "refused");
    else if (msg.t === "sent") message(`sent: ${JSON.stringify(msg.request)}`, "sent");
  };
  ws.onclose = () => { $("state-plant").textContent += " (view disconnected)"; };
}

$("pause").onclick = () => send({op: "pause"});
$("resume").onclick = () => send({op: "resume"});
$("step").onclick = () => {
  const text = $("step-n").value.trim();
  send({op: "step", n: /^\d+$/.test(text) ? Number(text) : text});
};
if (typeof uPlot === "undefined") {
  document.body.insertAdjacentHTML("afterbegin", "<p style='color:#b00'>uPlot is missing: run make setup " +
    "(it vendors uPlot from npm into hil_bridge/live/static/vendor)</p>");
}
setInterval(redraw, 200);
connect();
