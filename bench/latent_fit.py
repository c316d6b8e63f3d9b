"""Data and GPy side of bench/latent_fit.sh.

`latent_fit.py data OUT N...`: writes {N: {weights, contexts}} from the generator
of the GPy fixture (cgplvm_fixture.make_data with N demonstrations; N = 100 is
the fixture's data set).
`latent_fit.py gpy DATA OUT VARIANTS MAX_SECONDS`: fits GPy's (c-)GPLVM exactly
as cgplvm_fixture.py does (same kernels, PCA init, max_iters = 1000) on each
data set, in increasing N, and skips the larger N of a variant once a fit took
more than MAX_SECONDS / 8 (the next N would take about 8x as long).
"""

import json
import sys
import time

import numpy as np

import cgplvm_fixture as fx


def data(out, sizes):
    sets = {}
    for n in sizes:
        fx.N = n
        _, s, _, noisy = fx.make_data()
        sets[str(n)] = {"weights": noisy.tolist(), "contexts": s.tolist()}
    with open(out, "w") as f:
        json.dump(sets, f)


def gpy(path, out, variants, max_seconds):
    sets = json.load(open(path))
    results = {}
    for variant in variants:
        for n in sorted(sets, key=int):
            noisy = np.array(sets[n]["weights"])
            s = np.array(sets[n]["contexts"])
            y_std, _, _ = fx.standardize(noisy)
            s_std, _, _ = fx.standardize(s)
            np.random.seed(0)
            m, seconds, cpu, _ = fx.fit(variant, y_std, s_std)
            results[f"{variant}/{n}"] = {
                "seconds": seconds,
                "cpu_seconds": cpu,
                "log_likelihood": float(m.log_likelihood()),
                "function_evaluations": int(m.optimization_runs[-1].funct_eval),
            }
            print(variant, n, results[f"{variant}/{n}"], file=sys.stderr, flush=True)
            if seconds > max_seconds / 8:
                break
    with open(out, "w") as f:
        json.dump(results, f)


if __name__ == "__main__":
    if sys.argv[1] == "data":
        data(sys.argv[2], [int(v) for v in sys.argv[3:]])
    else:
        gpy(sys.argv[2], sys.argv[3], sys.argv[4].split(","), float(sys.argv[5]))
