"""NumPy reference for the eigenforce library tests (see eigenforce_fixture.sh).

Data: N = 12 demonstrations of a DMP with 3 dofs and 6 basis functions
(alpha = 25, alpha_z = alpha / 3), weights from a rank-3 linear map plus
Gaussian noise of sd 0.05, so the spectra have a clear knee.

The forcing basis is computed here from its documented definition (docs/MODELS.md),
independently of the Rust code: kernel centres at the phases of evenly spaced
times c_i = exp(-alpha_z i / (n - 1)), widths h_i = ln 2 / (gap_i / 2)^2 with
gap_i the distance to the next centre (the previous one for the last), phase
z_j = exp(-alpha_z j / (T - 1)) at T = 20 samples, features z psi_i / sum psi.
Each dof's forcing term is Phi w_d; a group's matrix concatenates its dofs'
blocks; the reference is numpy.linalg.svd(X, full_matrices=False) of X or of
X minus its column means.
"""

import json
import sys

import numpy as np

N, DOF, BASIS, T = 12, 3, 6, 20
ALPHA = 25.0
ALPHA_Z = ALPHA / 3.0
SEED = 20261216


def forcing_basis():
    i = np.arange(BASIS)
    c = np.exp(-ALPHA_Z * i / (BASIS - 1))
    gap = np.empty(BASIS)
    gap[:-1] = c[1:] - c[:-1]
    gap[-1] = c[-1] - c[-2]
    h = np.log(2.0) / (gap / 2.0) ** 2
    z = np.exp(-ALPHA_Z * np.arange(T) / (T - 1))
    psi = np.exp(-h[None, :] * (z[:, None] - c[None, :]) ** 2)
    return z[:, None] * psi / psi.sum(axis=1, keepdims=True)


def main(path):
    rng = np.random.default_rng(SEED)
    latent = rng.normal(size=(N, 3))
    mix = rng.normal(scale=20.0, size=(3, DOF * BASIS))
    weights = 5.0 + latent @ mix + rng.normal(scale=0.05, size=(N, DOF * BASIS))
    phi = forcing_basis()
    cases = []
    for structure, groups in [
        ("joint", [[0, 1, 2]]),
        ("independent", [[0], [1], [2]]),
        ({"groups": [[0, 2], [1]]}, [[0, 2], [1]]),
    ]:
        for center in (True, False):
            out = []
            for dofs in groups:
                x = np.hstack([weights[:, d * BASIS:(d + 1) * BASIS] @ phi.T for d in dofs])
                if center:
                    x = x - x.mean(axis=0)
                _, s, vt = np.linalg.svd(x, full_matrices=False)
                out.append({
                    "dofs": dofs,
                    "x": x.tolist(),
                    "singular_values": s.tolist(),
                    "vt": vt.tolist(),
                })
            cases.append({"structure": structure, "center": center, "groups": out})
    fixture = {
        "numpy": np.__version__,
        "dof": DOF,
        "n_basis": BASIS,
        "samples": T,
        "alpha": ALPHA,
        "weights": weights.tolist(),
        "forcing_basis": phi.tolist(),
        "cases": cases,
    }
    with open(path, "w") as f:
        json.dump(fixture, f)


if __name__ == "__main__":
    main(sys.argv[1])
