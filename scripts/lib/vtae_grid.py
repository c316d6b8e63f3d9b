"""Helpers of scripts/vtae_reaching.sh (standard library only).

fit URL TASK BODY
    POST the model BODY on TASK, poll until ready, print its id.
report URL TASK RUNS OUT SEEDS OPTIMIZERS KIND=ID...
    Learning curves (mean ± standard error over the seeds, SVG per kind), the
    greedy error on the held-out goals, and the 12 x 12 latent-grid check of
    every model, as markdown tables on stdout.
"""
import csv
import json
import math
import re
import sys
import time
import urllib.request
from pathlib import Path


def call(url, method="GET", body=None):
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(url, data=data, method=method,
                                     headers={"content-type": "application/json"})
    with urllib.request.urlopen(request, timeout=600) as response:
        return json.loads(response.read())


def fit(url, task, body):
    model = call(f"{url}/v1/tasks/{task}/models", "POST", json.loads(body))
    mid = model["id"]
    started = time.time()
    while model["status"] in ("queued", "fitting"):
        time.sleep(0.5)
        model = call(f"{url}/v1/tasks/{task}/models/{mid}")
    if model["status"] != "ready":
        sys.exit(f"model {mid} {model['status']}: {model.get('error')}")
    print(f"model {mid}: {model['kind']} ready in {model['fit_ms']} ms "
          f"(wall {time.time() - started:.1f} s), weights_rmse {model['summary']['weights_rmse']:.4g}, "
          f"trajectory_rmse {model['summary']['trajectory_rmse']}", file=sys.stderr)
    print(mid)


def mean_se(values):
    m = sum(values) / len(values)
    var = sum((v - m) ** 2 for v in values) / max(len(values) - 1, 1)
    return m, math.sqrt(var / len(values))


def mm(pair):
    return f"{1e3 * pair[0]:.2f} ± {1e3 * pair[1]:.2f}"


COLOURS = {"bo-ucb": "#1f77b4", "creps": "#d62728", "ccmaes": "#2ca02c"}
LABELS = {"bo-ucb": "BO-CPS", "creps": "C-REPS", "ccmaes": "C-CMA-ES"}


def curve_svg(path, title, curves):
    """curves: {optimizer: [(episodes, mean, se)]}, rewards in metres, drawn in mm."""
    w, h, left, right, top, bottom = 760, 420, 80, 150, 40, 50
    points = [p for c in curves.values() for p in c]
    xmax = max(p[0] for p in points)
    lo = min(1e3 * (p[1] - p[2]) for p in points)
    hi = max(1e3 * (p[1] + p[2]) for p in points)
    pad = 0.05 * (hi - lo or 1.0)
    lo, hi = lo - pad, hi + pad
    sx = lambda x: left + (w - left - right) * x / xmax
    sy = lambda y: top + (h - top - bottom) * (hi - y) / (hi - lo)
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="12">',
           f'<rect width="{w}" height="{h}" fill="white"/>',
           f'<text x="{w / 2}" y="22" text-anchor="middle" font-size="15">{title}</text>',
           f'<line x1="{left}" y1="{h - bottom}" x2="{w - right}" y2="{h - bottom}" stroke="black"/>',
           f'<line x1="{left}" y1="{top}" x2="{left}" y2="{h - bottom}" stroke="black"/>',
           f'<text x="{(left + w - right) / 2}" y="{h - 12}" text-anchor="middle">episodes</text>',
           f'<text x="18" y="{(top + h - bottom) / 2}" text-anchor="middle" transform="rotate(-90 18 {(top + h - bottom) / 2})">mean reward per bin (mm), mean ± s.e.</text>']
    for i in range(6):
        y = lo + (hi - lo) * i / 5
        out.append(f'<text x="{left - 6}" y="{sy(y) + 4:.1f}" text-anchor="end">{y:.1f}</text>')
        out.append(f'<line x1="{left}" y1="{sy(y):.1f}" x2="{w - right}" y2="{sy(y):.1f}" stroke="#ddd"/>')
    for i in range(6):
        x = xmax * i / 5
        out.append(f'<text x="{sx(x):.1f}" y="{h - bottom + 16}" text-anchor="middle">{x:.0f}</text>')
    for k, (optimizer, curve) in enumerate(curves.items()):
        colour = COLOURS.get(optimizer, "black")
        upper = " ".join(f"{sx(e):.1f},{sy(1e3 * (m + s)):.1f}" for e, m, s in curve)
        lower = " ".join(f"{sx(e):.1f},{sy(1e3 * (m - s)):.1f}" for e, m, s in reversed(curve))
        out.append(f'<polygon points="{upper} {lower}" fill="{colour}" fill-opacity="0.2" stroke="none"/>')
        line = " ".join(f"{sx(e):.1f},{sy(1e3 * m):.1f}" for e, m, _ in curve)
        out.append(f'<polyline points="{line}" fill="none" stroke="{colour}" stroke-width="2"/>')
        out.append(f'<text x="{w - right + 10}" y="{top + 20 + 18 * k}" fill="{colour}">{LABELS.get(optimizer, optimizer)}</text>')
    out.append("</svg>")
    Path(path).write_text("\n".join(out))


