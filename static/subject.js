// The subject's page: renders the current step, captures keyboard/gamepad input and sends
// it to the server at 30 Hz, shows the neutral HUD. It never learns which condition runs.
"use strict";
const token = location.pathname.split("/").pop();
const $ = (id) => document.getElementById(id);
let wsOpen = false, refused = false;
const sock = new Worker("/static/socket-worker.js");
function send(msg) { sock.postMessage({type: "send", msg}); }
let view = null;            // last state from /api/s/<token>/state
let live = null;            // last live state message
let viewerKey = null, viewerLoadedAt = 0;
let notice = "";            // why the last drive ended early (the server's neutral words)
const keys = new Set();
const STEER = {ArrowLeft: [0, -1], KeyA: [0, -1], ArrowRight: [0, 1], KeyD: [0, 1],
               ArrowUp: [1, 1], KeyW: [1, 1], ArrowDown: [1, -1], KeyS: [1, -1]};

function show(id) {
  for (const s of document.querySelectorAll("main > section")) s.classList.toggle("on", s.id === id);
}

function api(path, body) { return lisc.request(`/api/s/${token}/${path}`, body); }

// What went wrong, in the server's words, on the page itself (cleared by the next success).
function pageError(text) { $("page-err").textContent = text || ""; }

// A button's request: shown as failed on the page, the button usable again.
function clicked(btn, fn) {
  return async () => {
    $(btn).disabled = true;
    try { await fn(); pageError(""); }
    catch (e) { pageError(e.message); }
    finally { $(btn).disabled = false; }
    refresh();
  };
}

// A config's text as paragraphs (a blank line starts one), always as text, never markup.
function paragraphs(el, text) {
  el.replaceChildren(...String(text || "").split(/\n\s*\n/).map((t) => {
    const p = document.createElement("p"); p.textContent = t.trim(); return p;
  }));
}

// The HUD shows only what is true now: the time left and the progress bar while a drive
// is under way, nothing between drives.
function hudIdle() {
  $("hud-time").textContent = "";
  $("hud-bar").style.width = "0%";
  $("hud-progress").classList.add("hidden");
}

async function refresh() {
  if (refused) return;
  try { view = await api("state"); }
  catch (e) { pageError(e.message); setTimeout(refresh, 1000); return; }
  if (refused) return;  // a refusal may arrive while the request was under way
  const s = view.step;
  paragraphs($("consent-text"), view.texts.consent);
  paragraphs($("instructions-text"), view.texts.instructions);
  paragraphs($("done-text"), view.abandoned ?
    "This session has ended: it was left without activity for too long, so its place went " +
    "to someone else. Thank you for the time you gave." : view.withdrawn ?
    "Thank you for your time. The session has ended; you do not need to do anything else." :
    view.texts.done);
  $("q-intro").textContent = view.texts.questionnaire;
  $("view-row").classList.toggle("hidden", !view.view_choice);
  $("hud-label").textContent = view.label || (s === "familiarisation" ? "Practice" : "Driving study");
  $("hud-run").textContent = s === "run" ? `Drive ${view.run} of ${view.n_runs}` : "";
  const running = live && ["countdown", "running", "paused"].includes(live.phase) && view.active !== false;
  if (!running) hudIdle();
  if (s === "consent") show("consent");
  else if (s === "instructions") show("instructions");
  else if (s === "familiarisation" || s === "run") {
    show("run");
    $("practice-note").textContent = s === "familiarisation" ?
      "Practice: try the controls freely; the input check above shows what the page receives." : "";
    if (view.viewer_key) setViewer(view.viewer_key);
    // A run may have started while this request was under way: live state wins.
    if (!view.active && !running) overlay(notice ? `${notice} Ready when you are.` :
      "Ready when you are.", "", true);
  } else if (s === "questionnaire") { renderQuestionnaire(); show("questionnaire"); }
  else if (s === "final") show("final");
  else { show("done"); completion(view.completion); }
}

// An online study's end: the completion code, and the platform's address (the browser
// goes there by itself after 5 s). The address is checked here too: only http(s).
let completionTimer = null;
function completion(c) {
  $("completion").classList.toggle("hidden", !c);
  if (!c) return;
  $("completion-code").textContent = c.code || "";
  $("completion-code").parentElement.classList.toggle("hidden", !c.code);
  const link = $("completion-link");
  const ok = typeof c.url === "string" && /^https?:\/\//.test(c.url);
  link.classList.toggle("hidden", !ok);
  if (!ok || completionTimer) return;
  link.href = c.url;
  let left = 5;
  const tick = () => {
    $("completion-wait").textContent = left > 0 ? `(going there in ${left} s)` : "";
    if (left-- <= 0) { location.assign(c.url); return; }
    completionTimer = setTimeout(tick, 1000);
  };
  tick();
}

function overlay(text, count, startButton) {
  $("overlay").classList.toggle("hidden", !text && !count);
  $("ov-text").textContent = text || "";
  $("ov-count").textContent = count || "";
  $("btn-start").style.display = startButton ? "" : "none";
}

