"""Dashboard page latency at a large run, next to the JSON API's reads.

Populates a `random` run on a 10-parameter raw task with UI_BENCH_TRIALS
(default 100000) ask+tell trials through the HTTP API (UI_BENCH_CLIENTS
keep-alive clients, default 8; every 10th tell carries a success flag, one
trial in 1000 is failed, 20 are left leased), then times each page and each
UI JSON read UI_BENCH_REPS times (default 20) from one client, and the
public API's run summary and trial page as the peer, printing median and p95
in milliseconds and each page's ratio to the API's run summary.

    python3 bench/ui_pages.py BASE_URL      # bench/ui_pages.sh starts the server
"""

import http.client
import json
import os
import statistics
import sys
import threading
import time
import urllib.parse

BASE = sys.argv[1]
TRIALS = int(os.environ.get("UI_BENCH_TRIALS", "100000"))
CLIENTS = int(os.environ.get("UI_BENCH_CLIENTS", "8"))
REPS = int(os.environ.get("UI_BENCH_REPS", "20"))
HOST = urllib.parse.urlparse(BASE).netloc


class Client:
    def __init__(self):
        self.conn = http.client.HTTPConnection(HOST, timeout=120)

    def call(self, method, path, body=None):
        headers = {"content-type": "application/json"} if body is not None else {}
        self.conn.request(method, path, json.dumps(body) if body is not None else None, headers)
        response = self.conn.getresponse()
        data = response.read()
        if response.status >= 300:
            raise RuntimeError(f"{method} {path}: {response.status} {data[:200]!r}")
        return data


def populate():
    client = Client()
    task = json.loads(client.call("POST", "/v1/tasks", {
        "name": "bench", "context": [{"name": "s", "lower": 0.0, "upper": 1.0}],
        "encoding": {"kind": "raw", "dim": 10},
        "bounds": {"lower": [-5.0] * 10, "upper": [5.0] * 10}}))["id"]
    run = json.loads(client.call("POST", f"/v1/tasks/{task}/runs",
                                 {"optimizer": {"kind": "random"}, "seed": 1}))["id"]
    counter = iter(range(TRIALS))
    lock = threading.Lock()

    def work():
        c = Client()
        while True:
            with lock:
                i = next(counter, None)
            if i is None:
                return
            context = [(i % 97) / 97]
            trial = json.loads(c.call("POST", f"/v1/runs/{run}/ask", {"context": context, "worker": f"w{i % CLIENTS}"}))
            if i % 1000 == 999:
                c.call("POST", f"/v1/runs/{run}/trials/{trial['id']}/fail", {"reason": "bench"})
                continue
            reward = -sum(w * w for w in trial["weights"])
            body = {"reward": reward}
            if i % 10 == 0:
                body["success"] = reward > -50
            c.call("POST", f"/v1/runs/{run}/trials/{trial['id']}/tell", body)

    started = time.monotonic()
    threads = [threading.Thread(target=work) for _ in range(CLIENTS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for _ in range(20):
        client.call("POST", f"/v1/runs/{run}/ask", {"context": [0.5], "worker": "idle"})
    print(f"populated run {run} with {TRIALS} trials in {time.monotonic() - started:.0f} s")
    return task, run


def timed(client, path, reps):
    times, size = [], 0
    for _ in range(reps):
        t0 = time.perf_counter()
        size = len(client.call("GET", path))
        times.append((time.perf_counter() - t0) * 1000)
    times.sort()
    return statistics.median(times), times[min(len(times) - 1, int(0.95 * len(times)))], size


def main():
    task, run = populate()
    client = Client()
    live = json.loads(client.call("GET", f"/ui/api/runs/{run}/live"))
    cursor = live["curve"]["cursor"]
    while live["curve"]["more"]:
        live = json.loads(client.call("GET", f"/ui/api/runs/{run}/live?cursor={urllib.parse.quote(cursor)}"))
        cursor = live["curve"]["cursor"]
    trials = json.loads(client.call("GET", f"/v1/runs/{run}/trials?state=completed&limit=1&after={TRIALS // 2}"))
    middle = trials["items"][0]["id"]
    rows = [
        ("peer: GET /v1/runs/{id} (run summary)", f"/v1/runs/{run}"),
        ("peer: GET /v1/runs/{id}/trials?limit=50", f"/v1/runs/{run}/trials?limit=50"),
        ("/ui (tasks)", "/ui"),
        ("/ui/runs (run overview)", "/ui/runs"),
        ("/ui/tasks/{id}", f"/ui/tasks/{task}"),
        ("/ui/runs/{id} (run page)", f"/ui/runs/{run}"),
        ("/ui/runs/{id}?state=completed&after=mid", f"/ui/runs/{run}?state=completed&after={middle}"),
        ("/ui/api/runs/{id}/live at the end (a poll)", f"/ui/api/runs/{run}/live?cursor={urllib.parse.quote(cursor)}"),
        ("/ui/api/runs/{id}/live from the start (first chunk)", f"/ui/api/runs/{run}/live"),
        ("/ui/api/runs/{id}/telemetry", f"/ui/api/runs/{run}/telemetry"),
        ("/ui/runs/{id}/trials.csv (every trial)", f"/ui/runs/{run}/trials.csv"),
    ]
    results = [(label, *timed(client, path, REPS if "csv" not in path else max(3, REPS // 5))) for label, path in rows]
    peer = results[0][1]
    print(f"\n{TRIALS} trials, {REPS} requests each (CSV: {max(3, REPS // 5)})")
    print(f"{'request':52} {'median ms':>10} {'p95 ms':>9} {'bytes':>11} {'× summary':>10}")
    for label, median, p95, size in results:
        print(f"{label:52} {median:10.1f} {p95:9.1f} {size:11d} {median / peer:10.1f}")


if __name__ == "__main__":
    main()
