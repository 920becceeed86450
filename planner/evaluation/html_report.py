"""``report.html``: an evaluation as one self-contained, interactive page.

:func:`write_html_report` turns the results document that ``anatomap evaluate`` writes
to ``results.json`` into a single HTML file: plotly.js (from the installed ``plotly``
package) and the data are inlined, so it opens from ``file://`` on a machine without a
network. It holds

- the summary table (one row per method): trials, reached, arc length to the detection
  target (median [q1, q3], mean ± std, reached trials only), AUPRC mean with its CI, the
  paired comparisons against ``ours`` and ``oracle`` (ratio with CI, wins/losses/ties,
  AUPRC difference with CI; against ``ours`` also both CIs over scenarios — scenarios
  resampled, each with all its trials), detection, positive rate, iteration time;
- the unreached trials;
- interactive plots: arc length and AUPRC per method (box + every trial), detection
  against arc length (each trial's curve, per method);
- per-scenario breakdowns: a table (median arc length, reached/trials, mean AUPRC per
  scenario × method) and a grouped bar chart.

The summary is read per method as::

    summary[method] = {"trials", "reached", "unreached": [...],
                       "arc_length_mm": {n, mean, median, q1, q3, std},
                       "auprc": {n, mean, ci_low, ci_high},
                       "paired": {"ours": {...}, "oracle": {...}},
                       "positive_rate_mean", "detection_mean", "median_iteration_ms",
                       "separated_from_reference"}

Fields a document lacks show as "–"; a document that is not a results document at all
(no ``trials`` list, a ``summary`` that is not an object) is refused naming the field.
"""

from __future__ import annotations

import html
import json
import math
import os
import time
from collections import defaultdict
from importlib import resources
from pathlib import Path
from typing import Any

from anatomap.planner.errors import AnatomapError
from anatomap.planner.storage import atomic_write_text

__all__ = ["ReportError", "plotly_js", "render_html_report", "write_html_report"]

#: Points kept of one trial's detection curve (evenly thinned, the last one kept).
CURVE_POINTS = 200


class ReportError(AnatomapError, ValueError):
    """The document is not an evaluation results document."""


def plotly_js() -> str:
    """plotly.js as the installed ``plotly`` package ships it (``package_data``)."""
    path = Path(str(resources.files("plotly") / "package_data" / "plotly.min.js"))
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ReportError(f"{path}: plotly's bundled plotly.min.js is missing") from None


def write_html_report(path: str | os.PathLike[str], doc: dict[str, Any]) -> Path:
    """Write ``report.html`` for the results document ``doc`` to ``path`` (atomically:
    a reader sees the old file or the whole new one). Returns the path."""
    text = render_html_report(doc)
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(target, text)
    return target


# --------------------------------------------------------------------------- checks
def _methods(doc: dict[str, Any]) -> tuple[list[str], dict[str, dict[str, Any]], list[dict]]:
    if not isinstance(doc, dict):
        raise ReportError(f"results document: expected an object, got {type(doc).__name__}")
    summary = doc.get("summary", {})
    if not isinstance(summary, dict):
        raise ReportError(f"summary: expected an object per method, got {type(summary).__name__}")
    trials = doc.get("trials")
    if not isinstance(trials, list):
        raise ReportError("trials: missing or not a list (is this a results.json?)")
    for i, t in enumerate(trials):
        if not isinstance(t, dict) or not isinstance(t.get("method"), str):
            raise ReportError(f"trials.{i}: expected an object with a 'method' string")
    for name, s in summary.items():
        if not isinstance(s, dict):
            raise ReportError(f"summary.{name}: expected an object, got {type(s).__name__}")
    order = list(summary)
    order += [m for m in dict.fromkeys(t["method"] for t in trials) if m not in summary]
    return order, summary, trials


# ------------------------------------------------------------------------- numbers
def _num(x: Any) -> float | None:
    if isinstance(x, bool) or not isinstance(x, int | float):
        return None
    return float(x) if math.isfinite(x) else None


def _f(x: Any, digits: int = 1) -> str:
    v = _num(x)
    return "–" if v is None else f"{v:.{digits}f}"


