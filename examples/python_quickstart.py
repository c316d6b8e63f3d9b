"""Quickstart: optimise a small contextual quadratic with the Python client.

Run ``pip install ./clients/python``, start the server, then
``python examples/python_quickstart.py [BASE_URL]`` (default ``$APPRENTICE_URL`` or :8080).
"""

import random
import sys

from apprentice_client import Client

with Client(sys.argv[1] if len(sys.argv) > 1 else None) as client:
    # Two parameters in [-3, 3]; the best motion depends on the context s in [0, 1].
    task = client.create_task(
        "quadratic",
        encoding={"kind": "raw", "dim": 2},
        context=[("s", 0, 1)],
        bounds=([-3, -3], [3, 3]),
    )
    run = task.create_run({"kind": "creps", "samples_per_update": 10}, seed=1)
    for trial in run.trials(lambda: [random.random()], n=30):
        (s,), (x, y) = trial.context, trial.weights
        trial.tell(-((x - s) ** 2) - (y + 2 * s) ** 2)  # optimum at (s, -2s)
    print("best reward:", run.refresh().best_reward)
    print("policy at s = 0.5:", run.policy([0.5]).weights, "(optimum [0.5, -1.0])")
