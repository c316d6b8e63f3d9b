"""Typed views of the API's JSON objects.

Plain values (:class:`ContextDim`, :class:`Bounds`, ...) are frozen dataclasses.
The resources :class:`Task`, :class:`Model`, :class:`Run` and :class:`Trial` also
hold the :class:`~apprentice_client.Client` that fetched them, so they can act on
themselves (``run.ask(...)``, ``trial.tell(...)``, ``model.wait()``); methods that
read or change the resource on the server update the object in place.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields
from datetime import datetime
from types import TracebackType
from typing import TYPE_CHECKING, Any, Generic, TextIO, TypeAlias, TypeVar

from ._convert import (
    MatrixLike,
    VectorLike,
    matrix,
    optional_timestamp,
    SupportsToList,
    plain,
    timestamp,
    vector,
)
from .errors import ApprenticeError, ModelFitFailed

if TYPE_CHECKING:
    from .client import Client, DemonstrationLike, OptimizerLike, SpaceLike

_log = logging.getLogger("apprentice_client")

T = TypeVar("T")
R = TypeVar("R", bound="_Resource")

#: Longest ``reason`` the server accepts in a fail.
MAX_FAIL_REASON_CHARS = 2000


@dataclass(frozen=True)
class ContextDim:
    """One named context dimension of a task, with its bounds (``lower < upper``)."""

    name: str
    lower: float
    upper: float

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> ContextDim:
        """Parse the API's JSON object."""
        return cls(data["name"], float(data["lower"]), float(data["upper"]))

    def to_json(self) -> dict[str, Any]:
        """Return the API's JSON object."""
        return {"name": self.name, "lower": self.lower, "upper": self.upper}


@dataclass(frozen=True)
class TrajectoryShape:
    """Shape of a task's trajectories: ``steps`` rows of ``dof`` values, ``dt`` seconds apart."""

    dof: int
    steps: int
    dt: float

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> TrajectoryShape:
        """Parse the API's JSON object."""
        return cls(int(data["dof"]), int(data["steps"]), float(data["dt"]))

    def to_json(self) -> dict[str, Any]:
        """Return the API's JSON object."""
        return {"dof": self.dof, "steps": self.steps, "dt": self.dt}


@dataclass(frozen=True)
class Bounds:
    """Box bounds on a task's D parameters."""

    lower: list[float]
    upper: list[float]

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Bounds:
        """Parse the API's JSON object."""
        return cls(vector(data["lower"]), vector(data["upper"]))

    def to_json(self) -> dict[str, Any]:
        """Return the API's JSON object."""
        return {"lower": vector(self.lower), "upper": vector(self.upper)}


@dataclass(frozen=True)
class TrialCounts:
    """Number of a run's trials in each state."""

    leased: int
    completed: int
    failed: int
    expired: int

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> TrialCounts:
        """Parse the API's JSON object."""
        return cls(
            int(data["leased"]), int(data["completed"]), int(data["failed"]), int(data["expired"])
        )


@dataclass(frozen=True)
class NewDemonstration:
    """A demonstration to upload: a trajectory (encoded by the server) or weights.

    Array-likes (numpy arrays, ...) are accepted for every vector and matrix.
    """

    context: VectorLike | float = ()
    trajectory: MatrixLike | None = None
    weights: VectorLike | None = None
    reward: float | None = None
    label: str | None = None
    #: Id of the paired demonstration of another task (e.g. the human's), for
    #: ``shared-gplvm`` models of this task.
    source_demonstration: int | None = None
    image: ImageLike | None = None
    """An image of the motion: see :func:`image`."""

    def to_json(self) -> dict[str, Any]:
        """Return the API's JSON object."""
        body: dict[str, Any] = {"context": vector(self.context)}
        if self.source_demonstration is not None:
            body["source_demonstration"] = int(self.source_demonstration)
        if self.image is not None:
            body["image"] = image(self.image)
        if self.trajectory is not None:
            body["trajectory"] = matrix(self.trajectory)
        if self.weights is not None:
            body["weights"] = vector(self.weights)
        if self.reward is not None:
            body["reward"] = float(self.reward)
        if self.label is not None:
            body["label"] = self.label
        return body


