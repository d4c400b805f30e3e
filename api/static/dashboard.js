// fdir dashboard: the fleet, one satellite's live plots and alert timeline, the model
// registry. Data: the API's JSON endpoints, and /live (server-sent events: a snapshot of
// the points kept, then points and alert events as they come; the browser reconnects by
// itself and every new connection starts with a snapshot). No request leaves this server.
"use strict";

const SEVERITIES = ["WATCH", "WARNING", "DISTRESS", "CRITICAL"];
const STATE_CLASS = { nominal: "nominal", watch: "watch", warning: "warning",
  "telemetry gap": "gap", distress: "distress", critical: "critical" };
const SENSOR_STYLE = {  // Okabe-Ito colours, told apart by dash as well
  magnetometer: { stroke: "#56b4e9", dash: [] },
  horizon_sensor: { stroke: "#e69f00", dash: [9, 4] },
  sun_sensor: { stroke: "#f0e442", dash: [] },
  star_tracker: { stroke: "#cc79a7", dash: [2, 3] },
};
const SPAN_FILL = { WATCH: "rgba(76,155,232,.20)", WARNING: "rgba(242,193,78,.22)",
  DISTRESS: "rgba(240,140,58,.26)", CRITICAL: "rgba(255,95,162,.28)" };
const ECLIPSE_FILL = "rgba(140,150,190,.16)";
const ANOMALY_STRIP = "#e6ebf1";  // the simulator's truth: an anomaly is injected
const POINTS_KEPT = 3600;
const LOG_FLOOR = 1e-4;
const FLEET_EVERY_MS = 2000;
const OPEN_EVERY_MS = 5000;
const MODELS_EVERY_MS = 10000;
const TIMELINE_ROWS = 200;
const DETAILS_FETCHED = 30;

const S = {
  view: "fleet", selected: null, fleet: null, open: new Map(), points: {},
  timeline: new Map(), timelineOf: null, details: new Map(), charts: {}, chartKeys: {},
  token: sessionStorage.getItem("fdir.token") || "",
  operator: sessionStorage.getItem("fdir.operator") || "operator",
  drawQueued: false, lastDraw: 0,
};

const $ = (sel, root = document) => root.querySelector(sel);
const el = (tag, attrs = {}, ...children) => {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") node.className = v;
    else if (k === "text") node.textContent = v;
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v === true ? "" : v);
  }
  for (const child of children.flat()) {
    if (child !== null && child !== undefined) node.append(child);
  }
  return node;
};

function toast(text, bad = false) {
  const box = $("#toast");
  box.textContent = text;
  box.className = bad ? "bad" : "";
  box.hidden = false;
  clearTimeout(toast.timer);
  toast.timer = setTimeout(() => { box.hidden = true; }, bad ? 6000 : 3000);
}

async function getJSON(path) {
  const response = await fetch(path, { headers: { Accept: "application/json" } });
  if (!response.ok) throw new Error(`${path}: HTTP ${response.status}`);
  return response.json();
}

function quietly(promise, what) {
  return promise.catch((error) => toast(`${what}: ${error.message}`, true));
}

// --- formatting --------------------------------------------------------------------------

function severityBadge(severity) {
  const cls = (severity || "").toLowerCase();
  return el("span", { class: `sev ${cls}`, text: severity });
}

function stateBadge(state) {
  return el("span", { class: `sev ${STATE_CLASS[state] || "nominal"}`, text: state });
}

function age(seconds) {
  if (seconds === null || seconds === undefined) return "–";
  if (seconds < 1) return "now";
  if (seconds < 90) return `${seconds.toFixed(0)} s ago`;
  if (seconds < 5400) return `${(seconds / 60).toFixed(0)} min ago`;
  return `${(seconds / 3600).toFixed(1)} h ago`;
}

const utcTime = (iso) => (iso ? iso.replace("T", " ").replace(/(\.\d+)?Z$/, "") : "–");
const severityRank = (s) => SEVERITIES.indexOf(s);
const worse = (a, b) => (severityRank(b) > severityRank(a) ? b : a);

// what an alert is now, and the worst it reached when that was worse: "WATCH (peak CRITICAL)",
// each with its own label and mark
function severityCell(alert) {
  const peak = alert.peak_severity;
  if (!peak || severityRank(peak) <= severityRank(alert.severity)) {
    return el("td", {}, severityBadge(alert.severity));
  }
  return el("td", {}, severityBadge(alert.severity),
    el("span", { class: "peak" }, " (peak ", severityBadge(peak), ")"));
}

