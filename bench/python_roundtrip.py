"""Ask+tell throughput of Apprentice with K Python clients, the loop a robot runs.

Starts BENCH_INSTANCES (default 1) release servers (APPRENTICE_BIN, default
target/release/apprentice) on free loopback ports, all on one database:
BENCH_DB (a `postgres://` URL of an empty database) or, by default, a fresh
SQLite file. Creates the raw task of
benches/http_roundtrip.rs (D = 10, one context variable) and one run per
optimiser (BENCH_OPTIMIZERS, default "random,ccmaes"), or BENCH_RUNS (default
1) runs per optimiser; then for each K in BENCH_LEVELS (default "8") runs K
client processes, client i on instance i mod N (round robin) and on run
i mod BENCH_RUNS, each one keep-alive http.client connection looping
POST ask / POST tell (reward -sum(w^2)) for BENCH_SECONDS (default 5) after a
1 s warm-up. Server CPU is the sum over the instances; with BENCH_DB_PID (the
PostgreSQL postmaster's pid) the database's CPU (postmaster and its children)
is reported too. Prints a markdown table; writes JSON to argv[1] if given. The
Optuna peers are bench/optuna_sqlite.py (run by bench/roundtrip.sh) and
bench/optuna_postgres.py (run by bench/postgres.sh), in the same script.
"""

import http.client
import json
import multiprocessing
import os
import subprocess
import sys
import tempfile
import time
from urllib.parse import urlparse

DIM = 10


def post(conn, path, body):
    conn.request("POST", path, body=json.dumps(body), headers={"Content-Type": "application/json"})
    response = conn.getresponse()
    data = response.read()
    if response.status >= 300:
        raise RuntimeError(f"{path}: {response.status} {data[:200]!r}")
    return json.loads(data)


def client(base, run, start, seconds, queue):
    url = urlparse(base)
    conn = http.client.HTTPConnection(url.hostname, url.port)
    measure_from, end = start + 1.0, start + 1.0 + seconds
    trials, ask_ms, errors = 0, [], []
    while time.time() < end:
        try:
            t0 = time.perf_counter()
            trial = post(conn, f"/v1/runs/{run}/ask", {"context": [0.5]})
            t1 = time.perf_counter()
            reward = -sum(w * w for w in trial["weights"])
            post(conn, f"/v1/runs/{run}/trials/{trial['id']}/tell", {"reward": reward})
        except Exception as e:  # noqa: BLE001 - count and go on, like the Rust clients
            errors.append(f"{type(e).__name__}: {e}"[:200])
            conn.close()
            conn = http.client.HTTPConnection(url.hostname, url.port)
            continue
        if measure_from <= time.time() <= end:
            trials += 1
            ask_ms.append((t1 - t0) * 1e3)
    queue.put((trials, ask_ms, errors))


def percentile(values, p):
    values = sorted(values)
    return values[round((len(values) - 1) * p)] if values else float("nan")


def cpu_seconds(pid):
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def tree_cpu_seconds(root):
    """CPU seconds of process `root` and its live children (PostgreSQL's backends)."""
    total = cpu_seconds(root)
    for entry in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{entry}/stat") as f:
                if int(f.read().rsplit(")", 1)[1].split()[1]) == root:
                    total += cpu_seconds(int(entry))
        except (OSError, ValueError):
            continue  # not a process, or it exited meanwhile
    return total


def start_server(binary, directory, db, index):
    log = open(os.path.join(directory, f"server{index}.log"), "w")
    server = subprocess.Popen(
        [binary, "serve", "--bind", "127.0.0.1:0", "--db", db],
        stdout=subprocess.PIPE, stderr=log, text=True, env={**os.environ, "APPRENTICE_LOG": "warn"})
    for line in server.stdout:
        if line.startswith("apprentice listening on "):
            return server, line.split()[-1]
    raise RuntimeError(f"server did not start: {open(log.name).read()[:500]}")