@dataclass(frozen=True)
class Demonstration:
    """A stored demonstration; ``weights`` is its encoding (length D)."""

    id: int
    task_id: int
    context: list[float]
    weights: list[float]
    created_at: datetime
    trajectory: list[list[float]] | None = None
    reward: float | None = None
    label: str | None = None
    source_demonstration: int | None = None
    image: dict[str, Any] | None = None

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Demonstration:
        """Parse the API's JSON object."""
        trajectory = data.get("trajectory")
        return cls(
            id=int(data["id"]),
            task_id=int(data["task_id"]),
            context=vector(data["context"]),
            weights=vector(data["weights"]),
            created_at=timestamp(data["created_at"]),
            trajectory=None if trajectory is None else matrix(trajectory),
            reward=data.get("reward"),
            label=data.get("label"),
            source_demonstration=data.get("source_demonstration"),
            image=data.get("image"),
        )


ImageLike: TypeAlias = "Mapping[str, Any] | Iterable[Any] | SupportsToList"
"""An image: the API's ``{height, width, channels, pixels}`` object, or a
height × width (grayscale) or height × width × 3 (RGB) array of values in [0, 1]."""


def image(value: ImageLike) -> dict[str, Any]:
    """The API's image object of ``value`` (see :data:`ImageLike`)."""
    if isinstance(value, Mapping):
        return dict(value)
    rows = [[plain(px) for px in plain(row)] for row in plain(value)]
    height, width = len(rows), len(rows[0]) if rows else 0
    if width and not isinstance(rows[0][0], (int, float)):
        channels = len(rows[0][0])
        pixels = [float(v) for row in rows for px in row for v in px]
    else:
        channels = 1
        pixels = [float(v) for row in rows for v in row]
    return {"height": height, "width": width, "channels": channels, "pixels": pixels}


@dataclass(frozen=True)
class Prediction:
    """A perception model's prediction for an image: the latent point (library
    weights, the mean to start a latent run from), its expected squared error per
    weight, a confidence in [0, 1] and what the point decodes to."""

    latent: list[float]
    variance: list[float]
    confidence: float
    weights: list[float]
    trajectory: list[list[float]] | None = None

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Prediction:
        """Parse the API's JSON object."""
        trajectory = data.get("trajectory")
        return cls(
            latent=vector(data["latent"]),
            variance=vector(data["variance"]),
            confidence=float(data["confidence"]),
            weights=vector(data["weights"]),
            trajectory=None if trajectory is None else matrix(trajectory),
        )


@dataclass(frozen=True)
class Perception:
    """A perception model of a latent model: images to its latent points.

    ``status`` is queued, fitting, ready or failed; ``summary`` (once ready) holds
    the train/validation/test MSE, the mean baseline and the test trajectory RMSE.
    """

    id: int
    task_id: int
    model_id: int
    status: str
    settings: dict[str, Any]
    seed: int
    created_at: datetime
    progress: dict[str, Any] | None = None
    fit_ms: int | None = None
    error: str | None = None
    summary: dict[str, Any] | None = None

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Perception:
        """Parse the API's JSON object."""
        return cls(
            id=int(data["id"]),
            task_id=int(data["task_id"]),
            model_id=int(data["model_id"]),
            status=data["status"],
            settings=dict(data["settings"]),
            seed=int(data["seed"]),
            created_at=timestamp(data["created_at"]),
            progress=data.get("progress"),
            fit_ms=data.get("fit_ms"),
            error=data.get("error"),
            summary=data.get("summary"),
        )

    @property
    def done(self) -> bool:
        """True once the fit has ended (``ready`` or ``failed``)."""
        return self.status in ("ready", "failed")


@dataclass(frozen=True)
class MappedPoses:
    """Source poses mapped by a ``shared-gplvm`` model: one row per pose."""

    latent: list[list[float]]
    weights: list[list[float]]
    variance: list[list[float]]

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> MappedPoses:
        """Parse the API's JSON object."""
        return cls(matrix(data["latent"]), matrix(data["weights"]), matrix(data["variance"]))


@dataclass(frozen=True)
class Decoded:
    """A latent point decoded by a model: parameters and, for trajectory tasks, the path."""

    weights: list[float]
    trajectory: list[list[float]] | None = None

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Decoded:
        """Parse the API's JSON object."""
        trajectory = data.get("trajectory")
        return cls(vector(data["weights"]), None if trajectory is None else matrix(trajectory))