// --- operator access ---------------------------------------------------------------------

function showAccess() {
  $("#token").value = S.token;
  $("#operator").value = S.operator;
  $("#token-state").textContent = S.token ? "can acknowledge" : "read only";
  for (const button of document.querySelectorAll("button.ack")) {
    button.disabled = !S.token;
    button.title = S.token ? "Acknowledge this alert" : "Enter the API token to acknowledge";
  }
}

$("#access").addEventListener("submit", (event) => {
  event.preventDefault();
  S.token = $("#token").value.trim();
  S.operator = $("#operator").value.trim() || "operator";
  sessionStorage.setItem("fdir.token", S.token);
  sessionStorage.setItem("fdir.operator", S.operator);
  showAccess();
});

async function acknowledge(alertId) {
  const response = await fetch(`/alerts/${encodeURIComponent(alertId)}/ack`, {
    method: "POST",
    headers: { "Content-Type": "application/json", Authorization: `Bearer ${S.token}` },
    body: JSON.stringify({ by: S.operator }),
  });
  if (response.status === 401) { toast("The API token was refused: check it", true); return; }
  if (!response.ok) { toast(`Acknowledgement failed: HTTP ${response.status}`, true); return; }
  const alert = await response.json();
  for (const table of [S.open, S.timeline]) {
    const row = table.get(alertId);
    if (row) Object.assign(row, { acked: true, acked_by: alert.acked_by, acked_at: alert.acked_at });
  }
  S.details.set(alertId, alert);
  toast(`Alert ${alertId} acknowledged by ${alert.acked_by}`);
  renderOpen();
  renderTimeline();
}

function ackCell(alert) {
  if (alert.acked) {
    return el("td", { class: "acked", title: alert.acked_at || "" },
      `✓ ${alert.acked_by || "acknowledged"}`);
  }
  return el("td", {}, el("button", {
    class: "ack", "data-ack": alert.id, disabled: !S.token,
    title: S.token ? "Acknowledge this alert" : "Enter the API token to acknowledge",
    onclick: (event) => { event.stopPropagation(); quietly(acknowledge(alert.id), "ack"); },
  }, "Acknowledge"));
}

// --- fleet -------------------------------------------------------------------------------

async function loadFleet() {
  S.fleet = await getJSON("/fleet");
  renderFleet();
  renderSatelliteChoices();
}

async function loadOpen() {
  const page = await getJSON("/alerts?status=open&limit=1000");
  const fresh = new Map(page.items.map((a) => [a.id, { ...a, shownAt: S.open.get(a.id)?.shownAt }]));
  for (const [id, alert] of S.open) {  // an alert opened live but not yet read back
    if (!fresh.has(id) && alert.live && Date.now() - alert.live < OPEN_EVERY_MS) fresh.set(id, alert);
  }
  S.open = fresh;
  renderOpen();
  renderFleet();
}

function openBySatellite() {
  const out = {};
  for (const alert of S.open.values()) (out[alert.satellite] ||= []).push(alert);
  return out;
}

function renderFleet() {
  const body = $("#fleet-table tbody");
  const fleet = S.fleet;
  if (!fleet) return;
  const open = openBySatellite();
  $("#fleet-note").textContent = fleet.live ? `${fleet.satellites.length} satellite(s) · live`
    : `${fleet.satellites.length} satellite(s) · no live feed (start the API with --connect)`;
  const rows = fleet.satellites.map((sat) => {
    const alerts = (open[sat.satellite] || []).sort((a, b) => severityRank(b.severity) - severityRank(a.severity));
    return el("tr", { class: "clickable", "data-satellite": sat.satellite,
      onclick: () => { S.selected = sat.satellite; show("satellite"); } },
      el("td", {}, stateBadge(sat.state)),
      el("td", { class: "mono", text: sat.satellite }),
      el("td", {}, alerts.length ? alerts.map((a) => el("span", { class: "chip", "data-alert-id": a.id,
        "data-shown-at": a.shownAt || "" }, severityBadge(a.severity), a.sensor)) : el("span", { class: "muted", text: "none" })),
      el("td", {}, sat.excluded === null ? el("span", { class: "muted", text: "unknown" })
        : sat.excluded.length ? sat.excluded.map((s) => el("span", { class: "chip excluded", text: s }))
          : el("span", { class: "muted", text: "none" })),
      el("td", { class: "num", text: age(sat.last_sample_age_s) }),
      el("td", { text: sat.mode || "–" }),
      el("td", { class: "mono", text: sat.model_version || fleet.model_version || "–" }));
  });
  const past = fleet.history_only.length;
  const none = "No satellite live, reported by a diagnosis or with an alert open"
    + (past ? `; the store holds the alert history of ${past} (${fleet.history_only.slice(0, 3).join(", ")}`
      + `${past > 3 ? ", …" : ""}): choose one under Satellite.` : ".");
  body.replaceChildren(...(rows.length ? rows : [el("tr", { class: "empty-row" },
    el("td", { colspan: 7, text: none }))]));
  renderKpis();
}

