"""One self-contained HTML page from the report data: inline CSS, SVG and JS, no network."""

from __future__ import annotations

import json
from html import escape

import numpy as np

from reference_runtime.comparator.latency import P99_MIN_FRAMES
from reference_runtime.constants import JOINT_NAMES

from mobileposer_export.report import charts
from mobileposer_export.report.player import PLAYER_HTML, PLAYER_JS

CSS = """
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; margin: 24px auto; max-width: 1360px;
       color: #1b1b1b; padding: 0 16px; }
h1 { font-size: 22px; margin: 0 0 4px; } h2 { font-size: 17px; margin: 28px 0 8px; border-bottom: 1px solid #ddd; }
.meta { color: #555; } .meta code { font-size: 12px; }
table { border-collapse: collapse; margin: 6px 0; } th, td { padding: 4px 8px; border-bottom: 1px solid #e4e4e4; text-align: right; }
th { background: #f4f4f4; font-weight: 600; } td.l, th.l { text-align: left; }
.pass { color: #0a7d2c; font-weight: 600; } .fail { color: #b3261e; font-weight: 600; } .none { color: #777; }
.charts { display: flex; flex-wrap: wrap; gap: 14px; align-items: flex-start; }
svg.chart { background: #fff; border: 1px solid #e4e4e4; font: 11px sans-serif; }
svg .title { font-weight: 600; font-size: 12px; } svg .grid { stroke: #e6e6e6; } svg .axis { stroke: #888; }
svg .budget { stroke: #b3261e; stroke-dasharray: 5 3; stroke-width: 1.5; } svg .budgetlabel { fill: #b3261e; }
svg .kindlabel { fill: #666; font-size: 10px; }
.controls { display: flex; flex-wrap: wrap; gap: 10px; align-items: center; margin: 6px 0; }
.controls input[type=range] { width: 260px; } .counter { font-variant-numeric: tabular-nums; color: #333; }
canvas { border: 1px solid #ddd; max-width: 100%; } .note { color: #666; margin: 2px 0; }
pre { background: #f7f7f7; padding: 8px; overflow: auto; max-height: 420px; font-size: 12px; }
details { margin: 6px 0; } #summary td.l { white-space: nowrap; }
"""


def _mb(n) -> str:
    return "—" if n is None else f"{n / 1e6:.2f}"


def _verdict(passed, none: str = "no budget") -> str:
    if passed is None:
        return f'<span class="none">{none}</span>'
    return '<span class="pass">pass</span>' if passed else '<span class="fail">FAIL</span>'


def _num(x, digits=3) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def summary_table(data: dict) -> str:
    budget = data["frame_budget_ms"]
    head = ("<tr><th class=l>artifact</th><th>.onnx MB</th><th>.ort MB</th><th>ops</th>"
            f"<th>p50 ms</th><th>p99 ms</th><th>p99 ms +physics</th><th>≤ {budget:.2f} ms</th>"
            "<th>mean °</th><th>p99 °</th><th>MPJPE Δ cm</th><th>drift cm/10 s</th><th>contact agree</th>"
            "<th class=l>budget section</th><th>accuracy</th><th>stage budgets</th><th>overall</th></tr>")
    rows = []
    too_few = f"n/a (under {P99_MIN_FRAMES} frames)"  # no p99 verdict on fewer
    for a in data["artifacts"]:
        o, lat = a["accuracy"]["overall"], a["latency"]
        stages_none = too_few if lat["within_frame_budget"] is None else "no budget"
        rows.append(
            f"<tr><td class=l title=\"{escape(a['path'])}\"><b>{escape(a['name'])}</b></td>"
            f"<td>{_mb(a['bytes'])}</td><td>{_mb(a['ort_bytes'])}</td><td>{a['ops_total']}</td>"
            f"<td>{_num(lat['total']['p50_ms'], 2)}</td><td>{_num(lat['total']['p99_ms'], 2)}</td>"
            f"<td>{_num(lat['total_physics']['p99_ms'], 2)}</td><td>{_verdict(lat['within_frame_budget'], too_few)}</td>"
            f"<td>{o['mean_angle_deg']:.3f}</td><td>{o['p99_angle_deg']:.3f}</td><td>{o['mpjpe_diff_cm']:.3f}</td>"
            f"<td>{o['tran_drift_cm_per_10s']:.3f}</td><td>{o['contact_agreement'] * 100:.2f} %</td>"
            f"<td class=l><code>{escape(a['accuracy']['budget']['section'])}</code></td>"
            f"<td>{_verdict(a['accuracy']['budget']['passed'])}</td><td>{_verdict(lat['budget']['passed'], stages_none)}</td>"
            f"<td>{_verdict(a['passed'])}</td></tr>")
    return f'<table id="summary">{head}{"".join(rows)}</table>'


