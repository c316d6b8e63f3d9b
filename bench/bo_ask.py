"""Ask latency of `bo-ucb` over HTTP against Optuna's GPSampler on the same data.

Problem: 6-D inputs = 2 optimized parameters in [0, 1]^2 plus 4 context values in
[0, 1]^4, reward f(x, s) = -||x - A s||^2 + 0.1 sin(5 x0) with a fixed A. For each N
in LEVELS both sides hold the same N completed observations:
- Apprentice: a `raw` task (D = 2, C = 4) gets N demonstrations with rewards, a
  `bo-ucb` run is created on it (the surrogate is fitted at creation); each timed
  ask is at a fresh random context and is then failed, so N stays fixed.
- Optuna: a study with GPSampler(seed=1) over the 6 parameters gets the N points as
  completed trials (create_trial + add_trial); each timed ask samples all 6
  (study.ask(fixed_distributions)), then the trial is told FAIL (GPSampler only
  models COMPLETE trials), so N stays fixed.
Optuna cannot fix a context, so it optimizes over all 6 inputs; both fit a GP on
the same N points and maximize an acquisition function on every ask. Optuna also
refits its kernel hyperparameters on every ask; Apprentice refits them on tells
(every tell below 50 observations, then every 10th) and the script also times that
refit (a run created on N demonstrations fits once at creation).

Usage: bo_ask.py BASE_URL [out.json]. Prints a markdown table.
"""

import json
import os
import statistics
import sys
import time

import numpy as np
import optuna
from optuna.distributions import FloatDistribution

from bo_common import Api, reward

LEVELS = [int(v) for v in os.environ.get("BO_LEVELS", "10,50,100,200,500").split(",")]
ASKS = int(os.environ.get("BO_ASKS", "20"))
# BO_OURS_ONLY=1 measures Apprentice's side only (a before/after check of our code).
OURS_ONLY = os.environ.get("BO_OURS_ONLY") == "1"


def data(n, seed=0):
    rng = np.random.default_rng(seed)
    xs, ss = rng.random((n, 2)), rng.random((n, 4))
    return [(x, s, reward(x, s)) for x, s in zip(xs, ss)]


def apprentice_level(api, n):
    task = api.call("POST", "/v1/tasks", {
        "name": f"bo-ask-{n}",
        "context": [{"name": f"s{i}", "lower": 0.0, "upper": 1.0} for i in range(4)],
        "encoding": {"kind": "raw", "dim": 2},
        "bounds": {"lower": [0.0, 0.0], "upper": [1.0, 1.0]},
    })
    demonstrations = [{"context": s.tolist(), "weights": x.tolist(), "reward": r} for x, s, r in data(n)]
    api.call("POST", f"/v1/tasks/{task['id']}/demonstrations", {"demonstrations": demonstrations})
    start = time.perf_counter()
    run = api.call("POST", f"/v1/tasks/{task['id']}/runs", {"optimizer": {"kind": "bo-ucb"}, "seed": 1})
    fit_ms = (time.perf_counter() - start) * 1e3
    rng = np.random.default_rng(1)
    times = []
    for _ in range(ASKS):
        context = rng.random(4).tolist()
        start = time.perf_counter()
        trial = api.call("POST", f"/v1/runs/{run['id']}/ask", {"context": context})
        times.append((time.perf_counter() - start) * 1e3)
        api.call("POST", f"/v1/runs/{run['id']}/trials/{trial['id']}/fail", {"reason": "benchmark"})
    return times, fit_ms


def optuna_level(n):
    space = {f"x{i}": FloatDistribution(0.0, 1.0) for i in range(6)}
    study = optuna.create_study(direction="maximize", sampler=optuna.samplers.GPSampler(seed=1))
    for x, s, r in data(n):
        params = {f"x{i}": float(v) for i, v in enumerate(np.concatenate([x, s]))}
        study.add_trial(optuna.trial.create_trial(params=params, distributions=space, value=r))
    times = []
    for _ in range(ASKS):
        start = time.perf_counter()
        trial = study.ask(fixed_distributions=space)
        times.append((time.perf_counter() - start) * 1e3)
        study.tell(trial, state=optuna.trial.TrialState.FAIL)
    return times


def main():
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    api = Api(sys.argv[1])
    results = []
    print("| N | Apprentice ask p50 ms | p90 ms | Apprentice fit at creation ms "
          "| Optuna GPSampler ask p50 ms | p90 ms | Optuna/Apprentice (p50) |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for n in LEVELS:
        ours, fit_ms = apprentice_level(api, n)
        q = lambda t, p: statistics.quantiles(t, n=10)[p - 1] if len(t) > 1 else t[0]
        if OURS_ONLY:
            print(f"| {n} | {statistics.median(ours):.2f} | {q(ours, 9):.2f} | {fit_ms:.0f} | – | – | – |",
                  flush=True)
            continue
        theirs = optuna_level(n)
        row = {
            "n": n,
            "apprentice_p50_ms": statistics.median(ours),
            "apprentice_p90_ms": q(ours, 9),
            "apprentice_fit_ms": fit_ms,
            "optuna_p50_ms": statistics.median(theirs),
            "optuna_p90_ms": q(theirs, 9),
        }
        row["ratio"] = row["optuna_p50_ms"] / row["apprentice_p50_ms"]
        results.append(row)
        print(f"| {n} | {row['apprentice_p50_ms']:.2f} | {row['apprentice_p90_ms']:.2f} "
              f"| {fit_ms:.0f} | {row['optuna_p50_ms']:.1f} | {row['optuna_p90_ms']:.1f} "
              f"| {row['ratio']:.0f}x |", flush=True)
    if len(sys.argv) > 2:
        with open(sys.argv[2], "w") as f:
            json.dump({"asks": ASKS, "results": results}, f, indent=2)


if __name__ == "__main__":
    main()
