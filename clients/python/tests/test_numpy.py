"""numpy arrays and scalars are accepted wherever the API takes numbers."""

from __future__ import annotations

import subprocess
import sys

import pytest
from conftest import min_jerk

from apprentice_client import Client, NewDemonstration

np = pytest.importorskip("numpy")


def test_numpy_inputs(client: Client) -> None:
    task = client.create_task(
        "np-reach",
        encoding={"kind": "promp", "basis": 4},
        context=[("x", np.float64(0.0), np.float32(1.0))],
        trajectory={"dof": 2, "steps": np.int64(10), "dt": 0.1},
    )
    trajectory = np.array(min_jerk([0.0, 1.0], [1.0, 0.0], 10))
    ids = task.add_demonstrations(
        [
            NewDemonstration(
                context=np.array([0.25]), trajectory=trajectory, reward=np.float64(-1)
            ),
            {"context": np.array([0.75]), "weights": np.linspace(0, 1, 8)},
        ]
    )
    assert len(ids) == 2
    weights = task.list_demonstrations().items[1].weights
    assert weights == pytest.approx(np.linspace(0, 1, 8).tolist())

    run = task.create_run({"kind": "ccmaes", "mean": np.zeros(8), "sigma": np.float64(0.5)}, seed=2)
    assert run.optimizer["mean"] == [0.0] * 8
    trial = run.ask(np.array([0.5]))
    assert trial.context == [0.5]
    trial.tell(np.float64(-np.sum(np.square(trial.weights))))
    assert trial.state == "completed"
    assert run.ask(np.float64(0.3)).context == [0.3]
    assert len(run.policy(np.array([0.5])).weights) == 8

    raw = client.create_task(
        "np-sphere",
        encoding={"kind": "raw", "dim": 2},
        bounds=(np.full(2, -1.0), np.full(2, 1.0)),
    )
    assert raw.bounds is not None and raw.bounds.upper == [1.0, 1.0]


def test_numpy_is_not_imported_by_the_client() -> None:
    code = "import sys, apprentice_client; assert 'numpy' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