def lookahead_section(data: dict) -> str:
    """Accuracy against ground truth per lookahead next to what it costs (absent without --lookahead)."""
    table = data.get("lookahead")
    if not table:
        return ""
    groups = sorted(table["rows"][0]["accuracy"], key=int)
    head = ("<tr><th class=l>config</th><th>lookahead ms</th><th>ONNX fp32 p50 ms</th><th>p99 ms</th>"
            "<th>delay ms</th><th>eager ms</th><th>M mult-add</th>"
            + "".join(f"<th>MPJPE cm ({n} dev)</th>" for n in groups)
            + "".join(f"<th>1 s tran cm ({n} dev)</th>" for n in groups)
            + "".join(f"<th>contact % ({n} dev)</th>" for n in groups) + "</tr>")
    rows = []
    for r in table["rows"]:
        acc = r["accuracy"]
        rows.append(f"<tr><td class=l><b>{escape(r['config'])}</b></td><td>{r['lookahead_ms']:.1f}</td>"
                    f"<td>{r['onnx_fp32']['p50_ms']:.2f}</td><td>{r['onnx_fp32']['p99_ms']:.2f}</td>"
                    f"<td>{r['delay_ms']:.1f}</td><td>{r['eager_compute_ms']:.2f}</td><td>{r['multiply_adds'] / 1e6:.1f}</td>"
                    + "".join(f"<td>{acc[n]['mpjpe']:.2f}</td>" for n in groups)
                    + "".join(f"<td>{acc[n]['tran']:.2f}</td>" for n in groups)
                    + "".join(f"<td>{acc[n]['contact']:.1f}</td>" for n in groups) + "</tr>")
    return (f"<h2>Lookahead: accuracy against what it costs</h2>"
            f"<p class=note>stream (the window, 4 frames ahead) and incremental at each lookahead L: accuracy against "
            f"ground truth on {table['sequences']} held-out {escape(table['kinds'])} sequence(s) of {table['seconds']:g} s per "
            f"device count (mpx evaluate's evaluation); latency: the fp32 ONNX graph call in the torch-free runtime "
            f"({table['frames']} frames, {table['threads']} thread(s), interleaved), delay = lookahead + its p50; "
            f"eager = the float reference's CPU time per frame.</p>"
            f'<table id="lookahead">{head}{"".join(rows)}</table>')


def budget_details(data: dict) -> str:
    parts = []
    for a in data["artifacts"]:
        rows = []
        for group, checks in (("accuracy " + a["accuracy"]["budget"]["section"], a["accuracy"]["budget"]["checks"]),
                              ("latency " + a["latency"]["budget"]["section"], a["latency"]["budget"]["checks"])):
            for c in checks:
                measured = "—" if c["measured"] is None else f"{c['measured']:.4g}"
                rows.append(f"<tr><td class=l>{escape(group)}</td><td class=l>{escape(c['metric'])}</td>"
                            f"<td>{c['kind']} {c['limit']:g}</td><td>{measured}</td><td>{_verdict(c['passed'])}</td></tr>")
        note = a["accuracy"]["budget"].get("note")
        body = "".join(rows) or f"<tr><td class=l colspan=5>{escape(note or 'no checks')}</td></tr>"
        parts.append(f"<details><summary>{escape(a['name'])}: every budget</summary><table>"
                     "<tr><th class=l>section</th><th class=l>metric</th><th>limit</th><th>measured</th><th>result</th></tr>"
                     f"{body}</table></details>")
    return "".join(parts)