def trajectories_svg(path, title, demos, grid):
    """x-y projection of the demonstrations (grey) and the decoded grid (colour)."""
    w, h, m = 520, 520, 40
    xs = [p[0] for t in demos + grid for p in t]
    ys = [p[1] for t in demos + grid for p in t]
    x0, x1, y0, y1 = min(xs), max(xs), min(ys), max(ys)
    span = max(x1 - x0, y1 - y0) or 1.0
    sx = lambda x: m + (w - 2 * m) * (x - x0) / span
    sy = lambda y: h - m - (h - 2 * m) * (y - y0) / span
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="12">',
           f'<rect width="{w}" height="{h}" fill="white"/>',
           f'<text x="{w / 2}" y="20" text-anchor="middle" font-size="14">{title}</text>']
    for t in demos:
        pts = " ".join(f"{sx(p[0]):.1f},{sy(p[1]):.1f}" for p in t)
        out.append(f'<polyline points="{pts}" fill="none" stroke="#bbb" stroke-width="0.7"/>')
    for i, t in enumerate(grid):
        hue = int(300 * i / max(len(grid) - 1, 1))
        pts = " ".join(f"{sx(p[0]):.1f},{sy(p[1]):.1f}" for p in t)
        out.append(f'<polyline points="{pts}" fill="none" stroke="hsl({hue},80%,45%)" stroke-width="1"/>')
    out.append(f'<text x="{m}" y="{h - 10}">x (m) → , y (m) ↑; grey: demonstrations</text>')
    out.append("</svg>")
    Path(path).write_text("\n".join(out))


def second_difference_ms(t):
    """Mean over steps and dimensions of (x_t - 2x_{t-1} + x_{t-2})^2."""
    total, n = 0.0, 0
    for a, b, c in zip(t, t[1:], t[2:]):
        for d in range(len(a)):
            total += (c[d] - 2 * b[d] + a[d]) ** 2
            n += 1
    return total / n


def rms(a, b):
    return math.sqrt(sum((x - y) ** 2 for p, q in zip(a, b) for x, y in zip(p, q)) / (len(a) * len(a[0])))


def demonstrations(url, task):
    items, after = [], None
    while True:
        page = call(f"{url}/v1/tasks/{task}/demonstrations?limit=1000" + (f"&after={after}" if after else ""))
        items += page["items"]
        after = page["next_after"]
        if after is None:
            return items


