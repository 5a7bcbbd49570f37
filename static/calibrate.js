// The guided calibration page (admin token in ?token=).
const params = new URLSearchParams(location.search);
const token = params.get("token") || sessionStorage.getItem("trussalign-token") || "";
if (token) sessionStorage.setItem("trussalign-token", token);
// The token leaves the address bar once read (kept in this tab's session storage): not in
// the history, a screenshot or a link copied from the bar.
if (params.has("token")) {
  params.delete("token");
  history.replaceState(null, "", location.pathname + (params.toString() ? `?${params}` : "") + location.hash);
}
const $ = (id) => document.getElementById(id);
$("back").href = `/?token=${encodeURIComponent(token)}`;

async function api(method, path) {
  const res = await fetch(`/api/v1${path}`, { method, headers: { Authorization: `Bearer ${token}` } });
  const text = await res.text();
  const data = text ? JSON.parse(text) : null;
  if (!res.ok) throw new Error((data && data.detail) || `${res.status} ${res.statusText}`);
  return data;
}

// The station's state and the e-stop, here too: an arm can move during a calibration (the
// simulated board, hand-eye poses), and the stop must be at hand on every page; a fault
// says why, with its way out.
let role = null;
function showState(state, reason = "") {
  $("state").textContent = state;
  $("state").className = `badge ${state}`;
  $("estop").classList.toggle("engaged", state === "estopped");
  $("estop").textContent = state === "estopped" ? "E-STOP ENGAGED" : "EMERGENCY STOP";
  const stopped = state === "fault" || state === "estopped";
  $("station-reason").hidden = !stopped;
  $("station-reason").textContent = stopped ? `${state === "fault" ? "FAULT" : "E-STOP"}: ${reason || "see the operator page"}` : "";
  $("clear-fault").hidden = !stopped;
  $("clear-fault").textContent = state === "fault" ? "Clear fault" : "Release e-stop";
  $("clear-fault").disabled = !(role === "operator" || role === "admin");
}

async function pollState() {
  try { const st = await api("GET", "/status"); showState(st.state, st.reason); } catch (err) { $("state").textContent = "no connection"; }
}

$("estop").onclick = async () => {
  try { const r = await api("POST", "/estop"); showState(r.state, r.reason); } catch (err) { $("error").textContent = `e-stop: ${err.message}: use the hardware stop`; }
};
$("clear-fault").onclick = () => act(async () => {
  if (!confirm(`${$("clear-fault").textContent}? Check that the arms and the beams are clear first.`)) return;
  await api("POST", "/estop/release");
  await pollState();
});

// This page's commands need an admin's token: with a lesser one it says so and offers none.
const ADMIN_ONLY = ["cap-camera", "compute", "save", "clear", "cap-bar", "check"];
function showRole() {
  const admin = role === "admin";
  $("role-note").hidden = admin || role === null;
  $("role-note").textContent = admin ? "" : `This page needs an admin token; this page's token is ${role === "operator" ? "an operator's" : "a viewer's"}. ` +
    "Open /calibrate?token=<the admin token> (serve takes it from TRUSSALIGN_ADMIN_TOKEN or the config's [auth]). The e-stop works.";
  for (const id of ADMIN_ONLY) $(id).disabled = !admin || (id === "save" && !computed);
  for (const b of $("plane-buttons").children) b.disabled = !admin;
}
let computed = null;  // the last computed result (Save is for it)
showRole();
api("GET", "/whoami").then((me) => { role = me.role; showRole(); pollState(); }).catch((err) => { $("error").textContent = err.message; });
setInterval(pollState, 1000);
pollState();

async function thumb(c) {
  const res = await fetch(`/api/v1/calibration/captures/${c.id}.jpg`, { headers: { Authorization: `Bearer ${token}` } });
  const fig = document.createElement("figure");
  const img = document.createElement("img");
  img.src = URL.createObjectURL(await res.blob());
  const cap = document.createElement("figcaption");
  cap.textContent = c.kind === "bar" ? `#${c.id} bar: ${c.stripe_points} stripe points` :
    `#${c.id} ${c.kind}${c.plane ? " " + c.plane : ""}: ${c.corners ? c.corners + " corners" : "no board"}` +
    (c.kind === "plane" ? `, ${c.stripe_points} stripe points` : "");
  // A click enlarges it, the detected marks big enough to see; another shrinks it.
  img.title = "click to enlarge";
  img.onclick = () => fig.classList.toggle("large");
  fig.append(img, cap);
  return fig;
}

