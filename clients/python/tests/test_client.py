"""Every endpoint against the real server (latent-model fitting is in test_models.py)."""

from __future__ import annotations

import json
import time
from datetime import datetime

from conftest import REPO_ROOT, min_jerk, reach_demonstrations

from apprentice_client import (
    Bounds,
    Client,
    ContextDim,
    DemonstrationLike,
    NewDemonstration,
    Task,
    TrajectoryShape,
    TrialCounts,
)


def test_health_metrics_and_openapi(client: Client) -> None:
    assert client.livez() is True
    assert client.readyz() is True
    client.list_tasks()
    assert 'route="/v1/tasks"' in client.metrics()
    served = client.openapi()
    assert served == json.loads((REPO_ROOT / "openapi" / "openapi.json").read_text())


def test_tasks_are_created_read_and_paginated(client: Client) -> None:
    task = client.create_task(
        "reach",
        encoding={"kind": "promp", "basis": 5},
        context=[ContextDim("goal_y", 0.0, 1.0)],
        trajectory=TrajectoryShape(dof=2, steps=20, dt=0.05),
        metadata={"robot": "ur5"},
    )
    assert task.parameter_dim == 10
    assert task.context == [ContextDim("goal_y", 0.0, 1.0)]
    assert task.trajectory == TrajectoryShape(2, 20, 0.05)
    assert task.metadata == {"robot": "ur5"}
    assert (task.demonstrations, task.models, task.runs) == (0, 0, 0)
    assert isinstance(task.created_at, datetime) and task.created_at.tzinfo is not None
    assert client.get_task(task.id) == task

    raw = client.create_task(
        "sphere",
        encoding={"kind": "raw", "dim": 2},
        bounds=Bounds([-1.0, -1.0], [1.0, 1.0]),
    )
    assert raw.trajectory is None
    assert raw.bounds == Bounds([-1.0, -1.0], [1.0, 1.0])
    assert raw.encoding == {"kind": "raw", "dim": 2}

    first = client.list_tasks(limit=1, after=task.id - 1)
    assert [t.id for t in first] == [task.id]
    assert first.next_after == task.id
    second = first.next_page()
    assert second is not None and second.items[0].id == raw.id
    every = [t.id for t in client.list_tasks(limit=1).iter_all()]
    assert every == sorted(every) and {task.id, raw.id} <= set(every)


def test_demonstrations_are_uploaded_and_listed(client: Client, promp_task: Task) -> None:
    demos: list[DemonstrationLike] = [
        NewDemonstration(
            context=[0.5], trajectory=min_jerk([0, 1], [1, -1], 20), reward=-0.1, label="a"
        ),
        {"context": [0.2], "weights": [0.0, 0.1, 0.2, 0.3, 0.4, 1.0, 0.9, 0.8, 0.7, 0.6]},
    ]
    ids = promp_task.add_demonstrations(demos)
    assert len(ids) == 2 and ids == sorted(ids)
    page = promp_task.list_demonstrations()
    assert [d.id for d in page] == ids and page.next_after is None
    first, second = page.items
    assert len(first.weights) == 10 and first.weights[0] < 0.2 < 0.8 < first.weights[4]
    assert (first.label, first.reward, first.context) == ("a", -0.1, [0.5])
    assert first.trajectory is not None and len(first.trajectory) == 20
    assert second.weights[5] == 1.0 and second.label is None
    assert [d.id for d in client.list_demonstrations(promp_task.id, limit=1).iter_all()] == ids
    assert promp_task.refresh().demonstrations == 2


def test_models_are_listed_and_read(client: Client, promp_task: Task) -> None:
    # Fitting itself is covered by test_models.py; listing works on every server.
    assert len(promp_task.list_models()) == 0
    assert client.list_models(promp_task.id, limit=5).next_after is None


