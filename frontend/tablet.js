// The participant's tablet: shows the one question set the server says is current,
// sends the answers, and otherwise waits calmly. It never decides what comes next:
// it polls GET /api/tablet/{session}/screen and renders what it gets.
//
// States (window.soaTablet.state()): "loading", "waiting", "question", "done",
// "unpaired" (no session id or token in the address), "unauthorized" (401/403).

const POLL_INTERVAL_MS = 1000;
const RETRY_MIN_MS = 1000;
const RETRY_MAX_MS = 5000;
/** Consecutive failed polls before the connection notice is shown. */
const POLL_FAILURES_BEFORE_NOTICE = 3;
/** A choice item with at most this many options lists them one under the other. */
const FEW_OPTIONS = 4;
/** How long "Saved" (for the screen before) stays on a new question screen. */
const SAVED_NOTICE_MS = 4000;

const UNPAIRED_TEXT = "This tablet is not paired: scan the QR code on the experimenter's panel.";
const UNAUTHORIZED_TEXT =
  "This tablet's pairing is not valid for this session; ask the experimenter to pair it again.";
const WAITING_TEXT = "Please wait. The experimenter will tell you when to continue.";
const DONE_TEXT = "Thank you!";

const $ = (id) => document.getElementById(id);

/** Session id from /tablet/<id>, token from #token=<token>; null when absent. */
function readPairing() {
  const match = window.location.pathname.match(/\/tablet\/(\d+)\/?$/);
  const params = new URLSearchParams(window.location.hash.replace(/^#/, ""));
  const token = params.get("token");
  if (!match || !token) return null;
  return { sessionId: match[1], token };
}

const pairing = readPairing();

let state = "loading";
/** The question screen on display: {key, hash, instrument, number, total} or null. */
let current = null;
/** The participant's selections for the current screen: item id -> option value. */
let selections = new Map();
/** A save in progress or finished for the current screen: "saving" | "saved" | null. */
let saveState = null;
let pollTimer = null;
let pollInFlight = false;
let pollFailures = 0;
let stopped = false;
let savedNoticeTimer = null;

window.soaTablet = {
  state: () => state,
  screenKey: () => (current ? current.key : null),
};

// --- rendering ------------------------------------------------------------------------

function show(next) {
  state = next;
  const visible = {
    loading: "loading",
    waiting: "waiting",
    question: "question",
    done: "done",
    unpaired: "error",
    unauthorized: "error",
  }[next];
  for (const id of ["loading", "waiting", "question", "done", "error"]) {
    $(id).hidden = id !== visible;
  }
  $("app").dataset.state = next;
  const asking = next === "question";
  $("submit").hidden = !asking;
  $("remaining").hidden = !asking;
  if (!asking) current = null;
  updateBar();
}

/** The bottom bar shows only when it has something to say (or a Submit button). */
function updateBar() {
  const empty = !$("save-status").textContent && $("connection").hidden;
  $("bar").hidden = state !== "question" && empty;
}

function setSaveStatus(text, kind = "") {
  const el = $("save-status");
  el.textContent = text;
  el.className = "save-status" + (kind ? ` ${kind}` : "");
  updateBar();
}

function setConnection(text) {
  const el = $("connection");
  el.textContent = text || "";
  el.hidden = !text;
  updateBar();
}

function showError(next, text) {
  stopped = true;
  clearTimeout(pollTimer);
  setConnection("");
  setSaveStatus("");
  $("error-message").textContent = text;
  show(next);
}

function showWaiting(message) {
  $("waiting-message").textContent = message || WAITING_TEXT;
  show("waiting");
}

function showDone(message) {
  $("done-message").textContent = message || DONE_TEXT;
  show("done");
}

function optionButton(item, option) {
  const button = document.createElement("button");
  button.type = "button";
  button.className = "option";
  button.dataset.testid = `option-${item.id}-${option.value}`;
  button.dataset.item = item.id;
  button.dataset.value = option.value;
  button.setAttribute("aria-pressed", "false");
  if (option.value === "declined") button.classList.add("declined");
  const label = document.createElement("span");
  label.className = "option-label";
  label.textContent = option.label;
  button.append(label);
  button.addEventListener("click", () => select(item.id, option.value));
  return button;
}

function renderItem(item, index) {
  const fieldset = document.createElement("fieldset");
  fieldset.className = `item item-${item.kind}`;
  fieldset.dataset.item = item.id;
  const legend = document.createElement("legend");
  legend.id = `item-text-${index}`;
  legend.textContent = item.text;
  fieldset.append(legend);
  const options = document.createElement("div");
  options.className = item.kind === "likert" ? "options likert" : "options choice";
  if (item.kind !== "likert" && item.options.length <= FEW_OPTIONS) options.classList.add("few");
  options.setAttribute("role", "group");
  options.setAttribute("aria-labelledby", legend.id);
  if (item.kind === "likert") options.style.setProperty("--points", String(item.options.length));
  for (const option of item.options) options.append(optionButton(item, option));
  fieldset.append(options);
  return fieldset;
}

function renderQuestion(screen) {
  const instrument = screen.instrument;
  // Straight on from the screen just saved? (Not a later survey after a wait.)
  const followsSaved = state === "question" && saveState === "saved";
  current = {
    key: screen.key,
    hash: instrument.hash,
    items: instrument.items.map((item) => item.id),
  };
  selections = new Map();
  saveState = null;
  // "Saved" (for the screen before) stays a moment, or until the first choice here.
  clearTimeout(savedNoticeTimer);
  if (followsSaved && $("save-status").classList.contains("saved")) {
    savedNoticeTimer = setTimeout(() => {
      if (saveState === null && $("save-status").classList.contains("saved")) setSaveStatus("");
    }, SAVED_NOTICE_MS);
  } else {
    setSaveStatus("");
  }
  $("title").textContent = instrument.title || "";
  $("prompt").textContent = instrument.prompt || "";
  $("prompt").hidden = !instrument.prompt;
  const items = $("items");
  items.replaceChildren(...instrument.items.map(renderItem));
  show("question");
  updateProgress(screen);
  refreshForm();
  window.scrollTo(0, 0);
}

function updateProgress(screen) {
  const { number, total } = screen;
  $("progress").textContent =
    Number.isInteger(number) && Number.isInteger(total) ? `Screen ${number} of ${total}` : "";
}

/** Reflect selections and the save state on the buttons. */
function refreshForm() {
  if (!current) return;
  const locked = saveState !== null;
  for (const button of $("items").querySelectorAll("button.option")) {
    const pressed = selections.get(button.dataset.item) === button.dataset.value;
    button.setAttribute("aria-pressed", pressed ? "true" : "false");
    button.disabled = locked;
  }
  const unanswered = current.items.filter((id) => !selections.has(id)).length;
  $("submit").disabled = locked || unanswered > 0;
  $("submit").textContent = saveState === "saved" ? "Submitted" : "Submit";
  const remaining = $("remaining");
  if (locked || unanswered === 0) {
    remaining.textContent = "";
  } else if (current.items.length === 1) {
    remaining.textContent = "Choose an answer.";
  } else {
    remaining.textContent =
      unanswered === 1 ? "1 question left to answer." : `${unanswered} questions left to answer.`;
  }
  for (const fieldset of $("items").querySelectorAll("fieldset.item")) {
    fieldset.classList.toggle("answered", selections.has(fieldset.dataset.item));
  }
}

function select(itemId, value) {
  if (!current || saveState !== null) return;
  selections.set(itemId, value);
  setSaveStatus(""); // a new choice: any earlier notice or refusal no longer applies
  refreshForm();
}

// --- server ---------------------------------------------------------------------------

function authHeaders(extra = {}) {
  return { Authorization: `Bearer ${pairing.token}`, ...extra };
}

function apiPath(suffix) {
  return `/api/tablet/${encodeURIComponent(pairing.sessionId)}/${suffix}`;
}

function detailText(data, fallback) {
  const detail = data && data.detail;
  if (typeof detail === "string" && detail) return detail;
  if (Array.isArray(detail)) {
    const parts = detail.map((d) => (d && typeof d.msg === "string" ? d.msg : JSON.stringify(d)));
    if (parts.length) return parts.join("; ");
  }
  if (detail) return JSON.stringify(detail);
  return fallback;
}

async function readJson(response) {
  try {
    return await response.json();
  } catch {
    return null;
  }
}

function schedulePoll(delayMs = POLL_INTERVAL_MS) {
  if (stopped) return;
  clearTimeout(pollTimer);
  pollTimer = setTimeout(poll, delayMs);
}

async function poll() {
  if (stopped) return;
  if (pollInFlight) {
    schedulePoll();
    return;
  }
  pollInFlight = true;
  try {
    const response = await fetch(apiPath("screen"), {
      headers: authHeaders({ Accept: "application/json" }),
      cache: "no-store",
    });
    if (response.status === 401 || response.status === 403) {
      showError("unauthorized", UNAUTHORIZED_TEXT);
      return;
    }
    if (!response.ok) throw new Error(`HTTP ${response.status}`);
    const data = await response.json();
    pollFailures = 0;
    setConnection("");
    applyScreen(data);
  } catch {
    pollFailures += 1;
    if (pollFailures >= POLL_FAILURES_BEFORE_NOTICE) {
      setConnection("Reconnecting…");
    }
  } finally {
    pollInFlight = false;
    schedulePoll();
  }
}

function applyScreen(data) {
  // While answers are being sent, the screen stays as it is: the save's own
  // result decides, and a fresh poll follows it.
  if (saveState === "saving") return;
  switch (data && data.state) {
    case "waiting":
      showWaiting(data.message);
      break;
    case "done":
      showDone(data.message);
      break;
    case "question": {
      const screen = data.screen;
      if (!screen || !screen.instrument || !Array.isArray(screen.instrument.items)) return;
      if (
        state === "question" &&
        current &&
        current.key === screen.key &&
        current.hash === screen.instrument.hash
      ) {
        updateProgress(screen); // same question: keep the participant's selections
      } else {
        renderQuestion(screen);
      }
      break;
    }
    default:
      break; // an unknown state: keep what is on screen
  }
}

function sleep(ms) {
  return new Promise((resolve) => setTimeout(resolve, ms));
}

async function submit(event) {
  event.preventDefault();
  if (!current || saveState !== null) return;
  if (current.items.some((id) => !selections.has(id))) return;
  const key = current.key;
  const body = JSON.stringify({
    screen_key: key,
    instrument_hash: current.hash,
    answers: Object.fromEntries(current.items.map((id) => [id, selections.get(id)])),
  });
  saveState = "saving";
  setSaveStatus("Saving…", "saving");
  refreshForm();
  let delayMs = RETRY_MIN_MS;
  for (;;) {
    if (stopped) return;
    let response = null;
    try {
      response = await fetch(apiPath("answers"), {
        method: "POST",
        headers: authHeaders({ "Content-Type": "application/json", Accept: "application/json" }),
        body,
        cache: "no-store",
      });
    } catch {
      response = null; // network error: retry the same body
    }
    if (response && (response.status === 401 || response.status === 403)) {
      showError("unauthorized", UNAUTHORIZED_TEXT);
      return;
    }
    if (response && response.ok) {
      saveState = "saved";
      setConnection("");
      setSaveStatus("Saved", "saved");
      refreshForm();
      schedulePoll(0);
      return;
    }
    if (response && response.status < 500) {
      // Refused (409 stale screen, 422 bad answers, …): say why, let them try again.
      const data = await readJson(response);
      saveState = null;
      setConnection("");
      setSaveStatus(
        detailText(data, `The answers were not accepted (HTTP ${response.status}).`),
        "error",
      );
      refreshForm();
      schedulePoll(0);
      return;
    }
    setConnection("Saving is taking longer than usual; still trying…");
    await sleep(delayMs);
    delayMs = Math.min(delayMs * 2, RETRY_MAX_MS);
  }
}

// --- start ----------------------------------------------------------------------------

$("answers").addEventListener("submit", submit);
// A new pairing (a fresh #token=…) on the same page is a fresh start.
window.addEventListener("hashchange", () => window.location.reload());

if (pairing === null) {
  showError("unpaired", UNPAIRED_TEXT);
} else {
  poll();
}