// The coverage map, live: each cell of the image shaded by how many target points fell in it.
function showCoverage(cov) {
  const top = Math.max(1, ...cov.grid.flat());
  const cells = cov.grid.flatMap((row) => row.map((n) => {
    const td = document.createElement("span");
    td.className = n ? "cell" : "cell empty";
    td.style.opacity = n ? String(0.35 + 0.65 * n / top) : "";
    td.title = `${n} points`;
    return td;
  }));
  $("coverage").style.gridTemplateColumns = `repeat(${cov.grid[0].length}, 1fr)`;
  $("coverage").replaceChildren(...cells);
  $("coverage-note").textContent = `${Math.round(100 * cov.cells_covered)} % of the image reached` +
    (cov.empty_zones.length ? `; no target yet in the ${cov.empty_zones.join(", ")}` : "");
}

// Each capture's thumbnail is fetched once (a capture never changes), newest first.
const thumbs = new Map();
async function refresh() {
  const s = await api("GET", "/calibration");
  showCoverage(s.coverage);
  for (const id of thumbs.keys()) if (!s.captures.some((c) => c.id === id)) thumbs.delete(id);
  await Promise.all(s.captures.filter((c) => !thumbs.has(c.id)).map(async (c) => thumbs.set(c.id, await thumb(c))));
  $("captures").replaceChildren(...s.captures.slice().reverse().map((c) => thumbs.get(c.id)));
  if (!$("plane-buttons").children.length) {
    for (const p of s.planes) {
      const b = document.createElement("button");
      b.textContent = `Capture ${p} stripe`;
      b.dataset.testid = `cap-${p}`;
      b.onclick = () => act(() => api("POST", `/calibration/capture?kind=plane&plane=${p}`));
      b.disabled = role !== "admin";
      $("plane-buttons").append(b);
    }
  }
}

// The verdict first: good enough for the tolerances or not, and if not, what to add.
const ADVISED = { camera_views: 15, plane_poses: 3 };
function showVerdict(r) {
  const t = r.tolerance;
  const needed = r.counts.poses_needed;  // when not good enough: about how many per plane would be
  const checks = [`camera views: ${r.counts.camera_views} (${ADVISED.camera_views} or more advised)`,
    ...Object.entries(r.counts.plane_poses).map(([p, n]) => `plane ${p}: ${n} poses ` +
      (needed && n < needed ? `(up to about ${needed} for these tolerances: add more, then compute again)` : `(${ADVISED.plane_poses} or more)`))];
  const empty = r.coverage.empty_zones || [];
  if (empty.length) checks.push(`no target yet in the image's ${empty.join(", ")}`);
  if (r.predicted) checks.push(`the calibration alone: ± ${r.predicted.angle_deg.toFixed(4)} deg, ± ${r.predicted.offset_mm.toFixed(4)} mm (at most ${(t.angle_deg / 3).toFixed(4)} deg, ${(t.offset_mm / 3).toFixed(4)} mm)`);
  const v = $("verdict");
  v.hidden = false;
  v.className = `verdict ${r.good_enough ? "ok" : "bad"}`;
  v.replaceChildren(Object.assign(document.createElement("strong"), {
    textContent: r.good_enough ? `GOOD ENOUGH for the tolerances (${t.angle_deg} deg, ${t.offset_mm} mm)`
      : `NOT GOOD ENOUGH for the tolerances (${t.angle_deg} deg, ${t.offset_mm} mm): add what the list says`,
  }), Object.assign(document.createElement("ul"), {}));
  v.querySelector("ul").replaceChildren(...checks.map((c) => Object.assign(document.createElement("li"), { textContent: c })));
}

