// The console's scan panel: start a reference or material scan with the
// daemon's defaults shown, follow a job's event stream (capture progress,
// the latest frame, the estimator's iterations plotted), cancel, resume.
// Loaded by console.js, which hands it the page's API helpers.

/** How often the thumbnail of the capture's latest frame is fetched at most. */
const THUMBNAIL_PERIOD_MS = 500;

/** Line colours of the estimation plot, per colour channel. */
const CHANNEL_COLOURS = { Y: "#e6e8eb", R: "#ff7b72", G: "#7ee787", B: "#79c0ff" };

/** Session states a resume can continue (docs/http-api.md). */
const RESUMABLE = new Set(["interrupted", "failed", "cancelled"]);

const $ = (id) => document.getElementById(id);

/** The page's helpers (console.js): `api`, `errorMessage`, `milliseconds`. */
let page;

/** The job the panel follows, its event stream, and its estimator's trace. */
const scan = {
  id: null,
  events: null,
  /** One series per fit, in order: {channel, stage, points: [[iteration, objective]]}. */
  series: [],
  thumbnailAt: 0,
  thumbnailLoading: false,
  /** The daemon's defaults for the estimator's fields (`GET /healthz`). */
  defaults: {},
  /** The daemon's default bracket mode, `fixed` or `adaptive`. */
  bracket: null,
};

// --- Starting ------------------------------------------------------------------

/** Fill the settings with the daemon's defaults and say which they are. */
function showDefaults(defaults) {
  if (!defaults) return;
  scan.defaults = defaults.estimator ?? {};
  for (const field of document.querySelectorAll("[data-setting]")) {
    const value = scan.defaults[field.dataset.setting];
    if (value === undefined) continue;
    field.value = String(value);
    document.querySelector(`[data-default-of="${field.dataset.setting}"]`).textContent = `default ${value}`;
  }
  if (defaults.bracket) {
    scan.bracket = defaults.bracket;
    $("scan-bracket").value = defaults.bracket;
    document.querySelector('[data-default-of="bracket"]').textContent = `default ${defaults.bracket}`;
  }
  const bracket = (defaults.exposures_s ?? []).map((s) => `${page.milliseconds(s)} ms`).join(", ");
  const settle = defaults.settle_s ? `${page.milliseconds(defaults.settle_s)} ms` : "none";
  $("scan-defaults").textContent =
    `Fixed bracket ${bracket} (a material scan takes its fixed reference's); settle time ${settle}: the daemon's configuration.`;
}

/** The capture fields every capture request shares, where they differ from the defaults. */
function captureRequest() {
  const body = {};
  const label = $("scan-label").value.trim();
  if (label) body.label = label;
  if ($("scan-bracket").value !== scan.bracket) body.bracket = $("scan-bracket").value;
  return body;
}

/** The estimator fields that differ from the defaults: what the request must name. */
function estimatorRequest() {
  const request = {};
  for (const field of document.querySelectorAll("[data-setting]")) {
    const key = field.dataset.setting;
    const value = field.type === "number" ? Number(field.value) : field.value;
    if (field.value !== "" && value !== scan.defaults[key]) request[key] = value;
  }
  return request;
}

/** The stored sessions, newest first: references to choose, captures to resume. */
async function listSessions() {
  const answer = await page.api("GET", "/v1/sessions");
  const sessions = answer.body?.sessions ?? [];
  const name = (s) => (s.label ? `${s.id} · ${s.label}` : s.id);
  const references = sessions.filter((s) => s.kind === "reference" && s.status.state === "completed");
  fillSelect($("scan-reference"), "newest compatible", references.map((s) => [s.id, name(s)]));
  const unfinished = sessions.filter((s) => RESUMABLE.has(s.status.state));
  fillSelect(
    $("resume-session"),
    "no unfinished session",
    // What decides a resume first: how it ended and how far it got.
    unfinished.map((s) => [s.id, `${s.status.state} at ${s.frames_recorded ?? "?"} of ${s.frames_planned ?? "?"} frames · ${name(s)}`]),
    unfinished.length > 0,
  );
  updateButtons();
}

