// The ARAS rider dashboard. Plain browser JavaScript, no build step, no network beyond the ARAS API.
// It calls only public endpoints: /reason, /riskmap, /plan, /riskmap/{id}.png, /readyz, /metrics, and the
// dashboard's own /dashboard/camera and /dashboard/feed/latest. ?api=http://host:8000 points it at a service other
// than the one serving the page (that service then needs ARAS_CORS_ORIGINS to allow this page's origin).
// A service with ARAS_API_KEYS answers 401 without a key: the page then asks for one, keeps it in sessionStorage
// (this tab only, never in a URL) and sends it as Authorization: Bearer on every call.
"use strict";

const API = (new URLSearchParams(location.search).get("api") || new URL("..", location.href).href).replace(/\/+$/, "");
const HOLD_ACCEL = 0.1; // m/s²: below this the rider holds the throttle
const STRAIGHT_RATE = 0.01; // rad/s: below this the bars stay where they are
const NEAR_PLANE_M = 0.1; // as service/core/camera.py: nearer points are not projected
const HEALTH_EVERY_MS = 2000;
const WATCH_EVERY_MS = 200;
const P50_ROUTES = ["/reason", "/riskmap", "/plan"];
const KEY_ITEM = "aras.apiKey";

const $ = (selector) => document.querySelector(selector);

class ApiError extends Error {
  constructor(message, status) {
    super(message);
    this.status = status;
  }
}

// ---- the API key ------------------------------------------------------------------------------------------------

function askForKey(refused) {
  $("#key-form").hidden = false;
  $("#key-prompt").textContent = refused
    ? "The service refused the API key; enter another."
    : "This service needs an API key (ARAS_API_KEYS).";
  $("#api-key").focus();
}

function saveKey(event) {
  event.preventDefault(); // the form is never submitted: the key stays out of every URL and request body
  const key = $("#api-key").value.trim();
  if (!key) return;
  sessionStorage.setItem(KEY_ITEM, key);
  $("#api-key").value = "";
  $("#key-form").hidden = true;
  setStatus("API key saved for this tab");
  refreshHealth();
}

async function call(path, init = {}) {
  const key = sessionStorage.getItem(KEY_ITEM);
  const headers = new Headers(init.headers);
  if (key) headers.set("Authorization", `Bearer ${key}`);
  const response = await fetch(API + path, { ...init, headers });
  // A refusal of a key already replaced (a poll sent before the rider saved one) must not ask again.
  if (response.status === 401 && sessionStorage.getItem(KEY_ITEM) === key) askForKey(Boolean(key));
  if (!response.ok) {
    let detail = response.statusText;
    try {
      const body = await response.json();
      detail = body.error ? `${body.error.code}: ${body.error.message}` : JSON.stringify(body);
    } catch (_) { /* not JSON: keep the status text */ }
    throw new ApiError(`${path} answered ${response.status} (${detail})`, response.status);
  }
  return response;
}

const json = async (path, init) => (await call(path, init)).json();

/** The heat view of a risk map as an object URL: fetched with the key, which an <img src> could not send. */
async function heatView(riskmapId) {
  const response = await call(`/riskmap/${encodeURIComponent(riskmapId)}.png`);
  return URL.createObjectURL(await response.blob());
}

function setStatus(text, kind = "info") {
  const status = $("#status");
  status.textContent = text;
  status.dataset.kind = kind;
}

// ---- the view: frame, heat overlay, trajectory, action, hazards ------------------------------------------------

let shown = 0; // the latest show() call; an older image that finishes loading later is not drawn over

/** World point (x, y) on the road (z = 0) into pixels through K and T_cw; null behind the near plane. */
function project(x, y, K, T) {
  const xc = T[0][0] * x + T[0][1] * y + T[0][3];
  const yc = T[1][0] * x + T[1][1] * y + T[1][3];
  const zc = T[2][0] * x + T[2][1] * y + T[2][3];
  if (zc < NEAR_PLANE_M) return null;
  return [K.fx * xc / zc + K.cx, K.fy * yc / zc + K.cy];
}

function drawTrajectory(canvas, width, height, points, K, T) {
  canvas.width = width;
  canvas.height = height;
  const context = canvas.getContext("2d");
  context.clearRect(0, 0, width, height);
  const pixels = points.map((p) => project(p.x, p.y, K, T)).filter((p) => p !== null);
  const visible = pixels.filter(([u, v]) => u >= 0 && u < width && v >= 0 && v < height);
  const scale = Math.max(width / 640, 1);
  context.lineWidth = 4 * scale;
  context.strokeStyle = "rgba(88, 166, 255, 0.95)";
  context.fillStyle = "#ffffff";
  context.beginPath();
  pixels.forEach(([u, v], index) => (index === 0 ? context.moveTo(u, v) : context.lineTo(u, v)));
  context.stroke();
  for (const [u, v] of pixels) {
    context.beginPath();
    context.arc(u, v, 2.5 * scale, 0, 2 * Math.PI);
    context.fill();
  }
  canvas.dataset.points = String(pixels.length);
  canvas.dataset.visible = String(visible.length);
}

