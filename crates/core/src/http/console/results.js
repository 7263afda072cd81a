// The console's results view: a material session's estimate as pictures
// with their scales (results/preview/, written at estimate time), its
// widths and fit figures (results/estimate.json), relit previews where the
// user clicks (GET /v1/sessions/{id}/relight) and downloads. It uses the
// page's API helper; every picture is a file of the daemon's own origin or
// a PNG drawn into a canvas, so the page's CSP needs no exception.

const $ = (id) => document.getElementById(id);

/** Previews in the order a person reads them; the weight maps follow. */
const PREVIEW_ORDER = ["albedo.png", "rho.png", "residual.png", "relit-uniform.png"];

/** What the session's downloads are, by file. */
const DOWNLOADS = [
  ["results/weights.exr", "Weight maps, ρ and residual (OpenEXR)"],
  ["results/estimate.sss", "Estimate for LinSSS (.sss)"],
  ["results/estimate.json", "Widths and fit figures (JSON)"],
];

const results = { api: null, errorMessage: null, session: null, roi: null };

const fileUrl = (id, name) =>
  `/v1/sessions/${encodeURIComponent(id)}/files/${name.split("/").map(encodeURIComponent).join("/")}`;

/** A number for a person: 3 significant digits, no exponent above 1e-3. */
function figure(v) {
  if (!Number.isFinite(v)) return "–";
  if (v !== 0 && Math.abs(v) < 1e-3) return v.toExponential(2);
  return Number(v.toPrecision(3)).toString();
}

const percent = (f) => (Number.isFinite(f) ? `${figure(100 * f)} %` : "–");

/** Linear [0, 1] to the sRGB curve, as the previews encode it. */
function srgb(v) {
  const c = Math.min(1, Math.max(0, v));
  return c <= 0.0031308 ? 12.92 * c : 1.055 * c ** (1 / 2.4) - 0.055;
}

/**
 * A scale bar: values from 0 to `white` along x, each in the grey the
 * preview shows it with (the sRGB curve), with ticks and the unit.
 */
function scaleBar(container, white, unit) {
  container.replaceChildren();
  const bar = document.createElement("canvas");
  bar.className = "scale-bar";
  bar.width = 256;
  bar.height = 12;
  bar.setAttribute("aria-hidden", "true");
  const ctx = bar.getContext("2d");
  for (let x = 0; x < bar.width; x++) {
    const g = Math.round(255 * srgb((x + 0.5) / bar.width));
    ctx.fillStyle = `rgb(${g}, ${g}, ${g})`;
    ctx.fillRect(x, 0, 1, bar.height);
  }
  const ticks = document.createElement("div");
  ticks.className = "scale-ticks";
  for (const f of [0, 0.25, 0.5, 0.75, 1]) {
    const tick = document.createElement("span");
    tick.textContent = f === 1 ? `≥ ${figure(f * white)}` : figure(f * white);
    ticks.append(tick);
  }
  const label = document.createElement("p");
  label.className = "scale-unit";
  label.textContent = unit;
  container.append(bar, ticks, label);
}

// --- Session list ------------------------------------------------------------

async function listSessions() {
  const answer = await results.api("GET", "/v1/sessions");
  const select = $("results-session");
  if (answer.status !== 200) {
    $("results-status").textContent = `Sessions not listed: ${results.errorMessage(answer)}`;
    return;
  }
  const materials = answer.body.sessions.filter((s) => s.kind === "material");
  const keep = select.value;
  select.replaceChildren(
    ...materials.map((s) => {
      const option = document.createElement("option");
      option.value = s.id;
      option.textContent = `${s.label ? `${s.label} · ` : ""}${s.id} (${s.status.state})`;
      return option;
    }),
  );
  if (materials.length === 0) {
    $("results-status").textContent = "No material session yet: scan one to see its results here.";
    $("results-body").hidden = true;
    return;
  }
  // The newest completed scan, unless the user picked one still listed.
  const completed = materials.find((s) => s.status.state === "completed") ?? materials[0];
  select.value = materials.some((s) => s.id === keep) ? keep : completed.id;
  // Shown again even when it is the one shown: a job that just ended may
  // have resumed or estimated it.
  await showSession(select.value);
}

// --- One session's results ---------------------------------------------------

