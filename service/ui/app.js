"use strict";
// The calidet dashboard: plain JS against the service's own API (no CDN, no build step).
const G = { xMin: 0, xMax: 70.4, yMin: -32, yMax: 32, scale: 8 };  // metres; 8 px per metre

function toCanvas(x, y) {  // LiDAR frame (x forward, y left) -> canvas (forward up)
  return [(G.yMax - y) * G.scale, (G.xMax - x) * G.scale];
}

function drawPoints(ctx, pts) {
  const img = ctx.createImageData(ctx.canvas.width, ctx.canvas.height);
  for (let i = 0; i + 3 < pts.length; i += 4) {
    const x = pts[i], y = pts[i + 1];
    if (x < G.xMin || x >= G.xMax || y < G.yMin || y >= G.yMax) continue;
    const [u, v] = toCanvas(x, y);
    const k = (Math.floor(v) * img.width + Math.floor(u)) * 4;
    const c = 90 + Math.min(165, pts[i + 3] * 165);
    img.data[k] = c; img.data[k + 1] = c; img.data[k + 2] = c; img.data[k + 3] = 255;
  }
  ctx.putImageData(img, 0, 0);
}

function drawDetection(ctx, d) {
  const b = d.box, c = Math.cos(b.yaw), s = Math.sin(b.yaw);
  const corners = [[1, 1], [1, -1], [-1, -1], [-1, 1]].map(([i, j]) =>
    toCanvas(b.x + i * b.l / 2 * c - j * b.w / 2 * s, b.y + i * b.l / 2 * s + j * b.w / 2 * c));
  ctx.strokeStyle = `rgba(255, 60, 60, ${0.35 + 0.65 * d.score})`;
  ctx.lineWidth = 2;
  ctx.beginPath();
  corners.forEach(([u, v], k) => (k ? ctx.lineTo(u, v) : ctx.moveTo(u, v)));
  ctx.closePath();
  ctx.stroke();
  const [fu, fv] = toCanvas(b.x + b.l / 2 * c, b.y + b.l / 2 * s);  // heading tick
  const [cu, cv] = toCanvas(b.x, b.y);
  ctx.beginPath(); ctx.moveTo(cu, cv); ctx.lineTo(fu, fv); ctx.stroke();
  const iv = d.intervals["0.95"];
  if (iv && iv.x[0] !== null && iv.y[0] !== null) {
    const [eu, ev] = toCanvas((iv.x[0] + iv.x[1]) / 2, (iv.y[0] + iv.y[1]) / 2);
    ctx.strokeStyle = "rgb(80, 200, 255)";
    ctx.lineWidth = 1.5;
    ctx.setLineDash([4, 3]);
    ctx.beginPath();
    ctx.ellipse(eu, ev, Math.max(1, (iv.y[1] - iv.y[0]) / 2 * G.scale),
      Math.max(1, (iv.x[1] - iv.x[0]) / 2 * G.scale), 0, 0, 2 * Math.PI);
    ctx.stroke();
    ctx.setLineDash([]);
  }
}

async function detect(file) {
  const status = document.getElementById("scan-status");
  const buf = await file.arrayBuffer();
  if (buf.byteLength % 16) { status.textContent = `${file.name}: not a KITTI .bin (size % 16 != 0)`; return; }
  const pts = new Float32Array(buf);
  const thr = document.getElementById("threshold").value || "0.3";
  status.textContent = `${file.name}: detecting ...`;
  const r = await fetch(`/v1/detect?format=kitti&score_threshold=${encodeURIComponent(thr)}`,
    { method: "POST", headers: { "Content-Type": "application/octet-stream" }, body: buf });
  const body = await r.json();
  if (!r.ok) { status.textContent = `${file.name}: ${body.error}: ${body.detail}`; return; }
  const frame = body.frames[0];
  const ctx = document.getElementById("bev").getContext("2d");
  ctx.clearRect(0, 0, ctx.canvas.width, ctx.canvas.height);
  drawPoints(ctx, pts);
  frame.detections.forEach(d => drawDetection(ctx, d));
  status.textContent = `${file.name}: ${frame.points} points, ${frame.detections.length} detections ` +
    `(calibration version ${body.calibration_version})`;
  status.dataset.detections = String(frame.detections.length);
}