function kpi(label, value, sub) {
  return el("div", { class: "kpi" }, el("div", { class: "label", text: label }),
    el("div", { class: "value" }, value), el("div", { class: "sub", text: sub || "" }));
}

function renderKpis() {
  const fleet = S.fleet;
  if (!fleet) return;
  const worst = fleet.satellites.length ? fleet.satellites[0].state : null;
  const open = [...S.open.values()];
  const unacked = open.filter((a) => !a.acked).length;
  const excluded = fleet.satellites.reduce((n, s) => n + (s.excluded ? s.excluded.length : 0), 0);
  const lag = S.lastPointAt ? (Date.now() - S.lastPointAt) / 1e3 : null;
  $("#kpis").replaceChildren(
    kpi("Satellites", String(fleet.satellites.length), fleet.live ? "live feed on" : "from the store only"),
    kpi("Worst state", worst ? stateBadge(worst) : "–", worst ? fleet.satellites[0].satellite : ""),
    kpi("Open alerts", String(open.length), `${unacked} not acknowledged`),
    kpi("Sensors excluded", String(excluded), "from the estimators' last estimates"),
    kpi("Last live sample", lag === null ? "–" : lag < 1 ? "< 1 s" : age(lag).replace(" ago", ""),
      fleet.model_version ? `model ${fleet.model_version.split("(")[0]}` : ""));
}

function renderOpen() {
  const body = $("#open-table tbody");
  const alerts = [...S.open.values()].sort((a, b) => severityRank(b.severity) - severityRank(a.severity)
    || (b.opened_t_s || 0) - (a.opened_t_s || 0));
  const rows = alerts.map((a) => el("tr", { "data-alert-id": a.id, class: a.fresh ? "fresh" : "" },
    severityCell(a),
    el("td", { class: "mono", text: a.satellite }),
    el("td", { text: a.sensor }),
    el("td", { text: a.kind || "sensor" }),
    el("td", { class: "mono", text: utcTime(a.opened_time) }),
    el("td", { text: a.reason || "" }),
    ackCell(a)));
  body.replaceChildren(...(rows.length ? rows : [el("tr", { class: "empty-row" },
    el("td", { colspan: 7, text: "No open alert." }))]));
  for (const a of alerts) a.fresh = false;
}

// --- satellite view ----------------------------------------------------------------------

function satellites() {
  const names = new Set(Object.keys(S.points));
  for (const sat of (S.fleet ? S.fleet.satellites : [])) names.add(sat.satellite);
  for (const sat of (S.fleet ? S.fleet.history_only : [])) names.add(sat);
  return [...names].sort();
}

function renderSatelliteChoices() {
  const select = $("#sat-select");
  const names = satellites();
  if (!S.selected && names.length) {
    S.selected = S.fleet && S.fleet.satellites.length ? S.fleet.satellites[0].satellite : names[0];
  }
  const current = [...select.options].map((o) => o.value).join();
  if (current !== names.join()) {
    select.replaceChildren(...names.map((n) => el("option", { value: n, text: n })));
  }
  if (S.selected) select.value = S.selected;
  renderSatelliteHead();
}

$("#sat-select").addEventListener("change", (event) => {
  S.selected = event.target.value;
  S.timelineOf = null;
  refreshSatellite();
});
$("#window").addEventListener("change", () => draw(true));

function renderSatelliteHead() {
  const sat = S.fleet && S.fleet.satellites.find((s) => s.satellite === S.selected);
  const points = S.points[S.selected] || [];
  const last = points[points.length - 1];
  $("#sat-state").replaceChildren(sat ? stateBadge(sat.state) : "");
  const excluded = last ? last.excluded : sat ? sat.excluded : null;
  $("#sat-excluded").replaceChildren(...(excluded && excluded.length
    ? [el("span", { class: "muted", text: "excluded " }), ...excluded.map((s) => el("span", { class: "chip excluded", text: s }))]
    : [el("span", { class: "muted", text: excluded ? "all sensors in the filter" : "" })]));
  const bits = [];
  if (last) bits.push(`mode ${last.mode}`, `t = ${last.t_s.toFixed(0)} s`, new Date(last.x * 1e3).toISOString().slice(0, 19).replace("T", " ") + " UTC");
  if (sat) bits.push(`last sample ${age(sat.last_sample_age_s)}`);
  $("#sat-meta").textContent = bits.join(" · ");
}

