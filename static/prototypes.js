// Prototypes page: the classes' needle images; capture a new one from a frozen camera
// frame (drag a box around the part) or upload an image (a phone opens its camera).
"use strict";
document.addEventListener("DOMContentLoaded", () => {
  const { api, el, message, errorText } = needle;
  const canvas = document.getElementById("proto-canvas");
  const ctx = canvas.getContext("2d");
  let frozen = null, img = null, scale = 1, box = null, start = null;

  async function list() {
    const r = await api("GET", "/api/prototypes");
    const ul = document.getElementById("proto-list");
    ul.replaceChildren();
    if (!r.ok) { message(errorText(r), "error"); return; }
    if (!r.data.length) ul.append(el("li", { class: "small" }, "No prototypes yet."));
    for (const p of r.data) {
      const li = el("li", { class: "card" });
      li.append(el("img", { src: "/api/frames/" + p.image_id + "/image", alt: p.class_name }));
      const meta = el("span", { class: "meta" });
      const sw = el("span", { class: "swatch" }); sw.style.background = p.color;
      meta.append(sw, el("b", {}, p.class_name), el("span", { class: "small" }, " image #" + p.image_id));
      li.append(meta);
      ul.append(li);
    }
  }

  function draw() {
    if (!img) return;
    ctx.drawImage(img, 0, 0, canvas.width, canvas.height);
    if (box) {
      ctx.lineWidth = 2; ctx.strokeStyle = "#ffe119"; ctx.setLineDash([6, 4]);
      ctx.strokeRect(box.x * scale, box.y * scale, box.width * scale, box.height * scale);
      ctx.setLineDash([]);
    }
  }

  document.getElementById("freeze").addEventListener("click", async () => {
    const r = await api("GET", "/api/live");
    if (!r.ok) { message(errorText(r), "error"); return; }
    frozen = r.data; box = null;
    const i = new Image();
    i.onload = () => {
      img = i;
      const maxW = Math.min(800, canvas.parentElement.clientWidth || 800);
      scale = Math.min(1.5, maxW / frozen.width);
      canvas.width = Math.round(frozen.width * scale); canvas.height = Math.round(frozen.height * scale);
      draw();
      message("Frame " + frozen.seq + " frozen: drag a box around the part.");
    };
    i.src = frozen.frame_url;
  });

  const pos = (e) => { const r = canvas.getBoundingClientRect(); return { x: (e.clientX - r.left) / scale, y: (e.clientY - r.top) / scale }; };
  canvas.addEventListener("pointerdown", (e) => { if (!frozen) return; start = pos(e); canvas.setPointerCapture(e.pointerId); });
  canvas.addEventListener("pointermove", (e) => {
    if (!start) return;
    const p = pos(e);
    const x0 = Math.max(0, Math.min(start.x, p.x)), y0 = Math.max(0, Math.min(start.y, p.y));
    const x1 = Math.min(frozen.width, Math.max(start.x, p.x)), y1 = Math.min(frozen.height, Math.max(start.y, p.y));
    box = { x: Math.floor(x0), y: Math.floor(y0), width: Math.max(1, Math.floor(x1 - x0)), height: Math.max(1, Math.floor(y1 - y0)) };
    draw();
  });
  canvas.addEventListener("pointerup", () => { start = null; document.getElementById("capture").disabled = !box; });

  function className() {
    const n = document.getElementById("class-name").value.trim();
    if (!n) message("Name the class first.", "error");
    return n;
  }

  document.getElementById("capture").addEventListener("click", async () => {
    const name = className(); if (!name || !frozen) return;
    const r = await api("POST", "/api/prototypes/from-camera", { class_name: name, seq: frozen.seq, crop: box });
    if (r.ok) { message("Captured the prototype of " + r.data.class_name + ".", "ok"); list(); }
    else message(errorText(r), "error");
  });

  document.getElementById("upload-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    const name = className(); if (!name) return;
    const f = document.getElementById("file").files[0];
    if (!f) { message("Choose an image.", "error"); return; }
    const fd = new FormData();
    fd.append("class_name", name);
    fd.append("image", f);
    message("Uploading…");
    const r = await api("POST", "/api/prototypes", fd);
    if (r.ok) { message("Uploaded the prototype of " + r.data.class_name + ".", "ok"); list(); }
    else message(errorText(r), "error");
  });

  list();
});
