"""Authentication, retries and timeouts, against a mock transport."""

from __future__ import annotations

import time
from collections.abc import Callable

import httpx
import pytest

from apprentice_client import Client, ServiceUnavailable, TransportError
from apprentice_client import client as client_module

TRIAL = {
    "id": 1,
    "run_id": 1,
    "number": 1,
    "state": "completed",
    "context": [1.5],
    "weights": [0.0],
    "generation": 0,
    "lease_expires_at": "2025-01-01T00:05:00.000Z",
    "late": False,
    "created_at": "2025-01-01T00:00:00.000Z",
    "reward": 1.0,
    "completed_at": "2025-01-01T00:00:01.000Z",
}
TASK = {
    "id": 1,
    "name": "t",
    "context": [],
    "encoding": {"kind": "raw", "dim": 1},
    "metadata": {},
    "parameter_dim": 1,
    "demonstrations": 0,
    "models": 0,
    "runs": 0,
    "created_at": "2025-01-01T00:00:00Z",
}


class Script:
    """A mock server answering requests from a list of outcomes, recording each request."""

    def __init__(self, *outcomes: httpx.Response | Exception) -> None:
        self.outcomes = list(outcomes)
        self.requests: list[httpx.Request] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        outcome = self.outcomes.pop(0)
        if isinstance(outcome, Exception):
            raise outcome
        return outcome

    def client(self, **options: object) -> Client:
        return Client(
            "http://apprentice.test",
            transport=httpx.MockTransport(self),
            backoff=0.0,
            **options,  # type: ignore[arg-type]
        )


@pytest.fixture
def sleeps(monkeypatch: pytest.MonkeyPatch) -> list[float]:
    """Records the client's retry delays instead of sleeping."""
    delays: list[float] = []
    monkeypatch.setattr(time, "sleep", delays.append)
    return delays


def ok(body: object) -> httpx.Response:
    return httpx.Response(200, json=body)


def refused() -> httpx.ConnectError:
    return httpx.ConnectError("connection refused")


def test_the_bearer_token_is_sent(monkeypatch: pytest.MonkeyPatch) -> None:
    script = Script(ok(TASK), ok(TASK), ok(TASK))
    script.client(token="s3cret").get_task(1)
    assert script.requests[0].headers["authorization"] == "Bearer s3cret"
    monkeypatch.setenv("APPRENTICE_TOKEN", "from-env")
    script.client().get_task(1)
    assert script.requests[1].headers["authorization"] == "Bearer from-env"
    monkeypatch.setenv("APPRENTICE_TOKEN", "")
    script.client().get_task(1)
    assert "authorization" not in script.requests[2].headers


def test_the_base_url_comes_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("APPRENTICE_URL", "http://robot-lab:9000/")
    assert Client().base_url == "http://robot-lab:9000"
    monkeypatch.delenv("APPRENTICE_URL")
    assert Client().base_url == client_module.DEFAULT_URL


def test_gets_are_retried_on_gateway_errors_and_connection_errors(sleeps: list[float]) -> None:
    script = Script(httpx.Response(503), refused(), httpx.Response(504), ok(TASK))
    assert script.client(retries=3).get_task(1).id == 1
    assert len(script.requests) == 4 and len(sleeps) == 3


def test_retry_after_is_honoured_up_to_max_backoff(sleeps: list[float]) -> None:
    script = Script(
        httpx.Response(503, headers={"retry-after": "1.5"}),
        httpx.Response(502, headers={"retry-after": "120"}),
        ok(TASK),
    )
    script.client(max_backoff=4.0).get_task(1)
    assert sleeps == [1.5, 4.0]


def test_retries_give_up_with_the_last_error(sleeps: list[float]) -> None:
    with pytest.raises(ServiceUnavailable):
        Script(*[httpx.Response(503)] * 3).client(retries=2).get_task(1)
    with pytest.raises(TransportError) as caught:
        Script(refused(), refused()).client(retries=1).get_task(1)
    assert isinstance(caught.value.__cause__, httpx.ConnectError)


def test_tell_and_fail_are_retried(sleeps: list[float]) -> None:
    script = Script(httpx.ReadTimeout("slow"), ok(TRIAL), httpx.Response(502), ok(TRIAL))
    client = script.client()
    assert client.tell(1, 1, 1.0).state == "completed"
    client.fail(1, 1, "x")
    assert [r.url.path for r in script.requests] == [
        "/v1/runs/1/trials/1/tell",
        "/v1/runs/1/trials/1/tell",
        "/v1/runs/1/trials/1/fail",
        "/v1/runs/1/trials/1/fail",
    ]
    assert script.requests[0].content == script.requests[1].content


@pytest.mark.parametrize(
    "call",
    [
        lambda client: client.ask(1, [1.5]),
        lambda client: client.create_task("t", encoding={"kind": "raw", "dim": 1}),
        lambda client: client.create_run(1, "random"),
        lambda client: client.create_model(1, "pca", 2),
        lambda client: client.add_demonstrations(1, [{"weights": [0.0]}]),
        lambda client: client.heartbeat(1, 1),
    ],
)
def test_non_idempotent_calls_are_never_retried(
    call: Callable[[Client], object], sleeps: list[float]
) -> None:
    script = Script(httpx.Response(503))
    with pytest.raises(ServiceUnavailable):
        call(script.client())
    script = Script(refused())
    with pytest.raises(TransportError):
        call(script.client())
    assert sleeps == []


def test_readyz_is_false_on_503_without_retrying(sleeps: list[float]) -> None:
    script = Script(httpx.Response(503, text="not ready"))
    assert script.client().readyz() is False
    assert len(script.requests) == 1


def test_timeouts_are_configurable() -> None:
    client = Client("http://apprentice.test", timeout=2.5)
    assert client._http.timeout == httpx.Timeout(2.5)
    fine = httpx.Timeout(connect=1.0, read=60.0, write=5.0, pool=1.0)
    assert Client("http://apprentice.test", timeout=fine)._http.timeout == fine


def test_a_timeout_becomes_a_transport_error(sleeps: list[float]) -> None:
    script = Script(httpx.ReadTimeout("slow"))
    with pytest.raises(TransportError):
        script.client().ask(1, [1.5])