/** Replace `select`'s options, keeping the choice where it is still offered. */
function fillSelect(select, none, entries, dropNone = false) {
  const chosen = select.value;
  select.replaceChildren();
  if (!dropNone) select.append(new Option(none, ""));
  for (const [value, text] of entries) select.append(new Option(text, value));
  if (entries.some(([value]) => value === chosen)) select.value = chosen;
}

function running() {
  return scan.id !== null && scan.events !== null;
}

function updateButtons() {
  const busy = running();
  $("cancel-scan").disabled = !busy;
  $("resume-scan").disabled = busy || $("resume-session").value === "";
}

async function start(path, body) {
  const answer = await page.api("POST", path, body);
  if (answer.status === 202) followJob(answer.body.id);
  else $("scan-status").textContent = `Not started: ${page.errorMessage(answer)}`;
}

function startReference() {
  start("/v1/references", captureRequest());
}

function startMaterial() {
  const body = captureRequest();
  if ($("scan-reference").value) body.reference = $("scan-reference").value;
  if (!$("scan-estimate").checked) body.estimate = false;
  const estimator = estimatorRequest();
  if (Object.keys(estimator).length > 0) body.estimator = estimator;
  start("/v1/scans", body);
}

function resume() {
  const id = $("resume-session").value;
  if (id) start(`/v1/scans/${encodeURIComponent(id)}/resume`, {});
}

async function cancel() {
  if (!scan.id) return;
  const answer = await page.api("POST", `/v1/scans/${encodeURIComponent(scan.id)}/cancel`);
  if (answer.status !== 202) $("scan-status").textContent = `Not cancelled: ${page.errorMessage(answer)}`;
}

// --- Following a job -------------------------------------------------------------

function showJob(job) {
  const { progress } = job;
  if (job.state === "metering" && progress.metering) {
    showMetering(progress.metering.patterns_done, progress.metering.patterns_total);
    return;
  }
  $("scan-progress").max = Math.max(1, progress.frames_total);
  $("scan-progress").value = progress.frames_done;
  const error = job.error ? `: ${job.error}` : "";
  $("scan-status").textContent = `${job.kind} ${job.id}: ${job.state}, frame ${progress.frames_done} of ${progress.frames_total}${error}`;
  $("scan-status").className = job.state === "failed" || job.state === "cancelled" ? "error" : "";
  $("scan-frame-count").textContent = `${progress.frames_done} of ${progress.frames_total}`;
  if (progress.eta_s == null) $("scan-eta").textContent = "–";
  if (progress.estimation) showEstimation(progress.estimation);
}

function showFrame(frame) {
  $("scan-progress").max = frame.frames_total;
  $("scan-progress").value = frame.frames_done;
  const eta = frame.eta_s == null ? "" : ` · ${Math.ceil(frame.eta_s)} s left`;
  $("scan-status").textContent = `${scan.id}: frame ${frame.frames_done} of ${frame.frames_total} · pattern ${frame.pattern} · ${page.milliseconds(frame.exposure_s)} ms${eta}`;
  $("scan-status").className = "";
  $("scan-pattern").textContent = `${frame.pattern} (${frame.pattern_index} of ${frame.patterns_total})`;
  $("scan-frame-count").textContent = `${frame.frames_done} of ${frame.frames_total}`;
  $("scan-exposure").textContent = `${page.milliseconds(frame.exposure_s)} ms (${frame.exposure_index} of ${frame.exposures})`;
  $("scan-eta").textContent = frame.eta_s == null ? "–" : `${Math.ceil(frame.eta_s)} s`;
  refreshThumbnail();
}

/** The metering pass of an adaptive capture: no frame is kept, no plan is made yet. */
function showMetering(done, total, metering) {
  $("scan-progress").max = Math.max(1, total);
  $("scan-progress").value = done;
  const last = metering ? ` · pattern ${metering.pattern} at ${page.milliseconds(metering.exposure_s)} ms` : "";
  $("scan-status").textContent = `${scan.id}: metering, pattern ${done} of ${total}${last}`;
  $("scan-status").className = "";
  if (metering) $("scan-pattern").textContent = `${metering.pattern} (metering ${done} of ${total})`;
}

/**
 * The capture's latest frame, at most every THUMBNAIL_PERIOD_MS and one
 * request at a time: frames arrive faster than a person can look.
 */
