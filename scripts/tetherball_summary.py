"""Summarises scripts/tetherball_results.sh's runs: per optimiser, the hit rate and
mean reward of each iteration's sampled trials (mean ± s.e. over seeds) beside the
best iteration so far, and the greedy policy on the held-out contexts.
Usage: tetherball_summary.py OUT SEEDS ITERATIONS OPTIMIZER..."""
import csv
import math
import re
import sys
from pathlib import Path

out, seeds, iterations = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
optimizers = sys.argv[4:]
thesis = {"creps": 80, "creps-cma": 80, "cmore": 75, "ccmaes": 62}


def mean_se(values):
    m = sum(values) / len(values)
    var = sum((v - m) ** 2 for v in values) / max(len(values) - 1, 1)
    return m, math.sqrt(var / len(values))


rates, rewards, greedy = {}, {}, {}
for o in optimizers:
    hit_runs, reward_runs, finals = [], [], []
    for seed in range(1, seeds + 1):
        rows = list(csv.DictReader(open(out / f"tetherball_thesis_{o}_seed{seed}_curve.csv")))
        hit_runs.append([100 * float(r["success_rate"]) for r in rows][:iterations])
        reward_runs.append([float(r["mean_reward"]) for r in rows][:iterations])
        text = (out / f"tetherball_thesis_{o}_seed{seed}.txt").read_text()
        finals.append(float(re.search(r"held-out contexts: .*success (\S+) %", text).group(1)))
    rates[o], rewards[o], greedy[o] = hit_runs, reward_runs, mean_se(finals)
    with open(out / f"tetherball_thesis_{o}.csv", "w") as f:
        f.write("iteration,hit_rate_mean,hit_rate_se,hit_rate_best_so_far,"
                "reward_mean,reward_se,reward_best_so_far\n")
        for i in range(iterations):
            hm, hse = mean_se([r[i] for r in hit_runs])
            rm, rse = mean_se([r[i] for r in reward_runs])
            hb = sum(max(r[: i + 1]) for r in hit_runs) / seeds
            rb = sum(max(r[: i + 1]) for r in reward_runs) / seeds
            f.write(f"{i + 1},{hm:.2f},{hse:.2f},{hb:.2f},{rm:.2f},{rse:.2f},{rb:.2f}\n")

shown = sorted({1, 2, 5, 10, 20, 30, 50, 75, 100, iterations} & set(range(1, iterations + 1)))
print(f"### tetherball, thesis protocol: 250 samples per iteration, {iterations} iterations, "
      f"{seeds} seeds")
print("Hit rate of the iteration's sampled trials, mean ± s.e. over seeds "
      "(best iteration so far in brackets):\n")


def per_iteration(runs, unit):
    """Prints a row per shown iteration: mean ± s.e. over seeds (best so far)."""
    print("| iteration | " + " | ".join(f"`{o}`" for o in optimizers) + " |")
    print("|---:|" + "---:|" * len(optimizers))
    for i in shown:
        cells = []
        for o in optimizers:
            m, se = mean_se([r[i - 1] for r in runs[o]])
            best = sum(max(r[:i]) for r in runs[o]) / seeds
            cells.append(f"{m:.1f} ± {se:.1f}{unit} ({best:.1f})")
        print(f"| {i} | " + " | ".join(cells) + " |")


per_iteration(rates, " %")
print("| greedy policy, held-out contexts | " + " | ".join(
    f"{greedy[o][0]:.1f} ± {greedy[o][1]:.1f} %" for o in optimizers) + " |")
print("| thesis, converged (Fig. 5.15) | " + " | ".join(
    f"{thesis[o]} %" if o in thesis else "—" for o in optimizers) + " |")
print("\nMean reward of the iteration's sampled trials (best iteration so far in brackets):\n")
per_iteration(rewards, "")
