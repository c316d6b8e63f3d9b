"""The ask/tell loop helper, the trial context manager and idempotent tells."""

from __future__ import annotations

import random

import pytest

from apprentice_client import Client, Conflict, Task, TrialCounts


def sphere(context: list[float], weights: list[float]) -> float:
    """A contextual sphere: the optimum moves with the context."""
    return -sum((w - 0.5 * context[0]) ** 2 for w in weights)


def test_trials_loop_asks_n_trials_and_learns(client: Client, raw_task: Task) -> None:
    rng = random.Random(0)
    run = raw_task.create_run({"kind": "ccmaes", "mean": [2, 2, 2], "sigma": 1.0}, seed=4)
    told = 0
    for trial in run.trials(lambda: [rng.uniform(1, 2)], n=60, worker="loop"):
        assert trial.state == "leased" and trial.worker == "loop"
        trial.tell(sphere(trial.context, trial.weights))
        told += 1
    assert told == 60
    run.refresh()
    assert run.trial_counts == TrialCounts(0, 60, 0, 0)
    assert run.generation > 0
    curve = run.learning_curve()
    assert [number for number, _ in curve] == list(range(1, 61))
    first, last = sum(r for _, r in curve[:10]), sum(r for _, r in curve[-10:])
    assert last > first, "C-CMA-ES should improve on a sphere"


def test_trials_loop_without_context_and_without_limit(client: Client) -> None:
    task = client.create_task("plain", encoding={"kind": "raw", "dim": 2})
    run = task.create_run("ccmaes", seed=1)  # no bounds, no demonstrations: starts at zero
    for trial in run.trials(None, n=None):
        assert trial.context == []
        trial.tell(-sum(w * w for w in trial.weights))
        if trial.number == 5:
            break
    assert run.refresh().trial_counts.completed == 5


def test_the_context_manager_fails_the_trial_and_reraises(raw_task: Task) -> None:
    run = raw_task.create_run("random", seed=5)
    with pytest.raises(RuntimeError, match="gripper jammed"), run.ask([1.5]) as trial:
        raise RuntimeError("gripper jammed")
    assert trial.state == "failed"
    stored = trial.refresh()
    assert (stored.state, stored.fail_reason) == ("failed", "RuntimeError: gripper jammed")

    with pytest.raises(KeyError), run.ask([1.5]) as trial:
        raise KeyError()
    assert trial.refresh().fail_reason == "KeyError"


def test_the_context_manager_leaves_told_trials_alone(raw_task: Task) -> None:
    run = raw_task.create_run("random", seed=6)
    with run.ask([1.5]) as trial:
        trial.tell(-1.0)
    assert trial.state == "completed"
    with pytest.raises(ValueError), run.ask([1.5]) as second:
        second.tell(-2.0)
        raise ValueError("after the tell")
    assert second.refresh().state == "completed"
    assert run.refresh().trial_counts == TrialCounts(0, 2, 0, 0)


def test_tells_are_idempotent(client: Client, raw_task: Task) -> None:
    run = raw_task.create_run("random", seed=7)
    trial = run.ask([1.5])
    first = client.tell(run.id, trial.id, -2.5, success=False, metadata={"k": 1})
    again = client.tell(run.id, trial.id, -2.5, success=False, metadata={"k": 1})
    assert again == first
    assert trial.tell(-2.5, success=False, metadata={"k": 1}) == first
    with pytest.raises(Conflict):
        trial.tell(-2.5)  # a different body: no success, no metadata
    assert run.refresh().trial_counts.completed == 1
