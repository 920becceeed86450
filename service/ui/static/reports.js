// Reports: the report.html files found in the data folder, opened in a frame.
import { blobUrl, get } from "./api.js";
import { el } from "./scene.js";

export async function showReports({ view }) {
  const frame = el("iframe", { id: "report-frame", class: "report", title: "evaluation report", hidden: true,
    sandbox: "allow-scripts allow-downloads" });
  const card = el("section", { class: "card", "aria-labelledby": "rep-title" },
    el("h2", { id: "rep-title", text: "Evaluation reports" }),
    el("p", { class: "hint", text: "report.html files that `anatomap evaluate` wrote under the server's data folder." }));
  view.append(card, frame);
  const { reports } = await get("/ui/api/reports");
  if (!reports.length) {
    card.append(el("p", { id: "no-reports", text: "No report.html found in the data folder." }));
    return undefined;
  }
  const list = el("ul", { id: "report-list" });
  let current = null;
  for (const r of reports) {
    const open = el("button", { type: "button", class: "secondary", text: "open", "aria-label": `open ${r.path}` });
    open.addEventListener("click", async () => {
      if (current) URL.revokeObjectURL(current);
      current = await blobUrl(`/ui/api/reports/file?path=${encodeURIComponent(r.path)}`, "text/html");
      frame.src = current;
      frame.hidden = false;
      window.anatomapUI.view = { kind: "report", path: r.path };
    });
    list.append(el("li", {}, `${r.path} (${(r.bytes / 1e6).toFixed(1)} MB, ${new Date(r.modified * 1000).toLocaleString()}) `, open));
  }
  card.append(list);
  return () => current && URL.revokeObjectURL(current);
}
