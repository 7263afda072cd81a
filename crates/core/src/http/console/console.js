// The lab console: live view, camera and projector controls; the scan
// panel (scan.js) and the results view (results.js) are modules of their
// own. It calls the daemon's own API (docs/http-api.md) like any other
// client; the page's Content-Security-Policy allows these files and
// nothing inline.

import { startScanPanel } from "./scan.js";
import { startResults } from "./results.js";

/** How often the live view asks for a frame while nothing holds the camera. */
const LIVE_PERIOD_MS = 250;
/** How often it asks again while a scan holds the camera. */
const BUSY_PERIOD_MS = 1000;
/** How far back the focus plot reaches: long enough to turn a focus ring through its peak. */
const FOCUS_WINDOW_MS = 30000;

const $ = (id) => document.getElementById(id);

/** An API answer: its status and its JSON body (null for none). */
async function api(method, path, body) {
  const init = { method, credentials: "same-origin", headers: {} };
  if (method !== "GET") {
    // The daemon requires the JSON content type on every POST, even an
    // empty one: that is what a foreign page cannot send without asking.
    init.headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body ?? {});
  }
  const response = await fetch(path, init);
  const text = await response.text();
  return { status: response.status, body: text ? JSON.parse(text) : null };
}

function errorMessage(answer) {
  return answer.body?.error?.message ?? `HTTP ${answer.status}`;
}

const milliseconds = (s) => {
  const ms = 1000 * s;
  return ms >= 100 ? ms.toFixed(0) : ms.toPrecision(3);
};

const percent = (f) => `${(100 * f).toFixed(f > 0 && f < 0.001 ? 3 : 1)} %`;

// --- Camera controls -------------------------------------------------------

const live = {
  running: true,
  /** Whether a frame is being taken (see `takeLiveFrame`). */
  taking: false,
  bestFocus: 0,
  /** The focus figures of the last FOCUS_WINDOW_MS: { t (ms), seq, focus }. */
  focusHistory: [],
  /** Counts changes of exposure or gain: a frame asked for before the latest counts no focus. */
  settings: 0,
  timer: null,
};

function exposureSeconds() {
  const ms = Number($("exposure-ms").value);
  return Number.isFinite(ms) && ms > 0 ? ms / 1000 : 0.01;
}

function gain() {
  const g = Number($("gain").value);
  return Number.isFinite(g) && g > 0 ? g : 1;
}

/** Focus figures are comparable at one exposure and gain only: start afresh. */
function forgetFocus() {
  live.bestFocus = 0;
  live.focusHistory = [];
  live.settings += 1;
}

function setExposureMs(ms, from) {
  if (from !== "number") $("exposure-ms").value = Number(ms.toPrecision(3));
  if (from !== "slider") $("exposure-slider").value = Math.log10(ms);
  forgetFocus();
}

function wireCameraControls() {
  $("exposure-ms").addEventListener("change", () => setExposureMs(Number($("exposure-ms").value), "number"));
  $("exposure-slider").addEventListener("input", () => setExposureMs(10 ** Number($("exposure-slider").value), "slider"));
  $("gain").addEventListener("change", forgetFocus);
  $("show-roi").addEventListener("change", () => $("live-outline").classList.toggle("off", !$("show-roi").checked));
  $("live-toggle").addEventListener("click", () => {
    live.running = !live.running;
    $("live-toggle").setAttribute("aria-pressed", String(live.running));
    $("live-toggle").textContent = live.running ? "Pause live view" : "Resume live view";
    if (live.running) scheduleLive(0);
    else showLiveStatus("Paused", "");
  });
}

// --- Live view ---------------------------------------------------------------

function showLiveStatus(text, kind) {
  const el = $("live-status");
  el.textContent = text;
  el.className = `live-status ${kind}`;
  // The picture shown is no longer the camera's present one.
  $("live-image").parentElement.classList.toggle("stale", kind !== "");
}

function scheduleLive(delayMs) {
  clearTimeout(live.timer);
  live.timer = setTimeout(takeLiveFrame, delayMs);
}

/**
 * One live frame at a time: a second taker would replace the frame the
 * first is about to fetch (a 404 the browser logs). A timer that fires
 * while one is under way does nothing; that one schedules the next.
 */
async function takeLiveFrame() {
  if (!live.running || live.taking) return;
  live.taking = true;
  try {
    await takeOneLiveFrame();
  } finally {
    live.taking = false;
  }
}

