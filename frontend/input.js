// Reads the joystick (Gamepad API) and the keyboard, and sends the participant's input
// over the input WebSocket at the page's frame rate. Shared by the experimenter panel
// and the bare driving page.
//
// Facts this relies on: Chromium only updates gamepads when navigator.getGamepads() is
// polled; a pad appears only after its first button press or move; a hidden tab gets no
// gamepad data and its timers are throttled to about once a second, so input stops, goes
// stale on the server after 100 ms, and the arm stops. The page says so when hidden.
// Input is polled and sent on a 60 Hz timer rather than on animation frames: the 3D view
// in the same page can make frames slow, and a slow frame must not starve the input.
//
// The dial: the keyboard's [ and ] (and a joystick axis mapped as a relative encoder) step
// the page's own alpha, a relative dial; a throttle axis mapped as absolute *is* alpha.
// Every trial starts its dial at the trial's initial alpha: the live state carries the
// server's newest dial reset (`dial.epoch`, `dial.alpha`); a relative dial jumps there, and
// each input says which reset it has applied (`dial_epoch`) and what kind of dial it reads
// (`dial`). An absolute knob must be brought there by hand (the panel says so).
//
// Keys that drive belong to the arm, never to a control or a frame: they are taken at the
// window in the capture phase (before any element sees them) and their default actions
// (a focused button's press, a radio's or a select's change, scrolling) are cancelled,
// except in a field the experimenter types in. A clicked button, link, radio or checkbox
// gives the focus back, and so does a frame (the 3D view): a click into it would move the
// keyboard focus into the frame's own page, where the keys never reach this one.
"use strict";

