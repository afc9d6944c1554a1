"""Inline SVG charts for the HTML report: no scripts, no external resources, readable without JS."""

from __future__ import annotations

import math
from html import escape

import numpy as np

# one colour per series, colour-blind friendly (Okabe-Ito)
PALETTE = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#F0E442", "#000000")
KIND_FILLS = ("#f2f2f2", "#e3eefa", "#fbeadf", "#e5f4ec", "#f6e8f1", "#fdf3da")


def _fmt(x: float) -> str:
    return f"{x:.1f}"


def _nice_max(value: float) -> float:
    """A round axis maximum at or above value (1, 2, 2.5, 5 x 10^k)."""
    if not np.isfinite(value) or value <= 0:
        return 1.0
    exp = math.floor(math.log10(value))
    for step in (1, 2, 2.5, 5, 10):
        top = step * 10 ** exp
        if top >= value * 0.999:
            return float(top)
    return float(10 ** (exp + 1))


def _tick_label(value: float) -> str:
    return f"{value:.3g}"


def legend(names, x: float, y: float) -> str:
    parts, offset = [], 0.0
    for i, name in enumerate(names):
        colour = PALETTE[i % len(PALETTE)]
        parts.append(f'<rect x="{_fmt(x + offset)}" y="{_fmt(y - 9)}" width="10" height="10" fill="{colour}"/>'
                     f'<text x="{_fmt(x + offset + 14)}" y="{_fmt(y)}">{escape(name)}</text>')
        offset += 22 + 6 * len(name)
    return "".join(parts)


def _svg(width: int, height: int, body: str, title: str) -> str:
    return (f'<svg class="chart" xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
            f'viewBox="0 0 {width} {height}" role="img" aria-label="{escape(title)}">'
            f'<title>{escape(title)}</title>{body}</svg>')


def joint_bars(joint_names, series: dict[str, list[float]], unit: str, title: str) -> str:
    """Horizontal grouped bars: one row per joint, one bar per series (artifact)."""
    names = list(series)
    n = max(len(names), 1)
    bar_h, gap, left, right, top = 5, 5, 112, 70, 30
    row_h = bar_h * n + gap
    width = 640
    height = top + row_h * len(joint_names) + 30
    vmax = _nice_max(max((max(v) for v in series.values() if len(v)), default=0.0))
    plot_w = width - left - right
    body = [f'<text x="{left}" y="14" class="title">{escape(title)}</text>', legend(names, left, top - 6)]
    for t in np.linspace(0, vmax, 5):
        x = left + plot_w * t / vmax
        body.append(f'<line x1="{_fmt(x)}" y1="{top}" x2="{_fmt(x)}" y2="{height - 26}" class="grid"/>'
                    f'<text x="{_fmt(x)}" y="{height - 12}" text-anchor="middle">{_tick_label(t)}</text>')
    body.append(f'<text x="{width - right + 6}" y="{height - 12}">{escape(unit)}</text>')
    for j, joint in enumerate(joint_names):
        y0 = top + j * row_h
        body.append(f'<text x="{left - 6}" y="{_fmt(y0 + row_h / 2 + 2)}" text-anchor="end">{escape(joint)}</text>')
        for i, name in enumerate(names):
            value = float(series[name][j])
            w = plot_w * min(value, vmax) / vmax
            body.append(f'<rect x="{left}" y="{_fmt(y0 + i * bar_h)}" width="{_fmt(max(w, 0.5))}" height="{bar_h - 1}" '
                        f'fill="{PALETTE[i % len(PALETTE)]}"><title>{escape(name)} {escape(joint)}: '
                        f'{value:.4g} {escape(unit)}</title></rect>')
    return _svg(width, height, "".join(body), title)


def _kind_spans(kinds) -> list[tuple[int, int, str]]:
    spans, start = [], 0
    for i in range(1, len(kinds) + 1):
        if i == len(kinds) or kinds[i] != kinds[start]:
            spans.append((start, i, str(kinds[start])))
            start = i
    return spans


