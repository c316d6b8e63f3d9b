"""Shared GPLVMs against the real server: paired uploads, a back-constrained
shared model, the map from human poses to robot weights and a transfer."""

from __future__ import annotations

import math

import pytest

from apprentice_client import Client, Conflict, MappedPoses, NewDemonstration, ValidationError

pytestmark = pytest.mark.models

N = 20


def human(i: int) -> list[float]:
    """The human's 4 values at motion phase ``i``."""
    t = 2 * math.pi * i / N
    return [math.cos(t), math.sin(t), 0.5 * math.sin(3 * t), math.cos(2 * t)]


def robot(which: int, i: int) -> list[float]:
    """Robot ``which``'s 3 joint values at motion phase ``i``."""
    t = 2 * math.pi * i / N
    scale = 0.9 if which == 0 else 1.3
    return [scale * math.cos(t), math.sin(t) + 0.1 * which, 0.4 * math.sin(3 * t)]


def test_a_shared_model_maps_human_poses_and_transfers(client: Client) -> None:
    source = client.create_task("human", encoding={"kind": "raw", "dim": 4})
    ids = source.add_demonstrations([NewDemonstration(weights=human(i)) for i in range(N)])
    robots = []
    for which in range(2):
        task = client.create_task(f"robot {which}", encoding={"kind": "raw", "dim": 3})
        task.add_demonstrations(
            [
                NewDemonstration(weights=robot(which, i), source_demonstration=ids[i])
                for i in range(N)
            ]
        )
        robots.append(task)
    assert robots[0].list_demonstrations().items[0].source_demonstration == ids[0]

    model = (
        robots[0]
        .create_model(
            "shared-gplvm",
            2,
            source_task=source.id,
            back_constraint={"view": "source", "lengthscale": 2.0},
            max_iters=150,
        )
        .wait(timeout=120, poll_interval=0.1)
    )
    assert model.status == "ready"
    mapped = model.map([human(2), human(9)])
    assert isinstance(mapped, MappedPoses)
    for row, i in zip(mapped.weights, (2, 9), strict=True):
        assert max(abs(a - b) for a, b in zip(row, robot(0, i), strict=True)) < 0.1
    assert all(v >= 0 for row in mapped.variance for v in row)

    transferred = (
        robots[1]
        .create_model("shared-gplvm", 2, transfer_from=model.id)
        .wait(timeout=120, poll_interval=0.1)
    )
    assert transferred.latent == model.latent
    assert transferred.iterations < model.iterations
    row = transferred.map([human(5)]).weights[0]
    assert max(abs(a - b) for a, b in zip(row, robot(1, 5), strict=True)) < 0.1

    with pytest.raises(ValidationError) as refused:
        model.map([[1.0, 2.0]])
    assert [e.field for e in refused.value.errors] == ["poses[0]"]
    with pytest.raises(Conflict):
        model.decode([0.0, 0.0])