async function loadTimeline(satellite) {
  const q = `satellite=${encodeURIComponent(satellite)}`;
  const first = await getJSON(`/alerts?${q}&limit=1`);
  const offset = Math.max(0, first.total - TIMELINE_ROWS);
  const page = await getJSON(`/alerts?${q}&limit=${TIMELINE_ROWS}&offset=${offset}`);
  if (satellite !== S.selected) return;
  S.timeline = new Map(page.items.map((a) => [a.id, a]));
  S.timelineOf = satellite;
  renderTimeline();
  const latest = [...S.timeline.values()].sort((a, b) => b.opened_t_s - a.opened_t_s).slice(0, DETAILS_FETCHED);
  await Promise.all(latest.filter((a) => !S.details.has(a.id)).map((a) => loadDetails(a.id)));
  renderTimeline();
}

async function loadDetails(alertId) {
  const detail = await getJSON(`/alerts/${encodeURIComponent(alertId)}`);
  S.details.set(alertId, detail);
  return detail;
}

function commandCell(alertId) {
  const detail = S.details.get(alertId);
  if (!detail) return el("td", { class: "muted", text: "…" });
  if (!detail.commands.length) return el("td", { class: "muted", text: "none" });
  return el("td", {}, detail.commands.slice(-3).map((c) => el("div", { class: "mono", title: c.reply_reason || "" },
    `${c.action} ${c.sensor} → `,
    el("strong", { text: c.reply_status === "not_sent" ? "not sent (replayed)" : c.reply_status || "pending" }),
    c.latency_ms !== null && c.latency_ms !== undefined ? ` · ${c.latency_ms.toFixed(1)} ms` : "")),
  detail.commands.length > 3 ? el("div", { class: "muted", text: `+${detail.commands.length - 3} earlier` }) : null);
}

function renderTimeline() {
  const body = $("#timeline tbody");
  if (S.timelineOf !== S.selected) {
    body.replaceChildren(el("tr", { class: "empty-row" }, el("td", { colspan: 7, text: "Loading…" })));
    return;
  }
  const alerts = [...S.timeline.values()].sort((a, b) => b.opened_t_s - a.opened_t_s);
  const rows = alerts.map((a) => el("tr", { "data-alert-id": a.id, class: a.fresh ? "fresh" : "" },
    el("td", { class: "mono", text: utcTime(a.opened_time) }),
    severityCell(a),
    el("td", {}, a.sensor, a.kind && a.kind !== "sensor" ? el("div", { class: "muted", text: a.kind }) : null),
    el("td", {}, a.status === "open" ? el("strong", { text: "open" })
      : el("span", { title: a.close_reason || "" }, `closed after ${((a.closed_t_s ?? a.updated_t_s) - a.opened_t_s).toFixed(0)} s`)),
    commandCell(a.id),
    el("td", { text: a.reason }),
    ackCell(a)));
  body.replaceChildren(...(rows.length ? rows : [el("tr", { class: "empty-row" },
    el("td", { colspan: 7, text: "No alert for this satellite." }))]));
  for (const a of alerts) a.fresh = false;
}

function refreshSatellite() {
  renderSatelliteChoices();
  draw(true);
}

// --- charts ------------------------------------------------------------------------------

function spans(points, flag) {
  const out = [];
  let start = null;
  for (const p of points) {
    if (flag(p)) { if (start === null) start = p.x; }
    else if (start !== null) { out.push([start, p.x]); start = null; }
  }
  if (start !== null && points.length) out.push([start, points[points.length - 1].x]);
  return out;
}

