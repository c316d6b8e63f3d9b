"""Fixtures: the real Apprentice server on a free port with a temporary database."""

from __future__ import annotations

import contextlib
import os
import queue
import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from apprentice_client import Client, NewDemonstration, Task

REPO_ROOT = Path(__file__).resolve().parents[3]
LISTENING = "apprentice listening on "


def server_binary() -> Path:
    """$APPRENTICE_BIN, else a built binary of the repo, else build one with cargo."""
    if os.environ.get("APPRENTICE_BIN"):
        return Path(os.environ["APPRENTICE_BIN"])
    for profile in ("release", "debug"):
        candidate = REPO_ROOT / "target" / profile / "apprentice"
        if candidate.exists():
            return candidate
    subprocess.run(["cargo", "build", "--release"], cwd=REPO_ROOT, check=True)
    return REPO_ROOT / "target" / "release" / "apprentice"


@contextlib.contextmanager
def running_server(directory: Path, graceful: bool = True) -> Iterator[str]:
    """Runs a server on a fresh database in ``directory``; yields its base URL.

    On exit the server is terminated (``graceful``) or killed at once.
    """
    log = (directory / "server.log").open("wb")
    process = subprocess.Popen(
        [
            str(server_binary()),
            "serve",
            "--bind",
            "127.0.0.1:0",
            "--db",
            str(directory / "apprentice.db"),
            "--durability",
            "normal",
            "--reaper-interval-ms",
            "100",
        ],
        stdout=subprocess.PIPE,
        stderr=log,
        env={**os.environ, "APPRENTICE_LOG": os.environ.get("APPRENTICE_LOG", "info")},
        text=True,
    )
    lines: queue.Queue[str] = queue.Queue()

    def read_stdout() -> None:
        assert process.stdout is not None
        for line in process.stdout:
            lines.put(line)

    threading.Thread(target=read_stdout, daemon=True).start()
    try:
        while True:
            try:
                line = lines.get(timeout=60)
            except queue.Empty:
                raise RuntimeError(
                    f"server did not start: {(directory / 'server.log').read_text()}"
                ) from None
            if line.startswith(LISTENING):
                break
        yield line[len(LISTENING) :].strip()
    finally:
        if not graceful:
            process.kill()
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        log.close()


@pytest.fixture(scope="session")
def server_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """Base URL of a server started for the test session (its log is in the temp dir)."""
    with running_server(tmp_path_factory.mktemp("apprentice")) as url:
        yield url


@pytest.fixture
def client(server_url: str) -> Iterator[Client]:
    """A client of the session's server."""
    with Client(server_url, timeout=10.0) as client:
        yield client


@pytest.fixture
def raw_task(client: Client) -> Task:
    """A 3-parameter raw task with bounds [-5, 5] and a context s in [1, 2]."""
    return client.create_task(
        "sphere",
        encoding={"kind": "raw", "dim": 3},
        context=[("s", 1.0, 2.0)],
        bounds=([-5.0] * 3, [5.0] * 3),
    )


def min_jerk(start: list[float], goal: list[float], steps: int) -> list[list[float]]:
    """A minimum-jerk path of ``steps`` rows from ``start`` to ``goal``."""
    rows = []
    for j in range(steps):
        t = j / (steps - 1)
        s = 10 * t**3 - 15 * t**4 + 6 * t**5
        rows.append([a + (b - a) * s for a, b in zip(start, goal, strict=True)])
    return rows


def reach_demonstrations(count: int, steps: int = 20) -> list[NewDemonstration]:
    """Demonstrations of a 2-dof reach whose goal moves with the context in [0, 1]."""
    demos = []
    for i in range(count):
        c = i / max(count - 1, 1)
        demos.append(
            NewDemonstration(
                context=[c],
                trajectory=min_jerk([0.0, 1.0], [1.0 + 0.5 * c, -1.0 + c], steps),
                reward=-c,
                label=f"demo-{i}",
            )
        )
    return demos


@pytest.fixture
def promp_task(client: Client) -> Task:
    """A 2-dof ProMP task (5 basis functions, 20 steps) with a context goal_y in [0, 1]."""
    return create_promp_task(client)


def create_promp_task(client: Client) -> Task:
    """Creates the task of :func:`promp_task` on ``client``'s server."""
    return client.create_task(
        "reach",
        encoding={"kind": "promp", "basis": 5},
        context=[{"name": "goal_y", "lower": 0.0, "upper": 1.0}],
        trajectory={"dof": 2, "steps": 20, "dt": 0.05},
        metadata={"robot": "ur5"},
    )
