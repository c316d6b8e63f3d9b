"""`bo-ucb` in the sequential ask -> tell loop users run, against Optuna's GPSampler.

Problem (the one of bench/bo_ask.py): 6-D inputs = 2 searched parameters x in
[0, 1]^2 plus 4 context values s in [0, 1]^4, a smooth noise-free reward
f(x, s) = -||x - (0.5 + A (s - 0.5))||^2 + 0.1 sin(5 x0) with a fixed A.

- Apprentice: a `raw` task (D = 2, C = 4) without demonstrations and a `bo-ucb`
  run (default settings, seed 1), driven through the real HTTP server: each step
  draws a context, asks at it, and tells f at the returned x. The observations are
  the completed trials; the ask's time includes its wait for a refit in flight
  (an ask waits for its run's refit, so a seeded run reproduces its trials).
- Optuna: a study with GPSampler(seed=1) over the 6 inputs, in the same loop
  (ask, then tell f at the trial's x and s) while N < BO_OPTUNA_LOOP (default
  200). Optuna cannot fix a context, so it chooses s as well as x; its regret is
  taken at the context it chose. Beyond BO_OPTUNA_LOOP its loop is too slow to
  finish (seconds per ask): each larger level is timed on fixed data instead, the
  first N observations of Apprentice's loop added as completed trials, with
  BO_OPTUNA_FIXED_ASKS (default 3) asks each told FAIL so N stays fixed.

Regret of a step: max over x of f(x, s) minus f at the x tried, at that step's s.
Each level L of BO_LEVELS reports the asks made with N in [L - w, L) observations,
w = max(5, L / 10): ask p50 and p90 and the mean regret.

Usage: bo_loop.py BASE_URL [out.json]. BO_OURS_ONLY=1 runs Apprentice's side only.
BO_SPLIT=1 also reads the run summary after each ask (outside the timed ask) and
reports the p50 of `last_ask.milliseconds`, the acquisition search alone.
Prints a markdown table.
"""

import json
import os
import statistics
import sys
import time

import numpy as np

from bo_common import Api, centre, reward

LEVELS = [int(v) for v in os.environ.get("BO_LEVELS", "10,50,100,200,500,1000,2000").split(",")]
OURS_ONLY = os.environ.get("BO_OURS_ONLY") == "1"
OPTUNA_LOOP = int(os.environ.get("BO_OPTUNA_LOOP", "200"))
OPTUNA_FIXED_ASKS = int(os.environ.get("BO_OPTUNA_FIXED_ASKS", "3"))
SPLIT = os.environ.get("BO_SPLIT") == "1"
GRID = np.linspace(0.0, 1.0, 200_001)


def best_reward(s):
    """max_x f(x, s): x1 at its centre (clipped), x0 on a 5e-6 grid."""
    c = centre(s)
    x1 = min(max(c[1], 0.0), 1.0)
    f0 = -((GRID - c[0]) ** 2) + 0.1 * np.sin(5 * GRID)
    return float(f0.max() - (x1 - c[1]) ** 2)


