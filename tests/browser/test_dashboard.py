"""The dashboard in a real browser: Debian's Chromium driven by Playwright.

Starts the real server (APPRENTICE_BIN) on a fresh database on a free port,
creates a task, demonstrations, a latent model and runs through the HTTP API,
and checks that the pages show what the database holds (read with sqlite3
from the file), that a tell made through the API appears without a reload and
without resetting the curve's zoom, that the trial filter and the CSV download
work, and that sign-in is enforced once a token exists. Screenshots of every
page go to the test's temporary directory (and to SCREENSHOTS, if set).

Run it with scripts/browser_test.sh, which makes the venv and builds the server.
"""

import json
import math
import os
import sqlite3
import subprocess
import sys
import tempfile
import time
import urllib.request

from playwright.sync_api import expect, sync_playwright

BIN = os.environ["APPRENTICE_BIN"]
CHROMIUM = os.environ.get("CHROMIUM", "/usr/bin/chromium")
TIMEOUT_MS = 15_000


class Server:
    """`apprentice serve` on 127.0.0.1:0 with a database in `directory`."""

    def __init__(self, directory):
        self.db = os.path.join(directory, "apprentice.db")
        self.log = open(os.path.join(directory, "server.log"), "w")
        self.process = subprocess.Popen(
            [BIN, "serve", "--bind", "127.0.0.1:0", "--db", self.db, "--auth-cache-ms", "0"],
            stdout=subprocess.PIPE,
            stderr=self.log,
            text=True,
            env={**os.environ, "APPRENTICE_LOG": "info"},
        )
        for line in self.process.stdout:
            if line.startswith("apprentice listening on "):
                self.base = line.split()[-1]
                break
        else:
            raise RuntimeError("the server did not start; see server.log")
        self.token = None

    def call(self, method, path, body=None):
        request = urllib.request.Request(self.base + path, method=method)
        if body is not None:
            request.data = json.dumps(body).encode()
            request.add_header("content-type", "application/json")
        if self.token:
            request.add_header("authorization", f"Bearer {self.token}")
        with urllib.request.urlopen(request) as response:
            return json.load(response)

    def query(self, sql, *args):
        """One row of `sql` on the database file, opened read-only."""
        with sqlite3.connect(f"file:{self.db}?mode=ro", uri=True) as conn:
            return conn.execute(sql, args).fetchone()

    def stop(self):
        self.process.terminate()
        self.process.wait(timeout=30)
        self.log.close()


def fmt(x):
    """The dashboard's number format (html::number, dashboard.js fmt)."""
    if x != 0 and (abs(x) >= 1e6 or abs(x) < 1e-3):
        mantissa, exponent = f"{x:.4e}".split("e")
        return f"{mantissa}e{int(exponent)}"
    text = f"{x:.6f}".rstrip("0").rstrip(".")
    return "0" if text == "-0" else text


