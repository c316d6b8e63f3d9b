"""GPy reference fits for the c-GPLVM tests (see cgplvm_fixture.sh).

Data: N = 100 demonstrations, D = 45 weights (3 dof x 15 basis functions), from a
smooth nonlinear map of 2 latent and 4 context variables (context 0 categorical
0/1, like an instructor style; contexts 1-3 uniform), scaled to unit overall
standard deviation, plus Gaussian noise of sd 0.1.

Like for like with Apprentice: GPy gets the *standardized* weights (column mean
0, population sd 1, ddof = 0) and standardized contexts, so its
`log_likelihood()` is log p(Y_std | X) exactly as ours; no Y normalizer, no prior
on X. Kernels (no bias term, Gaussian likelihood noise = white noise):
  product:  RBF(6, ARD) over (x, s)            (= sigma^2 k_x k_s)
  additive: RBF(2, ARD) on x + RBF(4, ARD) on s
  gplvm:    RBF(2, ARD) on x, no covariates (plain GPLVM)
Latent init: GPy's PCA init (standardized PCA, whitened per dimension). The
covariate columns of the GPLVM input are fixed (`m.X[:, 2:].fix()`).
Timing: wall-clock and process CPU seconds of m.optimize() (BLAS limited to one
thread by cgplvm_fixture.sh, as our fit is single-threaded).
RMSE: posterior mean at the fitted inputs, un-standardized, against the noisy
training weights and against the noise-free weights.
"""

import json
import sys
import time

import numpy as np
import GPy

N, Q, C, DOF, BASIS = 100, 2, 4, 3, 15
D = DOF * BASIS
NOISE_SD = 0.1
SEED = 20240611


def make_data():
    rng = np.random.default_rng(SEED)
    z = rng.normal(size=(N, Q))
    s = np.column_stack([
        rng.integers(0, 2, size=N).astype(float),
        rng.uniform(0.45, 0.65, size=N),
        rng.uniform(-0.2, 0.2, size=N),
        rng.uniform(0.0, 1.0, size=N),
    ])
    # Inputs on comparable scales for the hidden layer.
    s_unit = (s - s.mean(0)) / s.std(0)
    inputs = np.column_stack([z, s_unit])
    hidden = 8
    b = rng.normal(scale=0.8, size=(Q + C, hidden))
    c = rng.normal(scale=0.5, size=hidden)
    h = np.tanh(inputs @ b + c)
    # Each hidden unit drives a smooth profile over the basis of each dof.
    t = np.linspace(0.0, 1.0, BASIS)
    a = np.zeros((hidden, D))
    for k in range(hidden):
        for d in range(DOF):
            centre = rng.uniform(0.0, 1.0)
            width = rng.uniform(0.15, 0.4)
            amp = rng.normal()
            a[k, d * BASIS:(d + 1) * BASIS] = amp * np.exp(-0.5 * ((t - centre) / width) ** 2)
    clean = h @ a + 0.5 * (z[:, :1] * s_unit[:, :1]) @ np.ones((1, D)) * np.tile(np.sin(np.pi * t), DOF)
    clean /= clean.std()
    noisy = clean + rng.normal(scale=NOISE_SD, size=clean.shape)
    return z, s, clean, noisy


def standardize(a):
    mean = a.mean(0)
    sd = a.std(0)
    sd[sd <= 0] = 1.0
    return (a - mean) / sd, mean, sd


def fit(variant, y_std, s_std):
    x0, _ = GPy.util.initialization.initialize_latent("PCA", Q, y_std)
    if variant == "gplvm":
        kern = GPy.kern.RBF(Q, ARD=True)
        m = GPy.models.GPLVM(y_std, Q, X=x0, kernel=kern)
    else:
        if variant == "product":
            kern = GPy.kern.RBF(Q + C, ARD=True)
        else:
            kern = GPy.kern.RBF(Q, active_dims=list(range(Q)), ARD=True, name="rbf_x") + GPy.kern.RBF(
                C, active_dims=list(range(Q, Q + C)), ARD=True, name="rbf_s")
        m = GPy.models.GPLVM(y_std, Q + C, X=np.column_stack([x0, s_std]), kernel=kern)
        m.X[:, Q:].fix()
    start, cpu = time.perf_counter(), time.process_time()
    m.optimize(messages=False, max_iters=1000)
    seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
    mean_std, _ = m.predict(m.X.values)
    return m, seconds, cpu, mean_std


def main(out):
    z, s, clean, noisy = make_data()
    y_std, y_mean, y_sd = standardize(noisy)
    s_std, _, _ = standardize(s)
    results = {}
    for variant in ["product", "additive", "gplvm"]:
        np.random.seed(0)
        m, seconds, cpu, mean_std = fit(variant, y_std, s_std)
        recon = mean_std * y_sd + y_mean
        results[variant] = {
            "log_likelihood": float(m.log_likelihood()),
            "rmse_train": float(np.sqrt(np.mean((recon - noisy) ** 2))),
            "rmse_clean": float(np.sqrt(np.mean((recon - clean) ** 2))),
            "fit_seconds": seconds,
            "fit_cpu_seconds": cpu,
            "noise_variance": float(m.likelihood.variance.values[0]),
            "function_evaluations": int(m.optimization_runs[-1].funct_eval),
        }
        print(variant, results[variant], flush=True)
    fixture = {
        "description": "GPy " + GPy.__version__ + " (c-)GPLVM reference on standardized weights; see bench/cgplvm_fixture.py",
        "noise_sd": NOISE_SD,
        "seed": SEED,
        "weights": [[float(v) for v in row] for row in noisy],
        "contexts": [[float(v) for v in row] for row in s],
        "clean_weights": [[round(float(v), 10) for v in row] for row in clean],
        "gpy": results,
    }
    with open(out, "w") as f:
        json.dump(fixture, f)


if __name__ == "__main__":
    main(sys.argv[1])
