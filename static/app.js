// The operator page: one WebSocket for frames and state, REST for actions.
// The token comes from the page's URL (?token=...), as printed by `trussalign serve`.
import { approveLabel, describeSteps, directionAngles, drawPlot, limitsLine } from "/static/view.js";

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
let proposal = null;
let lastStatus = null;
let frameUrl = null;
// The page's truth about its own connection: when the last frame arrived, and whether the
// station answers. Nothing shown may look live when it is not.
let lastFrameAt = Date.now();  // a second of grace for the first frame
let lostSince = null;
let tokenRefused = false;
const STALE_MS = 1000;
const LAG_MS = 500;  // an image older than this is said to be late
const shownAt = [];  // when the last frames were shown (the page's display rate)
const COMMANDS = ["approve", "reject", "release", "auto", "alignment", "hold", "method"];
const DECIDING = new Set(["measuring", "proposed", "aligned"]);  // the states the loop's average is shown in
const REQUEST_TIMEOUT_MS = 5000;  // a request not answered by then is a station that does not answer
let role = null;  // this token's role, from /whoami: what the page lets it do
let shownFrame = null;  // the id of the frame on screen: an approval is given on it
let shownTimestamp = null;  // its capture time (s since the epoch): its age ticks from a timer
let shownMethod = "fit";  // the station's method as last shown (a declined switch goes back to it)

async function api(method, path, body) {
  let res;
  try {
    res = await fetch(`/api/v1${path}`, {
      method, headers: { Authorization: `Bearer ${token}`, "Content-Type": "application/json" },
      body: body === undefined ? undefined : JSON.stringify(body), signal: AbortSignal.timeout(REQUEST_TIMEOUT_MS),
    });
  } catch (err) {
    lost("the station does not answer");
    const why = err.name === "TimeoutError" ? ` within ${REQUEST_TIMEOUT_MS / 1000} s` : "";
    throw new Error(`the station did not answer ${method} ${path}${why}: use the hardware stop if the arms must stop`);
  }
  if (res.status === 401) refused("the station no longer accepts this page's token");
  const text = await res.text();
  const data = text ? JSON.parse(text) : null;
  if (!res.ok) throw new Error((data && data.detail) || `${res.status} ${res.statusText}`);
  return data;
}

function showError(err) { $("error").textContent = err ? String(err.message || err) : ""; }

function fmt(v, digits) { return v === null || v === undefined ? "-" : Number(v).toFixed(digits); }

function lost(why, reachable = false) {
  if (tokenRefused) return;
  if (lostSince === null) lostSince = new Date();
  const banner = $("connection");
  banner.textContent = reachable
    ? `The live image stopped at ${lostSince.toLocaleTimeString()} (${why}): what this page shows is not live. ` +
      "The station still answers; the e-stop works."
    : `Connection to the station lost since ${lostSince.toLocaleTimeString()} (${why}): ` +
      "what this page shows is not live, and commands, the e-stop included, may not reach the station. " +
      "Use the hardware emergency stop if the arms must stop.";
  banner.hidden = false;
  document.body.classList.add("stale");
  for (const id of COMMANDS) $(id).disabled = true;
  $("state").textContent = "disconnected";
  $("state").className = "badge fault";
  showBanner("disconnected", why);
}

function refused(why) {
  tokenRefused = true;
  const banner = $("connection");
  banner.textContent = `${why}: open the new URL that trussalign serve printed (the page has stopped retrying).`;
  banner.hidden = false;
  document.body.classList.add("stale");
  for (const id of COMMANDS) $(id).disabled = true;
  $("state").textContent = "no access";
  $("state").className = "badge fault";
}

function live() {
  if (lostSince === null || tokenRefused) return;
  lostSince = null;
  $("connection").hidden = true;
  document.body.classList.remove("stale");
  // What failed while the station was out of reach is over: the errors of then go.
  showError(null);
  for (const m of document.querySelectorAll(".msg")) m.remove();
  enableCommands();
}

// The commands not tied to a proposal: for an operator's token, while the page is live
// (Approve and Reject follow the proposal, in render).
function enableCommands() {
  const off = !mayOperate() || lostSince !== null || tokenRefused;
  for (const id of ["alignment", "hold", "method", "auto", "release"]) $(id).disabled = off;
}

