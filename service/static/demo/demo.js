// modiff demo: steer a served model's character live over the /v1/stream WebSocket.
//
// Every 1/fps seconds the page sends the command of the moment (keyboard, gamepad or the buttons)
// as one command segment, {"controls": [{"command": ..., "frames": 1}]}; the server turns it into a
// ramped control (model.runtime.commands) and answers with one frame. Drawn on a 2D canvas with a
// perspective camera that follows the root. The model picker lists GET /v1/models (the default
// selected); switching closes the stream and starts one on the new model, drawn on its own skeleton.
// A styled model gets a style picker and the keys 1..K: the next control message carries
// "style" (the change ramps over the model's style.ramp_frames frames).
// Query: ?seed=N&session=ID&sampler=ddim:10&lookahead=K&model=NAME_OR_BUNDLE&style=NAME; an API key
// goes in the fragment (#key=...), which never leaves the browser except to this server.
// State for tests and tools: window.modiffDemo (model, style and ramp, heading in radians, per-frame
// log with the command each frame's control carried and the style in force, key presses with the
// first frame sent after them, style changes, figure box, drawn bones, the take: the last LOG_KEEP
// frames as received). "download BVH" posts the take to POST /bvh with the stream's model.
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

  // SPDX ids of licences that forbid commercial use (Creative Commons NonCommercial, any version/variant)
  const NON_COMMERCIAL = /(^|[^A-Za-z0-9-])CC-BY-NC(-[A-Z0-9.]+)*($|[^A-Za-z0-9.-])/i;
  const STYLE_KEYS = ["1", "2", "3", "4", "5", "6", "7", "8", "9", "0"]; // style k (0-based) is key STYLE_KEYS[k]

  const state = {
    status: "connecting", model: null, sampler: null, fps: 0, latency: { p50: null, p95: null },
    frames: 0, heading: 0, root: [0, 0, 0], command: "stop", input: "keyboard", error: null,
    controlSign: null, log: [], keyLog: [], figureBox: null, dpr: 1, background: COLORS.bg,
    session: null, take: { frames: [], trajectory: [] }, download: null,
    // several models and styles
    models: [], // [{name, bundle, version, license, styles, default}] as GET /v1/models lists them
    modelName: null, modelBundle: null, license: null, nonCommercial: false,
    joints: 0, bones: 0, // the stream's skeleton: its joint count, and the bones the last drawing drew
    streams: 0, // streams started by this page
    framesPerStep: null, styles: [], rampFrames: 0,
    style: null, // the stream's style: the last one sent (a change ramps towards it), null without styles
    styleInForce: null, // the style wholly in force in the last frame received (null while blending)
    ramp: null, // during a change: {from, to, frame: frames since the change (last frame received), of: ramp_frames}
    styleChanges: [], // [{style, from, frame: the first control that carries it, t, input}]
    drops: [], // [{frame, frames}]: control frames the page's clock skipped because the stream fell behind
  };
  window.modiffDemo = state;

  let models = []; // GET /v1/models
  let info = null; // the stream's model (an element of models)
  let defaults = null; // the stream's command defaults for the style in force (m/s, rad/s)
  let styleSpeeds = null; // started.commands.styles: the defaults of each style
  let startStyle = null; // the stream's style when it started
  let pendingStyle = null; // a style asked for, sent with the next control message
  let firstStream = true;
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
  let padShoulders = [false, false]; // LB, RB as last seen (a press changes the style once)
  const keys = new Set();

  // ------------------------------------------------------------------ input

  const KEY = {
    forward: ["KeyW", "ArrowUp"], stop: ["KeyS", "ArrowDown"], left: ["KeyA", "ArrowLeft"],
    right: ["KeyD", "ArrowRight"], strafeLeft: ["KeyQ"], strafeRight: ["KeyE"], run: ["ShiftLeft", "ShiftRight"],
  };
  const held = (names) => names.some((k) => keys.has(k));
  const STEERING = new Set(Object.values(KEY).flat());

  // "Digit1" / "Numpad1" -> 0, ..., "Digit0" -> 9; null for any other key
  function styleKeyIndex(code) {
    const m = /^(?:Digit|Numpad)([0-9])$/.exec(code);
    return m ? STYLE_KEYS.indexOf(m[1]) : null;
  }

  window.addEventListener("keydown", (e) => {
    const k = styleKeyIndex(e.code);
    if (k !== null && !e.ctrlKey && !e.altKey && !e.metaKey && k < state.styles.length) {
      if (!e.repeat) {
        state.keyLog.push({ code: e.code, t: performance.now(), nextFrame: sent, style: state.styles[k] });
        requestStyle(state.styles[k], "keyboard");
      }
      e.preventDefault();
      return;
    }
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

  function firstPad() {
    const pads = navigator.getGamepads ? Array.from(navigator.getGamepads()).filter((p) => p && p.connected) : [];
    return pads.length ? pads[0] : null;
  }

  // LB / RB (standard mapping: buttons 4 and 5) step through the styles, one step a press.
  function gamepadStyle() {
    const pad = firstPad();
    const now = [4, 5].map((b) => Boolean(pad && pad.buttons[b] && pad.buttons[b].pressed));
    const [lb, rb] = [now[0] && !padShoulders[0], now[1] && !padShoulders[1]];
    padShoulders = now;
    if (!state.styles.length || lb === rb) return;
    const n = state.styles.length;
    const i = state.styles.indexOf(state.style);
    requestStyle(state.styles[(i + (rb ? 1 : n - 1)) % n], "gamepad");
  }

  function gamepadCommand() {
    const pad = firstPad();
    if (!pad || !defaults) return null;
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

  const authHeaders = () => (apiKey ? { Authorization: "Bearer " + apiKey } : {});

  // The served models: GET /v1/models (a server without it: GET /model, the one model).
  async function loadModels() {
    const headers = authHeaders();
    let r = await fetch("/v1/models", { headers });
    if (r.status === 404) {
      r = await fetch("/model", { headers });
      if (!r.ok) throw new Error(`GET /model: ${r.status} ${(await r.text()).slice(0, 200)}`);
      return [{ ...(await r.json()), default: true }];
    }
    if (!r.ok) throw new Error(`GET /v1/models: ${r.status} ${(await r.text()).slice(0, 200)}`);
    return (await r.json()).models;
  }

  const modelKey = (m) => m.bundle || m.name; // what a request names the model by
  const isNonCommercial = (license) => NON_COMMERCIAL.test(license || "");

  async function start() {
    setStatus("connecting");
    $("restart").hidden = true;
    models = await loadModels();
    if (!models.length) throw new Error("GET /v1/models: this server serves no model");
    state.models = models.map((m) => ({ name: m.name, bundle: m.bundle || null, version: m.version,
      license: m.license || "NOASSERTION", styles: m.styles || [], default: Boolean(m.default) }));
    const picker = $("model-picker");
    picker.textContent = "";
    for (const m of models) {
      const option = document.createElement("option");
      option.value = modelKey(m);
      option.textContent = `${m.name} ${m.version}`;
      option.title = `licence: ${m.license || "NOASSERTION"}`;
      picker.appendChild(option);
    }
    const wanted = query.get("model");
    const first = models.find((m) => wanted && (m.name === wanted || m.bundle === wanted))
      || models.find((m) => m.default) || models[0];
    picker.value = modelKey(first);
    picker.disabled = models.length < 2;
    picker.addEventListener("change", () => selectModel(picker.value));
    useModel(first);
    connect();
  }

  // Switch to another served model: the current stream ends (the connection closes, which cancels
  // it on the server) and a new one starts on the new model, drawn on that model's skeleton.
  function selectModel(key) {
    const m = models.find((x) => modelKey(x) === key || x.name === key);
    if (!m) throw new Error(`no served model ${key}`);
    $("model-picker").value = modelKey(m);
    if (m === info && ws && ws.readyState <= WebSocket.OPEN) return;
    closeStream();
    useModel(m);
    connect();
  }

  function useModel(m) {
    info = m;
    state.model = `${m.name} ${m.version}`;
    state.modelName = m.name;
    state.modelBundle = m.bundle || null;
    state.controlSign = m.control_sign;
    state.license = m.license || "NOASSERTION";
    state.nonCommercial = isNonCommercial(state.license);
    state.joints = m.skeleton.joints.length;
    state.styles = (m.styles || []).slice();
    state.rampFrames = m.style ? m.style.ramp_frames : 0;
    $("model").textContent = state.model;
    const lic = $("license");
    lic.textContent = state.license === "NOASSERTION" ? "licence not stated" : state.license;
    lic.classList.toggle("nc", state.nonCommercial);
    const note = $("nc-note");
    note.classList.toggle("unknown", !state.nonCommercial);
    if (state.nonCommercial) {
      note.textContent = `non-commercial use only (${state.license})`;
      note.hidden = false;
    } else if (state.license === "NOASSERTION") {
      note.textContent = "licence not stated (NOASSERTION): check the model's terms before use";
      note.hidden = false;
    } else {
      note.hidden = true;
    }
    canvas.dataset.model = m.name;
    buildStylePicker();
  }

  function buildStylePicker() {
    const box = $("styles");
    box.textContent = "";
    state.styles.forEach((name, k) => {
      const b = document.createElement("button");
      b.type = "button";
      b.dataset.style = name;
      b.title = k < STYLE_KEYS.length ? `key ${STYLE_KEYS[k]}` : name;
      if (k < STYLE_KEYS.length) {
        const kbd = document.createElement("kbd");
        kbd.textContent = STYLE_KEYS[k];
        b.appendChild(kbd);
      }
      b.appendChild(document.createTextNode(name));
      b.addEventListener("click", () => requestStyle(name, "buttons"));
      box.appendChild(b);
    });
    $("style-row").hidden = !state.styles.length;
    $("style-help").hidden = $("style-pad-help").hidden = !state.styles.length;
    $("style-keys").textContent = STYLE_KEYS[Math.min(state.styles.length, STYLE_KEYS.length) - 1] || "";
  }

  // Ask for a style: the next control message carries it (from its first control on).
  function requestStyle(name, input) {
    if (!state.styles.includes(name)) throw new Error(`model ${state.modelName} has no style ${name}`);
    pendingStyle = name === state.style ? null : { style: name, input };
    markStyle(pendingStyle ? name : state.style);
  }

  function markStyle(name) {
    for (const b of document.querySelectorAll("#styles button")) b.setAttribute("aria-pressed", String(b.dataset.style === name));
  }

  function closeStream() {
    stopTicking();
    if (ws) {
      const old = ws;
      ws = null;
      old.onopen = old.onmessage = old.onclose = null;
      if (old.readyState <= WebSocket.OPEN) old.close(1000, "model switched");
    }
  }

  function connect() {
    closeStream();
    sent = received = 0;
    sentAt.clear(); commandAt.clear();
    arrivals.length = latencies.length = 0;
    state.log = []; path = []; current = null; camYaw = null;
    state.take = { frames: [], trajectory: [] };
    state.frames = 0; state.fps = 0; state.latency = { p50: null, p95: null };
    state.styleChanges = []; state.drops = []; state.ramp = null; state.framesPerStep = null;
    state.style = state.styleInForce = null; state.bones = 0; state.figureBox = null;
    state.error = null; state.download = null;
    pendingStyle = null; startStyle = null; defaults = null; styleSpeeds = null;
    canvas.dataset.frames = "0";
    canvas.dataset.style = "";
    $("download").disabled = true;
    $("sampler").textContent = "…";
    updatePanel();
    const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/v1/stream";
    const socket = new WebSocket(url, apiKey ? ["modiff.v1", "bearer." + apiKey] : ["modiff.v1"]);
    ws = socket;
    state.streams += 1;
    setStatus("connecting");
    socket.onopen = () => {
      const startMsg = { session_id: query.get("session") || "demo-" + Math.random().toString(36).slice(2, 10) };
      state.session = startMsg.session_id;
      startMsg.model = modelKey(info);
      if (query.has("seed")) startMsg.seed = parseInt(query.get("seed"), 10);
      if (query.has("lookahead")) startMsg.lookahead = parseInt(query.get("lookahead"), 10);
      if (query.has("sampler")) {
        const [name, steps] = query.get("sampler").split(":");
        startMsg.sampler = { name, steps: parseInt(steps, 10) };
      }
      if (firstStream && query.has("style") && state.styles.includes(query.get("style"))) startMsg.style = query.get("style");
      firstStream = false;
      socket.send(JSON.stringify({ start: startMsg }));
    };
    socket.onmessage = (event) => {
      if (socket !== ws) return; // a stream this page has left
      const msg = JSON.parse(event.data);
      if (msg.type === "frame") onFrame(msg);
      else if (msg.type === "started") onStarted(msg);
      else if (msg.type === "error") onError(msg);
      else if (msg.type === "end") setStatus("ended");
    };
    socket.onclose = (event) => {
      if (socket !== ws) return;
      stopTicking();
      if (state.status !== "error") setStatus(`closed (${event.code})`);
      $("restart").hidden = false;
    };
  }

  function onStarted(msg) {
    styleSpeeds = msg.commands.styles || null;
    defaults = msg.commands.defaults;
    state.sampler = `${msg.sampler.name}, ${msg.sampler.steps} steps`;
    state.framesPerStep = msg.frames_per_step;
    startStyle = msg.style || null;
    state.style = state.styleInForce = startStyle;
    if (Array.isArray(msg.styles) && msg.styles.length) state.styles = msg.styles.slice();
    markStyle(state.style);
    canvas.dataset.style = state.style || "";
    $("sampler").textContent = state.sampler;
    $("restart").hidden = true;
    setStatus("streaming");
    updatePanel();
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
    if (!ws || ws.readyState !== WebSocket.OPEN || !defaults) return;
    const now = performance.now();
    const period = 1000 / info.fps;
    let n = Math.floor((now - t0) / period) + 1 - sent;
    if (n <= 0) return;
    const room = MAX_IN_FLIGHT - (sent - received);
    if (n > Math.min(room, 3)) { // the server or this tab fell behind: drop the backlog, keep the pace
      const keep = Math.max(Math.min(room, 3), 0);
      state.drops.push({ frame: sent, frames: n - keep });
      n = keep;
      t0 = now - (sent + n - 1) * period;
    }
    if (n <= 0) return;
    gamepadStyle();
    const msg = {};
    if (pendingStyle) { // the style changes from this message's first control on
      msg.style = pendingStyle.style;
      state.styleChanges.push({ style: pendingStyle.style, from: state.style, frame: sent, t: now, input: pendingStyle.input });
      state.style = pendingStyle.style;
      if (styleSpeeds && styleSpeeds[state.style]) defaults = styleSpeeds[state.style];
      canvas.dataset.style = state.style;
      pendingStyle = null;
    }
    const c = currentCommand();
    state.command = c.command;
    state.input = c.input;
    const segment = { command: c.command, frames: n };
    if (c.speed !== undefined) segment.speed = c.speed;
    if (c.turn_rate !== undefined) segment.turn_rate = c.turn_rate;
    msg.controls = [segment];
    ws.send(JSON.stringify(msg));
    for (let i = sent; i < sent + n; i++) { sentAt.set(i, now); commandAt.set(i, c); }
    sent += n;
  }

  // The style schedule at frame i (docs/API.md, "Several models and styles"): a change sent with frame
  // f's control leaves frame f in the old style and blends linearly to frame f + ramp_frames, the
  // first wholly in the new one; a step the server had started before the change arrived holds the
  // old style (at most frames_per_step - 1 frames), so the new one is surely wholly in force from
  // frame f + max(ramp_frames, frames_per_step - 1) on. {style: the stream's style at i (the change's
  // target), from, weight: the target's share by the ramp (1: wholly), since: i - f, inForce: the
  // style wholly in force at i (null while blending)}
  function styleAt(i) {
    let change = null;
    for (const c of state.styleChanges) if (c.frame <= i) change = c;
    if (!change) {
      return { style: startStyle, from: startStyle, weight: startStyle === null ? null : 1, since: null, inForce: startStyle };
    }
    const since = i - change.frame;
    const ramp = state.rampFrames;
    const weight = ramp > 0 ? Math.min(1, since / ramp) : 1;
    const settled = Math.max(ramp, (state.framesPerStep || 1) - 1);
    const inForce = since >= settled ? change.style : since <= 0 && ramp > 0 ? change.from : null;
    return { style: change.style, from: change.from, weight, since, inForce };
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
    const s = styleAt(msg.index);
    const inForce = s.inForce;
    state.log.push({ index: msg.index, heading, x, z, t: now, command: c.command, input: c.input, model: info.name,
                     style: s.style, styleFrom: s.from, styleWeight: s.weight, styleInForce: inForce });
    commandAt.delete(msg.index);
    if (state.log.length > LOG_KEEP) state.log.shift();
    state.styleInForce = inForce;
    state.ramp = s.weight !== null && s.weight < 1 ? { from: s.from, to: s.style, frame: s.since, of: state.rampFrames } : null;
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
    // the style: "elderly", or during a change "normal → elderly, ramp 4 / 10 frames"
    const bar = $("ramp");
    const last = state.styleChanges[state.styleChanges.length - 1];
    if (!state.styles.length) {
      $("style").textContent = "– (no styles)";
    } else if (state.ramp || (last && last.frame >= state.frames)) { // changing (or sent, its frame not back yet)
      const r = state.ramp || { from: last.from, to: last.style, frame: 0, of: state.rampFrames };
      $("style").textContent = `${r.from} → ${r.to}, ramp ${Math.max(r.frame, 0)} / ${r.of} frames`;
      bar.max = Math.max(r.of, 1);
      bar.value = Math.max(r.frame, 0);
      bar.classList.remove("idle");
    } else {
      $("style").textContent = state.style || "…";
      bar.classList.add("idle");
    }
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

    if (current && info && current.pose.length === 3 * info.skeleton.joints.length) {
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
      // the character's left and right: "left_hip" (humanoid3d), "LeftUpLeg" (cmu21)
      const side = (j) => (/^left/i.test(names[j]) ? COLORS.left : /^right/i.test(names[j]) ? COLORS.right : COLORS.center);
      ctx.lineCap = "round";
      let box = null;
      let bones = 0;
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
        bones += 1;
        const depth = Math.max(cam.toCam(joints[j])[2], cam.near);
        ctx.strokeStyle = side(j);
        ctx.lineWidth = Math.max(2, 28 / depth);
        ctx.stroke();
      }
      for (let j = 0; j < joints.length; j++) { // joints, the head (the top of the chain) larger
        const c = cam.toCam(joints[j]);
        if (c[2] <= cam.near) continue;
        const s = cam.screen(c);
        const isHead = /head|neck/i.test(names[j]) && !parents.includes(j) || /head/i.test(names[j]);
        ctx.beginPath();
        ctx.arc(s[0], s[1], (isHead ? 60 : 18) / c[2], 0, 2 * Math.PI);
        ctx.fillStyle = side(j);
        ctx.fill();
      }
      state.figureBox = box && { x0: box[0], y0: box[1], x1: box[2], y1: box[3] };
      state.bones = bones;
    }
    requestAnimationFrame(draw);
  }

  $("restart").addEventListener("click", () => { if (info) connect(); });

  // The take so far as a BVH file: the server converts it (POST /bvh, on the skeleton of the stream's
  // model) and the page saves the answer. state.download: "saving", then "saved N frames" or the error.
  async function downloadBvh() {
    const n = state.take.frames.length;
    if (!n) return;
    state.download = "saving";
    const headers = { "Content-Type": "application/json" };
    if (apiKey) headers.Authorization = "Bearer " + apiKey;
    const body = { session_id: state.session, model: modelKey(info), frames: state.take.frames.slice(),
                   trajectory: state.take.trajectory.slice() };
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
  // for tests and tools: what the picker and the style keys do
  state.selectModel = (nameOrBundle) => selectModel(nameOrBundle);
  state.setStyle = (name) => requestStyle(name, "api");
  state.isNonCommercial = isNonCommercial; // the rule behind the "non-commercial use only" note
  window.addEventListener("pagehide", () => { if (ws && ws.readyState === WebSocket.OPEN) ws.close(1000); });

  requestAnimationFrame(draw);
  start().catch((err) => {
    state.error = String(err);
    setStatus("error");
    $("status").textContent = "error: " + err.message;
    console.error(err);
  });
})();