async function takeOneLiveFrame() {
  const started = performance.now();
  const settings = live.settings;
  let answer;
  try {
    answer = await api("POST", "/v1/live/frame", {
      exposure_s: exposureSeconds(),
      gain: gain(),
      overlays: $("overlays").checked,
    });
  } catch (e) {
    showLiveStatus(`The daemon does not answer (${e.message})`, "error");
    return scheduleLive(BUSY_PERIOD_MS);
  }
  if (answer.status === 409) {
    showLiveStatus(`Camera in use: ${errorMessage(answer)}`, "busy");
    await waitForCamera();
    return scheduleLive(0);
  }
  if (answer.status !== 200) {
    showLiveStatus(`Live view stopped: ${errorMessage(answer)}`, "error");
    return scheduleLive(BUSY_PERIOD_MS);
  }
  const frame = answer.body;
  const image = $("live-image");
  image.src = frame.image;
  try {
    await image.decode();
  } catch {
    // A newer frame replaced this one before it was fetched: take the next.
    return scheduleLive(0);
  }
  const latency = performance.now() - started;
  showFrame(frame, latency, settings === live.settings);
  scheduleLive(Math.max(0, LIVE_PERIOD_MS - latency));
}

/**
 * While a capture holds the rig, ask the health check (which never
 * refuses) rather than the camera, and say whose the camera is.
 */
async function waitForCamera() {
  for (;;) {
    const health = await api("GET", "/healthz").catch(() => null);
    const capture = health?.body?.capture;
    if (health && !capture) return;
    if (capture) showLiveStatus(`Camera in use by capture ${capture}: the live view resumes when it ends`, "busy");
    await new Promise((resolve) => setTimeout(resolve, BUSY_PERIOD_MS));
  }
}

/** Show `frame`; its focus figure counts where `current` (taken at the present settings). */
function showFrame(frame, latencyMs, current) {
  const { stats } = frame;
  const image = $("live-image");
  image.width = stats.width;
  image.height = stats.height;
  // For the browser test and for anyone inspecting the page.
  image.dataset.seq = frame.seq;
  image.dataset.saturatedFraction = stats.saturated_fraction;
  image.dataset.mean = stats.mean;
  image.dataset.gain = frame.gain;
  image.dataset.focus = stats.focus;
  image.dataset.latencyMs = latencyMs.toFixed(1);
  showLiveStatus(`Live · frame ${frame.seq} · ${milliseconds(frame.exposure_s)} ms`, "");

  const outline = $("live-outline");
  outline.setAttribute("viewBox", `0 0 ${stats.width} ${stats.height}`);
  outline.setAttribute("preserveAspectRatio", "none");
  const roi = $("outline-roi");
  for (const key of ["x", "y", "width", "height"]) roi.setAttribute(key, frame.roi_in_frame[key]);
  showPatternRegion(frame.pattern_region_in_frame);

  if (current) live.bestFocus = Math.max(live.bestFocus, stats.focus);
  $("stat-mean").textContent = percent(stats.mean);
  $("stat-saturated").textContent = percent(stats.saturated_fraction);
  $("stat-under").textContent = percent(stats.underexposed_fraction);
  $("stat-focus").textContent = stats.focus.toExponential(3);
  $("stat-focus-best").textContent = live.bestFocus.toExponential(3);
  $("stat-gain").textContent = `${frame.gain}×`;
  $("stat-latency").textContent = `${latencyMs.toFixed(0)} ms`;
  drawHistogram(stats.histogram);
  if (current) recordFocus(frame.seq, stats.focus);
}

/** The pattern region's outline, where the rig knows where it lands. */
function showPatternRegion(corners) {
  const outline = $("outline-pattern");
  if (!corners) {
    outline.removeAttribute("points");
    $("pattern-legend").textContent = "pattern region: not known on this rig (no projector-to-camera calibration; show the region outline aid and look)";
    return;
  }
  outline.setAttribute("points", corners.map(([x, y]) => `${x},${y}`).join(" "));
  $("pattern-legend").textContent = "pattern region as the camera sees it";
}

function recordFocus(seq, focus) {
  const now = performance.now();
  live.focusHistory.push({ t: now, seq, focus });
  while (live.focusHistory[0].t < now - FOCUS_WINDOW_MS) live.focusHistory.shift();
  drawFocusPlot(now);
}

