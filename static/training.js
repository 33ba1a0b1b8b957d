// Training page: start, resume or cancel the background re-training; live progress from
// the engine's server-sent events: iteration, ETA, the loss of each task on a chart, and
// the outcome (promoted or rejected, and why).
"use strict";
document.addEventListener("DOMContentLoaded", () => {
  const { api, el, message, errorText } = needle;
  const canvas = document.getElementById("loss-chart");
  const ctx = canvas.getContext("2d");
  const COLORS = ["#e6194b", "#3cb44b", "#4363d8", "#f58231", "#888"];
  const NAMES = ["task 1 (needle in haystack)", "task 2 (all parts)", "task 3 (needle in its image)", "task 4 (vector spread)", "total"];
  let series = [[], [], [], [], []];
  let total = 0;

  function legend() {
    const l = document.getElementById("legend");
    l.replaceChildren();
    NAMES.forEach((n, i) => {
      const s = el("span", { class: "swatch" }); s.style.background = COLORS[i];
      l.append(s, document.createTextNode(" " + n + "  "));
    });
  }

  function chart() {
    const w = canvas.width, h = canvas.height, pad = 40;
    ctx.clearRect(0, 0, w, h);
    ctx.strokeStyle = "#999"; ctx.lineWidth = 1;
    ctx.strokeRect(pad, 10, w - pad - 10, h - pad - 10);
    const all = series.flat();
    if (!all.length) return;
    const maxX = Math.max(total, ...all.map((p) => p[0]), 1);
    const maxY = Math.max(...all.map((p) => p[1]), 1e-6);
    ctx.fillStyle = "#555"; ctx.font = "11px sans-serif";
    ctx.fillText(maxY.toFixed(3), 2, 18); ctx.fillText("0", 28, h - pad);
    ctx.fillText(String(maxX), w - 50, h - pad + 14);
    series.forEach((pts, i) => {
      if (!pts.length) return;
      ctx.strokeStyle = COLORS[i]; ctx.lineWidth = i === 4 ? 2 : 1.2;
      ctx.beginPath();
      pts.forEach(([x, y], n) => {
        const px = pad + (x / maxX) * (w - pad - 10);
        const py = 10 + (1 - y / maxY) * (h - pad - 10);
        if (n === 0) ctx.moveTo(px, py); else ctx.lineTo(px, py);
      });
      ctx.stroke();
    });
  }

  function outcome(text, kind) {
    const ul = document.getElementById("outcome");
    ul.prepend(el("li", { class: kind || "" }, new Date().toLocaleTimeString() + "  " + text));
  }

  async function runs() {
    const r = await api("GET", "/api/training");
    if (!r.ok) return;
    const tb = document.querySelector("#runs tbody");
    tb.replaceChildren();
    for (const run of r.data.runs) {
      const tr = el("tr");
      tr.append(el("td", {}, "#" + run.id), el("td", {}, run.status),
        el("td", {}, run.iterations_done + " / " + run.iterations_total),
        el("td", {}, run.model_id === null ? "" : "#" + run.model_id), el("td", {}, run.error || ""));
      tb.append(tr);
    }
    document.getElementById("run").textContent = r.data.running ? ("run #" + r.data.running + " running") : "no run in progress";
  }

  function onTraining(d) {
    const p = d.progress;
    if (p.event === "started" || p.kind === "started" || p.Started) { series = [[], [], [], [], []]; }
    // TrainEvent is serialised with its own tag; read the iteration fields where present.
    const it = p.iteration, tot = p.total;
    if (it !== undefined && tot !== undefined && p.losses) {
      total = tot;
      p.losses.forEach((l, i) => { if (l !== null && l !== undefined) series[i].push([it, l]); });
      series[4].push([it, p.total_loss]);
      if (series[4].length > 4000) series = series.map((s) => s.filter((_, n) => n % 2 === 0));
      document.getElementById("run").textContent = "run #" + d.run_id;
      document.getElementById("iter").textContent = "iteration " + it + " / " + tot;
      const eta = Math.round(p.eta_seconds);
      document.getElementById("eta").textContent = "ETA " + Math.floor(eta / 60) + " min " + (eta % 60) + " s";
      const bar = document.getElementById("bar"); bar.max = tot; bar.value = it;
      chart();
    }
  }

  const es = new EventSource("/api/events");
  es.addEventListener("training", (e) => onTraining(JSON.parse(e.data)));
  es.addEventListener("job_started", (e) => { const d = JSON.parse(e.data); series = [[], [], [], [], []]; total = d.iterations; outcome("run #" + d.run_id + " started (" + d.iterations + " iterations, from " + d.origin + ")"); runs(); });
  es.addEventListener("job_finished", (e) => { const d = JSON.parse(e.data); outcome("run #" + d.run_id + " finished in " + d.seconds.toFixed(0) + " s: model #" + d.model_id); runs(); });
  es.addEventListener("job_cancelled", (e) => { const d = JSON.parse(e.data); outcome("run #" + d.run_id + " cancelled at iteration " + d.iteration); runs(); });
  es.addEventListener("job_failed", (e) => { const d = JSON.parse(e.data); outcome("run #" + d.run_id + " failed: " + d.error, "error"); runs(); });
  // The gate's metrics side by side: candidate vs active.
  function sideBySide(d) {
    const keys = [["accuracy", "accuracy"], ["baseline_accuracy", "baseline (no needle)"], ["switch", "switch test"], ["iou", "soft IoU"], ["pickup_success", "pickup success"]];
    const f = (m, k) => (m && typeof m[k] === "number") ? m[k].toFixed(3) : "–";
    return keys.map(([k, label]) => label + " " + f(d.candidate_metrics, k) + " vs " + f(d.active_metrics, k)).join(" · ");
  }
  es.addEventListener("judged", (e) => { const d = JSON.parse(e.data); outcome("model #" + d.model_id + " judged on " + d.validation_frames + " validation frames (candidate vs active): " + sideBySide(d)); });
  es.addEventListener("promoted", (e) => { const d = JSON.parse(e.data); outcome("model #" + d.model_id + " promoted: " + d.reason, "ok"); });
  es.addEventListener("rejected", (e) => { const d = JSON.parse(e.data); outcome("model #" + d.model_id + " rejected: " + d.reason, "error"); });
  es.addEventListener("held", (e) => { const d = JSON.parse(e.data); outcome("model #" + d.model_id + " stays a candidate: " + d.reason + " (promote it by hand on the Models panel if you trust it)", "error"); });
  es.addEventListener("lagged", () => outcome("(some progress events were skipped)"));
  // A plant's worker trains queued runs: its progress arrives as run changes.
  es.addEventListener("job_queued", (e) => { const d = JSON.parse(e.data); outcome("run #" + d.run_id + " queued for the plant's worker (" + d.iterations + " iterations, from " + d.origin + ")"); runs(); });
  es.addEventListener("run_changed", () => runs());

  async function post(url, body, ok) {
    const r = await api("POST", url, body);
    if (r.ok) message(ok(r.data), "ok"); else message(errorText(r), "error");
    runs();
  }
  document.getElementById("start").addEventListener("click", () => {
    const n = Number(document.getElementById("iterations").value);
    post("/api/training", { iterations: n }, (d) => d.status === "queued" ? "Queued run #" + d.id + " for the plant's worker." : "Started run #" + d.id + ".");
  });
  document.getElementById("resume").addEventListener("click", () => post("/api/training", { resume: true }, (d) => "Resumed run #" + d.id + "."));
  document.getElementById("cancel").addEventListener("click", () => post("/api/training/cancel", {}, (d) => "Cancelling run #" + d.cancelling + " (it stops at a checkpoint)."));

  legend(); chart(); runs();
});
