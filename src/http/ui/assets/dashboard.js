// The dashboard's charts and live updates. Reads the page's data from
// <script id="page-data" type="application/json">, draws with uPlot, and polls
// the UI-only JSON routes under /ui/api/ (cookies of the session ride along).
"use strict";

(function () {
  const data = JSON.parse(document.getElementById("page-data").textContent);
  const POLL_MS = 2000;

  // Same rule as the server's html::number: 6 decimals trimmed, exponent when tiny or huge.
  function fmt(x) {
    if (x === null || x === undefined || Number.isNaN(x)) return "—";
    if (x !== 0 && (Math.abs(x) >= 1e6 || Math.abs(x) < 1e-3)) {
      return x.toExponential(4).replace("e+", "e");
    }
    let text = x.toFixed(6).replace(/0+$/, "").replace(/\.$/, "");
    return text === "-0" ? "0" : text;
  }

  async function getJson(url) {
    const response = await fetch(url, { credentials: "same-origin", headers: { Accept: "application/json" } });
    if (response.status === 401) {
      location.href = "/ui/login";
      throw new Error("signed out");
    }
    const body = await response.json();
    if (!response.ok) throw new Error(body.detail || response.statusText);
    return body;
  }

  function setText(id, text) {
    const el = document.getElementById(id);
    if (el && el.textContent !== String(text)) el.textContent = text;
  }

  // Colour of t in [0, 1]: blue (0) to red (1).
  function colour(t, alpha) {
    const hue = 240 * (1 - Math.min(1, Math.max(0, t)));
    return `hsla(${hue}, 80%, 45%, ${alpha === undefined ? 0.8 : alpha})`;
  }

  function contextShare(task, context) {
    if (!task.context.length || !context.length) return 0.5;
    const dim = task.context[0];
    return dim.upper > dim.lower ? (context[0] - dim.lower) / (dim.upper - dim.lower) : 0.5;
  }

  function width(el) {
    return Math.max(320, Math.min(1100, el.clientWidth || 900));
  }

  const negLog = (r) => (r < 0 ? -Math.log10(-r) : null);

  function bestSoFar(rewards) {
    const best = new Array(rewards.length);
    let top = -Infinity;
    for (let i = 0; i < rewards.length; i++) {
      if (rewards[i] > top) top = rewards[i];
      best[i] = top;
    }
    return best;
  }

  // Every chart by its element's id, for the browser tests (and the curious).
  window.apprenticeCharts = {};

  function lineChart(el, title, xLabel, series, columns, opts) {
    el.textContent = "";
    return (window.apprenticeCharts[el.id] = new uPlot(
      Object.assign(
        {
          title: title,
          width: width(el),
          height: 280,
          scales: { x: { time: false } },
          axes: [{ label: xLabel }, { label: "" }],
          series: [{ label: xLabel }].concat(series),
        },
        opts || {}
      ),
      columns,
      el
    ));
  }

  // ---- runs list: refresh counts ----
  function runsPage() {
    setInterval(async () => {
      const runs = await getJson("/ui/api/runs");
      for (const run of runs) {
        for (const field of ["state", "generation", "leased", "completed", "failed", "expired"]) {
          const el = document.querySelector(`[data-run="${run.id}"][data-field="${field}"]`);
          if (el) el.textContent = run[field];
        }
        const best = document.querySelector(`[data-run="${run.id}"][data-field="best"]`);
        if (best) best.textContent = run.best === null ? "—" : run.best;
      }
    }, POLL_MS);
  }

  // ---- task: demonstrations coloured by context ----
  function taskPage() {
    const task = data.task;
    const demos = data.demonstrations; // the server sends the first 200
    const el = document.getElementById("demo-plot");
    const select = document.getElementById("demo-dof");
    if (!demos.length) {
      el.textContent = "no demonstrations";
      select.parentElement.hidden = true;
      return;
    }
    const dof = task.trajectory ? task.trajectory.dof : 0;
    if (dof) {
      for (let d = 0; d < dof; d++) select.add(new Option(`dof ${d + 1}`, d));
    } else {
      select.parentElement.hidden = true;
    }
    function draw() {
      const d = Number(select.value || 0);
      let xs, rows, xLabel;
      if (dof && demos[0].trajectory) {
        const steps = demos[0].trajectory.length;
        xs = Array.from({ length: steps }, (_, i) => i * task.trajectory.dt);
        rows = demos.map((m) => m.trajectory.map((row) => row[d]));
        xLabel = "time (s)";
      } else {
        xs = demos[0].weights.map((_, i) => i + 1);
        rows = demos.map((m) => m.weights);
        xLabel = "weight index";
      }
      const series = demos.map((m) => ({
        label: `demo ${m.id}`,
        stroke: colour(contextShare(task, m.context)),
        width: 1.5,
        points: { show: false },
      }));
      lineChart(el, dof ? `demonstrations, dof ${d + 1}` : "demonstration weights", xLabel, series, [xs].concat(rows), {
        legend: { show: false },
      });
    }
    select.addEventListener("change", draw);
    draw();
    if (data.demonstrations.length > demos.length) {
      el.insertAdjacentText("afterend", `showing the first ${demos.length} of ${data.demonstrations.length}`);
    }
  }

  // ---- run: live curve, success rate, telemetry, policy, leases ----
  function runPage() {
    const runId = data.run_id;
    const curve = { number: [], reward: [], success: [], cursor: "" };
    let curveChart = null;
    let successChart = null;
    let zoomed = false;
    let generation = null;
    const neglog = document.getElementById("neglog");

    function curveColumns() {
      const xs = curve.reward.map((_, i) => i + 1);
      const best = bestSoFar(curve.reward);
      if (neglog.checked) return [xs, curve.reward.map(negLog), best.map(negLog)];
      return [xs, curve.reward.slice(), best];
    }

    function drawCurve() {
      const el = document.getElementById("curve");
      const columns = curveColumns();
      setText("curve-points", ` ${curve.reward.length} tells plotted`);
      if (curveChart) {
        curveChart.setData(columns, !zoomed);
        return;
      }
      curveChart = lineChart(
        el,
        "reward per tell",
        "tell",
        [
          { label: "reward", stroke: "rgba(60,110,200,0.9)", paths: () => null, points: { show: true, size: 3, fill: "rgba(60,110,200,0.6)" } },
          { label: "best so far", stroke: "#d2452a", width: 2, points: { show: false } },
        ],
        columns,
        { hooks: { setSelect: [(u) => { if (u.select.width > 0) zoomed = true; }] } }
      );
      curveChart.over.addEventListener("dblclick", () => { zoomed = false; });
    }

    function drawSuccess() {
      const el = document.getElementById("success");
      const told = curve.success.filter((s) => s !== null).length;
      if (!told) {
        el.textContent = "no tell carried a success flag";
        successChart = null;
        return;
      }
      const n = curve.success.length;
      const bin = Math.max(5, Math.ceil(n / 30));
      const xs = [], rates = [];
      for (let start = 0; start < n; start += bin) {
        const slice = curve.success.slice(start, start + bin).filter((s) => s !== null);
        xs.push(start + 1);
        rates.push(slice.length ? slice.filter((s) => s).length / slice.length : null);
      }
      if (successChart) {
        successChart.setData([xs, rates]);
        return;
      }
      successChart = lineChart(el, `success rate per bin of ${bin} tells`, "first tell of the bin", [
        { label: "success rate", stroke: "#2a8d4a", fill: "rgba(42,141,74,0.25)", paths: uPlot.paths.bars({ size: [0.9], align: 1 }), points: { show: false } },
      ], [xs, rates], { scales: { x: { time: false }, y: { range: [0, 1] } } });
    }

    function updateSummary(summary) {
      setText("run-state", summary.state);
      setText("run-generation", summary.generation);
      for (const state of ["completed", "leased", "failed", "expired"]) setText(`count-${state}`, summary.trials[state]);
      setText("lease-count", summary.trials.leased);
      setText("late-tells", summary.late_tells);
      setText("best-reward", fmt(summary.best_reward));
      setText("success-rate", fmt(summary.success_rate));
      if (generation !== summary.generation) {
        generation = summary.generation;
        loadTelemetry();
      }
    }

    function updateLeases(leases) {
      const body = document.querySelector("#leases tbody");
      body.textContent = "";
      if (!leases.length) {
        const row = body.insertRow();
        const cell = row.insertCell();
        cell.colSpan = 5;
        cell.className = "empty";
        cell.textContent = "none";
        return;
      }
      for (const lease of leases) {
        const row = body.insertRow();
        for (const value of [lease.id, lease.number, lease.worker || "", lease.generation, lease.lease_expires_at]) {
          row.insertCell().textContent = value;
        }
      }
    }

    // One poll at a time: an overlapping one would read from the same cursor
    // and append the same tells twice.
    let polling = false;
    async function poll() {
      if (polling) return;
      polling = true;
      try {
        await readOn();
      } finally {
        polling = false;
      }
    }

    async function readOn() {
      let more = true;
      while (more) {
        const live = await getJson(`/ui/api/runs/${runId}/live?cursor=${encodeURIComponent(curve.cursor)}`);
        const c = live.curve;
        curve.number.push(...c.number);
        curve.reward.push(...c.reward);
        curve.success.push(...c.success);
        curve.cursor = c.cursor;
        more = c.more;
        updateSummary(live.summary);
        updateLeases(live.leases);
        if (c.reward.length || !curveChart) {
          drawCurve();
          drawSuccess();
        }
      }
    }

    async function loadTelemetry() {
      const el = document.getElementById("telemetry");
      const history = await getJson(`/ui/api/runs/${runId}/telemetry`);
      const names = Object.keys(history.series);
      el.textContent = "";
      if (!names.length) {
        el.textContent = `${data.optimizer} reports no telemetry yet`;
        return;
      }
      for (const name of names.slice(0, 24)) {
        const box = document.createElement("div");
        box.className = "small-chart";
        box.dataset.series = name;
        el.appendChild(box);
        new uPlot({
          title: name,
          width: 340,
          height: 180,
          scales: { x: { time: false } },
          legend: { show: false },
          series: [{ label: "generation" }, { label: name, stroke: "#7b3fb3", width: 1.5, points: { show: history.generation.length < 60 } }],
        }, [history.generation, history.series[name]], box);
      }
    }

    function policyControls() {
      const controls = document.getElementById("policy-controls");
      const task = data.task;
      const inputs = task.context.map((dim, i) => {
        const label = document.createElement("label");
        label.textContent = `${dim.name} `;
        const input = document.createElement("input");
        input.type = "range";
        input.min = dim.lower;
        input.max = dim.upper;
        input.step = (dim.upper - dim.lower) / 100 || 1;
        input.value = (dim.lower + dim.upper) / 2;
        input.id = `context-${i}`;
        const value = document.createElement("output");
        value.textContent = fmt(Number(input.value));
        input.addEventListener("input", () => {
          value.textContent = fmt(Number(input.value));
          schedule();
        });
        label.append(input, value);
        controls.appendChild(label);
        return input;
      });
      let timer = null;
      function schedule() {
        clearTimeout(timer);
        timer = setTimeout(draw, 150);
      }
      async function draw() {
        const context = inputs.map((i) => i.value).join(",");
        const el = document.getElementById("policy");
        let policy;
        try {
          policy = await getJson(`/ui/api/runs/${runId}/policy?context=${encodeURIComponent(context)}`);
        } catch (e) {
          setText("policy-info", `no policy yet: ${e.message}`);
          return;
        }
        const facts = [];
        if (policy.predicted_reward !== undefined) facts.push(`predicted reward ${fmt(policy.predicted_reward)} ± ${fmt(policy.predicted_std)}`);
        if (policy.observed_reward !== undefined) facts.push(`trial ${policy.trial_id}, observed reward ${fmt(policy.observed_reward)}`);
        if (policy.latent) facts.push(`latent point (${policy.latent.map(fmt).join(", ")})`);
        setText("policy-info", facts.join(" · ") || "the search distribution's mean at this context");
        if (policy.trajectory && task.trajectory) {
          const xs = policy.trajectory.map((_, i) => i * task.trajectory.dt);
          const dofs = policy.trajectory[0].length;
          const series = [], columns = [xs];
          for (let d = 0; d < dofs; d++) {
            series.push({ label: `dof ${d + 1}`, stroke: colour(dofs > 1 ? d / (dofs - 1) : 0.5, 1), width: 2 });
            columns.push(policy.trajectory.map((row) => row[d]));
          }
          lineChart(el, "decoded trajectory of the greedy policy", "time (s)", series, columns);
        } else {
          lineChart(el, "greedy policy weights", "weight index", [{ label: "weight", stroke: "#333", width: 2 }], [policy.weights.map((_, i) => i + 1), policy.weights]);
        }
      }
      draw();
    }

    neglog.addEventListener("change", () => {
      zoomed = false;
      if (curveChart) curveChart.setData(curveColumns());
    });
    poll().catch((e) => setText("curve-points", e.message));
    setInterval(() => poll().catch((e) => setText("curve-points", e.message)), POLL_MS);
    policyControls();
  }

  // ---- model: fit progress, latent scatter, relevance ----
  function modelPage() {
    const task = data.task;
    const progress = { iterations: [], value: [] };
    let progressChart = null;
    const finished = (s) => s === "ready" || s === "failed";

    if (finished(data.status)) {
      document.getElementById("fit-progress").textContent = "the fit had finished when this page loaded";
    }

    async function pollFit() {
      const model = await getJson(`/ui/api/tasks/${task.id}/models/${data.model_id}`);
      setText("model-status", model.status);
      setText("model-iterations", model.iterations);
      setText("model-ll", fmt(model.log_likelihood));
      setText("model-loss", fmt(model.loss));
      const value = model.log_likelihood !== undefined ? model.log_likelihood : model.loss;
      if (!finished(data.status) && value !== undefined && value !== null && progress.iterations[progress.iterations.length - 1] !== model.iterations) {
        progress.iterations.push(model.iterations);
        progress.value.push(value);
        const el = document.getElementById("fit-progress");
        if (progressChart) progressChart.setData([progress.iterations, progress.value]);
        else progressChart = lineChart(el, "log-likelihood (or loss) per iteration", "iteration", [{ label: "objective", stroke: "#d2452a", width: 2 }], [progress.iterations, progress.value]);
      }
      if (finished(model.status)) {
        if (!finished(data.status)) location.reload();
        return;
      }
      setTimeout(() => pollFit().catch(() => {}), 1000);
    }

    const canvas = document.getElementById("latent");
    let trials = [];
    function drawLatent() {
      const ctx = canvas.getContext("2d");
      ctx.clearRect(0, 0, canvas.width, canvas.height);
      const latent = data.latent || [];
      if (!latent.length) {
        ctx.fillText("the latent points appear when the fit is ready", 20, 30);
        return;
      }
      const q = latent[0].length;
      const pt = (z, c) => [z[0], q > 1 ? z[1] : (c && c.length ? c[0] : 0)];
      const all = latent.map((z, i) => pt(z, data.contexts[i])).concat(trials.map((t) => pt(t.latent, t.context)));
      const xs = all.map((p) => p[0]), ys = all.map((p) => p[1]);
      const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
      const pad = 40;
      const sx = (x) => pad + ((x - x0) / (x1 - x0 || 1)) * (canvas.width - 2 * pad);
      const sy = (y) => canvas.height - pad - ((y - y0) / (y1 - y0 || 1)) * (canvas.height - 2 * pad);
      ctx.strokeStyle = "#999";
      ctx.strokeRect(pad, pad, canvas.width - 2 * pad, canvas.height - 2 * pad);
      ctx.fillStyle = "#333";
      ctx.fillText(`z1 [${fmt(x0)}, ${fmt(x1)}]`, pad, canvas.height - 12);
      ctx.fillText(q > 1 ? `z2 [${fmt(y0)}, ${fmt(y1)}]` : "context 1", 4, pad - 8);
      if (trials.length) {
        const rewards = trials.map((t) => t.reward);
        const [r0, r1] = [Math.min(...rewards), Math.max(...rewards)];
        for (const t of trials) {
          const [x, y] = pt(t.latent, t.context);
          ctx.fillStyle = colour((t.reward - r0) / (r1 - r0 || 1), 0.5);
          ctx.fillRect(sx(x) - 3, sy(y) - 3, 6, 6);
        }
      }
      latent.forEach((z, i) => {
        const [x, y] = pt(z, data.contexts[i]);
        ctx.beginPath();
        ctx.arc(sx(x), sy(y), 5, 0, 2 * Math.PI);
        ctx.fillStyle = colour(contextShare(task, data.contexts[i] || []));
        ctx.fill();
        ctx.strokeStyle = "#222";
        ctx.stroke();
      });
    }
    document.getElementById("latent-run").addEventListener("change", async (event) => {
      trials = event.target.value ? await getJson(`/ui/api/runs/${event.target.value}/latent`) : [];
      drawLatent();
    });
    drawLatent();
    pollFit().catch(() => {});
  }

  // ---- compare: best so far of 2-6 runs ----
  async function comparePage() {
    const el = document.getElementById("compare-plot");
    const neglog = document.getElementById("neglog");
    const runs = [];
    for (const id of data.runs) {
      const rewards = [];
      let cursor = "", more = true;
      while (more) {
        const live = await getJson(`/ui/api/runs/${id}/live?cursor=${encodeURIComponent(cursor)}`);
        rewards.push(...live.curve.reward);
        cursor = live.curve.cursor;
        more = live.curve.more;
      }
      runs.push({ id, best: bestSoFar(rewards) });
    }
    function draw() {
      const n = Math.max(1, ...runs.map((r) => r.best.length));
      const xs = Array.from({ length: n }, (_, i) => i + 1);
      const columns = [xs].concat(runs.map((r) => xs.map((_, i) => {
        const b = i < r.best.length ? r.best[i] : null;
        return b === null ? null : (neglog.checked ? negLog(b) : b);
      })));
      const series = runs.map((r, k) => ({ label: `run ${r.id}`, stroke: colour(runs.length > 1 ? k / (runs.length - 1) : 0.5, 1), width: 2, points: { show: false } }));
      lineChart(el, "best reward so far", "tell", series, columns);
    }
    neglog.addEventListener("change", draw);
    draw();
  }

  const pages = { runs: runsPage, task: taskPage, run: runPage, model: modelPage, compare: comparePage };
  if (pages[data.page]) pages[data.page]();
})();
