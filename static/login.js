"use strict";
// The token is typed (or pasted) here, or arrives through /login?token=…, which the server
// turns into the session cookie and a redirect: it never stays in the page's URL.
document.getElementById("f").onsubmit = async (e) => {
  e.preventDefault();
  const r = await fetch("/login", {method: "POST", headers: {"Content-Type": "application/json"},
    body: JSON.stringify({token: document.getElementById("token").value})});
  if (r.ok) location.href = "/dashboard";
  else document.getElementById("err").textContent = (await r.json()).detail || "login failed";
};