// What this token may do, said once in the header; the commands it may not use stay
// disabled, each saying why. Until the role is known, none is enabled.
const mayOperate = () => role === "operator" || role === "admin";
function showRole() {
  const note = role === "viewer" ? "view only: this page's token is a viewer's (the e-stop works)"
    : role === "operator" ? "operator" : role === "admin" ? "admin" : "";
  $("role").textContent = note;
  $("role").hidden = !note;
  for (const id of COMMANDS) {
    if (!mayOperate()) { $(id).disabled = true; $(id).title = "needs an operator's token"; }
    else $(id).removeAttribute("title");
  }
  enableCommands();
  const calib = $("calibrate-link");
  calib.textContent = role === "admin" ? "calibration" : "calibration (needs an admin token)";
}

// The page's own watchdog, every 250 ms: no new frame for STALE_MS is a lost connection at
// once, whatever else answers (a frozen server, a hung event loop, a half-open link); the
// station's own word, when it answers within a second, is added. The age ticks here too.
let probing = false;
let lostReachable = false;  // whether the station answered the watchdog's last look
setInterval(() => {
  if (tokenRefused) return;
  if (shownTimestamp !== null) {
    const age = Date.now() - shownTimestamp * 1000;
    $("latency").textContent = fmt(age, 0);
  }
  const silent = Date.now() - lastFrameAt;
  if (silent <= STALE_MS) return;
  const why = `no new frame for ${(silent / 1000).toFixed(1)} s`;
  lost(why, lostReachable);
  if (probing) return;
  probing = true;
  fetch("/api/v1/status", { headers: { Authorization: `Bearer ${token}` }, signal: AbortSignal.timeout(1000) })
    .then((r) => (r.ok ? r.json() : null))
    .then((st) => {
      lostReachable = !!st;
      if (st && Date.now() - lastFrameAt > STALE_MS) lost(`${why}; the station is ${st.state}${st.reason ? ": " + st.reason : ""}`, true);
    })
    .catch(() => { lostReachable = false; })
    .finally(() => { probing = false; });
}, 250);

let answered = -1;  // the loop revision of the newest command answer shown

// The banner says every state in words, readable from across the room.
const STATE_WORDS = {
  measuring: "measuring: no move proposed",
  proposed: "a move is proposed: it waits for your approval",
  approved: "approved: the arms are about to move",
  executing: "the arms are moving: EMERGENCY STOP halts them",
  verifying: "verifying the move on the next frames",
  aligned: "coaxial within tolerance",
  estopped: "E-STOP ENGAGED: nothing moves until it is released",
  fault: "FAULT: nothing moves until it is released",
  disconnected: "DISCONNECTED: what this page shows is not live",
};

function showBanner(state, reason) {
  $("banner").className = `banner ${state}`;
  $("banner-state").textContent = state.toUpperCase();
  $("banner-words").textContent = (STATE_WORDS[state] || "") + (reason ? ` · ${reason}` : "");
}

let shownState = null;

// What just happened, for a few seconds (the banner keeps saying the state).
function toast(text, kind = "") {
  const t = document.createElement("div");
  t.className = `toast ${kind}`;
  t.dataset.testid = "toast";
  t.textContent = `${new Date().toLocaleTimeString()} ${text}`;
  t.onclick = () => t.remove();
  $("toasts").append(t);
  setTimeout(() => t.remove(), kind === "bad" ? 12000 : 6000);
}

function setState(state, reason) {
  if (state !== shownState) for (const m of document.querySelectorAll(".msg")) m.remove();
  if (shownState !== null && state !== shownState) {
    if (state === "estopped") toast("E-STOP ENGAGED: nothing moves until it is released", "bad");
    if (state === "fault") toast(`FAULT: ${reason || "see the banner"}`, "bad");
  }
  shownState = state;
  $("state").textContent = state;
  $("state").className = `badge ${state}`;
  showBanner(state, reason);
  $("reason").textContent = reason || "";
  $("release").hidden = !(state === "estopped" || state === "fault");
  $("release").textContent = state === "fault" ? "Clear fault" : "Release e-stop";
  // The e-stop shows when it is engaged; pressing it again stays possible.
  $("estop").classList.toggle("engaged", state === "estopped");
  $("estop").textContent = state === "estopped" ? "E-STOP ENGAGED" : "EMERGENCY STOP";
}