function showAction(plan) {
  const throttle = $("#action-throttle");
  const steer = $("#action-steer");
  const a = plan.a;
  const rate = plan.delta_dot;
  if (a > HOLD_ACCEL) throttle.dataset.action = "accelerate";
  else if (a < -HOLD_ACCEL) throttle.dataset.action = "brake";
  else throttle.dataset.action = "hold";
  throttle.textContent = {
    accelerate: `Accelerate ${a.toFixed(2)} m/s²`,
    brake: `Brake ${(-a).toFixed(2)} m/s²`,
    hold: `Hold speed (a = ${a.toFixed(2)} m/s²)`,
  }[throttle.dataset.action];
  throttle.dataset.a = String(a);
  if (rate > STRAIGHT_RATE) steer.dataset.action = "left";
  else if (rate < -STRAIGHT_RATE) steer.dataset.action = "right";
  else steer.dataset.action = "straight";
  steer.textContent = {
    left: `Steer left ${rate.toFixed(3)} rad/s`,
    right: `Steer right ${(-rate).toFixed(3)} rad/s`,
    straight: `Keep the bars (δ̇ = ${rate.toFixed(3)} rad/s)`,
  }[steer.dataset.action];
  steer.dataset.deltaDot = String(rate);
  $("#plan-message").textContent = `${plan.feasible ? "feasible" : "no feasible rollout"} · ${plan.message}`;
  $("#action").dataset.ready = "true";
}

function cell(row, text, numeric = false) {
  const td = row.insertCell();
  td.textContent = text;
  if (numeric) td.className = "num";
}

/** One row per hazard on the map (its factors), with the reasoner's words for its label; then what the reasoner
 * named but the segmenter found no region for. */
function showHazards(factors, reasoned) {
  const words = new Map(reasoned.map((h) => [h.label.toLowerCase(), h]));
  const mapped = new Set(factors.map((h) => h.label.toLowerCase()));
  const body = $("#hazards tbody");
  body.replaceChildren();
  for (const h of factors) {
    const row = body.insertRow();
    row.className = "hazard";
    cell(row, h.label);
    cell(row, h.vlm_score.toFixed(2), true);
    cell(row, h.total.toFixed(2), true);
    cell(row, h.area_score.toFixed(2), true);
    cell(row, h.confidence_score.toFixed(2), true);
    cell(row, h.depth_m === null ? "unknown" : `${(h.depth_m * 100).toFixed(1)} cm`, true);
    cell(row, words.get(h.label.toLowerCase())?.reasoning || "");
  }
  for (const h of reasoned.filter((r) => !mapped.has(r.label.toLowerCase()))) {
    const row = body.insertRow();
    row.className = "unlocalized";
    cell(row, h.label);
    cell(row, h.risk.toFixed(2), true);
    cell(row, "not on the map");
    for (let i = 0; i < 3; i += 1) cell(row, "");
    cell(row, h.reasoning);
  }
}

function showReason(reason, segmenter, summary) {
  const yesNo = (value) => (value ? "yes" : "no");
  $("#reasoner-model").textContent = reason ? reason.model ?? "none" : "none (plain DWA: no risk map)";
  $("#reasoner-cached").textContent = reason ? yesNo(reason.cached) : "–";
  $("#reasoner-degraded").textContent = reason
    ? yesNo(reason.degraded) + (reason.degraded_reason ? ` (${reason.degraded_reason})` : "")
    : "–";
  $("#segmenter").textContent = segmenter || "–";
  $("#summary").textContent = summary || "–";
}

/** Where the map says the road ends: every pixel off it costs at least off_road_cost. */
function showRoad(road) {
  if (!road) {
    $("#road-surface").textContent = "–";
    return;
  }
  const share = `${(road.off_road_ratio * 100).toFixed(0)} % of the frame off it, costing at least ` +
    road.off_road_cost.toFixed(2);
  $("#road-surface").textContent = `${road.source}: ` + (road.seen ? `seen; ${share}` : "not seen, nothing marked");
}

