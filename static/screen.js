"use strict";
// The browser and device check before consent (issue 24 §2): WebGL, the viewport, a key
// or gamepad button pressed, and 3 s of WebGL drawing. The server judges the figures and
// either enrols the person (their own link follows) or records them as screened out.
const $ = (id) => document.getElementById(id);
const key = location.pathname.split("/")[2];

function webglContext() {
  try { return $("probe").getContext("webgl2") || $("probe").getContext("webgl"); }
  catch (_) { return null; }
}

// Frames a second of a canvas redrawn with WebGL on every animation frame, for `ms`.
function fpsProbe(gl, ms) {
  return new Promise((resolve) => {
    let frames = 0;
    const t0 = performance.now();
    const draw = (t) => {
      const x = ((t - t0) / ms) % 1;
      gl.clearColor(0.2 + 0.6 * x, 0.4, 0.8 - 0.6 * x, 1);
      gl.clear(gl.COLOR_BUFFER_BIT);
      frames++;
      if (t - t0 >= ms) resolve(Math.round(10 * frames * 1000 / (t - t0)) / 10);
      else requestAnimationFrame(draw);
    };
    requestAnimationFrame(draw);
  });
}

// "keyboard" once the → key is pressed, "gamepad" once a gamepad button is, or null after
// `ms` without either.
function inputCheck(ms) {
  return new Promise((resolve) => {
    $("screen-key").classList.remove("hidden");
    let done = false;
    const finish = (what) => {
      if (done) return;
      done = true;
      window.removeEventListener("keydown", onKey);
      $("screen-key").classList.add("hidden");
      resolve(what);
    };
    const onKey = (e) => { if (e.key === "ArrowRight") { e.preventDefault(); finish("keyboard"); } };
    window.addEventListener("keydown", onKey);
    const t0 = performance.now();
    const poll = () => {
      if (done) return;
      for (const g of (navigator.getGamepads ? navigator.getGamepads() : [])) {
        if (g && g.buttons.some((b) => b.pressed)) { finish("gamepad"); return; }
      }
      if (performance.now() - t0 > ms) finish(null);
      else setTimeout(poll, 50);
    };
    poll();
  });
}

async function run() {
  document.body.focus();
  const gl = webglContext();
  const figures = {webgl: !!gl, width: Math.round(window.innerWidth),
                   height: Math.round(window.innerHeight), input: null, fps: null,
                   user_agent: navigator.userAgent.slice(0, 300)};
  if (gl) figures.fps = await fpsProbe(gl, 3000);
  $("screen-status").textContent = "One more step:";
  figures.input = await inputCheck(60000);
  $("screen-status").textContent = "Thank you, one moment…";
  let r;
  try { r = await lisc.request(`/api/join/${key}/screen${location.search}`, figures); }
  catch (e) { $("page-err").textContent = e.message; return; }
  if (r.passed && r.next) { location.replace(r.next); return; }
  $("screen-reasons").replaceChildren(...r.reasons.map((t) => {
    const li = document.createElement("li"); li.textContent = t; return li;
  }));
  if (r.link && /^https?:\/\//.test(r.link)) {
    $("screen-link").href = r.link; $("screen-link").classList.remove("hidden");
  }
  $("screening").classList.remove("on");
  $("screened-out").classList.add("on");
}
run();