def _ci(mean: Any, lo: Any, hi: Any, digits: int = 3) -> str:
    if _num(mean) is None:
        return "–"
    if _num(lo) is None or _num(hi) is None:
        return _f(mean, digits)
    return f"{_f(mean, digits)} [{_f(lo, digits)}, {_f(hi, digits)}]"


def _interval(lo: Any, hi: Any, digits: int = 3) -> str:
    if _num(lo) is None or _num(hi) is None:
        return "–"
    return f"[{_f(lo, digits)}, {_f(hi, digits)}]"


def _plain(data: Any) -> Any:
    """JSON-safe: NaN/±inf → null (JavaScript's JSON has neither)."""
    if isinstance(data, dict):
        return {str(k): _plain(v) for k, v in data.items()}
    if isinstance(data, list | tuple):
        return [_plain(v) for v in data]
    if isinstance(data, float) and not math.isfinite(data):
        return None
    return data


def _thin(curve: Any) -> list[list[float | None]]:
    if not isinstance(curve, list):
        return []
    pts = [p for p in curve if isinstance(p, list | tuple) and len(p) >= 2]
    if len(pts) > CURVE_POINTS:
        step = len(pts) / CURVE_POINTS
        pts = [pts[int(i * step)] for i in range(CURVE_POINTS)] + [pts[-1]]
    return [[_num(p[0]), _num(p[1])] for p in pts]


# ---------------------------------------------------------------------------- html
def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _summary_table(order: list[str], summary: dict[str, dict[str, Any]]) -> str:
    head = (
        "<tr><th scope=col>method</th><th scope=col>reached / trials</th>"
        "<th scope=col>arc length (mm), median [q1, q3]</th>"
        "<th scope=col>arc length (mm), mean ± std</th>"
        "<th scope=col>AUPRC, mean [95% CI]</th>"
        "<th scope=col>arc ratio vs ours [CI] (W/L/T)</th>"
        "<th scope=col>CI over scenarios</th>"
        "<th scope=col>ΔAUPRC vs ours [CI]</th>"
        "<th scope=col>ΔAUPRC CI over scenarios</th>"
        "<th scope=col>arc ratio vs oracle [CI] (W/L/T)</th>"
        "<th scope=col>detection</th><th scope=col>positive rate</th>"
        "<th scope=col>median iteration (ms)</th><th scope=col>separated</th></tr>"
    )
    rows = []
    for m in order:
        s = summary.get(m, {})
        arc = s.get("arc_length_mm") or {}
        au = s.get("auprc") or {}
        paired = s.get("paired") or {}

        def vs(ref: str, p: dict[str, Any] = paired) -> tuple[str, str]:
            q = p.get(ref) or {}
            if not q:
                return "–", "–"
            ratio = _ci(q.get("ratio"), q.get("ci_low"), q.get("ci_high"), 3)
            wlt = f"{q.get('wins', '–')}/{q.get('losses', '–')}/{q.get('ties', '–')}"
            diff = _ci(
                q.get("auprc_diff"), q.get("auprc_diff_ci_low"), q.get("auprc_diff_ci_high"), 3
            )
            verdict = f"; {q['verdict']}" if isinstance(q.get("verdict"), str) else ""
            return f"{ratio} ({wlt}; n={q.get('n_pairs', '–')}{verdict})", diff

        ours_ratio, ours_diff = vs("ours")
        oracle_ratio, _ = vs("oracle")
        q_ours = paired.get("ours") or {}
        scen = _interval(q_ours.get("ci_scenario_low"), q_ours.get("ci_scenario_high"))
        if _num(q_ours.get("n_scenarios")) is not None and scen != "–":
            v = q_ours.get("verdict_scenarios")
            scen += f" ({q_ours['n_scenarios']} scenarios{f'; {v}' if isinstance(v, str) else ''})"
        scen_diff = _interval(
            q_ours.get("auprc_diff_ci_scenario_low"), q_ours.get("auprc_diff_ci_scenario_high")
        )
        median = _f(arc.get("median"))
        quart = f"[{_f(arc.get('q1'))}, {_f(arc.get('q3'))}]" if _num(arc.get("q1")) else ""
        sep = s.get("separated_from_reference")
        cells = [
            f"{s.get('reached', '–')} / {s.get('trials', '–')}",
            f"{median} {quart}".strip(),
            f"{_f(arc.get('mean'))} ± {_f(arc.get('std'))}",
            _ci(au.get("mean"), au.get("ci_low"), au.get("ci_high")),
            ours_ratio if m != "ours" else "(reference)",
            scen if m != "ours" else "",
            ours_diff if m != "ours" else "",
            scen_diff if m != "ours" else "",
            oracle_ratio if m != "oracle" else "(reference)",
            _f(s.get("detection_mean"), 3),
            _f(s.get("positive_rate_mean"), 3),
            _f(s.get("median_iteration_ms"), 1),
            _separated(sep),
        ]
        tds = "".join(f"<td>{_e(c)}</td>" for c in cells)
        rows.append(f'<tr data-method="{_e(m)}"><th scope=row>{_e(m)}</th>{tds}</tr>')
    return (
        '<table id="summary-table"><caption>Summary per method. Arc length counts reached '
        "trials only; ratios are paired (same scenario, start and seed) with bootstrap "
        "CIs over trials (do the planners differ on these scenarios?) and over scenarios "
        "(scenarios resampled, each with all its trials: what to expect on new scenarios "
        "of the same kind).</caption>"
        f"<thead>{head}</thead><tbody>{''.join(rows)}</tbody></table>"
    )


