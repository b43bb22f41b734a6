// The session list (a delete button on each session still holding its slot) and the start form.
"use strict";

const rows = new Map();  // session id -> its <tr>: updated in place, so a click on it is never lost to a rebuild
let msgFrom = null;  // who set the message shown: "list" (the refresh) or "action" (start, delete)

function fmt(v, d) { return v === null || v === undefined ? "–" : Number(v).toFixed(d); }

function setMsg(t, from) {
  document.getElementById("msg").textContent = t || "";
  msgFrom = t ? from : null;
}

async function remove(sid, button) {
  button.disabled = true;
  button.textContent = "deleting…";
  try {
    await api("DELETE", "/v1/sessions/" + sid);
    setMsg("");
  } catch (e) { setMsg(e.message, "action"); }
  await refresh();
  button.disabled = false;
  button.textContent = "delete";
}

function row(s) {
  let tr = rows.get(s.id);
  if (!tr) {
    tr = document.createElement("tr");
    tr.dataset.sid = s.id;
    for (let i = 0; i < 7; i++) tr.appendChild(document.createElement("td"));
    const td = document.createElement("td");
    const a = document.createElement("a");
    a.href = withToken("/sessions/" + s.id + "/view");
    a.textContent = "view";
    const b = document.createElement("button");
    b.className = "delete";
    b.textContent = "delete";
    b.onclick = () => remove(s.id, b);
    td.append(a, " ", b);
    tr.appendChild(td);
    rows.set(s.id, tr);
    document.querySelector("#sessions tbody").appendChild(tr);
  }
  const cells = [s.id, s.state + (s.error ? " (" + s.error + ")" : ""), s.mode, s.step,
                 fmt(s.time, 1), (s.counts || {}).vehicles ?? "–", fmt(s.lag_s, 2)];
  cells.forEach((c, i) => { if (tr.cells[i].textContent !== String(c)) tr.cells[i].textContent = c; });
  tr.dataset.state = s.state;
  // closed and failed sessions have given their slot back already: nothing left to delete
  tr.querySelector("button.delete").hidden = s.state === "closed" || s.state === "failed";
}

async function refresh() {
  try {
    const sessions = await api("GET", "/v1/sessions");
    const ids = new Set(sessions.map((s) => s.id));
    for (const [id, tr] of rows) if (!ids.has(id)) { tr.remove(); rows.delete(id); }
    for (const s of sessions) row(s);
    if (msgFrom === "list") setMsg("");
  } catch (e) { if (msgFrom !== "action") setMsg(e.message, "list"); }
}

// "attach to a running SUMO" joins one someone else started (host, port, order) instead of a
// scenario (steps, seed)
const value = (id) => document.getElementById(id).value;
function showFields() {
  const attach = value("scenario") === "attach";
  document.querySelector(".attach-only").hidden = !attach;
  document.querySelector(".scenario-only").hidden = attach;
}
document.getElementById("scenario").addEventListener("change", showFields);
showFields();

document.getElementById("docs").href = "/docs";
document.getElementById("start").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  setMsg("");
  const mode = value("mode");
  const body = {mode, realtime_factor: Number(value("factor"))};
  if (value("scenario") === "attach") {
    body.attach = {host: value("host"), port: Number(value("port")), order: Number(value("order"))};
  } else {
    body.scenario = value("scenario");
    body.overrides = {"sim.steps": Number(value("steps")), "sim.seed": Number(value("seed"))};
  }
  try {
    const s = await api("POST", "/v1/sessions", body);
    location.href = withToken("/sessions/" + s.id + "/view" + (mode === "realtime" ? "?autorun=1" : ""));
  } catch (e) { setMsg(e.message, "action"); }
});
refresh();
setInterval(refresh, 1000);
