"""Conversions between Python values (lists, numpy arrays, ...) and JSON values."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from datetime import datetime
from typing import Any, Protocol, TypeAlias, runtime_checkable


@runtime_checkable
class SupportsToList(Protocol):
    """Anything with a ``tolist()`` method, e.g. a numpy array or scalar."""

    def tolist(self) -> Any:
        """Return the value as (nested) Python lists of numbers."""
        ...


VectorLike: TypeAlias = "Iterable[float] | SupportsToList"
"""A vector: a sequence of numbers, a numpy array, or anything with ``tolist()``."""

MatrixLike: TypeAlias = "Iterable[Iterable[float]] | SupportsToList"
"""A matrix (rows of numbers): nested sequences, a 2-D numpy array, ..."""


def plain(value: Any) -> Any:
    """Return ``value`` with every array-like (``tolist()``) turned into plain lists."""
    if isinstance(value, SupportsToList):
        return value.tolist()
    if isinstance(value, Mapping):
        return {str(key): plain(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(item) for item in value]
    return value


def vector(value: VectorLike | float) -> list[float]:
    """Return a vector as a list of floats; a single number is a vector of length 1."""
    values = plain(value)
    if isinstance(values, (int, float)):
        return [float(values)]
    return [float(item) for item in values]


def matrix(value: MatrixLike) -> list[list[float]]:
    """Return a matrix as a list of rows of floats."""
    return [vector(row) for row in plain(value)]


def number(value: float | SupportsToList) -> float:
    """Return a number (a Python or numpy scalar) as a float."""
    return float(plain(value))


def timestamp(value: str) -> datetime:
    """Parse an RFC 3339 timestamp of the API (``...Z``) into an aware datetime."""
    return datetime.fromisoformat(value.replace("Z", "+00:00"))


def optional_timestamp(value: str | None) -> datetime | None:
    """Parse an optional timestamp."""
    return None if value is None else timestamp(value)


def drop_none(body: Mapping[str, Any]) -> dict[str, Any]:
    """Return ``body`` without its ``None`` members (optional fields left to the server)."""
    return {key: item for key, item in body.items() if item is not None}