/** The focus figure against time, newest at the right, from zero to the window's peak. */
function drawFocusPlot(now) {
  const canvas = $("focus-plot");
  const points = live.focusHistory;
  // What is plotted, for the browser test and anyone inspecting the page.
  canvas.dataset.points = JSON.stringify(points.map(({ seq, focus }) => [seq, focus]));
  const ctx = canvas.getContext("2d");
  const { width, height } = canvas;
  ctx.clearRect(0, 0, width, height);
  const peak = Math.max(...points.map((p) => p.focus));
  if (!(peak > 0)) return;
  const x = (t) => width - ((now - t) / FOCUS_WINDOW_MS) * width;
  const y = (f) => height - 4 - (f / peak) * (height - 18);
  ctx.strokeStyle = "#4fb3ff";
  ctx.lineWidth = 2;
  ctx.beginPath();
  points.forEach((p, i) => (i === 0 ? ctx.moveTo(x(p.t), y(p.focus)) : ctx.lineTo(x(p.t), y(p.focus))));
  ctx.stroke();
  const best = points.reduce((a, b) => (b.focus > a.focus ? b : a));
  ctx.fillStyle = "#ffd23f";
  ctx.beginPath();
  ctx.arc(x(best.t), y(best.focus), 4, 0, 2 * Math.PI);
  ctx.fill();
  ctx.fillStyle = "#a3aab3";
  ctx.font = "12px system-ui, sans-serif";
  ctx.fillText(`peak ${best.focus.toExponential(3)}`, 6, 12);
}

/** Bars on a square-root scale, so a few clipped pixels still show. */
function drawHistogram(counts) {
  const canvas = $("histogram");
  const ctx = canvas.getContext("2d");
  const { width, height } = canvas;
  ctx.clearRect(0, 0, width, height);
  const peak = Math.sqrt(Math.max(1, ...counts));
  const barWidth = width / counts.length;
  counts.forEach((count, i) => {
    const barHeight = (Math.sqrt(count) / peak) * (height - 4);
    const last = i === counts.length - 1;
    ctx.fillStyle = last && count > 0 ? "#ff0000" : i === 0 && count > 0 ? "#005aff" : "#c9d1d9";
    ctx.fillRect(i * barWidth, height - barHeight, Math.max(1, barWidth - 1), barHeight);
  });
}

// --- Projector ---------------------------------------------------------------

async function showOnProjector(what, label) {
  const status = $("projector-status");
  const answer = await api("POST", "/v1/projector", what);
  if (answer.status === 204) {
    status.textContent = `Showing ${label}`;
    status.className = "note";
  } else {
    status.textContent = `Not shown: ${errorMessage(answer)}`;
    status.className = "note error";
  }
}

function wireProjectorControls() {
  $("show-pattern").addEventListener("click", () => {
    const id = $("pattern-id").value.trim();
    showOnProjector({ pattern: id }, `pattern ${id}`);
  });
  $("pattern-id").addEventListener("keydown", (e) => {
    if (e.key === "Enter") $("show-pattern").click();
  });
  for (const button of document.querySelectorAll("button.aid")) {
    button.addEventListener("click", () => showOnProjector({ aid: button.dataset.aid }, button.textContent.toLowerCase()));
  }
}

// --- Start-up and login --------------------------------------------------------

async function describeRig() {
  const health = await api("GET", "/healthz");
  const rig = health.body?.rig;
  if (!rig) return;
  $("rig-status").textContent = `${rig.description}${rig.simulated ? " (simulated)" : ""} · version ${health.body.version}`;
  const range = rig.exposure_range_s;
  if (range) {
    $("exposure-ms").min = 1000 * range[0];
    $("exposure-ms").max = Math.min(2000, 1000 * range[1]);
  }
  const gainRange = rig.gain_range;
  if (gainRange) {
    $("gain").min = gainRange[0];
    $("gain").max = gainRange[1];
  }
  $("gain").value = rig.gain;
  $("gain-note").textContent = `${gainRange ? `${gainRange[0]}–${gainRange[1]}; ` : ""}scans use camera.gain = ${rig.gain}`;
}

/** Whether the guarded API answers this page (a token may be configured). */
async function loggedIn() {
  const answer = await api("GET", "/v1/sessions");
  return answer.status !== 401;
}

/** The live view, and the scan panel (which follows a running capture). */
async function startFollowing() {
  const health = (await api("GET", "/healthz")).body;
  scheduleLive(0);
  startResults(api, errorMessage);
  await startScanPanel({ api, errorMessage, milliseconds }, health);
}

function askForLogin() {
  $("console").hidden = true;
  $("login").hidden = false;
  $("login-token").focus();
  $("login").addEventListener("submit", async (e) => {
    e.preventDefault();
    const answer = await api("POST", "/v1/login", { token: $("login-token").value });
    if (answer.status === 204) {
      $("login").hidden = true;
      $("console").hidden = false;
      startFollowing();
    } else {
      $("login-error").textContent = errorMessage(answer);
    }
  });
}

async function start() {
  wireCameraControls();
  wireProjectorControls();
  setExposureMs(1000 * exposureSeconds(), "number");
  await describeRig();
  if (await loggedIn()) startFollowing();
  else askForLogin();
}

start();
