// modiff demo: steer the loaded model's character live over the /v1/stream WebSocket.
//
// Every 1/fps seconds the page sends the command of the moment (keyboard, gamepad or the buttons)
// as one command segment, {"controls": [{"command": ..., "frames": 1}]}; the server turns it into a
// ramped control (model.runtime.commands) and answers with one frame. Drawn on a 2D canvas with a
// perspective camera that follows the root. Query: ?seed=N&session=ID&sampler=ddim:10&lookahead=K;
// an API key goes in the fragment (#key=...), which never leaves the browser except to this server.
// State for tests and tools: window.modiffDemo (heading in radians, per-frame log with the command
// each frame's control carried, key presses with the first frame sent after them, figure box, the
// take: the last LOG_KEEP frames as received). "download BVH" posts the take to POST /bvh.
"use strict";

(() => {
  const MAX_IN_FLIGHT = 8; // frames asked for and not yet received; beyond, the page waits (no backlog)
  const LOG_KEEP = 4000; // frames kept in modiffDemo.log, the take and the traced path (200 s at 20 fps)
  const COLORS = { bg: "#10151c", grid: "#1e2833", gridMajor: "#2b3a4c", path: "#4f7f78", shadow: "#18202a",
                   left: "#f5b945", right: "#7fb8ff", center: "#f0f0f0" };

  const query = new URLSearchParams(location.search);
  const fragment = new URLSearchParams(location.hash.slice(1));
  const apiKey = fragment.get("key");
  const canvas = document.getElementById("view");
  const ctx = canvas.getContext("2d");
  const $ = (id) => document.getElementById(id);

  const state = {
    status: "connecting", model: null, sampler: null, fps: 0, latency: { p50: null, p95: null },
    frames: 0, heading: 0, root: [0, 0, 0], command: "stop", input: "keyboard", error: null,
    controlSign: null, log: [], keyLog: [], figureBox: null, dpr: 1, background: COLORS.bg,
    session: null, take: { frames: [], trajectory: [] }, download: null,
  };
  window.modiffDemo = state;

  let info = null; // GET /model
  let defaults = null; // the stream's command defaults (m/s, rad/s)
  let ws = null;
  let timer = null;
  let t0 = 0; // when frame 0's control was due
  let sent = 0; // control frames sent
  let received = 0; // frames received
  const sentAt = new Map(); // frame index -> performance.now() when its control was sent
  const commandAt = new Map(); // frame index -> the command its control carried ({command, input, ...})
  const arrivals = []; // arrival times of the last frames
  const latencies = []; // ms, the last 200 frames
  let current = null; // {pose, root}
  let path = []; // [x, z] per frame
  let camYaw = null;
  let lastDraw = 0;
  let dirty = true; // a frame arrived since the last drawing
  let latched = "stop"; // the command the buttons hold
  const keys = new Set();

  // ------------------------------------------------------------------ input

  const KEY = {
    forward: ["KeyW", "ArrowUp"], stop: ["KeyS", "ArrowDown"], left: ["KeyA", "ArrowLeft"],
    right: ["KeyD", "ArrowRight"], strafeLeft: ["KeyQ"], strafeRight: ["KeyE"], run: ["ShiftLeft", "ShiftRight"],
  };
  const held = (names) => names.some((k) => keys.has(k));
  const STEERING = new Set(Object.values(KEY).flat());

  window.addEventListener("keydown", (e) => {
    if (!STEERING.has(e.code)) return;
    if (!e.repeat) state.keyLog.push({ code: e.code, t: performance.now(), nextFrame: sent });
    keys.add(e.code);
    if (KEY.stop.includes(e.code)) setLatched("stop");
    e.preventDefault();
  });
  window.addEventListener("keyup", (e) => { keys.delete(e.code); });
  window.addEventListener("blur", () => keys.clear());

  function setLatched(command) {
    latched = command;
    for (const b of document.querySelectorAll("#buttons button")) {
      b.setAttribute("aria-pressed", String(b.dataset.command === command));
    }
  }
  for (const b of document.querySelectorAll("#buttons button")) {
    b.addEventListener("click", () => setLatched(b.dataset.command));
  }
  setLatched("stop");

  function gamepadCommand() {
    const pads = navigator.getGamepads ? Array.from(navigator.getGamepads()).filter((p) => p && p.connected) : [];
    if (!pads.length || !defaults) return null;
    const pad = pads[0];
    const dead = 0.2;
    const x = pad.axes[0] || 0;
    const fwd = -(pad.axes[1] || 0);
    const run = (pad.buttons[0] && pad.buttons[0].pressed) || (pad.buttons[7] && pad.buttons[7].value > 0.5);
    const gait = run ? defaults.run : defaults.walk;
    const speed = Math.max(fwd, 0) * gait;
    if (Math.abs(x) > dead) {
      // full stick: twice the typical turn rate, about the sharpest turns in the recorded data
      const turnRate = Math.min(Math.abs(x) * 2 * defaults.turn_rate, 4 * Math.PI);
      return { command: x < 0 ? "turn-left" : "turn-right", speed: round(speed), turn_rate: round(turnRate), input: "gamepad" };
    }
    if (fwd > dead) return { command: run ? "run" : "walk", speed: round(speed), input: "gamepad" };
    if (fwd < -dead) return { command: "backward", speed: round(-fwd * defaults.strafe), input: "gamepad" };
    return null;
  }

  // The command of the moment: held keys first, then the gamepad, then the button held.
  function currentCommand() {
    const run = held(KEY.run);
    const gait = defaults ? (run ? defaults.run : defaults.walk) : null;
    const left = held(KEY.left), right = held(KEY.right);
    if (held(KEY.stop)) return { command: "stop", input: "keyboard" };
    if (left !== right) {
      const c = { command: left ? "turn-left" : "turn-right", input: "keyboard" };
      if (gait !== null) c.speed = gait;
      return c;
    }
    const sl = held(KEY.strafeLeft), sr = held(KEY.strafeRight);
    if (sl !== sr) return { command: sl ? "strafe-left" : "strafe-right", input: "keyboard" };
    if (held(KEY.forward)) return { command: run ? "run" : "walk", input: "keyboard" };
    return gamepadCommand() || { command: latched, input: "buttons" };
  }

  const round = (v) => Math.round(v * 1e4) / 1e4;

  // ------------------------------------------------------------------ stream

  async function start() {
    setStatus("connecting");
    $("restart").hidden = true;
    const headers = apiKey ? { Authorization: "Bearer " + apiKey } : {};
    const r = await fetch("/model", { headers });
    if (!r.ok) throw new Error(`GET /model: ${r.status} ${(await r.text()).slice(0, 200)}`);
    info = await r.json();
    state.model = `${info.name} ${info.version}`;
    state.controlSign = info.control_sign;
    $("model").textContent = state.model;
    connect();
  }

  function connect() {
    sent = received = 0;
    sentAt.clear(); commandAt.clear();
    arrivals.length = latencies.length = 0;
    state.log = []; path = []; current = null; camYaw = null;
    state.take = { frames: [], trajectory: [] };
    $("download").disabled = true;
    const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/v1/stream";
    ws = new WebSocket(url, apiKey ? ["modiff.v1", "bearer." + apiKey] : ["modiff.v1"]);
    ws.onopen = () => {
      const startMsg = { session_id: query.get("session") || "demo-" + Math.random().toString(36).slice(2, 10) };
      state.session = startMsg.session_id;
      if (query.has("seed")) startMsg.seed = parseInt(query.get("seed"), 10);
      if (query.has("lookahead")) startMsg.lookahead = parseInt(query.get("lookahead"), 10);
      if (query.has("sampler")) {
        const [name, steps] = query.get("sampler").split(":");
        startMsg.sampler = { name, steps: parseInt(steps, 10) };
      }
      ws.send(JSON.stringify({ start: startMsg }));
    };
    ws.onmessage = (event) => {
      const msg = JSON.parse(event.data);
      if (msg.type === "frame") onFrame(msg);
      else if (msg.type === "started") onStarted(msg);
      else if (msg.type === "error") onError(msg);
      else if (msg.type === "end") setStatus("ended");
    };
    ws.onclose = (event) => {
      stopTicking();
      if (state.status !== "error") setStatus(`closed (${event.code})`);
      $("restart").hidden = false;
    };
  }

  function onStarted(msg) {
    defaults = msg.commands.defaults;
    state.sampler = `${msg.sampler.name}, ${msg.sampler.steps} steps`;
    $("sampler").textContent = state.sampler;
    setStatus("streaming");
    t0 = performance.now();
    timer = setInterval(tick, 500 / info.fps); // twice per frame: late ticks catch up
    tick();
  }

  function onError(msg) {
    state.error = msg.message;
    setStatus("error");
    $("status").textContent = "error: " + msg.message;
    console.error(`modiff stream: ${msg.code}: ${msg.message}`);
  }

  function stopTicking() {
    if (timer !== null) clearInterval(timer);
    timer = null;
  }

  // Send the controls that are due: one frame per 1/fps seconds, at most MAX_IN_FLIGHT ahead.
  function tick() {
    if (!ws || ws.readyState !== WebSocket.OPEN) return;
    const now = performance.now();
    const period = 1000 / info.fps;
    let n = Math.floor((now - t0) / period) + 1 - sent;
    if (n <= 0) return;
    const room = MAX_IN_FLIGHT - (sent - received);
    if (n > Math.min(room, 3)) { // the server or this tab fell behind: drop the backlog, keep the pace
      n = Math.max(Math.min(room, 3), 0);
      t0 = now - (sent + n - 1) * period;
    }
    if (n <= 0) return;
    const c = currentCommand();
    state.command = c.command;
    state.input = c.input;
    const segment = { command: c.command, frames: n };
    if (c.speed !== undefined) segment.speed = c.speed;
    if (c.turn_rate !== undefined) segment.turn_rate = c.turn_rate;
    ws.send(JSON.stringify({ controls: [segment] }));
    for (let i = sent; i < sent + n; i++) { sentAt.set(i, now); commandAt.set(i, c); }
    sent += n;
  }

  function onFrame(msg) {
    const now = performance.now();
    const { x, z, heading } = msg.root;
    received = msg.index + 1;
    current = { pose: msg.pose, root: [x, z, heading] };
    path.push([x, z]);
    if (path.length > LOG_KEEP) path.shift();
    state.take.frames.push(msg.pose);
    state.take.trajectory.push([x, z, heading]);
    if (state.take.frames.length > LOG_KEEP) { state.take.frames.shift(); state.take.trajectory.shift(); }
    if (received === 1) $("download").disabled = false;
    arrivals.push(now);
    if (arrivals.length > 41) arrivals.shift();
    if (sentAt.has(msg.index)) {
      latencies.push(now - sentAt.get(msg.index));
      if (latencies.length > 200) latencies.shift();
      sentAt.delete(msg.index);
    }
    const c = commandAt.get(msg.index) || {};
    state.log.push({ index: msg.index, heading, x, z, t: now, command: c.command, input: c.input });
    commandAt.delete(msg.index);
    if (state.log.length > LOG_KEEP) state.log.shift();
    state.frames = received;
    state.heading = heading;
    state.root = [x, z, heading];
    if (arrivals.length > 1) state.fps = (arrivals.length - 1) * 1000 / (arrivals[arrivals.length - 1] - arrivals[0]);
    const sorted = latencies.slice().sort((a, b) => a - b);
    const pick = (q) => sorted[Math.min(sorted.length - 1, Math.floor(q * sorted.length))];
    state.latency = sorted.length ? { p50: pick(0.5), p95: pick(0.95) } : { p50: null, p95: null };
    dirty = true;
    canvas.dataset.frames = String(received);
    canvas.dataset.heading = heading.toFixed(6);
    updatePanel();
  }

  function setStatus(s) {
    state.status = s;
    canvas.dataset.status = s;
    $("status").textContent = s;
  }

  function updatePanel() {
    $("fps").textContent = state.fps ? state.fps.toFixed(1) : "–";
    const l = state.latency;
    $("latency").textContent = l.p50 === null ? "–" : `${l.p50.toFixed(0)} / ${l.p95.toFixed(0)} ms`;
    $("frames").textContent = String(state.frames);
    $("heading").textContent = `${(state.heading * 180 / Math.PI).toFixed(1)}° (${state.heading.toFixed(3)} rad)`;
    $("command").textContent = state.command;
    $("input").textContent = state.input;
  }

  // ------------------------------------------------------------------ drawing

  // A pose is local (character at the origin facing +z); the root's heading h rotates it about +y
  // and (x, z) places it: X = a cos h + b sin h + x, Z = -a sin h + b cos h + z (docs/API.md).
  function worldJoints(pose, root) {
    const [X, Z, h] = root;
    const c = Math.cos(h), s = Math.sin(h);
    const out = [];
    for (let j = 0; j < pose.length / 3; j++) {
      const a = pose[3 * j], y = pose[3 * j + 1], b = pose[3 * j + 2];
      out.push([a * c + b * s + X, y, -a * s + b * c + Z]);
    }
    return out;
  }

  const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
  const norm = (a) => { const l = Math.hypot(a[0], a[1], a[2]) || 1; return [a[0] / l, a[1] / l, a[2] / l]; };
  const wrap = (a) => Math.atan2(Math.sin(a), Math.cos(a));

  // A perspective camera behind and above the root, turning after its heading with a 0.5 s lag.
  function camera(target, yaw, width, height) {
    const back = 3.4, up = 1.4;
    const eye = [target[0] - Math.sin(yaw) * back, target[1] + up, target[2] - Math.cos(yaw) * back];
    const f = norm(sub(target, eye));
    const r = norm(cross(f, [0, 1, 0])); // screen right: for f = +z it is -x (the character's left is +x)
    const u = cross(r, f);
    const focal = height / (2 * Math.tan((50 * Math.PI) / 360));
    const toCam = (p) => { const d = sub(p, eye); return [dot(d, r), dot(d, u), dot(d, f)]; };
    const screen = (c) => [width / 2 + (focal * c[0]) / c[2], height / 2 - (focal * c[1]) / c[2]];
    return { toCam, screen, near: 0.1 };
  }

  function line(cam, a, b) { // a 3D segment, clipped at the near plane
    let p = cam.toCam(a), q = cam.toCam(b);
    if (p[2] < cam.near && q[2] < cam.near) return false;
    if (p[2] < cam.near || q[2] < cam.near) {
      const t = (cam.near - p[2]) / (q[2] - p[2]);
      const m = [p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1]), cam.near];
      if (p[2] < cam.near) p = m; else q = m;
    }
    const s = cam.screen(p), e = cam.screen(q);
    ctx.moveTo(s[0], s[1]);
    ctx.lineTo(e[0], e[1]);
    return true;
  }

  function draw(time) {
    // Redraw for every new frame, else at most at the model's frame rate (the camera still eases):
    // a software-rastered canvas at the display's 60 Hz would cost three times the CPU for nothing.
    const period = 1000 / (info ? info.fps : 20);
    if (!dirty && lastDraw && time - lastDraw < period) { requestAnimationFrame(draw); return; }
    dirty = false;
    const dt = lastDraw ? Math.min((time - lastDraw) / 1000, 0.25) : 0;
    lastDraw = time;
    const dpr = window.devicePixelRatio || 1;
    const width = canvas.clientWidth, height = canvas.clientHeight;
    if (canvas.width !== Math.round(width * dpr) || canvas.height !== Math.round(height * dpr)) {
      canvas.width = Math.round(width * dpr);
      canvas.height = Math.round(height * dpr);
    }
    state.dpr = dpr;
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.fillStyle = COLORS.bg;
    ctx.fillRect(0, 0, width, height);

    const root = current ? current.root : [0, 0, 0];
    if (camYaw === null) camYaw = root[2];
    camYaw += wrap(root[2] - camYaw) * (1 - Math.exp(-dt / 0.5));
    const cam = camera([root[0], 0.9, root[1]], camYaw, width, height);

    // ground grid, 1 m cells around the root
    const gx = Math.round(root[0]), gz = Math.round(root[1]), R = 14;
    for (const major of [false, true]) {
      ctx.beginPath();
      for (let i = -R; i <= R; i++) {
        if (((gx + i) % 5 === 0) !== major) continue;
        line(cam, [gx + i, 0, gz - R], [gx + i, 0, gz + R]);
      }
      for (let i = -R; i <= R; i++) {
        if (((gz + i) % 5 === 0) !== major) continue;
        line(cam, [gx - R, 0, gz + i], [gx + R, 0, gz + i]);
      }
      ctx.strokeStyle = major ? COLORS.gridMajor : COLORS.grid;
      ctx.lineWidth = 1;
      ctx.stroke();
    }

    // the root's path on the ground
    if (path.length > 1) {
      ctx.beginPath();
      for (let i = 1; i < path.length; i++) line(cam, [path[i - 1][0], 0, path[i - 1][1]], [path[i][0], 0, path[i][1]]);
      ctx.strokeStyle = COLORS.path;
      ctx.lineWidth = 2;
      ctx.stroke();
    }

    if (current && info) {
      const joints = worldJoints(current.pose, current.root);
      const names = info.skeleton.joints, parents = info.skeleton.parents;
      // a shadow under the root
      const shadow = cam.toCam([root[0], 0, root[1]]);
      if (shadow[2] > cam.near) {
        const s = cam.screen(shadow);
        ctx.beginPath();
        ctx.ellipse(s[0], s[1], 90 / shadow[2], 30 / shadow[2], 0, 0, 2 * Math.PI);
        ctx.fillStyle = COLORS.shadow;
        ctx.fill();
      }
      const side = (j) => (names[j].startsWith("left") ? COLORS.left : names[j].startsWith("right") ? COLORS.right : COLORS.center);
      ctx.lineCap = "round";
      let box = null;
      for (let j = 0; j < joints.length; j++) {
        const p = parents[j];
        const c = cam.toCam(joints[j]);
        if (c[2] > cam.near) {
          const s = cam.screen(c);
          box = box ? [Math.min(box[0], s[0]), Math.min(box[1], s[1]), Math.max(box[2], s[0]), Math.max(box[3], s[1])]
                    : [s[0], s[1], s[0], s[1]];
        }
        if (p < 0) continue;
        ctx.beginPath();
        if (!line(cam, joints[p], joints[j])) continue;
        const depth = Math.max(cam.toCam(joints[j])[2], cam.near);
        ctx.strokeStyle = side(j);
        ctx.lineWidth = Math.max(2, 28 / depth);
        ctx.stroke();
      }
      for (let j = 0; j < joints.length; j++) { // joints, the head (the top of the chain) larger
        const c = cam.toCam(joints[j]);
        if (c[2] <= cam.near) continue;
        const s = cam.screen(c);
        const isHead = /head|neck/.test(names[j]) && !parents.includes(j) || /head/.test(names[j]);
        ctx.beginPath();
        ctx.arc(s[0], s[1], (isHead ? 60 : 18) / c[2], 0, 2 * Math.PI);
        ctx.fillStyle = side(j);
        ctx.fill();
      }
      state.figureBox = box && { x0: box[0], y0: box[1], x1: box[2], y1: box[3] };
    }
    requestAnimationFrame(draw);
  }

  $("restart").addEventListener("click", () => { if (info) connect(); });

  // The take so far as a BVH file: the server converts it (POST /bvh, the model's skeleton) and the
  // page saves the answer. state.download: "saving", then "saved N frames" or the error.
  async function downloadBvh() {
    const n = state.take.frames.length;
    if (!n) return;
    state.download = "saving";
    const headers = { "Content-Type": "application/json" };
    if (apiKey) headers.Authorization = "Bearer " + apiKey;
    const body = { session_id: state.session, frames: state.take.frames.slice(), trajectory: state.take.trajectory.slice() };
    try {
      const r = await fetch("/bvh", { method: "POST", headers, body: JSON.stringify(body) });
      if (!r.ok) throw new Error(`POST /bvh: ${r.status} ${(await r.text()).slice(0, 200)}`);
      const url = URL.createObjectURL(await r.blob());
      const a = document.createElement("a");
      a.href = url;
      a.download = `${state.session}.bvh`;
      document.body.appendChild(a);
      a.click();
      a.remove();
      setTimeout(() => URL.revokeObjectURL(url), 60000);
      state.download = `saved ${n} frames`;
    } catch (err) {
      state.download = "error: " + err.message;
      console.error(err);
    }
  }
  $("download").addEventListener("click", () => { downloadBvh(); });
  window.addEventListener("pagehide", () => { if (ws && ws.readyState === WebSocket.OPEN) ws.close(1000); });

  requestAnimationFrame(draw);
  start().catch((err) => {
    state.error = String(err);
    setStatus("error");
    $("status").textContent = "error: " + err.message;
    console.error(err);
  });
})();
