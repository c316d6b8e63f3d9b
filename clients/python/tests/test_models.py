"""Latent models against the real server (docs/API.md): fit, list, decode, search.

Deselect with ``-m "not models"`` to skip the fits.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import create_promp_task, reach_demonstrations, running_server

from apprentice_client import Client, Conflict, Model, NotFound, Task

pytestmark = pytest.mark.models

DEMONSTRATIONS = 12


@pytest.fixture
def demonstrated(promp_task: Task) -> Task:
    """The 2-dof ProMP task (D = 10) with 12 demonstrations along its context."""
    promp_task.add_demonstrations(reach_demonstrations(DEMONSTRATIONS))
    return promp_task.refresh()


@pytest.mark.parametrize(("kind", "kernel"), [("pca", None), ("cgplvm", "additive")])
def test_a_model_is_fitted_listed_and_decoded(
    client: Client,
    demonstrated: Task,
    kind: str,
    kernel: str | None,
    capsys: pytest.CaptureFixture[str],
) -> None:
    model = demonstrated.create_model(kind, 2, kernel=kernel, max_iters=200)
    assert model.status in ("queued", "fitting")
    assert (model.task_id, model.kind, model.latent_dim) == (demonstrated.id, kind, 2)

    assert model.wait(timeout=60, poll_interval=0.1) is model
    assert model.status == "ready" and model.error is None
    assert model.fit_ms is not None and model.iterations >= 0
    if kind != "pca":
        assert model.log_likelihood is not None
    assert model.latent is not None and len(model.latent) == DEMONSTRATIONS
    assert all(len(point) == 2 for point in model.latent)
    err = capsys.readouterr().err
    assert f"model {model.id}" in err and "iterations" in err and "log-likelihood" in err

    assert client.get_model(demonstrated.id, model.id) == model
    assert [m.id for m in demonstrated.list_models()] == [model.id]
    assert demonstrated.refresh().models == 1

    decoded = model.decode([0.0, 0.0], [0.5])
    assert len(decoded.weights) == demonstrated.parameter_dim
    assert decoded.trajectory is not None and len(decoded.trajectory) == 20
    assert all(len(row) == 2 for row in decoded.trajectory)
    # A demonstration's own latent point decodes close to its weights.
    first = demonstrated.list_demonstrations().items[0]
    again = model.decode(model.latent[0], first.context)
    assert sum((a - b) ** 2 for a, b in zip(again.weights, first.weights, strict=True)) < 1.0
    # Encoding the demonstration gives back (about) its latent point, from its
    # weights and from its decoded trajectory alike.
    encoded = model.encode(weights=first.weights, context=first.context)
    assert sum((a - b) ** 2 for a, b in zip(encoded, model.latent[0], strict=True)) < 0.1
    via_trajectory = model.encode(trajectory=again.trajectory, context=first.context)
    assert len(via_trajectory) == 2


def test_demonstrations_model_latent_run_loop(client: Client, demonstrated: Task) -> None:
    model = demonstrated.create_model("pca", 2).wait(timeout=60, poll_interval=0.1, progress=False)
    run = demonstrated.create_run({"kind": "ccmaes", "sigma": 0.3}, space=model, seed=3)
    assert run.space == {"kind": "latent", "model_id": model.id}

    target = [1.25, -0.5]  # end point of the demonstration at context 0.5
    curve = []
    for trial in run.trials(lambda: [0.5], n=40, include_trajectory=True):
        assert trial.latent is not None and len(trial.latent) == 2
        assert len(trial.weights) == demonstrated.parameter_dim
        assert trial.trajectory is not None
        end = trial.trajectory[-1]
        reward = -sum((e - t) ** 2 for e, t in zip(end, target, strict=True))
        trial.tell(reward)
        curve.append(reward)
    run.refresh()
    assert run.trial_counts.completed == 40 and run.best_reward == max(curve)
    policy = run.policy([0.5])
    assert policy.latent is not None and len(policy.latent) == 2
    assert len(policy.weights) == demonstrated.parameter_dim


def test_a_run_on_a_model_that_is_not_ready_conflicts(tmp_path: Path) -> None:
    # The server refuses the run itself (409) while its model is queued or fitting,
    # so no ask can ever meet a model that is not ready. The model is fitted on a
    # server of its own that is killed afterwards: a c-GPLVM of 300 demonstrations
    # with an iteration cap of 30 000 (estimated at ~1800 s, inside the default
    # --max-fit-seconds) is still fitting when the run is asked for (its first
    # iterations alone take far longer than one request).
    with running_server(tmp_path, graceful=False) as url, Client(url, timeout=10.0) as client:
        task = create_promp_task(client)
        task.add_demonstrations(reach_demonstrations(300))
        model = task.create_model("cgplvm", 3, kernel="product", max_iters=30_000)
        with pytest.raises(Conflict, match="not ready"):
            task.create_run("ccmaes", space=model)
        assert model.refresh().status in ("queued", "fitting")
        assert task.list_runs().items == []


def test_unknown_models(client: Client, demonstrated: Task) -> None:
    with pytest.raises(NotFound):
        demonstrated.get_model(999_999)
    with pytest.raises(NotFound):
        client.decode(demonstrated.id, 999_999, [0.0, 0.0], [0.5])


def test_model_objects_are_bound(demonstrated: Task) -> None:
    model = demonstrated.create_model("pca", 1)
    assert isinstance(model, Model) and model.client is demonstrated.client
