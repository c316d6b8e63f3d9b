"""Python client of Apprentice, the HTTP service for contextual robot policy search.

Quick start::

    from apprentice_client import Client

    with Client("http://127.0.0.1:8080") as client:
        task = client.create_task(
            "sphere", encoding={"kind": "raw", "dim": 2}, context=[("s", 1, 2)],
            bounds=([-5, -5], [5, 5]),
        )
        run = task.create_run({"kind": "ccmaes", "sigma": 1.0}, seed=1)
        for trial in run.trials(lambda: [1.5], n=30):
            trial.tell(-sum(w * w for w in trial.weights))
        print(run.policy([1.5]).weights)
"""

from ._convert import MatrixLike, SupportsToList, VectorLike
from ._operations import Operation
from ._version import __version__
from .client import (
    DEFAULT_URL,
    BoundsLike,
    Client,
    ContextDimLike,
    DemonstrationLike,
    OptimizerLike,
    SpaceLike,
)
from .errors import (
    APIError,
    ApprenticeError,
    BadRequest,
    Conflict,
    FieldError,
    Forbidden,
    MethodNotAllowed,
    ModelFitFailed,
    NotFound,
    NotImplementedByServer,
    PayloadTooLarge,
    RateLimited,
    ServerError,
    ServiceUnavailable,
    TransportError,
    Unauthorized,
    UnsupportedMediaType,
    ValidationError,
)
from .resources import (
    Bounds,
    ImageLike,
    ContextDim,
    Decoded,
    Demonstration,
    MappedPoses,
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
    TrialCounts,
)

__all__ = [
    "DEFAULT_URL",
    "APIError",
    "ApprenticeError",
    "BadRequest",
    "Bounds",
    "BoundsLike",
    "Client",
    "Conflict",
    "ContextDim",
    "ContextDimLike",
    "Decoded",
    "ImageLike",
    "Demonstration",
    "DemonstrationLike",
    "FieldError",
    "Forbidden",
    "MappedPoses",
    "MatrixLike",
    "MethodNotAllowed",
    "Model",
    "ModelFitFailed",
    "NewDemonstration",
    "NotFound",
    "NotImplementedByServer",
    "Operation",
    "OptimizerLike",
    "Page",
    "PayloadTooLarge",
    "Perception",
    "Policy",
    "Prediction",
    "RateLimited",
    "Run",
    "ServerError",
    "ServiceUnavailable",
    "SpaceLike",
    "SupportsToList",
    "Task",
    "TrajectoryShape",
    "TransportError",
    "Trial",
    "TrialCounts",
    "Unauthorized",
    "UnsupportedMediaType",
    "ValidationError",
    "VectorLike",
    "__version__",
]
