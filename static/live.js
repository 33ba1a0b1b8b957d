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

  function drawResult(d, img) {
    const maxW = Math.min(960, canvas.parentElement.clientWidth || 960);
    const s = Math.min(1.5, maxW / d.width);
    canvas.width = Math.round(d.width * s); canvas.height = Math.round(d.height * s);
    ctx.drawImage(img, 0, 0, canvas.width, canvas.height);
    const found = document.getElementById("found");
    found.replaceChildren();
    if (d.error) found.append(el("li", { class: "small" }, d.error));
    const seg = d.segmentation;
    if (!seg) return;
    for (const det of seg.detections) {
      const color = colors.get(det.class_id) || "#fff";
      det.instances.forEach((i, n) => {
        const x = i.x * s, y = i.y * s, r = Math.max(6, Math.sqrt(i.area / Math.PI) * s);
        ctx.lineWidth = n === 0 ? 3 : 1.5; ctx.strokeStyle = color;
        ctx.beginPath(); ctx.arc(x, y, r, 0, 2 * Math.PI); ctx.stroke();
        ctx.beginPath(); ctx.moveTo(x - 8, y); ctx.lineTo(x + 8, y); ctx.moveTo(x, y - 8); ctx.lineTo(x, y + 8); ctx.stroke();
        ctx.fillStyle = color; ctx.font = "13px sans-serif";
        ctx.fillText(det.class_name + " " + (i.score * 100).toFixed(0) + "%", x + 10, y - 10);
        found.append(el("li", {}, det.class_name + ": (" + i.x.toFixed(0) + ", " + i.y.toFixed(0) + ") score " + i.score.toFixed(2)));
      });
      if (!det.instances.length) found.append(el("li", { class: "small" }, det.class_name + ": not found"));
    }
  }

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
      img.onload = () => { shown = d; drawResult(d, img); };
      img.src = d.frame_url;
    } finally { busy = false; }
  }

  async function select() {
    const ids = [...document.querySelectorAll("#select input:checked")].map((i) => Number(i.value));
    const r = await api("POST", "/api/live/select", { class_ids: ids });
    if (!r.ok) message(errorText(r), "error");
  }
  for (const i of document.querySelectorAll("#select input")) i.addEventListener("change", select);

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
