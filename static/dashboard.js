"use strict";
const $ = (id) => document.getElementById(id);
let studyId = null, liveSubject = null, replayKey = null;

async function j(url, body, method) {
  const r = await fetch(url, body === undefined && !method ? {} : {method: method || "POST",
    headers: {"Content-Type": "application/json"}, body: JSON.stringify(body || {})});
  if (r.status === 401) { location.href = "/login"; throw new Error("login"); }
  const d = await r.json().catch(() => ({}));
  if (!r.ok) throw new Error(typeof d.detail === "string" ? d.detail : JSON.stringify(d.detail));
  return d;
}

async function loadStudies() {
  const s = await j("/api/x/studies");
  const sel = $("study");
  sel.replaceChildren(...s.map((x) => option(x.id, `#${x.id} ${x.name} (${x.controllers})`)));
  if (s.length) { studyId = studyId || s[s.length - 1].id; sel.value = studyId; }
  links();
}
$("study").onchange = () => { studyId = +$("study").value; links(); refresh(); };

function links() {
  $("dl-report").href = `/api/x/studies/${studyId}/report`;
  $("dl-export").href = `/api/x/studies/${studyId}/export`;
}

// Every text from a config, a subject or the experimenter goes in as text, never as markup.
function el(tag, text, cls) {
  const e = document.createElement(tag);
  if (text !== undefined) e.textContent = String(text ?? "");
  if (cls) e.className = cls;
  return e;
}
function option(value, text) { const o = el("option", text); o.value = String(value); return o; }
function button(text, cls) { const b = el("button", text, "secondary " + cls); b.type = "button"; return b; }

async function refresh() {
  if (!studyId) return;
  const subs = await j(`/api/x/studies/${studyId}/subjects`);
  const tb = $("subjects").querySelector("tbody");
  tb.replaceChildren();
  for (const s of subs) {
    const tr = document.createElement("tr");
    const prog = `${s.step_index + 1}/${s.n_steps} ${s.step}` + (s.condition ? ` (${s.condition}, ${s.trajectory})` : "") +
      (s.live ? ` — ${s.live.phase} ${s.live.t.toFixed(1)}/${s.live.duration.toFixed(0)} s` +
       (s.live.paused_for.length ? ` [paused: ${s.live.paused_for.join(", ")}]` : "") : "") +
      (s.connected ? " ●" : "");
    const url = location.origin + s.link;
    const links = el("td"), controls = el("td");
    const copy = button("copy link", "copy"), open = el("a", "open", "sl");
    open.href = s.link; open.target = "_blank";
    links.append(copy, " ", open);
    for (const [cls, text] of [["w", "watch"], ["p", "pause"], ["r", "resume"], ["a", "abort"], ["rs", "restart"]])
      controls.append(button(text, cls), " ");
    tr.append(el("td", s.code), el("td", prog), el("td", s.order.join(" → ")),
      el("td", Object.entries(s.labels).map(([c, l]) => c + ": " + l.replace("Controller ", "")).join(", ")),
      links, controls);
    tr.querySelector(".copy").onclick = () => navigator.clipboard && navigator.clipboard.writeText(url);
    tr.querySelector(".w").onclick = () => { liveSubject = s.id; $("live-who").textContent = s.code; };
    const act = (what, needReason) => async () => {
      const reason = needReason ? prompt(`Reason to ${what} the run of ${s.code}:`) : "";
      if (needReason && !reason) return;
      try { await j(`/api/x/subjects/${s.id}/${what}`, needReason ? {reason} : {}); } catch (e) { alert(e.message); }
      refresh();
    };
    tr.querySelector(".p").onclick = act("pause", true);
    tr.querySelector(".r").onclick = act("resume", false);
    tr.querySelector(".a").onclick = act("abort", true);
    tr.querySelector(".rs").onclick = act("restart", true);
    tb.appendChild(tr);
  }
  const runs = await j(`/api/x/studies/${studyId}/runs`);
  const sel = $("replay-run"), keep = sel.value;
  sel.replaceChildren(...runs.filter((r) => r.status !== "running").map((r) =>
    option(r.id, `run ${r.id}: ${r.subject_code} ${r.condition || "practice"} ${r.trajectory} #${r.attempt} ${r.status}${r.rmse != null ? " RMSE " + r.rmse.toFixed(3) : ""}`)));
  if (keep) sel.value = keep;
}

