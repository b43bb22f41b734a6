// Live view of one session: lanes from /network, vehicles from the stream, coloured by the
// inferred character component chosen; controlled vehicles outlined; a vehicle table. Once
// the session ends (its stream's end frame, or a poll answered 404/409 for an ended session)
// nothing is polled or streamed any more and the last picture stays.
"use strict";
const SID = location.pathname.split("/")[2];
const params = new URLSearchParams(location.search);
const canvas = document.getElementById("canvas");
const ctx = canvas.getContext("2d");
let net = null, frame = null, truth = {}, view = null;
let ws = null, poller = null, ended = null;  // ended: the session's final state, once it has one
const CONTROLS = {realtime: ["run", "pause"], lockstep: ["step"]};  // the buttons each mode takes

function setMsg(t) { document.getElementById("msg").textContent = t || ""; }
function setState(t) { document.getElementById("state").textContent = t; }

// the session ended (finished, failed, closed, or unknown to the server): stop the poll and
// the stream, show its final state; called again when a finished session is deleted
function end(state, error) {
  ended = state;
  document.body.dataset.ended = state;
  if (poller !== null) { clearInterval(poller); poller = null; }
  if (ws && ws.readyState <= WebSocket.OPEN) ws.close();
  setState(state + (error ? ": " + error : ""));
  for (const id of ["run", "pause", "step"]) document.getElementById(id).disabled = true;
  document.getElementById("delete").disabled = state === "closed" || state === "failed";
}

async function checkEnded() {  // a poll got 404/409: has the session ended?
  try {
    const s = await api("GET", "/v1/sessions/" + SID);
    if (TERMINAL.includes(s.state)) end(s.state, s.error);
  } catch (e) { if (e.status === 404) end("closed", e.message); }
}

// one button press: an error is shown until the next press that succeeds
async function act(method, op, body) {
  try {
    const out = await api(method, "/v1/sessions/" + SID + (op ? "/" + op : ""), body);
    setMsg("");
    return out;
  } catch (e) { setMsg(e.message); return null; }
}

function fit(bbox) {
  const [x0, y0, x1, y1] = bbox, pad = 10;
  const s = Math.min((canvas.width - 2 * pad) / Math.max(x1 - x0, 1), (canvas.height - 2 * pad) / Math.max(y1 - y0, 1));
  return {s, tx: (x) => pad + (x - x0) * s, ty: (y) => canvas.height - pad - (y - y0) * s};
}

// every vehicle by its inferred component j (SUMO's drivers and other clients' too: the
// observer reads them all); grey until it has an estimate
function fillOf(v, j) { return colour(v.c_mu_hat ? v.c_mu_hat[j] : null); }

function draw() {
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  if (!net) return;
  ctx.lineCap = "round";
  for (const lane of net.lanes) {
    ctx.strokeStyle = lane.internal ? "#d5d5d5" : "#bdbdbd";
    ctx.lineWidth = Math.max(1, lane.width * view.s);
    ctx.beginPath();
    lane.shape.forEach(([x, y], i) => (i ? ctx.lineTo(view.tx(x), view.ty(y)) : ctx.moveTo(view.tx(x), view.ty(y))));
    ctx.stroke();
  }
  if (!frame) return;
  const j = Number(document.getElementById("component").value);
  const L = Math.max(4, 4.5 * view.s), W = Math.max(2, 1.9 * view.s);
  for (const v of frame.vehicles) {
    ctx.save();
    ctx.translate(view.tx(v.x), view.ty(v.y));
    ctx.rotate((v.angle * Math.PI) / 180);  // SUMO: 0 = north, clockwise
    ctx.fillStyle = fillOf(v, j);
    ctx.fillRect(-W / 2, -L / 2, W, L);
    if (v.kind === "controlled") { ctx.lineWidth = 1.5; ctx.strokeStyle = "#000"; ctx.strokeRect(-W / 2, -L / 2, W, L); }
    ctx.restore();
    if (v.kind === "controlled" && truth[v.id]) {
      ctx.fillStyle = colour(truth[v.id][j]);
      ctx.beginPath();
      ctx.arc(view.tx(v.x) + L * 0.8, view.ty(v.y) - L * 0.8, Math.max(2, W * 0.6), 0, 2 * Math.PI);
      ctx.fill();
    }
  }
}

