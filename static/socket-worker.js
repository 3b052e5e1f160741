// The subject's socket lives here, off the page's main thread: the view can keep the main
// thread busy for hundreds of milliseconds (software rendering), and the server treats input
// older than 200 ms as stale. This worker relays every frame to the page verbatim and keeps
// sending the last axes the page reported, at 30 Hz, from its own timer.
"use strict";
let ws = null, url = null, backoff = 250, stop = false;
let axes = [0, 0], device = "keyboard", active = false;
let seq = 0;  // per connection: the server drops an input whose seq is not above the last
const outbox = [];  // messages the page sent before the socket was open

function open() {
  ws = new WebSocket(url);
  ws.onopen = () => {
    backoff = 250;
    seq = 0;
    while (outbox.length) ws.send(outbox.shift());
    postMessage({type: "open"});
  };
  ws.onmessage = (ev) => {
    // The server asks whether this page is still there when another connection of the
    // same link arrives (a reconnect after a dead network path, or a second tab): the
    // worker answers at once, whatever the page's main thread is doing.
    if (ev.data === '{"type":"probe"}') { ws.send('{"type":"ping"}'); return; }
    postMessage({type: "frame", data: ev.data});
  };
  ws.onclose = (ev) => {
    postMessage({type: "close", code: ev.code});
    // refused (a second tab), unknown link, or replaced by a newer connection of this link
    if (stop || ev.code === 4409 || ev.code === 4404 || ev.code === 4000) return;
    setTimeout(open, backoff);
    backoff = Math.min(backoff * 2, 4000);
  };
}

onmessage = (e) => {
  const m = e.data;
  if (m.type === "connect") { url = m.url; open(); }
  else if (m.type === "axes") {
    // A change goes out at once (a key press would otherwise wait up to 33 ms for the
    // timer); the timer keeps repeating the held axes.
    const changed = m.axes[0] !== axes[0] || m.axes[1] !== axes[1];
    axes = m.axes; device = m.device; active = m.active;
    if (changed) sendAxes();
  }
  else if (m.type === "send") {
    if (ws && ws.readyState === 1) ws.send(JSON.stringify(m.msg));
    else if (outbox.length < 16) outbox.push(JSON.stringify(m.msg));
  }
};

function sendAxes() {
  if (active && ws && ws.readyState === 1) ws.send(JSON.stringify({type: "input", axes, device, seq: seq++}));
}
setInterval(sendAxes, 33);