/** view: {image, intrinsics, extrinsics, plan, hazards, reason, road, segmenter?, summary?}, from either source. */
async function show(view) {
  const token = ++shown;
  showAction(view.plan);
  showHazards(view.hazards, view.reason ? view.reason.hazards : []);
  showReason(view.reason, view.segmenter, view.summary);
  showRoad(view.road);
  const image = $("#frame-image");
  const previous = image.src;
  image.src = view.image;
  if (previous.startsWith("blob:")) URL.revokeObjectURL(previous); // the watch view shows 5 a second
  try {
    await image.decode();
  } catch (_) {
    if (token === shown) setStatus("the frame did not load", "error");
    return;
  }
  if (token !== shown) return;
  const points = view.plan.trajectory;
  drawTrajectory($("#trajectory"), image.naturalWidth, image.naturalHeight, points, view.intrinsics, view.extrinsics);
}

// ---- upload: /dashboard/camera → /reason → /riskmap → /plan --------------------------------------------------
// /riskmap is sent the same frame, speed and lean as /reason, so its reasoning is /reason's answer from the cache,
// and its segmenter still looks for the known hazards the reasoner did not name.

function givenIntrinsics() {
  const values = Object.fromEntries(["fx", "fy", "cx", "cy"].map((k) => [k, $(`#${k}`).value.trim()]));
  const given = Object.values(values).filter((v) => v !== "").length;
  if (given === 0) return null;
  if (given < 4) throw new ApiError("give all of fx, fy, cx, cy or none");
  return Object.fromEntries(Object.entries(values).map(([k, v]) => [k, Number(v)]));
}

function frameForm(file, speed, lean) {
  const form = new FormData();
  form.append("image", file);
  form.append("speed", String(speed));
  form.append("lean", String(lean));
  return form;
}

async function analyse(event) {
  event.preventDefault();
  const file = $("#image").files[0];
  const depth = $("#depth").files[0];
  const speed = Number($("#speed").value);
  const lean = Number($("#lean").value || 0);
  const goal = Number($("#goal").value || 40);
  $("#analyse").disabled = true;
  try {
    setStatus("analysing…");
    const bitmap = await createImageBitmap(file);
    const { width, height } = bitmap;
    bitmap.close();
    const camera = await json(`/dashboard/camera?width=${width}&height=${height}&lean=${lean}`);
    const given = givenIntrinsics();
    const intrinsics = given || camera.intrinsics;
    const reason = await json("/reason", { method: "POST", body: frameForm(file, speed, lean) });
    const form = frameForm(file, speed, lean);
    if (depth || given) for (const [k, v] of Object.entries(intrinsics)) form.append(k, String(v));
    if (depth) form.append("depth", depth);
    const riskmap = await json("/riskmap", { method: "POST", body: form });
    const plan = await json("/plan", {
      method: "POST",
      headers: { "Content-Type": "application/json" },
      body: JSON.stringify(planRequest(speed, lean, goal, intrinsics, camera.extrinsics, riskmap.riskmap_id)),
    });
    await show({
      image: await heatView(riskmap.riskmap_id),
      intrinsics,
      extrinsics: camera.extrinsics,
      plan,
      hazards: riskmap.hazards,
      reason,
      road: riskmap.road,
      segmenter: riskmap.segmenter,
      summary: reason.summary,
    });
    setStatus(`/reason ${reason.latency_ms.toFixed(1)} ms · /riskmap ${riskmap.latency_ms.toFixed(1)} ms · ` +
      `/plan ${plan.latency_ms.toFixed(1)} ms`);
  } catch (error) {
    setStatus(error.message, "error");
  } finally {
    $("#analyse").disabled = false;
  }
}

/** The bike at the origin facing +x at the entered speed and lean, the goal straight ahead; like the simulator,
 * the rider wants to keep the speed they ride at. */
function planRequest(speed, lean, goal, intrinsics, extrinsics, riskmapId) {
  return {
    state: { x: 0, y: 0, yaw: 0, v: speed, steer: 0, lean },
    goal: { x: goal, y: 0 },
    intrinsics,
    extrinsics,
    riskmap_id: riskmapId,
    planner: { desired_speed: Math.min(Math.max(speed, 1), 80) },
  };
}

// ---- watch: poll /dashboard/feed/latest -------------------------------------------------------------------------

let watching = false;
let lastSeq = 0;
let framesShown = 0;

async function feedView(entry) {
  return {
    image: entry.riskmap_id ? await heatView(entry.riskmap_id) : `data:image/jpeg;base64,${entry.frame_jpeg}`,
    intrinsics: entry.intrinsics,
    extrinsics: entry.extrinsics,
    plan: entry.plan,
    hazards: entry.hazards,
    reason: entry.reason,
    road: entry.road,
  };
}