function render(meta) {
  lastFrameAt = Date.now();
  shownFrame = meta.frame_id;
  shownTimestamp = meta.timestamp;
  lostReachable = false;
  live();
  const st = meta.status;
  lastStatus = st;
  if (st.revision >= answered) setState(st.state, st.reason);  // never older news over an answer
  $("frame-id").textContent = `frame ${meta.frame_id}`;
  $("fps").textContent = fmt(st.frame_rate_hz, 1);
  // The page's own display rate (frames shown over the last 2 s), and a warning when the
  // image shown is older than LAG_MS: the 3-D view or a slow link can hold the page back.
  const now = Date.now();
  shownAt.push(now);
  while (shownAt.length && shownAt[0] < now - 2000) shownAt.shift();
  const rate = shownAt.length > 1 ? (shownAt.length - 1) / ((now - shownAt[0]) / 1000) : 0;
  $("display-rate").textContent = fmt(rate, 1);
  paceScene(rate, st.frame_rate_hz, now);
  const age = now - meta.timestamp * 1000;
  $("latency").textContent = fmt(age, 0);
  $("lag").hidden = !(age > LAG_MS);
  if (age > LAG_MS) $("lag").textContent = `The image is ${(age / 1000).toFixed(1)} s old: this page shows ${fmt(rate, 1)} frames/s of the station's ${fmt(st.frame_rate_hz, 1)}${$("viser").hidden ? "" : " (the 3-D view takes the browser's time; close it to catch up)"}.`;
  // While the loop decides (measuring, proposed, aligned): the numbers it decides on,
  // averaged over its stable frames, with their standard deviation and the tolerance. While
  // the arms move or stand stopped, and before the first average: this frame's, said so,
  // so that they follow the beams instead of freezing on the proposal's.
  const avg = DECIDING.has(st.state) ? st.averaged : null;
  const single = meta.measurement.misalignment;
  const mis = avg ? avg.misalignment : single;
  $("angle").textContent = mis ? fmt(mis.angle_deg, 3) : "-";
  $("offset").textContent = mis ? fmt(mis.offset_mm, 2) : "-";
  const tol = st.tolerance ? ` · tolerance ${fmt(st.tolerance.angle_deg, 3)} deg, ${fmt(st.tolerance.offset_mm, 2)} mm` : "";
  $("decided").textContent = avg
    ? `averaged over the last stable frames: ± ${fmt(avg.uncertainty.angle_deg, 3)} deg, ± ${fmt(avg.uncertainty.offset_mm, 2)} mm${tol}`
    : single ? `live: frame ${meta.frame_id} alone, not averaged${tol}`
    : `no live value: ${meta.measurement.cylinders.filter((c) => !c.found).map((c) => `${c.label} not found`).join(", ") || "no two beams"}`;
  $("numbers").className = avg ? "mis" : "mis live";
  $("banner-numbers").textContent = mis ? `${fmt(mis.angle_deg, 3)} deg · ${fmt(mis.offset_mm, 2)} mm ${avg ? "averaged" : "live"}` : "";
  const cs = st.calibration_sigma;
  $("decided").textContent += cs ? ` · the calibration alone ± ${fmt(cs.angle_deg, 3)} deg, ± ${fmt(cs.offset_mm, 2)} mm` : "";
  $("coaxial").textContent = st.state === "aligned" ? "coaxial within tolerance" : "";
  $("coaxial").className = st.state === "aligned" ? "tol ok" : "tol";
  $("beams").replaceChildren(...meta.measurement.cylinders.map((c) => {
    const tr = document.createElement("tr");
    const cells = c.found
      ? [c.note ? `${c.label}*` : c.label, angles(c.direction), fmt(c.direction_sigma_deg, 4), fmt(c.radius_mm, 2),
         fmt(c.axis_points_sigma_mm ? Math.max(...c.axis_points_sigma_mm) : c.position_sigma_mm, 3)]
      : [c.label, `not found: ${c.reason}`, "", "", ""];
    for (const v of cells) { const td = document.createElement("td"); td.textContent = v; tr.append(td); }
    if (c.note) tr.title = c.note;  // what decided between cylinders (the station's beam region): * and the row's tip
    return tr;
  }));
  $("camera-health").textContent = `camera ${st.camera.connected ? "ok" : "down"}${st.camera.error ? ": " + st.camera.error : ""}`;
  // The effective rate: frames measured of the camera's, and those dropped because what
  // was lit while they were exposed was not certain (never measured).
  const cam = st.camera;
  const why = Object.entries(cam.dropped || {}).filter(([, n]) => n).map(([k, n]) => `${k} ${n}`).join(", ");
  $("camera-rate").textContent = `${fmt(st.frame_rate_hz, 1)} of ${fmt(cam.rate_hz, 1)} frames/s measured` +
    (cam.dropped_total ? ` · ${cam.dropped_total} dropped (${why})` : "");
  // Dark frames: on or off, and in auto mode why (a beam needed them, the room is dark).
  $("dark-frames").textContent = `dark frames ${cam.background_subtraction ? "on" : "off"}` +
    (cam.background_why ? ` · ${cam.background_why}` : "");
  const warning = cam.exposure ? cam.exposure.warning : "";
  $("exposure-warning").hidden = !warning;
  $("exposure-warning").textContent = warning;
  // A beam jumping between frames with no move commanded: nothing is proposed meanwhile.
  $("unsteady").hidden = !st.unsteady;
  $("unsteady").textContent = st.unsteady ? `Not acted on: ${st.unsteady}` : "";
  // The audit log's writes failing (a full disk): the station runs on, and says so.
  const audit = st.audit.error || (st.audit.lost ? `audit log: ${st.audit.lost} events could not be recorded` : "");
  $("audit-warning").hidden = !audit;
  $("audit-warning").textContent = audit;
  $("serial-health").textContent = `serial ${st.serial.connected ? "ok" : "down"}${st.serial.alarm ? " · alarm " + st.serial.alarm : ""}`;
  showControllers(st);
  noteChanges(meta, st);
  if (!meta.proposal || !proposal || meta.proposal.id !== proposal.id) $("reject-form").hidden = true;
  proposal = meta.proposal;
  $("proposal").textContent = proposal
    ? `proposal ${proposal.id}\n${describeSteps(proposal)}${proposal.fraction < 1 ? `\n${Math.round(proposal.fraction * 100)} % of the whole move (a smaller step was asked for)` : ""}` +
      `\n${limitsLine(proposal)}\nmade ${fmt(meta.sent_at - proposal.created, 0)} s ago`
    : "none";
  $("limits").hidden = !proposal;
  $("limits-figures").textContent = proposal ? proposal.checked : "";
  $("approve").textContent = proposal ? approveLabel(proposal) : "Approve";
  $("approve").disabled = !proposal || st.auto || !mayOperate();
  $("reject").disabled = !proposal || st.auto || !mayOperate();
  $("auto").checked = st.auto;
  $("alignment").value = st.alignment_mode;
  $("method").value = shownMethod = st.method;
  const hold = $("hold");
  const labels = meta.measurement.cylinders.map((c) => c.label);
  if (hold.options.length !== labels.length) hold.replaceChildren(...labels.map((l) => new Option(l, l)));
  hold.value = st.hold;
  const move = meta.moves.length ? meta.moves[meta.moves.length - 1] : null;
  $("move").textContent = move ? describeMove(move) : "";
  // Executing: how far, and about how long is left at the arms' speeds (server clock).
  const running = move && move.state === "executing" && move.started_at !== null;
  $("progress").hidden = $("eta").hidden = !running;
  if (running) {
    $("progress").value = move.steps_done / move.steps_total;
    const left = Math.max(0, move.started_at + move.duration_s - meta.sent_at);
    $("eta").textContent = `step ${move.steps_done + 1} of ${move.steps_total}, about ${Math.ceil(left)} s left`;
  }
  $("history").replaceChildren(...meta.history.map((h) => {
    const li = document.createElement("li");
    li.textContent = `${fmt(h.before.angle_deg, 3)} deg ${fmt(h.before.offset_mm, 2)} mm → measured ${fmt(h.measured.angle_deg, 3)} deg ${fmt(h.measured.offset_mm, 2)} mm (predicted ${fmt(h.predicted.angle_deg, 3)} deg ${fmt(h.predicted.offset_mm, 2)} mm)${h.surprise ? " — far from the prediction" : ""}`;
    return li;
  }));
  drawPlot($("plot"), meta.history, st.tolerance);
}

