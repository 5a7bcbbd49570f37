// Plain words for proposals and a small convergence plot; no dependencies.

export function describeSteps(p) {
  // Consecutive parts of one split move read as one: "rotate L by 12.0 deg about G (3 moves)".
  const groups = [];
  for (const s of p.steps) {
    const last = groups[groups.length - 1];
    if (last && last.cylinder === s.cylinder && last.kind === s.kind) { last.parts.push(s); continue; }
    groups.push({ cylinder: s.cylinder, kind: s.kind, parts: [s] });
  }
  let pivotSaid = false;
  const lines = groups.map((g) => {
    const n = g.parts.length > 1 ? ` (${g.parts.length} moves)` : "";
    if (g.kind === "rotate") {
      const angle = g.parts.reduce((a, s) => a + s.angle_deg, 0);
      const pivot = pivotSaid ? "" : " (G, the pivot: the middle of the beam's two axis points)";
      pivotSaid = true;
      return `rotate ${g.cylinder} by ${angle.toFixed(2)} deg about G${n}${pivot}`;
    }
    const v = g.parts.reduce((a, s) => a.map((x, i) => x + s.vector_mm[i]), [0, 0, 0]);
    const target = p.mode === "hold" ? "the held beam's axis" : "the alignment line";
    const words = (p.translation_words || {})[g.cylinder];
    return `move ${g.cylinder} ${Math.hypot(...v).toFixed(2)} mm toward ${target}${n}${words ? `: ${words}` : ""}`;
  });
  // The prediction only where it says something: a smaller step's, or a mode's residual
  // (a full move otherwise leaves the beams coaxial, as planned).
  const pr = p.predicted;
  if (p.fraction < 1 || pr.angle_deg >= 0.0005 || pr.offset_mm >= 0.005) {
    lines.push(`predicted after${p.fraction < 1 ? " this smaller step" : ""}: ${pr.angle_deg.toFixed(3)} deg, ${pr.offset_mm.toFixed(2)} mm (${p.mode} mode)`);
  }
  return lines.join("\n");
}

// The limits a proposal was checked against, in a word; the figures on demand.
export function limitsLine(p) {
  return p.checked ? "within the limits (steps, workspace, each arm's soft limits)" : "";
}

// The Approve button says what it starts: per arm, the whole rotation and translation, and
// the time at the arms' speeds ("Approve L: rotate 4.15 deg, move 51.9 mm, about 14 s").
export function approveLabel(p) {
  const arms = new Map();
  for (const s of p.steps) {
    const a = arms.get(s.cylinder) || { deg: 0, v: [0, 0, 0] };
    if (s.kind === "rotate") a.deg += Math.abs(s.angle_deg);
    else a.v = a.v.map((x, i) => x + s.vector_mm[i]);
    arms.set(s.cylinder, a);
  }
  const parts = [...arms].map(([arm, a]) => {
    const what = [];
    if (a.deg > 0) what.push(`rotate ${a.deg.toFixed(2)} deg`);
    const mm = Math.hypot(...a.v);
    if (mm > 0) what.push(`move ${mm.toFixed(1)} mm`);
    return `${arm}: ${what.join(", ")}`;
  });
  return `Approve ${parts.join("; ")}, about ${Math.max(1, Math.round(p.duration_s))} s`;
}

// A beam's direction as two angles an operator can picture: its yaw (turn about the
// camera's vertical axis, from the camera's x axis toward its optical axis) and its pitch
// (up from the camera's horizontal plane), the sign of the direction taken along +x.
export function directionAngles(d) {
  const [x, y, z] = d[0] < 0 ? d.map((v) => -v) : d;
  const deg = 180 / Math.PI;
  return { yaw: Math.atan2(z, x) * deg, pitch: Math.atan2(-y, Math.hypot(x, z)) * deg };
}

export function drawPlot(canvas, history, tolerance) {
  const ctx = canvas.getContext("2d");
  const w = canvas.width, h = canvas.height;
  ctx.clearRect(0, 0, w, h);
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillStyle = "#b8bfca";
  if (!history.length) { ctx.fillText("no steps yet", 8, 16); return; }
  // Log scale: misalignment falls by orders of magnitude per step.
  const series = [
    { key: "angle_deg", colour: "#ff9f40", label: "angle deg" },
    { key: "offset_mm", colour: "#36a2eb", label: "offset mm" },
  ];
  const vals = history.flatMap((s) => [s.before, s.measured]).flatMap((m) => [m.angle_deg, m.offset_mm]).filter((v) => v > 0);
  const tols = tolerance ? [tolerance.angle_deg, tolerance.offset_mm] : [];
  const lo = Math.log10(Math.min(...vals, ...tols, 0.01)), hi = Math.log10(Math.max(...vals, 1));
  const x = (i) => 24 + (i * (w - 96)) / Math.max(1, history.length);
  const y = (v) => h - 14 - ((Math.log10(Math.max(v, 1e-4)) - lo) / (hi - lo || 1)) * (h - 24);
  let lastTolY = -Infinity;  // the tolerance labels, kept apart where the two lines are close
  series.forEach((s, k) => {
    ctx.strokeStyle = s.colour; ctx.fillStyle = s.colour; ctx.beginPath();
    const pts = [history[0].before[s.key], ...history.map((st) => st.measured[s.key])];
    pts.forEach((v, i) => (i ? ctx.lineTo(x(i), y(v)) : ctx.moveTo(x(i), y(v))));
    ctx.stroke();
    // Each point's value beside it, the last one at the right edge with the series' name.
    pts.forEach((v, i) => ctx.fillText(v.toFixed(s.key === "angle_deg" ? 3 : 2), x(i) + 3, y(v) - 3));
    ctx.fillText(s.label, w - 70, 12 + 12 * k);
    if (tolerance) {  // the tolerance, dashed in the series' colour
      ctx.setLineDash([4, 3]); ctx.beginPath();
      ctx.moveTo(24, y(tolerance[s.key])); ctx.lineTo(w - 72, y(tolerance[s.key])); ctx.stroke();
      ctx.setLineDash([]);
      const ty = Math.abs(y(tolerance[s.key]) + 4 - lastTolY) < 12 ? lastTolY + 12 : y(tolerance[s.key]) + 4;
      ctx.fillText(`tol ${tolerance[s.key]}`, w - 70, ty);
      lastTolY = ty;
    }
  });
  ctx.fillStyle = "#b8bfca";
  ctx.fillText("step", 4, h - 2);
}