function refreshThumbnail() {
  const now = performance.now();
  if (scan.thumbnailLoading || now - scan.thumbnailAt < THUMBNAIL_PERIOD_MS) return;
  scan.thumbnailAt = now;
  scan.thumbnailLoading = true;
  const image = new Image();
  image.src = `/v1/scans/${encodeURIComponent(scan.id)}/frame?t=${Date.now()}`;
  image
    .decode()
    .then(() => {
      const thumbnail = $("scan-thumbnail");
      thumbnail.src = image.src;
      thumbnail.hidden = false;
      thumbnail.dataset.loaded = String(Number(thumbnail.dataset.loaded ?? 0) + 1);
    })
    // The capture ended (404) before the picture came: keep the last one.
    .catch(() => {})
    .finally(() => {
      scan.thumbnailLoading = false;
    });
}

const STAGE_NAMES = { held_out: "held-out fit", final: "refit" };

/**
 * Add iteration `p` to the plot: to its fit's series, or to a new one when
 * the channel or the fit changes or the iteration count starts again (a fit
 * rerun under a wider bound). The `status` that opens a stream repeats the
 * latest point: that is no new one.
 */
function addPoint(p) {
  const series = scan.series.at(-1);
  const last = series?.points.at(-1);
  if (series && series.channel === p.channel && series.stage === p.stage && last) {
    if (last[0] === p.iteration && last[1] === p.objective) return;
    if (last[0] < p.iteration) {
      series.points.push([p.iteration, p.objective]);
      return;
    }
  }
  scan.series.push({ channel: p.channel, stage: p.stage, points: [[p.iteration, p.objective]] });
}

function showEstimation(p) {
  addPoint(p);
  $("estimation-progress").max = Math.max(1, p.max_iterations);
  $("estimation-progress").value = p.iteration;
  $("estimation-status").textContent =
    `Channel ${p.channel} (${p.channel_index} of ${p.channels}), ${STAGE_NAMES[p.stage] ?? p.stage}: ` +
    `iteration ${p.iteration} of at most ${p.max_iterations} · objective ${p.objective.toPrecision(4)} · ` +
    `residual ${(100 * p.rel_residual).toFixed(2)} %`;
  drawPlot();
}

function resetEstimation() {
  scan.series = [];
  $("estimation-progress").value = 0;
  $("estimation-status").textContent = "Not started";
  drawPlot();
}

/** Follow job `id`'s events (docs/http-api.md) until its `end`. */
function followJob(id) {
  scan.events?.close();
  scan.id = id;
  resetEstimation();
  $("scan-thumbnail").hidden = true;
  $("scan-thumbnail").dataset.loaded = "0";
  const events = new EventSource(`/v1/scans/${encodeURIComponent(id)}/events`);
  scan.events = events;
  updateButtons();
  events.addEventListener("status", (e) => showJob(JSON.parse(e.data)));
  events.addEventListener("frame", (e) => showFrame(JSON.parse(e.data)));
  events.addEventListener("metering", (e) => {
    const metering = JSON.parse(e.data);
    showMetering(metering.pattern_index, metering.patterns_total, metering);
  });
  events.addEventListener("estimation", (e) => showEstimation(JSON.parse(e.data)));
  events.addEventListener("state", (e) => {
    const { state } = JSON.parse(e.data);
    $("scan-status").textContent = `${id}: ${state}`;
    // A scan's held-out fit may have begun during the capture: its points
    // stay on show.
    if (state === "estimating" && scan.series.length === 0) {
      $("estimation-status").textContent = "Estimating: preparing the fit…";
    }
  });
  events.addEventListener("end", (e) => {
    events.close();
    scan.events = null;
    const job = JSON.parse(e.data);
    showJob(job);
    endEstimation(job);
    updateButtons();
    listSessions();
    // The results view lists the sessions anew.
    document.dispatchEvent(new CustomEvent("scatterscan:job-ended"));
  });
}