function setViewer(key) {
  if (!key) return;
  if (key === viewerKey && Date.now() - viewerLoadedAt < 3000) return;
  viewerKey = key; viewerLoadedAt = Date.now();
  // viser's client retries only while its frame has focus; the frame never gets focus here
  // (the steering keys stay on this page), so a lost viewer is reloaded instead.
  // ?dpr=0.5 on the subject link fixes the view's render scale (for slow machines).
  const dpr = new URLSearchParams(location.search).get("dpr");
  const fixed = dpr && /^[0-9.]+$/.test(dpr) ? `&fixedDpr=${dpr}` : "";
  // The view's socket goes through this page's own host and port (the app relays it to
  // the current run's view). One address for the whole session: the browser caches it.
  $("viewer").src = `/viewer/?websocket=${lisc.socketUrl(`/v/s/${token}`)}${fixed}`;
}

// The rendered frame rate of the view (animation frames of its window per second). Below
// 20 fps the page says so in its own neutral words (viser's own toast is hidden).
let frames = 0, fps = null;
function countFrames() {
  const w = $("viewer").contentWindow;
  if (!w) return;
  w.requestAnimationFrame(() => { frames++; countFrames(); });
}
$("viewer").addEventListener("load", () => { frames = 0; countFrames(); });
setInterval(() => {
  fps = frames / 2; frames = 0;
  const driving = live && live.phase === "running" && $("run").classList.contains("on");
  // its line is always there (visibility only): a notice that came and went moved the
  // view switch below it every two seconds
  $("slow").classList.toggle("invisible", !(driving && fps < 20));
}, 2000);

function onState(m) {
  live = m;
  const left = Math.max(0, m.duration - m.t);
  $("hud-progress").classList.remove("hidden");
  $("hud-time").textContent = `${Math.floor(left / 60)}:${String(Math.floor(left % 60)).padStart(2, "0")} left`;
  $("hud-bar").style.width = `${Math.min(100, 100 * m.t / m.duration)}%`;
  $("view-row").classList.toggle("hidden", !m.view_choice);
  $("chase").checked = m.view === "chase";
  $("hud-label").textContent = m.label;
  $("hud-run").textContent = m.practice ? "" : `Drive ${m.run} of ${m.n_runs}`;
  if (m.phase === "countdown") overlay("Get ready", String(m.countdown), false);
  else if (m.phase === "running") { notice = ""; overlay("", "", false); }
  else if (m.phase === "paused") {
    // the experimenter's pause outranks the view loading behind it (a reload while paused
    // said "Loading the view…" until Resume)
    const why = m.paused_for.includes("socket") || m.paused_for.includes("lease") ?
      "Connection lost: reconnecting…" :
      m.paused_for.includes("experimenter") ? "Paused by the experimenter." :
      m.paused_for.includes("viewer") ? "Loading the view…" :
      m.paused_for.includes("database") ? "Paused: please tell the experimenter." :
      m.paused_for.includes("input") ? "Paused: no input from this page. It resumes by itself." :
      "Paused by the experimenter.";
    overlay(why, "", false);
    if (m.paused_for.includes("viewer") && viewerKey) setViewer(viewerKey);
  }
}

function connect() {
  sock.onmessage = (ev) => {
    const e = ev.data;
    if (e.type === "open") { wsOpen = true; conn(true); refresh(); return; }
    if (e.type === "close" && e.code === 4000) {   // a newer connection of this link took over
      refused = true; hudIdle();
      $("hud-conn").classList.add("hidden");
      $("refused-text").textContent = "This session went on in another tab or window. " +
        "Close this one and continue there.";
      show("refused");
      return;
    }
    if (e.type === "close") {
      wsOpen = false; conn(false);
      // A drive under way stops with the server: say so over the view at once (the scene
      // freezes and its time would read "0:13 left" until the server is back)
      if (live && ["countdown", "running", "paused"].includes(live.phase) &&
          $("run").classList.contains("on")) {
        live = {...live, phase: "paused", paused_for: ["socket"]};
        hudIdle();
        overlay("Connection lost: reconnecting… The drive is paused.", "", false);
      }
      return;
    }
    const m = JSON.parse(e.data);
    if (m.type === "state") { starting = false; onState(m); }
    else if (m.type === "viewer") setViewer(m.key);
    else if (m.type === "step_changed") {
      live = null; notice = m.notice || ""; hudIdle(); refresh();
    }
    else if (m.type === "refused") {
      refused = true; hudIdle();
      $("hud-conn").classList.add("hidden");   // this tab is not connecting: say nothing about it
      $("refused-text").textContent = m.message; show("refused");
    }
    else if (m.type === "error") {
      // a refused start gives the button back, with the reason; anything else is shown
      if (starting) { starting = false; overlay(m.message, "", true); }
      else pageError(m.message);
    }
  };
  sock.postMessage({type: "connect", url: lisc.socketUrl(`/ws/s/${token}`)});
}