@dataclass(frozen=True)
class Policy:
    """A run's current best motion for a context."""

    context: list[float]
    weights: list[float]
    latent: list[float] | None = None
    trajectory: list[list[float]] | None = None
    predicted_reward: float | None = None
    trial_id: int | None = None
    observed_reward: float | None = None

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Policy:
        """Parse the API's JSON object."""
        latent, trajectory = data.get("latent"), data.get("trajectory")
        return cls(
            context=vector(data["context"]),
            weights=vector(data["weights"]),
            latent=None if latent is None else vector(latent),
            trajectory=None if trajectory is None else matrix(trajectory),
            predicted_reward=data.get("predicted_reward"),
            trial_id=data.get("trial_id"),
            observed_reward=data.get("observed_reward"),
        )


@dataclass
class Page(Generic[T]):
    """One page of a list; iterate it for its items, or :meth:`iter_all` for every page."""

    items: list[T]
    next_after: int | None
    _fetch_next: Callable[[int], Page[T]] | None = field(default=None, repr=False, compare=False)

    def __iter__(self) -> Iterator[T]:
        return iter(self.items)

    def __len__(self) -> int:
        return len(self.items)

    def next_page(self) -> Page[T] | None:
        """Fetch the following page, or return ``None`` on the last page."""
        if self.next_after is None or self._fetch_next is None:
            return None
        return self._fetch_next(self.next_after)

    def iter_all(self) -> Iterator[T]:
        """Iterate the items of this page and of every following page."""
        page: Page[T] | None = self
        while page is not None:
            yield from page.items
            page = page.next_page()


@dataclass
class _Resource:
    """A JSON object of the API bound to the client that fetched it."""

    _client: Client | None = field(default=None, kw_only=True, repr=False, compare=False)

    @property
    def client(self) -> Client:
        """The client this resource was fetched with."""
        if self._client is None:
            raise ApprenticeError(f"this {type(self).__name__} is not bound to a Client")
        return self._client

    def _take(self: R, fresh: R) -> R:
        """Copy every field of ``fresh`` (the same resource, newer) into ``self``."""
        for item in fields(self):
            setattr(self, item.name, getattr(fresh, item.name))
        return self


@dataclass
class Task(_Resource):
    """A skill: its context dimensions, parameterization and counts of its records.

    ``demonstrations``, ``models`` and ``runs`` are counts, as of the last fetch.
    """

    id: int
    name: str
    context: list[ContextDim]
    encoding: dict[str, Any]
    parameter_dim: int
    metadata: dict[str, Any]
    demonstrations: int
    models: int
    runs: int
    created_at: datetime
    trajectory: TrajectoryShape | None = None
    bounds: Bounds | None = None

    @classmethod
    def from_json(cls, data: Mapping[str, Any], client: Client | None = None) -> Task:
        """Parse the API's JSON object."""
        trajectory, bounds = data.get("trajectory"), data.get("bounds")
        return cls(
            id=int(data["id"]),
            name=data["name"],
            context=[ContextDim.from_json(item) for item in data["context"]],
            encoding=dict(data["encoding"]),
            parameter_dim=int(data["parameter_dim"]),
            metadata=dict(data["metadata"]),
            demonstrations=int(data["demonstrations"]),
            models=int(data["models"]),
            runs=int(data["runs"]),
            created_at=timestamp(data["created_at"]),
            trajectory=None if trajectory is None else TrajectoryShape.from_json(trajectory),
            bounds=None if bounds is None else Bounds.from_json(bounds),
            _client=client,
        )

    def refresh(self) -> Task:
        """Re-read the task (its counts) from the server; returns ``self``."""
        return self._take(self.client.get_task(self.id))

    def add_demonstrations(self, demonstrations: Sequence[DemonstrationLike]) -> list[int]:
        """Upload demonstrations (all or nothing); returns their ids in order."""
        return self.client.add_demonstrations(self.id, demonstrations)

    def list_demonstrations(
        self, *, limit: int | None = None, after: int | None = None, include_images: bool = False
    ) -> Page[Demonstration]:
        """One page of the task's demonstrations (with their images on request)."""
        return self.client.list_demonstrations(
            self.id, limit=limit, after=after, include_images=include_images
        )

    def create_model(
        self,
        kind: str,
        latent_dim: int,
        *,
        kernel: str | None = None,
        max_iters: int | None = None,
        inducing: int | None = None,
        **shared: Any,
    ) -> Model:
        """Start fitting a latent model of the task's demonstrations (see :meth:`Model.wait`).

        ``shared`` takes the ``shared-gplvm`` options of :meth:`Client.create_model`.
        """
        return self.client.create_model(
            self.id,
            kind,
            latent_dim,
            kernel=kernel,
            max_iters=max_iters,
            inducing=inducing,
            **shared,
        )

    def get_model(self, model_id: int) -> Model:
        """One of the task's latent models."""
        return self.client.get_model(self.id, model_id)

    def list_models(self, *, limit: int | None = None, after: int | None = None) -> Page[Model]:
        """One page of the task's latent models."""
        return self.client.list_models(self.id, limit=limit, after=after)

    def create_run(
        self,
        optimizer: OptimizerLike,
        *,
        space: SpaceLike | None = None,
        seed: int | None = None,
        lease_seconds: int | None = None,
        init: str | None = None,
    ) -> Run:
        """Start an optimisation run on the task (see :meth:`Client.create_run`)."""
        return self.client.create_run(
            self.id, optimizer, space=space, seed=seed, lease_seconds=lease_seconds, init=init
        )

    def list_runs(self, *, limit: int | None = None, after: int | None = None) -> Page[Run]:
        """One page of the task's runs."""
        return self.client.list_runs(self.id, limit=limit, after=after)