def populate(server):
    """A task with 12 demonstrations, a PCA model, a C-REPS run with 40 tells,
    a failed trial and a lease in flight, and a random run in the model's
    latent space; returns (task, creps run, latent run, model, leased trial)."""
    task = server.call("POST", "/v1/tasks", {
        "name": "reach",
        "context": [{"name": "goal_y", "lower": 0.0, "upper": 1.0}],
        "trajectory": {"dof": 2, "steps": 20, "dt": 0.05},
        "encoding": {"kind": "promp", "basis": 5},
    })["id"]
    demonstrations = []
    for k in range(12):
        g = k / 11
        style = (k * 7 % 5) / 5  # a second way the demonstrations differ
        trajectory = [[(1 - math.cos(math.pi * j / 19)) / 2 * g,
                       math.sin(math.pi * j / 19) * (1 - g) + 0.3 * style * math.sin(2 * math.pi * j / 19)]
                      for j in range(20)]
        demonstrations.append({"context": [g], "trajectory": trajectory})
    server.call("POST", f"/v1/tasks/{task}/demonstrations", {"demonstrations": demonstrations})
    model = server.call("POST", f"/v1/tasks/{task}/models", {"kind": "pca", "latent_dim": 2})["id"]
    run = server.call("POST", f"/v1/tasks/{task}/runs",
                      {"optimizer": {"kind": "creps", "samples_per_update": 10}, "seed": 5})["id"]
    for i in range(40):
        context = [(i * 37 % 40) / 40]
        trial = server.call("POST", f"/v1/runs/{run}/ask", {"context": context, "worker": "sim-1"})
        reward = -sum((w - context[0]) ** 2 for w in trial["weights"]) - 0.05
        server.call("POST", f"/v1/runs/{run}/trials/{trial['id']}/tell",
                    {"reward": reward, "success": reward > -3})
    failed = server.call("POST", f"/v1/runs/{run}/ask", {"context": [0.5]})
    server.call("POST", f"/v1/runs/{run}/trials/{failed['id']}/fail", {"reason": "gripper slipped"})
    leased = server.call("POST", f"/v1/runs/{run}/ask", {"context": [0.5], "worker": "sim-2"})["id"]
    # The model fits in the background: poll its status until ready, with a deadline.
    deadline = time.monotonic() + 60
    while server.call("GET", f"/v1/tasks/{task}/models/{model}")["status"] != "ready":
        assert time.monotonic() < deadline, "the model did not become ready"
        time.sleep(0.05)
    latent_run = server.call("POST", f"/v1/tasks/{task}/runs", {
        "optimizer": {"kind": "random"}, "space": {"kind": "latent", "model_id": model}, "seed": 2})["id"]
    for i in range(15):
        trial = server.call("POST", f"/v1/runs/{latent_run}/ask", {"context": [i / 15]})
        server.call("POST", f"/v1/runs/{latent_run}/trials/{trial['id']}/tell",
                    {"reward": -sum(z * z for z in trial["latent"])})
    return task, run, latent_run, model, leased


def text(page, selector):
    return page.locator(selector).inner_text().strip()


