// cumuliform preview: the page. Plain JS, no build step; the server is cumuliform/preview/server.py.
//
// One request at a time: changes that arrive while the server works are merged and sent together when it answers
// (a dragged slider sends its latest value, never a backlog). After a scene change comes its frame; a scrub asks
// only for the frame. window.cumuliformPreview records, for each picture shown, the time from the event that
// asked for it to the picture on screen (what the tests and the latency benchmark read).
"use strict";

const $ = (id) => document.getElementById(id);
const preview = (window.cumuliformPreview = { latencies: [], frames: 0, ready: false, state: null });

const fields = new Map(); // control id -> {element, set(value)}
const work = { changes: new Map(), map: null, picture: null, reset: false, frame: false };
let pendingSince = null; // when the oldest event not yet sent happened, and its kind
let busy = false;
let mapData = null; // {nx, ny, values: Float32Array in picture order, row 0 the far (max y) edge}
let countsVersion = -1;
let mapVersion = -1;

// --- requests ------------------------------------------------------------------------------------------------

async function api(path, options = {}) {
  const response = await fetch(path, options);
  const type = response.headers.get("Content-Type") || "";
  if (type.startsWith("application/json")) {
    const body = await response.json();
    if (!response.ok) throw new Error(body.error || response.statusText);
    return body;
  }
  if (!response.ok) throw new Error(`${path}: ${response.status} ${response.statusText}`);
  return response;
}

// Every POST carries this header: the server refuses POSTs without it (another site cannot send it).
const PAGE_HEADER = { "X-Cumuliform-Preview": "1" };

function post(path, body, type) {
  return api(path, { method: "POST", headers: { ...PAGE_HEADER, "Content-Type": type }, body });
}

function postJSON(path, body) {
  return post(path, JSON.stringify(body), "application/json");
}

function note(kind) {
  if (pendingSince === null) pendingSince = { t: performance.now(), kind };
}

function schedule() {
  if (!busy) pump();
}

// The work loop: scene changes, painted maps and pictures first (each answers with the new state), then the frame.
async function pump() {
  busy = true;
  let asked = null; // the event the next picture answers
  let rebuilt = {};
  try {
    while (work.changes.size || work.map || work.picture || work.reset || work.frame) {
      if (pendingSince !== null && (asked === null || pendingSince.t < asked.t)) asked = pendingSince;
      pendingSince = null;
      let result = null;
      if (work.changes.size) {
        const changes = [...work.changes.values()];
        work.changes.clear();
        result = await postJSON("/api/scene", { changes });
      } else if (work.map) {
        const { nx, ny, values } = work.map;
        work.map = null;
        result = await post(`/api/map?nx=${nx}&ny=${ny}`, values, "application/octet-stream");
      } else if (work.picture) {
        const file = work.picture;
        work.picture = null;
        result = await post(`/api/map/picture?name=${encodeURIComponent(file.name)}`, file,
                            file.type || "application/octet-stream");
      } else if (work.reset) {
        work.reset = false;
        result = await postJSON("/api/map/reset", {});
      }
      if (result !== null) {
        showState(result);
        Object.assign(rebuilt, result.rebuilt);
        if (result.error) {
          record(asked, rebuilt, true);
          asked = null;
          rebuilt = {};
        } else {
          work.frame = true;
        }
        continue;
      }
      work.frame = false;
      Object.assign(rebuilt, await showFrame(currentStep()));
      record(asked, rebuilt, false);
      refreshCounts();
      asked = null;
      rebuilt = {};
    }
  } catch (error) {
    showError(error.message);
  } finally {
    busy = false;
  }
}

function record(asked, rebuilt, refused) {
  const stages = Object.entries(rebuilt).map(([name, s]) => `${name} ${Math.round(1000 * s)} ms`);
  const what = refused ? "not applied (see the error)" : stages.length ? `rebuilt: ${stages.join(", ")}` : "cached";
  if (asked === null) {
    $("status").textContent = what;
    return;
  }
  const ms = performance.now() - asked.t;
  preview.latencies.push({ kind: asked.kind, ms, rebuilt, refused });
  $("status").textContent = `${what} · ${asked.kind} to picture: ${Math.round(ms)} ms`;
}

