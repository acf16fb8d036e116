// The live page of qbfd web: one EventSource, the DOM updated in place, no build step.
//
// Events from /events: "snapshot" (everything, on connect and after the
// server loads the diagnoser's history), "update" (what changed, with new
// p_failure points only) and "status" (is the diagnoser alive, every second).
// Times on the page are the diagnoser's clock (now_t): the browser's clock is
// only used to notice that the page's own server has gone quiet.
"use strict";

const RANK = { OK: 0, WARN: 1, STALE: 2, ERROR: 3 };
const SVG = "http://www.w3.org/2000/svg";
const SPARK_W = 160;
const SPARK_H = 28;
const SPARK_PAD = 2; // keeps a line at 0 or 1, and the latest dot, clear of the edge
const sparkY = (p) => SPARK_PAD + (1 - p) * (SPARK_H - 2 * SPARK_PAD);
const QUIET_MS = 5000; // no event for this long: the connection to the server is lost
const CAUSE_COLOURS = ["#c62828", "#ef6c00", "#6a1b9a", "#1565c0", "#00838f", "#5d4037", "#ad1457"];

const state = { window: 300, nowT: null, fleet: null, robots: {}, components: {}, diagnoser: null };
const rows = new Map(); // "robot/component" -> <tr>
const sections = new Map(); // robot -> <section>
let lastEvent = Date.now();
let connected = false;
let source = null;

function el(tag, cls, text) {
  const e = document.createElement(tag);
  if (cls) e.className = cls;
  if (text !== undefined) e.textContent = text;
  return e;
}

function badge(level, text) {
  const b = el("span", "badge level-" + level, text || level);
  return b;
}

function fmt(p) {
  return p === null || p === undefined ? "-" : p.toFixed(3);
}

function age(t) {
  if (t === null || t === undefined || state.nowT === null) return "-";
  // nowT stops with the diagnoser: a gone or silent diagnoser's evidence keeps ageing
  const gone = state.diagnoser && ["gone", "silent"].includes(state.diagnoser.state) ? state.diagnoser.age : 0;
  return Math.max(0, state.nowT - t + gone).toFixed(1) + " s";
}

function byWorst(a, b) {
  return (RANK[b.level] - RANK[a.level]) || (a.name < b.name ? -1 : a.name > b.name ? 1 : 0);
}

// ------------------------------------------------------------- state
function applySnapshot(snap) {
  state.window = snap.window;
  state.nowT = snap.now_t;
  state.fleet = snap.fleet;
  state.robots = snap.robots;
  state.components = {};
  for (const [key, view] of Object.entries(snap.components)) {
    state.components[key] = { view, points: view.points };
  }
  document.getElementById("window").textContent = Math.round(state.window / 60) + " min";
  applyStatus(snap.diagnoser);
  renderAll();
}

function applyUpdate(up) {
  if (up.now_t !== null) state.nowT = up.now_t;
  if (up.fleet) state.fleet = up.fleet;
  Object.assign(state.robots, up.robots);
  const touched = new Set(Object.keys(up.robots));
  for (const [key, view] of Object.entries(up.components)) {
    const c = state.components[key] || (state.components[key] = { view, points: [] });
    c.view = view;
    for (const p of view.points) {
      if (!c.points.length || p[0] > c.points[c.points.length - 1][0]) c.points.push(p);
    }
    touched.add(view.robot);
  }
  const cut = state.nowT === null ? null : state.nowT - state.window;
  for (const c of Object.values(state.components)) {
    if (cut !== null) while (c.points.length && c.points[0][0] < cut) c.points.shift();
  }
  renderFleet();
  for (const robot of touched) renderRobot(robot);
  orderRobots();
  // the time axis moved for everyone: redraw every line and age
  for (const [key, c] of Object.entries(state.components)) {
    const tr = rows.get(key);
    if (tr) {
      drawSpark(tr.querySelector("svg"), c.points, c.view.level);
      tr.querySelector(".age").textContent = age(c.view.evidence_t);
    }
  }
}

function applyStatus(st) {
  state.diagnoser = st;
  const d = document.getElementById("diagnoser");
  d.dataset.state = st.state;
  d.textContent = st.message;
  document.body.classList.toggle("diagnoser-gone", st.state === "gone" || st.state === "silent");
  for (const [key, c] of Object.entries(state.components)) {
    const tr = rows.get(key);
    if (tr) tr.querySelector(".age").textContent = age(c.view.evidence_t);
  }
}

