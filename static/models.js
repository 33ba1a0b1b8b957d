// Models page: every version with its metrics, which one serves, promote and roll back.
"use strict";
document.addEventListener("DOMContentLoaded", () => {
  const { api, el, message, errorText } = needle;

  function metricsText(m) {
    if (!m || typeof m !== "object") return "";
    const parts = [];
    for (const [k, v] of Object.entries(m)) {
      if (k === "report_files") continue;
      if (typeof v === "number") parts.push(k + " " + (Number.isInteger(v) ? v : v.toFixed(4)));
      else if (Array.isArray(v)) parts.push(k + " [" + v.map((x) => typeof x === "number" ? x.toFixed(3) : String(x)).join(", ") + "]");
      else if (v !== null && typeof v !== "object") parts.push(k + " " + String(v));
    }
    return parts.join(" · ");
  }

  async function load() {
    const r = await api("GET", "/api/models");
    if (!r.ok) { message(errorText(r), "error"); return; }
    const d = r.data;
    document.getElementById("active").textContent = d.active_model_id !== null
      ? "Serving model #" + d.active_model_id + "." : (d.bundled_active ? "Serving the bundled model." : "No model serves yet.");
    const tb = document.querySelector("#models tbody");
    tb.replaceChildren();
    const pics = document.getElementById("pictures");
    pics.replaceChildren();
    for (const m of d.models) {
      const tr = el("tr", { class: m.state });
      const act = el("td");
      if (m.state === "candidate") {
        const b = el("button", { type: "button" }, "Promote");
        b.addEventListener("click", () => action("/api/models/" + m.id + "/promote", "Model #" + m.id + " promoted."));
        act.append(b);
      } else if (m.state === "retired") {
        const b = el("button", { type: "button" }, "Roll back to this");
        b.addEventListener("click", () => action("/api/models/" + m.id + "/rollback", "Rolled back to model #" + m.id + "."));
        act.append(b);
      }
      const preset = m.preset && m.preset.preset ? m.preset.preset.name : "";
      tr.append(el("td", {}, "#" + m.id), el("td", {}, m.state), el("td", {}, new Date(m.created_at).toLocaleString()),
        el("td", {}, preset), el("td", { class: "small" }, metricsText(m.metrics)), el("td", { class: "small" }, m.reason || ""), act);
      tb.append(tr);
      for (let n = 0; n < m.report_pictures; n++) {
        const fig = el("figure", { class: "card" });
        fig.append(el("img", { src: "/api/models/" + m.id + "/report/" + n, alt: "model " + m.id + " picture " + n }),
          el("figcaption", {}, "model #" + m.id + " · picture " + (n + 1)));
        pics.append(fig);
      }
    }
  }

  async function action(url, ok) {
    message("Working…");
    const r = await api("POST", url, {});
    if (r.ok) message(ok, "ok"); else message(errorText(r), "error");
    load();
  }

  load();
});