@dataclass
class Model(_Resource):
    """A latent model of a task's demonstrations; ``status`` is queued, fitting, ready or failed.

    ``latent`` holds one latent point per demonstration (in demonstration order)
    once the server reports it.
    """

    id: int
    task_id: int
    kind: str
    latent_dim: int
    status: str
    iterations: int
    created_at: datetime
    log_likelihood: float | None = None
    fit_ms: int | None = None
    error: str | None = None
    latent: list[list[float]] | None = None

    @classmethod
    def from_json(cls, data: Mapping[str, Any], client: Client | None = None) -> Model:
        """Parse the API's JSON object."""
        latent = data.get("latent")
        return cls(
            id=int(data["id"]),
            task_id=int(data["task_id"]),
            kind=data["kind"],
            latent_dim=int(data["latent_dim"]),
            status=data["status"],
            iterations=int(data["iterations"]),
            created_at=timestamp(data["created_at"]),
            log_likelihood=data.get("log_likelihood"),
            fit_ms=data.get("fit_ms"),
            error=data.get("error"),
            latent=None if latent is None else matrix(latent),
            _client=client,
        )

    @property
    def done(self) -> bool:
        """True once the fit has ended (``ready`` or ``failed``)."""
        return self.status in ("ready", "failed")

    def refresh(self) -> Model:
        """Re-read the model (status, iterations, log-likelihood); returns ``self``."""
        return self._take(self.client.get_model(self.task_id, self.id))

    def wait(
        self,
        timeout: float | None = None,
        poll_interval: float = 1.0,
        progress: bool = True,
        *,
        stream: TextIO | None = None,
    ) -> Model:
        """Poll until the fit is ``ready``; returns ``self``.

        Args:
            timeout: seconds to wait at most (``None``: no limit).
            poll_interval: seconds between polls.
            progress: show status, iterations and log-likelihood while waiting.
            stream: where progress goes (default ``sys.stderr``).

        Raises:
            ModelFitFailed: the fit ended with ``status: "failed"``.
            TimeoutError: the fit did not end within ``timeout``.
        """
        out = stream if stream is not None else sys.stderr
        started = time.monotonic()
        shown = ""
        try:
            while True:
                self.refresh()
                elapsed = time.monotonic() - started
                if progress:
                    shown = self._show_progress(out, elapsed, shown)
                if self.status == "ready":
                    return self
                if self.status == "failed":
                    raise ModelFitFailed(self.id, self.error)
                remaining = None if timeout is None else timeout - elapsed
                if remaining is not None and remaining <= 0:
                    raise TimeoutError(
                        f"model {self.id} still {self.status} after {timeout:g} s"
                        f" ({self.iterations} iterations)"
                    )
                time.sleep(poll_interval if remaining is None else min(poll_interval, remaining))
        finally:
            if progress and shown and out.isatty():
                out.write("\n")
                out.flush()

    def _show_progress(self, out: TextIO, elapsed: float, shown: str) -> str:
        """Write one progress line (rewritten in place on a terminal); returns it."""
        likelihood = "-" if self.log_likelihood is None else f"{self.log_likelihood:.6g}"
        line = (
            f"model {self.id} ({self.kind}, Q={self.latent_dim}): {self.status},"
            f" {self.iterations} iterations, log-likelihood {likelihood}"
        )
        if out.isatty():
            out.write(f"\r{line} [{elapsed:.1f} s]\x1b[K")
        elif line != shown:
            out.write(f"{line} [{elapsed:.1f} s]\n")
        out.flush()
        return line

    def decode(self, latent: VectorLike | float, context: VectorLike | float = ()) -> Decoded:
        """Map a latent point (and context) to parameters and a trajectory."""
        return self.client.decode(self.task_id, self.id, latent, context)

    def encode(
        self,
        *,
        weights: VectorLike | None = None,
        trajectory: MatrixLike | None = None,
        context: VectorLike | float = (),
    ) -> list[float]:
        """Map parameters or a trajectory (and context) to this model's latent point."""
        return self.client.encode(
            self.task_id, self.id, weights=weights, trajectory=trajectory, context=context
        )

    def map(self, poses: MatrixLike) -> MappedPoses:
        """Map source-task poses (rows) to this task's weights (``shared-gplvm``)."""
        return self.client.map_poses(self.task_id, self.id, poses)


