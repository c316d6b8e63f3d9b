"""Error responses become exceptions carrying the problem+json members."""

from __future__ import annotations

from collections.abc import Callable

import httpx
import pytest

from apprentice_client import (
    APIError,
    ApprenticeError,
    BadRequest,
    Client,
    Conflict,
    FieldError,
    Forbidden,
    MethodNotAllowed,
    NotFound,
    NotImplementedByServer,
    RateLimited,
    ServerError,
    Task,
    Unauthorized,
    UnsupportedMediaType,
    ValidationError,
)


def test_unknown_records_are_not_found(client: Client, raw_task: Task) -> None:
    run = raw_task.create_run("random")
    calls: list[Callable[[], object]] = [
        lambda: client.get_task(999_999),
        lambda: client.get_run(999_999),
        lambda: client.ask(999_999, [1.5]),
        lambda: client.get_trial(run.id, 999_999),
        lambda: client.tell(run.id, 999_999, 1.0),
        lambda: client.heartbeat(run.id, 999_999),
        lambda: client.get_model(raw_task.id, 999_999),
        lambda: client.decode(raw_task.id, 999_999, [0.0]),
        lambda: client.list_runs(999_999),
        lambda: client.add_demonstrations(999_999, [{"weights": [0, 0, 0]}]),
    ]
    for call in calls:
        with pytest.raises(NotFound) as caught:
            call()
        problem = caught.value
        assert isinstance(problem, APIError) and isinstance(problem, ApprenticeError)
        assert problem.status == 404
        assert problem.type == "/problems/not-found"
        assert problem.title == "Not Found"
        assert problem.detail
        assert problem.errors == []


def test_validation_errors_name_the_field(client: Client, raw_task: Task) -> None:
    run = raw_task.create_run("random", seed=1)
    with pytest.raises(ValidationError) as caught:
        run.ask([2.5])
    error = caught.value
    assert (error.status, error.type) == (422, "/problems/validation")
    assert error.fields == ["context[0]"]
    assert error.errors[0] == FieldError("context[0]", error.errors[0].message)
    assert "context[0]" in error.detail and "context[0]" in str(error)

    with pytest.raises(ValidationError) as caught:
        raw_task.create_run({"kind": "simulated-annealing"})
    assert caught.value.fields == ["optimizer.kind"]
    with pytest.raises(ValidationError) as caught:
        raw_task.create_run({"kind": "random", "sigma": 1})
    assert caught.value.fields == ["optimizer.sigma"]
    with pytest.raises(ValidationError) as caught:
        raw_task.add_demonstrations([])
    assert caught.value.fields == ["demonstrations"]
    with pytest.raises(ValidationError) as caught:
        raw_task.create_model("vae", 2)
    assert caught.value.fields == ["kind"]
    with pytest.raises(ValidationError) as caught:
        client.list_tasks(limit=0)
    assert caught.value.fields == ["limit"]
    with pytest.raises(ValidationError) as caught:
        run.list_trials(state="done")
    assert caught.value.fields == ["state"]
    with pytest.raises(ValidationError) as caught:
        run.policy([3.0])
    assert caught.value.fields == ["context[0]"]
    trial = run.ask([1.5])
    with pytest.raises(ValidationError) as caught:
        trial.tell(float("nan"))
    assert caught.value.fields == ["reward"]
    with pytest.raises(ValidationError) as caught:
        trial.fail("")
    assert caught.value.fields == ["reason"]
    assert trial.refresh().state == "leased"


def test_conflicts(client: Client, raw_task: Task) -> None:
    run = raw_task.create_run("random", seed=1)
    with pytest.raises(Conflict) as caught:
        run.policy([1.5])  # nothing told yet
    assert caught.value.status == 409
    trial = run.ask([1.5])
    trial.tell(1.0)
    with pytest.raises(Conflict):
        trial.tell(2.0)
    with pytest.raises(Conflict):
        client.fail(run.id, trial.id, "too late")
    with pytest.raises(Conflict):
        trial.heartbeat()
    assert trial.refresh().reward == 1.0


def test_raw_requests(client: Client, raw_task: Task) -> None:
    run = raw_task.create_run("random", seed=1)
    trial = run.ask([1.5])
    tell = f"/v1/runs/{run.id}/trials/{trial.id}/tell"
    json_header = {"content-type": "application/json"}
    with pytest.raises(BadRequest) as malformed:
        client.request("POST", tell, content='{"reward": 1', headers=json_header)
    assert malformed.value.status == 400 and malformed.value.detail
    with pytest.raises(ValidationError) as invalid:
        client.request("POST", tell, content='{"reward": NaN}', headers=json_header)
    assert invalid.value.fields == ["reward"]
    with pytest.raises(ValidationError) as invalid:
        client.request("POST", tell, json={"reward": 1, "extra": True})
    assert invalid.value.fields == ["extra"]
    with pytest.raises(UnsupportedMediaType):
        client.request(
            "POST", tell, content='{"reward": 1}', headers={"content-type": "text/plain"}
        )
    with pytest.raises(MethodNotAllowed):
        client.request("DELETE", "/v1/tasks")
    with pytest.raises(NotFound):
        client.request("GET", "/v1/nothing-here")
    response = client.request("POST", tell, json={"reward": 0.5})
    assert response.status_code == 200 and response.json()["state"] == "completed"


def _answering(status: int, body: object, headers: dict[str, str] | None = None) -> Client:
    def handler(request: httpx.Request) -> httpx.Response:
        if isinstance(body, str):
            return httpx.Response(status, text=body, headers=headers)
        return httpx.Response(
            status,
            json=body,
            headers={"content-type": "application/problem+json", **(headers or {})},
        )

    return Client("http://apprentice.test", transport=httpx.MockTransport(handler), retries=0)


def _problem(status: int, **extra: object) -> dict[str, object]:
    return {"type": f"/problems/{status}", "title": "t", "status": status, "detail": "d", **extra}


@pytest.mark.parametrize(
    ("status", "cls"),
    [
        (400, BadRequest),
        (401, Unauthorized),
        (403, Forbidden),
        (404, NotFound),
        (409, Conflict),
        (422, ValidationError),
        (429, RateLimited),
        (500, ServerError),
        (501, NotImplementedByServer),
        (418, APIError),
    ],
)
def test_each_status_has_its_exception(status: int, cls: type[APIError]) -> None:
    with pytest.raises(cls) as caught:
        _answering(status, _problem(status)).get_task(1)
    assert type(caught.value) is cls
    assert (caught.value.status, caught.value.title, caught.value.detail) == (status, "t", "d")


def test_problem_extensions_instance_and_retry_after() -> None:
    body = _problem(429, instance="/v1/tasks/1#7", quota="10/s", errors=[{"field": "f"}])
    with pytest.raises(RateLimited) as caught:
        _answering(429, body, {"retry-after": "2.5"}).get_task(1)
    error = caught.value
    assert (error.retry_after, error.instance) == (2.5, "/v1/tasks/1#7")
    assert error.extensions == {"quota": "10/s"}
    assert error.errors == [FieldError("f", "")]
    assert error.response.status_code == 429


def test_an_error_without_a_problem_body() -> None:
    with pytest.raises(ServerError) as caught:
        _answering(500, "upstream exploded").get_task(1)
    assert (caught.value.detail, caught.value.type) == ("upstream exploded", "about:blank")
