"use strict";
// What every page shares: one way to call the server (its refusals and failures become one
// sentence for the page to show, never a bare console warning or "[object Object]"), and
// the websocket address on this page's own host and port.
const lisc = (() => {
  class RequestError extends Error {
    constructor(message, status) { super(message); this.status = status; }
  }

  // FastAPI's errors: {"detail": "text"} or, for a malformed body, {"detail": [{msg}, …]}
  function detailText(body, fallback) {
    const d = body && body.detail;
    if (typeof d === "string" && d) return d;
    if (Array.isArray(d) && d.length)
      return d.map((x) => (x && x.msg) ? (x.loc && x.loc.length ? `${x.loc[x.loc.length - 1]}: ${x.msg}` : x.msg)
                                       : String(x)).join("; ");
    return fallback;
  }

  // GET without a body, POST (or `method`) with one; the JSON answer, or a RequestError.
  async function request(url, body, method) {
    const init = body === undefined && !method ? {} : {method: method || "POST",
      headers: {"Content-Type": "application/json"}, body: JSON.stringify(body || {})};
    let r;
    try { r = await fetch(url, init); }
    catch (_) { throw new RequestError("The server does not answer; check the connection.", 0); }
    let data = null;
    try { data = await r.json(); } catch (_) { /* not JSON */ }
    if (!r.ok) throw new RequestError(detailText(data, `The request failed (HTTP ${r.status}).`), r.status);
    return data;
  }

  function socketUrl(path) {
    return `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}${path}`;
  }

  return {RequestError, detailText, request, socketUrl};
})();
