// HTP operator console page: live FPV over a WebSocket, click to guide, status, mini-map.
// Protocol: services/operator/console/protocol.py.  State is exposed as window.htpConsole
// for the browser tests and for debugging from the devtools console.
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  const fpv = $("fpv");
  const ctx = fpv.getContext("2d");
  const mapCanvas = $("map");
  const mapCtx = mapCanvas.getContext("2d");

  const COLORS = {
    guidance: "#ff3ea5", // the paper's pink
    path: "#ffd166", // replanned trajectory (yellow, as in the paper's figures)
    reference: "#ef476f", // reference trajectory (red)
    gate: "#4cc9f0",
    gateNext: "#7CFFCB",
    gatePassed: "#3a4f5c",
    obstacle: "#f4a261",
    vehicle: "#ffffff",
    grid: "#222833",
    field: "#141a21",
  };
  const RETRY_MIN_MS = 250;
  const RETRY_MAX_MS = 5000;

  const state = {
    connected: false,
    connects: 0,
    retryMs: RETRY_MIN_MS,
    ws: null,
    bitmap: null, // the decoded frame on screen
    frameMeta: null,
    pending: null, // newest frame waiting for the decoder (older ones are dropped)
    decoding: false,
    framesReceived: 0,
    framesDecoded: 0,
    framesDropped: 0,
    framesShown: 0,
    shownSeq: null, // seq of the frame on screen: what a click refers to
    shownTimes: [],
    frameAges: [], // ms from publish to screen, newest last
    lastAgeMs: null,
    hudAt: 0,
    fps: 0,
    status: null,
    overlay: null,
    map: null,
    mouse: null, // {u, v} over the image, or null
    lastClick: null, // {u, v, frame_seq, at}
    clicksSent: 0,
    clicksAcked: 0,
    serverErrors: [],
    showOverlay: true,
    showMap: true,
    lastCommand: null,
    dirty: true,
  };
  window.htpConsole = state;

  const token = new URLSearchParams(location.search).get("token");

  // ------------------------------------------------------------------ connection
  function wsUrl() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    const query = token ? `?token=${encodeURIComponent(token)}` : "";
    return `${proto}//${location.host}/ws${query}`;
  }

  function setConn(kind, text) {
    const el = $("conn");
    el.className = `pill pill-${kind}`;
    el.textContent = text;
  }

  function connect() {
    setConn("wait", "connecting…");
    let ws;
    try {
      ws = new WebSocket(wsUrl());
    } catch (err) {
      scheduleReconnect();
      return;
    }
    ws.binaryType = "arraybuffer";
    state.ws = ws;
    ws.onopen = () => {
      state.connected = true;
      state.connects += 1;
      state.retryMs = RETRY_MIN_MS;
      state.decoding = false;
      state.pending = null;
      setConn("live", "live");
    };
    ws.onmessage = (ev) => {
      if (typeof ev.data === "string") onText(ev.data);
      else onFrame(ev.data);
    };
    ws.onclose = () => {
      if (state.ws !== ws) return;
      state.ws = null;
      state.connected = false;
      scheduleReconnect();
    };
    ws.onerror = () => {}; // onclose follows and reconnects
  }

  function scheduleReconnect() {
    // Exponential backoff with jitter, so many pages do not hammer a restarting server.
    const delay = state.retryMs * (0.75 + 0.5 * Math.random());
    state.retryMs = Math.min(state.retryMs * 2, RETRY_MAX_MS);
    setConn("down", `offline · retry in ${(delay / 1000).toFixed(1)} s`);
    $("fpv-banner").textContent = "connection lost, reconnecting…";
    $("fpv-banner").hidden = false;
    setTimeout(connect, delay);
  }

  function send(obj) {
    const ws = state.ws;
    if (!ws || ws.readyState !== WebSocket.OPEN) return false;
    ws.send(JSON.stringify(obj));
    return true;
  }

  // ------------------------------------------------------------------ frames
  const textDecoder = new TextDecoder();

  function onFrame(buf) {
    if (buf.byteLength < 4) return;
    const headerLen = new DataView(buf).getUint32(0);
    let meta;
    try {
      meta = JSON.parse(textDecoder.decode(new Uint8Array(buf, 4, headerLen)));
    } catch (err) {
      return;
    }
    state.framesReceived += 1;
    const type = meta.format === "png" ? "image/png" : "image/jpeg";
    const frame = { meta, blob: new Blob([new Uint8Array(buf, 4 + headerLen)], { type }) };
    if (state.decoding) {
      if (state.pending) {
        state.framesDropped += 1;
        send({ type: "frame_ack", seq: state.pending.meta.seq });
      }
      state.pending = frame; // newest only
    } else {
      decode(frame);
    }
  }

  function decode(frame) {
    state.decoding = true;
    createImageBitmap(frame.blob)
      .then((bitmap) => {
        if (state.bitmap) state.bitmap.close();
        state.bitmap = bitmap;
        state.frameMeta = frame.meta;
        state.framesDecoded += 1;
        state.dirty = true;
      })
      .catch(() => {
        state.framesDropped += 1;
      })
      .finally(() => {
        send({ type: "frame_ack", seq: frame.meta.seq });
        state.decoding = false;
        if (state.pending) {
          const next = state.pending;
          state.pending = null;
          decode(next);
        }
      });
  }

  // ------------------------------------------------------------------ messages
  function onText(text) {
    let msg;
    try {
      msg = JSON.parse(text);
    } catch (err) {
      return;
    }
    switch (msg.type) {
      case "status":
        state.status = msg;
        renderStatus();
        if (state.map) renderMap(); // gate colours follow the progress
        state.dirty = true;
        break;
      case "overlay":
        state.overlay = msg;
        state.dirty = true;
        break;
      case "map":
        state.map = msg;
        renderMap();
        break;
      case "click_ack":
        state.clicksAcked += 1;
        break;
      case "error":
        state.serverErrors.push(msg);
        if (state.serverErrors.length > 20) state.serverErrors.shift();
        $("ft-errors").textContent = `server rejected: ${msg.reason}`;
        break;
      default:
        break;
    }
  }

  // ------------------------------------------------------------------ status panel
  const fmt = (x, digits = 1) => (typeof x === "number" && isFinite(x) ? x.toFixed(digits) : "–");
  const isNum = (x) => typeof x === "number" && isFinite(x);

  function gateLabel(index, s) {
    if (!isNum(index)) return "–";
    const names = Array.isArray(s.gate_names) ? s.gate_names : null;
    return names && names[index] ? `${names[index]}` : `gate ${index + 1}`;
  }

  function renderStatus() {
    const s = state.status || {};
    $("st-speed").textContent = isNum(s.speed) ? `${fmt(s.speed, 2)} m/s` : "–";
    $("hud-speed").textContent = isNum(s.speed) ? `${fmt(s.speed, 1)} m/s` : "– m/s";
    const allPassed = isNum(s.gates_total) && isNum(s.gates_passed) && s.gates_passed >= s.gates_total;
    $("st-next-gate").textContent = s.next_gate === null && allPassed ? "all passed" : gateLabel(s.next_gate, s);
    $("st-gates").textContent = isNum(s.gates_passed)
      ? `${s.gates_passed}${isNum(s.gates_total) ? " / " + s.gates_total : ""}` : "–";
    const col = $("st-collisions");
    col.textContent = isNum(s.collisions) ? String(s.collisions) : "–";
    col.className = isNum(s.collisions) && s.collisions > 0 ? "bad" : "";
    const planner = $("st-planner");
    planner.textContent = typeof s.planner_status === "string" ? s.planner_status : "–";
    planner.className = s.planner_status === "ok" ? "good" : s.planner_status ? "warn" : "";
    $("st-replan").textContent = isNum(s.last_replan_ms) ? `${fmt(s.last_replan_ms, 1)} ms` : "–";
    $("st-latency").textContent = isNum(s.click_to_reply_ms) ? `${fmt(s.click_to_reply_ms, 1)} ms` : "–";
    $("st-mode").textContent = typeof s.mode === "string" ? s.mode : "–";
    $("st-t").textContent = isNum(s.t) ? `${fmt(s.t, 2)} s` : "–";
    $("hud-t").textContent = isNum(s.t) ? `t = ${fmt(s.t, 1)} s` : "t = –";
    const mission = typeof s.mission === "string" ? s.mission : null;
    const pill = $("mission-state");
    pill.textContent = `mission: ${mission || "–"}`;
    pill.className = `pill pill-${mission === "running" ? "live" : mission === "paused" ? "wait" : "idle"}`;
    $("btn-start").classList.toggle("dim", mission === "running");
    $("btn-pause").classList.toggle("dim", mission !== null && mission !== "running");
  }

  // ------------------------------------------------------------------ FPV drawing
  function drawPolyline(c, pts, w, h, color, width) {
    if (!Array.isArray(pts) || pts.length < 2) return;
    c.beginPath();
    let started = false;
    for (const p of pts) {
      if (!Array.isArray(p) || !isNum(p[0]) || !isNum(p[1])) {
        started = false;
        continue;
      }
      if (started) c.lineTo(p[0] * w, p[1] * h);
      else c.moveTo(p[0] * w, p[1] * h);
      started = true;
    }
    c.lineWidth = width;
    c.strokeStyle = color;
    c.lineJoin = "round";
    c.lineCap = "round";
    c.stroke();
  }

  function drawOverlay(w, h, scale) {
    const o = state.overlay;
    if (!o) return;
    ctx.save();
    ctx.shadowColor = "rgba(0,0,0,0.6)";
    ctx.shadowBlur = 4 * scale;
    drawPolyline(ctx, o.reference, w, h, COLORS.reference, 2 * scale);
    drawPolyline(ctx, o.path, w, h, COLORS.path, 3 * scale);
    const g = o.guidance;
    if (Array.isArray(g) && isNum(g[0]) && isNum(g[1])) {
      const x = g[0] * w;
      const y = g[1] * h;
      ctx.beginPath();
      ctx.arc(x, y, 7 * scale, 0, 2 * Math.PI);
      ctx.fillStyle = COLORS.guidance;
      ctx.fill();
      ctx.lineWidth = 2 * scale;
      ctx.strokeStyle = "#ffffff";
      ctx.stroke();
    }
    ctx.restore();
  }

  function drawCross(x, y, size, scale, color, alpha) {
    ctx.save();
    ctx.globalAlpha = alpha;
    ctx.strokeStyle = color;
    ctx.lineWidth = 3 * scale;
    ctx.shadowColor = "rgba(0,0,0,0.7)";
    ctx.shadowBlur = 3 * scale;
    const gap = size * 0.28;
    ctx.beginPath();
    ctx.moveTo(x - size, y); ctx.lineTo(x - gap, y);
    ctx.moveTo(x + gap, y); ctx.lineTo(x + size, y);
    ctx.moveTo(x, y - size); ctx.lineTo(x, y - gap);
    ctx.moveTo(x, y + gap); ctx.lineTo(x, y + size);
    ctx.stroke();
    ctx.beginPath();
    ctx.arc(x, y, 1.8 * scale, 0, 2 * Math.PI);
    ctx.fillStyle = color;
    ctx.fill();
    ctx.restore();
  }

  function render(now) {
    const click = state.lastClick;
    const clickFading = click && now - click.at < 1500;
    if (state.dirty || clickFading) {
      const t0 = performance.now();
      state.dirty = false;
      const bmp = state.bitmap;
      if (bmp && (fpv.width !== bmp.width || fpv.height !== bmp.height)) {
        fpv.width = bmp.width;
        fpv.height = bmp.height;
      }
      const w = fpv.width;
      const h = fpv.height;
      const scale = Math.max(1, w / 640);
      if (bmp) {
        ctx.drawImage(bmp, 0, 0);
      } else {
        ctx.fillStyle = "#0b0d11";
        ctx.fillRect(0, 0, w, h);
      }
      if (state.showOverlay) drawOverlay(w, h, scale);
      if (clickFading) {
        const a = 1 - (now - click.at) / 1500;
        ctx.save();
        ctx.globalAlpha = a;
        ctx.beginPath();
        ctx.arc(click.u * w, click.v * h, (10 + 18 * (1 - a)) * scale, 0, 2 * Math.PI);
        ctx.lineWidth = 2.5 * scale;
        ctx.strokeStyle = COLORS.guidance;
        ctx.stroke();
        ctx.restore();
      }
      if (state.mouse) drawCross(state.mouse.u * w, state.mouse.v * h, 24 * scale, scale, COLORS.guidance, 1);

      if (bmp && state.frameMeta && state.frameMeta.seq !== state.shownSeq) {
        state.shownSeq = state.frameMeta.seq;
        state.framesShown += 1;
        state.shownTimes.push(now);
        $("hud-seq").textContent = `frame ${state.shownSeq}`;
        $("fpv-banner").hidden = true;
        // publish-to-screen age; meaningful when server and browser clocks agree (same host)
        state.lastAgeMs = Date.now() - state.frameMeta.stamp_ns / 1e6;
        state.frameAges.push(state.lastAgeMs);
        if (state.frameAges.length > 1000) state.frameAges.shift();
      }
      const dt = performance.now() - t0;
      state.drawMs = state.drawMs === undefined ? dt : 0.9 * state.drawMs + 0.1 * dt; // smoothed cost of one draw
    }
    if (now - state.hudAt > 500) { // text updates cost layout; twice a second is plenty
      state.hudAt = now;
      while (state.shownTimes.length && now - state.shownTimes[0] > 2000) state.shownTimes.shift();
      const n = state.shownTimes.length;
      state.fps = n > 1 ? ((n - 1) * 1000) / (state.shownTimes[n - 1] - state.shownTimes[0]) : 0;
      $("hud-fps").textContent = `${state.fps.toFixed(1)} fps`;
      const age = state.lastAgeMs;
      $("ft-latency").textContent = `video age ${isNum(age) && age >= 0 && age < 1e5 ? age.toFixed(0) : "–"} ms`;
    }
    requestAnimationFrame(render);
  }

  // ------------------------------------------------------------------ input
  function eventUV(ev) {
    const r = fpv.getBoundingClientRect();
    if (r.width <= 0 || r.height <= 0) return null;
    const u = (ev.clientX - r.left) / r.width;
    const v = (ev.clientY - r.top) / r.height;
    return { u: Math.min(1, Math.max(0, u)), v: Math.min(1, Math.max(0, v)) };
  }

  fpv.addEventListener("mousemove", (ev) => {
    state.mouse = eventUV(ev);
    state.dirty = true;
  });
  fpv.addEventListener("mouseleave", () => {
    state.mouse = null;
    state.dirty = true;
  });
  fpv.addEventListener("click", (ev) => {
    if (ev.button !== 0) return;
    const uv = eventUV(ev);
    if (!uv) return;
    if (state.shownSeq === null) {
      $("last-click").textContent = "no video yet: nothing to click on";
      return;
    }
    const msg = { type: "click", u: uv.u, v: uv.v, frame_seq: state.shownSeq };
    if (send(msg)) {
      state.clicksSent += 1;
      state.lastClick = { ...uv, frame_seq: state.shownSeq, at: performance.now() };
      state.dirty = true;
      $("last-click").textContent =
        `last click (u, v) = (${uv.u.toFixed(3)}, ${uv.v.toFixed(3)}) on frame ${state.shownSeq}`;
      $("ft-clicks").textContent = `clicks ${state.clicksSent}`;
    } else {
      $("last-click").textContent = "offline: click not sent";
    }
  });

  function command(name) {
    if (send({ type: "command", name })) state.lastCommand = name;
  }
  $("btn-start").addEventListener("click", () => command("start"));
  $("btn-pause").addEventListener("click", () => command("pause"));

  document.addEventListener("keydown", (ev) => {
    if (ev.ctrlKey || ev.metaKey || ev.altKey) return;
    const key = ev.key.toLowerCase();
    if (key === " ") {
      ev.preventDefault();
      const mission = state.status && state.status.mission;
      const running = mission ? mission === "running" : state.lastCommand === "start";
      command(running ? "pause" : "start");
    } else if (key === "s") {
      command("start");
    } else if (key === "p") {
      command("pause");
    } else if (key === "g") {
      state.showOverlay = !state.showOverlay;
      state.dirty = true;
    } else if (key === "m") {
      state.showMap = !state.showMap;
      $("map-card").hidden = !state.showMap;
    }
  });

  // ------------------------------------------------------------------ mini-map
  function renderMap() {
    const m = state.map;
    const c = mapCtx;
    const W = mapCanvas.width;
    const H = mapCanvas.height;
    c.fillStyle = "#0b0d11";
    c.fillRect(0, 0, W, H);
    if (!m) return;
    const size = Array.isArray(m.world_size) && isNum(m.world_size[0]) && isNum(m.world_size[1])
      ? m.world_size : [55, 40];
    const pad = 8;
    const s = Math.min((W - 2 * pad) / size[0], (H - 2 * pad) / size[1]);
    const ox = (W - size[0] * s) / 2;
    const oy = (H + size[1] * s) / 2;
    const X = (x) => ox + x * s;
    const Y = (y) => oy - y * s; // north up

    c.fillStyle = COLORS.field;
    c.fillRect(X(0), Y(size[1]), size[0] * s, size[1] * s);
    c.strokeStyle = COLORS.grid;
    c.lineWidth = 1;
    c.beginPath();
    for (let x = 5; x < size[0]; x += 5) { c.moveTo(X(x), Y(0)); c.lineTo(X(x), Y(size[1])); }
    for (let y = 5; y < size[1]; y += 5) { c.moveTo(X(0), Y(y)); c.lineTo(X(size[0]), Y(y)); }
    c.stroke();
    c.strokeStyle = "#3a4350";
    c.strokeRect(X(0), Y(size[1]), size[0] * s, size[1] * s);

    // observed obstacles
    c.fillStyle = COLORS.obstacle;
    for (const o of Array.isArray(m.obstacles) ? m.obstacles : []) {
      if (Array.isArray(o) && isNum(o[0]) && isNum(o[1])) {
        c.fillRect(X(o[0]) - 1.5, Y(o[1]) - 1.5, 3, 3);
      } else if (o && Array.isArray(o.center)) {
        const [cx, cy] = o.center;
        if (isNum(o.radius)) {
          c.beginPath();
          c.arc(X(cx), Y(cy), Math.max(2, o.radius * s), 0, 2 * Math.PI);
          c.fill();
        } else if (Array.isArray(o.size)) {
          c.save();
          c.translate(X(cx), Y(cy));
          c.rotate(-(isNum(o.yaw) ? o.yaw : 0));
          c.fillRect((-o.size[0] * s) / 2, (-o.size[1] * s) / 2, Math.max(2, o.size[0] * s), Math.max(2, o.size[1] * s));
          c.restore();
        }
      }
    }

    const line = (pts, color, width, dash) => {
      if (!Array.isArray(pts) || pts.length < 2) return;
      c.save();
      c.setLineDash(dash || []);
      c.beginPath();
      pts.forEach((p, i) => (i ? c.lineTo(X(p[0]), Y(p[1])) : c.moveTo(X(p[0]), Y(p[1]))));
      c.strokeStyle = color;
      c.lineWidth = width;
      c.stroke();
      c.restore();
    };
    line(m.reference, COLORS.reference, 1.5, [5, 3]);
    line(m.trajectory, COLORS.path, 2);

    // gates: a bar across the flight direction, numbered in passing order
    const st = state.status || {};
    const passed = isNum(st.gates_passed) ? st.gates_passed : -1;
    const next = isNum(st.next_gate) ? st.next_gate : null;
    (Array.isArray(m.gates) ? m.gates : []).forEach((g, i) => {
      if (!Array.isArray(g) || !isNum(g[0]) || !isNum(g[1])) return;
      const yaw = isNum(g[2]) ? g[2] : 0;
      const half = (isNum(g[3]) ? g[3] : 2.0) / 2;
      const dx = -Math.sin(yaw) * half;
      const dy = Math.cos(yaw) * half;
      const total = isNum(st.gates_total) ? st.gates_total : -1;
      const done = next !== null ? i < next : passed >= 0 && passed >= total && total > 0;
      const color = i === next ? COLORS.gateNext : done ? COLORS.gatePassed : COLORS.gate;
      c.beginPath();
      c.moveTo(X(g[0] - dx), Y(g[1] - dy));
      c.lineTo(X(g[0] + dx), Y(g[1] + dy));
      c.strokeStyle = color;
      c.lineWidth = i === next ? 4 : 3;
      c.stroke();
      c.fillStyle = color;
      c.font = "bold 10px system-ui, sans-serif";
      c.fillText(String(i + 1), X(g[0] + dx) + 3, Y(g[1] + dy) - 3);
    });

    if (Array.isArray(m.guidance) && isNum(m.guidance[0])) {
      c.beginPath();
      c.arc(X(m.guidance[0]), Y(m.guidance[1]), 4, 0, 2 * Math.PI);
      c.fillStyle = COLORS.guidance;
      c.fill();
    }

    const v = m.vehicle;
    if (Array.isArray(v) && isNum(v[0]) && isNum(v[1])) {
      const yaw = isNum(v[2]) ? v[2] : 0;
      c.save();
      c.translate(X(v[0]), Y(v[1]));
      c.rotate(-yaw);
      c.beginPath();
      c.moveTo(9, 0);
      c.lineTo(-6, 5.5);
      c.lineTo(-3, 0);
      c.lineTo(-6, -5.5);
      c.closePath();
      c.fillStyle = COLORS.vehicle;
      c.strokeStyle = "#000";
      c.lineWidth = 1;
      c.fill();
      c.stroke();
      c.restore();
    }
  }

  renderStatus();
  renderMap();
  connect();
  requestAnimationFrame(render);
})();