// ------------------------------------------------------------ render
function renderAll() {
  const robots = new Set([...Object.keys(state.robots), ...Object.values(state.components).map((c) => c.view.robot)]);
  for (const robot of robots) renderRobot(robot);
  for (const [robot, sec] of sections) {
    if (!(robot in state.robots) && !Object.values(state.components).some((c) => c.view.robot === robot)) {
      sec.remove();
      sections.delete(robot);
    }
  }
  for (const [key, tr] of rows) {
    if (!(key in state.components)) {
      tr.remove();
      rows.delete(key);
    }
  }
  renderFleet();
  orderRobots();
}

function renderFleet() {
  const f = state.fleet;
  const sec = document.getElementById("fleet");
  const lv = document.getElementById("fleet-level");
  if (!f) return;
  sec.dataset.level = f.level;
  lv.className = "badge level-" + f.level;
  lv.textContent = f.level;
  const n = Object.keys(f.robots).length;
  const failed = Object.entries(f.robots).filter(([, l]) => l === "ERROR").map(([r]) => r);
  document.getElementById("fleet-summary").textContent =
    `P(any robot failed) ${fmt(f.p_failure)} · expected failed robots ${f.expected_failed.toFixed(2)} · ` +
    `${n} robot${n === 1 ? "" : "s"}` + (failed.length ? ` · failed: ${failed.join(", ")}` : "") +
    (f.message ? ` · ${f.message}` : "");
}

function robotSection(robot) {
  let sec = sections.get(robot);
  if (sec) return sec;
  sec = el("section", "robot");
  sec.dataset.robot = robot;
  const h = el("h2");
  h.append(el("span", "badge robot-level", "-"), el("span", "robot-name", robot), el("span", "robot-summary"));
  const table = el("table");
  const head = el("tr");
  const minutes = Math.round(state.window / 60);
  for (const title of ["component", "level", "diagnosis", "p_failure", `p_failure, last ${minutes} min`, "posterior",
    "evidence age", "message"]) {
    head.append(el("th", null, title));
  }
  table.append(el("thead"), el("tbody"));
  table.tHead.append(head);
  sec.append(h, table);
  document.getElementById("robots").append(sec);
  sections.set(robot, sec);
  document.getElementById("empty").hidden = true;
  return sec;
}

function renderRobot(robot) {
  const sec = robotSection(robot);
  const rs = state.robots[robot];
  const lv = sec.querySelector(".robot-level");
  if (rs) {
    sec.dataset.level = rs.level;
    lv.className = "badge robot-level level-" + rs.level;
    lv.textContent = rs.level;
    const parts = [`P(failure) ${fmt(rs.p_failure)}`];
    if (rs.failed.length) parts.push("failed: " + rs.failed.join(", "));
    if (rs.stale.length) parts.push("stale: " + rs.stale.join(", "));
    if (rs.message) parts.push(rs.message);
    sec.querySelector(".robot-summary").textContent = parts.join(" · ");
  }
  const mine = Object.entries(state.components)
    .filter(([, c]) => c.view.robot === robot)
    .map(([key, c]) => ({ key, c, name: c.view.component, level: c.view.level }));
  mine.sort(byWorst);
  const body = sec.querySelector("tbody");
  for (const { key, c } of mine) {
    const tr = rows.get(key) || makeRow(key);
    fillRow(tr, c);
    body.append(tr); // moves it into worst-first order
  }
}

function orderRobots() {
  const main = document.getElementById("robots");
  const list = [...sections.entries()].map(([name, sec]) => ({ name, sec, level: sec.dataset.level || "STALE" }));
  list.sort(byWorst);
  for (const { sec } of list) main.append(sec);
}

function makeRow(key) {
  const tr = el("tr", "component");
  tr.dataset.key = key;
  for (const cls of ["name", "level", "diagnosis", "p", "spark", "posterior", "age", "message"]) {
    tr.append(el("td", cls));
  }
  const svg = document.createElementNS(SVG, "svg");
  svg.setAttribute("viewBox", `0 0 ${SPARK_W} ${SPARK_H}`);
  svg.setAttribute("width", SPARK_W);
  svg.setAttribute("height", SPARK_H);
  svg.setAttribute("preserveAspectRatio", "none");
  for (const p of [0.2, 0.5]) {
    const line = document.createElementNS(SVG, "line");
    const y = sparkY(p);
    line.setAttribute("x1", 0);
    line.setAttribute("x2", SPARK_W);
    line.setAttribute("y1", y);
    line.setAttribute("y2", y);
    line.setAttribute("class", "threshold");
    svg.append(line);
  }
  const poly = document.createElementNS(SVG, "polyline");
  poly.setAttribute("class", "series");
  const dot = document.createElementNS(SVG, "circle"); // the latest value, visible even alone
  dot.setAttribute("r", 2);
  dot.setAttribute("class", "latest");
  svg.append(poly, dot);
  tr.querySelector(".spark").append(svg);
  rows.set(key, tr);
  return tr;
}

