#!/usr/bin/env python3
"""pycma reference evaluation counts for the C-CMA-ES zero-context test.

Usage (from the repository root):

    python3 bench/pycma_reference.py

On first run it creates its own virtual environment at ``bench/.venv-cma``
(``python3 -m venv bench/.venv-cma``; ``bench/.venv-cma/bin/pip install cma numpy``)
and re-executes itself inside it. It then runs ``cma.CMAEvolutionStrategy`` with
x0 = 3·1, sigma0 = 1, ftarget = 1e-8 and otherwise default options, seeds 1..=21,
on the sphere (n = 2, 8, 15) and on Rosenbrock (n = 2, 8), and writes the median and
quartiles of the number of evaluations until f < 1e-8 (over the runs that
reached it; the per-seed counts and successes are recorded too) to
``crates/apprentice-core/tests/fixtures/pycma_sphere.json`` (with the pycma and numpy versions).
``crates/apprentice-core/src/es/ccmaes.rs`` includes that file in its tests.
"""

import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VENV = os.path.join(ROOT, "bench", ".venv-cma")
VENV_PYTHON = os.path.join(VENV, "bin", "python")
OUT = os.path.join(ROOT, "crates", "apprentice-core", "tests", "fixtures", "pycma_sphere.json")
SEEDS = range(1, 22)
FTARGET = 1e-8


def ensure_venv():
    """Re-exec inside bench/.venv-cma, creating it (with cma and numpy) if needed."""
    if os.path.realpath(sys.prefix) == os.path.realpath(VENV):
        return
    if not os.path.exists(VENV_PYTHON):
        subprocess.check_call([sys.executable, "-m", "venv", VENV])
        subprocess.check_call([VENV_PYTHON, "-m", "pip", "install", "--quiet", "cma", "numpy"])
    os.execv(VENV_PYTHON, [VENV_PYTHON, os.path.abspath(__file__)] + sys.argv[1:])


def sphere(x):
    return float(sum(v * v for v in x))


def rosenbrock(x):
    return float(sum(100.0 * (x[i + 1] - x[i] ** 2) ** 2 + (1.0 - x[i]) ** 2 for i in range(len(x) - 1)))


def evaluations(cma, f, n, seed):
    es = cma.CMAEvolutionStrategy(
        n * [3.0], 1.0, {"ftarget": FTARGET, "seed": seed, "verbose": -9}
    )
    while not es.stop():
        xs = es.ask()
        es.tell(xs, [f(x) for x in xs])
    best = es.result.fbest
    return es.result.evaluations, best < FTARGET, dict(es.stop())


def summarize(counts):
    import numpy as np

    q1, med, q3 = np.percentile(counts, [25, 50, 75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3)}


def main():
    ensure_venv()
    import cma
    import numpy as np

    result = {
        "generator": "bench/pycma_reference.py",
        "pycma_version": cma.__version__,
        "numpy_version": np.__version__,
        "x0": 3.0,
        "sigma0": 1.0,
        "ftarget": FTARGET,
        "seeds": [SEEDS.start, SEEDS.stop - 1],
        "functions": {},
    }
    for name, f, dims in (("sphere", sphere, (2, 8, 15)), ("rosenbrock", rosenbrock, (2, 8))):
        per_n = {}
        for n in dims:
            counts, reached = [], []
            for seed in SEEDS:
                evals, ok, _stop = evaluations(cma, f, n, seed)
                counts.append(evals)
                reached.append(ok)
            # Statistics over the runs that reached ftarget (on Rosenbrock some
            # runs end in the local optimum near x1 = -1).
            entry = summarize([c for c, ok in zip(counts, reached) if ok])
            entry["reached"] = sum(reached)
            entry["runs"] = len(counts)
            entry["evaluations"] = counts
            entry["reached_per_seed"] = reached
            per_n[str(n)] = entry
            print(name, n, entry, file=sys.stderr)
        result["functions"][name] = per_n
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    with open(OUT, "w") as fh:
        json.dump(result, fh, indent=1)
        fh.write("\n")


if __name__ == "__main__":
    main()