@dataclass
class Run(_Resource):
    """An optimisation run: its settings and summary (counts, best reward, telemetry).

    The JSON member ``trials`` (counts per state) is :attr:`trial_counts` here, since
    :meth:`trials` is the ask loop.
    """

    id: int
    task_id: int
    optimizer: dict[str, Any]
    space: dict[str, Any]
    seed: int
    lease_seconds: int
    state: str
    generation: int
    trial_counts: TrialCounts
    late_tells: int
    telemetry: dict[str, Any]
    created_at: datetime
    best_reward: float | None = None
    best_trial_id: int | None = None
    success_rate: float | None = None

    @classmethod
    def from_json(cls, data: Mapping[str, Any], client: Client | None = None) -> Run:
        """Parse the API's JSON object."""
        return cls(
            id=int(data["id"]),
            task_id=int(data["task_id"]),
            optimizer=dict(data["optimizer"]),
            space=dict(data["space"]),
            seed=int(data["seed"]),
            lease_seconds=int(data["lease_seconds"]),
            state=data["state"],
            generation=int(data["generation"]),
            trial_counts=TrialCounts.from_json(data["trials"]),
            late_tells=int(data["late_tells"]),
            telemetry=dict(data["telemetry"]),
            created_at=timestamp(data["created_at"]),
            best_reward=data.get("best_reward"),
            best_trial_id=data.get("best_trial_id"),
            success_rate=data.get("success_rate"),
            _client=client,
        )

    def refresh(self) -> Run:
        """Re-read the run summary (state, generation, counts, best reward); returns ``self``."""
        return self._take(self.client.get_run(self.id))

    def ask(
        self,
        context: VectorLike | float = (),
        *,
        worker: str | None = None,
        include_trajectory: bool = False,
    ) -> Trial:
        """Lease a trial for ``context``.

        The trial is also a context manager: if the ``with`` block raises, the
        trial is failed with the exception's text and the exception propagates::

            with run.ask([0.3]) as trial:
                trial.tell(episode(trial.weights))
        """
        return self.client.ask(
            self.id, context, worker=worker, include_trajectory=include_trajectory
        )

    def trials(
        self,
        context_fn: Callable[[], VectorLike | float] | None,
        n: int | None,
        *,
        worker: str | None = None,
        include_trajectory: bool = False,
    ) -> Iterator[Trial]:
        """Ask ``n`` trials one after the other (``n=None``: until the loop breaks).

        ``context_fn()`` gives each trial's context (``None`` for a task without
        context). Each trial is asked when the loop wants the next one, so tell
        (or fail) it in the loop body::

            for trial in run.trials(lambda: [rng.uniform(1, 2)], n=100):
                trial.tell(reward(trial.context, trial.weights))
        """
        asked = 0
        while n is None or asked < n:
            context = () if context_fn is None else context_fn()
            yield self.ask(context, worker=worker, include_trajectory=include_trajectory)
            asked += 1

    def policy(self, context: VectorLike | float = ()) -> Policy:
        """The run's current best motion for ``context``."""
        return self.client.policy(self.id, context)

    def list_trials(
        self, *, state: str | None = None, limit: int | None = None, after: int | None = None
    ) -> Page[Trial]:
        """One page of the run's trials, optionally only those in ``state``."""
        return self.client.list_trials(self.id, state=state, limit=limit, after=after)

    def get_trial(self, trial_id: int, *, include_trajectory: bool = False) -> Trial:
        """One of the run's trials."""
        return self.client.get_trial(self.id, trial_id, include_trajectory=include_trajectory)

    def learning_curve(self) -> list[tuple[int, float]]:
        """``(trial number, reward)`` of every completed trial, in ask order."""
        completed = self.list_trials(state="completed", limit=1000).iter_all()
        return [(trial.number, trial.reward) for trial in completed if trial.reward is not None]


