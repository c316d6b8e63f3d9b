"""The registry of the HTTP operations the client implements (one per OpenAPI operation)."""

from __future__ import annotations

import enum


class Operation(enum.Enum):
    """An operation of the Apprentice API: its method, path template and retry policy.

    ``retry`` is true only for operations that are safe to send twice: reads, and
    ``tell``/``fail``, which the server documents as idempotent. ``readyz`` is not
    retried because its 503 is an answer ("not ready"), not a transient failure.
    """

    LIVEZ = ("GET", "/livez", True)
    READYZ = ("GET", "/readyz", False)
    METRICS = ("GET", "/metrics", True)
    OPENAPI = ("GET", "/openapi.json", True)
    CREATE_TASK = ("POST", "/v1/tasks", False)
    LIST_TASKS = ("GET", "/v1/tasks", True)
    GET_TASK = ("GET", "/v1/tasks/{task_id}", True)
    ADD_DEMONSTRATIONS = ("POST", "/v1/tasks/{task_id}/demonstrations", False)
    LIST_DEMONSTRATIONS = ("GET", "/v1/tasks/{task_id}/demonstrations", True)
    CREATE_MODEL = ("POST", "/v1/tasks/{task_id}/models", False)
    LIST_MODELS = ("GET", "/v1/tasks/{task_id}/models", True)
    GET_MODEL = ("GET", "/v1/tasks/{task_id}/models/{model_id}", True)
    DECODE = ("POST", "/v1/tasks/{task_id}/models/{model_id}/decode", False)
    ENCODE = ("POST", "/v1/tasks/{task_id}/models/{model_id}/encode", False)
    MAP = ("POST", "/v1/tasks/{task_id}/models/{model_id}/map", False)
    CREATE_PERCEPTION = ("POST", "/v1/tasks/{task_id}/models/{model_id}/perception", False)
    LIST_PERCEPTION = ("GET", "/v1/tasks/{task_id}/models/{model_id}/perception", True)
    GET_PERCEPTION = (
        "GET",
        "/v1/tasks/{task_id}/models/{model_id}/perception/{perception_id}",
        True,
    )
    PREDICT = (
        "POST",
        "/v1/tasks/{task_id}/models/{model_id}/perception/{perception_id}/predict",
        False,
    )
    CREATE_RUN = ("POST", "/v1/tasks/{task_id}/runs", False)
    LIST_RUNS = ("GET", "/v1/tasks/{task_id}/runs", True)
    GET_RUN = ("GET", "/v1/runs/{run_id}", True)
    POLICY = ("GET", "/v1/runs/{run_id}/policy", True)
    ASK = ("POST", "/v1/runs/{run_id}/ask", False)
    TELL = ("POST", "/v1/runs/{run_id}/trials/{trial_id}/tell", True)
    FAIL = ("POST", "/v1/runs/{run_id}/trials/{trial_id}/fail", True)
    HEARTBEAT = ("POST", "/v1/runs/{run_id}/trials/{trial_id}/heartbeat", False)
    LIST_TRIALS = ("GET", "/v1/runs/{run_id}/trials", True)
    GET_TRIAL = ("GET", "/v1/runs/{run_id}/trials/{trial_id}", True)

    def __init__(self, method: str, path: str, retry: bool) -> None:
        self.method = method
        self.path = path
        self.retry = retry

    def url(self, **ids: int) -> str:
        """Return the path with its ``{..._id}`` placeholders filled in."""
        return self.path.format(**{name: int(value) for name, value in ids.items()})
