"""Data and GPy side of bench/sparse_gplvm.sh (sparse c-GPLVM vs GPy's SparseGPLVM).

`sparse_gplvm.py data OUT HELD N...`: for each N writes {N: {weights, contexts,
held_out_weights, held_out_contexts, held_out_clean}} from the generator of the
GPy fixture (cgplvm_fixture.make_data with N + HELD demonstrations; the last
HELD are held out).
`sparse_gplvm.py gpy DATA OUT M VARIANTS`: fits GPy's SparseGPLVM (VarDTC: the
collapsed Titsias bound) with M inducing inputs, the fixture's kernels, PCA
init, context columns fixed, max_iters = 1000, on each data set, and scores
held-out reconstruction exactly as Apprentice's encoder does: x* minimizes
D/2 ln v + |y* - mu(x*, s*)|^2 / (2 v) (v: predictive variance of a noisy
weight) from the best of the 5 nearest training demonstrations' x, then
RMSE of mu(x*, s*) against the held-out noise-free weights (original units).
"""

import json
import sys
import time

import numpy as np
import scipy.optimize
import GPy

import cgplvm_fixture as fx


def data(out, held, sizes):
    sets = {}
    for n in sizes:
        fx.N = n + held
        _, s, clean, noisy = fx.make_data()
        sets[str(n)] = {
            "weights": noisy[:n].tolist(),
            "contexts": s[:n].tolist(),
            "held_out_weights": noisy[n:].tolist(),
            "held_out_contexts": s[n:].tolist(),
            "held_out_clean": clean[n:].tolist(),
        }
    with open(out, "w") as f:
        json.dump(sets, f)


def kernel(variant):
    q, c = fx.Q, fx.C
    if variant == "product":
        return GPy.kern.RBF(q + c, ARD=True)
    return GPy.kern.RBF(q, active_dims=list(range(q)), ARD=True, name="rbf_x") + GPy.kern.RBF(
        c, active_dims=list(range(q, q + c)), ARD=True, name="rbf_s")


def encode_cost(m, xq, s_row, y_row):
    mu, v = m.predict(np.concatenate([xq, s_row])[None, :])
    v = max(float(v[0, 0]), float(m.likelihood.variance[0]))
    r = y_row - mu[0]
    return 0.5 * len(y_row) * np.log(v) + 0.5 * r @ r / v


def held_out_rmse(m, x_train, y_train, held_y, held_s, held_clean, mean, sd, s_mean, s_sd):
    err = []
    for y, s, clean in zip(held_y, held_s, held_clean):
        ys = (y - mean) / sd
        ss = (s - s_mean) / s_sd
        near = np.argsort(((y_train - ys) ** 2).sum(1), kind="stable")[:5]
        start = min((encode_cost(m, x_train[i], ss, ys), i) for i in near)[1]
        res = scipy.optimize.minimize(lambda xq: encode_cost(m, xq, ss, ys), x_train[start],
                                      method="L-BFGS-B", options={"maxiter": 200})
        mu, _ = m.predict(np.concatenate([res.x, ss])[None, :])
        err.append(mu[0] * sd + mean - clean)
    return float(np.sqrt(np.mean(np.square(err))))


def gpy(path, out, inducing, variants):
    sets = json.load(open(path))
    results = {}
    for variant in variants:
        for n in sorted(sets, key=int):
            d = sets[n]
            noisy, s = np.array(d["weights"]), np.array(d["contexts"])
            y_std, mean, sd = fx.standardize(noisy)
            s_std, s_mean, s_sd = fx.standardize(s)
            np.random.seed(0)
            x0, _ = GPy.util.initialization.initialize_latent("PCA", fx.Q, y_std)
            m = GPy.models.SparseGPLVM(y_std, fx.Q + fx.C, X=np.column_stack([x0, s_std]),
                                       kernel=kernel(variant), num_inducing=inducing)
            m.X[:, fx.Q:].fix()
            start, cpu = time.perf_counter(), time.process_time()
            m.optimize(messages=False, max_iters=1000)
            seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
            rmse = held_out_rmse(m, m.X.values[:, :fx.Q], y_std, np.array(d["held_out_weights"]),
                                 np.array(d["held_out_contexts"]), np.array(d["held_out_clean"]),
                                 mean, sd, s_mean, s_sd)
            results[f"{variant}/{n}"] = {
                "seconds": seconds,
                "cpu_seconds": cpu,
                "log_likelihood": float(np.ravel(m.log_likelihood())[0]),
                "held_out_rmse": rmse,
                "function_evaluations": int(m.optimization_runs[-1].funct_eval),
            }
            print(variant, n, results[f"{variant}/{n}"], file=sys.stderr, flush=True)
    with open(out, "w") as f:
        json.dump(results, f)


if __name__ == "__main__":
    if sys.argv[1] == "data":
        data(sys.argv[2], int(sys.argv[3]), [int(v) for v in sys.argv[4:]])
    else:
        gpy(sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5].split(","))