@dataclass
class Trial(_Resource):
    """One ask of a run and, later, its outcome; ``state`` is leased, completed, failed or expired.

    :meth:`tell`, :meth:`fail` and :meth:`heartbeat` update this object in place.
    Used as a context manager, a trial still leased when the block raises is
    failed with the exception's text (the exception propagates).
    """

    id: int
    run_id: int
    number: int
    state: str
    context: list[float]
    weights: list[float]
    generation: int
    lease_expires_at: datetime
    late: bool
    created_at: datetime
    latent: list[float] | None = None
    trajectory: list[list[float]] | None = None
    worker: str | None = None
    reward: float | None = None
    success: bool | None = None
    metadata: dict[str, Any] | None = None
    fail_reason: str | None = None
    completed_at: datetime | None = None

    @classmethod
    def from_json(cls, data: Mapping[str, Any], client: Client | None = None) -> Trial:
        """Parse the API's JSON object."""
        latent, trajectory = data.get("latent"), data.get("trajectory")
        return cls(
            id=int(data["id"]),
            run_id=int(data["run_id"]),
            number=int(data["number"]),
            state=data["state"],
            context=vector(data["context"]),
            weights=vector(data["weights"]),
            generation=int(data["generation"]),
            lease_expires_at=timestamp(data["lease_expires_at"]),
            late=bool(data["late"]),
            created_at=timestamp(data["created_at"]),
            latent=None if latent is None else vector(latent),
            trajectory=None if trajectory is None else matrix(trajectory),
            worker=data.get("worker"),
            reward=data.get("reward"),
            success=data.get("success"),
            metadata=data.get("metadata"),
            fail_reason=data.get("fail_reason"),
            completed_at=optional_timestamp(data.get("completed_at")),
            _client=client,
        )

    def __enter__(self) -> Trial:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        if exc is None or self.state != "leased":
            return
        text = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        try:
            self.fail(text[:MAX_FAIL_REASON_CHARS])
        except ApprenticeError:
            # The block's exception matters more; the lease will lapse on its own.
            _log.warning("could not fail trial %d of run %d", self.id, self.run_id, exc_info=True)

    def refresh(self, *, include_trajectory: bool = False) -> Trial:
        """Re-read the trial from the server; returns ``self``."""
        return self._take(
            self.client.get_trial(self.run_id, self.id, include_trajectory=include_trajectory)
        )

    def tell(
        self,
        reward: float,
        *,
        success: bool | None = None,
        metadata: Mapping[str, Any] | None = None,
    ) -> Trial:
        """Report the episode's reward (higher is better); returns ``self``, now completed.

        Repeating the same tell is harmless (the server answers with the stored trial).
        """
        told = self.client.tell(self.run_id, self.id, reward, success=success, metadata=metadata)
        return self._take(told)

    def fail(self, reason: str) -> Trial:
        """Give up on the trial (the optimiser skips it); returns ``self``, now failed."""
        return self._take(self.client.fail(self.run_id, self.id, reason))

    def heartbeat(self) -> datetime:
        """Extend the lease; returns (and stores) its new end."""
        self.lease_expires_at = self.client.heartbeat(self.run_id, self.id)
        return self.lease_expires_at


__all__ = [
    "Bounds",
    "ContextDim",
    "Decoded",
    "Demonstration",
    "Model",
    "NewDemonstration",
    "Page",
    "Policy",
    "Run",
    "Task",
    "TrajectoryShape",
    "Trial",
    "TrialCounts",
]
