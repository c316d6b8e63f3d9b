#!/usr/bin/env python3
"""scikit-learn reference values for the exact GP in ``crates/apprentice-core/src/gp``.

Usage (from the repository root): ``bench/gp_sklearn_fixture.sh``, which creates
``bench/.venv-sklearn`` (scikit-learn, numpy) if missing and runs this script.

For a few seeded data sets (1-D, 3-D, 6-D inputs) and kernels of the form
``ConstantKernel * base + WhiteKernel`` (base = RBF with ARD length-scales,
Matern nu=1.5 or nu=2.5 with ARD), it records in ``crates/apprentice-core/tests/fixtures/gp_sklearn.json``:

* the inputs, targets, hyperparameters and test points;
* ``GaussianProcessRegressor(kernel, optimizer=None, normalize_y=True, alpha=0)``:
  the posterior mean and std at the test points (original units; sklearn's std
  includes the WhiteKernel noise, via ``kernel.diag``, and is rescaled by the
  training targets' std) and ``log_marginal_likelihood_value_`` (the LML of the
  standardized targets (y - mean) / std, with numpy's population std);
* the same regressor fitted by sklearn's own L-BFGS-B with ``n_restarts_optimizer``
  restarts (``random_state=0``): its fitted LML and hyperparameters.

Bounds are 1e-5..1e5 for the constant and length-scales and 1e-6..1e5 for the
white noise (the Rust fit's defaults).
"""

import json
import os

import numpy as np
import sklearn
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Matern, WhiteKernel

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "crates", "apprentice-core", "tests", "fixtures", "gp_sklearn.json")
RESTARTS = 5


def target(x):
    """A smooth test function of any input dimension, plus a linear trend."""
    return np.sin(3.0 * x[:, 0]) + 0.5 * np.cos(2.0 * x.sum(axis=1)) + 2.0 * x[:, -1] + 3.0


def base_kernel(kind, lengthscales):
    bounds = (1e-5, 1e5)
    if kind == "se-ard":
        return RBF(length_scale=lengthscales, length_scale_bounds=bounds)
    nu = {"matern32-ard": 1.5, "matern52-ard": 2.5}[kind]
    return Matern(length_scale=lengthscales, nu=nu, length_scale_bounds=bounds)


def case(name, seed, dim, n, n_test, kind, constant, lengthscales, noise):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.0, 1.0, size=(n, dim))
    y = target(x) + 0.05 * rng.standard_normal(n)
    x_test = rng.uniform(-1.2, 1.2, size=(n_test, dim))
    kernel = ConstantKernel(constant, constant_value_bounds=(1e-5, 1e5)) * base_kernel(
        kind, np.array(lengthscales, dtype=float)
    ) + WhiteKernel(noise, noise_level_bounds=(1e-6, 1e5))
    fixed = GaussianProcessRegressor(kernel, optimizer=None, normalize_y=True, alpha=0.0)
    fixed.fit(x, y)
    mean, std = fixed.predict(x_test, return_std=True)
    fitted = GaussianProcessRegressor(
        kernel, normalize_y=True, alpha=0.0, n_restarts_optimizer=RESTARTS, random_state=0
    )
    fitted.fit(x, y)
    k = fitted.kernel_
    return {
        "name": name,
        "kernel": kind,
        "x": x.tolist(),
        "y": y.tolist(),
        "constant": constant,
        "lengthscales": list(lengthscales),
        "noise": noise,
        "x_test": x_test.tolist(),
        "mean": mean.tolist(),
        "std": std.tolist(),
        "lml": float(fixed.log_marginal_likelihood_value_),
        "fitted_lml": float(fitted.log_marginal_likelihood_value_),
        "fitted_constant": float(k.k1.k1.constant_value),
        "fitted_lengthscales": np.atleast_1d(k.k1.k2.length_scale).tolist(),
        "fitted_noise": float(k.k2.noise_level),
    }


def main():
    cases = [
        case("1d-se", 1, 1, 20, 15, "se-ard", 1.5, [0.4], 1e-2),
        case("3d-matern32", 2, 3, 40, 20, "matern32-ard", 0.8, [0.7, 1.3, 2.0], 5e-3),
        case("6d-matern52", 3, 6, 60, 20, "matern52-ard", 2.0, [1.0, 0.8, 1.5, 2.5, 0.6, 1.2], 2e-2),
        case("3d-se", 4, 3, 30, 20, "se-ard", 1.0, [0.5, 0.9, 1.4], 1e-3),
    ]
    out = {
        "sklearn": sklearn.__version__,
        "numpy": np.__version__,
        "restarts": RESTARTS,
        "cases": cases,
    }
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    with open(OUT, "w") as f:
        json.dump(out, f)
        f.write("\n")
    for c in cases:
        print(f"{c['name']}: lml {c['lml']:.6f} fitted {c['fitted_lml']:.6f}")


if __name__ == "__main__":
    main()
