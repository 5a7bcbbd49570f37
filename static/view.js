// Plain words for proposals and a small convergence plot; no dependencies.

export function describeSteps(p) {
  // Consecutive parts of one split move read as one: "rotate L by 12.0 deg about G (3 moves)".
  const groups = [];
  for (const s of p.steps) {
    const last = groups[groups.length - 1];
    if (last && last.cylinder === s.cylinder && last.kind === s.kind) { last.parts.push(s); continue; }
    groups.push({ cylinder: s.cylinder, kind: s.kind, parts: [s] });
  }
  const lines = groups.map((g) => {
    const n = g.parts.length > 1 ? ` (${g.parts.length} moves)` : "";
    if (g.kind === "rotate") {
      const angle = g.parts.reduce((a, s) => a + s.angle_deg, 0);
      return `rotate ${g.cylinder} by ${angle.toFixed(2)} deg about G${n}`;
    }
    const v = g.parts.reduce((a, s) => a.map((x, i) => x + s.vector_mm[i]), [0, 0, 0]);
    const target = p.mode === "hold" ? "the held beam's axis" : "the alignment line";
    return `move ${g.cylinder} ${Math.hypot(...v).toFixed(2)} mm toward ${target}${n}`;
  });
  const pr = p.predicted;
  lines.push(`predicted after: ${pr.angle_deg.toFixed(3)} deg, ${pr.offset_mm.toFixed(2)} mm (${p.mode} mode)`);
  return lines.join("\n");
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

export function drawPlot(canvas, history) {
  const ctx = canvas.getContext("2d");
  const w = canvas.width, h = canvas.height;
  ctx.clearRect(0, 0, w, h);
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillStyle = "#8b93a0";
  if (!history.length) { ctx.fillText("no steps yet", 8, 16); return; }
  // Log scale: misalignment falls by orders of magnitude per step.
  const series = [
    { key: "angle_deg", colour: "#ff9f40", label: "angle deg" },
    { key: "offset_mm", colour: "#36a2eb", label: "offset mm" },
  ];
  const vals = history.flatMap((s) => [s.before, s.measured]).flatMap((m) => [m.angle_deg, m.offset_mm]).filter((v) => v > 0);
  const lo = Math.log10(Math.min(...vals, 0.01)), hi = Math.log10(Math.max(...vals, 1));
  const x = (i) => 24 + (i * (w - 32)) / Math.max(1, history.length);
  const y = (v) => h - 14 - ((Math.log10(Math.max(v, 1e-4)) - lo) / (hi - lo || 1)) * (h - 24);
  series.forEach((s, k) => {
    ctx.strokeStyle = s.colour; ctx.fillStyle = s.colour; ctx.beginPath();
    const pts = [history[0].before[s.key], ...history.map((st) => st.measured[s.key])];
    pts.forEach((v, i) => (i ? ctx.lineTo(x(i), y(v)) : ctx.moveTo(x(i), y(v))));
    ctx.stroke();
    ctx.fillText(s.label, w - 80, 12 + 12 * k);
  });
  ctx.fillStyle = "#8b93a0";
  ctx.fillText("step", 4, h - 2);
}