function shade(u, regions) {
  const { ctx, bbox } = u;
  ctx.save();
  ctx.beginPath();
  ctx.rect(bbox.left, bbox.top, bbox.width, bbox.height);
  ctx.clip();
  const strip = 3 * devicePixelRatio;
  for (const [x0, x1, fill, top, bottom] of regions) {
    const a = u.valToPos(x0, "x", true);
    const width = Math.max(u.valToPos(x1, "x", true) - a, 1);
    if (fill) { ctx.fillStyle = fill; ctx.fillRect(a, bbox.top, width, bbox.height); }
    if (top) { ctx.fillStyle = top; ctx.fillRect(a, bbox.top, width, strip); }
    if (bottom) { ctx.fillStyle = bottom; ctx.fillRect(a, bbox.top + bbox.height - strip, width, strip); }
  }
  ctx.restore();
}

function regionsFor(points) {
  const out = spans(points, (p) => p.eclipse).map(([a, b]) => [a, b, ECLIPSE_FILL, null, null]);
  for (const [a, b] of spans(points, (p) => p.anomalies && p.anomalies.length)) {
    out.push([a, b, null, null, ANOMALY_STRIP]);
  }
  if (!points.length) return out;
  const last = points[points.length - 1];
  const offset = last.x - last.t_s;
  if (S.timelineOf === S.selected) {
    for (const a of S.timeline.values()) {
      const end = a.status === "open" ? last.t_s : (a.closed_t_s ?? a.updated_t_s);
      out.push([a.opened_t_s + offset, end + offset, SPAN_FILL[a.severity] || SPAN_FILL.WATCH,
        getComputedStyle(document.documentElement).getPropertyValue(`--${a.severity.toLowerCase()}`) || null]);
    }
  }
  return out;
}

const AXIS = { stroke: "#8b97a7", grid: { stroke: "#222b36", width: 1 }, ticks: { stroke: "#2a3441", width: 1 } };

function makeChart(id, series, { log = false, label = "" } = {}) {
  const box = document.getElementById(id);
  const width = Math.max(box.clientWidth, 300);
  const opts = {
    width, height: 210,
    tzDate: (ts) => uPlot.tzDate(new Date(ts * 1e3), "Etc/UTC"),
    scales: { x: { time: true }, y: log ? { distr: 3 } : { range: (u, lo, hi) => [Math.min(0, lo), hi > 0 ? hi * 1.1 : 1] } },
    axes: [{ ...AXIS, space: 55, values: (u, splits) => {
      const seconds = splits.length > 1 && (splits[1] - splits[0]) % 60 !== 0;
      return splits.map((v) => new Date(v * 1e3).toISOString().slice(11, seconds ? 19 : 16));
    } }, { ...AXIS, size: 62, label, labelSize: 18, labelFont: "12px system-ui",
      values: (u, vals) => vals.map((v) => (v === null ? "" : Math.abs(v) >= 1e4 || (Math.abs(v) < 1e-2 && v !== 0) ? v.toExponential(0) : +v.toPrecision(3))) }],
    series: [{ label: "UTC", value: (u, v) => (v === null ? "–" : new Date(v * 1e3).toISOString().slice(11, 19)) }, ...series],
    legend: { live: true },
    cursor: { sync: { key: "fdir-sat" }, drag: { x: false, y: false } },
    hooks: { drawClear: [(u) => shade(u, S.regions || [])] },
  };
  return new uPlot(opts, [[], ...series.map(() => [])], box);
}

function sensorSeries(names) {
  return names.map((name) => ({ label: name, stroke: SENSOR_STYLE[name]?.stroke || "#ddd",
    dash: SENSOR_STYLE[name]?.dash || [], width: 1.6, spanGaps: false, points: { show: false },
    value: (u, v) => (v === null ? "–" : v.toPrecision(3)) }));
}

function sensorsIn(points, field) {
  const names = new Set();
  for (const p of points) for (const k of Object.keys(p[field] || {})) names.add(k);
  return Object.keys(SENSOR_STYLE).filter((s) => names.has(s));
}

function setData(chart, data) {
  chart.setData(data);
  if (chart.cursor.left < 0 && data[0].length) chart.setLegend({ idx: data[0].length - 1 });
}

function ensureChart(key, id, build) {
  const signature = build.signature;
  if (S.charts[key] && S.chartKeys[key] === signature) return S.charts[key];
  if (S.charts[key]) S.charts[key].destroy();
  S.charts[key] = makeChart(id, build.series, build.options);
  S.chartKeys[key] = signature;
  return S.charts[key];
}

const floor = (v) => (v === null || v === undefined ? null : Math.max(v, LOG_FLOOR));

