// The panel's HTTP helper: JSON in and out, the server's refusal message as the error.
"use strict";

window.SoaApi = (() => {
  async function api(method, path, body) {
    const res = await fetch(path, {
      method,
      headers: body ? { "Content-Type": "application/json" } : {},
      body: body ? JSON.stringify(body) : undefined,
    });
    const text = await res.text();
    let data = null;
    try { data = text ? JSON.parse(text) : null; } catch (_) { data = { detail: text }; }
    if (!res.ok) {
      const detail = data && data.detail;
      const message = typeof detail === "string" ? detail
        : Array.isArray(detail) ? detail.map((d) => d.msg || JSON.stringify(d)).join("; ")
          : JSON.stringify(detail || res.statusText);
      const err = new Error(message);
      err.status = res.status;
      throw err;
    }
    return data;
  }
  // Served on the network, the panel needs the experimenter's secret: ask once, then the
  // server keeps it in an HttpOnly cookie. `ready` resolves when the API may be used.
  const ready = (async () => {
    const access = await api("GET", "/api/access");
    if (!access.login_required || access.logged_in) return;
    const box = document.getElementById("login");
    const form = document.getElementById("login-form");
    const message = document.getElementById("login-message");
    box.hidden = false;
    document.getElementById("login-secret").focus();
    await new Promise((resolve) => {
      form.addEventListener("submit", async (ev) => {
        ev.preventDefault();
        try {
          await api("POST", "/api/login", { secret: document.getElementById("login-secret").value });
          box.hidden = true;
          resolve();
        } catch (err) {
          message.textContent = err.message;
        }
      });
    });
  })();

  return { api, ready };
})();