function show(r) {
  const c = r.camera;
  const pm = (k) => `${c[k].toFixed(2)} \u00b1 ${c.sigma[k].toFixed(2)}`;
  const lines = [`camera: fx ${pm("fx")}  fy ${pm("fy")}  cx ${pm("cx")}  cy ${pm("cy")} px`,
    `distortion ${c.distortion.map((v) => v.toFixed(4)).join(" ")}`, `reprojection RMS ${c.rms_px.toFixed(3)} px`,
    c.distortion_model,
    ...Object.entries(c.per_view_px).map(([k, v]) => `  ${k}: ${v.toFixed(3)} px`),
    ...Object.entries(c.dropped).map(([k, why]) => `  ${k}: left out: ${why}`),
    ...r.planes.map((p) => `plane ${p.plane}: ${p.poses} poses, RMS ${p.rms_mm.toFixed(3)} mm, ${p.inliers}/${p.points} points, ${p.sheet}`),
    r.predicted ? `predicted misalignment sigma (calibration alone): angle ${r.predicted.angle_deg.toFixed(4)} deg, ` +
      `offset ${r.predicted.offset_mm.toFixed(4)} mm` : "no misalignment predicted (fewer than two beams of two planes)",
    ...r.warnings.map((w) => `WARNING: ${w}`)];
  $("result").textContent = lines.join("\n");
}

async function act(fn) {
  try { $("error").textContent = ""; await fn(); await refresh(); } catch (err) { $("error").textContent = err.message; }
}

function showCheck(r) {
  const s = r.summary;
  const f = (v, d) => (v === null || v === undefined ? "-" : v.toFixed(d));
  const lines = r.poses.map((p) => p.found
    ? `${p.capture}: angle ${f(p.angle_deg, 4)} deg (sigma ${f(p.angle_sigma_deg, 4)}), offset ${f(p.offset_mm, 3)} mm ` +
      `(sigma ${f(p.offset_sigma_mm, 3)})` +
      (p.radius_error_mm ? Object.entries(p.radius_error_mm).map(([k, v]) => `, radius ${k} ${v >= 0 ? "+" : ""}${v.toFixed(3)} mm`).join("") : "") +
      (p.failed.length ? `: FAILED: ${p.failed.join("; ")}` : ": ok")
    : `${p.capture}: not measured: ${p.reason}`);
  lines.push(s.healthy ? `HEALTHY: ${s.measured} poses within what the calibration claims`
    : "CALIBRATION CHECK FAILED: calibrate again (a plane or the camera may have moved)");
  $("check-result").textContent = lines.join("\n");
  $("check-result").className = `proposal ${s.healthy ? "" : "error"}`;
}

$("cap-bar").onclick = () => act(() => api("POST", "/calibration/capture?kind=bar"));
$("check").onclick = () => act(async () => {
  const r = $("bar-radius").value;
  showCheck(await api("POST", `/calibration/check${r ? `?radius_mm=${encodeURIComponent(r)}` : ""}`));
});
$("cap-camera").onclick = () => act(() => api("POST", "/calibration/capture?kind=camera"));
// Compute takes up to a minute: the button says so meanwhile, and nothing else is started.
$("compute").onclick = () => act(async () => {
  const b = $("compute");
  b.disabled = true;
  b.textContent = "Computing… (up to a minute)";
  document.body.classList.add("busy");
  try {
    computed = await api("POST", "/calibration/compute");
    showVerdict(computed);
    show(computed);
  } finally {
    b.textContent = "Compute";
    document.body.classList.remove("busy");
    showRole();
  }
});
$("save").onclick = () => act(async () => {
  if (computed && !computed.good_enough && !confirm("This calibration is NOT GOOD ENOUGH for the tolerances: " +
      "the station would measure with it, but could not hold the beams to them. Save it anyway?")) return;
  const r = await api("POST", "/calibration/save");
  $("result").textContent += `\nsaved to ${r.path}`;
});
$("clear").onclick = () => act(async () => {
  if (!confirm("Delete every capture and the computed result?")) return;
  await api("DELETE", "/calibration");
  computed = null;
  showRole();
  $("verdict").hidden = true;
  $("result").textContent = "no result yet";
});
act(async () => {});