def combo_table(data: dict) -> str:
    combos = sorted({c for a in data["artifacts"] for c in a["accuracy"]["by_combo"]})
    head = "<tr><th class=l>artifact</th>" + "".join(f"<th>{escape(c)}<br>mean ° / drift cm</th>" for c in combos) + "</tr>"
    rows = []
    for a in data["artifacts"]:
        cells = []
        for c in combos:
            s = a["accuracy"]["by_combo"].get(c)
            cells.append("<td>—</td>" if s is None else f"<td>{s['mean_angle_deg']:.3f} / {s['tran_drift_cm_per_10s']:.2f}</td>")
        rows.append(f"<tr><td class=l>{escape(a['name'])}</td>{''.join(cells)}</tr>")
    return f"<table>{head}{''.join(rows)}</table>"


def worst_frames(data: dict) -> str:
    items = []
    for a in data["artifacts"]:
        frames = "; ".join(f"{escape(w['label'])} {w['mean_angle_deg']:.3f}° (max at {escape(w['max_joint'])})"
                           for w in a["accuracy"]["overall"]["worst_frames"])
        items.append(f"<li><b>{escape(a['name'])}</b>: {frames}</li>")
    return f"<ul>{''.join(items)}</ul>"


def joint_charts(data: dict) -> str:
    angle = {a["name"]: [a["accuracy"]["overall"]["per_joint"][j]["mean_angle_deg"] for j in JOINT_NAMES] for a in data["artifacts"]}
    position = {a["name"]: [a["accuracy"]["overall"]["per_joint"][j]["mean_position_cm"] for j in JOINT_NAMES] for a in data["artifacts"]}
    return ('<div class="charts">'
            + charts.joint_bars(JOINT_NAMES, angle, "°", "mean global joint-angle difference from the float reference")
            + charts.joint_bars(JOINT_NAMES, position, "cm", "mean joint-position difference (root-aligned)")
            + "</div>")


def time_charts(data: dict) -> str:
    parts = []
    for name, ts in data["time_series"].items():
        charts_html = charts.time_series({k: np.asarray(v) for k, v in ts["angle_deg"].items()}, ts["kinds"], data["fps"], "°",
                                         f"{name} ({ts['combo']}): mean joint-angle difference from the float reference")
        if ts["gt_mpjpe_cm"]:
            charts_html += charts.time_series({k: np.asarray(v) for k, v in ts["gt_mpjpe_cm"].items()}, ts["kinds"], data["fps"],
                                              "cm", f"{name} ({ts['combo']}): MPJPE against the ground truth")
        parts.append(f'<div class="charts">{charts_html}</div>')
    return "".join(parts)


def latency_charts(data: dict) -> str:
    lat = data["latency"]
    budget = data["frame_budget_ms"]
    plain = {c["artifact"]: c for c in lat["configs"] if not c["physics"]}
    physics = {c["artifact"]: c for c in lat["configs"] if c["physics"]}
    panels = [("network", plain, "network (step graph)"), ("translation", plain, "translation read-out"),
              ("frontend", plain, "input guard"), ("physics", physics, "physics (OSQP)"),
              ("total", plain, "total per frame"), ("total", physics, "total per frame, with physics")]
    svgs = [charts.latency_histogram({name: np.asarray(c["samples"][stage]) for name, c in configs.items()}, budget,
                                     f"{title}: {lat['frames']} frames") for stage, configs, title in panels]
    rows = "".join(
        f"<tr><td class=l>{escape(c['name'])}</td>" + "".join(
            f"<td>{c['stages'][s]['p50_ms']:.3f} / {c['stages'][s]['p99_ms']:.3f}</td>" for s in lat["stages"]) + "</tr>"
        for c in lat["configs"])
    head = "<tr><th class=l>config</th>" + "".join(f"<th>{s}<br>p50 / p99 ms</th>" for s in lat["stages"]) + "</tr>"
    return f'<div class="charts">{"".join(svgs)}</div><table>{head}{rows}</table>'