// Toasts for what changed since the last frame: a move done (or far from its prediction,
// or failed), auto mode stopped. Nothing for what happened before the page opened.
const seenMoves = new Map();
let seenAuto = null;
function noteChanges(meta, st) {
  for (const m of meta.moves) {
    const now = `${m.state}${m.result ? " measured" : ""}`;  // a move's result comes after it is done
    const was = seenMoves.get(m.id);
    seenMoves.set(m.id, now);
    if (seenAuto === null || was === now || !(m.state === "failed" || m.result)) continue;
    if (m.state === "failed") toast(`proposal ${m.proposal_id}'s move failed: ${m.reason}`, "bad");
    else if (m.result && m.result.surprise) toast(`proposal ${m.proposal_id}'s move done, far from its prediction: measured ${fmt(m.result.measured.angle_deg, 3)} deg ${fmt(m.result.measured.offset_mm, 2)} mm, predicted ${fmt(m.result.predicted.angle_deg, 3)} deg ${fmt(m.result.predicted.offset_mm, 2)} mm`, "warn");
    else if (m.result) toast(`proposal ${m.proposal_id}'s move done: now ${fmt(m.result.measured.angle_deg, 3)} deg, ${fmt(m.result.measured.offset_mm, 2)} mm`, "good");
  }
  if (seenAuto === true && !st.auto) toast(st.reason && st.reason.startsWith("auto mode stopped") ? st.reason : "auto mode off", "warn");
  seenAuto = st.auto;
}