function drawReliability(curves) {
  const cv = document.getElementById("reliability"), ctx = cv.getContext("2d");
  const W = cv.width, H = cv.height, m = 30;
  const px = v => m + v * (W - 2 * m), py = v => H - m - v * (H - 2 * m);
  ctx.clearRect(0, 0, W, H);
  ctx.strokeStyle = "#999"; ctx.lineWidth = 1;
  ctx.strokeRect(px(0), py(1), W - 2 * m, H - 2 * m);
  ctx.setLineDash([3, 3]); ctx.beginPath(); ctx.moveTo(px(0), py(0)); ctx.lineTo(px(1), py(1)); ctx.stroke();
  ctx.setLineDash([]);
  ctx.fillStyle = "#444"; ctx.font = "11px sans-serif";
  ctx.fillText("score", W / 2 - 12, H - 8); ctx.fillText("fraction correct", 2, 14);
  if (!curves) { ctx.fillText("no hold-out curves for this version", px(0.1), py(0.5)); return; }
  [["before", "#aaa"], ["after", "#1565c0"]].forEach(([key, colour]) => {
    const s = curves[key] && curves[key].score;
    if (!s) return;
    ctx.strokeStyle = colour; ctx.fillStyle = colour; ctx.lineWidth = 2;
    ctx.beginPath();
    let first = true;
    s.mean_score.forEach((x, i) => {
      const y = s.fraction_correct[i];
      if (x === null || y === null || !s.count[i]) return;
      first ? ctx.moveTo(px(x), py(y)) : ctx.lineTo(px(x), py(y));
      first = false;
    });
    ctx.stroke();
    s.mean_score.forEach((x, i) => {
      const y = s.fraction_correct[i];
      if (x !== null && y !== null && s.count[i]) { ctx.beginPath(); ctx.arc(px(x), py(y), 3, 0, 2 * Math.PI); ctx.fill(); }
    });
  });
}

function fmt(v) { return v === null || v === undefined ? "n/a" : Number(v).toFixed(4); }

async function loadCalibration() {
  const cal = await (await fetch("/v1/calibration")).json();
  const ev = cal.evaluation || {};
  document.getElementById("cal-status").textContent =
    `version ${cal.version} (${cal.source}, ${cal.method})` + (ev.decision ? `, decision: ${ev.decision}` : "");
  document.getElementById("cal-status").dataset.version = String(cal.version);
  drawReliability(ev.curves);
  const tbody = document.querySelector("#ece tbody");
  tbody.innerHTML = "";
  const before = ev.ece_before || {}, after = ev.ece_after || {}, per = ev.per_variable || {};
  const names = Object.keys(after).length ? Object.keys(after) : Object.keys(per);
  names.forEach(n => {
    const tr = document.createElement("tr");
    const b = before[n], a = after[n];
    const cls = b !== undefined && a !== undefined && b !== null && a !== null ? (a < b ? "better" : a > b ? "worse" : "") : "";
    tr.innerHTML = `<td>${n}</td><td>${fmt(b)}</td><td class="${cls}">${fmt(a)}</td><td>${per[n] ? per[n].taken : ""}</td>`;
    tbody.appendChild(tr);
  });
  if (!names.length) tbody.innerHTML = '<tr><td colspan="4">no hold-out evaluation (the bundle\'s calibrators)</td></tr>';
  document.getElementById("lineage").textContent =
    `lineage: ${[cal.version, ...cal.lineage].join(" \u2190 ")}`;
  const vs = await (await fetch("/v1/calibration/versions")).json();
  const ul = document.getElementById("versions");
  ul.innerHTML = "";
  vs.versions.forEach(v => {
    const li = document.createElement("li");
    li.textContent = `version ${v.version}` + (v.active ? " (active)" : "") + (v.valid ? "" : ` invalid: ${v.problem}`);
    if (v.active) li.className = "active";
    if (!v.active && v.valid) {
      const btn = document.createElement("button");
      btn.textContent = v.version < vs.active ? "roll back" : "activate";
      btn.id = `activate-${v.version}`;
      btn.onclick = () => activate(v.version);
      li.appendChild(btn);
    }
    ul.appendChild(li);
  });
}

async function activate(version) {
  const token = document.getElementById("token").value;
  const out = document.getElementById("admin-status");
  const r = await fetch(`/v1/calibration/activate/${version}`,
    { method: "POST", headers: token ? { Authorization: `Bearer ${token}` } : {} });
  const body = await r.json();
  out.textContent = r.ok ? "" : `${body.error}: ${body.detail}`;
  await loadCalibration();
}

document.getElementById("scan").addEventListener("change", e => { if (e.target.files[0]) detect(e.target.files[0]); });
loadCalibration();