function table() {
  const body = document.querySelector("#vehicles tbody");
  body.innerHTML = "";
  const rows = frame.vehicles.slice().sort((a, b) => (b.steps_seen - a.steps_seen) || a.id.localeCompare(b.id));
  const f = (a) => (a ? a.map((x) => x.toFixed(2)).join(" ") : "–");
  for (const v of rows.slice(0, 60)) {
    const tr = document.createElement("tr");
    tr.className = "vehicle-row";
    for (const c of [v.id, v.kind, v.speed.toFixed(1), v.steps_seen, f(v.c_mu_hat), f(truth[v.id])]) {
      const td = document.createElement("td"); td.textContent = c; tr.appendChild(td);
    }
    body.appendChild(tr);
  }
}

function show(fr) {
  frame = fr;
  document.getElementById("stepno").textContent = fr.step;
  document.getElementById("time").textContent = fr.time.toFixed(1);
  document.getElementById("nveh").textContent = fr.vehicles.length;
  document.getElementById("dropped").textContent = fr.dropped;
}

async function truths() {  // true characters of the controlled vehicles (not on the stream)
  if (ended) return;
  try {
    const vs = await api("GET", "/v1/sessions/" + SID + "/vehicles");
    for (const v of vs.vehicles) if (v.character) truth[v.id] = v.character.c_mu;
    if (!frame || frame.step === 0) { show({...vs, vehicles: vs.vehicles.map((v) => ({...v, c_mu_hat: v.estimate ? v.estimate.c_mu : null, steps_seen: v.estimate ? v.estimate.steps : 0})), events: [], dropped: 0}); }
  } catch (e) {  // finished or closed: keep the last picture, poll no more
    if (e.status === 404 || e.status === 409) await checkEnded();
  }
}

function connect() {
  ws = new WebSocket(wsUrl("/v1/sessions/" + SID + "/stream"));
  ws.onopen = () => { if (!ended) setState("connected"); document.body.dataset.connected = "1"; };
  ws.onmessage = (ev) => {
    const fr = JSON.parse(ev.data);
    if (fr.end) { end(fr.state, fr.error); return; }
    show(fr);
  };
  ws.onclose = () => { if (!ended && document.getElementById("state").textContent === "connected") setState("disconnected"); };
}

async function waitReady() {
  for (;;) {
    const s = await api("GET", "/v1/sessions/" + SID);
    document.getElementById("title").textContent = s.id + " (" + s.scenario + ", " + s.mode + ")";
    if (s.state !== "starting") return s;
    setState("starting…");
    await new Promise((r) => setTimeout(r, 300));
  }
}

// the session's warnings (characters or noise its models were not trained on, a network
// without a roundabout): its numbers mean less than they seem
function showWarnings(list) {
  const ul = document.getElementById("warnings");
  ul.replaceChildren(...(list || []).map((w) => {
    const li = document.createElement("li"); li.textContent = "warning: " + w; return li;
  }));
  ul.hidden = !ul.children.length;
}

async function main() {
  document.getElementById("home").href = withToken("/");
  for (const op of ["run", "pause"]) document.getElementById(op).onclick = () => act("POST", op);
  document.getElementById("step").onclick = () => act("POST", "step", {steps: 10});
  document.getElementById("delete").onclick = async (ev) => {
    ev.target.disabled = true;  // one request at a time; end() leaves it off
    const s = await act("DELETE", "");
    if (s) end(s.state, s.error); else ev.target.disabled = false;
  };
  try {
    const s = await waitReady();
    showWarnings(s.warnings);
    for (const id of CONTROLS[s.mode] || []) document.getElementById(id).hidden = false;
    if (TERMINAL.includes(s.state)) {  // ended before the page opened: its last state only
      end(s.state, s.error);
      document.getElementById("stepno").textContent = s.step;
      document.getElementById("time").textContent = s.time.toFixed(1);
    }
    if (ended !== "closed" && ended !== "failed") {  // their worker is gone: no network to draw
      try {
        net = await api("GET", "/v1/sessions/" + SID + "/network");
        view = fit(net.bbox);
        draw();
      } catch (e) { if (!ended) throw e; }
    }
    if (!ended) connect();
    await truths();
    if (params.get("autorun") && s.mode === "realtime" && !ended) await act("POST", "run");
  } catch (e) { setMsg(e.message); }
  if (!ended) poller = setInterval(truths, 1000);
  let last = -1;
  const loop = () => {
    if (frame && frame.step !== last) { last = frame.step; draw(); table(); }
    requestAnimationFrame(loop);
  };
  loop();
  document.getElementById("component").onchange = () => { last = -1; };
}
main();