const SoaInput = (() => {
  const DEFAULT_MAPPING = {
    // Logitech Extreme 3D Pro in Chromium on Linux: 0 = x, 1 = y, 2 = twist, 3 = throttle.
    x_axis: 0, y_axis: 1, twist_axis: 2, dial_axis: 3, grasp_button: 0,
    invert_x: false, invert_y: true, invert_twist: false, invert_dial: true,
    dial_kind: "absolute",
  };
  const KEY_AXES = {
    ArrowUp: ["y", 1], w: ["y", 1], ArrowDown: ["y", -1], s: ["y", -1],
    ArrowLeft: ["x", -1], a: ["x", -1], ArrowRight: ["x", 1], d: ["x", 1],
    q: ["twist", 1], e: ["twist", -1],
  };
  const ALPHA_KEYS = { "]": 1, "[": -1 };
  // Inputs that take typed text (or numbers): there, every key is the experimenter's.
  const TYPED_INPUTS = new Set(["text", "number", "password", "search", "email", "url", "tel"]);
  const ALPHA_STEP = 0.05;
  const SEND_PERIOD_MS = 1000 / 60;

  function detectOs() {
    const p = (navigator.userAgentData && navigator.userAgentData.platform) || navigator.platform || "";
    if (/win/i.test(p)) return "windows";
    if (/mac/i.test(p)) return "macos";
    return "linux";
  }

  const clamp = (v, lo, hi) => Math.min(hi, Math.max(lo, v));

  // Whether keys on `el` are the experimenter's typing rather than driving: a text field,
  // or a select while it is operated (a select gives the focus back once it has changed).
  function typingIn(el) {
    if (!el || !el.tagName) return false;
    if (el.isContentEditable || el.tagName === "TEXTAREA" || el.tagName === "SELECT") return true;
    return el.tagName === "INPUT" && TYPED_INPUTS.has((el.type || "text").toLowerCase());
  }

  // Give the keyboard focus back to the page after a pointer click on a control that is not
  // typed in, and after a select's change; a frame that took the focus gives it back at once.
  function keepKeyboardFocus() {
    document.addEventListener("click", (ev) => {
      const el = ev.target && ev.target.closest
        ? ev.target.closest("button, a, summary, input[type=radio], input[type=checkbox]") : null;
      if (el && document.activeElement === el) el.blur();
    });
    document.addEventListener("change", (ev) => {
      if (ev.target && ev.target.tagName === "SELECT") ev.target.blur();
    });
    window.addEventListener("blur", () => setTimeout(() => {
      const el = document.activeElement;
      if (el && (el.tagName === "IFRAME" || el.tagName === "FRAME")) {
        el.blur();
        window.focus();
      }
    }, 0));
  }

  class Driver {
    constructor({ wsUrl, name, onState, onLease, onStatus, onError }) {
      this.wsUrl = wsUrl;
      this.name = name || "page";
      this.onState = onState || (() => {});
      this.onLease = onLease || (() => {});
      this.onStatus = onStatus || (() => {});
      this.onError = onError || (() => {});
      this.held = new Set();
      this.alpha = 0.5;
      // The newest dial reset this page applied (null before the first live state).
      this.dialEpoch = null;
      this.dialKind = "relative";
      this.lastDialAxis = null;
      this.mappings = {};
      this.os = detectOs();
      this.isDriver = false;
      this.last = null;
      this.ws = null;
      this.sent = 0;
      this._frame = this._frame.bind(this);
    }

    start() {
      this._connect();
      window.addEventListener("keydown", (ev) => this._key(ev, true), { capture: true });
      window.addEventListener("keyup", (ev) => this._key(ev, false), { capture: true });
      keepKeyboardFocus();
      window.addEventListener("blur", () => this.held.clear());
      window.addEventListener("gamepadconnected", () => this.onStatus(this.status()));
      window.addEventListener("gamepaddisconnected", () => this.onStatus(this.status()));
      document.addEventListener("visibilitychange", () => this.onStatus(this.status()));
      setInterval(this._frame, SEND_PERIOD_MS);
    }

    setMappings(list) {
      this.mappings = {};
      for (const m of list) this.mappings[m.gamepad_id + "|" + m.os] = m;
    }

    mappingFor(pad) {
      return this.mappings[pad.id + "|" + this.os] || { ...DEFAULT_MAPPING, gamepad_id: pad.id, os: this.os };
    }

    gamepad() {
      const pads = navigator.getGamepads ? Array.from(navigator.getGamepads()).filter(Boolean) : [];
      return pads.length ? pads[0] : null;
    }

    status() {
      const pad = this.gamepad();
      return {
        visible: document.visibilityState === "visible",
        gamepad: pad ? pad.id : null,
        connected: !!(this.ws && this.ws.readyState === WebSocket.OPEN),
        driver: this.isDriver,
        os: this.os,
      };
    }

    claim(force) { this._send({ type: "claim", force: !!force }); }
    release() { this._send({ type: "release" }); }

    _connect() {
      const url = this.wsUrl + (this.wsUrl.includes("?") ? "&" : "?") + "name=" + encodeURIComponent(this.name);
      const ws = new WebSocket(url);
      this.ws = ws;
      ws.onmessage = (ev) => {
        const msg = JSON.parse(ev.data);
        if (msg.type === "state") { this._applyDialReset(msg.dial); this.onState(msg); }
        else if (msg.type === "lease") { this.isDriver = msg.driver; this.onLease(msg); this.onStatus(this.status()); }
        else if (msg.type === "error") this.onError(msg.error);
      };
      ws.onopen = () => this.onStatus(this.status());
      ws.onclose = () => {
        this.isDriver = false;
        this.onStatus(this.status());
        setTimeout(() => this._connect(), 1000);
      };
    }

    // A new reset puts a relative dial at the trial's initial alpha; an absolute knob stays
    // where it is (the person must turn it there).
    _applyDialReset(dial) {
      if (!dial || dial.alpha === null || dial.alpha === undefined) return;
      if (this.dialEpoch !== null && dial.epoch <= this.dialEpoch) return;
      if (this.dialKind !== "absolute") this.alpha = dial.alpha;
      this.dialEpoch = dial.epoch;
    }

    _send(obj) {
      if (this.ws && this.ws.readyState === WebSocket.OPEN) this.ws.send(JSON.stringify(obj));
    }

    _key(ev, down) {
      const key = ev.key.length === 1 ? ev.key.toLowerCase() : ev.key;
      if (!down) this.held.delete(key);  // a release always counts: no key stays held
      if (typingIn(ev.target)) return;
      if (key in ALPHA_KEYS) {
        if (down) this.alpha = clamp(Math.round((this.alpha + ALPHA_KEYS[key] * ALPHA_STEP) * 1e6) / 1e6, 0, 1);
        ev.preventDefault();
      } else if (key in KEY_AXES || key === " ") {
        if (down) this.held.add(key);
        ev.preventDefault();
      }
    }

    // The input this frame: keyboard and joystick add up (each axis clamped to [-1, 1]).
    read() {
      const out = { x: 0, y: 0, twist: 0, grasp: this.held.has(" "), alpha: this.alpha };
      for (const key of this.held) {
        if (key in KEY_AXES) { const [axis, v] = KEY_AXES[key]; out[axis] += v; }
      }
      const pad = this.gamepad();
      let raw = null;
      let dialKind = "relative";
      if (pad) {
        const m = this.mappingFor(pad);
        const ax = (i, inv) => (i === null || i === undefined || i >= pad.axes.length) ? 0 : (inv ? -1 : 1) * (pad.axes[i] || 0);
        out.x += ax(m.x_axis, m.invert_x);
        out.y += ax(m.y_axis, m.invert_y);
        out.twist += ax(m.twist_axis, m.invert_twist);
        const b = pad.buttons[m.grasp_button];
        out.grasp = out.grasp || !!(b && b.pressed);
        if (m.dial_axis !== null && m.dial_axis !== undefined && m.dial_axis < pad.axes.length) {
          const position = clamp((ax(m.dial_axis, m.invert_dial) + 1) / 2, 0, 1);
          if (m.dial_kind === "relative") {
            // An encoder: its movement steps alpha, from wherever the trial's reset put it.
            if (this.lastDialAxis !== null) this.alpha = clamp(this.alpha + position - this.lastDialAxis, 0, 1);
            this.lastDialAxis = position;
          } else {
            this.alpha = position;
            dialKind = "absolute";
          }
          out.alpha = this.alpha;
        }
        raw = { id: pad.id, axes: Array.from(pad.axes), buttons: pad.buttons.map((bb) => bb.pressed) };
      }
      for (const k of ["x", "y", "twist"]) out[k] = clamp(Number.isFinite(out[k]) ? out[k] : 0, -1, 1);
      out.alpha = clamp(Number.isFinite(out.alpha) ? out.alpha : 0.5, 0, 1);
      this.dialKind = dialKind;
      out.dial = dialKind;
      if (this.dialEpoch !== null) out.dial_epoch = this.dialEpoch;
      return { input: out, raw };
    }

    _frame() {
      const { input, raw } = this.read();
      this.last = { input, raw };
      if (this.isDriver && document.visibilityState === "visible") {
        this._send({ type: "input", ...input });
        this.sent += 1;
      }
    }
  }

  return { Driver, DEFAULT_MAPPING, detectOs, typingIn };
})();
