// The experimenter panel: trial controls, live state, joystick mapping, recent trials.
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  const fmt = (v, d = 3) => (v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(d));
  const deg = (rad) => (rad === null || rad === undefined ? "–" : (rad * 180 / Math.PI).toFixed(1));
  let tasks = [];

  const api = window.SoaApi.api;

  // The status line. A trial it says was started is followed: once the live state has shown
  // it running and then no more, the line says it ended, and how (from the trials list).
  let reported = null;  // {id, seen, ended} of the trial the line is about, or null
  function say(text, ok = false, trialId = null) {
    const el = $("message");
    el.textContent = text;
    el.className = "message" + (ok ? " ok" : "");
    reported = trialId === null ? null : { id: trialId, seen: false, ended: false };
  }

  function followReportedTrial(trialId) {
    if (!reported || reported.ended) return;
    if (trialId === reported.id) reported.seen = true;
    else if (reported.seen) {
      reported.ended = true;
      $("message").textContent = `trial ${reported.id} ended`;
    }
  }

  function reportTrialOutcome(rows) {
    if (!reported || !reported.ended) return;
    const t = rows.find((r) => r.id === reported.id);
    if (!t || !t.status || t.status === "running") return;
    const grasp = t.grasp_success === null || t.grasp_success === undefined ? ""
      : t.grasp_success ? " · grasp succeeded" : " · grasp failed";
    $("message").textContent = `trial ${t.id} ended: ${t.status}${grasp}`;
    reported = null;
  }

  // What the grasp box says: the phase, and while the arm is still approaching (idle) the
  // distance to the goal; once the grasp has ended, its verdict instead of a distance.
  const GRASP_VERDICTS = { succeeded: "object held and lifted", failed: "object not lifted" };
  function graspText(s) {
    const phase = s.grasp_phase || "–";
    let text = phase;
    if (phase in GRASP_VERDICTS) text += ` · ${GRASP_VERDICTS[phase]}`;
    else if (phase === "idle" && s.goal_distance_m !== undefined && s.goal_distance_m !== null) {
      text += ` · ${fmt(s.goal_distance_m * 100, 1)} cm to goal`;
    } else if (phase !== "–" && phase !== "idle") text += " · grasp running";
    if (s.grasp_refused) text += ` · grasp refused: ${s.grasp_refused}`;
    return text;
  }

  async function guarded(fn) {
    try { await fn(); } catch (err) { say(err.message); }
  }

  // --- trial controls -----------------------------------------------------------------
  function fillGoals() {
    const task = tasks.find((t) => t.name === $("task").value);
    $("goal").innerHTML = "";
    for (const g of task ? task.goals : []) $("goal").add(new Option(g, g));
  }

  function selectedSpec() {
    const mode = document.querySelector("input[name=alpha-mode]:checked").value;
    return { task: $("task").value, goal: $("goal").value, alpha_mode: mode, alpha: Number($("alpha").value) };
  }

  $("task").addEventListener("change", fillGoals);
  $("start").addEventListener("click", () => guarded(async () => {
    const res = await api("POST", "/api/trials", selectedSpec());
    say(`trial ${res.id} started`, true, res.id);
  }));
  $("stop-ok").addEventListener("click", () => guarded(async () => {
    const res = await api("POST", "/api/trials/current/stop", { status: "ok" });
    say(`trial ${res.id} stopped (ok)`, true);
    refreshTrials();
  }));
  $("stop-abort").addEventListener("click", () => guarded(async () => {
    const res = await api("POST", "/api/trials/current/stop", { status: "aborted" });
    say(`trial ${res.id} aborted`, true);
    refreshTrials();
  }));
  // The export holds every alpha: the server refuses it during a blind perception test.
  // Say why here rather than let the browser save the refusal as a broken zip.
  $("export").addEventListener("click", (ev) => {
    ev.preventDefault();
    guarded(async () => {
      const blind = (await api("GET", "/api/sessions")).filter((s) => s.alpha_blind);
      if (blind.length) {
        throw new Error(`session ${blind.map((s) => s.id).join(", ")} is in the blind perception ` +
          "test: export after it, or unblind the session (with a reason) first");
      }
      window.location.href = $("export").href;
    });
  });
  // The analysis report shows every alpha too: refused during a blind perception test.
  // The tab is opened at the click (a later window.open would be blocked as a pop-up).
  $("analysis").addEventListener("click", (ev) => {
    ev.preventDefault();
    const tab = window.open("", "_blank");
    guarded(async () => {
      try {
        const blind = (await api("GET", "/api/sessions")).filter((s) => s.alpha_blind);
        if (blind.length) {
          throw new Error(`session ${blind.map((s) => s.id).join(", ")} is in the blind perception ` +
            "test: analyse after it, or unblind the session (with a reason) first");
        }
      } catch (err) {
        if (tab) tab.close();
        throw err;
      }
      say("analysing the study: the report opens in a new tab", true);
      if (tab) tab.location.href = $("analysis").href;
      else window.location.href = $("analysis").href;
    });
  });
  $("reset").addEventListener("click", () => guarded(async () => {
    const spec = selectedSpec();
    await api("POST", "/api/scene/reset", { task: spec.task, goal: spec.goal });
    say(`scene reset: ${spec.task} / ${spec.goal}`, true);
  }));
  $("estop").addEventListener("click", () => guarded(async () => {
    await api("POST", "/api/estop");
    say("EMERGENCY STOP engaged");
  }));
  $("estop-release").addEventListener("click", () => guarded(async () => {
    await api("POST", "/api/estop/release");
    say("e-stop released", true);
  }));
  $("clear-faults").addEventListener("click", () => guarded(async () => {
    const r = await api("POST", "/api/robot/clear-faults");
    say(r.cleared ? `robot faults cleared (were: ${r.cleared})` : "robot: no fault to clear", true);
  }));

  // --- the agency monitor: θd and α over the running trial (blind: nothing kept) ----------
  const SVG_NS = "http://www.w3.org/2000/svg";
  const monitor = { trial: null, points: [] };
  function svgLine(svg, testid, color, pts) {
    const line = document.createElementNS(SVG_NS, "polyline");
    line.setAttribute("fill", "none");
    line.setAttribute("stroke", color);
    line.setAttribute("stroke-width", "1.5");
    line.setAttribute("points", pts.join(" "));
    line.dataset.testid = testid;
    line.dataset.n = String(pts.length);
    svg.append(line);
  }
  function drawMonitor() {
    const svg = $("m-live"), W = 300, H = 110, pad = 4;
    svg.innerHTML = "";
    const frame = document.createElementNS(SVG_NS, "rect");
    Object.entries({ x: 0.5, y: 0.5, width: W - 1, height: H - 1, fill: "none", stroke: "#bbb" })
      .forEach(([k, v]) => frame.setAttribute(k, v));
    svg.append(frame);
    const pts = monitor.points;
    const t0 = pts.length ? pts[0][0] : 0;
    const span = pts.length ? Math.max(pts[pts.length - 1][0] - t0, 1) : 1;
    const x = (t) => (pad + (W - 2 * pad) * (t - t0) / span).toFixed(1);
    const y = (v) => (H - pad - (H - 2 * pad) * Math.min(Math.max(v, 0), 1)).toFixed(1);
    const theta = [], alpha = [];
    for (const [t, th, a] of pts) {
      if (th !== null && th !== undefined) theta.push(`${x(t)},${y(th / Math.PI)}`);
      if (a !== null && a !== undefined) alpha.push(`${x(t)},${y(a)}`);
    }
    svgLine(svg, "monitor-theta", "#c0392b", theta);
    svgLine(svg, "monitor-alpha", "#2471a3", alpha);
  }
  function updateMonitor(s) {
    const id = s.trial ? s.trial.id : null;
    if (id !== null && id !== monitor.trial) { monitor.trial = id; monitor.points = []; }
    const blind = Boolean(s.alpha_blinded);
    if (blind) monitor.points = [];  // nothing α could be read from is kept
    else if (id !== null && typeof s.t === "number") {
      monitor.points.push([s.t, s.theta_d_rad, s.alpha]);
      if (monitor.points.length > 2000) monitor.points.splice(0, monitor.points.length - 2000);
    }
    $("m-blind").hidden = !blind;
    $("m-proxy").textContent = s.trial ? deg(s.trial.theta_d_mean_rad) : "–";
    drawMonitor();
  }
  window.soaMonitor = { points: () => monitor.points.length, trial: () => monitor.trial };

  // --- live state -----------------------------------------------------------------------
  let lastTrialId = null;
  function showState(s) {
    const badge = $("state-badge");
    badge.textContent = s.state;
    badge.className = "badge " + s.state;
    $("estop-release").hidden = !s.estop;
    $("clear-faults").hidden = !s.robot_fault;
    $("l-robot").textContent = s.robot_fault ? `${s.robot}: FAULT: ${s.robot_fault}` : (s.robot || "–");
    $("l-trial").textContent = s.trial ? `#${s.trial.id} ${s.trial.task}/${s.trial.goal} ${fmt(s.trial.elapsed_s, 1)} s` : `idle (${s.task}/${s.goal})`;
    $("l-alpha").textContent = s.alpha_blinded ? "blind (perception test)" : fmt(s.alpha, 2);
    const problem = s.armed && s.armed.start_problem;
    $("l-dial").textContent = problem ? problem : "";
    $("l-dial").hidden = !problem;
    $("l-tcp").textContent = s.p_tcp ? s.p_tcp.map((v) => fmt(v, 3)).join(", ") : "–";
    $("l-theta").textContent = deg(s.theta_d_rad);
    $("l-theta-mean").textContent = s.trial ? deg(s.trial.theta_d_mean_rad) : "–";
    $("l-hz").textContent = fmt(s.loop_hz, 0);
    $("l-age").textContent = s.input_age_s === null || s.input_age_s === undefined ? "none" : fmt(s.input_age_s * 1000, 0);
    const flags = [];
    if (s.estop) flags.push("E-STOP");
    if (s.robot_fault) flags.push("robot fault");
    if (s.stale_input && s.trial) flags.push("stale input");
    if (s.speed_limited) flags.push("speed limit");
    if (s.workspace_limited) flags.push("workspace limit");
    if (s.at_goal) flags.push("at goal");
    else if (s.goal_limited) flags.push("slowing near goal");
    if (s.loop_running === false) flags.push("CONTROL LOOP NOT RUNNING");
    const cp = s.control_process;
    if (cp && cp.last_exit) {
      flags.push(`${cp.last_exit}: a trial running then was interrupted` +
        (cp.starts > 1 ? `; a new control process took over (${cp.starts - 1} restart(s))` : ""));
    }
    $("l-safety").textContent = flags.length ? flags.join(", ") : "ok";
    $("l-grasp").textContent = graspText(s);
    $("l-grasp").classList.toggle("refused", Boolean(s.grasp_refused));
    $("l-driver").textContent = (s.driver || "nobody") + serverDevicesText(s.server_devices);
    if (s.input && document.activeElement !== $("input-choice")) $("input-choice").value = s.input;
    updateMonitor(s);
    const trialId = s.trial ? s.trial.id : null;
    followReportedTrial(trialId);
    if (trialId !== lastTrialId) { lastTrialId = trialId; refreshTrials(); }
  }

  // The stick and dial read by the service itself (`--input server`): what serves, what is gone.
  function serverDevicesText(sd) {
    if (!sd) return "";
    const parts = sd.devices.map((d) => `${d.role}: ${d.key}`);
    for (const [role, key] of Object.entries(sd.missing)) parts.push(`${role} UNPLUGGED: ${key}`);
    if (!parts.length) parts.push("no stick found: plug it in (see `soalab devices`)");
    return ` · ${parts.join(" · ")}`;
  }

  // --- trials -----------------------------------------------------------------------------
  // Each ended trial has a Replay button (a new tab with the replay page); checking two
  // trials' "pair" boxes replays them side by side (a perception pair, say). The table is
  // rebuilt only when the list changed, so a button is not replaced under the finger.
  const picked = new Set();
  let trialsKey = null;
  const replayable = (t) => t.status && t.status !== "running" && !t.blinded;

  function openReplay(ids) {
    // The tab is opened at the click (a later window.open would be blocked as a pop-up).
    const tab = window.open("", "_blank");
    guarded(async () => {
      try {
        const res = await api("POST", "/api/replay", { trials: ids });
        say(`replay of trial ${ids.join(" and ")} opened in a new tab`, true);
        if (tab) tab.location.href = res.url;
        else window.location.href = res.url;
      } catch (err) {
        if (tab) tab.close();
        throw err;
      }
    });
  }

  function showPicked() {
    const ids = [...picked];
    $("replay-pair").disabled = ids.length !== 2;
    $("replay-pair").textContent = ids.length === 2
      ? `Replay ${ids[0]} and ${ids[1]} side by side` : "Replay two checked trials side by side";
  }
  $("replay-pair").addEventListener("click", () => {
    if (picked.size === 2) openReplay([...picked].sort((a, b) => a - b));
  });

  async function refreshTrials() {
    const rows = await api("GET", "/api/trials?limit=15");
    reportTrialOutcome(rows);
    const key = JSON.stringify(rows);
    if (key === trialsKey) return;
    trialsKey = key;
    const body = $("trials");
    body.innerHTML = "";
    for (const id of [...picked]) {
      const t = rows.find((r) => r.id === id);
      if (!t || !replayable(t)) picked.delete(id);
    }
    for (const t of rows) {
      const tr = document.createElement("tr");
      const alpha = t.blinded ? "blind" : t.alpha_mode === "fixed" ? fmt(t.alpha_initial, 2) : `dial ${fmt(t.alpha_initial, 2)}`;
      const cells = [t.id, t.task, t.goal, alpha, t.status,
        t.grasp_success === null ? "–" : (t.grasp_success ? "yes" : "no"),
        fmt(t.duration_s, 1), fmt(t.path_length_m, 3), t.blinded ? "blind" : fmt(t.alpha_mean, 2),
        t.blinded ? "blind" : (t.alpha_changes ?? "–"),
        t.blinded ? "blind" : deg(t.theta_d_mean_rad)];
      for (const c of cells) { const td = document.createElement("td"); td.textContent = c; tr.appendChild(td); }
      const td = document.createElement("td");
      if (replayable(t)) {
        const b = document.createElement("button");
        b.className = "small";
        b.textContent = "Replay";
        b.title = `replay trial ${t.id} from its samples (a new tab)`;
        b.dataset.testid = `replay-${t.id}`;
        b.addEventListener("click", () => openReplay([t.id]));
        const box = document.createElement("input");
        box.type = "checkbox";
        box.title = "pick for a side-by-side replay (two trials)";
        box.dataset.testid = `pick-${t.id}`;
        box.checked = picked.has(t.id);
        box.addEventListener("change", () => {
          if (box.checked) {
            if (picked.size >= 2) { box.checked = false; say("two trials side by side at most: uncheck one first"); return; }
            picked.add(t.id);
          } else picked.delete(t.id);
          showPicked();
        });
        td.append(b, " ", box);
      }
      tr.appendChild(td);
      body.appendChild(tr);
    }
    showPicked();
  }

  // --- input and mapping -------------------------------------------------------------------
  const driver = new SoaInput.Driver({
    wsUrl: (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws/input",
    name: "panel",
    onState: showState,
    onStatus: (st) => {
      $("visibility").hidden = st.visible;
      $("input-status").textContent = `${st.connected ? "connected" : "disconnected"} · ${st.driver ? "this page drives" : "watching"} · ${st.gamepad ? "joystick: " + st.gamepad : "keyboard only"}`;
      $("pad-name").textContent = st.gamepad ? `Joystick: ${st.gamepad} (${st.os})` : "No joystick yet: press a button or move the stick.";
    },
    onError: (err) => say("input refused: " + err),
  });
  window.soaDriver = driver;  // for the browser tests and the console
  $("take-over").addEventListener("click", () => driver.claim(true));
  $("give-up").addEventListener("click", () => driver.release());

  const MAP_FIELDS = ["x_axis", "y_axis", "twist_axis", "dial_axis", "grasp_button"];
  const INVERT_FIELDS = ["invert_x", "invert_y", "invert_twist", "invert_dial"];
  let shownPad = null;

  function showMapping(pad) {
    const m = driver.mappingFor(pad);
    for (const f of MAP_FIELDS) {
      const sel = $("m-" + f);
      sel.innerHTML = "";
      const n = f === "grasp_button" ? pad.buttons.length : pad.axes.length;
      if (f === "dial_axis") sel.add(new Option("none (keyboard [ ])", ""));
      for (let i = 0; i < n; i++) sel.add(new Option(String(i), String(i)));
      sel.value = m[f] === null || m[f] === undefined ? "" : String(m[f]);
    }
    for (const f of INVERT_FIELDS) $("m-" + f).checked = !!m[f];
    $("m-dial_kind").value = m.dial_kind || "absolute";
  }

  function mappingFromForm(pad) {
    const m = { gamepad_id: pad.id, os: driver.os };
    for (const f of MAP_FIELDS) { const v = $("m-" + f).value; m[f] = v === "" ? null : Number(v); }
    for (const f of INVERT_FIELDS) m[f] = $("m-" + f).checked;
    m.dial_kind = $("m-dial_kind").value;
    return m;
  }

  for (const f of [...MAP_FIELDS, ...INVERT_FIELDS, "dial_kind"]) {
    $("m-" + f).addEventListener("change", () => {
      const pad = driver.gamepad();
      if (pad) driver.mappings[pad.id + "|" + driver.os] = mappingFromForm(pad);
    });
  }
  $("save-mapping").addEventListener("click", () => guarded(async () => {
    const pad = driver.gamepad();
    if (!pad) throw new Error("no joystick to map: press one of its buttons first");
    const saved = await api("PUT", "/api/gamepad-mappings", mappingFromForm(pad));
    driver.mappings[saved.gamepad_id + "|" + saved.os] = saved;
    say("mapping saved for " + saved.gamepad_id, true);
  }));

  function liveMapping() {
    const last = driver.last;
    if (last) {
      const { input, raw } = last;
      // In the robot's base frame, as the rows are named: + is forward (x), left (y), up (z).
      $("v-forward").textContent = fmt(input.y, 2);
      $("v-left").textContent = fmt(-input.x, 2);
      $("v-twist").textContent = fmt(input.twist, 2);
      $("v-alpha").textContent = fmt(input.alpha, 2);
      $("v-grasp").textContent = input.grasp ? "pressed" : "–";
      $("raw-axes").textContent = raw ? `axes [${raw.axes.map((a) => a.toFixed(2)).join(", ")}] buttons [${raw.buttons.map((b) => (b ? 1 : 0)).join("")}]` : "";
      const pad = driver.gamepad();
      if (pad && pad.id !== shownPad) { shownPad = pad.id; showMapping(pad); }
    }
    setTimeout(liveMapping, 100);
  }

  // --- server devices (`--input server`): axes by ABS code, buttons by place ---------------------
  const SD_FIELDS = ["x_axis", "y_axis", "twist_axis", "dial_axis", "grasp_button"];
  const SD_INVERT = ["invert_x", "invert_y", "invert_twist", "invert_dial"];
  let sdShown = null;  // the key of the device whose mapping the form shows
  let sdDevice = null;

  function showServerMapping(dev) {
    for (const f of SD_FIELDS) {
      const sel = $("sd-" + f);
      sel.innerHTML = "";
      if (f === "dial_axis") sel.add(new Option("none", ""));
      const items = f === "grasp_button"
        ? dev.buttons.map((b) => [b.index, `${b.index} ${b.name}`])
        : dev.axes.map((a) => [a.code, `${a.code} ${a.name}`]);
      for (const [value, label] of items) sel.add(new Option(label, String(value)));
      const v = dev.mapping[f];
      sel.value = v === null || v === undefined ? "" : String(v);
    }
    for (const f of SD_INVERT) $("sd-" + f).checked = !!dev.mapping[f];
  }

  async function pollServerDevices() {
    let devices;
    try {
      devices = await api("GET", "/api/server-devices");
    } catch (err) {
      // 409: a page gives the input (it may be switched to the server's devices later).
      if (err.status === 409) $("server-devices").hidden = true;
      setTimeout(pollServerDevices, 1000);
      return;
    }
    $("server-devices").hidden = false;
    sdDevice = devices.find((d) => d.role === "stick") || null;
    $("sd-name").textContent = devices.length
      ? devices.map((d) => `${d.role}: ${d.key}`).join(" · ")
      : "No stick found: plug it in (see `soalab devices`).";
    if (sdDevice && sdDevice.key !== sdShown) { sdShown = sdDevice.key; showServerMapping(sdDevice); }
    $("sd-raw").textContent = sdDevice
      ? sdDevice.axes.map((a) => `${a.name} ${a.value}`).join(", ") + " · held: " +
        (sdDevice.buttons.filter((b) => b.pressed).map((b) => b.name).join(", ") || "none")
      : "";
    setTimeout(pollServerDevices, 250);
  }

  $("input-choice").addEventListener("change", () => guarded(async () => {
    const choice = $("input-choice").value;
    try {
      await api("PUT", "/api/input", { input: choice });
    } catch (err) {
      $("input-choice").value = choice === "server" ? "page" : "server";
      throw err;
    }
    if (choice === "page") driver.claim(true);  // the server's devices left the lease free
    say(choice === "server" ? "the server's devices drive now" : "this page drives now", true);
  }));

  $("sd-save").addEventListener("click", () => guarded(async () => {
    if (!sdDevice) throw new Error("no server stick to map: plug it in first");
    const m = { ...sdDevice.mapping, gamepad_id: sdDevice.key, os: "linux-evdev" };
    for (const f of SD_FIELDS) { const v = $("sd-" + f).value; m[f] = v === "" ? null : Number(v); }
    for (const f of SD_INVERT) m[f] = $("sd-" + f).checked;
    const saved = await api("PUT", "/api/gamepad-mappings", m);
    say("server mapping saved for " + saved.gamepad_id + " (applies within a second)", true);
  }));

  // --- start ----------------------------------------------------------------------------------
  window.SoaApi.ready.then(() => guarded(async () => {
    const [access, taskList, mappings, display] = await Promise.all([
      api("GET", "/api/access"), api("GET", "/api/tasks"), api("GET", "/api/gamepad-mappings"),
      api("GET", "/api/display"),
    ]);
    tasks = taskList.tasks;
    for (const t of tasks) $("task").add(new Option(t.name, t.name));
    $("task").value = "cylinder";
    fillGoals();
    driver.setMappings(mappings);
    // The 3D views come through this service (/view/...). On loopback without a login, load
    // the experimenter's view from the other loopback name: a cross-site frame gets its own
    // renderer process, so its WebGL rendering cannot starve this page's input. With a login
    // it stays on this origin, where the login cookie goes.
    const host = location.hostname;
    const other = { "127.0.0.1": "localhost", localhost: "127.0.0.1" }[host];
    $("view").src = other && !access.login_required
      ? `${location.protocol}//${other}:${location.port}/view/experimenter/`
      : "/view/experimenter/";
    $("participant-link").href = display.url;
    $("display-url").textContent = display.url + (display.warning ? ` (${display.warning})` : "");
    $("display-qr").innerHTML = display.qr_svg;
    driver.start();
    liveMapping();
    pollServerDevices();
    refreshTrials();
    // A finished trial's metrics are stored a moment after it ends: keep the list fresh.
    setInterval(() => refreshTrials().catch(() => {}), 2000);
  }));
})();