function angles(d) {
  const a = directionAngles(d);
  return `yaw ${a.yaw >= 0 ? "+" : ""}${a.yaw.toFixed(3)}°, pitch ${a.pitch >= 0 ? "+" : ""}${a.pitch.toFixed(3)}°`;
}

function describeMove(m) {
  // One id for the operator: the proposal's (each is executed at most once), as the audit log names it.
  let s = `proposal ${m.proposal_id}'s move: ${m.state}, ${m.steps_done} of ${m.steps_total} steps done`;
  if (m.reason) s += `\n${m.reason}`;
  if (m.result) {
    const r = m.result;
    s += `\nmeasured ${fmt(r.measured.angle_deg, 3)} deg ${fmt(r.measured.offset_mm, 2)} mm against predicted ${fmt(r.predicted.angle_deg, 3)} deg ${fmt(r.predicted.offset_mm, 2)} mm${r.surprise ? " (far from the prediction)" : ""}`;
  }
  return s;
}

function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/api/v1/stream?token=${encodeURIComponent(token)}`);
  ws.binaryType = "blob";
  let meta = null;
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") { meta = JSON.parse(ev.data); return; }
    const url = URL.createObjectURL(ev.data);
    const img = $("frame");
    img.onload = () => {
      if (frameUrl) URL.revokeObjectURL(frameUrl);
      frameUrl = url;
      if (meta) render(meta);
      ws.send("ack");  // ready for the next (newest) frame
    };
    img.src = url;
  };
  ws.onclose = (ev) => {
    if (ev.code === 4401 || ev.code === 4403) { refused(`the stream refused this page's token (${ev.reason})`); return; }
    lost("the stream closed");
    setTimeout(connect, 1000);
  };
}

async function loadAudit() {
  try {
    const h = await api("GET", "/history?limit=30");
    $("audit").replaceChildren(...h.audit.map((e) => {
      const li = document.createElement("li");
      li.textContent = `${new Date(e.ts * 1000).toLocaleTimeString()} ${e.kind}${e.who ? " by " + e.who : ""}${e.proposal_id ? " " + e.proposal_id : ""}${e.detail.state ? " " + e.detail.state : ""}${e.detail.reason ? ": " + e.detail.reason : ""}`;
      return li;
    }));
  } catch (err) { showError(err); }
}