function conn(ok) {
  if (refused) return;
  $("btn-start").disabled = !ok;
  const el = $("hud-conn");
  el.textContent = ok ? "connected" : "reconnecting…";
  el.className = "conn " + (ok ? "ok" : "bad");
}

// -- input --------------------------------------------------------------------------------
function readAxes() {
  const want = $("device").value;
  const pads = navigator.getGamepads ? Array.from(navigator.getGamepads()).filter(Boolean) : [];
  const pad = pads[0];
  let kb = [0, 0];
  for (const k of keys) { const s = STEER[k]; if (s) kb[s[0]] += s[1]; }
  kb = kb.map((v) => Math.max(-1, Math.min(1, v)));
  const usePad = pad && (want === "gamepad" || (want === "auto" && keys.size === 0 &&
    (Math.abs(pad.axes[0]) > 0.05 || Math.abs(pad.axes[1]) > 0.05)));
  if (usePad) return {axes: [pad.axes[0] || 0, -(pad.axes[1] || 0)], device: "gamepad"};
  return {axes: kb, device: "keyboard"};
}

function inputTick() {
  const {axes, device} = readAxes();
  $("dev-active").textContent = device;
  for (const i of [0, 1]) {
    const v = Math.max(-1, Math.min(1, axes[i]));
    $(`v${i}`).textContent = v.toFixed(2);
    const bar = $(`m${i}`);
    bar.style.left = `${50 + Math.min(0, v) * 50}%`;
    bar.style.width = `${Math.abs(v) * 50}%`;
  }
  const active = !!(view && (view.step === "run" || view.step === "familiarisation"));
  sock.postMessage({type: "axes", axes: axes.map((v) => Math.max(-1, Math.min(1, v))), device, active});
}
setInterval(inputTick, 33);

// A key change is sent at once, not only at the next 30 Hz tick.
window.addEventListener("keydown", (e) => {
  if (STEER[e.code]) { e.preventDefault(); if (!keys.has(e.code)) { keys.add(e.code); inputTick(); } }
});
window.addEventListener("keyup", (e) => {
  if (STEER[e.code]) { e.preventDefault(); keys.delete(e.code); inputTick(); }
});
window.addEventListener("blur", () => keys.clear());
// Keep the keyboard on this page: the view cannot take focus (shield over it, tabindex -1).
$("shield").addEventListener("mousedown", (e) => { e.preventDefault(); document.body.focus(); });
$("viewer").addEventListener("load", () => { document.body.focus(); });

$("btn-consent").onclick = clicked("btn-consent", () => api("consent", {}));
$("btn-instructions").onclick = clicked("btn-instructions", () => api("instructions", {}));
let starting = false;       // a start was sent and neither a state nor an error came back
$("btn-start").onclick = () => {
  send({type: "start"});
  starting = true;
  overlay("Starting…", "", false);
  document.body.focus();
};
$("chase").onchange = () => {
  send({type: "view", mode: $("chase").checked ? "chase" : "top"});
  document.body.focus();
};

function renderQuestionnaire() {
  const f = $("q-form");
  $("q-title").textContent = `Your rating of ${view.label}`;
  hudIdle();
  f.replaceChildren();
  for (const it of view.items) {
    // Built as elements: an item's id and texts come from the study config.
    const d = document.createElement("div");
    d.className = "item";
    const q = document.createElement("div"), scale = document.createElement("div");
    const anchors = document.createElement("div");
    q.className = "q"; scale.className = "scale"; anchors.className = "anchors";
    q.textContent = it.text;
    for (let v = it.min; v <= it.max; v++) {
      const label = document.createElement("label"), input = document.createElement("input");
      input.type = "radio"; input.name = it.id; input.value = String(v);
      label.append(input, String(v));
      scale.appendChild(label);
    }
    const lo = document.createElement("span"), hi = document.createElement("span");
    lo.textContent = `${it.min} ${it.low}`; hi.textContent = `${it.max} ${it.high}`;
    anchors.append(lo, hi);
    d.append(q, scale, anchors);
    f.appendChild(d);
  }
  $("q-notes").value = ""; $("q-err").textContent = "";
}

$("btn-q").onclick = async () => {
  const answers = {};
  for (const it of view.items) {
    const c = Array.from($("q-form").querySelectorAll("input[type=radio]"))
      .find((x) => x.name === it.id && x.checked);
    if (!c) { $("q-err").textContent = "Please answer every question."; return; }
    answers[it.id] = parseInt(c.value, 10);
  }
  $("btn-q").disabled = true;
  try { await api("questionnaire", {answers, notes: $("q-notes").value}); refresh(); }
  catch (e) { $("q-err").textContent = e.message; }
  finally { $("btn-q").disabled = false; }
};
$("btn-final").onclick = clicked("btn-final", () => api("final", {notes: $("f-notes").value}));

connect();
refresh();
