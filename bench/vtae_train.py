"""The VTAE benchmark's data and its PyTorch peer (bench/vtae_train.sh).

`data OUT N T SEED`: N reaching trajectories of T steps in 3-D at 60 Hz (the
paper's 249 × 76), minimum-jerk moves from a start near the origin to goals on
a line (g_x = 0.35, g_y in [-0.4, -0.15], g_z = 0.1), each with a random
via-point bump, written as JSON {"dt", "trajectories": [N][T][3]}.

`torch DATA OUT EPOCHS SEED DTYPE`: trains the same network as Apprentice's
`vtae` kind (crates/apprentice-core/src/latent/vtae.rs; F = 3T features,
dof-major) with the same settings (β = 0.1, batch 16, Adam lr 1e-3, betas
0.5/0.999, a shuffled permutation per epoch, the last batch smaller) on 2 CPU
threads, and writes {"trace": [[seconds, epoch loss], ...]}.
"""
import json
import sys
import time

import numpy as np


def make_data(out, n, steps, seed):
    rng = np.random.default_rng(seed)
    dt = 1.0 / 60.0
    s = np.linspace(0.0, 1.0, steps)
    blend = 10 * s**3 - 15 * s**4 + 6 * s**5
    bump = np.sin(np.pi * s) ** 2
    trajectories = []
    for _ in range(n):
        start = np.array([0.0, 0.0, 0.3]) + rng.normal(0.0, 0.02, 3)
        goal = np.array([0.35, rng.uniform(-0.4, -0.15), 0.1])
        via = rng.normal(0.0, 0.05, 3)
        x = start + np.outer(blend, goal - start) + np.outer(bump, via)
        trajectories.append(x.tolist())
    json.dump({"dt": dt, "trajectories": trajectories}, open(out, "w"))


def train_torch(data_path, out, epochs, seed, dtype):
    import torch

    torch.set_num_threads(2)
    torch.manual_seed(seed)
    dtype = {"float32": torch.float32, "float64": torch.float64}[dtype]
    data = json.load(open(data_path))
    dt = data["dt"]
    x = np.array(data["trajectories"])  # N, T, D
    n, t, d = x.shape
    f = t * d
    x = torch.tensor(x.transpose(0, 2, 1).reshape(n, f), dtype=dtype)  # dof-major

    class Scale(torch.nn.Module):
        def __init__(self, value):
            super().__init__()
            self.s = torch.nn.Parameter(torch.tensor([value], dtype=dtype))

        def forward(self, h):
            return h * self.s

    def lin(a, b):
        return torch.nn.Linear(a, b, dtype=dtype)

    def block(a, b):
        return [lin(a, b), Scale(0.1), torch.nn.LeakyReLU()]

    q = 2
    encoder = torch.nn.Sequential(*block(f, f // 2), *block(f // 2, f // 4), *block(f // 4, f // 8))
    mu_head, lv_head = lin(f // 8, q), lin(f // 8, q)
    eps_path = torch.nn.Sequential(*block(q, f // 8), *block(f // 8, f // 4), lin(f // 4, f))
    start_path = torch.nn.Sequential(*block(q, d), *block(d, d), lin(d, d))
    # L: Cholesky factor of the leading T×T block of (AᵀA)⁻¹, A of 2T steps.
    m = 2 * t
    a = np.zeros((m + 2, m))
    for i in range(m):
        a[i, i], a[i + 1, i], a[i + 2, i] = 1.0, -2.0, 1.0
    a /= dt**2
    cov = np.linalg.inv(a.T @ a)
    l = torch.tensor(np.linalg.cholesky(cov[:t, :t]), dtype=dtype)
    params = [p for mod in (encoder, mu_head, lv_head, eps_path, start_path) for p in mod.parameters()]
    opt = torch.optim.Adam(params, lr=1e-3, betas=(0.5, 0.999))
    beta, batch = 0.1, 16

    def decode(z):
        eps = eps_path(z) / dt  # (B, F), dof-major blocks of T
        start = start_path(z)  # (B, D)
        offsets = torch.einsum("ts,bds->bdt", l, eps.view(-1, d, t))
        return (offsets + start[:, :, None]).reshape(-1, f)

    trace = []
    started = time.perf_counter()
    for _ in range(epochs):
        order = torch.randperm(n)
        total = 0.0
        for i in range(0, n, batch):
            xb = x[order[i : i + batch]]
            h = encoder(xb)
            mu, lv = mu_head(h), lv_head(h)
            z = mu + torch.exp(0.5 * lv) * torch.randn_like(mu)
            recon = ((decode(z) - xb) ** 2).sum()
            kl = 0.5 * (mu**2 + lv.exp() - 1.0 - lv).sum()
            loss = recon + beta * kl
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item()
        trace.append([time.perf_counter() - started, total])
    json.dump({"trace": trace, "torch": torch.__version__}, open(out, "w"))


if __name__ == "__main__":
    if sys.argv[1] == "data":
        make_data(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]))
    elif sys.argv[1] == "torch":
        train_torch(sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5]), sys.argv[6])
    else:
        raise SystemExit(f"unknown command {sys.argv[1]}")
