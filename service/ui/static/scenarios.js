// Scenarios: the list (counts, provenance), one scenario in 3D, the upload form.
import { ApiError, follow, get, request } from "./api.js";
import { boxTrace, el, layout3d, meshTrace, plotConfig, tumorTrace, workspaceTrace } from "./scene.js";

function provenance(meta) {
  const keys = Object.keys(meta || {}).filter((k) => {
    const v = meta[k];
    return v !== null && ["string", "number", "boolean"].includes(typeof v);
  });
  keys.sort((a, b) => (a === "source" ? -1 : b === "source" ? 1 : a.localeCompare(b)));
  return keys.slice(0, 6).map((k) => `${k}: ${meta[k]}`).join("; ");
}

export async function showScenarios({ view }) {
  const list = el("section", { class: "card", "aria-labelledby": "scn-title" },
    el("h2", { id: "scn-title", text: "Scenarios" }));
  const status = el("p", { role: "status", text: "Loading scenarios…" });
  list.append(status);
  view.append(list, uploadForm());
  const { scenarios } = await get("/scenarios");
  status.textContent = `${scenarios.length} scenario${scenarios.length === 1 ? "" : "s"} in the store.`;
  const table = el("table", { id: "scenario-table" },
    el("caption", { class: "hint", text: "Counts from each scenario's manifest; provenance from its meta." }),
    el("thead", {}, el("tr", {}, ...["id", "vertices", "edges", "tumors", "tumor points",
      "eval points (tumor)", "surface", "provenance", ""].map((h) => el("th", { scope: "col", text: h })))));
  const body = el("tbody");
  for (const s of scenarios) {
    const c = s.counts || {};
    body.append(el("tr", { "data-scenario": s.id },
      el("th", { scope: "row" }, el("a", { href: `#/scenarios/${encodeURIComponent(s.id)}`, text: s.id })),
      el("td", { text: c.vertices ?? "–" }),
      el("td", { text: c.edges ?? "–" }),
      el("td", { text: c.tumors ?? "–" }),
      el("td", { text: c.tumor_points ?? "–" }),
      el("td", { text: `${c.eval_points ?? "–"} (${c.eval_positives ?? "–"})` }),
      el("td", { text: s.has_surface ? "mesh" : "grid" }),
      el("td", { text: provenance(s.meta) }),
      el("td", {}, el("a", { href: `#/jobs?scenario=${encodeURIComponent(s.id)}`, text: "new job" }))));
  }
  table.append(body);
  list.append(el("div", { class: "scroll" }, table));
}

function uploadForm() {
  const out = el("div", { id: "upload-result", role: "alert", "aria-live": "polite" });
  const form = el("form", { id: "upload-form", "aria-describedby": "upload-help" },
    el("label", { for: "up-volume", text: "CT volume (NIfTI, .nii or .nii.gz)" }),
    el("input", { id: "up-volume", name: "volume", type: "file", required: true, accept: ".nii,.gz" }),
    el("label", { for: "up-seg", text: "Segmentation (NIfTI; labels 0 background, 1 liver, 2 tumor)" }),
    el("input", { id: "up-seg", name: "segmentation", type: "file", required: true, accept: ".nii,.gz" }),
    el("label", { for: "up-case", text: "Case id (optional)" }),
    el("input", { id: "up-case", name: "case_id", type: "text", maxlength: "128", pattern: "[A-Za-z0-9_\\-][A-Za-z0-9._\\-]*" }),
    el("p", { class: "hint", id: "upload-help", text: "The headers are checked before the job is queued; the conversion runs in a worker." }),
    el("button", { type: "submit", id: "up-submit", text: "Upload and ingest" }),
    out);
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const data = new FormData(form);
    if (!data.get("case_id")) data.delete("case_id");
    out.className = "";
    out.textContent = "Uploading…";
    form.querySelector("button").disabled = true;
    try {
      const job = await request("POST", "/scenarios", { form: data });
      out.replaceChildren(`Ingestion job ${job.id} queued… `);
      await watchIngest(job.id, out);
    } catch (err) {
      out.className = "error";
      out.textContent = err instanceof ApiError ? err.detail : err.message;
      out.dataset.status = err.status ?? "";
    } finally {
      form.querySelector("button").disabled = false;
    }
  });
  return el("section", { class: "card", "aria-labelledby": "up-title" },
    el("h2", { id: "up-title", text: "Upload a CT pair" }), form);
}

async function watchIngest(jobId, out) {
  let final = null;
  await follow(`/jobs/${jobId}/events`, (ev) => {
    if (ev.event === "state") {
      out.textContent = `Ingestion job ${jobId}: ${ev.data.state}`;
      if (["succeeded", "failed", "cancelled"].includes(ev.data.state)) final = ev.data;
    }
  }, { done: () => final !== null });
  const job = await get(`/jobs/${jobId}`);
  if (job.state === "succeeded") {
    const id = job.summary && job.summary.scenario_id;
    out.className = "ok";
    out.replaceChildren(`Scenario ready: `, el("a", { href: `#/scenarios/${encodeURIComponent(id)}`, text: id }));
  } else {
    out.className = "error";
    out.textContent = job.error || `ingestion ${job.state}`;
  }
}

export async function showScenario({ view }, id) {
  const plot = el("div", { id: "scene3d", class: "plot3d", role: "img",
    "aria-label": `3D view of scenario ${id}: liver surface, tumors, workspace vertices coloured by the tumor points in reach, anatomy box` });
  const facts = el("dl", { class: "facts" });
  view.append(
    el("p", {}, el("a", { href: "#/scenarios", text: "← all scenarios" })),
    el("div", { class: "grid" },
      el("section", { class: "card", "aria-labelledby": "s3d-title" },
        el("h2", { id: "s3d-title", text: `Scenario ${id}` }), plot),
      el("section", { class: "card", "aria-labelledby": "sfacts-title" },
        el("h2", { id: "sfacts-title", text: "Facts" }), facts,
        el("p", {}, el("a", { href: `#/jobs?scenario=${encodeURIComponent(id)}`, text: "Start a job on this scenario" })))));
  const geo = await get(`/ui/api/scenarios/${encodeURIComponent(id)}/geometry`);
  const reach = geo.workspace.tumor_points_in_reach;
  const rows = [
    ["vertices", geo.counts.vertices],
    ["edges", geo.counts.edges],
    ["tumors", geo.counts.tumors],
    ["tumor points", geo.counts.tumor_points],
    ["vertices with a tumor in reach", reach.filter((n) => n > 0).length],
    ["off the main graph", geo.workspace.in_main_component.filter((x) => !x).length],
    ["mesh", `${geo.mesh.source}, ${geo.mesh.faces.length} of ${geo.mesh.faces_total} triangles shown`],
    ["anatomy box (mm)", geo.anatomy_box_mm.map((p) => `(${p.map((v) => v.toFixed(0)).join(", ")})`).join(" – ")],
    ...Object.entries(geo.meta || {}).filter(([, v]) => typeof v !== "object").map(([k, v]) => [k, v]),
  ];
  for (const [k, v] of rows) facts.append(el("dt", { text: k }), el("dd", { text: String(v) }));
  const traces = [meshTrace(geo), tumorTrace(geo), workspaceTrace(geo), boxTrace(geo)];
  await Plotly.newPlot(plot, traces, layout3d(), plotConfig);
  window.anatomapUI.view = { kind: "scenario", id, traces: plot.data.map((t) => t.type + ":" + t.name) };
}