async function showFrame(step) {
  const response = await api(`/api/frame?step=${step}`);
  const rebuilt = JSON.parse(response.headers.get("X-Rebuilt") || "{}");
  const url = URL.createObjectURL(await response.blob());
  const img = $("frame");
  const old = img.src;
  img.src = url;
  await img.decode();
  if (old.startsWith("blob:")) URL.revokeObjectURL(old);
  img.dataset.step = String(step);
  preview.frames += 1;
  preview.ready = true;
  return rebuilt;
}

// --- state from the server -----------------------------------------------------------------------------------

function showState(state) {
  preview.state = state;
  $("scene-name").textContent = state.name;
  $("scene-file").textContent = state.file;
  document.title = `${state.name} - cumuliform preview`;
  document.querySelectorAll(".control.bad").forEach((row) => row.classList.remove("bad"));
  if (state.error) {
    showError(state.error);
    const row = document.querySelector(`.control[data-id="${state.error_key}"]`);
    if (row) row.classList.add("bad");
    return; // the fields keep what was typed; the pictures keep the last good scene
  }
  showError(null);
  for (const [id, field] of fields) {
    const row = field.element.closest(".control");
    if (work.changes.has(id) || (row && row.contains(document.activeElement))) continue;
    if (id in state.values) field.set(state.values[id]);
  }
  const step = $("step");
  step.max = String(state.steps);
  if (+step.value > state.steps) step.value = String(state.steps);
  const [w, h] = state.preview_size;
  const animation = state.animation_steps;
  $("frame-caption").textContent = `preview ${w}x${h}, builtin renderer; the animation: ${state.values["render.width"]}`
    + `x${state.values["render.height"]}, ${state.renderer}, ${animation.length} frames (steps ${animation[0]}`
    + `-${animation[animation.length - 1]})`;
  drawTimeline();
  if (state.map_version !== mapVersion) loadMap(state.map_version);
}

// The counts plot (half a second of matplotlib on the server) is asked for once the frame is on screen.
function refreshCounts() {
  const version = preview.state.counts_version;
  if (version !== countsVersion) loadCounts(version).catch((error) => showError(error.message));
}

function showError(text) {
  const box = $("error");
  box.hidden = !text;
  box.textContent = text || "";
}

// --- controls, built from the declarations the server sends --------------------------------------------------

function el(tag, props = {}) {
  return Object.assign(document.createElement(tag), props);
}

function buildControls(specs) {
  const box = $("controls");
  box.textContent = "";
  let group = null;
  for (const spec of specs) {
    if (!group || group.dataset.table !== spec.table) {
      group = el("fieldset");
      group.dataset.table = spec.table;
      group.append(el("legend", { textContent: `[${spec.table}]` }));
      box.append(group);
    }
    const row = el("div", { className: "control" });
    row.dataset.id = spec.id;
    const unit = spec.unit && spec.unit !== spec.key ? ` (${spec.unit})` : "";
    row.append(el("label", { textContent: spec.key + unit, title: `${spec.doc}\nAllowed: ${spec.allowed}.` }));
    const field = makeField(spec, (value) => {
      work.changes.set(spec.id, { table: spec.table, key: spec.key, value });
      note("change");
      schedule();
    });
    row.append(field.element);
    fields.set(spec.id, field);
    group.append(row);
  }
}

