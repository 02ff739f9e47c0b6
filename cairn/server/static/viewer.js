// Cairn's live viewer: plain JavaScript, no build step, nothing loaded from outside this service.
//
// The session's estimate arrives as Server-Sent Events (GET /v1/sessions/{id}/events), read with
// fetch() so the API key travels in the Authorization header (EventSource cannot send one). Each
// event carries the counters, keyframe poses and accepted loops, drawn at once; the occupancy map,
// line landmarks and spots are fetched only after an event says the estimate moved, at most every
// PRODUCTS_MIN_MS. The key is asked for once, kept in sessionStorage (this tab only), never put in a URL.
"use strict";
(() => {
  const KEY_STORE = "cairn.apiKey";
  const PRODUCTS_MIN_MS = 1500;
  const PICK_RADIUS_PX = 12;
  const $ = (id) => document.getElementById(id);
  const canvas = $("map");
  const ctx = canvas.getContext("2d");
  const css = getComputedStyle(document.documentElement);
  const colour = (name) => css.getPropertyValue(name).trim();

  // Everything drawn, exposed for scripting: view (cx, cy in map-frame metres at the canvas
  // centre, scale in canvas pixels per metre), the last snapshot event and the fetched products.
  const state = {
    sessionId: null, snapshot: null, grid: null, lines: [], spots: [], selected: null, ended: false,
    layers: { grid: true, trajectory: true, loops: true, lines: true, spots: true },
    view: { cx: 0, cy: 0, scale: 40, fitted: false },
    stream: null, productsVersion: -1, productsBusy: false, productsTimer: null, productsAt: 0,
  };
  window.cairnViewer = state;

  class Unauthorized extends Error {}

  // -- requests ---------------------------------------------------------------
  function authHeaders() {
    const key = sessionStorage.getItem(KEY_STORE);
    return key ? { Authorization: `Bearer ${key}` } : {};
  }

  async function api(path, options = {}) {
    const reply = await fetch(path, { ...options, headers: { ...authHeaders(), ...(options.headers || {}) } });
    if (reply.status === 401) {
      askKey();
      throw new Unauthorized(`${path}: this service needs an API key`);
    }
    if (!reply.ok) {
      let detail = reply.statusText;
      try { const problem = await reply.json(); detail = problem.detail || problem.title || detail; } catch (e) { /* not JSON */ }
      throw new Error(`${path}: ${reply.status} ${detail}`);
    }
    return reply;
  }

  function askKey() {
    const dialog = $("key-dialog");
    if (!dialog.open) { $("key-input").value = ""; dialog.showModal(); }
  }

  $("key-form").addEventListener("submit", (event) => {
    if (!event.submitter || event.submitter.value !== "save") return;
    const key = $("key-input").value.trim();
    if (key) sessionStorage.setItem(KEY_STORE, key); else sessionStorage.removeItem(KEY_STORE);
    state.sessionId = null;
    loadSessions();
  });
  $("key-button").addEventListener("click", askKey);

  function say(html) { $("counts").innerHTML = html; }
  function escapeHtml(text) { return String(text).replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" })[c]); }

  // -- sessions ---------------------------------------------------------------
  async function loadSessions() {
    let sessions;
    try {
      sessions = (await (await api("/v1/sessions")).json()).sessions;
    } catch (error) {
      say(`<p class="muted">${escapeHtml(error.message)}</p>`);
      return;
    }
    const select = $("session");
    select.innerHTML = "";
    for (const s of sessions) {
      const option = document.createElement("option");
      option.value = s.id;
      option.textContent = `${s.name} (${s.id})`;
      select.append(option);
    }
    const wanted = new URLSearchParams(location.hash.slice(1)).get("session");
    const pick = sessions.find((s) => s.id === wanted) || sessions.find((s) => s.id === state.sessionId)
      || sessions[sessions.length - 1];
    if (!pick) { say('<p class="muted">no sessions yet: start one with <code>cairn replay</code></p>'); return; }
    select.value = pick.id;
    if (pick.id !== state.sessionId) openSession(pick.id);
  }

  function openSession(id) {
    if (state.stream) state.stream.abort();
    clearTimeout(state.productsTimer);
    Object.assign(state, { sessionId: id, snapshot: null, grid: null, lines: [], spots: [], selected: null,
      ended: false, productsVersion: -1, productsTimer: null, productsBusy: false });
    state.view.fitted = false;
    history.replaceState(null, "", `#session=${encodeURIComponent(id)}`);
    showPose();
    draw();
    follow(id);
  }

  $("session").addEventListener("change", (event) => openSession(event.target.value));
  $("refresh").addEventListener("click", loadSessions);
  $("fit").addEventListener("click", () => { fit(); draw(); });

  // -- the event stream --------------------------------------------------------
  function live(on, why = "") {
    const badge = $("live");
    badge.className = `live ${on ? "on" : "off"}`;
    badge.textContent = on ? "\u25cf live" : "\u25cf offline";
    badge.title = why || (on ? "receiving the session's events" : "not connected");
  }

  function parseEvent(block) {
    let name = "message";
    const data = [];
    for (const line of block.split("\n")) {
      if (!line || line.startsWith(":")) continue;
      const colon = line.indexOf(":");
      const field = colon < 0 ? line : line.slice(0, colon);
      let value = colon < 0 ? "" : line.slice(colon + 1);
      if (value.startsWith(" ")) value = value.slice(1);
      if (field === "event") name = value; else if (field === "data") data.push(value);
    }
    return data.length ? { name, data: JSON.parse(data.join("\n")) } : null;
  }

  async function follow(id) {
    const control = new AbortController();
    state.stream = control;
    let delayMs = 1000;
    while (!control.signal.aborted && !state.ended) {
      try {
        const reply = await api(`/v1/sessions/${encodeURIComponent(id)}/events`,
          { signal: control.signal, headers: { Accept: "text/event-stream" } });
        live(true);
        delayMs = 1000;
        const reader = reply.body.getReader();
        const decoder = new TextDecoder();
        let buffer = "";
        for (;;) {
          const { value, done } = await reader.read();
          if (done) break;
          buffer += decoder.decode(value, { stream: true }).replace(/\r\n?/g, "\n");
          let end;
          while ((end = buffer.indexOf("\n\n")) >= 0) {
            const event = parseEvent(buffer.slice(0, end));
            buffer = buffer.slice(end + 2);
            if (event && id === state.sessionId) onEvent(event);
          }
        }
      } catch (error) {
        if (control.signal.aborted) return;
        live(false, error.message);
        if (error instanceof Unauthorized) return;
      }
      live(false);
      await new Promise((resolve) => setTimeout(resolve, delayMs));
      delayMs = Math.min(2 * delayMs, 10000);
    }
  }

  function onEvent(event) {
    if (event.name === "end") {
      state.ended = true;
      say(`<p class="muted">${escapeHtml(event.data.reason)}</p>`);
      live(false, event.data.reason);
      return;
    }
    if (event.name !== "snapshot") return;
    state.snapshot = event.data;
    showCounts();
    if (!state.view.fitted && event.data.keyframes) fit();
    draw();
    scheduleProducts();
  }

  // -- products: map image, line landmarks, spots --------------------------------
  function scheduleProducts() {
    if (state.productsBusy || state.productsTimer) return;
    const waitMs = Math.max(0, state.productsAt + PRODUCTS_MIN_MS - Date.now());
    state.productsTimer = setTimeout(fetchProducts, waitMs);
  }

  async function fetchProducts() {
    state.productsTimer = null;
    const id = state.sessionId, snapshot = state.snapshot;
    if (!snapshot || snapshot.version === state.productsVersion) return;
    state.productsBusy = true;
    state.productsAt = Date.now();
    const base = `/v1/sessions/${encodeURIComponent(id)}`;
    try {
      const [png, lines, spots] = await Promise.all([api(`${base}/map.png`), api(`${base}/lines`), api(`${base}/spots`)]);
      const bitmap = await createImageBitmap(await png.blob());
      const features = (await lines.json()).features || [];
      const spotList = (await spots.json()).spots || [];
      if (id !== state.sessionId) return;
      state.grid = { bitmap, x0: Number(png.headers.get("X-Map-Origin-X")), y0: Number(png.headers.get("X-Map-Origin-Y")),
        resolution: Number(png.headers.get("X-Map-Resolution")), version: snapshot.version };
      state.lines = features.map((f) => f.geometry.coordinates);
      state.spots = spotList;
      state.productsVersion = snapshot.version;
      if (!state.view.fitted) fit();
      draw();
    } catch (error) {
      live(!(error instanceof Unauthorized), error.message);
    } finally {
      state.productsBusy = false;
      if (state.snapshot && state.snapshot.version !== state.productsVersion && id === state.sessionId) scheduleProducts();
    }
  }

  // -- drawing ----------------------------------------------------------------
  function toScreen(x, y) {
    const v = state.view;
    return [canvas.width / 2 + (x - v.cx) * v.scale, canvas.height / 2 - (y - v.cy) * v.scale];
  }

  function toWorld(px, py) {
    const v = state.view;
    return [v.cx + (px - canvas.width / 2) / v.scale, v.cy - (py - canvas.height / 2) / v.scale];
  }

  function bounds() {
    const g = state.grid;
    if (g) return [g.x0, g.y0, g.x0 + g.bitmap.width * g.resolution, g.y0 + g.bitmap.height * g.resolution];
    const poses = state.snapshot ? state.snapshot.keyframe_poses : [];
    if (!poses.length) return null;
    const xs = poses.map((p) => p[0]), ys = poses.map((p) => p[1]);
    return [Math.min(...xs) - 2, Math.min(...ys) - 2, Math.max(...xs) + 2, Math.max(...ys) + 2];
  }

  function fit() {
    const b = bounds();
    if (!b || !canvas.width) return;
    const v = state.view;
    v.cx = (b[0] + b[2]) / 2;
    v.cy = (b[1] + b[3]) / 2;
    v.scale = 0.95 * Math.min(canvas.width / Math.max(b[2] - b[0], 1e-3), canvas.height / Math.max(b[3] - b[1], 1e-3));
    v.fitted = Boolean(state.grid);
  }

  function resize() {
    const rect = canvas.getBoundingClientRect();
    const ratio = window.devicePixelRatio || 1;
    canvas.width = Math.max(1, Math.round(rect.width * ratio));
    canvas.height = Math.max(1, Math.round(rect.height * ratio));
    if (!state.view.fitted) fit();
    draw();
  }

  function polyline(points, style, width) {
    if (points.length < 2) return;
    ctx.strokeStyle = style;
    ctx.lineWidth = width;
    ctx.beginPath();
    points.forEach(([x, y], i) => { const [sx, sy] = toScreen(x, y); if (i) ctx.lineTo(sx, sy); else ctx.moveTo(sx, sy); });
    ctx.stroke();
  }

  function draw() {
    const ratio = window.devicePixelRatio || 1;
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.fillStyle = "#cdcdcd";                    // the map's own "unknown" grey (205)
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    const layers = state.layers, scale = state.view.scale;
    const g = state.grid;
    if (layers.grid && g) {
      const [sx, sy] = toScreen(g.x0, g.y0 + g.bitmap.height * g.resolution);   // the image's top-left corner
      ctx.imageSmoothingEnabled = false;
      ctx.drawImage(g.bitmap, sx, sy, g.bitmap.width * g.resolution * scale, g.bitmap.height * g.resolution * scale);
    }
    const snapshot = state.snapshot;
    const poses = snapshot ? snapshot.keyframe_poses : [];
    if (layers.lines) for (const segment of state.lines) polyline(segment, colour("--line"), 2.5 * ratio);
    if (layers.loops && snapshot) {
      for (const [i, j] of snapshot.loop_edges) if (poses[i] && poses[j]) polyline([poses[i], poses[j]], colour("--loop"), 1.5 * ratio);
    }
    if (layers.trajectory && poses.length) {
      polyline(poses, colour("--traj"), 2 * ratio);
      const [x, y, theta] = poses[poses.length - 1];
      const [sx, sy] = toScreen(x, y);
      const r = 9 * ratio;
      ctx.fillStyle = colour("--traj");
      ctx.beginPath();
      ctx.moveTo(sx + r * Math.cos(theta), sy - r * Math.sin(theta));
      ctx.lineTo(sx + r * Math.cos(theta + 2.5), sy - r * Math.sin(theta + 2.5));
      ctx.lineTo(sx + r * Math.cos(theta - 2.5), sy - r * Math.sin(theta - 2.5));
      ctx.fill();
    }
    if (layers.spots) {
      ctx.fillStyle = colour("--spot");
      for (const spot of state.spots) {
        const [sx, sy] = toScreen(spot.point[0], spot.point[1]);
        ctx.beginPath();
        ctx.arc(sx, sy, 3 * ratio, 0, 2 * Math.PI);
        ctx.fill();
      }
    }
    drawSelection(ratio);
    canvas.dataset.snapshotVersion = snapshot ? snapshot.version : "";
    canvas.dataset.gridVersion = g ? g.version : "";
  }

  function drawSelection(ratio) {
    const sel = state.selected;
    if (!sel) return;
    const [sx, sy] = toScreen(sel.pose[0], sel.pose[1]);
    ctx.strokeStyle = "#000";
    ctx.lineWidth = 2 * ratio;
    const c = sel.covariance;
    if (c) {   // the 3-sigma ellipse of the position: eigen-decomposition of the 2x2 xy block
      const a = c[0], b = c[1], d = c[4];
      const mid = (a + d) / 2, half = Math.sqrt(((a - d) / 2) ** 2 + b * b);
      const angle = 0.5 * Math.atan2(2 * b, a - d);
      const scale = state.view.scale;
      ctx.beginPath();
      ctx.ellipse(sx, sy, Math.max(3 * Math.sqrt(Math.max(mid + half, 0)) * scale, 1),
        Math.max(3 * Math.sqrt(Math.max(mid - half, 0)) * scale, 1), -angle, 0, 2 * Math.PI);
      ctx.stroke();
    }
    ctx.beginPath();
    ctx.arc(sx, sy, 6 * ratio, 0, 2 * Math.PI);
    ctx.stroke();
  }

  // -- panels -----------------------------------------------------------------
  function showCounts() {
    const s = state.snapshot, loops = s.loops;
    const row = (name, value, note = "") => `<tr><td>${name}</td><td class="n">${value}</td><td class="muted">${note}</td></tr>`;
    say(`<table>${row("state", escapeHtml(s.state))}${row("scans processed", s.scans_processed)}`
      + `${row("keyframes", s.keyframes)}${row("loops accepted", loops.accepted, "drawn green")}`
      + `${row("loops rejected", loops.rejected, "not drawn")}`
      + `${row("loops retracted", loops.retracted)}${row("loops pending", loops.pending)}`
      + `${row("line landmarks", s.lines)}${row("spots", s.spots)}`
      + `${row("snapshot", s.version, s.settled ? "settled" : "")}</table>`);
  }

  function showPose(html) {
    $("pose").innerHTML = `<h2>Pose</h2>${html || '<p class="muted">click a pose on the trajectory</p>'}`;
  }

  function poseTable(sel) {
    const [x, y, theta] = sel.pose;
    let cov = '<p class="muted">covariance: computed once the session settles</p>';
    if (sel.covariance) {
      const c = sel.covariance, f = (v) => v.toExponential(2).padStart(10);
      cov = `<p>covariance (x m, y m, &theta; rad)</p><pre>${[0, 3, 6].map((i) => `${f(c[i])} ${f(c[i + 1])} ${f(c[i + 2])}`).join("\n")}</pre>`
        + `<p class="muted">&sigma; x ${Math.sqrt(c[0]).toFixed(3)} m, y ${Math.sqrt(c[4]).toFixed(3)} m, &theta; ${Math.sqrt(c[8]).toFixed(4)} rad</p>`;
    } else if (sel.loading) {
      cov = '<p class="muted">covariance: loading</p>';
    }
    return `<table><tr><td>keyframe</td><td class="n">${sel.keyframe}</td></tr>`
      + `<tr><td>stamp</td><td class="n" id="pose-stamp">${sel.stamp.toFixed(3)} s</td></tr>`
      + `<tr><td>x</td><td class="n">${x.toFixed(3)} m</td></tr><tr><td>y</td><td class="n">${y.toFixed(3)} m</td></tr>`
      + `<tr><td>&theta;</td><td class="n">${theta.toFixed(4)} rad</td></tr></table>${cov}`;
  }

  async function pick(px, py) {
    const snapshot = state.snapshot;
    if (!snapshot || !snapshot.keyframe_poses.length) return;
    let best = -1, bestD = (PICK_RADIUS_PX * (window.devicePixelRatio || 1)) ** 2;
    snapshot.keyframe_poses.forEach(([x, y], k) => {
      const [sx, sy] = toScreen(x, y);
      const d = (sx - px) ** 2 + (sy - py) ** 2;
      if (d < bestD) { best = k; bestD = d; }
    });
    if (best < 0) { state.selected = null; showPose(); draw(); return; }
    const sel = { keyframe: best, stamp: snapshot.keyframe_stamps[best], pose: snapshot.keyframe_poses[best],
      covariance: null, loading: true };
    state.selected = sel;
    showPose(poseTable(sel));
    draw();
    try {
      const reply = await api(`/v1/sessions/${encodeURIComponent(state.sessionId)}/trajectory?covariance=true`);
      const poses = (await reply.json()).poses;
      let match = null;
      for (const p of poses) if (!match || Math.abs(p.stamp - sel.stamp) < Math.abs(match.stamp - sel.stamp)) match = p;
      if (state.selected !== sel) return;
      if (match) { sel.pose = [match.x, match.y, match.theta]; sel.stamp = match.stamp; sel.covariance = match.covariance; }
    } catch (error) {
      sel.error = error.message;
    }
    sel.loading = false;
    showPose(poseTable(sel));
    draw();
  }

  // -- pan, zoom, click --------------------------------------------------------
  let drag = null;
  const canvasPoint = (event) => {
    const rect = canvas.getBoundingClientRect();
    return [(event.clientX - rect.left) * canvas.width / rect.width, (event.clientY - rect.top) * canvas.height / rect.height];
  };
  canvas.addEventListener("pointerdown", (event) => {
    const [px, py] = canvasPoint(event);
    drag = { px, py, cx: state.view.cx, cy: state.view.cy, moved: false };
    canvas.setPointerCapture(event.pointerId);
  });
  canvas.addEventListener("pointermove", (event) => {
    if (!drag) return;
    const [px, py] = canvasPoint(event);
    if (Math.hypot(px - drag.px, py - drag.py) > 4) drag.moved = true;
    if (!drag.moved) return;
    canvas.classList.add("dragging");
    state.view.cx = drag.cx - (px - drag.px) / state.view.scale;
    state.view.cy = drag.cy + (py - drag.py) / state.view.scale;
    state.view.fitted = true;
    draw();
  });
  canvas.addEventListener("pointerup", (event) => {
    canvas.classList.remove("dragging");
    const wasClick = drag && !drag.moved;
    drag = null;
    if (wasClick) pick(...canvasPoint(event));
  });
  canvas.addEventListener("wheel", (event) => {
    event.preventDefault();
    const [px, py] = canvasPoint(event);
    const [wx, wy] = toWorld(px, py);
    const v = state.view;
    v.scale = Math.min(Math.max(v.scale * Math.exp(-event.deltaY * 0.0015), 0.05), 5000);
    v.cx = wx - (px - canvas.width / 2) / v.scale;       // keep the point under the cursor where it is
    v.cy = wy + (py - canvas.height / 2) / v.scale;
    v.fitted = true;
    draw();
  }, { passive: false });

  for (const box of document.querySelectorAll("input[data-layer]")) {
    box.addEventListener("change", () => { state.layers[box.dataset.layer] = box.checked; draw(); });
  }
  window.addEventListener("resize", resize);
  window.addEventListener("hashchange", loadSessions);
  resize();
  loadSessions();
})();