function fillRow(tr, c) {
  const v = c.view;
  tr.dataset.level = v.level;
  tr.dataset.diagnosis = v.diagnosis;
  tr.classList.toggle("stale", v.stale);
  tr.classList.toggle("warming", v.warming_up);
  tr.querySelector(".name").textContent = v.component;
  const lv = tr.querySelector(".level");
  lv.replaceChildren(badge(v.level));
  if (v.warming_up) lv.append(el("span", "tag", "warming up"));
  if (v.stale) lv.append(el("span", "tag", "stale"));
  tr.querySelector(".diagnosis").textContent = v.diagnosis;
  tr.querySelector(".p").textContent = fmt(v.p_failure);
  tr.querySelector(".age").textContent = age(v.evidence_t);
  const msg = tr.querySelector(".message");
  msg.textContent = v.message;
  msg.title = v.message;
  drawPosterior(tr.querySelector(".posterior"), v.posterior);
  drawSpark(tr.querySelector("svg"), c.points, v.level);
}

function drawPosterior(td, posterior) {
  const entries = Object.entries(posterior).sort((a, b) => b[1] - a[1]);
  if (!entries.length) {
    td.replaceChildren(el("span", "none", "no belief yet"));
    return;
  }
  const names = Object.keys(posterior).sort();
  const bar = el("div", "bar");
  for (const [cause, p] of entries) {
    const seg = el("span", "seg");
    seg.style.width = (100 * p).toFixed(1) + "%";
    seg.style.background = cause === "ok" ? "var(--ok)" : CAUSE_COLOURS[names.indexOf(cause) % CAUSE_COLOURS.length];
    seg.title = `${cause} ${p.toFixed(3)}`;
    bar.append(seg);
  }
  bar.title = entries.map(([cause, p]) => `${cause} ${p.toFixed(3)}`).join(", ");
  const [top, p] = entries[0];
  td.replaceChildren(bar, el("span", "top", `${top} ${p.toFixed(2)}`));
}

function drawSpark(svg, points, level) {
  const poly = svg.querySelector("polyline");
  const dot = svg.querySelector("circle");
  poly.setAttribute("class", "series level-" + level);
  dot.setAttribute("class", "latest level-" + level);
  if (state.nowT === null || !points.length) {
    poly.setAttribute("points", "");
    dot.setAttribute("visibility", "hidden");
    return;
  }
  const start = state.nowT - state.window;
  const x = (t) => (SPARK_PAD + ((t - start) / state.window) * (SPARK_W - 2 * SPARK_PAD)).toFixed(1);
  poly.setAttribute("points", points.map(([t, p]) => `${x(t)},${sparkY(p).toFixed(1)}`).join(" "));
  const [lastT, last] = points[points.length - 1];
  dot.setAttribute("cx", x(lastT));
  dot.setAttribute("cy", sparkY(last).toFixed(1));
  dot.setAttribute("visibility", "visible");
  svg.setAttribute("aria-label", `p_failure over the last ${Math.round(state.window / 60)} min, now ${fmt(last)}`);
}

// ------------------------------------------------------- connection
function setConnection(ok, text) {
  const c = document.getElementById("connection");
  c.dataset.state = ok ? "open" : "lost";
  c.textContent = text;
}

function connect() {
  source = new EventSource("/events");
  const seen = (fn) => (e) => {
    lastEvent = Date.now();
    if (!connected) {
      connected = true;
      setConnection(true, "live");
    }
    fn(JSON.parse(e.data));
  };
  source.addEventListener("snapshot", seen(applySnapshot));
  source.addEventListener("update", seen(applyUpdate));
  source.addEventListener("status", seen(applyStatus));
  source.onerror = () => {
    connected = false;
    setConnection(false, "connection to the page's server lost: reconnecting");
  };
}

setInterval(() => {
  const quiet = Date.now() - lastEvent;
  if (quiet > QUIET_MS) {
    // a stream that went silent without an error (a proxy, a suspended laptop): start a new one
    connected = false;
    setConnection(false, `no event from the page's server for ${Math.round(quiet / 1000)} s: reconnecting`);
    if (quiet > 2 * QUIET_MS) {
      source.close();
      lastEvent = Date.now() - QUIET_MS;
      connect();
    }
  }
}, 1000);

connect();