async function poll() {
  if (!watching) return;
  try {
    const latest = await json("/dashboard/feed/latest");
    const entry = latest.entry;
    if (entry && entry.seq !== lastSeq) {
      lastSeq = entry.seq;
      framesShown += 1;
      const counter = $("#frame-count");
      counter.textContent = String(framesShown);
      counter.dataset.count = String(framesShown);
      $("#feed-run").textContent = entry.run;
      $("#feed-step").textContent = String(entry.step);
      $("#feed-state").textContent = `${entry.state.v.toFixed(1)} m/s, lean ${(entry.state.lean ?? 0).toFixed(3)} rad`;
      setStatus(`following: ${latest.published} steps published`);
      await show(await feedView(entry));
    } else if (!entry) {
      setStatus("waiting for aras sim --publish…");
    }
  } catch (error) {
    setStatus(error.message, "error");
  } finally {
    if (watching) setTimeout(poll, WATCH_EVERY_MS);
  }
}

function selectTab(watch) {
  $("#tab-upload").setAttribute("aria-pressed", String(!watch));
  $("#tab-watch").setAttribute("aria-pressed", String(watch));
  $("#upload-form").hidden = watch;
  $("#watch-panel").hidden = !watch;
  const start = watch && !watching;
  watching = watch;
  if (start) poll();
}

// ---- health strip: /readyz and /metrics -------------------------------------------------------------------------

/** p50 per route of aras_request_seconds over 2xx answers, interpolated within a bucket as Prometheus's
 * histogram_quantile does; seconds, or undefined without requests. */
function medians(metricsText) {
  const buckets = new Map(); // route → Map(le → cumulative count)
  for (const line of metricsText.split("\n")) {
    const match = line.match(/^aras_request_seconds_bucket\{(.*)\} (\S+)$/);
    if (!match) continue;
    const labels = Object.fromEntries([...match[1].matchAll(/(\w+)="((?:[^"\\]|\\.)*)"/g)].map((m) => [m[1], m[2]]));
    if (!labels.status || !labels.status.startsWith("2")) continue;
    const le = labels.le === "+Inf" ? Infinity : Number(labels.le);
    const route = buckets.get(labels.route) || new Map();
    route.set(le, (route.get(le) || 0) + Number(match[2]));
    buckets.set(labels.route, route);
  }
  const result = {};
  for (const [route, counts] of buckets) {
    const bounds = [...counts.keys()].sort((x, y) => x - y);
    const total = counts.get(Infinity) || 0;
    if (total === 0) continue;
    let previousBound = 0;
    let previousCount = 0;
    for (const bound of bounds) {
      const count = counts.get(bound);
      if (count >= total / 2) {
        result[route] = bound === Infinity
          ? previousBound
          : previousBound + (bound - previousBound) * (total / 2 - previousCount) / (count - previousCount);
        break;
      }
      previousBound = bound;
      previousCount = count;
    }
  }
  return result;
}

async function refreshHealth() {
  const ready = $("#health-ready");
  try {
    const response = await fetch(`${API}/readyz`);
    const body = await response.json();
    if (response.ok) {
      ready.dataset.status = "ready";
      ready.textContent = "ready";
      $("#health-workers").textContent = `workers ${body.alive}/${body.workers.length}`;
      $("#health-queue").textContent = `queue ${body.queue_depth}`;
      $("#health-cache").textContent = `cache ${body.cache}`;
    } else {
      ready.dataset.status = "not-ready";
      ready.textContent = body.error ? body.error.message : `not ready (${response.status})`;
    }
    const p50 = medians(await (await call("/metrics")).text());
    $("#health-latency").textContent = "p50 " + P50_ROUTES
      .map((route) => `${route} ${route in p50 ? (p50[route] * 1e3).toFixed(1) + " ms" : "–"}`)
      .join(" · ");
  } catch (error) {
    if (error.status === 401) { // /readyz answered: only /metrics wants the key
      $("#health-latency").textContent = "p50: needs the API key";
      return;
    }
    ready.dataset.status = "unreachable";
    ready.textContent = `unreachable (${error.message})`;
  }
}

// ---- start ------------------------------------------------------------------------------------------------------

$("#upload-form").addEventListener("submit", analyse);
$("#key-form").addEventListener("submit", saveKey);
$("#tab-upload").addEventListener("click", () => selectTab(false));
$("#tab-watch").addEventListener("click", () => selectTab(true));
selectTab(new URLSearchParams(location.search).get("view") === "watch");
refreshHealth();
setInterval(refreshHealth, HEALTH_EVERY_MS);
