"""GPy peer of the shared GPLVM with a back constraint (see shared_gplvm_gpy.sh).

Data: the paired human (18 values) and `tall` robot (14 joints) training frames
that `apprentice-sim shared-gplvm --peer DIR` writes (train_human.csv,
train_tall.csv) with our fit's result (ours.json).

Model, like for like with `shared-gplvm` (Q = 5, back constraint on the human):
both views standardized (column mean 0, population sd 1), X = K_bc(H, H) A + b
through GPy's own mappings (`GPy.mappings.Kernel` with its RBF kernel of
lengthscale sqrt(18) fixed, plus `GPy.mappings.Constant` for b), one
`GPy.kern.RBF(Q, ARD=True)` and one Gaussian likelihood per view (noise bounded
below by 1e-3, our floor), each view's term from GPy's ExactGaussianInference.
GPy's `BCGPLVM` class is single-view (its mapping reads the whole output), so
the two views share its pieces in a small `GPy.core.Model`, as the thesis'
"extension of GPy" did. Start as ours: X at the joint PCA of both standardized
views (centred, divided by the first component's sd), A the ridge (1e-3)
regression of that start on K_bc, b = 0, kernel variances and length-scales 1,
noise 0.1. Optimizer: GPy's L-BFGS-B (scipy), BLAS on one thread.
"""

import json
import sys
import time
from pathlib import Path

import numpy as np
import GPy
from GPy.inference.latent_function_inference import ExactGaussianInference


def standardize(y):
    sd = y.std(0)
    sd[sd < 1e-12] = 1.0
    return (y - y.mean(0)) / sd


class SharedBCGPLVM(GPy.core.Model):
    """Views sharing X = mapping(H): the sum of their exact GP log-likelihoods."""

    def __init__(self, views, q, lengthscale, x0):
        super().__init__(name="shared_bcgplvm")
        self.views = views
        self.h = views[0]
        kernel_map = GPy.mappings.Kernel(
            self.h.shape[1], q, self.h, GPy.kern.RBF(self.h.shape[1], lengthscale=lengthscale)
        )
        kernel_map.kern.fix()
        k_bc = kernel_map.kern.K(self.h)
        kernel_map.A[:] = np.linalg.solve(k_bc + 1e-3 * np.eye(len(k_bc)), x0)
        self.mapping = GPy.mappings.Additive(kernel_map, GPy.mappings.Constant(self.h.shape[1], q, 0.0))
        self.link_parameter(self.mapping)
        self.kerns, self.liks = [], []
        for i in range(len(views)):
            kern = GPy.kern.RBF(q, ARD=True, name=f"rbf{i}")
            lik = GPy.likelihoods.Gaussian(variance=0.1, name=f"noise{i}")
            lik.variance.constrain_bounded(1e-3, 1e3, warning=False)
            self.link_parameters(kern, lik)
            self.kerns.append(kern)
            self.liks.append(lik)
        self.inference = ExactGaussianInference()
        self._ll = 0.0

    def parameters_changed(self):
        x = self.mapping.f(self.h)
        ll, dx = 0.0, np.zeros_like(x)
        for y, kern, lik in zip(self.views, self.kerns, self.liks):
            _, lml, grad = self.inference.inference(kern, x, lik, y)
            ll += lml
            kern.update_gradients_full(grad["dL_dK"], x)
            lik.update_gradients(grad["dL_dthetaL"])
            dx += kern.gradients_X(grad["dL_dK"], x)
        self._ll = ll
        self.mapping.update_gradients(dx, self.h)

    def log_likelihood(self):
        return self._ll


def main():
    directory = Path(sys.argv[1])
    ours = json.loads((directory / "ours.json").read_text())
    h = standardize(np.loadtxt(directory / "train_human.csv", delimiter=","))
    r = standardize(np.loadtxt(directory / "train_tall.csv", delimiter=","))
    q = ours["latent_dim"]
    both = np.hstack([h, r])
    _, _, vt = np.linalg.svd(both - both.mean(0), full_matrices=False)
    x0 = (both - both.mean(0)) @ vt[:q].T
    x0 = x0 / x0[:, 0].std()
    model = SharedBCGPLVM([h, r], q, ours["lengthscale"], x0)
    start = model.log_likelihood()
    wall, cpu = time.perf_counter(), time.process_time()
    model.optimize("lbfgsb", max_iters=ours["iterations_cap"], messages=False)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    gpy = model.log_likelihood()
    print(f"N = {len(h)}, D = {h.shape[1]} + {r.shape[1]}, Q = {q}, back constraint on the human, lengthscale {ours['lengthscale']:.3f}")
    print(f"GPy  {GPy.__version__}: log-likelihood {gpy:.3f} (start {start:.3f}), {wall:.3f} s wall, {cpu:.3f} s CPU, {model.optimization_runs[-1].funct_eval} evaluations")
    print(f"ours: log-likelihood {ours['log_likelihood']:.3f}, {ours['iterations']} iterations, {ours['seconds']:.3f} s")
    print(f"log-likelihood ours - GPy: {ours['log_likelihood'] - gpy:+.3f}; fit time GPy / ours: {wall / ours['seconds']:.1f}x")


if __name__ == "__main__":
    main()