function makeField(spec, send) {
  if (spec.kind === "choice") {
    const select = el("select");
    for (const choice of spec.choices) select.append(el("option", { value: choice, textContent: choice }));
    select.addEventListener("change", () => send(select.value));
    return { element: select, set: (v) => { select.value = v; } };
  }
  if (spec.kind === "choices") { // an array of choices: one box each, sent in the declared order
    const wrap = el("span", { className: "choices" });
    const boxes = spec.choices.map((choice) => {
      const box = el("input", { type: "checkbox", value: choice });
      const label = el("label", { textContent: choice });
      label.prepend(box);
      wrap.append(label);
      return box;
    });
    boxes.forEach((b) => b.addEventListener("change", () => send(boxes.filter((x) => x.checked).map((x) => x.value))));
    const set = (v) => { const on = new Set(Array.isArray(v) ? v : [v]); boxes.forEach((b) => { b.checked = on.has(b.value); }); };
    return { element: wrap, set };
  }
  if (spec.kind === "bool") {
    const box = el("input", { type: "checkbox" });
    box.addEventListener("change", () => send(box.checked));
    return { element: box, set: (v) => { box.checked = !!v; } };
  }
  if (spec.kind === "int" || spec.kind === "float") return numberField(spec, send);
  if (spec.kind === "ints" || spec.kind === "floats") return arrayField(spec, send);
  const text = el("input", { type: "text", spellcheck: false, className: "value" }); // pair, str
  text.addEventListener("change", () => send(spec.nullable && text.value.trim() === "" ? null : text.value));
  return { element: text, set: (v) => { text.value = v === null ? "" : String(v); } };
}

// A number as typed: a number when it reads as one, else the text itself, so that the scene loader says what
// is wrong with it ("expected a number") in the same words as for a file.
function parseNumber(text) {
  const t = text.trim();
  return /^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$/.test(t) ? Number(t) : t;
}

function sliderScale(spec) {
  const [lo, hi] = spec.slider;
  const positions = spec.item === "int" && !spec.log ? Math.max(1, hi - lo) : 1000;
  const toValue = (p) => {
    const f = p / positions;
    const v = spec.log ? lo * Math.pow(hi / lo, f) : lo + (hi - lo) * f;
    return spec.item === "int" ? Math.round(v) : Number(v.toPrecision(4));
  };
  const toPosition = (v) => {
    const f = spec.log ? Math.log(v / lo) / Math.log(hi / lo) : (v - lo) / (hi - lo);
    return Math.round(Math.min(1, Math.max(0, f)) * positions);
  };
  return { positions, toValue, toPosition };
}

function numberField(spec, send) {
  const wrap = el("span", { className: "number" });
  const box = el("input", { type: "text", className: "value", spellcheck: false, inputMode: "decimal" });
  let slider = null;
  let scale = null;
  if (spec.slider) {
    scale = sliderScale(spec);
    slider = el("input", { type: "range", min: 0, max: scale.positions, step: 1 });
    slider.addEventListener("input", () => {
      const v = scale.toValue(+slider.value);
      box.value = String(v);
      send(v);
    });
    wrap.append(slider);
  }
  wrap.append(box);
  box.addEventListener("change", () => {
    const v = parseNumber(box.value);
    if (slider && typeof v === "number") slider.value = String(scale.toPosition(v));
    send(v);
  });
  return {
    element: wrap,
    set(v) {
      box.value = v === null ? "" : String(v);
      if (slider && typeof v === "number") slider.value = String(scale.toPosition(v));
    },
  };
}

function arrayField(spec, send) {
  const wrap = el("div", { className: "array" });
  let values = [];
  const rebuild = () => {
    wrap.textContent = "";
    values.forEach((value, n) => {
      const item = numberField(spec, (v) => { values[n] = v; send([...values]); });
      item.set(value);
      const row = el("div", { className: "item" });
      row.append(el("span", { className: "index", textContent: String(n + 1) }), item.element);
      if (values.length > 1) {
        const minus = el("button", { type: "button", textContent: "\u2212", title: "remove this value" });
        minus.addEventListener("click", () => { values.splice(n, 1); rebuild(); send([...values]); });
        row.append(minus);
      }
      wrap.append(row);
    });
    const plus = el("button", { type: "button", textContent: "+", title: "one more value (the next level)" });
    plus.addEventListener("click", () => { values.push(values[values.length - 1]); rebuild(); send([...values]); });
    wrap.append(plus);
  };
  return {
    element: wrap,
    set(v) {
      if (Array.isArray(v) && JSON.stringify(v) !== JSON.stringify(values)) {
        values = [...v];
        rebuild();
      }
    },
  };
}

// --- the timeline ----------------------------------------------------------------------------------------------

