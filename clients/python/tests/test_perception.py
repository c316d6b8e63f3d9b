"""Perception models against the real server (docs/API.md): demonstrations with
images, a perception model of an eigenforce library, a prediction, a PoWER run
started from it, and the 413/422 answers (tests/perception.rs covers the 409).
"""

from __future__ import annotations

import math

import pytest

from apprentice_client import (
    Client,
    NewDemonstration,
    PayloadTooLarge,
    Perception,
    ValidationError,
)

pytestmark = pytest.mark.models

SIDE = 12


def square(row: int, col: int) -> list[list[float]]:
    """A SIDE × SIDE grayscale image with a lit 3 × 3 square at (row, col)."""
    return [
        [1.0 if row <= y < row + 3 and col <= x < col + 3 else 0.0 for x in range(SIDE)]
        for y in range(SIDE)
    ]


def demonstration(i: int) -> NewDemonstration:
    """A bump of amplitude a and a wave of amplitude b; the square's row shows a,
    its column b."""
    a = (i * 7 % 10) / 9 - 0.5
    b = (i // 10 % 10) / 9 - 0.5
    trajectory = [
        [u, a * math.sin(math.pi * u) + b * math.sin(2 * math.pi * u)]
        for u in (t / 29 for t in range(30))
    ]
    row, col = round((a + 0.5) * 9), round((b + 0.5) * 9)
    return NewDemonstration(trajectory=trajectory, image=square(row, col))


def test_perception_predicts_and_starts_a_run(client: Client) -> None:
    task = client.create_task(
        "perceive",
        encoding={"kind": "dmp", "basis": 6},
        trajectory={"dof": 2, "steps": 30, "dt": 0.02},
    )
    task.add_demonstrations([demonstration(i) for i in range(100)])
    assert client.list_demonstrations(task.id, limit=1).items[0].image is None
    stored = client.list_demonstrations(task.id, limit=1, include_images=True).items[0]
    assert stored.image is not None and stored.image["height"] == SIDE
    model = client.create_model(task.id, "eigenforce", 2).wait(timeout=120, progress=False)

    created = client.create_perception(task.id, model.id, features="fixed", head="linear", seed=2)
    assert isinstance(created, Perception) and created.status == "queued"
    ready = client.wait_perception(task.id, model.id, created.id, timeout=120, poll_interval=0.05)
    assert ready.summary is not None
    assert ready.summary["mse"]["test"] < ready.summary["mean_baseline_mse"]["test"]
    assert [p.id for p in client.list_perception(task.id, model.id).items] == [created.id]

    prediction = client.predict(task.id, model.id, created.id, square(4, 5))
    assert len(prediction.latent) == 2 and len(prediction.weights) == 12
    assert prediction.trajectory is not None and len(prediction.trajectory) == 30
    assert 0.0 <= prediction.confidence <= 1.0

    run = client.create_run(
        task.id, {"kind": "power", "mean": prediction.latent, "sigma": 1e-9}, space=model, seed=1
    )
    trial = run.ask()
    assert trial.latent is not None
    assert all(abs(a - b) < 1e-6 for a, b in zip(trial.latent, prediction.latent, strict=True))

    with pytest.raises(ValidationError) as bad:
        client.predict(task.id, model.id, created.id, square(0, 0)[:-1])
    assert [e.field for e in bad.value.errors] == ["image"]
    with pytest.raises(PayloadTooLarge):
        client.predict(task.id, model.id, created.id, [[0.0] * 12] * 129)
    with pytest.raises(ValidationError) as bad:
        client.create_perception(task.id, model.id, head="cnn")
    assert [e.field for e in bad.value.errors] == ["head"]
