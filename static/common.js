// Shared helpers of every page. No inline script anywhere (the CSP forbids it); data from
// the server is only ever put into the page with textContent, never as HTML.
"use strict";

// Script errors and CSP violations are counted on the page (the browser test reads them).
(() => {
  const count = (what) => {
    const d = document.documentElement.dataset;
    d[what] = String(Number(d[what] || 0) + 1);
  };
  window.addEventListener("error", () => count("jsErrors"));
  window.addEventListener("unhandledrejection", () => count("jsErrors"));
  document.addEventListener("securitypolicyviolation", () => count("cspViolations"));
})();

const needle = (() => {
  // fetch + JSON: resolves to {ok, status, data}; data is the parsed body (or null).
  async function api(method, url, body) {
    const opts = { method, headers: {}, credentials: "same-origin" };
    if (body instanceof FormData) {
      opts.body = body;
    } else if (body !== undefined) {
      opts.headers["Content-Type"] = "application/json";
      opts.body = JSON.stringify(body);
    }
    let resp;
    try {
      resp = await fetch(url, opts);
    } catch (e) {
      return { ok: false, status: 0, data: { error: "the server cannot be reached" } };
    }
    let data = null;
    const ty = resp.headers.get("Content-Type") || "";
    if (ty.startsWith("application/json")) {
      try { data = await resp.json(); } catch (e) { data = null; }
    }
    return { ok: resp.ok, status: resp.status, data };
  }

  // An element with attributes and text (text via textContent only).
  function el(tag, attrs, text) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (v === undefined || v === null || v === false) continue;
      if (k === "class") e.className = v;
      else if (k.startsWith("data-")) e.setAttribute(k, String(v));
      else if (k in e) e[k] = v;
      else e.setAttribute(k, String(v));
    }
    if (text !== undefined && text !== null) e.textContent = String(text);
    return e;
  }

  function message(text, kind) {
    const m = document.getElementById("message");
    if (!m) return;
    m.textContent = text || "";
    m.className = "message" + (kind ? " " + kind : "");
  }

  function errorText(r) {
    return (r.data && r.data.error) ? r.data.error : ("request failed (" + r.status + ")");
  }

  // Colour swatches: the colour comes from a data attribute (no inline style allowed).
  function paintSwatches(root) {
    for (const s of (root || document).querySelectorAll("[data-color].swatch, .swatch[data-color]")) {
      s.style.background = s.dataset.color;
    }
  }

  // The station's state in the header, every 2 s: its model, its run, and an outage of
  // the store (unreachable, disk full) in red while it lasts.
  async function statusLine() {
    const line = document.getElementById("status-line");
    if (!line) return;
    const r = await api("GET", "/api/status");
    if (!r.ok || !r.data) {
      line.textContent = errorText(r);
      line.classList.add("outage");
      return;
    }
    const d = r.data;
    let t = d.model ? ("model " + (d.model.id === null ? "bundled" : "#" + d.model.id)) : "no model";
    if (d.training_run) t += " · training run " + d.training_run;
    if (d.store_line) t = d.store_line + " · " + t;
    line.textContent = t;
    line.classList.toggle("outage", !!d.store_line);
    document.documentElement.dataset.store = d.store ? d.store.state : "";
  }

  document.addEventListener("DOMContentLoaded", () => {
    paintSwatches();
    statusLine();
    setInterval(() => { if (!document.hidden) statusLine(); }, 2000);
  });
  return { api, el, message, errorText, paintSwatches };
})();