function currentStep() {
  return +$("step").value;
}

function drawTimeline() {
  const state = preview.state;
  const canvas = $("timeline-plot");
  const width = Math.max(1, Math.round(canvas.clientWidth * devicePixelRatio));
  const height = Math.max(1, Math.round(canvas.clientHeight * devicePixelRatio));
  if (canvas.width !== width || canvas.height !== height) Object.assign(canvas, { width, height });
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, width, height);
  if (!state) return;
  const steps = state.steps;
  const x = (t) => (t / Math.max(1, steps)) * (width - 1);
  const animation = state.animation_steps;
  ctx.fillStyle = "rgba(108, 180, 255, 0.12)"; // the steps the animation renders
  ctx.fillRect(x(animation[0]), 0, x(animation[animation.length - 1]) - x(animation[0]) + 1, height);
  const counts = state.cloud_particles;
  const top = Math.max(1, ...counts);
  ctx.beginPath();
  ctx.moveTo(0, height);
  counts.forEach((n, t) => ctx.lineTo(x(t), height - (n / top) * (height - 4)));
  ctx.lineTo(x(steps), height);
  ctx.closePath();
  ctx.fillStyle = "rgba(220, 221, 224, 0.35)";
  ctx.fill();
  if (state.first_condensation_step >= 0) {
    ctx.fillStyle = "#8fd694";
    ctx.fillRect(x(state.first_condensation_step), 0, Math.max(1, devicePixelRatio), height);
  }
  ctx.fillStyle = "#6cb4ff";
  ctx.fillRect(x(currentStep()) - devicePixelRatio, 0, 2 * devicePixelRatio, height);
  const t = currentStep();
  const dt = state.values["atmosphere.dt_s"];
  $("step-label").textContent = `step ${t} of ${steps} · ${(counts[t] || 0).toLocaleString("en")} cloud particles`
    + ` · t = ${((t * dt) / 60).toFixed(1)} min · first condensation at step ${state.first_condensation_step}`;
}

$("step").addEventListener("input", () => {
  drawTimeline();
  note("scrub");
  work.frame = true;
  schedule();
});
window.addEventListener("resize", drawTimeline);

// --- the density map: show, paint, load -----------------------------------------------------------------------

async function loadMap(version) {
  mapVersion = version;
  const response = await api("/api/map");
  const [ny, nx] = response.headers.get("X-Map-Shape").split(",").map(Number);
  mapData = { nx, ny, values: new Float32Array(await response.arrayBuffer()) };
  drawMap();
}

function drawMap() {
  const { nx, ny, values } = mapData;
  const canvas = $("map");
  if (canvas.width !== nx || canvas.height !== ny) Object.assign(canvas, { width: nx, height: ny });
  const ctx = canvas.getContext("2d");
  const image = ctx.createImageData(nx, ny);
  for (let i = 0; i < values.length; i++) {
    const g = Math.round(255 * Math.min(1, Math.max(0, values[i])));
    image.data[4 * i] = image.data[4 * i + 1] = image.data[4 * i + 2] = g;
    image.data[4 * i + 3] = 255;
  }
  ctx.putImageData(image, 0, 0);
}

let painting = false;

function stamp(event) {
  const canvas = $("map");
  const { nx, ny, values } = mapData;
  const rect = canvas.getBoundingClientRect();
  const cx = ((event.clientX - rect.left) / rect.width) * nx;
  const cy = ((event.clientY - rect.top) / rect.height) * ny;
  const radius = +$("brush-radius").value;
  const lower = event.shiftKey || document.querySelector('input[name="brush-mode"]:checked').value === "lower";
  const amount = (lower ? -1 : 1) * 0.5 * +$("brush-strength").value;
  for (let iy = Math.max(0, Math.floor(cy - radius)); iy < Math.min(ny, Math.ceil(cy + radius)); iy++) {
    for (let ix = Math.max(0, Math.floor(cx - radius)); ix < Math.min(nx, Math.ceil(cx + radius)); ix++) {
      const d = Math.hypot(ix + 0.5 - cx, iy + 0.5 - cy) / radius;
      if (d >= 1) continue;
      const i = iy * nx + ix;
      values[i] = Math.min(1, Math.max(0, values[i] + amount * (1 - d) * (1 - d)));
    }
  }
  drawMap();
}

