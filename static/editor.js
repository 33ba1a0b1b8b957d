// The label editor: the frame on a canvas with its circles in class colours.
// Click adds a circle of the current class, drag moves one, Delete removes the selected one,
// 1-9 or the class list change the class, Ctrl-Z / Ctrl-Shift-Z undo and redo, S saves,
// N / P go to the next / previous frame, + / - zoom. A save names the version it started
// from; a 409 shows the other version beside this one and loses neither.
"use strict";

document.addEventListener("DOMContentLoaded", () => {
  const root = document.getElementById("editor");
  if (!root) return;
  const { api, el, message, errorText } = needle;
  const imageId = Number(root.dataset.imageId);
  const W = Number(root.dataset.width), H = Number(root.dataset.height);
  const query = root.dataset.query ? ("?" + root.dataset.query) : "";
  const canvas = document.getElementById("canvas");
  const ctx = canvas.getContext("2d");
  const stage = document.getElementById("stage");
  const classes = [...document.querySelectorAll("#classes button.class")].map((b) => ({
    id: Number(b.dataset.classId), color: b.dataset.color, name: b.textContent.trim(), button: b,
  }));
  const classById = new Map(classes.map((c) => [c.id, c]));
  const defaultRadius = Math.max(2, 15 * W / 256);

  let circles = [];          // [{class_id, x, y, radius}]
  let version = null;        // the labels_version this edit started from
  let labelState = "none";
  let current = classes.length ? classes[0].id : null;
  let selected = -1;
  let undoStack = [], redoStack = [];
  let dirty = false;
  let theirs = null;         // the other version's circles after a conflict
  let theirsVersion = null;
  let prediction = null;     // {class_id, instances}
  let zoom = 1, scale = 1;
  let drag = null;
  let leaveArmed = false;
  const img = new Image();

  const snapshot = () => JSON.stringify(circles);
  const restore = (s) => { circles = JSON.parse(s); selected = -1; changed(); };
  function record(before) { undoStack.push(before); if (undoStack.length > 500) undoStack.shift(); redoStack = []; }
  function undo() { if (!undoStack.length) return; redoStack.push(snapshot()); restore(undoStack.pop()); }
  function redo() { if (!redoStack.length) return; undoStack.push(snapshot()); restore(redoStack.pop()); }

  function changed() {
    dirty = true; leaveArmed = false;
    draw(); list();
  }

  function layout() {
    const avail = Math.max(200, stage.clientWidth - 4);
    scale = Math.min(avail / W, 3) * zoom;
    canvas.width = Math.round(W * scale);
    canvas.height = Math.round(H * scale);
    canvas.dataset.scale = String(scale);
    draw();
  }

  function colorOf(id) { const c = classById.get(id); return c ? c.color : "#ffffff"; }
  function nameOf(id) { const c = classById.get(id); return c ? c.name : ("class " + id); }

  function ring(c, color, width, dash) {
    const x = c.x * scale, y = c.y * scale, r = c.radius * scale;
    ctx.setLineDash(dash || []);
    ctx.lineWidth = width + 2; ctx.strokeStyle = "rgba(0,0,0,0.6)";
    ctx.beginPath(); ctx.arc(x, y, r, 0, 2 * Math.PI); ctx.stroke();
    ctx.lineWidth = width; ctx.strokeStyle = color;
    ctx.beginPath(); ctx.arc(x, y, r, 0, 2 * Math.PI); ctx.stroke();
    const a = Math.max(4, r * 0.3);
    ctx.setLineDash([]);
    ctx.beginPath(); ctx.moveTo(x - a, y); ctx.lineTo(x + a, y); ctx.moveTo(x, y - a); ctx.lineTo(x, y + a); ctx.stroke();
  }

  function draw() {
    ctx.setLineDash([]);
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    if (img.complete && img.naturalWidth) ctx.drawImage(img, 0, 0, canvas.width, canvas.height);
    if (theirs) for (const c of theirs) ring(c, colorOf(c.class_id), 1.5, [6, 4]);
    if (prediction) {
      for (const i of prediction.instances) {
        ring({ x: i.x, y: i.y, radius: defaultRadius }, colorOf(prediction.class_id), 1.5, [2, 3]);
        ctx.fillStyle = "#fff"; ctx.font = "12px sans-serif";
        ctx.fillText((i.score * 100).toFixed(0) + "%", i.x * scale + 6, i.y * scale - 6);
      }
    }
    circles.forEach((c, i) => ring(c, colorOf(c.class_id), i === selected ? 4 : 2));
    canvas.dataset.circles = JSON.stringify(circles);
    canvas.dataset.version = String(version);
  }

  function list() {
    const ul = document.getElementById("circles");
    ul.replaceChildren();
    circles.forEach((c, i) => {
      const li = el("li", { class: i === selected ? "selected" : "" });
      const sw = el("span", { class: "swatch" }); sw.style.background = colorOf(c.class_id);
      li.append(sw, el("span", {}, nameOf(c.class_id) + " (" + c.x.toFixed(0) + ", " + c.y.toFixed(0) + ")"));
      li.addEventListener("click", () => { selected = i; draw(); list(); });
      ul.append(li);
    });
    document.getElementById("count").textContent = "(" + circles.length + ")";
    document.getElementById("version").textContent = String(version);
    document.getElementById("state").textContent = labelState + (dirty ? " · unsaved" : "");
    for (const c of classes) c.button.classList.toggle("current", c.id === current);
    document.getElementById("undo").disabled = !undoStack.length;
    document.getElementById("redo").disabled = !redoStack.length;
  }

  function setClass(id) {
    if (!classById.has(id)) return;
    current = id;
    if (selected >= 0 && circles[selected] && circles[selected].class_id !== id) {
      record(snapshot());
      circles[selected].class_id = id;
      changed();
    } else { list(); }
  }

  const clamp = (v, lo, hi) => Math.min(hi, Math.max(lo, v));
  function toImage(e) {
    const r = canvas.getBoundingClientRect();
    return { x: clamp((e.clientX - r.left) / scale, 0, W), y: clamp((e.clientY - r.top) / scale, 0, H) };
  }
  function hit(p) {
    for (let i = circles.length - 1; i >= 0; i--) {
      const c = circles[i];
      const d = Math.hypot(c.x - p.x, c.y - p.y);
      if (d <= Math.max(c.radius, 6 / scale)) return i;
    }
    return -1;
  }

  canvas.addEventListener("pointerdown", (e) => {
    if (e.button !== 0) return;
    canvas.focus();
    const p = toImage(e);
    const i = hit(p);
    if (i >= 0) {
      selected = i;
      drag = { index: i, dx: p.x - circles[i].x, dy: p.y - circles[i].y, before: snapshot(), moved: false };
      draw(); list();
    } else {
      if (current === null) { message("Add a class first (Prototypes page).", "error"); return; }
      record(snapshot());
      circles.push({ class_id: current, x: p.x, y: p.y, radius: defaultRadius });
      selected = circles.length - 1;
      drag = { index: selected, dx: 0, dy: 0, before: null, moved: false };
      changed();
    }
    canvas.setPointerCapture(e.pointerId);
    e.preventDefault();
  });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    const p = toImage(e);
    const c = circles[drag.index];
    c.x = clamp(p.x - drag.dx, 0, W); c.y = clamp(p.y - drag.dy, 0, H);
    drag.moved = true;
    draw();
  });
  function endDrag() {
    if (!drag) return;
    if (drag.moved && drag.before !== null) record(drag.before);
    if (drag.moved) changed();
    drag = null;
  }
  canvas.addEventListener("pointerup", endDrag);
  canvas.addEventListener("pointercancel", endDrag);

  function removeSelected() {
    if (selected < 0 || !circles[selected]) return;
    record(snapshot());
    circles.splice(selected, 1);
    selected = -1;
    changed();
  }

  async function load() {
    const r = await api("GET", "/api/frames/" + imageId);
    if (!r.ok) { message(errorText(r), "error"); return; }
    adopt(r.data.labels);
    dirty = false;
    list(); draw();
  }

  function adopt(f) {
    version = f.labels_version;
    labelState = f.label_state;
    circles = f.labels.map((l) => ({ class_id: l.class_id, x: l.x, y: l.y, radius: l.radius }));
    selected = -1;
  }

  async function save(stateOverride) {
    const state = stateOverride || document.getElementById("save-state").value;
    const body = { version, state: circles.length ? state : (state === "confirmed" ? "confirmed" : "none"), labels: circles };
    message("Saving…");
    const r = await api("PUT", "/api/frames/" + imageId + "/labels", body);
    if (r.ok) {
      adopt(r.data);
      dirty = false; theirs = null; theirsVersion = null;
      document.getElementById("conflict").hidden = true;
      message("Saved: version " + version + ".", "ok");
      draw(); list();
    } else if (r.status === 409 && r.data && r.data.current) {
      const cur = r.data.current;
      theirs = cur.labels.map((l) => ({ class_id: l.class_id, x: l.x, y: l.y, radius: l.radius }));
      theirsVersion = cur.labels_version;
      const by = cur.labels.length ? cur.labels[cur.labels.length - 1].origin : "someone";
      document.getElementById("conflict-text").textContent =
        "It is now at version " + cur.labels_version + " (" + cur.label_state + ", " + cur.labels.length +
        " circles, last saved from " + by + "); yours started from version " + version + ".";
      document.getElementById("conflict").hidden = false;
      message("Not saved: the frame changed meanwhile.", "error");
      draw();
    } else {
      message(errorText(r), "error");
    }
  }

  document.getElementById("keep-mine").addEventListener("click", () => {
    if (theirsVersion === null) return;
    version = theirsVersion;
    save();
  });
  document.getElementById("take-theirs").addEventListener("click", () => {
    if (!theirs) return;
    record(snapshot());
    circles = theirs; version = theirsVersion; theirs = null; theirsVersion = null;
    document.getElementById("conflict").hidden = true;
    changed();
    dirty = false; list();
    message("Took their version (Undo brings yours back).", "ok");
  });

  async function predict() {
    const cls = Number(document.getElementById("proto").value);
    if (!cls) { message("Choose a prototype first.", "error"); return; }
    message("Predicting…");
    const r = await api("POST", "/api/segment", { class_id: cls, image_id: imageId });
    if (!r.ok) { message(errorText(r), "error"); return; }
    const d = r.data.detections[0];
    prediction = { class_id: cls, instances: d ? d.instances : [] };
    document.getElementById("prediction").textContent =
      prediction.instances.length + " found by model " + (r.data.model_id === null ? "bundled" : "#" + r.data.model_id);
    document.getElementById("accept").disabled = !prediction.instances.length;
    message("");
    draw();
  }
  function acceptPrediction() {
    if (!prediction || !prediction.instances.length) return;
    record(snapshot());
    for (const i of prediction.instances) circles.push({ class_id: prediction.class_id, x: clamp(i.x, 0, W), y: clamp(i.y, 0, H), radius: defaultRadius });
    prediction = null;
    document.getElementById("accept").disabled = true;
    document.getElementById("prediction").textContent = "";
    changed();
  }

  function go(target) {
    if (!target) { message("No more frames that way."); return; }
    if (dirty && !leaveArmed) { leaveArmed = true; message("Unsaved changes: S saves them; press again to leave without saving.", "error"); return; }
    window.location.href = "/frames/" + target + query;
  }

  function setZoom(z) { zoom = clamp(z, 0.25, 8); layout(); }

  document.addEventListener("keydown", (e) => {
    const t = e.target;
    if (t && (t.tagName === "INPUT" || t.tagName === "SELECT" || t.tagName === "TEXTAREA")) return;
    const k = e.key;
    const ctrl = e.ctrlKey || e.metaKey;
    if (ctrl && (k === "z" || k === "Z")) { e.preventDefault(); if (e.shiftKey) redo(); else undo(); return; }
    if (ctrl && (k === "y" || k === "Y")) { e.preventDefault(); redo(); return; }
    if (ctrl || e.altKey) return;
    if (k === "Delete" || k === "Backspace") { e.preventDefault(); removeSelected(); }
    else if (k >= "1" && k <= "9") { const c = classes[Number(k) - 1]; if (c) setClass(c.id); }
    else if (k === "s" || k === "S") { e.preventDefault(); save(); }
    else if (k === "n" || k === "N") go(root.dataset.next);
    else if (k === "p" || k === "P") go(root.dataset.prev);
    else if (k === "+" || k === "=") setZoom(zoom * 1.25);
    else if (k === "-") setZoom(zoom / 1.25);
    else if (k === "Escape") { selected = -1; draw(); list(); }
  });
  canvas.addEventListener("wheel", (e) => { if (!e.ctrlKey) return; e.preventDefault(); setZoom(zoom * (e.deltaY < 0 ? 1.1 : 1 / 1.1)); }, { passive: false });

  for (const c of classes) c.button.addEventListener("click", () => setClass(c.id));
  document.getElementById("save").addEventListener("click", () => save());
  document.getElementById("undo").addEventListener("click", undo);
  document.getElementById("redo").addEventListener("click", redo);
  document.getElementById("zoom-in").addEventListener("click", () => setZoom(zoom * 1.25));
  document.getElementById("zoom-out").addEventListener("click", () => setZoom(zoom / 1.25));
  document.getElementById("predict").addEventListener("click", predict);
  document.getElementById("accept").addEventListener("click", acceptPrediction);
  const prev = document.getElementById("prev"), next = document.getElementById("next");
  prev.addEventListener("click", (e) => { e.preventDefault(); go(root.dataset.prev); });
  next.addEventListener("click", (e) => { e.preventDefault(); go(root.dataset.next); });
  prev.classList.toggle("disabled", !root.dataset.prev);
  next.classList.toggle("disabled", !root.dataset.next);
  window.addEventListener("resize", layout);
  window.addEventListener("beforeunload", (e) => { if (dirty && !leaveArmed) { e.preventDefault(); } });

  img.onload = () => { canvas.dataset.ready = "1"; layout(); };
  img.src = "/api/frames/" + imageId + "/image";
  layout();
  load();
});