// A command's error is shown at its control, time-stamped, until the state changes.
function showAt(control, err) {
  const host = control.closest(".buttons, label, header") || control;
  let msg = host.nextElementSibling;
  if (!msg || !msg.classList.contains("msg")) {
    msg = document.createElement("p");
    msg.className = "msg error";
    msg.setAttribute("role", "alert");
    host.after(msg);
  }
  msg.dataset.testid = `msg-${control.id}`;
  msg.textContent = `${new Date().toLocaleTimeString()} ${control.id}: ${String(err.message || err)}`;
}

// Each controller and its arms: protocol, boot id, heartbeat, homed; a Home button for an
// arm that lost its position; an e-stop a controller has not confirmed, said loudly.
let shownControllers = "";
function showControllers(st) {
  const waiting = st.estop && st.estop_unconfirmed.length ? st.estop_unconfirmed : [];
  $("estop-unconfirmed").hidden = !waiting.length;
  $("estop-unconfirmed").textContent = waiting.length
    ? `E-STOP NOT CONFIRMED by controller ${waiting.join(", ")}: use the hardware stop` : "";
  const key = JSON.stringify(st.controllers.map((c) => [c.url, c.protocol, c.boot, c.connected, c.alarm, c.arms.map((a) => [a.arm, a.homed])]));
  if (key === shownControllers) return;
  shownControllers = key;
  $("controllers").replaceChildren(...st.controllers.map((c) => {
    const li = document.createElement("li");
    const what = c.kind === "ur" ? "Universal Robots arm" : `protocol ${c.protocol}${c.boot ? ` · boot ${c.boot}` : ""}${c.heartbeat_ms ? ` · heartbeat ${c.heartbeat_ms} ms` : ""}`;
    li.textContent = `${c.url}: ${c.connected ? "connected" : "DOWN"} · ${what}${c.alarm ? ` · alarm ${c.alarm}` : ""} · arms `;
    for (const a of c.arms) {
      const span = document.createElement("span");
      span.textContent = `${a.arm} (${a.kind === "joint" ? a.mechanism + ", " + a.axes.join(" ") : "6 axes"}${a.homed ? "" : ", NOT HOMED"}) `;
      li.append(span);
      if (!a.homed) {
        const b = document.createElement("button");
        b.id = `home-${a.arm}`;
        b.dataset.testid = `home-${a.arm}`;
        b.className = "secondary";
        b.textContent = `Home arm ${a.arm}`;
        b.onclick = () => act(async () => {
          if (!confirm(`Home arm ${a.arm}? It drives its axes to their reference switches: check that its path is clear.`)) return;
          await api("POST", `/arms/${a.arm}/home`);
        }, b);
        li.append(b);
      }
    }
    return li;
  }));
}

async function act(fn, control) {
  try { showError(null); await fn(); } catch (err) { if (control) showAt(control, err); else showError(err); }
}

