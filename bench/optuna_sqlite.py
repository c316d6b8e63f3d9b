"""Optuna ask/tell throughput on a SQLite file, the baseline of benches/http_roundtrip.rs.

One study per sampler, RandomSampler(seed=1) and CmaEsSampler(seed=1) (the
peer of our `random` and `ccmaes` runs; BENCH_SAMPLERS, default "random,cmaes"),
10 float params in [-1, 1], objective -sum(x^2) (maximize); K in [1, 8, 32]
threads (BENCH_LEVELS, default "1,8,32") each loop study.ask()/study.tell() on one shared RDBStorage for
BENCH_SECONDS (default 5) after a 1 s warm-up. Rows: the default SQLite journal
(rollback/DELETE) and WAL (set by a SQLAlchemy connect event). Prints a markdown
table; writes JSON to argv[1] if given.
"""

import json
import logging
import os
import sys
import tempfile
import threading
import time

import optuna
import sqlalchemy
from optuna.distributions import FloatDistribution

DIM = 10
LEVELS = [int(k) for k in os.environ.get("BENCH_LEVELS", "1,8,32").split(",")]
SPACE = {f"x{i}": FloatDistribution(-1.0, 1.0) for i in range(DIM)}
WAL_FILES = set()  # database files whose new connections get journal_mode=WAL


@sqlalchemy.event.listens_for(sqlalchemy.engine.Engine, "connect")
def _set_wal(dbapi_connection, _record):
    if not WAL_FILES:  # also keeps other databases' connections (optuna_postgres.py) alone
        return
    rows = dbapi_connection.execute("PRAGMA database_list").fetchall()
    if any(row[2] in WAL_FILES for row in rows):
        dbapi_connection.execute("PRAGMA journal_mode=WAL")


def ask_tell_loop(study, measure_from, end):
    """Loops ask/tell on `study` until `end` (time.time()); returns the trials
    told within `measure_from..=end` and the errors."""
    count, errors = 0, []
    while time.time() < end:
        try:
            trial = study.ask(SPACE)
            value = -sum(v * v for v in trial.params.values())
            study.tell(trial, value)
        except Exception as e:  # noqa: BLE001 - count and go on, like the HTTP clients
            errors.append(f"{type(e).__name__}: {e}"[:200])
            continue
        if measure_from <= time.time() <= end:  # told within the window
            count += 1
    return count, errors


def run_level(study, k, seconds):
    """K threads share `study` (Optuna's `n_jobs` way); returns (trials, errors)."""
    start = time.time()
    measure_from, end = start + 1.0, start + 1.0 + seconds
    results = [None] * k

    def worker(i):
        results[i] = ask_tell_loop(study, measure_from, end)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(k)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sum(r[0] for r in results), [e for r in results for e in r[1]]


SAMPLERS = {
    "random": lambda: optuna.samplers.RandomSampler(seed=1),
    "cmaes": lambda: optuna.samplers.CmaEsSampler(seed=1),
}


def bench(sampler, mode, seconds, directory):
    path = os.path.join(directory, f"optuna_{sampler}_{mode}.db")
    if mode == "wal":
        WAL_FILES.add(os.path.realpath(path))
    storage = optuna.storages.RDBStorage(f"sqlite:///{path}")
    study = optuna.create_study(
        study_name="bench",
        storage=storage,
        direction="maximize",
        sampler=SAMPLERS[sampler](),
    )
    with storage.engine.connect() as conn:
        journal = conn.exec_driver_sql("PRAGMA journal_mode").scalar()
    rows = []
    for k in LEVELS:
        trials, errors = run_level(study, k, seconds)
        rows.append({"sampler": sampler, "mode": mode, "journal_mode": journal, "threads": k, "trials": trials,
                     "trials_per_s": trials / seconds, "errors": len(errors),
                     "first_errors": errors[:3]})
    storage.engine.dispose()
    return rows


def main():
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    logging.getLogger("sqlalchemy").setLevel(logging.WARNING)
    seconds = float(os.environ.get("BENCH_SECONDS", "5"))
    samplers = os.environ.get("BENCH_SAMPLERS", "random,cmaes").split(",")
    rows = []
    with tempfile.TemporaryDirectory() as directory:
        for sampler in samplers:
            for mode in ("default", "wal"):
                rows += bench(sampler.strip(), mode, seconds, directory)
    print(f"Optuna {optuna.__version__} ask+tell on SQLite (SQLAlchemy {sqlalchemy.__version__}), "
          f"D={DIM}, {seconds} s per level after 1 s warm-up\n")
    print("| sampler | storage | journal_mode | threads | trials/s | errors |")
    print("|---|---|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r['sampler']} | {r['mode']} | {r['journal_mode']} | {r['threads']} | "
              f"{r['trials_per_s']:.1f} | {r['errors']} |")
    for r in rows:
        for e in r["first_errors"]:
            print(f"error ({r['sampler']}, {r['mode']}, {r['threads']} threads): {e}")
    if len(sys.argv) > 1:
        with open(sys.argv[1], "w") as f:
            json.dump({"seconds": seconds, "dim": DIM, "optuna": optuna.__version__,
                       "results": rows}, f, indent=2)


if __name__ == "__main__":
    main()
