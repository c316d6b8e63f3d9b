"""One PoWER update in NumPy, the same update as Apprentice's `power`
(adaptive variance, `exp` reward transform): rank a pool of 100 rollouts by
reward, move the mean by the return-weighted exploration of the best 10, set
the per-coordinate variance from the best 100 (exploration relative to the old
mean), clamp it to [0.1, 10] x the start variance.

Prints {"n": ms per update} as JSON for n = 10, 100, 1000; with an argument,
also writes it to that file. Run through bench/power_update.sh.
"""
import json
import sys
import time

import numpy as np

POOL = 100
BEST = 10


def returns(rewards, scale=1.0):
    return np.exp(scale * (rewards - rewards.max()))


def update(mean, variance, start_variance, thetas, rewards):
    order = np.argsort(-rewards, kind="stable")
    best = order[:BEST]
    r = returns(rewards[best])
    new_mean = mean + r @ (thetas[best] - mean) / r.sum()
    pool = order[:POOL]
    r = returns(rewards[pool])
    v = r @ (thetas[pool] - mean) ** 2 / r.sum()
    new_variance = np.clip(v, 0.1 * start_variance, 10.0 * start_variance)
    return new_mean, new_variance


def check():
    # The hand-computed case of the Rust unit test, with the exp transform
    # replaced by its weights: mean (1, -1), rollouts (2,-1) r=ln 3, (0,1) r=0.
    thetas = np.array([[0.0, 1.0], [2.0, -1.0]])
    rewards = np.log(np.array([1.0, 3.0]))
    order = np.argsort(-rewards)
    r = returns(rewards[order])
    step = r @ (thetas[order] - np.array([1.0, -1.0])) / r.sum()
    assert np.allclose(step, [0.5, 0.5]), step


def per_update_ms(n, updates):
    rng = np.random.default_rng(3)
    thetas = rng.uniform(-1.0, 1.0, size=(POOL, n))
    rewards = -rng.uniform(size=POOL)
    mean, variance, start_variance = np.zeros(n), np.ones(n), np.ones(n)
    started = time.perf_counter()
    for _ in range(updates):
        mean, variance = update(mean, variance, start_variance, thetas, rewards)
    return (time.perf_counter() - started) * 1e3 / updates


if __name__ == "__main__":
    check()
    out = {"version": np.__version__}
    for n, updates in [(10, 20000), (100, 5000), (1000, 500)]:
        out[str(n)] = per_update_ms(n, updates)
    text = json.dumps(out, indent=2)
    print(text)
    if len(sys.argv) > 1:
        with open(sys.argv[1], "w") as f:
            f.write(text)
