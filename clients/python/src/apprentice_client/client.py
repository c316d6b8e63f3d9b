"""The HTTP client: one method per operation of the Apprentice API v1."""

from __future__ import annotations

import json as _json
import os
import random
import time
from collections.abc import Callable, Mapping, Sequence
from datetime import datetime
from types import TracebackType
from typing import Any, TypeAlias, TypeVar

import httpx

from ._convert import MatrixLike, VectorLike, drop_none, matrix, number, plain, timestamp, vector
from ._operations import Operation
from ._version import __version__
from .errors import (
    ModelFitFailed,
    ServiceUnavailable,
    TransportError,
    error_for,
    retry_after_seconds,
)
from .resources import (
    Bounds,
    ContextDim,
    Decoded,
    Demonstration,
    MappedPoses,
    ImageLike,
    Model,
    NewDemonstration,
    Page,
    Perception,
    Policy,
    Prediction,
    Run,
    Task,
    TrajectoryShape,
    Trial,
)
from .resources import image as image_json

T = TypeVar("T")

DEFAULT_URL = "http://127.0.0.1:8080"
"""Base URL used when neither ``base_url`` nor ``APPRENTICE_URL`` is given."""

RETRY_STATUSES = frozenset({502, 503, 504})
"""Statuses after which an idempotent request is sent again."""

ContextDimLike: TypeAlias = "ContextDim | Mapping[str, Any] | tuple[str, float, float]"
"""A context dimension: :class:`ContextDim`, its JSON object, or ``(name, lower, upper)``."""

BoundsLike: TypeAlias = "Bounds | Mapping[str, Any] | tuple[VectorLike, VectorLike]"
"""Parameter bounds: :class:`Bounds`, its JSON object, or ``(lower, upper)``."""

DemonstrationLike: TypeAlias = "NewDemonstration | Mapping[str, Any]"
"""A demonstration: :class:`NewDemonstration` or its JSON object (array-likes allowed)."""

OptimizerLike: TypeAlias = "str | Mapping[str, Any]"
"""An optimiser: its kind (``"ccmaes"``) or ``{"kind": ..., <settings>}``."""

SpaceLike: TypeAlias = "str | Mapping[str, Any] | Model"
"""A search space: ``"weights"``, its JSON object, or a :class:`Model` (its latent space)."""


