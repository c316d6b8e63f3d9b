"""Tables and curves of scripts/eigenforce_results.sh (standard library only).

Usage: eigenforce_summary.py TMP OUT ITERS TITLE KEY NAME=LABEL...

Reads TMP/NAME/*_adapt.csv (every trial of every run) and *_greedy.csv (each
run's greedy policy after its last trial), prints a markdown table of mean ±
standard error over runs, and writes OUT/eigenforce_KEY.csv (the mean curve per
configuration, rollout rewards in bins of 10 iterations) and
OUT/eigenforce_KEY.svg (those curves with ± s.e. bands).
"""

import csv
import math
import sys
from pathlib import Path

BIN = 10
COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b",
           "#e377c2", "#7f7f7f", "#bcbd22", "#17becf", "#000000", "#aec7e8"]


def mean_se(values):
    m = sum(values) / len(values)
    var = sum((v - m) ** 2 for v in values) / max(len(values) - 1, 1)
    return m, math.sqrt(var / len(values))


def runs_of(directory):
    """Per run: the rewards of its trials in order, and its greedy reward."""
    rewards = {}
    for row in csv.DictReader(open(next(directory.glob("*_adapt.csv")))):
        rewards.setdefault(int(row["context_index"]), []).append(float(row["reward"]))
    greedy = {int(r["context_index"]): float(r["greedy_reward"])
              for r in csv.DictReader(open(next(directory.glob("*_greedy.csv"))))}
    return [(rewards[i], greedy[i]) for i in sorted(rewards)]


def binned(rewards, iters):
    return [sum(rewards[b:b + BIN]) / len(rewards[b:b + BIN]) for b in range(0, iters, BIN)]


def main():
    tmp, out, iters, title, key = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5]
    configs = [arg.split("=", 1) for arg in sys.argv[6:]]
    checkpoints = [c for c in (10, 50, 100, 250, 500, 1000, 5000) if c <= iters]
    if iters not in checkpoints:
        checkpoints.append(iters)
    print(f"### {title}, {iters} iterations")
    print(f"Mean ± s.e. over runs of the rollout reward exp(−λ·MSE), averaged over the "
          f"{BIN} iterations ending at the one named; last column: the greedy policy "
          f"(the final mean) after {iters} iterations.")
    print()
    print("| configuration | runs | " + " | ".join(f"it. {c}" for c in checkpoints) + " | greedy |")
    print("|---|---:|" + "---:|" * (len(checkpoints) + 1))
    curves = []
    for name, label in configs:
        runs = runs_of(tmp / name)
        cells = []
        for c in checkpoints:
            m, se = mean_se([sum(r[c - BIN:c]) / BIN for r, _ in runs])
            cells.append(f"{m:.3f} ± {se:.3f}")
        m, se = mean_se([g for _, g in runs])
        cells.append(f"{m:.3f} ± {se:.3f}")
        print(f"| {label} | {len(runs)} | " + " | ".join(cells) + " |")
        per_bin = list(zip(*[binned(r, iters) for r, _ in runs]))
        curves.append((label, [mean_se(list(b)) for b in per_bin]))
    print()
    out.mkdir(parents=True, exist_ok=True)
    with open(out / f"eigenforce_{key}.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["configuration", "iteration_end", "mean_reward", "se"])
        for label, points in curves:
            for b, (m, se) in enumerate(points):
                w.writerow([label, min((b + 1) * BIN, iters), f"{m:.6f}", f"{se:.6f}"])
    plot(out / f"eigenforce_{key}.svg", f"{title}", curves, iters)
    print(f"curves: {out / f'eigenforce_{key}.svg'}")
    print()


def plot(path, title, curves, iters):
    W, H, L, R, T, B = 760, 460, 60, 220, 30, 45
    px = lambda x: L + x / iters * (W - L - R)
    py = lambda y: H - B - y * (H - T - B)
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif" font-size="12">',
           f'<rect width="{W}" height="{H}" fill="white"/>',
           f'<text x="{(W - R + L) / 2}" y="18" text-anchor="middle">{title}</text>']
    for k in range(6):
        y = py(k / 5)
        out.append(f'<line x1="{L}" x2="{W - R}" y1="{y}" y2="{y}" stroke="#ddd"/>')
        out.append(f'<text x="{L - 6}" y="{y + 4}" text-anchor="end">{k / 5:.1f}</text>')
    for k in range(6):
        x = px(iters * k / 5)
        out.append(f'<text x="{x}" y="{H - B + 16}" text-anchor="middle">{iters * k // 5}</text>')
    out.append(f'<text x="{(W - R + L) / 2}" y="{H - 8}" text-anchor="middle">iteration (rollouts, bins of {BIN})</text>')
    out.append(f'<text x="14" y="{(H - B + T) / 2}" transform="rotate(-90 14 {(H - B + T) / 2})" text-anchor="middle">rollout reward (mean ± s.e.)</text>')
    for i, (label, points) in enumerate(curves):
        colour = COLOURS[i % len(COLOURS)]
        xs = [px(min((b + 1) * BIN, iters)) for b in range(len(points))]
        upper = [py(min(1.0, m + se)) for m, se in points]
        lower = [py(max(0.0, m - se)) for m, se in points]
        band = " ".join(f"{x:.1f},{y:.1f}" for x, y in zip(xs + xs[::-1], upper + lower[::-1]))
        out.append(f'<polygon points="{band}" fill="{colour}" opacity="0.15"/>')
        line = " ".join(f"{x:.1f},{py(m):.1f}" for x, (m, _) in zip(xs, points))
        out.append(f'<polyline points="{line}" fill="none" stroke="{colour}" stroke-width="2"/>')
        y = T + 10 + 18 * i
        out.append(f'<line x1="{W - R + 10}" x2="{W - R + 30}" y1="{y}" y2="{y}" stroke="{colour}" stroke-width="2"/>')
        out.append(f'<text x="{W - R + 36}" y="{y + 4}">{label}</text>')
    out.append("</svg>")
    path.write_text("\n".join(out) + "\n")


if __name__ == "__main__":
    main()