def grid_check(url, task, kind, mid, demos, out):
    model = call(f"{url}/v1/tasks/{task}/models/{mid}")
    points = model["latent"]
    q = len(points[0])
    lo = [min(p[k] for p in points) for k in range(q)]
    hi = [max(p[k] for p in points) for k in range(q)]
    axes = [[lo[k] + (hi[k] - lo[k]) * i / 11 for i in range(12)] for k in range(2)]
    context_of = [d["context"] for d in demos]
    mid_context = [sum(c[k] for c in context_of) / len(context_of) for k in range(len(context_of[0]))]
    grid = []
    for a in axes[0]:
        for b in axes[1]:
            latent = [a, b] + [0.5 * (lo[k] + hi[k]) for k in range(2, q)]
            decoded = call(f"{url}/v1/tasks/{task}/models/{mid}/decode", "POST",
                           {"latent": latent, "context": mid_context})
            grid.append(decoded["trajectory"])
    demo_paths = [d["trajectory"] for d in demos]
    smooth = sum(second_difference_ms(t) for t in grid) / len(grid)
    demo_smooth = sum(second_difference_ms(t) for t in demo_paths) / len(demo_paths)
    nearest = [min(rms(t, d) for d in demo_paths) for t in grid]
    loo = [min(rms(t, d) for j, d in enumerate(demo_paths) if j != i) for i, t in enumerate(demo_paths)]
    outside = sum(1 for n in nearest if n > max(loo))
    trajectories_svg(Path(out) / f"reaching_grid_{kind}.svg",
                     f"{kind}: 12 x 12 latent grid decoded (context {mid_context[0]:.3f})",
                     demo_paths, grid)
    return {
        "kind": kind, "smooth": smooth, "demo_smooth": demo_smooth,
        "nearest": sum(nearest) / len(nearest), "loo": sum(loo) / len(loo),
        "outside": outside, "box": (lo, hi), "rmse": model["summary"]["trajectory_rmse"],
    }


def report(url, task, runs, out, seeds, optimizers, models):
    runs, out, seeds = Path(runs), Path(out), int(seeds)
    optimizers = optimizers.split()
    print(f"### reaching: {seeds} seeds (mean ± s.e. over seeds, mm)")
    print("| space | optimiser | episodes 1–25 | 101–125 | last 25 | greedy policy, 100 held-out goals |")
    print("|---|---|---:|---:|---:|---:|")
    for kind, _ in models:
        curves = {}
        for optimizer in optimizers:
            bins, greedy = {}, []
            for seed in range(1, seeds + 1):
                curve = next((runs / kind / optimizer / str(seed)).glob("*_curve.csv"))
                for row in csv.DictReader(open(curve)):
                    bins.setdefault(int(row["episodes"]), []).append(float(row["mean_reward"]))
                text = (runs / kind / optimizer / f"{seed}.txt").read_text()
                greedy.append(float(re.search(r"held-out contexts: mean reward (\S+)", text).group(1)))
            keys = sorted(bins)
            curves[optimizer] = [(e, *mean_se(bins[e])) for e in keys]
            at = lambda e: mm(mean_se(bins[e])) if e in bins else "–"
            print(f"| {kind} | `{optimizer}` | {at(25)} | {at(125)} | {mm(mean_se(bins[keys[-1]]))} "
                  f"| {mm(mean_se(greedy))} |")
        curve_svg(out / f"reaching_{kind}_curves.svg",
                  f"reaching in the {kind} latent space: {seeds} seeds", curves)
    demos = demonstrations(url, task)
    print()
    print(f"### 12 x 12 latent grid, decoded at the mean context ({len(demos)} demonstrations)")
    print("| model | trajectory_rmse (mm) | mean sq. 2nd difference (µm²) | demonstrations' (µm²) "
          "| grid → nearest demonstration, RMS (mm) | demonstration → nearest other (mm) | grid trajectories farther than any demonstration "
          "| latent box of the fitted points |")
    print("|---|---:|---:|---:|---:|---:|---:|---|")
    for kind, mid in models:
        g = grid_check(url, task, kind, mid, demos, out)
        rmse = "–" if g["rmse"] is None else f"{1e3 * g['rmse']:.2f}"
        print(f"| {kind} | {rmse} | {1e12 * g['smooth']:.3f} | {1e12 * g['demo_smooth']:.3f} "
              f"| {1e3 * g['nearest']:.2f} | {1e3 * g['loo']:.2f} | {g['outside']} / 144 "
              f"| {' × '.join(f'[{l:.2f}, {h:.2f}]' for l, h in zip(*g['box']))} |")


if __name__ == "__main__":
    if sys.argv[1] == "fit":
        fit(*sys.argv[2:5])
    elif sys.argv[1] == "report":
        url, task, runs, out, seeds, optimizers = sys.argv[2:8]
        models = [tuple(a.split("=")) for a in sys.argv[8:]]
        report(url, task, runs, out, seeds, optimizers, models)
    else:
        sys.exit(__doc__)
