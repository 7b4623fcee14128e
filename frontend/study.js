// The study part of the panel: enrol participants, run a session step by step, pair the tablet.
"use strict";

(() => {
  const api = window.SoaApi.api;
  const $ = (id) => document.getElementById(id);
  const STORAGE_KEY = "soalab.session";
  let sessionId = Number(localStorage.getItem(STORAGE_KEY)) || null;
  let view = null;
  let busy = false;

  function say(text, ok = false) {
    const el = $("study-message");
    el.textContent = text;
    el.className = "message" + (ok ? " ok" : "");
  }

  async function guarded(fn) {
    if (busy) return;
    busy = true;
    try { await fn(); } catch (err) { say(err.message); } finally { busy = false; }
  }

  const el = (tag, props = {}, ...children) => {
    const node = Object.assign(document.createElement(tag), props);
    for (const c of children) node.append(c);
    return node;
  };

  // The protocol's choices beyond the paper, in short ("" for the paper's protocol).
  function conditionText(options) {
    const o = options || {};
    const parts = [];
    if (o.preference_alpha_cap === "agency_cap") {
      parts.push(`agency cap θmax ${(o.preference_theta_max_rad * 180 / Math.PI).toFixed(0)}°`);
    }
    if (o.preference_goal_inference) parts.push("goal inferred");
    return parts.join(", ");
  }

  // --- participants ------------------------------------------------------------------------
  async function refreshParticipants() {
    const rows = await api("GET", "/api/participants");
    const body = $("participants");
    body.innerHTML = "";
    for (const p of rows) {
      const active = p.sessions.find((s) => s.status === "active");
      const button = el("button", {
        textContent: active ? `Open session ${active.id}` : "Start session",
        className: "small",
      });
      button.dataset.testid = `participant-${p.code}`;
      button.addEventListener("click", () => guarded(async () => {
        if (active) { openSession(active.id); return; }
        const s = await api("POST", "/api/sessions", { participant_id: p.id });
        openSession(s.id);
        say(`session ${s.id} started for ${p.code}`, true);
        await refreshParticipants();
      }));
      const done = p.sessions.filter((s) => s.status === "completed").length;
      body.append(el("tr", {},
        el("td", { textContent: p.code + (conditionText(p.options) ? ` (${conditionText(p.options)})` : "") }),
        el("td", { textContent: String(p.seed) }),
        el("td", { textContent: done ? `${done} completed` : "–" }), el("td", {}, button)));
    }
  }

  $("enrol-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    guarded(async () => {
      const seed = $("enrol-seed").value.trim();
      const cap = $("enrol-cap").value.trim();
      const p = await api("POST", "/api/participants", {
        code: $("enrol-code").value.trim(),
        seed: seed === "" ? null : Number(seed),
        notes: $("enrol-notes").value,
        agency_cap_theta_max_deg: cap === "" ? null : Number(cap),
        goal_inference: $("enrol-goal-inference").checked,
      });
      $("enrol-form").reset();
      const beyond = conditionText(p.options);
      say(`enrolled ${p.code} (seed ${p.seed}, plan v${p.plan_version}, ${p.steps_total} steps` +
        (beyond ? `; ${beyond}` : "") + ")", true);
      await refreshParticipants();
    });
  });

  // --- the session -------------------------------------------------------------------------
  function openSession(id) {
    sessionId = id;
    localStorage.setItem(STORAGE_KEY, String(id));
    $("qr").innerHTML = "";
    $("pair-url").textContent = "";
    refreshSession();
  }

  const LABELS = {
    continue: "Continue", start_trial: "Start trial", stop_trial: "Stop trial",
    repeat: "Repeat this trial", rerun: "Re-run trial…", skip: "Skip step…", pause: "Pause",
    resume: "Resume", unblind: "Unblind α…", blind: "Blind α again",
    start_trial_override: "Start anyway: dial not at its start…",
  };
  const NEEDS_REASON = new Set(["rerun", "skip", "unblind", "start_trial_override"]);

  async function act(action, extra = {}) {
    const body = { action, revision: view.revision, ...extra };
    // Starting with an absolute dial away from its start is a logged deviation.
    if (action === "start_trial_override") Object.assign(body, { action: "start_trial", override_dial: true });
    if (NEEDS_REASON.has(action)) {
      const reason = $("reason").value.trim();
      if (!reason) {
        $("reason").focus();
        throw new Error(`"${LABELS[action].replace("…", "")}" needs a reason: type it in the reason box`);
      }
      body.reason = reason;
    }
    view = await api("POST", `/api/sessions/${sessionId}/actions`, body);
    if (NEEDS_REASON.has(action)) $("reason").value = "";
    say(`${action.replace("_", " ")}: done`, true);
    render();
  }

  // Rebuilt only when something changed: a button must not be replaced under the finger.
  const rendered = { actions: null, outline: null };

  function actionButtons(actions) {
    const key = actions.join(",");
    if (rendered.actions === key) return;
    rendered.actions = key;
    const box = $("actions");
    box.innerHTML = "";
    for (const a of actions) {
      if (a === "confirm") {
        for (const [label, success] of [["Grasp succeeded", true], ["Grasp failed", false]]) {
          const b = el("button", { textContent: label, className: success ? "primary" : "" });
          b.dataset.testid = `act-confirm-${success ? "yes" : "no"}`;
          b.addEventListener("click", () => guarded(() => act("confirm", { success })));
          box.append(b);
        }
        continue;
      }
      const b = el("button", { textContent: LABELS[a] || a });
      b.dataset.testid = `act-${a}`;
      if (a === "continue" || a === "start_trial") b.className = "primary";
      if (a === "stop_trial") b.className = "danger";
      b.addEventListener("click", () => guarded(() => act(a)));
      box.append(b);
    }
    $("reason-row").hidden = !actions.some((a) => NEEDS_REASON.has(a));
  }

  function describeTrial(step) {
    if (step.kind !== "trial") return "";
    const parts = [`${step.task} · ${step.goal}`];
    if (step.round) parts.push(`round ${step.round}, trial ${step.pair_position === 1 ? "A" : "B"}`);
    if (step.blinded) parts.push("α blind");
    else if (step.alpha_mode === "dial") parts.push(`dial from ${step.alpha}`);
    else parts.push(`α fixed ${step.alpha}`);
    parts.push(step.show_alpha ? "α bar shown" : "α bar hidden");
    if (step.alpha_cap === "agency_cap") parts.push(`agency cap θmax ${(step.theta_max_rad * 180 / Math.PI).toFixed(0)}°`);
    if (step.goal_source === "inferred") parts.push(`goal inferred among ${step.goal_candidates.join(", ")}`);
    if (step.repeatable) parts.push("repeatable");
    if (step.data_collection) parts.push("recorded");
    return parts.join(" · ");
  }

  // RQ4 live: each rated trial's mean θd (x, 0–90°) against its mean SoA score (y, 1–5).
  function drawAgency(agency) {
    const NS = "http://www.w3.org/2000/svg", W = 240, H = 150, pad = 18;
    const svg = $("s-rq4");
    const points = agency ? agency.points : [];
    const key = JSON.stringify(agency);
    if (svg.dataset.key === key) return;
    svg.dataset.key = key;
    svg.innerHTML = "";
    const add = (tag, attrs, text) => {
      const e = document.createElementNS(NS, tag);
      for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
      if (text) e.textContent = text;
      svg.append(e);
      return e;
    };
    add("rect", { x: pad, y: 2, width: W - pad - 2, height: H - pad - 2, fill: "none", stroke: "#bbb" });
    add("text", { x: W / 2, y: H - 3, "font-size": 9, "text-anchor": "middle" }, "mean θd (°)");
    add("text", { x: 2, y: 10, "font-size": 9 }, "SoA");
    for (const p of points) {
      if (p.theta_d_mean_rad === null) continue;
      const deg = p.theta_d_mean_rad * 180 / Math.PI;
      const cx = pad + (W - pad - 2) * Math.min(deg / 90, 1);
      const cy = 2 + (H - pad - 2) * (1 - (p.soa_mean - 1) / 4);
      const dot = add("circle", { cx: cx.toFixed(1), cy: cy.toFixed(1), r: 3.5, fill: "#2471a3" });
      dot.dataset.testid = "rq4-point";
      add("title", {}, `trial ${p.trial_id}: θd ${deg.toFixed(1)}°, SoA ${p.soa_mean.toFixed(2)}`);
    }
    const hidden = agency ? agency.hidden : 0;
    $("s-rq4-note").textContent = `${points.length} rated trial(s) shown` +
      (hidden ? `; ${hidden} perception-test trial(s) hidden while α is blind` : "");
  }

  function render() {
    const card = $("session");
    if (!view) { card.hidden = true; return; }
    card.hidden = false;
    $("s-title").textContent = `Session ${view.id} · participant ${view.participant_code}`;
    $("s-progress").textContent = view.status === "completed" ? "completed"
      : `step ${view.step_number} of ${view.steps_total} · ${view.phase_title}` +
        (view.attempt > 1 ? ` · attempt ${view.attempt}` : "") + (view.paused ? " · PAUSED" : "");
    $("s-stage").textContent = view.stage;
    $("s-stage").className = "badge stage-" + view.stage;
    const g = view.guidance;
    $("s-headline").textContent = g.headline;
    const step = view.step;
    $("s-step").textContent = step ? step.title : "";
    $("s-trial").textContent = step ? describeTrial(step) : "";
    $("s-script").hidden = !(g.script);
    $("s-script-text").textContent = g.script || "";
    $("s-placement").textContent = g.placement || "";
    $("s-proposal").textContent = g.proposal || "";
    $("s-blind").textContent = view.unblinded ? "α unblinded for the experimenter" : "";
    const dial = view.dial_start_problem;
    $("s-dial").textContent = dial ? dial.charAt(0).toUpperCase() + dial.slice(1) : "";
    $("s-dial").hidden = !dial;
    drawAgency(view.agency);
    // The record of a trial these questions rate is not whole: say what, offer the re-run.
    const record = view.record_check && !view.record_check.whole ? view.record_check.problem : "";
    $("s-record").textContent = record ? `Record not whole: ${record}` : "";
    $("s-record").hidden = !record;
    const actions = [...view.actions];
    if (dial && actions.includes("start_trial")) actions.push("start_trial_override");
    actionButtons(actions);
    const t = view.tablet;
    const screen = t.screen ? ` · screen ${t.screen.answered + (t.screen.waiting_for ? 1 : 0)} of ${t.screen.total}` +
      (t.screen.waiting_for ? ` (waiting for "${t.screen.waiting_for}")` : "") : "";
    $("tablet-status").textContent = !t.paired ? "not paired"
      : `paired · last seen ${t.last_seen_s === null ? "never" : t.last_seen_s + " s ago"}${screen}`;
    const outlineKey = `${view.id}:${view.revision}`;
    if (rendered.outline === outlineKey) return;
    rendered.outline = outlineKey;
    const outline = $("outline");
    outline.innerHTML = "";
    for (const s of view.outline) {
      const li = el("li", { textContent: s.title, className: "step-" + s.state });
      if (s.state === "current") li.setAttribute("aria-current", "step");
      outline.append(li);
    }
    const current = outline.querySelector(".step-current");
    if (current && $("outline-box").dataset.follow !== "off") current.scrollIntoView({ block: "nearest" });
    const log = $("s-events");
    log.innerHTML = "";
    for (const e of view.events.slice(0, 12)) {
      const d = e.detail || {};
      const what = e.kind === "deviation" ? `DEVIATION ${d.deviation}` : (d.action || e.kind);
      const why = d.reason ? ` — ${d.reason}` : "";
      log.append(el("li", { textContent: `${new Date(e.at).toLocaleTimeString()} ${what} ${d.step || ""}${why}` }));
    }
  }

  async function refreshSession() {
    if (!sessionId) { render(); return; }
    try {
      view = await api("GET", `/api/sessions/${sessionId}`);
    } catch (err) {
      if (err.status === 404) { sessionId = null; localStorage.removeItem(STORAGE_KEY); view = null; }
      throw err;
    }
    render();
  }

  $("pair").addEventListener("click", () => guarded(async () => {
    const res = await api("POST", `/api/sessions/${sessionId}/tablet`);
    $("qr").innerHTML = res.qr_svg;
    const link = el("a", { href: res.url, textContent: res.url, target: "_blank", rel: "noopener" });
    link.dataset.testid = "pair-link";
    $("pair-url").innerHTML = "";
    $("pair-url").append(link);
    say(res.warning || "scan the code with the tablet (a new code replaces the old one)", !res.warning);
    await refreshSession();
  }));

  $("close-session").addEventListener("click", () => {
    sessionId = null; view = null; localStorage.removeItem(STORAGE_KEY); render();
  });

  window.soaStudy = { view: () => view, open: openSession };

  window.SoaApi.ready.then(async () => {
    await guarded(refreshParticipants);
    if (sessionId) await guarded(refreshSession);
    setInterval(() => { if (!busy && sessionId) refreshSession().catch(() => {}); }, 1000);
    setInterval(() => { refreshParticipants().catch(() => {}); }, 5000);
  });
})();
