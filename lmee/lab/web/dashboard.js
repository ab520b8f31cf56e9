// The LMEE lab dashboard: buttons call the API (with the session's CSRF token), the page's
// parts are redrawn from the server's own (escaped) fragments when the event stream says
// that something changed. No inline script (the Content-Security-Policy forbids it).
"use strict";

const csrf = () => document.querySelector('meta[name="csrf-token"]').content;

function showError(text) {
  const box = document.getElementById("error");
  if (!box) return;
  box.textContent = text;
  box.hidden = !text;
}

async function call(method, url, body, type) {
  const headers = { "X-CSRF-Token": csrf() };
  if (type) headers["Content-Type"] = type;
  const r = await fetch(url, { method, headers, body, credentials: "same-origin" });
  if (!r.ok) {
    let detail = r.statusText;
    try { detail = (await r.json()).detail || detail; } catch (e) { /* not JSON */ }
    showError(`${method} ${url}: ${r.status} ${detail}`);
  } else {
    showError("");
  }
  return r;
}

async function refresh(name) {
  const box = document.querySelector(`[data-fragment="${name}"]`);
  if (!box) return;
  const r = await fetch(`/fragments/${name}`, { credentials: "same-origin" });
  if (r.ok) box.innerHTML = await r.text();      // the server's template, every name escaped
}

document.addEventListener("click", async (e) => {
  const b = e.target.closest("button[data-action]");
  if (!b) return;
  const item = b.dataset.item;
  switch (b.dataset.action) {
    case "abort": await call("POST", `/api/v1/queue/${item}/abort`); break;
    case "remove": await call("DELETE", `/api/v1/queue/${item}`); break;
    case "move": await call("POST", `/api/v1/queue/${item}/move?to=${encodeURIComponent(b.dataset.to)}`); break;
    case "rig": await call("POST", `/api/v1/rigs/${encodeURIComponent(b.dataset.rig)}/${b.dataset.verb}`); break;
    case "logout": await call("POST", "/logout"); window.location = "/login"; return;
  }
  refresh("queue"); refresh("rigs");
});

document.addEventListener("submit", async (e) => {
  const form = e.target.closest("form#upload");
  if (!form) return;
  e.preventDefault();
  const file = form.elements.campaign.files[0];
  if (!file) return;
  const q = new URLSearchParams();
  if (form.elements.name.value) q.set("name", form.elements.name.value);
  q.set("on_failure", form.elements.on_failure.value);
  q.set("retries", form.elements.retries.value || "0");
  const r = await call("POST", `/api/v1/queue?${q}`, await file.text(), "application/yaml");
  if (r.ok) { form.reset(); refresh("queue"); }
});

if (document.querySelector("[data-fragment]")) {
  const events = new EventSource("/api/v1/events");
  events.addEventListener("status", () => refresh("rigs"));
  events.addEventListener("queue", () => { refresh("queue"); refresh("rigs"); });
  events.addEventListener("history", () => { refresh("history"); refresh("queue"); });
}
