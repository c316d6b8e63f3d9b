"""Writes the ask-latency plot of bench/bo_ask.sh as a small hand-made SVG
(log-log axes, one line per library), so the benchmark needs no plotting package.

Usage: plot_lines.py results.json out.svg
"""

import json
import math
import sys

W, H, L, R, T, B = 640, 400, 70, 20, 30, 50


def main():
    rows = json.load(open(sys.argv[1]))["results"]
    series = [("Apprentice bo-ucb ask (p50)", "apprentice_p50_ms", "#1f77b4"),
              ("Optuna GPSampler ask (p50)", "optuna_p50_ms", "#d62728")]
    xs = [r["n"] for r in rows]
    ys = [r[k] for r in rows for _, k, _ in series]
    x0, x1 = math.log10(min(xs)), math.log10(max(xs))
    y0, y1 = math.floor(math.log10(min(ys))), math.ceil(math.log10(max(ys)))
    px = lambda v: L + (math.log10(v) - x0) / (x1 - x0) * (W - L - R)
    py = lambda v: H - B - (math.log10(v) - y0) / (y1 - y0) * (H - T - B)
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif" font-size="12">',
           f'<rect width="{W}" height="{H}" fill="white"/>',
           f'<text x="{W / 2}" y="18" text-anchor="middle">Ask latency vs completed observations N (6-D: 2 + 4 context)</text>']
    for e in range(y0, y1 + 1):
        y = py(10 ** e)
        out.append(f'<line x1="{L}" x2="{W - R}" y1="{y}" y2="{y}" stroke="#ddd"/>')
        out.append(f'<text x="{L - 6}" y="{y + 4}" text-anchor="end">{10 ** e:g} ms</text>')
    for n in xs:
        x = px(n)
        out.append(f'<line x1="{x}" x2="{x}" y1="{T}" y2="{H - B}" stroke="#eee"/>')
        out.append(f'<text x="{x}" y="{H - B + 16}" text-anchor="middle">{n}</text>')
    out.append(f'<text x="{W / 2}" y="{H - 10}" text-anchor="middle">N (log scale)</text>')
    for i, (label, key, colour) in enumerate(series):
        points = " ".join(f"{px(r['n']):.1f},{py(r[key]):.1f}" for r in rows)
        out.append(f'<polyline points="{points}" fill="none" stroke="{colour}" stroke-width="2"/>')
        for r in rows:
            out.append(f'<circle cx="{px(r["n"]):.1f}" cy="{py(r[key]):.1f}" r="3" fill="{colour}"/>')
        out.append(f'<text x="{L + 10}" y="{T + 16 + 16 * i}" fill="{colour}">{label}</text>')
    out.append("</svg>")
    open(sys.argv[2], "w").write("\n".join(out) + "\n")


if __name__ == "__main__":
    main()