async function showSession(id) {
  results.session = id;
  const status = $("results-status");
  const answer = await results.api("GET", `/v1/sessions/${encodeURIComponent(id)}`);
  if (answer.status !== 200) {
    status.textContent = `Session ${id} not read: ${results.errorMessage(answer)}`;
    $("results-body").hidden = true;
    return;
  }
  const session = answer.body;
  const summary = session.result;
  const files = new Set(session.files);
  if (!summary || !files.has("results/preview/scales.json")) {
    status.textContent = `Session ${id} holds no estimate (${session.manifest.status.state}).`;
    $("results-body").hidden = true;
    return;
  }
  const scalesFile = await fetch(fileUrl(id, "results/preview/scales.json"), { credentials: "same-origin" });
  if (results.session !== id) return; // the user picked another meanwhile
  if (!scalesFile.ok) {
    status.textContent = `Session ${id}: its preview scales are not readable (HTTP ${scalesFile.status}).`;
    $("results-body").hidden = true;
    return;
  }
  const scales = await scalesFile.json();
  results.roi = summary.roi;
  status.textContent = `${id}: estimated from reference ${summary.reference}, ${summary.input} images, ROI ${summary.roi.width}×${summary.roi.height} px at ${figure(summary.pixel_pitch_mm)} mm per pixel`;
  showFigures(summary, "rho.png" in scales);
  showDownloads(id, session.files);
  showPictures(id, scales, summary);
  $("relit-x").max = summary.roi.width - 1;
  $("relit-y").max = summary.roi.height - 1;
  $("relit-x").value = Math.floor(summary.roi.width / 2);
  $("relit-y").value = Math.floor(summary.roi.height / 2);
  $("results-body").hidden = false;
  await relight("uniform");
}

function showFigures(summary, withRho) {
  const rows = summary.channels.map((c) => {
    const row = document.createElement("tr");
    const heldout = c.heldout_rel_rmse == null
      ? "not run"
      : `${percent(c.heldout_rel_rmse)} on ${c.heldout_patterns.length} patterns left out`;
    const cells = [
      c.channel,
      c.sigmas_mm.map(figure).join(", "),
      c.sigmas_px.map(figure).join(", "),
      `${percent(c.rel_residual)} RMS`,
      heldout,
      `${c.iterations} (${c.stop})`,
    ];
    for (const text of cells) {
      const cell = document.createElement("td");
      cell.textContent = text;
      row.append(cell);
    }
    return row;
  });
  $("results-figures").tBodies[0].replaceChildren(...rows);
  $("results-setup").textContent =
    `${summary.gaussians} Gaussians${withRho ? " and a surface reflectance ρ" : ""}; ` +
    `fitted over the ROI and a margin of ${summary.margin_px} px; the held-out check predicts patterns the fit did not see, relative RMS error.`;
}

function showDownloads(id, files) {
  const links = DOWNLOADS.filter(([name]) => files.includes(name)).map(([name, what]) => [fileUrl(id, name), what, name.split("/").pop()]);
  links.push([`/v1/sessions/${encodeURIComponent(id)}/archive`, "The whole session (tar archive)", `${id}.tar`]);
  const items = links.map(([href, what, file]) => {
    const a = document.createElement("a");
    a.href = href;
    a.download = file;
    a.textContent = what;
    a.dataset.file = file;
    const item = document.createElement("li");
    item.append(a);
    return item;
  });
  const exrs = files.filter((f) => f.endsWith(".exr") && f !== "results/weights.exr");
  if (exrs.length > 0) {
    const details = document.createElement("details");
    const summary = document.createElement("summary");
    summary.textContent = `Every other EXR of the session (${exrs.length})`;
    const list = document.createElement("ul");
    for (const name of exrs) {
      const a = document.createElement("a");
      a.href = fileUrl(id, name);
      a.download = name.split("/").pop();
      a.textContent = name;
      const item = document.createElement("li");
      item.append(a);
      list.append(item);
    }
    details.append(summary, list);
    const item = document.createElement("li");
    item.append(details);
    items.push(item);
  }
  $("results-downloads").replaceChildren(...items);
}

function showPictures(id, scales, summary) {
  const weights = Object.keys(scales)
    .filter((n) => /^w\d+\.png$/.test(n))
    .sort((a, b) => Number(a.slice(1, -4)) - Number(b.slice(1, -4)));
  const names = [...PREVIEW_ORDER.filter((n) => n in scales), ...weights];
  const { sigmas_mm: sigmasMm, sigmas_px: sigmasPx } = summary.channels[0];
  const figures = names.map((name) => {
    const scale = scales[name];
    const fig = document.createElement("figure");
    fig.className = "picture";
    const img = document.createElement("img");
    img.src = fileUrl(id, `results/preview/${name}`);
    img.dataset.name = name;
    img.width = summary.roi.width;
    img.height = summary.roi.height;
    const caption = document.createElement("figcaption");
    const g = /^w(\d+)\.png$/.exec(name);
    // A weight map by its width on the sample first (the RGB channels'
    // widths differ: the table has them all; this names the first's).
    caption.textContent = g
      ? `Weight of Gaussian ${g[1]}: σ ${figure(sigmasMm[Number(g[1])])} mm (${figure(sigmasPx[Number(g[1])])} px${summary.channels.length > 1 ? `, channel ${summary.channels[0].channel}` : ""})`
      : scale.quantity.charAt(0).toUpperCase() + scale.quantity.slice(1);
    img.alt = caption.textContent;
    const bar = document.createElement("div");
    bar.className = "scale";
    scaleBar(bar, scale.white, scale.unit);
    fig.append(img, caption, bar);
    return fig;
  });
  $("results-pictures").replaceChildren(...figures);
}