function draw(now = false) {
  if (S.view !== "satellite") return;
  const since = performance.now() - S.lastDraw;
  if (!now && since < 250) {
    if (!S.drawQueued) { S.drawQueued = true; setTimeout(() => { S.drawQueued = false; draw(true); }, 250 - since); }
    return;
  }
  S.lastDraw = performance.now();
  if (S.selected && S.timelineOf !== S.selected && S.timelineLoading !== S.selected) {
    S.timelineLoading = S.selected;
    quietly(loadTimeline(S.selected), "alert timeline").finally(() => { S.timelineLoading = null; });
  }
  renderSatelliteHead();
  const all = S.points[S.selected] || [];
  const windowS = Number($("#window").value) * 60;
  const lastX = all.length ? all[all.length - 1].x : 0;
  let start = all.length;
  while (start > 0 && all[start - 1].x >= lastX - windowS) start -= 1;
  const points = all.slice(start);
  S.regions = regionsFor(points);
  const xs = points.map((p) => p.x);

  const tested = sensorsIn(points, "statistic");
  const stat = ensureChart("statistic", "c-statistic", { signature: tested.join(), options: { log: true, label: "statistic" },
    series: [...sensorSeries(tested), { label: "threshold", stroke: "#e6ebf1", dash: [6, 5], width: 1.2, points: { show: false } }] });
  setData(stat, [xs, ...tested.map((s) => points.map((p) => floor(p.statistic[s]))), points.map((p) => p.threshold)]);

  const withNis = sensorsIn(points, "nis");
  const nis = ensureChart("nis", "c-nis", { signature: withNis.join(), options: { log: true, label: "NIS" }, series: sensorSeries(withNis) });
  setData(nis, [xs, ...withNis.map((s) => points.map((p) => floor(p.nis[s])))]);

  const axes = ["x", "y", "z"];
  const sigma = ensureChart("sigma", "c-sigma", { signature: "xyz", options: { log: true, label: "1σ, deg" },
    series: axes.map((a, i) => ({ label: `about ${a}`, stroke: ["#56b4e9", "#e69f00", "#cc79a7"][i], dash: [[], [9, 4], [2, 3]][i], width: 1.6, points: { show: false } })) });
  setData(sigma, [xs, ...axes.map((a, i) => points.map((p) => floor(p.sigma_attitude_deg[i])))]);

  const hasTruth = points.some((p) => p.error_deg !== null);
  $("#c-error-empty").hidden = hasTruth || !points.length;
  const error = ensureChart("error", "c-error", { signature: "error", options: { label: "deg" },
    series: [{ label: "error", stroke: "#56b4e9", fill: "rgba(86,180,233,.12)", width: 1.6, points: { show: false } }] });
  setData(error, [xs, points.map((p) => p.error_deg)]);

  const featureNames = [...new Set(points.flatMap((p) => Object.keys(p.features || {})))].sort();
  $("#c-features-empty").hidden = featureNames.length > 0;
  $("#c-features").hidden = featureNames.length === 0;
  $("#features-panel").classList.toggle("wide", featureNames.length === 0);
  const features = ensureChart("features", "c-features", { signature: featureNames.join(), options: { log: true, label: "value" },
    series: featureNames.map((n, i) => ({ label: n, stroke: ["#e69f00", "#56b4e9", "#cc79a7"][i % 3], dash: [[], [9, 4], [2, 3]][i % 3], width: 1.6, points: { show: false } })) });
  setData(features, [xs, ...featureNames.map((n) => points.map((p) => floor(p.features[n])))]);
}

window.addEventListener("resize", () => {
  for (const chart of Object.values(S.charts)) {
    const box = chart.root.parentElement;
    chart.setSize({ width: Math.max(box.clientWidth, 300), height: 210 });
  }
});

// --- models ------------------------------------------------------------------------------

async function loadModels() {
  const list = await getJSON("/models");
  const root = $("#models");
  if (!list.items.length) {
    const served = S.fleet && S.fleet.model_version;
    root.replaceChildren(el("div", { class: "panel" }, el("h2", { text: "Models" }),
      el("p", { text: "No model in the registry yet." }),
      el("p", { class: "muted" }, served ? `The diagnosis serves ${served}. ` : "",
        "Register a trained bundle with ", el("code", { text: "fdir models register" }),
        " and point an alias at it to see its versions, aliases and shadow comparison here.")));
    return;
  }
  const cards = await Promise.all(list.items.map(modelCard));
  root.replaceChildren(el("div", { class: "models-grid" }, cards));
}

