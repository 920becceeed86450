// Jobs: the list, the new-job form (from /openapi.json), and one job's live view over
// Server-Sent Events (path, probe, detection against arc length, max EI, an occupancy
// projection, the state), with cancel, result and MCAP links; a finished job replays.
import { ApiError, download, follow, get, request } from "./api.js";
import { buildForm } from "./form.js";
import { el, fmt, layout3d, meshTrace, plotConfig, tumorTrace, workspaceTrace } from "./scene.js";

const TERMINAL = ["succeeded", "failed", "cancelled"];

export async function showJobs({ view, openapi }, params) {
  const formCard = el("section", { class: "card", "aria-labelledby": "nj-title" },
    el("h2", { id: "nj-title", text: "New sensing job" }));
  const listCard = el("section", { class: "card", "aria-labelledby": "jl-title" },
    el("h2", { id: "jl-title", text: "Jobs" }));
  view.append(el("div", { class: "grid" }, listCard, formCard));
  const [{ scenarios }, { jobs }] = await Promise.all([get("/scenarios"), get("/jobs?limit=50")]);
  newJobForm(openapi, formCard, scenarios.map((s) => s.id), params.get("scenario"));
  const table = el("table", { id: "job-table" },
    el("thead", {}, el("tr", {}, ...["job", "kind", "state", "method", "scenario", "iteration", "created"]
      .map((h) => el("th", { scope: "col", text: h })))));
  const body = el("tbody");
  for (const j of jobs) {
    const p = j.params || {};
    body.append(el("tr", {},
      el("th", { scope: "row" }, el("a", { href: `#/jobs/${j.id}`, text: j.id.slice(0, 8) })),
      el("td", { text: j.kind }),
      el("td", { class: `state state-${j.state}`, text: j.state }),
      el("td", { text: p.method ?? "–" }),
      el("td", { text: p.scenario_id ?? p.case_id ?? "–" }),
      el("td", { text: j.progress?.iteration ?? "–" }),
      el("td", { text: new Date(j.created_at * 1000).toLocaleString() })));
  }
  table.append(body);
  listCard.append(jobs.length ? el("div", { class: "scroll" }, table) : el("p", { text: "No jobs yet." }));
}

function newJobForm(openapi, card, scenarioIds, preset) {
  const schema = openapi.components.schemas.JobCreate;
  const form = el("form", { id: "job-form", novalidate: true });
  const fields = el("div");
  form.append(fields);
  const collect = buildForm(openapi, schema, fields, {
    choices: { scenario_id: scenarioIds },
    overrides: preset ? { scenario_id: preset } : {},
  });
  const out = el("p", { id: "job-form-error", class: "error", role: "alert" });
  form.append(el("button", { type: "submit", id: "job-submit", text: "Start job" }), out);
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    out.textContent = "";
    const { body, errors } = collect();
    if (errors.length) {
      out.textContent = errors.join("\n");
      return;
    }
    try {
      const job = await request("POST", "/jobs", { json: body });
      location.hash = `#/jobs/${job.id}`;
    } catch (err) {
      out.textContent = err instanceof ApiError ? err.detail : err.message;
    }
  });
  card.append(el("p", { class: "hint", text: "Fields, bounds and defaults come from the server's OpenAPI schema; only changed fields are sent." }), form);
}

function pathOf(iterations) {
  const path = [];
  for (const it of iterations) {
    for (const [k, v] of (it.segment || []).entries()) {
      if (k === 0 && path.length && path[path.length - 1] === v) continue;
      path.push(v);
    }
  }
  return path;
}