// --- Relit previews ------------------------------------------------------------

/** The light spec (`render --light`'s syntax) for the chosen kind at x, y. */
function lightSpec(kind, x, y) {
  switch (kind) {
    case "point": return `point:x=${x},y=${y}`;
    case "line-x": return `line:x=${x}`;
    case "line-y": return `line:y=${y}`;
    default: return "uniform";
  }
}

function pixelInput(id, side) {
  const v = Math.round(Number($(id).value));
  return Math.min(side - 1, Math.max(0, Number.isFinite(v) ? v : 0));
}

async function relight(kind) {
  const id = results.session;
  const { width, height } = results.roi;
  const x = pixelInput("relit-x", width);
  const y = pixelInput("relit-y", height);
  const spec = lightSpec(kind, x, y);
  const canvas = $("relit-canvas");
  canvas.dataset.state = "loading";
  const response = await fetch(
    `/v1/sessions/${encodeURIComponent(id)}/relight?light=${encodeURIComponent(spec)}`,
    { credentials: "same-origin" },
  );
  if (results.session !== id) return;
  if (response.status !== 200) {
    const body = await response.json().catch(() => null);
    $("relit-caption").textContent = `Not relit: ${body?.error?.message ?? `HTTP ${response.status}`}`;
    canvas.dataset.state = "error";
    return;
  }
  const white = Number(response.headers.get("x-preview-white"));
  // Decoded from the bytes, not loaded from a URL: the CSP allows images
  // of the daemon's origin only, and this one is computed per request.
  const bitmap = await createImageBitmap(await response.blob());
  canvas.width = bitmap.width;
  canvas.height = bitmap.height;
  canvas.getContext("2d").drawImage(bitmap, 0, 0);
  canvas.dataset.light = spec;
  canvas.dataset.state = "shown";
  const where = kind === "uniform" ? "uniform unit light" : `a ${kind === "point" ? "point" : "line"} of unit light at ${kind === "line-y" ? `y = ${y}` : kind === "line-x" ? `x = ${x}` : `(${x}, ${y})`}`;
  $("relit-caption").textContent = `Subsurface light under ${where}`;
  scaleBar($("relit-scale"), white, "in units of the incident light on a lit pixel (99.5th percentile shown as white)");
}

/** The ROI pixel under a click on the relit picture. */
function pixelAt(event) {
  const canvas = $("relit-canvas");
  const box = canvas.getBoundingClientRect();
  const x = Math.floor(((event.clientX - box.left) / box.width) * canvas.width);
  const y = Math.floor(((event.clientY - box.top) / box.height) * canvas.height);
  return [Math.min(canvas.width - 1, Math.max(0, x)), Math.min(canvas.height - 1, Math.max(0, y))];
}

function wireResults() {
  $("results-refresh").addEventListener("click", listSessions);
  $("results-session").addEventListener("change", () => showSession($("results-session").value));
  const kind = () => $("relit-light").value;
  $("relit-go").addEventListener("click", () => relight(kind()));
  $("relit-light").addEventListener("change", () => relight(kind()));
  for (const input of ["relit-x", "relit-y"]) {
    $(input).addEventListener("keydown", (e) => {
      if (e.key === "Enter") relight(kind());
    });
  }
  $("relit-canvas").addEventListener("click", (event) => {
    const [x, y] = pixelAt(event);
    $("relit-x").value = x;
    $("relit-y").value = y;
    // A click lights a spot: uniform light has no place to put.
    if (kind() === "uniform") $("relit-light").value = "point";
    relight(kind());
  });
  // A finished capture may have brought a new estimate.
  document.addEventListener("scatterscan:job-ended", listSessions);
}

/** Start the results view with the page's API helpers. */
export function startResults(api, errorMessage) {
  results.api = api;
  results.errorMessage = errorMessage;
  wireResults();
  return listSessions();
}