def window(level):
    return max(5, level // 10)


def apprentice_loop(api, n_max):
    """(n, ask ms, regret) per step, the acquisition ms per step (BO_SPLIT, else
    empty), and the observations (x, s, f)."""
    task = api.call("POST", "/v1/tasks", {
        "name": "bo-loop",
        "context": [{"name": f"s{i}", "lower": 0.0, "upper": 1.0} for i in range(4)],
        "encoding": {"kind": "raw", "dim": 2},
        "bounds": {"lower": [0.0, 0.0], "upper": [1.0, 1.0]},
    })
    run = api.call("POST", f"/v1/tasks/{task['id']}/runs", {"optimizer": {"kind": "bo-ucb"}, "seed": 1})
    rng = np.random.default_rng(1)
    steps, acquisitions, data = [], [], []
    for n in range(n_max):
        s = rng.random(4)
        start = time.perf_counter()
        trial = api.call("POST", f"/v1/runs/{run['id']}/ask", {"context": s.tolist()})
        ms = (time.perf_counter() - start) * 1e3
        if SPLIT:
            summary = api.call("GET", f"/v1/runs/{run['id']}")
            acquisitions.append((n, summary["telemetry"]["last_ask"]["milliseconds"]))
        x = np.asarray(trial["weights"])
        r = reward(x, s)
        api.call("POST", f"/v1/runs/{run['id']}/trials/{trial['id']}/tell", {"reward": r})
        steps.append((n, ms, best_reward(s) - r))
        data.append((x, s, r))
    return steps, acquisitions, data


def optuna_study():
    import optuna
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna.create_study(direction="maximize", sampler=optuna.samplers.GPSampler(seed=1))


def optuna_space():
    from optuna.distributions import FloatDistribution
    return {f"v{i}": FloatDistribution(0.0, 1.0) for i in range(6)}


def optuna_loop(n_max):
    study, space = optuna_study(), optuna_space()
    steps = []
    for n in range(n_max):
        start = time.perf_counter()
        trial = study.ask(fixed_distributions=space)
        ms = (time.perf_counter() - start) * 1e3
        v = np.array([trial.params[f"v{i}"] for i in range(6)])
        x, s = v[:2], v[2:]
        r = reward(x, s)
        study.tell(trial, r)
        steps.append((n, ms, best_reward(s) - r))
    return steps


def optuna_fixed(data, n, asks):
    """Ask times of GPSampler holding the first n observations of `data`."""
    import optuna
    study, space = optuna_study(), optuna_space()
    for x, s, r in data[:n]:
        params = {f"v{i}": float(v) for i, v in enumerate(np.concatenate([x, s]))}
        study.add_trial(optuna.trial.create_trial(params=params, distributions=space, value=r))
    times = []
    for _ in range(asks):
        start = time.perf_counter()
        trial = study.ask(fixed_distributions=space)
        times.append((time.perf_counter() - start) * 1e3)
        study.tell(trial, state=optuna.trial.TrialState.FAIL)
    return times


def summary(steps, level):
    inside = [(ms, regret) for n, ms, regret in steps if level - window(level) <= n < level]
    if not inside:
        return None
    times = [ms for ms, _ in inside]
    p90 = statistics.quantiles(times, n=10)[8] if len(times) > 1 else times[0]
    return statistics.median(times), p90, statistics.fmean(r for _, r in inside)


def main():
    api = Api(sys.argv[1])
    n_max = max(LEVELS)
    start = time.perf_counter()
    ours, acquisitions, data = apprentice_loop(api, n_max)
    ours_s = time.perf_counter() - start
    theirs, theirs_s = [], None
    if not OURS_ONLY:
        start = time.perf_counter()
        theirs = optuna_loop(min(n_max, OPTUNA_LOOP))
        theirs_s = time.perf_counter() - start
    print(f"Apprentice loop of {n_max} steps: {ours_s:.1f} s"
          + ("" if theirs_s is None else f"; Optuna loop of {len(theirs)} steps: {theirs_s:.1f} s"))
    if SPLIT:
        print("acquisition p50 ms (`last_ask.milliseconds`): " + ", ".join(
            f"N = {level}: {statistics.median(ms for n, ms in acquisitions if level - window(level) <= n < level):.2f}"
            for level in LEVELS))
    print("| N | Apprentice ask p50 ms | p90 ms | mean regret | Optuna ask p50 ms | p90 ms "
          "| Optuna mean regret | Optuna / Apprentice (p50) |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    results = []
    for level in LEVELS:
        p50, p90, regret = summary(ours, level)
        row = {"n": level, "window": window(level), "apprentice_p50_ms": p50,
               "apprentice_p90_ms": p90, "apprentice_regret": regret}
        if not OURS_ONLY:
            loop = summary(theirs, level)
            if loop is not None:
                row["optuna_p50_ms"], row["optuna_p90_ms"], row["optuna_regret"] = loop
            else:
                times = optuna_fixed(data, level, OPTUNA_FIXED_ASKS)
                row["optuna_p50_ms"] = statistics.median(times)
                row["optuna_p90_ms"] = max(times)
                row["optuna_fixed_data"] = True
            row["ratio"] = row["optuna_p50_ms"] / p50
        results.append(row)
        theirs_cells = "– | – | – | –"
        if "ratio" in row:
            fixed = " (fixed data)" if row.get("optuna_fixed_data") else ""
            their_regret = f"{row['optuna_regret']:.4f}" if "optuna_regret" in row else "–"
            theirs_cells = (f"{row['optuna_p50_ms']:.1f}{fixed} | {row['optuna_p90_ms']:.1f} "
                            f"| {their_regret} | {row['ratio']:.0f}x")
        print(f"| {level} | {p50:.2f} | {p90:.2f} | {regret:.4f} | {theirs_cells} |", flush=True)
    if len(sys.argv) > 2:
        with open(sys.argv[2], "w") as f:
            json.dump({"results": results, "apprentice_steps": ours, "optuna_steps": theirs}, f, indent=1)


if __name__ == "__main__":
    main()