def card_section(data: dict) -> str:
    card = data["model_card"]
    fields = [("mode", card.get("mode")), ("precision (this card)", card.get("precision")), ("fps", card.get("fps")),
              ("window / output index", f"{card.get('window')} / {card.get('output_index')}"),
              ("output lag (frames)", card.get("output_lag_frames")), ("sites", ", ".join(card.get("sites", []))),
              ("acc_scale / vel_scale", f"{card.get('acc_scale')} / {card.get('vel_scale')}"),
              ("skeleton", (card.get("skeleton") or {}).get("name")), ("floor_y (m)", card.get("floor_y")),
              ("source checkpoint sha256", card.get("source_checkpoint_sha256")),
              ("inputs", ", ".join(f"{k} {tuple(v)}" for k, v in (card.get("inputs") or {}).items())),
              ("outputs", ", ".join(f"{k} {tuple(v)}" for k, v in (card.get("outputs") or {}).items())),
              ("states", ", ".join(f"{s['input']} → {s['output']}" for s in card.get("states", []))),
              ("exporter versions", ", ".join(f"{k} {v}" for k, v in (card.get("exporter_versions") or {}).items()))]
    rows = "".join(f"<tr><td class=l>{escape(k)}</td><td class=l>{escape(str(v))}</td></tr>" for k, v in fields)
    ops = "".join(f"<tr><td class=l>{escape(a['name'])}</td><td class=l>{escape(', '.join(f'{k} {v}' for k, v in a['ops'].items()))}</td>"
                  f"<td class=l>{escape(', '.join(f'{k} {v}' for k, v in a['weight_precision'].items()))}</td></tr>"
                  for a in data["artifacts"])
    full = escape(json.dumps(card, indent=1))
    ckpt = escape(json.dumps(data["checkpoint"], indent=1, default=str))
    return (f"<table>{rows}</table>"
            f"<details><summary>op histogram and weight precision per artifact</summary><table>"
            f"<tr><th class=l>artifact</th><th class=l>ops</th><th class=l>initializers by precision</th></tr>{ops}</table></details>"
            f"<details><summary>full model card (JSON, as stored in the artifact)</summary><pre>{full}</pre></details>"
            f"<details><summary>checkpoint</summary><pre>{ckpt}</pre></details>")


def _script_json(value) -> str:
    """JSON safe inside <script>: no '</' can close the element early."""
    return json.dumps(value, separators=(",", ":")).replace("</", "<\\/")


def render(data: dict) -> str:
    ck = data["checkpoint"]
    seqs = ", ".join(f"{s['name']} ({s['combo']}, {s['frames']} frames)" for s in data["sequences"])
    skipped = ("<p class=note>left out: " + escape("; ".join(data["skipped"])) + "</p>") if data["skipped"] else ""
    machine = data["machine"]
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>mpx report: {escape(ck['name'])}</title>
<meta name="viewport" content="width=device-width, initial-scale=1"><style>{CSS}</style></head>
<body>
<h1>MobilePoser export report: {escape(ck['name'])}</h1>
<p class="meta">checkpoint <code>{escape(ck['path'])}</code> ({escape(ck['kind'])}, sha256 <code>{escape(ck['sha256'][:16])}</code>) ·
mode <b>{escape(data['mode'])}</b> · reference <b>{escape(data['reference'])}</b> · generated {escape(data['generated_utc'])}<br>
sequences: {escape(seqs)}<br>
machine: {escape(machine['cpu'])}, {machine['cores']} cores, {data['latency']['threads']} thread(s) · budgets <code>{escape(data['budgets_file'])}</code> ·
built in {data['seconds']['total']:.0f} s</p>
{skipped}
<h2>Summary</h2>
<p class="note">Latency: per frame in the torch-free runtime (ONNX Runtime), {data['latency']['frames']} frames after
{data['latency']['warmup_frames']} warm-up, all configurations interleaved; the 60 Hz budget is {data['frame_budget_ms']:.2f} ms.
Accuracy: each artifact against the float reference on each sequence's own devices (the figures `mpx compare` reports).</p>
{summary_table(data)}
{lookahead_section(data)}
<h2>Skeleton player</h2>
<p class="note">World joint positions by forward kinematics plus translation, orthographic; the camera follows the
ground truth's root (the float model's without one), so translation drift shows as an offset. The ground truth shown is the
input frame each output describes (output lags input by {data['model_card'].get('output_lag_frames', '?')} frames).</p>
{PLAYER_HTML}
<h2>Budgets</h2>
{budget_details(data)}
<h3>per device combination</h3>{combo_table(data)}
<h3>worst frames</h3>{worst_frames(data)}
<h2>Per-joint error</h2>{joint_charts(data)}
<h2>Error over time</h2>
<p class="note">Background bands: motion kind of the frame each output describes.</p>
{time_charts(data)}
<h2>Latency per stage</h2>{latency_charts(data)}
<h2>Model card</h2>{card_section(data)}
<script type="application/json" id="player-data">{_script_json(data['player'])}</script>
<script>{PLAYER_JS}</script>
</body></html>
"""
