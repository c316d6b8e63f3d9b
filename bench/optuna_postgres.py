"""Optuna ask/tell throughput on PostgreSQL, the peer of bench/postgres.sh.

The study of bench/optuna_sqlite.py (10 float params in [-1, 1], objective
-sum(x^2), RandomSampler(seed=1) and CmaEsSampler(seed=1), BENCH_SAMPLERS)
in Optuna's RDBStorage on a fresh database of the PostgreSQL server at argv[1]
(a superuser `postgres://` URL; psycopg2), parallelised the two ways Optuna
users do: K threads sharing one study (what `study.optimize(n_jobs=K)` does)
and K processes, each loading the study from the storage URL (what running
the same script on several workers does). K in BENCH_LEVELS (default "8,32");
BENCH_SECONDS (default 5) per level after a 1 s warm-up. Prints a markdown
table; writes JSON to argv[2] if given.
"""

import json
import logging
import multiprocessing
import os
import sys
import time
from urllib.parse import urlparse

import optuna
import psycopg2
import sqlalchemy

from optuna_sqlite import DIM, SAMPLERS, ask_tell_loop, run_level

LEVELS = [int(k) for k in os.environ.get("BENCH_LEVELS", "8,32").split(",")]


def process_worker(storage_url, sampler, measure_from, end, queue):
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    study = optuna.load_study(study_name="bench", storage=storage_url, sampler=SAMPLERS[sampler]())
    queue.put(ask_tell_loop(study, measure_from, end))


def run_processes(storage_url, sampler, k, seconds):
    """K processes, each with its own storage and sampler; returns (trials, errors)."""
    queue = multiprocessing.Queue()
    # Importing and connecting takes seconds per process on a loaded machine:
    # the window opens once every process had time to start.
    start = time.time() + 2.0 + 0.25 * k
    measure_from, end = start + 1.0, start + 1.0 + seconds
    procs = [multiprocessing.Process(target=process_worker, args=(storage_url, sampler, measure_from, end, queue))
             for _ in range(k)]
    for p in procs:
        p.start()
    results = [queue.get() for _ in procs]
    for p in procs:
        p.join()
    return sum(r[0] for r in results), [e for r in results for e in r[1]]


def fresh_database(admin_url, name):
    conn = psycopg2.connect(admin_url)
    conn.autocommit = True
    with conn.cursor() as cursor:
        cursor.execute(f"DROP DATABASE IF EXISTS {name}")
        cursor.execute(f"CREATE DATABASE {name}")
    conn.close()
    url = urlparse(admin_url)
    return f"postgresql+psycopg2://{url.netloc}/{name}"


def bench(admin_url, sampler, mode, seconds):
    rows = []
    for k in LEVELS:
        storage_url = fresh_database(admin_url, f"optuna_{sampler}_{mode}_{k}")
        storage = optuna.storages.RDBStorage(storage_url)
        study = optuna.create_study(study_name="bench", storage=storage, direction="maximize",
                                    sampler=SAMPLERS[sampler]())
        if mode == "threads":
            trials, errors = run_level(study, k, seconds)
        else:
            trials, errors = run_processes(storage_url, sampler, k, seconds)
        storage.engine.dispose()
        rows.append({"sampler": sampler, "mode": mode, "workers": k, "trials": trials,
                     "trials_per_s": trials / seconds, "errors": len(errors), "first_errors": errors[:3]})
    return rows


def main():
    # ERROR: CmaEsSampler warns for every parameter of the trials asked before
    # its search space is known (the first trials of each worker).
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    logging.getLogger("sqlalchemy").setLevel(logging.WARNING)
    admin_url = sys.argv[1]
    seconds = float(os.environ.get("BENCH_SECONDS", "5"))
    samplers = os.environ.get("BENCH_SAMPLERS", "random,cmaes").split(",")
    rows = []
    for sampler in samplers:
        for mode in ("threads", "processes"):
            rows += bench(admin_url, sampler.strip(), mode, seconds)
    print(f"Optuna {optuna.__version__} ask+tell on PostgreSQL (RDBStorage, SQLAlchemy {sqlalchemy.__version__}, "
          f"psycopg2 {psycopg2.__version__.split()[0]}), D={DIM}, {seconds} s per level after 1 s warm-up, "
          "a fresh database per level\n")
    print("| sampler | parallel | workers | trials/s | errors |")
    print("|---|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r['sampler']} | {r['mode']} | {r['workers']} | {r['trials_per_s']:.1f} | {r['errors']} |")
    for r in rows:
        for e in r["first_errors"]:
            print(f"error ({r['sampler']}, {r['mode']}, {r['workers']}): {e}")
    if len(sys.argv) > 2:
        with open(sys.argv[2], "w") as f:
            json.dump({"seconds": seconds, "dim": DIM, "optuna": optuna.__version__, "results": rows}, f, indent=2)


if __name__ == "__main__":
    main()