def main():
    binary = os.environ.get("APPRENTICE_BIN", "target/release/apprentice")
    seconds = float(os.environ.get("BENCH_SECONDS", "5"))
    levels = [int(k) for k in os.environ.get("BENCH_LEVELS", "8").split(",")]
    optimizers = os.environ.get("BENCH_OPTIMIZERS", "random,ccmaes").split(",")
    instances = int(os.environ.get("BENCH_INSTANCES", "1"))
    runs_per_optimizer = int(os.environ.get("BENCH_RUNS", "1"))
    db_pid = int(os.environ["BENCH_DB_PID"]) if os.environ.get("BENCH_DB_PID") else None
    rows = []
    with tempfile.TemporaryDirectory() as directory:
        db = os.environ.get("BENCH_DB") or os.path.join(directory, "bench.db")
        servers, bases = [], []
        try:
            for index in range(instances):
                server, base = start_server(binary, directory, db, index)
                servers.append(server)
                bases.append(base)
            url = urlparse(bases[0])
            conn = http.client.HTTPConnection(url.hostname, url.port)
            task = post(conn, "/v1/tasks", {
                "name": "bench", "context": [{"name": "s", "lower": 0.0, "upper": 1.0}],
                "encoding": {"kind": "raw", "dim": DIM},
                "bounds": {"lower": [-1.0] * DIM, "upper": [1.0] * DIM}})
            for optimizer in optimizers:
                runs = [post(conn, f"/v1/tasks/{task['id']}/runs",
                             {"optimizer": {"kind": optimizer.strip()}, "seed": 1 + r})["id"]
                        for r in range(runs_per_optimizer)]
                for k in levels:
                    queue = multiprocessing.Queue()
                    start = time.time() + 0.5
                    procs = [multiprocessing.Process(target=client,
                                                     args=(bases[i % instances], runs[i % len(runs)], start, seconds,
                                                           queue))
                             for i in range(k)]
                    for p in procs:
                        p.start()
                    time.sleep(max(0.0, start + 1.0 - time.time()))
                    servers_cpu = lambda: sum(cpu_seconds(s.pid) for s in servers)
                    db_cpu = lambda: tree_cpu_seconds(db_pid) if db_pid else 0.0
                    cpu0, db0, wall0 = servers_cpu(), db_cpu(), time.time()
                    results = [queue.get() for _ in procs]
                    wall = time.time() - wall0
                    server_cpu = 100 * (servers_cpu() - cpu0) / wall
                    db_cpu_percent = 100 * (db_cpu() - db0) / wall
                    for p in procs:
                        p.join()
                    trials = sum(r[0] for r in results)
                    asks = [ms for r in results for ms in r[1]]
                    errors = [e for r in results for e in r[2]]
                    rows.append({"optimizer": optimizer.strip(), "instances": instances,
                                 "runs": len(runs), "clients": k, "trials": trials,
                                 "trials_per_s": trials / seconds, "ask_p50_ms": percentile(asks, 0.5),
                                 "ask_p99_ms": percentile(asks, 0.99), "errors": len(errors),
                                 "first_errors": errors[:3], "server_cpu_percent": server_cpu,
                                 "server_cpu_ms_per_trial": 1e3 * server_cpu / 100 * wall / max(trials, 1),
                                 "db_cpu_percent": db_cpu_percent,
                                 "db_cpu_ms_per_trial": 1e3 * db_cpu_percent / 100 * wall / max(trials, 1)})
        finally:
            for server in servers:
                server.terminate()
            for server in servers:
                server.wait(timeout=60)
    backend = "PostgreSQL" if db.startswith("postgres") else "SQLite"
    print(f"Apprentice ask+tell, K Python clients (processes, http.client keep-alive), D={DIM}, "
          f"{seconds} s per level after 1 s warm-up; {instances} x server {binary} on {backend}\n")
    print("| optimizer | instances | runs | clients | trials/s | ask p50 ms | ask p99 ms | errors | server CPU % "
          "| server CPU ms/trial | database CPU ms/trial |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['optimizer']} | {r['instances']} | {r['runs']} | {r['clients']} | {r['trials_per_s']:.0f} | "
              f"{r['ask_p50_ms']:.2f} | {r['ask_p99_ms']:.2f} | {r['errors']} | {r['server_cpu_percent']:.0f} | "
              f"{r['server_cpu_ms_per_trial']:.3f} | {r['db_cpu_ms_per_trial']:.3f} |")
        for e in r["first_errors"]:
            print(f"error ({r['optimizer']}, {r['clients']} clients): {e}")
    if len(sys.argv) > 1:
        with open(sys.argv[1], "w") as f:
            json.dump({"seconds": seconds, "dim": DIM, "results": rows}, f, indent=2)


if __name__ == "__main__":
    main()
