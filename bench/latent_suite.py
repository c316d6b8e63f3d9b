"""Data and GPy side of bench/latent_suite.sh: exact c-GPLVM fits at N = 100 on
generated data sets the tests do not tune to.

Each set has the fixture's shape (N = 100 demonstrations, D = 45 weights as
3 dof x 15 basis functions, Q = 2 latent and 4 context variables: context 0
categorical 0/1, contexts 1-3 uniform) and differs in
  seed  - the generator's random draws (none is the fixture's seed),
  noise - the sd of the Gaussian noise on the unit-sd clean weights,
  map   - the smooth nonlinear map from (z, s) to the weights:
          tanh: the fixture's map (8 tanh units driving Gaussian bumps over
                the basis, plus a z0 * s0 interaction);
          rbf:  6 Gaussian bumps in the joint (z, s) space (width 1.2) driving
                sine profiles over the basis.

`latent_suite.py data OUT`: writes {name: {weights, contexts}} for every set.
`latent_suite.py gpy DATA OUT VARIANTS`: GPy's exact (c-)GPLVM on each set as
cgplvm_fixture.fit does (same kernels, PCA init, max_iters = 1000).
"""

import json
import sys

import numpy as np

import cgplvm_fixture as fx

SEEDS = [1, 2, 3]
NOISES = [0.05, 0.1, 0.2]
MAPS = ["tanh", "rbf"]


def rbf_map(seed, noise):
    rng = np.random.default_rng(seed)
    n, q = fx.N, fx.Q
    z = rng.normal(size=(n, q))
    s = np.column_stack([
        rng.integers(0, 2, size=n).astype(float),
        rng.uniform(0.45, 0.65, size=n),
        rng.uniform(-0.2, 0.2, size=n),
        rng.uniform(0.0, 1.0, size=n),
    ])
    inputs = np.column_stack([z, (s - s.mean(0)) / s.std(0)])
    centres = rng.normal(size=(6, inputs.shape[1]))
    h = np.exp(-0.5 * ((inputs[:, None, :] - centres[None]) ** 2).sum(2) / 1.2 ** 2)
    t = np.linspace(0.0, 1.0, fx.BASIS)
    a = np.zeros((6, fx.D))
    for k in range(6):
        for d in range(fx.DOF):
            a[k, d * fx.BASIS:(d + 1) * fx.BASIS] = rng.normal() * np.sin(
                np.pi * (rng.uniform(0.5, 2.0) * t + rng.uniform()))
    clean = h @ a
    clean /= clean.std()
    return s, clean + rng.normal(scale=noise, size=clean.shape)


def make(name):
    kind, seed, noise = name.split("/")
    seed, noise = int(seed), float(noise)
    if kind == "rbf":
        return rbf_map(seed, noise)
    fx.SEED, fx.NOISE_SD = seed, noise
    _, s, _, noisy = fx.make_data()
    return s, noisy


def names():
    return [f"{m}/{s}/{n}" for m in MAPS for s in SEEDS for n in NOISES]


def data(out):
    sets = {}
    for name in names():
        s, noisy = make(name)
        sets[name] = {"weights": noisy.tolist(), "contexts": s.tolist()}
    with open(out, "w") as f:
        json.dump(sets, f)


def gpy(path, out, variants):
    sets = json.load(open(path))
    results = {}
    for variant in variants:
        for name in sets:
            y_std, _, _ = fx.standardize(np.array(sets[name]["weights"]))
            s_std, _, _ = fx.standardize(np.array(sets[name]["contexts"]))
            np.random.seed(0)
            m, seconds, cpu, _ = fx.fit(variant, y_std, s_std)
            results[f"{variant}/{name}"] = {
                "seconds": seconds,
                "cpu_seconds": cpu,
                "log_likelihood": float(m.log_likelihood()),
                "function_evaluations": int(m.optimization_runs[-1].funct_eval),
            }
            print(variant, name, results[f"{variant}/{name}"], file=sys.stderr, flush=True)
    with open(out, "w") as f:
        json.dump(results, f)


if __name__ == "__main__":
    if sys.argv[1] == "data":
        data(sys.argv[2])
    else:
        gpy(sys.argv[2], sys.argv[3], sys.argv[4].split(","))