const mapCanvas = $("map");
mapCanvas.addEventListener("pointerdown", (event) => {
  if (!mapData) return;
  painting = true;
  mapCanvas.setPointerCapture(event.pointerId);
  stamp(event);
});
mapCanvas.addEventListener("pointermove", (event) => { if (painting) stamp(event); });
const endStroke = () => {
  if (!painting) return;
  painting = false;
  work.map = { nx: mapData.nx, ny: mapData.ny, values: mapData.values.slice() };
  note("paint");
  schedule();
};
mapCanvas.addEventListener("pointerup", endStroke);
mapCanvas.addEventListener("pointercancel", endStroke);

$("map-file").addEventListener("change", (event) => {
  const file = event.target.files[0];
  if (!file) return;
  work.picture = file;
  event.target.value = "";
  note("picture");
  schedule();
});
$("map-reset").addEventListener("click", () => { work.reset = true; note("reset map"); schedule(); });

$("counts").addEventListener("click", (event) => event.target.classList.toggle("large"));

async function loadCounts(version) {
  countsVersion = version;
  const response = await api("/api/counts.png");
  const img = $("counts");
  const old = img.src;
  img.src = URL.createObjectURL(await response.blob());
  if (old.startsWith("blob:")) URL.revokeObjectURL(old);
  img.dataset.version = String(version);
}

// --- save and render --------------------------------------------------------------------------------------------

function message(id, text, bad) {
  const box = $(id);
  box.textContent = text;
  box.classList.toggle("bad", !!bad);
}

$("save").addEventListener("click", async () => {
  message("save-message", "saving...");
  try {
    const result = await postJSON("/api/save", { path: $("save-path").value, overwrite: $("save-overwrite").checked });
    message("save-message", `saved ${result.files.join(" and ")}; it loads back as the scene on screen`);
  } catch (error) {
    message("save-message", error.message, true);
  }
});

function showRender(status) {
  const running = status.state === "running";
  $("render").disabled = running;
  $("render-cancel").hidden = !running;
  const bar = $("render-progress");
  bar.hidden = status.state === "idle";
  if (status.total) {
    bar.max = status.total;
    bar.value = status.done;
  }
  const counted = status.total ? ` (${status.done} of ${status.total} frames)` : "";
  const text = status.state === "idle" ? "" : status.error ? status.error : `${status.phase}${counted}: ${status.command}`;
  message("render-message", text, status.state === "failed");
  const files = $("render-files");
  files.textContent = "";
  for (const name of status.files || []) {
    files.append(el("a", { href: `/api/render/files/${name}?t=${Date.now()}`, textContent: name, target: "_blank" }));
  }
  if ((status.files || []).includes("animation.mp4")) {
    files.append(el("video", { src: `/api/render/files/animation.mp4?t=${Date.now()}`, controls: true, loop: true }));
  }
  if (running) setTimeout(pollRender, 700);
}

async function pollRender() {
  try {
    showRender(await api("/api/render"));
  } catch (error) {
    message("render-message", error.message, true);
  }
}

$("render").addEventListener("click", async () => {
  try {
    showRender(await postJSON("/api/render", { out: $("render-out").value, overwrite: $("render-overwrite").checked }));
  } catch (error) {
    message("render-message", error.message, true);
  }
});
$("render-cancel").addEventListener("click", async () => showRender(await postJSON("/api/render/cancel", {})));

// --- start ---------------------------------------------------------------------------------------------------

(async () => {
  try {
    const state = await api("/api/state");
    buildControls(state.controls);
    $("save-path").value = state.save_default;
    $("render-out").value = state.out_default;
    $("step").max = String(state.steps);
    $("step").value = String(state.steps);
    showState(state);
    note("load");
    work.frame = true;
    schedule();
    pollRender();
  } catch (error) {
    showError(error.message);
  }
})();