def time_series(series: dict[str, np.ndarray], kinds, fps: float, unit: str, title: str,
                width: int = 640, height: int = 200) -> str:
    """Lines over frames, the background banded by motion kind (each band labelled)."""
    left, right, top, bottom = 50, 12, 30, 34
    plot_w, plot_h = width - left - right, height - top - bottom
    frames = max((len(v) for v in series.values()), default=1)
    vmax = _nice_max(max((float(np.max(v)) for v in series.values() if len(v)), default=0.0))
    scale_x = plot_w / max(frames - 1, 1)
    body = [f'<text x="{left}" y="14" class="title">{escape(title)}</text>']
    fills = {}
    for start, end, kind in _kind_spans(list(kinds)[:frames]):
        fill = fills.setdefault(kind, KIND_FILLS[len(fills) % len(KIND_FILLS)])
        x0, x1 = left + start * scale_x, left + max(end - 1, start) * scale_x
        body.append(f'<rect x="{_fmt(x0)}" y="{top}" width="{_fmt(max(x1 - x0, 1))}" height="{plot_h}" fill="{fill}" '
                    f'class="kind" data-kind="{escape(kind)}"><title>{escape(kind)}: frames {start}-{end - 1}</title></rect>'
                    f'<text x="{_fmt(x0 + 3)}" y="{top + 11}" class="kindlabel">{escape(kind)}</text>')
    for t in np.linspace(0, vmax, 5):
        y = top + plot_h * (1 - t / vmax)
        body.append(f'<line x1="{left}" y1="{_fmt(y)}" x2="{left + plot_w}" y2="{_fmt(y)}" class="grid"/>'
                    f'<text x="{left - 4}" y="{_fmt(y + 3)}" text-anchor="end">{_tick_label(t)}</text>')
    seconds = (frames - 1) / fps
    for s in np.arange(0, seconds + 1e-9, max(1.0, round(seconds / 8))):
        x = left + s * fps * scale_x
        body.append(f'<text x="{_fmt(x)}" y="{height - bottom + 14}" text-anchor="middle">{s:g} s</text>')
    body.append(f'<text x="{left - 4}" y="{top - 4}" text-anchor="end">{escape(unit)}</text>')
    for i, (name, values) in enumerate(series.items()):
        pts = " ".join(f"{_fmt(left + k * scale_x)},{_fmt(top + plot_h * (1 - min(float(v), vmax) / vmax))}"
                       for k, v in enumerate(values))
        body.append(f'<polyline points="{pts}" fill="none" stroke="{PALETTE[i % len(PALETTE)]}" stroke-width="1.3">'
                    f'<title>{escape(name)}</title></polyline>')
    body.append(legend(list(series), left, height - 6))
    return _svg(width, height, "".join(body), title)


def latency_histogram(samples: dict[str, np.ndarray], budget_ms: float, title: str,
                      width: int = 420, height: int = 190, lo_ms: float = 0.005, hi_ms: float = 40.0) -> str:
    """Step histograms on a log time axis (so sub-millisecond stages and the frame budget both show),
    a dashed line at the frame budget."""
    left, right, top, bottom = 40, 10, 26, 36
    plot_w, plot_h = width - left - right, height - top - bottom
    edges = np.geomspace(lo_ms, hi_ms, 49)
    log_lo, log_hi = math.log10(lo_ms), math.log10(hi_ms)

    def x_of(ms: float) -> float:
        return left + plot_w * (math.log10(min(max(ms, lo_ms), hi_ms)) - log_lo) / (log_hi - log_lo)

    counts = {name: np.histogram(np.clip(v, lo_ms, hi_ms), bins=edges)[0] / max(len(v), 1) for name, v in samples.items()}
    cmax = max((float(c.max()) for c in counts.values() if c.size), default=1.0) or 1.0
    body = [f'<text x="{left}" y="14" class="title">{escape(title)}</text>']
    for ms in (0.01, 0.1, 1, 10):
        x = x_of(ms)
        body.append(f'<line x1="{_fmt(x)}" y1="{top}" x2="{_fmt(x)}" y2="{top + plot_h}" class="grid"/>'
                    f'<text x="{_fmt(x)}" y="{top + plot_h + 13}" text-anchor="middle">{ms:g} ms</text>')
    xb = x_of(budget_ms)
    body.append(f'<line x1="{_fmt(xb)}" y1="{top - 4}" x2="{_fmt(xb)}" y2="{top + plot_h}" class="budget"/>'
                f'<text x="{_fmt(xb - 3)}" y="{top + 6}" text-anchor="end" class="budgetlabel">{budget_ms:.2f} ms</text>')
    for i, (name, c) in enumerate(counts.items()):
        pts = [f"{_fmt(x_of(edges[0]))},{_fmt(top + plot_h)}"]
        for k, frac in enumerate(c):
            y = top + plot_h * (1 - frac / cmax)
            pts += [f"{_fmt(x_of(edges[k]))},{_fmt(y)}", f"{_fmt(x_of(edges[k + 1]))},{_fmt(y)}"]
        pts.append(f"{_fmt(x_of(edges[-1]))},{_fmt(top + plot_h)}")
        colour = PALETTE[i % len(PALETTE)]
        body.append(f'<polyline points="{" ".join(pts)}" fill="{colour}" fill-opacity="0.15" stroke="{colour}" '
                    f'stroke-width="1.2"><title>{escape(name)}</title></polyline>')
    body.append(f'<line x1="{left}" y1="{top + plot_h}" x2="{left + plot_w}" y2="{top + plot_h}" class="axis"/>')
    body.append(legend(list(samples), left, height - 4))
    return _svg(width, height, "".join(body), title)
