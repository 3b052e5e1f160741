"use strict";
// The token is typed (or pasted) here, or arrives through /login?token=…, which the server
// turns into the session cookie and a redirect: it never stays in the page's URL. A wrong
// token there comes back as /login?failed=1.
const err = document.getElementById("err");
if (new URLSearchParams(location.search).has("failed"))
  err.textContent = "That link's token is not this server's: paste the token `lisc serve` " +
    "printed (or the one in lisc-token.txt beside the database).";

// FastAPI's errors: {"detail": "text"} or, for a malformed body, {"detail": [{msg: …}, …]}
function detailText(body, fallback) {
  const d = body && body.detail;
  if (typeof d === "string") return d;
  if (Array.isArray(d)) return d.map(x => (x && x.msg) || String(x)).join("; ");
  return fallback;
}

document.getElementById("f").onsubmit = async (e) => {
  e.preventDefault();
  let r;
  try {
    r = await fetch("/login", {method: "POST", headers: {"Content-Type": "application/json"},
      body: JSON.stringify({token: document.getElementById("token").value})});
  } catch (_) {
    err.textContent = "The server does not answer: is `lisc serve` running?";
    return;
  }
  if (r.ok) { location.href = "/dashboard"; return; }
  let body = null;
  try { body = await r.json(); } catch (_) { /* not JSON */ }
  err.textContent = r.status === 401 ? "Wrong token." : detailText(body, "login failed");
};
