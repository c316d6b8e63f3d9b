"""Model.wait against a mock server: polling, progress on stderr, failure and timeout."""

from __future__ import annotations

import io

import httpx
import pytest

from apprentice_client import Client, Model, ModelFitFailed


def model_json(status: str, iterations: int, **extra: object) -> dict[str, object]:
    return {
        "id": 3,
        "task_id": 1,
        "kind": "gplvm",
        "latent_dim": 2,
        "status": status,
        "iterations": iterations,
        "created_at": "2025-01-01T00:00:00Z",
        **extra,
    }


def serving(*bodies: dict[str, object]) -> tuple[Client, list[httpx.Request]]:
    seen: list[httpx.Request] = []
    remaining = list(bodies)

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return httpx.Response(200, json=remaining.pop(0) if len(remaining) > 1 else remaining[0])

    client = Client("http://apprentice.test", transport=httpx.MockTransport(handler))
    return client, seen


def test_wait_polls_until_ready_and_reports_progress(capsys: pytest.CaptureFixture[str]) -> None:
    client, seen = serving(
        model_json("fitting", 10, log_likelihood=-50.0),
        model_json("fitting", 20, log_likelihood=-20.5),
        model_json("ready", 25, log_likelihood=-12.25, fit_ms=40, latent=[[0.1, 0.2]]),
    )
    model = Model.from_json(model_json("queued", 0), client)
    assert model.wait(timeout=5, poll_interval=0.01) is model
    assert (model.status, model.iterations, model.fit_ms) == ("ready", 25, 40)
    assert model.latent == [[0.1, 0.2]]
    assert {r.url.path for r in seen} == {"/v1/tasks/1/models/3"} and len(seen) == 3
    err = capsys.readouterr().err
    assert "10 iterations, log-likelihood -50" in err
    assert "25 iterations, log-likelihood -12.25" in err
    assert err.count("\n") == 3


def test_wait_is_quiet_without_progress(capsys: pytest.CaptureFixture[str]) -> None:
    client, _ = serving(model_json("ready", 1))
    Model.from_json(model_json("fitting", 0), client).wait(progress=False)
    assert capsys.readouterr().err == ""


def test_wait_rewrites_one_line_on_a_terminal() -> None:
    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    client, _ = serving(model_json("fitting", 1), model_json("ready", 2))
    out = Terminal()
    Model.from_json(model_json("queued", 0), client).wait(poll_interval=0.01, stream=out)
    assert out.getvalue().count("\r") == 2 and out.getvalue().endswith("\n")


def test_wait_raises_when_the_fit_fails() -> None:
    client, _ = serving(model_json("failed", 7, error="kernel matrix is singular"))
    with pytest.raises(ModelFitFailed, match="singular") as caught:
        Model.from_json(model_json("fitting", 0), client).wait(progress=False)
    assert caught.value.model_id == 3


def test_wait_times_out() -> None:
    client, _ = serving(model_json("fitting", 1))
    with pytest.raises(TimeoutError, match="still fitting"):
        Model.from_json(model_json("fitting", 0), client).wait(timeout=0.05, poll_interval=0.01)