async function modelCard(summary) {
  const name = encodeURIComponent(summary.name);
  const [model, production, shadowHistory, shadow] = await Promise.all([
    getJSON(`/models/${name}`), getJSON(`/models/${name}/aliases/production/history`),
    getJSON(`/models/${name}/aliases/shadow/history`), getJSON(`/models/${name}/shadow?limit=20`)]);
  const history = [...production.items, ...shadowHistory.items].sort((a, b) => b.id - a.id);
  const aliasOf = (v) => Object.entries(model.aliases).filter(([, n]) => n === v.version).map(([a]) => a);
  return el("div", { class: "panel", "data-model": summary.name },
    el("div", { class: "panel-head" }, el("h2", { class: "mono", text: summary.name }),
      el("span", { class: "muted", text: `${summary.versions} version(s) since ${utcTime(summary.registered_since)}` })),
    el("dl", { class: "kv" },
      el("dt", { text: "production" }), el("dd", { class: "alias", text: model.aliases.production ? `${summary.name}@${model.aliases.production}` : "not set" }),
      el("dt", { text: "shadow" }), el("dd", { class: "alias", text: model.aliases.shadow ? `${summary.name}@${model.aliases.shadow}` : "not set" })),
    el("h3", { text: "Versions", style: "margin-top:10px" }),
    el("table", { class: "grid" }, el("thead", {}, el("tr", {}, ["Version", "Alias", "Registered (UTC)", "By", "Size", "Card"].map((h) => el("th", { text: h })))),
      el("tbody", {}, model.versions.slice().reverse().map((v) => el("tr", {},
        el("td", { class: "mono", text: `@${v.version}` }), el("td", { text: aliasOf(v).join(", ") || "–" }),
        el("td", { class: "mono", text: utcTime(v.registered_at) }), el("td", { text: v.registered_by }),
        el("td", { class: "num", text: `${(v.bytes / 1024).toFixed(0)} KiB` }),
        el("td", { class: "mono", title: v.card_sha256, text: v.card_sha256.slice(0, 12) }))))),
    el("h3", { text: "Alias history", style: "margin-top:10px" }),
    el("table", { class: "grid" }, el("thead", {}, el("tr", {}, ["When (UTC)", "Alias", "From → to", "By", "Why"].map((h) => el("th", { text: h })))),
      el("tbody", {}, history.length ? history.map((m) => el("tr", {},
        el("td", { class: "mono", text: utcTime(m.at) }), el("td", { class: "alias", text: m.alias }),
        el("td", { class: "mono", text: `${m.from_version ? "@" + m.from_version : "–"} → ${m.to_version ? "@" + m.to_version : "cleared"}` }),
        el("td", { text: m.by }), el("td", { text: m.reason }))) : el("tr", { class: "empty-row" }, el("td", { colspan: 5, text: "No alias moved yet." })))),
    el("h3", { text: "Shadow comparison", style: "margin-top:10px" }),
    shadow.items.length ? el("table", { class: "grid" },
      el("thead", {}, el("tr", {}, ["Shadow", "Samples", "Agreement", "Alerts opened (prod / shadow)", "Commands withheld", "Disagreements"].map((h) => el("th", { text: h })))),
      el("tbody", {}, shadow.items.map((v) => el("tr", {},
        el("td", { class: "mono", text: `@${v.version}` }), el("td", { class: "num", text: v.samples }),
        el("td", { style: "white-space:nowrap" }, v.agreement === null ? "–" : el("span", {}, el("span", { class: "meter" }, el("span", { style: `width:${(100 * v.agreement).toFixed(1)}%` })),
          ` ${(100 * v.agreement).toFixed(2)} %`)),
        el("td", { class: "num", text: `${v.alerts_opened.production} / ${v.alerts_opened.shadow}` }),
        el("td", { class: "num", text: v.commands_withheld }),
        el("td", { class: "num", text: v.disagreements.total })))))
      : el("p", { class: "muted", text: "No version has run as the shadow." }));
}

// --- live --------------------------------------------------------------------------------

function setLink(state, text) {
  const link = $("#link");
  link.dataset.state = state;
  link.textContent = text;
}

function addPoints(points) {
  S.lastPointAt = Date.now();
  const touched = new Set();
  for (const p of points) {
    const list = (S.points[p.satellite] ||= []);
    list.push(p);
    touched.add(p.satellite);
  }
  for (const sat of touched) {
    const list = S.points[sat];
    if (list.length > POINTS_KEPT) list.splice(0, list.length - POINTS_KEPT);
  }
  if (!S.selected && touched.size) renderSatelliteChoices();
  if (touched.has(S.selected)) draw();
}