class Client:
    """A client of one Apprentice server.

    Args:
        base_url: e.g. ``http://127.0.0.1:8080``; default ``$APPRENTICE_URL``, else
            :data:`DEFAULT_URL`.
        token: bearer token sent as ``Authorization: Bearer ...``; default
            ``$APPRENTICE_TOKEN`` (none when unset or empty).
        timeout: seconds (or an :class:`httpx.Timeout`) for each HTTP request.
        retries: how often an idempotent request (GETs, tell, fail) is sent again
            after a connection error, a timeout or a 502/503/504. Other requests
            (ask, creates, ...) are never repeated.
        backoff: first retry delay in seconds; it doubles per retry (with jitter).
        max_backoff: longest delay between retries, also the cap of ``Retry-After``.
        transport: an :mod:`httpx` transport (e.g. ``httpx.MockTransport`` in tests).

    Use it as a context manager, or call :meth:`close`, to release its connections.
    """

    def __init__(
        self,
        base_url: str | None = None,
        *,
        token: str | None = None,
        timeout: float | httpx.Timeout = 30.0,
        retries: int = 3,
        backoff: float = 0.25,
        max_backoff: float = 8.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        self.base_url = (base_url or os.environ.get("APPRENTICE_URL") or DEFAULT_URL).rstrip("/")
        token = token if token is not None else os.environ.get("APPRENTICE_TOKEN")
        headers = {"user-agent": f"apprentice-client/{__version__}", "accept": "application/json"}
        if token:
            headers["authorization"] = f"Bearer {token}"
        self.retries = retries
        self.backoff = backoff
        self.max_backoff = max_backoff
        self._http = httpx.Client(
            base_url=self.base_url, headers=headers, timeout=timeout, transport=transport
        )

    def __repr__(self) -> str:
        return f"Client({self.base_url!r})"

    def __enter__(self) -> Client:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Close the connection pool."""
        self._http.close()

    # ------------------------------------------------------------------ transport

    def request(
        self,
        method: str,
        path: str,
        *,
        params: Mapping[str, Any] | None = None,
        json: Any = None,
        content: bytes | str | None = None,
        headers: Mapping[str, str] | None = None,
        retry: bool = False,
    ) -> httpx.Response:
        """Send one request to ``path`` (relative to the base URL) and return the response.

        The escape hatch for anything the typed methods do not cover. ``json`` is
        sent as a JSON body (array-likes converted; it replaces ``content``),
        ``content`` as a raw body.
        With ``retry``, connection errors, timeouts and 502/503/504 are retried
        with backoff; only pass it for idempotent requests.

        Raises:
            APIError: (a subclass per status) for any 4xx/5xx answer.
            TransportError: the server could not be reached.
        """
        if json is not None:
            # NaN and infinities go out as bare tokens: the server names the field in a 422.
            content = _json.dumps(plain(json), allow_nan=True, separators=(",", ":"))
            headers = {"content-type": "application/json", **(headers or {})}
        attempt = 0
        while True:
            try:
                response = self._http.request(
                    method, path, params=params, content=content, headers=headers
                )
            except httpx.TransportError as error:
                if retry and attempt < self.retries:
                    self._pause(attempt, None)
                    attempt += 1
                    continue
                raise TransportError(f"{method} {self.base_url}{path}: {error!r}") from error
            if retry and response.status_code in RETRY_STATUSES and attempt < self.retries:
                self._pause(attempt, retry_after_seconds(response))
                attempt += 1
                continue
            if response.is_error:
                raise error_for(response)
            return response

    def _pause(self, attempt: int, retry_after: float | None) -> None:
        """Sleep before retry ``attempt + 1``: the server's ``Retry-After``, else backoff."""
        if retry_after is None:
            retry_after = self.backoff * 2**attempt * random.uniform(0.5, 1.0)
        time.sleep(min(retry_after, self.max_backoff))

    def _call(
        self,
        operation: Operation,
        ids: Mapping[str, int] | None = None,
        *,
        params: Mapping[str, Any] | None = None,
        json: Any = None,
    ) -> httpx.Response:
        """Send one registered operation with its retry policy."""
        return self.request(
            operation.method,
            operation.url(**(ids or {})),
            params=None if params is None else drop_none(params),
            json=json,
            retry=operation.retry,
        )

    def _page(
        self,
        response: httpx.Response,
        parse: Callable[[Mapping[str, Any]], T],
        fetch_next: Callable[[int], Page[T]],
    ) -> Page[T]:
        """Parse a ``{"items", "next_after"}`` body."""
        data = response.json()
        return Page([parse(item) for item in data["items"]], data.get("next_after"), fetch_next)

    # ------------------------------------------------------------------ health

    def livez(self) -> bool:
        """True when the process is up (``GET /livez``); raises when it cannot be reached."""
        return self._call(Operation.LIVEZ).is_success

    def readyz(self) -> bool:
        """True when the database is reachable and migrated, False on 503 (``GET /readyz``)."""
        try:
            return self._call(Operation.READYZ).is_success
        except ServiceUnavailable:
            return False

    def metrics(self) -> str:
        """The server's Prometheus metrics, as text."""
        return self._call(Operation.METRICS).text

    def openapi(self) -> dict[str, Any]:
        """The server's OpenAPI document."""
        document: dict[str, Any] = self._call(Operation.OPENAPI).json()
        return document

    # ------------------------------------------------------------------ tasks

    def create_task(
        self,
        name: str,
        *,
        encoding: Mapping[str, Any],
        context: Sequence[ContextDimLike] = (),
        trajectory: TrajectoryShape | Mapping[str, Any] | None = None,
        bounds: BoundsLike | None = None,
        metadata: Mapping[str, Any] | None = None,
    ) -> Task:
        """Create a task.

        Args:
            name: human name of the skill.
            encoding: ``{"kind": "promp", "basis": 15}``, ``{"kind": "dmp", ...}`` or
                ``{"kind": "raw", "dim": n}``.
            context: the context dimensions, e.g. ``[("bowl_x", 0.45, 0.65)]``.
            trajectory: ``TrajectoryShape(dof, steps, dt)``; required for promp and dmp.
            bounds: bounds on the parameters, e.g. ``([-5, -5], [5, 5])``.
            metadata: free-form JSON object.
        """
        body = drop_none(
            {
                "name": name,
                "context": [_context_dim(item) for item in context],
                "trajectory": _shape(trajectory),
                "encoding": encoding,
                "bounds": _bounds(bounds),
                "metadata": metadata,
            }
        )
        return Task.from_json(self._call(Operation.CREATE_TASK, json=body).json(), self)

    def list_tasks(self, *, limit: int | None = None, after: int | None = None) -> Page[Task]:
        """One page of tasks (``limit`` 1..1000, default 100); ``.iter_all()`` for every task."""
        response = self._call(Operation.LIST_TASKS, params={"limit": limit, "after": after})
        return self._page(
            response,
            lambda item: Task.from_json(item, self),
            lambda cursor: self.list_tasks(limit=limit, after=cursor),
        )

    def get_task(self, task_id: int) -> Task:
        """One task, with its counts of demonstrations, models and runs."""
        response = self._call(Operation.GET_TASK, {"task_id": task_id})
        return Task.from_json(response.json(), self)

    # ------------------------------------------------------------------ demonstrations

    def add_demonstrations(
        self, task_id: int, demonstrations: Sequence[DemonstrationLike]
    ) -> list[int]:
        """Upload demonstrations to a task, all or nothing; returns their ids in order.

        Each is a :class:`NewDemonstration` or a mapping with ``context`` and either
        ``trajectory`` (rows of ``dof`` values) or ``weights`` (length D), plus
        optional ``reward`` and ``label``; numpy arrays are fine anywhere.
        """
        body = {"demonstrations": [_demonstration(item) for item in demonstrations]}
        response = self._call(Operation.ADD_DEMONSTRATIONS, {"task_id": task_id}, json=body)
        return [int(item) for item in response.json()["ids"]]

    def list_demonstrations(
        self,
        task_id: int,
        *,
        limit: int | None = None,
        after: int | None = None,
        include_images: bool = False,
    ) -> Page[Demonstration]:
        """One page of a task's demonstrations, each with its encoded ``weights``
        (and its ``image`` with ``include_images``: then at most 20 per page)."""
        response = self._call(
            Operation.LIST_DEMONSTRATIONS,
            {"task_id": task_id},
            params={
                "limit": limit,
                "after": after,
                "include_images": "true" if include_images else None,
            },
        )
        return self._page(
            response,
            Demonstration.from_json,
            lambda cursor: self.list_demonstrations(
                task_id, limit=limit, after=cursor, include_images=include_images
            ),
        )

    # ------------------------------------------------------------------ latent models

    def create_model(
        self,
        task_id: int,
        kind: str,
        latent_dim: int,
        *,
        kernel: str | None = None,
        max_iters: int | None = None,
        inducing: int | None = None,
        source_task: int | None = None,
        back_constraint: Mapping[str, Any] | None = None,
        kernels: Mapping[str, Any] | None = None,
        warm_iters: int | None = None,
        transfer_from: int | None = None,
    ) -> Model:
        """Start fitting a latent model (``pca``, ``gplvm``, ``cgplvm``, ``shared-gplvm``, ...)
        of a task's demonstrations.

        Returns the model while ``queued`` or ``fitting``; :meth:`Model.wait` polls
        until it is ready. ``kernel`` (``additive`` or ``product``) is for c-GPLVM;
        ``inducing`` (M, 1 <= M <= the demonstrations) makes a GPLVM or c-GPLVM fit sparse.
        ``shared-gplvm`` takes ``source_task`` (the task of the paired source
        demonstrations), ``back_constraint`` (``{"view": "source" | "target",
        "lengthscale": ...}``), ``kernels`` (``{"source": {"noise_floor": ...},
        "target": {...}}``), ``warm_iters``, or ``transfer_from`` (a ready shared
        model whose latent space is kept; only this task's view is fitted).
        """
        body = drop_none(
            {
                "kind": kind,
                "latent_dim": latent_dim,
                "kernel": kernel,
                "max_iters": max_iters,
                "inducing": inducing,
                "source_task": source_task,
                "back_constraint": None if back_constraint is None else plain(back_constraint),
                "kernels": None if kernels is None else plain(kernels),
                "warm_iters": warm_iters,
                "transfer_from": transfer_from,
            }
        )
        response = self._call(Operation.CREATE_MODEL, {"task_id": task_id}, json=body)
        return Model.from_json(response.json(), self)

    def get_model(self, task_id: int, model_id: int) -> Model:
        """One latent model: status, iterations, log-likelihood."""
        response = self._call(Operation.GET_MODEL, {"task_id": task_id, "model_id": model_id})
        return Model.from_json(response.json(), self)

    def list_models(
        self, task_id: int, *, limit: int | None = None, after: int | None = None
    ) -> Page[Model]:
        """One page of a task's latent models."""
        response = self._call(
            Operation.LIST_MODELS, {"task_id": task_id}, params={"limit": limit, "after": after}
        )
        return self._page(
            response,
            lambda item: Model.from_json(item, self),
            lambda cursor: self.list_models(task_id, limit=limit, after=cursor),
        )

    def decode(
        self,
        task_id: int,
        model_id: int,
        latent: VectorLike | float,
        context: VectorLike | float = (),
    ) -> Decoded:
        """Map a latent point (length Q) and a context (length C) to parameters and trajectory."""
        body = {"latent": vector(latent), "context": vector(context)}
        response = self._call(
            Operation.DECODE, {"task_id": task_id, "model_id": model_id}, json=body
        )
        return Decoded.from_json(response.json())

    def encode(
        self,
        task_id: int,
        model_id: int,
        *,
        weights: VectorLike | None = None,
        trajectory: MatrixLike | None = None,
        context: VectorLike | float = (),
    ) -> list[float]:
        """Map parameters (length D) or a trajectory (steps × dof) and a context to the
        model's latent point (length Q); exactly one of ``weights`` and ``trajectory``.

        Raises:
            Conflict: the model is not ready, or its kind cannot encode.
        """
        body: dict[str, Any] = {"context": vector(context)}
        if weights is not None:
            body["weights"] = vector(weights)
        if trajectory is not None:
            body["trajectory"] = matrix(trajectory)
        response = self._call(
            Operation.ENCODE, {"task_id": task_id, "model_id": model_id}, json=body
        )
        return vector(response.json()["latent"])

    def map_poses(self, task_id: int, model_id: int, poses: MatrixLike) -> MappedPoses:
        """Map poses of a ``shared-gplvm`` model's source task (rows of its weights,
        e.g. a human trajectory) to this task's weights with their predictive variance.

        Raises:
            Conflict: the model is not ready, or not a ``shared-gplvm`` model.
        """
        response = self._call(
            Operation.MAP,
            {"task_id": task_id, "model_id": model_id},
            json={"poses": matrix(poses)},
        )
        return MappedPoses.from_json(response.json())

    # ------------------------------------------------------------------ perception

    def create_perception(
        self, task_id: int, model_id: int, *, seed: int | None = None, **settings: Any
    ) -> Perception:
        """Start fitting a perception model of a ready latent model: the task's
        demonstration images to the model's latent points (library weights).

        ``settings`` are the perception settings (``features``, ``head``, ``ridge``,
        ``epochs``, ``feature_epochs``, ``hidden``, ``learning_rate``, ``batch_size``,
        ``validation_fraction``, ``test_fraction``; docs/MODELS.md). Returns it
        ``queued``; :meth:`wait_perception` polls until it is ready.

        Raises:
            Conflict: the latent model is not ready.
        """
        body = drop_none({"seed": seed, **settings})
        response = self._call(
            Operation.CREATE_PERCEPTION, {"task_id": task_id, "model_id": model_id}, json=body
        )
        return Perception.from_json(response.json())

    def get_perception(self, task_id: int, model_id: int, perception_id: int) -> Perception:
        """One perception model: status, progress, and once ready its summary."""
        ids = {"task_id": task_id, "model_id": model_id, "perception_id": perception_id}
        return Perception.from_json(self._call(Operation.GET_PERCEPTION, ids).json())

    def list_perception(
        self, task_id: int, model_id: int, *, limit: int | None = None, after: int | None = None
    ) -> Page[Perception]:
        """One page of a latent model's perception models."""
        response = self._call(
            Operation.LIST_PERCEPTION,
            {"task_id": task_id, "model_id": model_id},
            params={"limit": limit, "after": after},
        )
        return self._page(
            response,
            Perception.from_json,
            lambda cursor: self.list_perception(task_id, model_id, limit=limit, after=cursor),
        )

    def wait_perception(
        self,
        task_id: int,
        model_id: int,
        perception_id: int,
        *,
        timeout: float | None = None,
        poll_interval: float = 0.5,
    ) -> Perception:
        """Poll a perception model until it is ``ready``.

        Raises:
            ModelFitFailed: the fit ended ``failed``.
            TimeoutError: it did not end within ``timeout`` seconds.
        """
        started = time.monotonic()
        while True:
            current = self.get_perception(task_id, model_id, perception_id)
            if current.status == "ready":
                return current
            if current.status == "failed":
                raise ModelFitFailed(perception_id, current.error)
            elapsed = time.monotonic() - started
            if timeout is not None and elapsed >= timeout:
                raise TimeoutError(
                    f"perception model {perception_id} still {current.status} after {timeout:g} s"
                )
            time.sleep(poll_interval)

    def predict(
        self,
        task_id: int,
        model_id: int,
        perception_id: int,
        image: ImageLike,
        context: VectorLike | float = (),
    ) -> Prediction:
        """Predict the library weights of an image, decoded at ``context``.

        Start a run from it with ``space=model`` (the latent model) and
        ``{"kind": "power", "mean": prediction.latent, ...}`` as the optimizer.

        Raises:
            Conflict: the perception model is not ready.
        """
        ids = {"task_id": task_id, "model_id": model_id, "perception_id": perception_id}
        body = {"image": image_json(image), "context": vector(context)}
        return Prediction.from_json(self._call(Operation.PREDICT, ids, json=body).json())

    # ------------------------------------------------------------------ runs

    def create_run(
        self,
        task_id: int,
        optimizer: OptimizerLike,
        *,
        space: SpaceLike | None = None,
        seed: int | None = None,
        lease_seconds: int | None = None,
        init: str | None = None,
    ) -> Run:
        """Start an optimisation run on a task.

        Args:
            task_id: the task.
            optimizer: ``"random"``, or ``{"kind": "ccmaes", "sigma": 0.5, ...}``; see
                the server's docs/OPTIMIZERS.md for kinds, settings and defaults.
            space: ``"weights"`` (default), or a ready :class:`Model` to search its
                latent space (or ``{"kind": "latent", "model_id": N}``).
            seed: seed of the run's random numbers (default: drawn by the server).
            lease_seconds: lease of each trial (default: the server's).
            init: ``"demonstrations"`` or ``"bounds"``: where the start distribution comes from.
        """
        body = drop_none(
            {
                "optimizer": _optimizer(optimizer),
                "space": _space(space),
                "seed": seed,
                "lease_seconds": lease_seconds,
                "init": init,
            }
        )
        response = self._call(Operation.CREATE_RUN, {"task_id": task_id}, json=body)
        return Run.from_json(response.json(), self)

    def list_runs(
        self, task_id: int, *, limit: int | None = None, after: int | None = None
    ) -> Page[Run]:
        """One page of a task's runs."""
        response = self._call(
            Operation.LIST_RUNS, {"task_id": task_id}, params={"limit": limit, "after": after}
        )
        return self._page(
            response,
            lambda item: Run.from_json(item, self),
            lambda cursor: self.list_runs(task_id, limit=limit, after=cursor),
        )

    def get_run(self, run_id: int) -> Run:
        """A run's summary: state, generation, counts per trial state, best reward, telemetry."""
        response = self._call(Operation.GET_RUN, {"run_id": run_id})
        return Run.from_json(response.json(), self)

    def policy(self, run_id: int, context: VectorLike | float = ()) -> Policy:
        """The run's current best motion for ``context``."""
        values = vector(context)
        params = {"context": ",".join(repr(value) for value in values)} if values else None
        response = self._call(Operation.POLICY, {"run_id": run_id}, params=params)
        return Policy.from_json(response.json())

    # ------------------------------------------------------------------ ask / tell

    def ask(
        self,
        run_id: int,
        context: VectorLike | float = (),
        *,
        worker: str | None = None,
        include_trajectory: bool = False,
    ) -> Trial:
        """Lease a new trial of a run for ``context`` (never retried: each ask is a new trial)."""
        body = drop_none(
            {
                "context": vector(context),
                "worker": worker,
                "include_trajectory": include_trajectory or None,
            }
        )
        response = self._call(Operation.ASK, {"run_id": run_id}, json=body)
        return Trial.from_json(response.json(), self)

    def tell(
        self,
        run_id: int,
        trial_id: int,
        reward: float,
        *,
        success: bool | None = None,
        metadata: Mapping[str, Any] | None = None,
    ) -> Trial:
        """Report a trial's reward; returns the completed trial.

        Idempotent: the same tell again returns the stored trial (so it is retried
        on connection errors); a different one raises :class:`Conflict`.
        """
        body = drop_none({"reward": number(reward), "success": success, "metadata": metadata})
        response = self._call(Operation.TELL, {"run_id": run_id, "trial_id": trial_id}, json=body)
        return Trial.from_json(response.json(), self)

    def fail(self, run_id: int, trial_id: int, reason: str) -> Trial:
        """Give up on a trial (the optimiser skips it); returns the failed trial. Idempotent."""
        response = self._call(
            Operation.FAIL, {"run_id": run_id, "trial_id": trial_id}, json={"reason": reason}
        )
        return Trial.from_json(response.json(), self)

    def heartbeat(self, run_id: int, trial_id: int) -> datetime:
        """Extend a leased trial's lease; returns its new end."""
        response = self._call(Operation.HEARTBEAT, {"run_id": run_id, "trial_id": trial_id})
        return timestamp(response.json()["lease_expires_at"])

    def list_trials(
        self,
        run_id: int,
        *,
        state: str | None = None,
        limit: int | None = None,
        after: int | None = None,
    ) -> Page[Trial]:
        """One page of a run's trials in ask order, optionally only those in ``state``."""
        response = self._call(
            Operation.LIST_TRIALS,
            {"run_id": run_id},
            params={"state": state, "limit": limit, "after": after},
        )
        return self._page(
            response,
            lambda item: Trial.from_json(item, self),
            lambda cursor: self.list_trials(run_id, state=state, limit=limit, after=cursor),
        )

    def get_trial(self, run_id: int, trial_id: int, *, include_trajectory: bool = False) -> Trial:
        """One trial, optionally with its decoded trajectory."""
        params = {"include_trajectory": "true"} if include_trajectory else None
        response = self._call(
            Operation.GET_TRIAL, {"run_id": run_id, "trial_id": trial_id}, params=params
        )
        return Trial.from_json(response.json(), self)


# Body builders. ``request`` turns every array-like left in a body into lists, so these
# only map the accepted shorthands onto the API's JSON objects.


def _context_dim(value: ContextDimLike) -> dict[str, Any]:
    if isinstance(value, ContextDim):
        return value.to_json()
    if isinstance(value, tuple):
        name, lower, upper = value
        return ContextDim(name, number(lower), number(upper)).to_json()
    return dict(value)


def _shape(value: TrajectoryShape | Mapping[str, Any] | None) -> dict[str, Any] | None:
    if value is None:
        return None
    return value.to_json() if isinstance(value, TrajectoryShape) else dict(value)


def _bounds(value: BoundsLike | None) -> dict[str, Any] | None:
    if value is None:
        return None
    if isinstance(value, Bounds):
        return value.to_json()
    if isinstance(value, tuple):
        lower, upper = value
        return {"lower": vector(lower), "upper": vector(upper)}
    return dict(value)


def _demonstration(value: DemonstrationLike) -> dict[str, Any]:
    return value.to_json() if isinstance(value, NewDemonstration) else dict(value)


def _optimizer(value: OptimizerLike) -> dict[str, Any]:
    return {"kind": value} if isinstance(value, str) else dict(value)


def _space(value: SpaceLike | None) -> dict[str, Any] | None:
    if value is None:
        return None
    if isinstance(value, Model):
        return {"kind": "latent", "model_id": value.id}
    if isinstance(value, str):
        return {"kind": value}
    return dict(value)


__all__ = [
    "DEFAULT_URL",
    "RETRY_STATUSES",
    "BoundsLike",
    "Client",
    "ContextDimLike",
    "DemonstrationLike",
    "OptimizerLike",
    "SpaceLike",
]