def _separated(sep: Any) -> str:
    """The summary's ``separated_from_reference`` ("shorter" / "longer" / "not separated";
    an older document's bool as yes / no)."""
    if isinstance(sep, str):
        return sep
    return "–" if sep is None else ("yes" if sep else "no")


def _unreached_table(order: list[str], summary: dict[str, dict[str, Any]]) -> str:
    rows = []
    for m in order:
        for u in summary.get(m, {}).get("unreached") or []:
            if not isinstance(u, dict):
                continue
            cells = [
                m,
                u.get("scenario", "–"),
                u.get("start_index", "–"),
                u.get("seed", "–"),
                u.get("stop_reason", "–"),
                _f(u.get("detection_fraction"), 3),
                _f(u.get("total_length_mm")),
            ]
            rows.append("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in cells) + "</tr>")
    if not rows:
        return '<p id="unreached-none">Every trial reached the detection target.</p>'
    head = "".join(
        f"<th scope=col>{h}</th>"
        for h in (
            "method",
            "scenario",
            "start",
            "seed",
            "stop",
            "detection",
            "path length (mm)",
        )
    )
    return (
        f'<table id="unreached-table"><thead><tr>{head}</tr></thead>'
        f"<tbody>{''.join(rows)}</tbody></table>"
    )


def _by_scenario(order: list[str], trials: list[dict[str, Any]]) -> dict[str, Any]:
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for t in trials:
        groups[(str(t.get("scenario", "?")), t["method"])].append(t)
    scenarios = sorted({s for s, _ in groups})
    cells: dict[str, dict[str, dict[str, Any]]] = {}
    for s in scenarios:
        cells[s] = {}
        for m in order:
            ts = groups.get((s, m), [])
            arcs = sorted(
                v
                for t in ts
                if t.get("reached") and (v := _num(t.get("arc_length_mm"))) is not None
            )
            aus = [v for t in ts if (v := _num(t.get("auprc"))) is not None]
            cells[s][m] = {
                "trials": len(ts),
                "reached": sum(1 for t in ts if t.get("reached")),
                "median_arc_mm": _median(arcs),
                "mean_auprc": sum(aus) / len(aus) if aus else None,
            }
    return {"scenarios": scenarios, "cells": cells}


def _median(xs: list[float]) -> float | None:
    if not xs:
        return None
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


def _scenario_table(order: list[str], breakdown: dict[str, Any]) -> str:
    head = "<th scope=col>scenario</th>" + "".join(f"<th scope=col>{_e(m)}</th>" for m in order)
    rows = []
    for s in breakdown["scenarios"]:
        tds = []
        for m in order:
            c = breakdown["cells"][s][m]
            if not c["trials"]:
                tds.append("<td>–</td>")
                continue
            tds.append(
                f"<td>{_f(c['median_arc_mm'])} mm · {c['reached']}/{c['trials']} · "
                f"AUPRC {_f(c['mean_auprc'], 3)}</td>"
            )
        rows.append(f'<tr data-scenario="{_e(s)}"><th scope=row>{_e(s)}</th>{"".join(tds)}</tr>')
    return (
        '<table id="scenario-table"><caption>Per scenario: median arc length of the reached '
        "trials · reached/trials · mean AUPRC.</caption>"
        f"<thead><tr>{head}</tr></thead><tbody>{''.join(rows)}</tbody></table>"
    )


def _config_lines(doc: dict[str, Any]) -> str:
    facts = []
    for key in ("methods", "scenarios", "starts", "seed", "created", "version"):
        v = doc.get(key)
        if v is None:
            continue
        if isinstance(v, list):
            v = ", ".join(str(x) if not isinstance(x, dict) else str(x.get("id", x)) for x in v)
        elif isinstance(v, dict):
            continue
        facts.append(f"<dt>{_e(key)}</dt><dd>{_e(v)}</dd>")
    return f'<dl class="facts">{"".join(facts)}</dl>' if facts else ""


_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0;color:#1b1f24;
background:#f6f8fa}main{max-width:1400px;margin:0 auto;padding:1rem}
section{background:#fff;border:1px solid #d0d7de;border-radius:6px;padding:1rem;margin:0 0 1rem}
table{border-collapse:collapse;width:100%;font-size:.85rem}th,td{text-align:left;
padding:.3rem .5rem;border-bottom:1px solid #d0d7de;vertical-align:top}
th{background:#f6f8fa}caption{text-align:left;color:#57606a;padding:.3rem 0}
.scroll{overflow-x:auto}.plots{display:grid;grid-template-columns:repeat(auto-fit,
minmax(420px,1fr));gap:1rem}.plot{width:100%;height:380px}
dl.facts{display:grid;grid-template-columns:max-content 1fr;gap:.2rem .8rem}
dl.facts dd{margin:0}dl.facts dt{color:#57606a}
@media (max-width:700px){.plots{grid-template-columns:1fr}}
"""

_RENDER = r"""
(function () {
  const D = JSON.parse(document.getElementById("anatomap-data").textContent);
  const cfg = {responsive: true, displaylogo: false};
  const lay = (x, y, extra) => Object.assign({margin: {l: 60, r: 10, t: 10, b: 50},
    xaxis: {title: {text: x}}, yaxis: {title: {text: y}}, legend: {orientation: "h"}}, extra || {});
  const byMethod = (key, reachedOnly) => D.methods.map((m, i) => {
    const ts = D.trials.filter(t => t.method === m && (!reachedOnly || t.reached));
    return {type: "box", name: m, boxpoints: "all", jitter: 0.4, pointpos: 0,
      y: ts.map(t => t[key]), marker: {color: D.colors[i], size: 5},
      text: ts.map(t => `${t.scenario} · start ${t.start_index} · seed ${t.seed}`),
      hovertemplate: "%{text}<br>%{y:.3f}<extra>" + m + "</extra>"};
  });
  Plotly.newPlot("plot-arc", byMethod("arc_length_mm", true),
    lay("method", "arc length to target (mm), reached trials"), cfg);
  Plotly.newPlot("plot-auprc", byMethod("auprc", false),
    lay("method", "AUPRC", {yaxis: {title: {text: "AUPRC"}, range: [0, 1.02]}}), cfg);
  const curves = [];
  D.methods.forEach((m, i) => {
    D.trials.filter(t => t.method === m).forEach((t, k) => curves.push({
      type: "scatter", mode: "lines", name: m, legendgroup: m, showlegend: k === 0,
      x: t.curve.map(p => p[0]), y: t.curve.map(p => p[1]),
      line: {color: D.colors[i], width: 1}, opacity: 0.6,
      hovertemplate: `${t.scenario} · start ${t.start_index}<br>` +
        `%{x:.0f} mm: %{y:.3f}<extra>${m}</extra>`}));
    if (!D.trials.some(t => t.method === m))
      curves.push({type: "scatter", mode: "lines", name: m, x: [], y: [], legendgroup: m});
  });
  Plotly.newPlot("plot-detection", curves,
    lay("arc length (mm)", "detected fraction",
      {yaxis: {title: {text: "detected fraction"}, range: [0, 1.02]}}), cfg);
  const S = D.by_scenario;
  const bars = (key) => D.methods.map((m, i) => ({type: "bar", name: m,
    x: S.scenarios, y: S.scenarios.map(s => S.cells[s][m][key]), marker: {color: D.colors[i]}}));
  Plotly.newPlot("plot-scenario-arc", bars("median_arc_mm"),
    lay("scenario", "median arc length (mm)", {barmode: "group"}), cfg);
  Plotly.newPlot("plot-scenario-auprc", bars("mean_auprc"),
    lay("scenario", "mean AUPRC", {barmode: "group"}), cfg);
  window.anatomapReport = {methods: D.methods, plots: ["plot-arc", "plot-auprc",
    "plot-detection", "plot-scenario-arc", "plot-scenario-auprc"]};
})();
"""

_PALETTE = [
    "#1f77b4",
    "#d62728",
    "#2ca02c",
    "#9467bd",
    "#ff7f0e",
    "#8c564b",
    "#e377c2",
    "#17becf",
    "#bcbd22",
    "#7f7f7f",
]


def _script_json(data: Any) -> str:
    text = json.dumps(_plain(data), separators=(",", ":"), allow_nan=False)
    return text.replace("</", "<\\/").replace("<!--", "<\\!--")


def render_html_report(doc: dict[str, Any]) -> str:
    """The report's HTML text (see the module docstring)."""
    order, summary, trials = _methods(doc)
    breakdown = _by_scenario(order, trials)
    colors = {
        m: ("#000000" if m == "oracle" else _PALETTE[i % len(_PALETTE)])
        for i, m in enumerate(order)
    }
    data = {
        "methods": order,
        "colors": [colors[m] for m in order],
        "trials": [
            {
                "method": t["method"],
                "scenario": t.get("scenario"),
                "start_index": t.get("start_index"),
                "seed": t.get("seed"),
                "reached": bool(t.get("reached")),
                "arc_length_mm": _num(t.get("arc_length_mm")),
                "auprc": _num(t.get("auprc")),
                "curve": _thin(t.get("detection_curve")),
            }
            for t in trials
        ],
        "by_scenario": breakdown,
    }
    js = plotly_js()
    if "</script" in js.lower():  # never seen in plotly's bundle; keep the page intact
        js = js.replace("</script", "<\\/script").replace("</SCRIPT", "<\\/SCRIPT")
    n_scn = len(breakdown["scenarios"])
    title = f"anatomap evaluation: {len(order)} methods × {n_scn} scenarios, {len(trials)} trials"
    stamp = time.strftime("%Y-%m-%d %H:%M:%S %Z")
    plots = "".join(
        f'<figure><div id="{pid}" class="plot" role="img" aria-label="{_e(label)}"></div>'
        f"<figcaption>{_e(label)}</figcaption></figure>"
        for pid, label in (
            ("plot-arc", "Arc length to the detection target per method (reached trials)"),
            ("plot-auprc", "AUPRC of the final map per method"),
            ("plot-detection", "Detection against arc length, every trial"),
        )
    )
    scenario_plots = "".join(
        f'<figure><div id="{pid}" class="plot" role="img" aria-label="{_e(label)}"></div>'
        f"<figcaption>{_e(label)}</figcaption></figure>"
        for pid, label in (
            ("plot-scenario-arc", "Median arc length per scenario and method"),
            ("plot-scenario-auprc", "Mean AUPRC per scenario and method"),
        )
    )
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{_e(title)}</title><style>{_CSS}</style>
<script>{js}</script></head>
<body><main>
<h1>{_e(title)}</h1>
<p>Written {_e(stamp)} from the results document (results.json); self-contained, no network.</p>
{_config_lines(doc)}
<section aria-labelledby="h-summary"><h2 id="h-summary">Summary</h2>
<div class="scroll">{_summary_table(order, summary)}</div></section>
<section aria-labelledby="h-plots"><h2 id="h-plots">Per method</h2>
<div class="plots">{plots}</div></section>
<section aria-labelledby="h-scn"><h2 id="h-scn">Per scenario</h2>
<div class="scroll">{_scenario_table(order, breakdown)}</div>
<div class="plots">{scenario_plots}</div></section>
<section aria-labelledby="h-unreached"><h2 id="h-unreached">Unreached trials</h2>
<div class="scroll">{_unreached_table(order, summary)}</div></section>
<script type="application/json" id="anatomap-data">{_script_json(data)}</script>
<script>{_RENDER}</script>
</main></body></html>
"""