let fleetSoon = null;
function refetchFleetSoon() {
  clearTimeout(fleetSoon);
  fleetSoon = setTimeout(() => quietly(loadFleet(), "fleet"), 200);
}

function onAlert(m) {
  const shownAt = String(Date.now());
  const kind = m.kind || "sensor";
  if (m.event === "closed") S.open.delete(m.alert_id);
  else {
    const known = S.open.get(m.alert_id);
    S.open.set(m.alert_id, { ...(known || { acked: false }), id: m.alert_id, satellite: m.satellite,
      sensor: m.sensor, kind, severity: m.severity,
      peak_severity: worse(known ? known.peak_severity : m.severity, m.severity),
      opened_time: known ? known.opened_time : m.time,
      opened_t_s: known ? known.opened_t_s : m.t_s, reason: known ? known.reason : m.reason,
      status: "open", live: Date.now(), fresh: !known, shownAt: known ? known.shownAt : shownAt });
  }
  if (S.timelineOf === m.satellite) {
    const row = S.timeline.get(m.alert_id);
    if (!row && (m.event === "opened" || m.event === "resumed")) {
      S.timeline.set(m.alert_id, { id: m.alert_id, satellite: m.satellite, sensor: m.sensor, kind,
        severity: m.severity, peak_severity: m.severity, status: "open", opened_time: m.time, opened_t_s: m.t_s,
        updated_t_s: m.t_s, closed_t_s: null, reason: m.reason, acked: false, fresh: true });
    } else if (row) {
      Object.assign(row, { severity: m.severity, peak_severity: worse(row.peak_severity || row.severity, m.severity),
        status: m.status, updated_t_s: m.t_s,
        closed_t_s: m.event === "closed" ? m.t_s : row.closed_t_s,
        close_reason: m.event === "closed" ? m.reason : row.close_reason });
    }
    // the commands and their replies are stored just after the event
    setTimeout(() => quietly(loadDetails(m.alert_id).then(renderTimeline), "alert"), 400);
  }
  renderOpen();
  renderFleet();
  renderTimeline();
  refetchFleetSoon();
  draw();
}

function connect() {
  const source = new EventSource("/live");
  source.addEventListener("open", () => {
    quietly(loadOpen(), "open alerts");
    refetchFleetSoon();
    if (S.selected) { S.timelineOf = null; refreshSatellite(); }
  });
  source.addEventListener("snapshot", (e) => {
    S.points = JSON.parse(e.data);
    S.snapshots = (S.snapshots || 0) + 1;
    setLink("live", "live");
    renderSatelliteChoices();
    draw(true);
  });
  source.addEventListener("points", (e) => addPoints(JSON.parse(e.data)));
  source.addEventListener("alert", (e) => onAlert(JSON.parse(e.data)));
  source.addEventListener("unavailable", () => setLink("unavailable", "no live feed"));
  source.addEventListener("error", () => {
    if ($("#link").dataset.state !== "unavailable") setLink("reconnecting", "reconnecting…");
  });
}

// --- views and timers --------------------------------------------------------------------

function show(view) {
  S.view = view;
  for (const tab of document.querySelectorAll(".tabs button")) {
    tab.setAttribute("aria-selected", String(tab.dataset.view === view));
  }
  for (const section of document.querySelectorAll(".view")) {
    section.hidden = section.id !== `view-${view}`;
  }
  if (location.hash.slice(1) !== view) history.replaceState(null, "", `#${view}`);
  if (view === "satellite") refreshSatellite();
  if (view === "models") quietly(loadModels(), "models");
}

for (const tab of document.querySelectorAll(".tabs button")) {
  tab.addEventListener("click", () => show(tab.dataset.view));
}

function tick() {
  $("#clock").textContent = new Date().toISOString().slice(0, 19).replace("T", " ") + " UTC";
  if (S.view === "fleet") renderKpis();
}

showAccess();
tick();
setInterval(tick, 1000);
quietly(loadFleet(), "fleet");
quietly(loadOpen(), "open alerts");
setInterval(() => quietly(loadFleet(), "fleet"), FLEET_EVERY_MS);
setInterval(() => quietly(loadOpen(), "open alerts"), OPEN_EVERY_MS);
setInterval(() => { if (S.view === "models") quietly(loadModels(), "models"); }, MODELS_EVERY_MS);
connect();
show(["fleet", "satellite", "models"].includes(location.hash.slice(1)) ? location.hash.slice(1) : "fleet");