// The state shown changes on the command's own answer, not on the next frame.
$("estop").onclick = () => act(async () => {
  const r = await api("POST", "/estop");
  answered = r.revision;
  setState(r.state, r.reason);
}, $("estop"));
$("release").onclick = () => act(async () => {
  // Released only on purpose: the arms may move again once a proposal is approved.
  const what = shownState === "fault" ? "Clear the fault" : "Release the emergency stop";
  if (!confirm(`${what}? Check that the arms and the beams are clear first.`)) return;
  const r = await api("POST", "/estop/release");
  answered = r.revision;
  setState(r.state, "");
}, $("release"));
// Approved on the frame on screen: the station refuses it (409) if that view is stale.
$("approve").onclick = () => act(async () => {
  if (proposal) await api("POST", `/proposal/${proposal.id}/approve`, { frame_id: shownFrame });
}, $("approve"));
// Reject asks why (optional) and whether the next proposal should make a smaller step.
$("reject").onclick = () => {
  $("reject-form").hidden = false;
  $("reject-reason").focus();
};
$("reject-cancel").onclick = () => { $("reject-form").hidden = true; };
$("reject-form").onsubmit = (e) => {
  e.preventDefault();
  const id = proposal && proposal.id;
  act(async () => {
    if (!id) throw new Error("no open proposal to reject");
    await api("POST", `/proposal/${id}/reject`, { reason: $("reject-reason").value, fraction: Number($("reject-fraction").value) });
    $("reject-form").hidden = true;
    $("reject-reason").value = "";
    $("reject-fraction").value = "1";  // a smaller step is asked for each time
  }, $("reject"));
};
// Risky switches ask first; a switch declined goes back to what the station says.
$("auto").onchange = (e) => act(async () => {
  const on = e.target.checked;
  if (on && !confirm("Switch to auto mode? Each proposal will then be executed without your approval, " +
                     "until coaxial, a fault, an e-stop or the step limit.")) { e.target.checked = false; return; }
  e.target.closest("label").classList.add("pending");  // until the station's answer
  try { await api("PUT", "/mode", { auto: on }); } finally { e.target.closest("label").classList.remove("pending"); }
}, $("auto"));
$("alignment").onchange = (e) => act(() => api("PUT", "/mode", { alignment_mode: e.target.value }), $("alignment"));
$("hold").onchange = (e) => act(() => api("PUT", "/mode", { hold: e.target.value }), $("hold"));
$("method").onchange = (e) => act(async () => {
  if (e.target.value === "corners" && !confirm("Switch to the 1988 corners method? It is far less accurate " +
      "(about 0.6 deg and 20 mm on the station bench, against 0.007 deg and 0.02 mm): for comparison, not for alignment.")) {
    e.target.value = shownMethod;
    return;
  }
  await api("PUT", "/mode", { method: e.target.value });
}, $("method"));
// Downloads (the token goes in the header, never in a link): the 3-D scene, the history
// and the audit log (CSV and JSON), the current frame as the camera gave it.
for (const link of document.querySelectorAll("[data-download]")) {
  link.onclick = (e) => act(async () => {
    e.preventDefault();
    const res = await fetch(`/api/v1${link.dataset.download}`, { headers: { Authorization: `Bearer ${token}` } });
    if (!res.ok) throw new Error(`${link.textContent}: ${res.status}`);
    const a = document.createElement("a");
    a.href = URL.createObjectURL(await res.blob());
    a.download = link.dataset.file;
    a.click();
  });
}

// The 3-D view loads on demand (or with ?scene=1). Without a GPU each of its updates costs
// this page a render on its own thread, and the live image falls behind: while the page
// shows less than 90 % of the station's frames, the view's updates are slowed (its relay
// batches them: every 0.5 s, then 1, 2, 4 s), and after 10 s at the full rate sped up again.
const scene = { view: null, pace: 0, changedAt: 0, goodSince: 0 };
function paceScene(rate, stationRate, now) {
  if (!scene.view || !stationRate || now - scene.changedAt < 4000) return;  // the 2 s window refills first
  let pace = scene.pace;
  if (rate < 0.9 * stationRate) {
    pace = Math.min(4, pace ? pace * 2 : 0.5);
    scene.goodSince = now;
  } else if (pace && now - scene.goodSince > 10000) {
    pace = pace <= 0.5 ? 0 : pace / 2;
    scene.goodSince = now;
  }
  if (pace === scene.pace) return;
  scene.changedAt = now;
  api("POST", "/viser/pace", { view: scene.view, seconds: pace }).then(() => {
    scene.pace = pace;
    $("scene-pace").textContent = pace ? `3-D view: updated every ${pace} s, slowed so that the live image keeps up ` +
      "(this browser renders it without a GPU)" : "3-D view: live";
  }).catch(() => {});
}
function showScene() {
  api("GET", "/viser").then((v) => {
    if (!v.page) return;
    const f = $("viser");
    // viser listens on loopback only; its connection goes through this server, with the
    // token, and the id by which this page paces it.
    scene.view = Array.from(crypto.getRandomValues(new Uint8Array(12)), (b) => b.toString(16).padStart(2, "0")).join("");
    scene.changedAt = scene.goodSince = Date.now();
    const relay = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/api/v1/viser/ws?token=${encodeURIComponent(token)}&view=${scene.view}`;
    f.src = `${v.page}?websocket=${encodeURIComponent(relay)}`;
    f.hidden = false;
    $("scene-pace").hidden = false;
    $("show-scene").hidden = true;
  }).catch(showError);
}
$("show-scene").onclick = showScene;
if (params.get("scene") === "1") showScene();
$("calibrate-link").href = `/calibrate?token=${encodeURIComponent(token)}`;
api("GET", "/whoami").then((me) => { role = me.role; showRole(); }).catch(showError);
showRole();
connect();
loadAudit();
setInterval(loadAudit, 3000);
