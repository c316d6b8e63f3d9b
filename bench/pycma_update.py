"""Per-generation time of pycma at n = 20 and n = 105 on the sphere: of the
update (tell) and of the whole generation (ask and tell, not the objective;
pycma's lazy eigendecomposition runs inside ask). Each is the mean over 200
generations of a fresh run, the fastest of 5 runs, as benches/es_update.rs
measures Apprentice.

Prints milliseconds per generation as JSON:
{"20": {"ms": tell ms, "generation_ms": ask + tell ms, ...}, "105": {...}}.
Run through bench/es_update.sh, which makes the venv and compares with Apprentice.
"""
import json
import sys
import time

import cma
import numpy as np

GENERATIONS = 200  # per timed run
ROUNDS = 5  # timed runs; the fastest counts


def per_generation_ms(n, generations):
    es = cma.CMAEvolutionStrategy(n * [3.0], 1.0, {"verbose": -9, "seed": 1})
    spent = asking = 0.0
    for _ in range(generations):
        started = time.perf_counter()
        xs = es.ask()
        asking += time.perf_counter() - started
        fs = [float(np.dot(x, x)) for x in xs]
        started = time.perf_counter()
        es.tell(xs, fs)
        spent += time.perf_counter() - started
    per_generation = lambda seconds: seconds * 1e3 / generations
    return per_generation(spent), per_generation(spent + asking), es.popsize


if __name__ == "__main__":
    out = {}
    for n in [20, 105]:
        runs = [per_generation_ms(n, GENERATIONS) for _ in range(ROUNDS)]
        ms = min(r[0] for r in runs)
        generation_ms = min(r[1] for r in runs)
        popsize = runs[0][2]
        out[str(n)] = {
            "ms": ms,
            "generation_ms": generation_ms,
            "popsize": popsize,
            "version": cma.__version__,
        }
    text = json.dumps(out, indent=2)
    print(text)
    if len(sys.argv) > 1:
        with open(sys.argv[1], "w") as f:
            f.write(text)