def main():
    directory = tempfile.mkdtemp(prefix="apprentice-browser-")
    shots = os.path.join(directory, "screenshots")
    os.makedirs(shots)
    if os.environ.get("SCREENSHOTS"):
        os.makedirs(os.environ["SCREENSHOTS"], exist_ok=True)
    server = Server(directory)
    failures = []
    try:
        task, run, latent_run, model, leased = populate(server)
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(
                executable_path=CHROMIUM,
                args=["--no-sandbox", "--headless", "--disable-background-networking"],
            )
            context = browser.new_context(viewport={"width": 1200, "height": 900}, accept_downloads=True)
            context.set_default_timeout(TIMEOUT_MS)
            page = context.new_page()
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))

            def shot(name):
                page.screenshot(path=os.path.join(shots, f"{name}.png"), full_page=True)
                if os.environ.get("SCREENSHOTS"):  # the docs' copy: the first screenful
                    page.screenshot(path=os.path.join(os.environ["SCREENSHOTS"], f"{name}.png"))

            # Tasks: the counts of the database.
            page.goto(server.base + "/ui")
            expect(page.locator("#auth")).to_contain_text("authentication is off")
            (demos,) = server.query("SELECT count(*) FROM demonstrations WHERE task_id = ?", task)
            (runs,) = server.query("SELECT count(*) FROM runs WHERE task_id = ?", task)
            row = page.locator("#tasks tbody tr").first
            assert text(page, "#tasks tbody tr:first-child .demonstrations") == str(demos)
            assert text(page, "#tasks tbody tr:first-child .runs") == str(runs)
            assert row.locator(".models").inner_text() == "1"
            shot("tasks")

            # Task: every demonstration is a series of the plot.
            page.goto(f"{server.base}/ui/tasks/{task}")
            assert text(page, "#demo-count") == str(demos)
            expect(page.locator("#demo-plot .uplot")).to_have_count(1)
            # One series per demonstration (and the time axis), each the stored trajectory.
            series = page.evaluate("() => apprenticeCharts['demo-plot'].data")
            assert len(series) == demos + 1, len(series)
            (first,) = server.query(
                "SELECT trajectory_json FROM demonstrations WHERE task_id = ? ORDER BY id LIMIT 1", task)
            assert series[1] == [row[0] for row in json.loads(first)]
            shot("task")

            # Run: summary, curve and best reward equal the database.
            page.goto(f"{server.base}/ui/runs/{run}")
            (completed, best) = server.query(
                "SELECT count(*), max(reward) FROM trials WHERE run_id = ? AND state = 'completed'", run)
            expect(page.locator("#curve-points")).to_have_text(f" {completed} tells plotted")
            assert text(page, "#count-completed") == str(completed)
            assert text(page, "#best-reward") == fmt(best), (text(page, "#best-reward"), best)
            (failed,) = server.query("SELECT count(*) FROM trials WHERE run_id = ? AND state = 'failed'", run)
            assert text(page, "#count-failed") == str(failed)
            curve = page.evaluate("() => apprenticeCharts.curve.data")
            rewards = [r for (r,) in sqlite3.connect(f"file:{server.db}?mode=ro", uri=True).execute(
                "SELECT reward FROM trials WHERE run_id = ? AND state = 'completed' ORDER BY completed_at, id", (run,))]
            assert curve[1] == rewards, "the curve's points are not the stored rewards"
            assert curve[2][-1] == best, "best so far ends elsewhere than the best reward"
            expect(page.locator("#telemetry .small-chart").first).to_be_visible()
            expect(page.locator("#policy .uplot")).to_have_count(1)
            expect(page.locator("#leases tbody")).to_contain_text("sim-2")
            shot("run")

            # Zoom into the curve, then tell the leased trial through the API: the
            # page shows the new tell without a reload and keeps the zoom.
            page.evaluate("() => { window.notReloaded = true; }")
            over = page.locator("#curve .u-over").bounding_box()
            page.mouse.move(over["x"] + over["width"] * 0.2, over["y"] + 20)
            page.mouse.down()
            page.mouse.move(over["x"] + over["width"] * 0.5, over["y"] + 40, steps=5)
            page.mouse.up()
            zoom = page.evaluate("() => [apprenticeCharts.curve.scales.x.min, apprenticeCharts.curve.scales.x.max]")
            assert zoom[1] - zoom[0] < completed * 0.6, f"the drag did not zoom: {zoom}"
            server.call("POST", f"/v1/runs/{run}/trials/{leased}/tell", {"reward": 1.5, "success": True})
            expect(page.locator("#count-completed")).to_have_text(str(completed + 1))
            expect(page.locator("#curve-points")).to_have_text(f" {completed + 1} tells plotted")
            expect(page.locator("#best-reward")).to_have_text(fmt(1.5))
            expect(page.locator("#lease-count")).to_have_text("0")
            assert page.evaluate("() => window.notReloaded === true"), "the page reloaded"
            after = page.evaluate("() => [apprenticeCharts.curve.scales.x.min, apprenticeCharts.curve.scales.x.max]")
            assert after == zoom, f"the zoom was reset: {zoom} -> {after}"
            assert page.evaluate("() => apprenticeCharts.curve.data[1].at(-1)") == 1.5

            # The state filter and paging.
            page.select_option("#state-filter", "failed")
            page.click("#trial-filter button")
            expect(page).to_have_url(f"{server.base}/ui/runs/{run}?state=failed")
            expect(page.locator("#trials tbody tr")).to_have_count(failed)
            expect(page.locator("#trials tbody")).to_contain_text("failed")
            page.select_option("#state-filter", "")
            page.click("#trial-filter button")
            (total,) = server.query("SELECT count(*) FROM trials WHERE run_id = ?", run)
            expect(page.locator("#trials tbody tr")).to_have_count(min(total, 50))

            # CSV download: every trial, the stored rewards.
            with page.expect_download() as download:
                page.click("#csv")
            path = os.path.join(directory, "trials.csv")
            download.value.save_as(path)
            lines = open(path).read().splitlines()
            assert len(lines) == 1 + total, (len(lines), total)
            stored = {i: r for i, r in sqlite3.connect(f"file:{server.db}?mode=ro", uri=True).execute(
                "SELECT id, reward FROM trials WHERE run_id = ?", (run,))}
            for line in lines[1:]:
                cells = line.split(",")
                reward = float(cells[5]) if cells[5] else None
                assert reward == stored[int(cells[0])], line

            # Runs list and its live counts.
            page.goto(server.base + "/ui/runs")
            expect(page.locator(f'[data-run="{run}"][data-field="completed"]')).to_have_text(str(completed + 1))
            # A tell through the API reaches the open list by its polling.
            latent_completed = server.query(
                "SELECT count(*) FROM trials WHERE run_id = ? AND state = 'completed'", latent_run)[0]
            extra = server.call("POST", f"/v1/runs/{latent_run}/ask", {"context": [0.5]})
            server.call("POST", f"/v1/runs/{latent_run}/trials/{extra['id']}/tell", {"reward": -1.0})
            expect(page.locator(f'[data-run="{latent_run}"][data-field="completed"]')).to_have_text(
                str(latent_completed + 1))
            shot("runs")

            # Model: ready, latent points drawn, a latent run's trials overlaid.
            page.goto(f"{server.base}/ui/tasks/{task}/models/{model}")
            expect(page.locator("#model-status")).to_have_text("ready")
            expect(page.locator("#relevance tbody tr")).to_have_count(2)
            drawn = """() => { const c = document.getElementById('latent').getContext('2d');
                           const d = c.getImageData(0, 0, 640, 420).data; let n = 0;
                           for (let i = 0; i < d.length; i += 4) if (d[i + 3] > 0) n++; return n; }"""
            page.wait_for_function(f"() => ({drawn})() > 0")
            demonstrations_only = page.evaluate(drawn)
            page.select_option("#latent-run", str(latent_run))
            # The overlay adds the run's trials (squares) to the demonstrations' points.
            page.wait_for_function(f"() => ({drawn})() > {demonstrations_only}")
            shot("model")

            # Compare: pick both runs on the task page.
            page.goto(f"{server.base}/ui/tasks/{task}")
            for pick in page.locator(".compare-pick").all():
                pick.check()
            page.click("#compare")
            expect(page.locator("#compare tbody tr")).to_have_count(2)
            expect(page.locator("#compare-plot .uplot")).to_have_count(1)
            shot("compare")
            assert not errors, f"script errors: {errors}"

            # Auth: one worker token switches sign-in on.
            created = subprocess.run(
                [BIN, "token", "create", "--db", server.db, "--role", "worker"],
                capture_output=True, text=True, check=True)
            token = created.stdout.strip()
            fresh = browser.new_context(viewport={"width": 1200, "height": 700})
            fresh.set_default_timeout(TIMEOUT_MS)
            page = fresh.new_page()
            page.goto(f"{server.base}/ui/runs/{run}")
            expect(page).to_have_url(server.base + "/ui/login")
            shot("login")
            page.fill("#token", token + "x")
            page.click("#sign-in")
            expect(page.locator("#login-error")).to_contain_text("unknown or revoked token")
            page.fill("#token", token)
            page.click("#sign-in")
            expect(page).to_have_url(server.base + "/ui")
            expect(page.locator("#auth")).to_contain_text("signed in with worker token")
            cookie = next(c for c in fresh.cookies() if c["name"] == "apprentice_session")
            assert cookie["httpOnly"] and cookie["sameSite"] == "Strict", cookie
            assert token not in cookie["value"]
            assert page.evaluate("() => document.cookie") == "", "the session cookie is readable by scripts"
            page.goto(f"{server.base}/ui/runs/{run}")
            expect(page.locator("#count-completed")).to_have_text(str(completed + 1))
            # Worker tokens see everything and change nothing: there is no form but logout.
            assert page.locator("form[method=post]").count() == 1
            page.click("header form button")
            expect(page).to_have_url(server.base + "/ui/login")
            with open(os.path.join(directory, "server.log")) as log:
                assert token[4:] not in log.read(), "the token reached the log"
            browser.close()
    except Exception as error:  # report, keep the directory for a look
        failures.append(error)
        raise
    finally:
        server.stop()
        print(f"browser suite: {'FAILED' if failures else 'passed'}; screenshots in {shots}")


if __name__ == "__main__":
    main()
    sys.exit(0)
