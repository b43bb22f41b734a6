// The session list and the start form.
"use strict";

function fmt(v, d) { return v === null || v === undefined ? "–" : Number(v).toFixed(d); }

async function refresh() {
  try {
    const sessions = await api("GET", "/v1/sessions");
    const body = document.querySelector("#sessions tbody");
    body.innerHTML = "";
    for (const s of sessions) {
      const tr = document.createElement("tr");
      const cells = [s.id, s.state + (s.error ? " (" + s.error + ")" : ""), s.mode, s.step,
                     fmt(s.time, 1), (s.counts || {}).vehicles ?? "–", fmt(s.lag_s, 2)];
      for (const c of cells) { const td = document.createElement("td"); td.textContent = c; tr.appendChild(td); }
      const td = document.createElement("td");
      const a = document.createElement("a");
      a.href = withToken("/sessions/" + s.id + "/view");
      a.textContent = "view";
      td.appendChild(a);
      tr.appendChild(td);
      body.appendChild(tr);
    }
  } catch (e) { document.getElementById("msg").textContent = e.message; }
}

document.getElementById("docs").href = "/docs";
document.getElementById("start").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const msg = document.getElementById("msg");
  msg.textContent = "";
  const mode = document.getElementById("mode").value;
  try {
    const s = await api("POST", "/v1/sessions", {
      scenario: document.getElementById("scenario").value, mode,
      realtime_factor: Number(document.getElementById("factor").value),
      overrides: {"sim.steps": Number(document.getElementById("steps").value),
                  "sim.seed": Number(document.getElementById("seed").value)},
    });
    location.href = withToken("/sessions/" + s.id + "/view" + (mode === "realtime" ? "?autorun=1" : ""));
  } catch (e) { msg.textContent = e.message; }
});
refresh();
setInterval(refresh, 1000);
