"""A contextual sphere, optimised with several optimisers (notebook-style: run cell by cell).

The task has D = 3 raw parameters in [-2, 2] and one context variable s in [-1, 1].
The reward of parameters w in context s is -||w - w*(s)||^2 with the optimum
w*(s) = (s, -s, s/2) moving with the context, so a good policy must adapt to s.
Each optimiser gets its own run (same seed) and the same stream of contexts; the
script plots their learning curves to a PNG::

    pip install "./clients/python[examples]"
    python examples/contextual_sphere.py --url http://127.0.0.1:8080 --out sphere.png

``--with-bo-ucb`` adds Bayesian optimisation, once the server serves it.
"""

# %%
from __future__ import annotations

import argparse
import random

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from apprentice_client import Client, Run

OPTIMIZERS: dict[str, dict[str, object]] = {
    "random": {"kind": "random"},
    "creps": {"kind": "creps", "epsilon": 0.5, "samples_per_update": 25},
    "ccmaes": {"kind": "ccmaes", "sigma": 1.0},
    "cmore": {"kind": "cmore", "samples_per_update": 50},
}
BO: dict[str, dict[str, object]] = {"bo-ucb": {"kind": "bo-ucb"}}


def optimum(s: float) -> list[float]:
    """The best parameters for context s."""
    return [s, -s, 0.5 * s]


def reward(context: list[float], weights: list[float]) -> float:
    """Negative squared distance to the optimum of the context."""
    return -sum((w - o) ** 2 for w, o in zip(weights, optimum(context[0]), strict=True))


# %% [markdown]
# ## Run every optimiser for the same number of trials


# %%
def optimise(run: Run, trials: int, seed: int) -> None:
    """Ask/tell `trials` episodes with contexts drawn uniformly from [-1, 1]."""
    contexts = random.Random(seed)
    for trial in run.trials(lambda: [contexts.uniform(-1, 1)], n=trials):
        trial.tell(reward(trial.context, trial.weights))


def greedy_reward(run: Run) -> float:
    """Mean reward of the run's greedy policy over a grid of test contexts."""
    grid = [-1 + 2 * i / 10 for i in range(11)]
    return sum(reward([s], run.policy([s]).weights) for s in grid) / len(grid)


def moving_average(values: list[float], window: int) -> list[float]:
    """Trailing mean of the last `window` values."""
    out, total = [], 0.0
    for i, value in enumerate(values):
        total += value - (values[i - window] if i >= window else 0.0)
        out.append(total / min(i + 1, window))
    return out


# %% [markdown]
# ## Plot the learning curves


# %%
def main() -> None:
    """Optimise with each optimiser, print a summary and save the plot."""
    parser = argparse.ArgumentParser(description="Contextual sphere with several optimisers.")
    parser.add_argument("--url", help="server base URL (default $APPRENTICE_URL or :8080)")
    parser.add_argument("--trials", type=int, default=300, help="trials per optimiser")
    parser.add_argument("--out", default="contextual_sphere.png", help="PNG to write")
    parser.add_argument("--with-bo-ucb", action="store_true", help="also run bo-ucb")
    args = parser.parse_args()

    optimizers = {**OPTIMIZERS, **(BO if args.with_bo_ucb else {})}
    figure, axes = plt.subplots(figsize=(8, 5))
    with Client(args.url) as client:
        task = client.create_task(
            "contextual-sphere",
            encoding={"kind": "raw", "dim": 3},
            context=[("s", -1.0, 1.0)],
            bounds=([-2.0] * 3, [2.0] * 3),
        )
        print(f"task {task.id}: {args.trials} trials per optimiser")
        for name, optimizer in optimizers.items():
            run = task.create_run(optimizer, seed=7)
            optimise(run, args.trials, seed=11)
            run.refresh()
            curve = run.learning_curve()
            distances = [-r for _, r in curve]
            axes.plot(
                [n for n, _ in curve], moving_average(distances, 25), label=f"{name} (run {run.id})"
            )
            print(
                f"{name:>8}: run {run.id}, generation {run.generation}, best {run.best_reward:.4f},"
                f" greedy policy mean reward {greedy_reward(run):.4f}"
            )
    axes.set_xlabel("trial")
    axes.set_ylabel("-reward = ||w - w*(s)||², moving average of 25 trials")
    axes.set_title("Contextual sphere, D = 3, context s ∈ [-1, 1]")
    axes.set_yscale("log")
    axes.legend()
    axes.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(args.out, dpi=120)
    print(f"learning curves written to {args.out}")


if __name__ == "__main__":
    main()