export async function showJob({ view }, jobId) {
  const abort = new AbortController();
  const job = await get(`/jobs/${jobId}`);
  const p = job.params || {};
  const stateEl = el("span", { id: "job-state", class: `state state-${job.state}`, text: job.state });
  const facts = el("dl", { class: "facts", id: "job-facts" });
  const cancelBtn = el("button", { type: "button", id: "job-cancel", class: "secondary", text: "Cancel job" });
  const resultLink = el("a", { id: "job-result", href: `/jobs/${jobId}/result`, text: "result JSON", hidden: true });
  const mcapLink = el("a", { id: "job-mcap", href: `/jobs/${jobId}/log.mcap`, text: "MCAP log (Foxglove)", hidden: true });
  const message = el("p", { id: "job-message", role: "status", "aria-live": "polite" });
  for (const a of [resultLink, mcapLink]) {
    a.addEventListener("click", (ev) => {
      ev.preventDefault();
      const name = a === resultLink ? `${jobId}.json` : `${jobId}.mcap`;
      download(a.getAttribute("href"), name).catch((err) => (message.textContent = err.message));
    });
  }
  const header = el("section", { class: "card", "aria-labelledby": "job-title" },
    el("h2", { id: "job-title" }, `Job ${jobId.slice(0, 8)} · `, stateEl),
    el("p", { class: "hint", text: `${job.kind}${p.method ? ` · ${p.method}` : ""}${p.scenario_id ? ` on ${p.scenario_id}` : ""} · id ${jobId}` }),
    el("div", { class: "actions" }, cancelBtn, resultLink, mcapLink), message, facts);
  view.append(el("p", {}, el("a", { href: "#/jobs", text: "← all jobs" })), header);
  cancelBtn.addEventListener("click", async () => {
    cancelBtn.disabled = true;
    try {
      const j = await request("DELETE", `/jobs/${jobId}`);
      message.textContent = j.state === "running" ? "Cancellation requested; the job stops at its next iteration." : `Job ${j.state}.`;
    } catch (err) {
      message.textContent = err instanceof ApiError ? err.detail : err.message;
    }
  });

  const ui = { kind: "job", id: jobId, state: job.state, iterations: 0, pathVertices: 0, renders: [], replayed: false, occupancyIteration: null };
  window.anatomapUI.view = ui;
  const setState = (state, error) => {
    ui.state = state;
    stateEl.textContent = state;
    stateEl.className = `state state-${state}`;
    cancelBtn.disabled = TERMINAL.includes(state);
    cancelBtn.hidden = TERMINAL.includes(state);
    resultLink.hidden = state !== "succeeded";
    mcapLink.hidden = job.kind !== "sense" || state === "queued";
    if (error) message.textContent = error;
  };
  setState(job.state, job.error);

  if (job.kind !== "sense") {
    await follow(`/jobs/${jobId}/events`, (ev) => {
      if (ev.event === "state") setState(ev.data.state, ev.data.error);
    }, { signal: abort.signal, done: () => TERMINAL.includes(ui.state) }).catch((e) => (message.textContent = e.message));
    return () => abort.abort();
  }

  const plot3d = el("div", { id: "live3d", class: "plot3d", role: "img", "aria-label": "3D view: liver, tumors, the probe's path so far and the probe" });
  const detPlot = el("div", { id: "live-detection", class: "plot2d", role: "img", "aria-label": "detected fraction of tumor points against arc length" });
  const eiPlot = el("div", { id: "live-ei", class: "plot2d", role: "img", "aria-label": "maximum expected improvement per iteration" });
  const occPlot = el("div", { id: "live-occupancy", class: "plot2d", role: "img", "aria-label": "occupancy map, maximum projection" });
  const slider = el("input", { id: "replay-slider", type: "range", min: "0", max: "0", value: "0", step: "1", "aria-label": "iteration shown", disabled: true });
  const sliderOut = el("output", { id: "replay-value", for: "replay-slider", text: "" });
  const replayBtn = el("button", { type: "button", id: "replay", class: "secondary", text: "Replay", disabled: true });
  view.append(
    el("div", { class: "grid" },
      el("section", { class: "card", "aria-labelledby": "l3-title" }, el("h2", { id: "l3-title", text: "Path and probe" }), plot3d,
        el("div", { class: "replay" }, replayBtn, el("label", { for: "replay-slider", text: "Iteration" }), slider, sliderOut)),
      el("section", { class: "card", "aria-labelledby": "occ-title" }, el("h2", { id: "occ-title", text: "Occupancy map" }), occPlot,
        el("p", { class: "hint", id: "occ-hint", text: "Maximum of the occupancy mean along the lattice's thinnest axis." }))),
    el("div", { class: "plots" },
      el("section", { class: "card", "aria-labelledby": "det-title" }, el("h2", { id: "det-title", text: "Detection" }), detPlot),
      el("section", { class: "card", "aria-labelledby": "ei-title" }, el("h2", { id: "ei-title", text: "Max EI" }), eiPlot)));

  const geo = await get(`/ui/api/scenarios/${encodeURIComponent(p.scenario_id)}/geometry`);
  const pos = geo.workspace.positions_mm;
  const base = [meshTrace(geo, 0.2), workspaceTrace(geo, { byReach: false, size: 2 }), tumorTrace(geo)];
  const layout = layout3d();
  await Plotly.newPlot(plot3d, [...base, pathTrace([], pos), probeTrace(null, pos)], layout, plotConfig);
  const lay2 = (x, y) => ({ margin: { l: 50, r: 10, t: 10, b: 40 }, xaxis: { title: { text: x } }, yaxis: { title: { text: y } }, uirevision: "keep" });
  await Plotly.newPlot(detPlot, [{ type: "scatter", mode: "lines+markers", name: "detected", x: [], y: [] }], { ...lay2("arc length (mm)", "detected fraction"), yaxis: { title: { text: "detected fraction" }, range: [0, 1.02] } }, plotConfig);
  await Plotly.newPlot(eiPlot, [{ type: "scatter", mode: "lines+markers", name: "max EI", x: [], y: [] }], lay2("iteration", "max EI"), plotConfig);
  await Plotly.newPlot(occPlot, [{ type: "heatmap", z: [[null]], colorscale: "Hot", reversescale: true, zmin: 0, zmax: 1, colorbar: { title: { text: "P(tumor)" } } }], lay2("", ""), plotConfig);

  let iterations = [];
  let attempt = null;
  let shown = -1; // index of the last iteration drawn; -1: follow the latest
  let pending = false;
  let live = !TERMINAL.includes(job.state);

  const draw = () => {
    pending = false;
    const upto = shown < 0 ? iterations.length : Math.min(shown + 1, iterations.length);
    const its = iterations.slice(0, upto);
    const path = pathOf(its);
    Plotly.restyle(plot3d, { x: [path.map((v) => pos[v][0])], y: [path.map((v) => pos[v][1])], z: [path.map((v) => pos[v][2])] }, [3]);
    const probe = path.length ? path[path.length - 1] : null;
    Plotly.restyle(plot3d, probeXYZ(probe, pos), [4]);
    Plotly.restyle(detPlot, { x: [its.map((i) => i.arc_length_mm)], y: [its.map((i) => i.detection_fraction)] });
    Plotly.restyle(eiPlot, { x: [its.map((i) => i.iteration)], y: [its.map((i) => i.max_ei)] });
    const last = its[its.length - 1];
    facts.replaceChildren(...[
      ["iteration", last ? last.iteration : "–"],
      ["arc length", last ? `${fmt(last.arc_length_mm)} mm` : "–"],
      ["detected", last ? `${fmt(100 * last.detection_fraction)} %` : "–"],
      ["max EI", last ? fmt(last.max_ei, 4) : "–"],
      ["path vertices", path.length],
      ["probe at vertex", probe ?? "–"],
    ].flatMap(([k, v]) => [el("dt", { text: k }), el("dd", { text: String(v) })]));
    ui.iterations = iterations.length;
    ui.pathVertices = path.length;
    ui.renders.push({ state: ui.state, pathVertices: path.length, shown: its.length });
    if (!slider.matches(":active")) slider.value = String(Math.max(0, upto - 1));
    slider.max = String(Math.max(0, iterations.length - 1));
    sliderOut.textContent = last ? `${last.iteration}` : "";
    if (last) requestOccupancy(last.iteration);
  };
  const schedule = () => {
    if (!pending) {
      pending = true;
      requestAnimationFrame(draw);
    }
  };

  let occBusy = false;
  let occWanted = null;
  const requestOccupancy = (iteration) => {
    occWanted = iteration;
    if (occBusy) return;
    occBusy = true;
    const it = occWanted;
    get(`/ui/api/jobs/${jobId}/occupancy?iteration=${it}`, { signal: abort.signal })
      .then((occ) => {
        ui.occupancyIteration = occ.iteration;
        Plotly.restyle(occPlot, { x: [occ.u_mm], y: [occ.v_mm], z: [occ.max] });
        Plotly.relayout(occPlot, { "xaxis.title.text": `${occ.u_axis} (mm)`, "yaxis.title.text": `${occ.v_axis} (mm)`, "yaxis.scaleanchor": "x" });
        document.getElementById("occ-hint").textContent = `Iteration ${occ.iteration}: maximum of the occupancy mean along ${occ.axis} over ${occ.points} lattice points (${occ.lattice_mm} mm).`;
      })
      .catch(() => {})
      .finally(() => {
        occBusy = false;
        if (occWanted !== it && !abort.signal.aborted) setTimeout(() => requestOccupancy(occWanted), live ? 500 : 0);
      });
  };

  // Replay: the run redrawn over REPLAY_MS, frames skipped when drawing is slow.
  const REPLAY_MS = 4000;
  let replayStart = null;
  const replayTick = () => {
    if (abort.signal.aborted || replayStart === null) return;
    const n = iterations.length;
    const k = Math.min(n - 1, Math.floor(((performance.now() - replayStart) / REPLAY_MS) * n));
    if (k !== shown) {
      shown = k;
      draw();
    }
    if (k < n - 1) requestAnimationFrame(replayTick);
    else {
      replayStart = null;
      ui.replayed = true;
      replayBtn.disabled = false;
    }
  };
  const replay = () => {
    if (!iterations.length) return;
    live = false;
    replayBtn.disabled = true;
    shown = -2; // differs from every index: the first tick draws
    replayStart = performance.now();
    requestAnimationFrame(replayTick);
  };
  replayBtn.addEventListener("click", replay);
  slider.addEventListener("input", () => {
    replayStart = null;
    replayBtn.disabled = false;
    shown = Number(slider.value);
    schedule();
  });

  const opened = performance.now();
  follow(`/jobs/${jobId}/events`, (ev) => {
    const d = ev.data;
    if (ev.event === "iteration") {
      if (attempt !== null && d.attempt !== attempt) iterations = [];
      attempt = d.attempt;
      iterations.push(d);
      schedule();
    } else if (ev.event === "state") {
      setState(d.state, d.error);
      if (d.state === "running" && d.attempt !== undefined && d.attempt !== attempt) {
        iterations = [];
        attempt = d.attempt ?? attempt;
      }
    }
  }, { signal: abort.signal, done: () => TERMINAL.includes(ui.state) })
    .then(() => {
      slider.disabled = false;
      replayBtn.disabled = false;
      // A job that was already over when the page opened replays its run.
      if (!live || performance.now() - opened < 1000) replay();
      else schedule();
    })
    .catch((err) => (message.textContent = `event stream: ${err.message}`));
  return () => abort.abort();
}

function pathTrace(path, pos) {
  return {
    type: "scatter3d",
    mode: "lines",
    name: "path",
    x: path.map((v) => pos[v][0]),
    y: path.map((v) => pos[v][1]),
    z: path.map((v) => pos[v][2]),
    line: { color: "#0a58ca", width: 6 },
  };
}

function probeXYZ(v, pos) {
  const q = v === null ? [] : [pos[v]];
  return { x: [q.map((p) => p[0])], y: [q.map((p) => p[1])], z: [q.map((p) => p[2])] };
}

function probeTrace(v, pos) {
  const xyz = probeXYZ(v, pos);
  return {
    type: "scatter3d",
    mode: "markers",
    name: "probe",
    x: xyz.x[0],
    y: xyz.y[0],
    z: xyz.z[0],
    marker: { size: 8, color: "#e8590c", symbol: "diamond" },
  };
}