function endEstimation(job) {
  if (scan.series.length === 0) {
    $("estimation-status").textContent = job.kind === "reference" ? "None for a reference" : `None: the job ended ${job.state}`;
    return;
  }
  const last = job.progress.estimation;
  if (job.state === "completed" && last) {
    // The fit stops when it converges, often well before its limit.
    $("estimation-progress").value = $("estimation-progress").max;
    const iterations = scan.series.reduce((sum, series) => sum + series.points.at(-1)[0], 0);
    const fits = scan.series.length;
    $("estimation-status").textContent =
      `Done: ${iterations} iteration${iterations === 1 ? "" : "s"} in ${fits} fit${fits === 1 ? "" : "s"}, ` +
      `final residual ${(100 * last.rel_residual).toFixed(2)} %`;
  } else {
    $("estimation-status").textContent = `Stopped: the job ended ${job.state}`;
  }
}

// --- The plot ----------------------------------------------------------------------

const SVG = "http://www.w3.org/2000/svg";

function svg(name, attributes, text) {
  const element = document.createElementNS(SVG, name);
  for (const [key, value] of Object.entries(attributes)) element.setAttribute(key, value);
  if (text !== undefined) element.textContent = text;
  return element;
}

/** Objective against iteration, log scale, one line per fit. */
function drawPlot() {
  const plot = $("estimation-plot");
  const [width, height] = [360, 200];
  const box = { left: 54, right: width - 18, top: 10, bottom: height - 30 };
  const all = scan.series.flatMap((series) => series.points);
  plot.replaceChildren();
  plot.dataset.points = String(all.length);
  plot.append(svg("rect", { class: "frame", x: box.left, y: box.top, width: box.right - box.left, height: box.bottom - box.top }));
  if (all.length === 0) {
    plot.append(svg("text", { class: "empty", x: (box.left + box.right) / 2, y: (box.top + box.bottom) / 2 }, "no iterations yet"));
    return;
  }
  const logs = all.map(([, objective]) => Math.log10(Math.max(objective, Number.MIN_VALUE)));
  let [low, high] = [Math.min(...logs), Math.max(...logs)];
  if (high - low < 1e-9) [low, high] = [low - 0.5, high + 0.5];
  const lastIteration = Math.max(1, ...all.map(([iteration]) => iteration));
  const x = (iteration) => box.left + (iteration / lastIteration) * (box.right - box.left);
  const y = (objective) => box.bottom - ((Math.log10(Math.max(objective, Number.MIN_VALUE)) - low) / (high - low)) * (box.bottom - box.top);
  for (const [value, anchor] of [[10 ** high, box.top + 4], [10 ** low, box.bottom]]) {
    plot.append(svg("text", { class: "tick", x: box.left - 4, y: anchor, "text-anchor": "end" }, value.toPrecision(2)));
  }
  plot.append(svg("text", { class: "tick", x: box.left, y: box.bottom + 14, "text-anchor": "middle" }, "0"));
  plot.append(svg("text", { class: "tick", x: box.right, y: box.bottom + 14, "text-anchor": "middle" }, String(lastIteration)));
  plot.append(svg("text", { class: "axis", x: (box.left + box.right) / 2, y: height - 4, "text-anchor": "middle" }, "outer iteration"));
  for (const { channel, stage, points } of scan.series) {
    const colour = CHANNEL_COLOURS[channel] ?? CHANNEL_COLOURS.Y;
    const line = points.map(([iteration, objective]) => `${x(iteration).toFixed(1)},${y(objective).toFixed(1)}`).join(" ");
    plot.append(svg("polyline", { class: `series ${stage}`, points: line, stroke: colour }));
    for (const [iteration, objective] of points) {
      plot.append(svg("circle", { class: "point", cx: x(iteration).toFixed(1), cy: y(objective).toFixed(1), r: 2.5, fill: colour }));
    }
  }
}

// --- Wiring ---------------------------------------------------------------------------

/**
 * Wire the panel, show the daemon's defaults, list the sessions and follow
 * the capture already running, if one is. `helpers`: console.js's `api`,
 * `errorMessage` and `milliseconds`.
 */
export async function startScanPanel(helpers, health) {
  page = helpers;
  $("start-reference").addEventListener("click", startReference);
  $("start-scan").addEventListener("click", startMaterial);
  $("cancel-scan").addEventListener("click", cancel);
  $("resume-scan").addEventListener("click", resume);
  $("resume-session").addEventListener("change", updateButtons);
  showDefaults(health?.defaults);
  drawPlot();
  await listSessions();
  if (health?.capture) followJob(health.capture);
}
