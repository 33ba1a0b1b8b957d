// Live page: polls the shared camera's newest result, draws the frame with the found
// parts (pickup point crosses, scores), and keeps a frame with the model's draft labels.
"use strict";
document.addEventListener("DOMContentLoaded", () => {
  const { api, el, message, errorText } = needle;
  const canvas = document.getElementById("live-canvas");
  const ctx = canvas.getContext("2d");
  const colors = new Map();
  for (const s of document.querySelectorAll("#select .swatch")) {
    colors.set(Number(s.closest("label").querySelector("input").value), s.dataset.color);
  }
  let shown = null;   // the result on screen (its seq is what "keep" names)
  let busy = false;

  // The scale that fits a w x h frame in the stage: its whole width, unless the window is
  // too short for that height.
  function fitScale(w, h) {
    const stage = canvas.parentElement;
    const maxW = Math.max(160, stage.clientWidth - 4);
    const top = stage.getBoundingClientRect().top;
    // The stage is at most 100vh - 90px high (app.css): never taller, so no scroll bar
    // takes width from it.
    const maxH = Math.max(120, Math.min(window.innerHeight - Math.max(0, top) - 16, window.innerHeight - 94));
    return Math.min(maxW / w, maxH / h);
  }

  // Where a label goes: beside its point, on the first of eight spots around it that
  // overlaps no label placed before it and stays on the canvas; else stacked below the
  // last free row. Returns the box [x, y, w, h] (y is the top).
  function place(placed, x, y, w, h) {
    const hit = (b) => placed.some((p) => b[0] < p[0] + p[2] && p[0] < b[0] + b[2] && b[1] < p[1] + p[3] && p[1] < b[1] + b[3]);
    const inside = (b) => b[0] >= 0 && b[1] >= 0 && b[0] + b[2] <= canvas.width && b[1] + b[3] <= canvas.height;
    const spots = [[10, -10 - h], [10, 10], [-10 - w, -10 - h], [-10 - w, 10], [-w / 2, -16 - h], [-w / 2, 16], [14, -h / 2], [-14 - w, -h / 2]];
    for (const [dx, dy] of spots) {
      const b = [x + dx, y + dy, w, h];
      if (inside(b) && !hit(b)) return b;
    }
    const b = [Math.min(Math.max(0, x + 10), Math.max(0, canvas.width - w)), Math.max(0, y + 10), w, h];
    while (hit(b) && b[1] + h < canvas.height + h * placed.length) b[1] += h + 1;
    return b;
  }

  function drawResult(d, img) {
    const s = fitScale(d.width, d.height);
    canvas.width = Math.round(d.width * s); canvas.height = Math.round(d.height * s);
    ctx.drawImage(img, 0, 0, canvas.width, canvas.height);
    const labels = [];
    const found = document.getElementById("found");
    found.replaceChildren();
    if (d.error) found.append(el("li", { class: "small" }, d.error));
    const seg = d.segmentation;
    if (!seg) return;
    // Marks first, then labels, best first, so that no label hides a mark drawn later and
    // the best parts get the spots nearest their points.
    const marks = [];
    for (const det of seg.detections) {
      const color = colors.get(det.class_id) || "#fff";
      det.instances.forEach((i, n) => {
        const x = i.x * s, y = i.y * s, r = Math.max(6, Math.sqrt(i.area / Math.PI) * s);
        ctx.lineWidth = n === 0 ? 3 : 1.5; ctx.strokeStyle = color;
        ctx.beginPath(); ctx.arc(x, y, r, 0, 2 * Math.PI); ctx.stroke();
        ctx.beginPath(); ctx.moveTo(x - 8, y); ctx.lineTo(x + 8, y); ctx.moveTo(x, y - 8); ctx.lineTo(x, y + 8); ctx.stroke();
        marks.push({ x, y, color, score: i.score, text: det.class_name + " " + (i.score * 100).toFixed(0) + "%" });
        found.append(el("li", {}, det.class_name + ": (" + i.x.toFixed(0) + ", " + i.y.toFixed(0) + ") score " + i.score.toFixed(2)));
      });
      if (!det.instances.length) found.append(el("li", { class: "small" }, det.class_name + ": not found"));
    }
    ctx.font = "13px sans-serif"; ctx.textBaseline = "top";
    marks.sort((a, b) => b.score - a.score);
    for (const m of marks) {
      const b = place(labels, m.x, m.y, Math.ceil(ctx.measureText(m.text).width) + 6, 17);
      labels.push(b);
      ctx.fillStyle = "rgba(0, 0, 0, 0.6)"; ctx.fillRect(b[0], b[1], b[2], b[3]);
      ctx.fillStyle = m.color; ctx.fillText(m.text, b[0] + 3, b[1] + 2);
    }
    // For the browser test: where the labels went, in canvas pixels.
    canvas.dataset.labels = JSON.stringify(labels);
  }
  let last = null;
  window.addEventListener("resize", () => { if (last) drawResult(last.d, last.img); });

  async function poll() {
    if (busy || document.hidden) return;
    busy = true;
    try {
      const r = await api("GET", "/api/live");
      if (!r.ok) { document.getElementById("camera").textContent = errorText(r); return; }
      const d = r.data;
      const cam = document.getElementById("camera");
      cam.textContent = d.camera + " · " + d.camera_line + " · frame " + d.seq;
      cam.classList.toggle("error", !!(d.camera_status && d.camera_status.lost));
      if (shown && shown.seq === d.seq) return;
      const img = new Image();
      img.onload = () => { shown = d; last = { d, img }; drawResult(d, img); };
      img.src = d.frame_url;
    } finally { busy = false; }
  }

  async function select() {
    const ids = [...document.querySelectorAll("#select input:checked")].map((i) => Number(i.value));
    const r = await api("POST", "/api/live/select", { class_ids: ids });
    if (!r.ok) message(errorText(r), "error");
  }
  for (const i of document.querySelectorAll("#select input")) i.addEventListener("change", select);

  for (const slider of document.querySelectorAll("#thresholds input[type=range]")) {
    const out = slider.parentElement.querySelector("output");
    slider.addEventListener("input", () => { out.textContent = Number(slider.value).toFixed(2); });
    slider.addEventListener("change", async () => {
      const r = await api("PUT", "/api/classes/" + slider.dataset.class + "/threshold", { threshold: Number(slider.value) });
      if (r.ok) {
        out.textContent = r.data.effective_threshold.toFixed(2);
        message("Threshold of " + r.data.name + ": " + r.data.effective_threshold.toFixed(2) + " (from the next frame on).", "ok");
      } else message(errorText(r), "error");
    });
  }

  document.getElementById("keep").addEventListener("click", async () => {
    if (!shown) { message("No frame yet.", "error"); return; }
    const r = await api("POST", "/api/live/keep", { seq: shown.seq });
    if (r.ok) {
      message("Kept as frame #" + r.data.image_id + ".", "ok");
    } else message(errorText(r), "error");
  });

  poll();
  setInterval(poll, 400);
});