def test_runs_are_created_listed_and_summarized(client: Client, raw_task: Task) -> None:
    run = raw_task.create_run("random", seed=7, lease_seconds=60)
    assert (run.task_id, run.seed, run.lease_seconds) == (raw_task.id, 7, 60)
    assert run.optimizer["kind"] == "random"
    assert run.space == {"kind": "weights"}
    assert (run.state, run.generation) == ("active", 0)
    assert run.trial_counts == TrialCounts(0, 0, 0, 0)
    assert run.best_reward is None and run.success_rate is None

    es = client.create_run(
        raw_task.id,
        {"kind": "ccmaes", "mean": [0, 0, 0], "sigma": 1.0},
        space="weights",
        seed=1,
        init="bounds",
    )
    assert es.optimizer["kind"] == "ccmaes" and es.optimizer["tolx"] == 1e-11
    assert [r.id for r in raw_task.list_runs()] == [run.id, es.id]
    assert [r.id for r in raw_task.list_runs(limit=1).iter_all()] == [run.id, es.id]
    assert client.get_run(run.id) == run
    assert raw_task.refresh().runs == 2


def test_ask_tell_fail_heartbeat_and_trials(client: Client, raw_task: Task) -> None:
    run = raw_task.create_run("random", seed=7)
    trial = run.ask([1.5], worker="w1")
    assert (trial.state, trial.number, trial.worker, trial.run_id) == ("leased", 1, "w1", run.id)
    assert trial.context == [1.5] and len(trial.weights) == 3
    assert all(-5 <= w <= 5 for w in trial.weights)

    told = client.tell(run.id, trial.id, -2.5, success=True, metadata={"steps": 30})
    assert (told.state, told.reward, told.success, told.late) == ("completed", -2.5, True, False)
    assert told.metadata == {"steps": 30} and told.completed_at is not None

    second = run.ask(1.0)  # a bare number is a 1-D context
    before = second.lease_expires_at
    assert second.heartbeat() >= before
    assert second.lease_expires_at >= before
    second.fail("arm fault")
    assert (second.state, second.fail_reason) == ("failed", "arm fault")
    assert client.fail(run.id, second.id, "arm fault").state == "failed"  # idempotent

    run.refresh()
    assert run.trial_counts == TrialCounts(leased=0, completed=1, failed=1, expired=0)
    assert (run.best_reward, run.best_trial_id, run.success_rate) == (-2.5, trial.id, 1.0)

    assert [t.id for t in run.list_trials()] == [trial.id, second.id]
    assert [t.id for t in run.list_trials(state="failed")] == [second.id]
    assert [t.id for t in client.list_trials(run.id, limit=1).iter_all()] == [trial.id, second.id]
    assert client.get_trial(run.id, trial.id) == told
    assert run.learning_curve() == [(1, -2.5)]


def test_trajectories_are_returned_on_request(client: Client, promp_task: Task) -> None:
    promp_task.add_demonstrations(reach_demonstrations(4))
    run = promp_task.create_run("random", seed=3)
    trial = run.ask([0.5], include_trajectory=True)
    assert trial.trajectory is not None and len(trial.trajectory) == 20
    assert all(len(row) == 2 for row in trial.trajectory)
    assert run.ask([0.5]).trajectory is None
    fetched = run.get_trial(trial.id, include_trajectory=True)
    assert fetched.trajectory == trial.trajectory
    assert trial.refresh().trajectory is None


def test_policy_is_the_best_trial_near_the_context(client: Client, raw_task: Task) -> None:
    run = raw_task.create_run("random", seed=1)
    trials = []
    for context, reward in [(1.0, -3.0), (1.0, -1.0), (2.0, -0.5)]:
        trial = run.ask([context])
        trial.tell(reward)
        trials.append(trial)
    near_one = run.policy([1.1])
    assert (near_one.trial_id, near_one.observed_reward) == (trials[1].id, -1.0)
    assert near_one.weights == trials[1].weights and near_one.context == [1.1]
    assert client.policy(run.id, 1.9).trial_id == trials[2].id


def test_a_tell_after_the_lease_lapsed_is_accepted_and_flagged_late(raw_task: Task) -> None:
    run = raw_task.create_run("random", seed=2, lease_seconds=1)
    trial = run.ask([1.2])
    deadline = time.monotonic() + 10
    while trial.refresh().state == "leased" and time.monotonic() < deadline:
        time.sleep(0.1)
    assert trial.state == "expired"
    trial.tell(-1.0)
    assert (trial.state, trial.late) == ("completed", True)
    assert run.refresh().late_tells == 1
