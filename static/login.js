"use strict";
// The token is typed (or pasted) here, or arrives through /login?token=…, which the server
// turns into the session cookie and a redirect: it never stays in the page's URL. A wrong
// token there comes back as /login?failed=1.
const err = document.getElementById("err");
if (new URLSearchParams(location.search).has("failed"))
  err.textContent = "That link's token is not this server's: paste the token `lisc serve` " +
    "printed (or the one in lisc-token.txt beside the database).";

document.getElementById("f").onsubmit = async (e) => {
  e.preventDefault();
  err.textContent = "";
  try {
    await lisc.request("/login", {token: document.getElementById("token").value});
    location.href = "/dashboard";
  } catch (x) {
    err.textContent = x.status === 401 ? "Wrong token." :
      x.status === 0 ? "The server does not answer: is `lisc serve` running?" : x.message;
  }
};