$("add").onsubmit = async (e) => {
  e.preventDefault();
  $("add-err").textContent = "";
  const body = {code: $("code").value.trim()};
  if ($("age").value) body.age = parseInt($("age").value, 10);
  if ($("gender").value) body.gender = $("gender").value;
  try { await j(`/api/x/studies/${studyId}/subjects`, body); $("code").value = ""; refresh(); }
  catch (err) { $("add-err").textContent = err.message; }
};

async function plot() {
  if (!liveSubject) return;
  const d = await j(`/api/x/subjects/${liveSubject}/live`);
  const c = $("plot"), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  g.strokeStyle = "#ccc"; g.beginPath(); g.moveTo(0, c.height / 2); g.lineTo(c.width, c.height / 2); g.stroke();
  if (!d.t || !d.t.length) return;
  const t0 = d.t[0], t1 = Math.max(d.t[d.t.length - 1], t0 + 1);
  const series = [["d_m", "#1f6feb", 1.5], ["u_a", "#222", 3], ["uh_a", "#e67e22", 1.5], ["uh_alpha", "#27ae60", 2]];
  for (const [name, col, scale] of series) {
    g.strokeStyle = col; g.beginPath();
    d[name].forEach((v, i) => {
      const x = (d.t[i] - t0) / (t1 - t0) * c.width, y = c.height / 2 - v * scale * c.height / 4;
      i ? g.lineTo(x, y) : g.moveTo(x, y);
    });
    g.stroke();
  }
}

$("analyze").onclick = async () => {
  try { const a = await j(`/api/x/studies/${studyId}/analysis`);
    const d = a.descriptives;
    $("analysis").textContent = `n = ${a.n} (${a.counterbalancing.note})\n` +
      Object.entries(d).map(([c, v]) => `${c}: RMSE ${v.mean.toFixed(4)} (${v.sd == null ? "–" : v.sd.toFixed(4)}) m`).join("\n") +
      (a.H1 === null ? `\n${a.tests_note}` :
      `\nH1 LISC better than NC: p = ${a.H1.p.toPrecision(3)} at α = ${a.H1.alpha} → ${a.H1.accepted ? "accepted" : "rejected"}` +
      `\nH2 FISC ≡ LISC within [${a.H2.low}, ${a.H2.upp}] m: p = (${a.H2.p_lower.toPrecision(3)}, ${a.H2.p_upper.toPrecision(3)}) → ${a.H2.equivalent ? "equivalent" : "not shown equivalent"}`);
  } catch (e) { $("analysis").textContent = e.message; }
};

$("replay-open").onclick = async () => {
  try {
    const r = await j(`/api/x/runs/${$("replay-run").value}/replay`);
    replayKey = r.key;
    $("replay-k").max = Math.max(0, r.n - 1); $("replay-k").value = 0;
    const proto = location.protocol === "https:" ? "wss" : "ws";
    $("replay-view").src = `/viewer/?websocket=${proto}://${location.host}/v/${r.key}`;
  } catch (e) { alert(e.message); }
};
$("replay-k").oninput = async () => {
  if (!replayKey) return;
  $("replay-t").textContent = `${($("replay-k").value * 0.04).toFixed(2)} s`;
  try { await j(`/api/x/replay/${replayKey}/seek`, {k: +$("replay-k").value}); } catch (e) { /* viewer not yet connected */ }
};

$("create").onclick = async () => {
  $("create-err").textContent = "";
  try { const r = await j("/api/x/studies", {config_toml: $("toml").value}); studyId = r.id; await loadStudies(); refresh(); }
  catch (e) { $("create-err").textContent = e.message; }
};
$("logout").onclick = async () => { await fetch("/logout", {method: "POST"}); location.href = "/login"; };

async function health() {
  try { const h = await j("/api/x/health");
    $("health").textContent = h.ok ? `ok · ${h.active_runs} active` : `DATABASE ERROR: ${h.writer.error}`;
    $("health").className = "conn " + (h.ok ? "ok" : "bad");
  } catch (e) { $("health").textContent = "server unreachable"; $("health").className = "conn bad"; }
}

loadStudies().then(refresh);
setInterval(refresh, 2000);
setInterval(plot, 250);
setInterval(health, 2000);
health();
