// Plotly traces of a scenario's geometry (mm, world frame) shared by the scenario and
// job views.

export function meshTrace(geo, opacity = 0.35) {
  const v = geo.mesh.vertices_mm;
  const f = geo.mesh.faces;
  return {
    type: "mesh3d",
    name: "liver surface",
    x: v.map((p) => p[0]),
    y: v.map((p) => p[1]),
    z: v.map((p) => p[2]),
    i: f.map((t) => t[0]),
    j: f.map((t) => t[1]),
    k: f.map((t) => t[2]),
    color: "#c9736b",
    opacity,
    flatshading: false,
    hoverinfo: "name",
    showlegend: true,
  };
}

export function tumorTrace(geo) {
  const p = geo.tumors.points_mm;
  return {
    type: "scatter3d",
    mode: "markers",
    name: `tumors (${new Set(geo.tumors.tumor).size})`,
    x: p.map((q) => q[0]),
    y: p.map((q) => q[1]),
    z: p.map((q) => q[2]),
    marker: { size: 2, color: "#f2b705", opacity: 0.9 },
    text: geo.tumors.tumor.map((t) => `tumor ${t + 1}`),
    hoverinfo: "text",
  };
}

export function workspaceTrace(geo, { byReach = true, size = 3 } = {}) {
  const w = geo.workspace;
  const p = w.positions_mm;
  const reach = w.tumor_points_in_reach;
  const trace = {
    type: "scatter3d",
    mode: "markers",
    name: "workspace vertices",
    x: p.map((q) => q[0]),
    y: p.map((q) => q[1]),
    z: p.map((q) => q[2]),
    hoverinfo: "text",
    text: reach.map(
      (n, i) =>
        `vertex ${i}: ${n} tumor points in reach` +
        (w.in_main_component[i] ? "" : " (not connected to the main graph)"),
    ),
    marker: { size, color: "#8c959f", opacity: 0.6 },
  };
  if (byReach) {
    trace.name = "workspace (tumor points in reach)";
    trace.marker = {
      size,
      color: reach.map((n, i) => (w.in_main_component[i] ? n : -1)),
      colorscale: "Viridis",
      cmin: 0,
      showscale: true,
      colorbar: { title: { text: "in reach" }, len: 0.6, thickness: 12 },
      opacity: 0.9,
    };
  }
  return trace;
}

export function boxTrace(geo) {
  const [lo, hi] = geo.anatomy_box_mm;
  const c = (b) => [b & 1 ? hi[0] : lo[0], b & 2 ? hi[1] : lo[1], b & 4 ? hi[2] : lo[2]];
  const edges = [];
  for (let a = 0; a < 8; a++) for (const bit of [1, 2, 4]) if (!(a & bit)) edges.push([a, a | bit]);
  const x = [], y = [], z = [];
  for (const [a, b] of edges) {
    for (const q of [c(a), c(b)]) {
      x.push(q[0]);
      y.push(q[1]);
      z.push(q[2]);
    }
    x.push(null);
    y.push(null);
    z.push(null);
  }
  return {
    type: "scatter3d",
    mode: "lines",
    name: "anatomy box",
    x, y, z,
    line: { color: "#57606a", width: 2 },
    hoverinfo: "name",
  };
}

export function layout3d(title) {
  return {
    title: title ? { text: title, font: { size: 14 } } : undefined,
    margin: { l: 0, r: 0, t: title ? 30 : 0, b: 0 },
    scene: {
      aspectmode: "data",
      xaxis: { title: { text: "x (mm)" } },
      yaxis: { title: { text: "y (mm)" } },
      zaxis: { title: { text: "z (mm)" } },
    },
    legend: { orientation: "h", y: 0 },
    uirevision: "keep",
  };
}

export const plotConfig = { responsive: true, displaylogo: false };

export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") node.className = v;
    else if (k === "text") node.textContent = v;
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children) if (c !== null && c !== undefined) node.append(c);
  return node;
}

export function fmt(x, digits = 1) {
  if (x === null || x === undefined || Number.isNaN(x)) return "–";
  if (typeof x !== "number") return String(x);
  return x.toFixed(digits);
}
