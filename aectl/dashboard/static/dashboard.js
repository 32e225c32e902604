// aectl dashboard: fills a page from its JSON endpoint and polls it again every few seconds.
// Numbers arrive computed (by aectl/reports and the queue's counters); this file only lays them out.
"use strict";

(function () {
  const body = document.body;
  const page = body.dataset.page;
  const params = JSON.parse(body.dataset.params || "{}");
  const refreshMs = Number(body.dataset.refreshMs) || 3000;
  const content = document.getElementById("content");
  const problem = document.getElementById("problem");
  const updated = document.getElementById("updated");
  // matplotlib's tab10, the colours the reports draw with, in the same order of variants
  const COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
                  "#7f7f7f", "#bcbd22", "#17becf"];
  const STATES = ["done", "failed", "running", "pending"];
  let version = null;

  function el(tag, attrs, ...children) {
    const node = document.createElement(tag);
    for (const [key, value] of Object.entries(attrs || {})) {
      if (value === null || value === undefined || value === false) continue;
      if (key === "class") node.className = value;
      else if (key === "text") node.textContent = value;
      else node.setAttribute(key, value);
    }
    for (const child of children.flat()) {
      if (child === null || child === undefined) continue;
      node.append(child instanceof Node ? child : document.createTextNode(String(child)));
    }
    return node;
  }

  // Replace the page's content; absent parts (null) are left out.
  function show(...nodes) {
    content.replaceChildren(...nodes.flat().filter((n) => n !== null && n !== undefined));
  }

  function query(extra) {
    const all = Object.assign({}, params, extra || {});
    const pairs = Object.entries(all).filter(([, v]) => v !== null && v !== undefined && v !== "");
    return pairs.length ? "?" + new URLSearchParams(pairs).toString() : "";
  }

  // The same layout as aectl's format_duration: 1h02m, 3m05s, 12s.
  function duration(seconds) {
    if (seconds === null || seconds === undefined) return "—";
    const negative = seconds < 0;
    let s = Math.round(Math.abs(seconds));
    const h = Math.floor(s / 3600), m = Math.floor((s % 3600) / 60);
    s = s % 60;
    const text = h ? `${h}h${String(m).padStart(2, "0")}m` : m ? `${m}m${String(s).padStart(2, "0")}s` : `${s}s`;
    return negative ? `expired ${text} ago` : text;
  }

  function colorOf(names) {
    const unique = [...new Set(names)];
    return (name) => COLORS[unique.indexOf(name) % COLORS.length];
  }

  function fade(hex, alpha) {
    const n = parseInt(hex.slice(1), 16);
    return `rgba(${(n >> 16) & 255},${(n >> 8) & 255},${n & 255},${alpha})`;
  }

  function lines(texts, cls) {
    return el("div", { class: cls || "lines" }, (texts || []).map((t) => el("div", { text: t })));
  }

  function progressBar(counts, total, attrs) {
    const bar = el("div", Object.assign({ class: "bar", role: "img" }, attrs || {}));
    const label = STATES.map((s) => `${counts[s] || 0} ${s}`).join(", ");
    bar.setAttribute("aria-label", label);
    bar.title = label;
    for (const state of STATES) {
      const n = counts[state] || 0;
      if (!n || !total) continue;
      bar.append(el("span", { class: `part ${state}`, style: `width:${(100 * n) / total}%` }));
    }
    return bar;
  }

  function table(spec, opts) {
    const options = opts || {};
    const head = el("tr", {}, spec.columns.map((c, i) =>
      el("th", { class: i >= (spec.text_columns || 1) ? "num" : null, text: c })));
    const rows = spec.rows.map((row, r) => el("tr", { "data-row": r, "data-key": row[0] },
      row.map((cell, i) => el("td", { class: i >= (spec.text_columns || 1) ? "num" : null,
                                       "data-col": spec.columns[i], text: cell }))));
    return el("figure", { class: "table", "data-table": options.name || null },
      spec.title ? el("figcaption", { text: spec.title }) : null,
      el("table", {}, el("thead", {}, head), el("tbody", {}, rows)),
      (spec.notes || []).length ? lines(spec.notes, "notes") : null);
  }

  function warnings(list) {
    return (list || []).length ? el("div", { class: "warnings" }, list.map((w) => el("div", { text: "⚠ " + w }))) : null;
  }

  function sweepLinks(name) {
    const q = "?sweep=" + encodeURIComponent(name);
    return el("span", { class: "links" }, el("a", { href: "/curves" + q, text: "learning curves" }),
      el("a", { href: "/sensitivity" + q, text: "sensitivity" }), el("a", { href: "/best" + q, text: "best settings" }));
  }

  // -- pages --------------------------------------------------------------------------------------
  const render = {};

  render.sweeps = function (data) {
    if (!data.sweeps.length) {
      show(el("p", { text: "no sweeps yet; create one with `aectl sweep create PRESET_OR_FILE`" }));
      return;
    }
    const overall = el("section", { class: "overall" }, lines(data.summary, "summary"));
    const sections = data.sweeps.map((sweep) => {
      const totals = el("div", { class: "totals" }, ["pending", "running", "done", "failed"].map((s) =>
        el("span", { class: `count ${s}` }, el("b", { "data-sweep": sweep.name, "data-total": s, text: sweep.totals[s] }), ` ${s}`)),
        el("span", { class: "count diverged" }, el("b", { "data-sweep": sweep.name, "data-total": "diverged", text: sweep.diverged }), " diverged"));
      const head = el("tr", {}, ["label", "agent", "env", "jobs", "pending", "running", "done", "failed", "diverged", "progress"]
        .map((c, i) => el("th", { class: i >= 3 && i < 9 ? "num" : null, text: c })));
      const rows = sweep.groups.map((g) => el("tr", { "data-label": g.label, "data-env": g.env },
        el("td", { text: g.label }), el("td", { text: g.agent }), el("td", { text: g.env }),
        ["jobs", "pending", "running", "done", "failed", "diverged"].map((s) =>
          el("td", { class: "num", "data-sweep": sweep.name, "data-label": g.label, "data-env": g.env, "data-state": s, text: g[s] })),
        el("td", { class: "progress" }, progressBar(g, g.jobs))));
      const failures = sweep.failures.length ? el("div", { class: "failures" }, el("h3", { text: "Failed jobs" }),
        el("ul", {}, sweep.failures.map((f) => el("li", {}, el("b", { text: `${f.count}×` }), " ",
          el("code", { text: f.message }), ` (jobs ${f.jobs.join(", ")}${f.count > f.jobs.length ? ", …" : ""})`)))) : null;
      return el("section", { class: "sweep", "data-sweep": sweep.name },
        el("h2", {}, sweep.name, sweepLinks(sweep.name)),
        progressBar(sweep.totals, sweep.jobs, { class: "bar big", "data-sweep": sweep.name }), totals,
        lines(sweep.summary, "summary"), el("table", { class: "groups" }, el("thead", {}, head), el("tbody", {}, rows)), failures);
    });
    show(overall, ...sections);
  };

  render.running = function (data) {
    if (!data.jobs.length) {
      show(el("p", { class: "empty", text: "no job is running" }));
      return;
    }
    const columns = ["job", "sweep / label", "agent", "env", "seed", "worker", "host", "step / total", "elapsed", "lease left", "attempt"];
    const head = el("tr", {}, columns.map((c) => el("th", { text: c })));
    const rows = data.jobs.map((job) => {
      const step = job.step === null || job.step === undefined ? "—" : job.step;
      const total = job.total_steps === null ? "—" : job.total_steps;
      const stepCell = el("td", { "data-col": "step" }, `${step} / ${total}`);
      if (typeof job.step === "number" && job.total_steps) {
        stepCell.append(progressBar({ done: job.step, pending: job.total_steps - job.step }, job.total_steps));
      }
      return el("tr", { "data-job": job.id },
        el("td", { class: "num", text: job.id }), el("td", { text: job.labels.join("; ") || "—" }),
        el("td", { text: job.agent }), el("td", { text: job.env }), el("td", { class: "num", text: job.seed }),
        el("td", { "data-col": "worker", text: job.worker }), el("td", { "data-col": "host", text: job.host }), stepCell,
        el("td", { "data-col": "elapsed", text: duration(job.elapsed_s) }),
        el("td", { "data-col": "lease", class: job.lease_left_s < 0 ? "late" : null, text: duration(job.lease_left_s) }),
        el("td", { class: "num", text: job.attempts }));
    });
    const note = data.step_known ? null :
      el("p", { class: "note", text: "This database does not record a running job's step (its schema predates it); step shows —." });
    show(el("p", { text: `${data.jobs.length} running` }), el("table", {}, el("thead", {}, head), el("tbody", {}, rows)), note);
  };

  function plotArea(id) {
    let node = document.getElementById(id);
    if (!node) node = el("div", { id, class: "plot" });
    return node;
  }

  // Plots are drawn once their nodes are on the page (Plotly sizes a plot from its node), so
  // a renderer queues them here and draws them after show().
  let queued = [];

  function plot(node, traces, layout) {
    // A stable uid per trace lets Plotly carry a hidden variant (a legend click) over to the next
    // update, even when the traces before it changed in number or name.
    traces.forEach((trace) => { trace.uid = trace.uid || trace.name; });
    const base = { margin: { l: 60, r: 20, t: 40, b: 50 }, hovermode: "closest", uirevision: "keep",
                   legend: { orientation: "v" }, font: { size: 12 } };
    queued.push(() => window.Plotly.react(node, traces, Object.assign(base, layout), { responsive: true, displaylogo: false }));
  }

  function drawQueued() {
    const draws = queued;
    queued = [];
    draws.forEach((draw) => draw());
  }

  // One variant's traces: its runs faint, its band, its mean (a legend entry hides all three).
  function curveTraces(s, c, axes) {
    const traces = s.runs.map((run) => Object.assign({ x: run.steps, y: run.values, mode: "lines",
      line: { color: fade(c, 0.18), width: 0.8 }, legendgroup: s.name, showlegend: false, name: `${s.name} seed ${run.seed}`,
      uid: `${s.name}/run/${run.seed}`,
      hovertemplate: `${s.name}, seed ${run.seed}<br>step %{x}: %{y:.4g}<extra></extra>` }, axes));
    traces.push(Object.assign({ x: s.steps, y: s.low, mode: "lines", line: { width: 0 }, legendgroup: s.name, showlegend: false,
                                hoverinfo: "skip", name: `${s.name} band`, uid: `${s.name}/low` }, axes));
    traces.push(Object.assign({ x: s.steps, y: s.high, mode: "lines", line: { width: 0 }, fill: "tonexty", fillcolor: fade(c, 0.3),
                                legendgroup: s.name, showlegend: false, hoverinfo: "skip", name: `${s.name} band`, uid: `${s.name}/high` }, axes));
    const runs = `${s.runs.length} run${s.runs.length === 1 ? "" : "s"}` + (s.diverged ? `, ${s.diverged} diverged` : "");
    traces.push(Object.assign({ x: s.steps, y: s.mean, mode: s.steps.length < 3 ? "lines+markers" : "lines", line: { color: c, width: 2.2 },
                                legendgroup: s.name, name: `${s.name} (${runs})`, uid: `${s.name}/mean`, customdata: s.count,
                                hovertemplate: `${s.name}<br>step %{x}: mean %{y:.4g} over %{customdata} runs<extra></extra>` }, axes));
    return traces;
  }

  render.curves = function (data) {
    const color = colorOf(data.series.map((s) => s.name));
    const panels = data.envs.map((env) => {
      const node = plotArea("curves-" + env);
      const mine = data.series.filter((x) => x.env === env);
      const smoothing = [...new Set(mine.map((x) => x.window))].filter((w) => w > 1);
      const title = `${env}: best setting of each variant` + (smoothing.length ? `, moving average of ${smoothing.join("/")}` : "");
      const xTitle = { title: { text: "Training steps" } }, yTitle = { title: { text: "Mean evaluation return" } };
      if (mine.length < data.small_multiples_from) {
        plot(node, mine.flatMap((s) => curveTraces(s, color(s.name), {})), { showlegend: true, title: { text: title }, xaxis: xTitle, yaxis: yTitle });
        node.style.height = "";
        return node;
      }
      // Many variants, each with every run: a panel each on shared axes, as the reports draw them.
      const columns = Math.min(data.small_multiples_columns, mine.length), rows = Math.ceil(mine.length / columns);
      const layout = { showlegend: true, title: { text: title }, grid: { rows, columns, pattern: "independent", ygap: 0.3 },
                       margin: { l: 60, r: 20, t: 90, b: 50 }, annotations: [] };
      const traces = [];
      mine.forEach((s, i) => {
        const n = i === 0 ? "" : String(i + 1);
        traces.push(...curveTraces(s, color(s.name), { xaxis: "x" + n, yaxis: "y" + n }));
        layout["xaxis" + n] = Object.assign({ matches: "x" }, Math.floor(i / columns) === rows - 1 ? xTitle : {});
        layout["yaxis" + n] = Object.assign({ matches: "y" }, i % columns === 0 ? yTitle : {});
        layout.annotations.push({ text: s.name, showarrow: false, xref: `x${n} domain`, yref: `y${n} domain`, x: 0.5, y: 1.12, font: { size: 11 } });
      });
      node.style.height = `${140 + 230 * rows}px`;
      plot(node, traces, layout);
      return node;
    });
    show(el("p", { class: "note", text: `Dark line: mean over runs; shaded: ${data.band}; faint lines: each run. At ${data.scale}. Click a legend entry to hide a variant.` }),
      warnings(data.warnings), ...panels, table(data.table, { name: "curves" }));
  };

  render.sensitivity = function (data) {
    const names = data.panels.flatMap((p) => p.series.map((s) => s.name));
    const color = colorOf(names);
    const panels = data.panels.map((panel) => {
      const node = plotArea(`sensitivity-${panel.env}-${panel.panel}`);
      const finite = panel.series.flatMap((s) => s.score.filter((v) => v !== null));
      const floor = finite.length ? Math.min(...finite) : 0;
      const traces = [];
      for (const s of panel.series) {
        const c = color(s.name);
        traces.push({ x: s.values, y: s.score, mode: "lines+markers", name: s.name, legendgroup: s.name,
                      line: { color: c }, marker: { color: c, size: 7 },
                      error_y: { type: "data", symmetric: false, color: c,
                                 array: s.score.map((v, i) => (v === null || s.high[i] === null ? null : s.high[i] - v)),
                                 arrayminus: s.score.map((v, i) => (v === null || s.low[i] === null ? null : v - s.low[i])) },
                      customdata: s.runs, hovertemplate: `${s.name}<br>${s.param} = %{x}: %{y:.4g} (%{customdata} runs)<extra></extra>` });
        const gone = s.values.filter((_, i) => s.score[i] === null && s.diverged[i] > 0);
        if (gone.length) {
          traces.push({ x: gone, y: gone.map(() => floor), mode: "markers", name: `${s.name}: diverged (-inf)`, legendgroup: s.name,
                        marker: { symbol: "triangle-down", size: 11, color: c }, hovertemplate: `${s.name}<br>${s.param} = %{x}: diverged<extra></extra>` });
        }
      }
      plot(node, traces, { title: { text: panel.title }, showlegend: true,
                           xaxis: { title: { text: panel.series[0].param }, type: panel.log_x ? "log" : "-",
                                    tickvals: panel.ticks.values, ticktext: panel.ticks.labels },
                           yaxis: { title: { text: "Mean evaluation return (area under curve)" } } });
      return node;
    });
    show(el("p", { class: "note", text: `For each value, the best setting over the other swept parameters; bars: ${data.band}. At ${data.scale}.` }),
      warnings(data.warnings), ...panels, ...data.tables.map((t) => table(t, { name: "sensitivity" })));
  };

  render.best = function (data) {
    show(warnings(data.warnings), table(data.table, { name: "best" }),
      data.compare ? table(data.compare, { name: "compare" }) : el("p", { class: "note", text: "The study has no best-settings table for these variants." }));
  };

  render.figures = function (data) {
    show(el("ul", { class: "figure-list" }, data.figures.map((f) =>
      el("li", {}, el("a", { href: "/figure?id=" + encodeURIComponent(f.id), text: `Figure ${f.id}` }), ` (${f.kind}, ${f.envs.join(", ")}): ${f.title}`))));
  };

  render.figure = function (data) {
    const svg = el("div", { class: "svg" });
    svg.innerHTML = data.svg;   // drawn by aectl's own matplotlib code, served by this server
    show(el("p", { class: "note", text: `${data.title} (${data.scale}). ${data.caption || ""}` }),
      data.missing.length ? el("div", { class: "warnings" }, el("div", { text: "Partial: what the figure lacks" }),
        el("ul", {}, data.missing.map((m) => el("li", { text: m })))) : null,
      warnings(data.warnings), svg, ...data.tables.map((t) => table(t, { name: "figure" })));
  };

  // -- polling -----------------------------------------------------------------------------------
  const ENDPOINTS = { sweeps: "/api/sweeps", running: "/api/running", curves: "/api/curves", sensitivity: "/api/sensitivity",
                      best: "/api/best", figures: "/api/figures", figure: "/api/figure" };

  function say(text) {
    problem.hidden = !text;
    problem.textContent = text || "";
  }

  async function poll() {
    try {
      const response = await fetch(ENDPOINTS[page] + query(version ? { since: version } : {}), { cache: "no-store" });
      const data = await response.json();
      if (!response.ok) {
        say(data.error || `the server answered ${response.status}`);
        show();
      } else if (data.notice) {
        say(null);
        show(el("p", { class: "notice", text: data.notice }));
      } else {
        say(null);
        if (!data.unchanged) {
          render[page](data);
          drawQueued();
          version = data.version || null;
        }
      }
      updated.textContent = `updated ${new Date().toLocaleTimeString()} (every ${refreshMs / 1000} s)`;
      updated.dataset.polls = String(Number(updated.dataset.polls || 0) + 1);
    } catch (error) {
      say(`cannot reach the dashboard (${error}); retrying`);
    }
    window.setTimeout(poll, refreshMs);
  }

  poll();
})();
