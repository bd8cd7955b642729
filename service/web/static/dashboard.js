// microclear community dashboard: vanilla JS, no build step.
//
// The token: `#token=…` in the address (a fragment never reaches the server, so it is in
// no access log) or the sign-in form; kept in sessionStorage (this tab only) and sent as
// `Authorization: Bearer …`.  The fragment is removed from the address bar at once.
// Data: GET /communities/{cid}/dashboard/data every few seconds while the tab is visible (no
// event stream tells of runs started elsewhere, so the page polls; each poll revalidates the
// browser's copy with its ETag, a 304 while nothing changed); the price plot is
// GET /clearings/{id}/prices.svg in the community's time zone; the history (chosen local days:
// the firm prices drawn by chart.js with hover and zoom, the alerts, each day's statement and its
// CSV) is GET /communities/{cid}/dashboard/history, asked again, with its ETag, after each new
// run; a running job's progress
// streams from GET /jobs/{id}/events (fetch + a stream reader: EventSource cannot send
// an Authorization header).  Times are shown as "YYYY-MM-DD HH:MM" (24-hour clock, the
// community's zone), as the plots label them; the words are an operator's, the paper's
// symbols are in the tooltips.
"use strict";

(() => {
  const cid = Number(document.body.dataset.communityId);
  const KEY = `microclear.token.${cid}`;
  const REFRESH_MS = 2000;
  // times are shown in the community's time zone once its data has loaded (the viewer's before)
  let tz = Intl.DateTimeFormat().resolvedOptions().timeZone || "UTC";
  const $ = (id) => document.getElementById(id);
  let token = null;
  let timer = null;
  // bumped by stop() (sign-in, forget, a refused token): a refresh still in flight from before
  // is for another viewer, or none, and its answer is dropped (forget must not be undone by it)
  let session = 0;
  let inflight = 0; // refreshes awaiting their answer: #board is aria-busy while any is
  let shownRun = null;
  let plotUrl = null;
  let shownPayments = null;
  let paymentsUrl = null;
  let historyAfter = undefined; // the latest run id the history was loaded after (undefined: not loaded)
  let admin = false; // the viewer is the admin (the history's alerts and community side are theirs)
  const streams = new Map(); // job id → AbortController

  // --- the token ------------------------------------------------------------------------

  function takeTokenFromAddress() {
    const m = /(?:^#|&)token=([^&]+)/.exec(window.location.hash);
    if (m) {
      sessionStorage.setItem(KEY, decodeURIComponent(m[1]));
      history.replaceState(null, "", window.location.pathname + window.location.search);
    }
    return sessionStorage.getItem(KEY);
  }

  function showLogin(message) {
    stop();
    $("board").hidden = true;
    $("forget").hidden = true;
    $("login").hidden = false;
    $("login-error").textContent = message || "";
    $("summary").textContent = "Sign in to see this community.";
  }

  function forget() {
    sessionStorage.removeItem(KEY);
    token = null;
    shownRun = null;
    shownPayments = null;
    historyAfter = undefined;
    showLogin("");
  }

  // --- requests -------------------------------------------------------------------------

  class ApiError extends Error {
    constructor(status, detail) {
      super(detail);
      this.status = status;
    }
  }

  async function api(path, options = {}) {
    const r = await fetch(path, {
      cache: "no-store",
      ...options,
      headers: { Authorization: `Bearer ${token}`, ...(options.headers || {}) },
    });
    if (!r.ok) {
      let detail = r.statusText;
      try {
        detail = (await r.json()).detail || detail;
      } catch (_) {
        /* not a problem document */
      }
      throw new ApiError(r.status, detail);
    }
    return r;
  }

  // --- rendering ------------------------------------------------------------------------

  const fmt = (x, digits = 4) => (x === null || x === undefined ? "–" : Number(x).toFixed(digits));
  const clocks = new Map(); // time zone → its Intl.DateTimeFormat
  // "2027-06-01 10:00" in the community's zone (whatever the browser's locale), 24-hour clock
  function when(iso) {
    if (!iso) return "–";
    if (!clocks.has(tz)) {
      const options = { year: "numeric", month: "2-digit", day: "2-digit", hour: "2-digit", minute: "2-digit" };
      clocks.set(tz, new Intl.DateTimeFormat("en-GB", { ...options, timeZone: tz, hourCycle: "h23" }));
    }
    const part = {};
    for (const p of clocks.get(tz).formatToParts(new Date(iso))) part[p.type] = p.value;
    return `${part.year}-${part.month}-${part.day} ${part.hour}:${part.minute}`;
  }
  // λ*(t) > λ† up to the solver's accuracy: the solver's own rule (service/domain/charts.py
  // above_threshold, solver ClearingResult.within_threshold), so the table marks what the plot marks
  const above = (price, threshold) =>
    threshold !== null && threshold !== undefined && price > threshold * (1 + 1e-4) + 1e-9;

  // a member's name in the money tables, with its household when it has one
  function memberName(b) {
    return b.household ? `${b.name} (${b.household})` : b.name;
  }

  function cell(row, text, cls) {
    const td = document.createElement("td");
    td.textContent = text;
    if (cls) td.className = cls;
    row.appendChild(td);
    return td;
  }

  // rows of a table; each cell carries its column's head as data-label, which a phone's
  // one-card-per-row layout (dashboard.css) shows beside the value
  function fill(tbody, items, build) {
    const heads = [...tbody.parentElement.tHead.rows[0].cells].map((th) => th.textContent);
    tbody.replaceChildren();
    for (const item of items) {
      const tr = document.createElement("tr");
      build(tr, item);
      [...tr.cells].forEach((td, k) => {
        td.dataset.label = heads[k] || "";
      });
      tbody.appendChild(tr);
    }
  }

  async function showPlot(run) {
    const r = await api(`/clearings/${run.id}/prices.svg?tz=${encodeURIComponent(tz)}`);
    const url = URL.createObjectURL(await r.blob());
    const img = $("price-plot");
    img.src = url;
    img.hidden = false;
    if (plotUrl) URL.revokeObjectURL(plotUrl);
    plotUrl = url;
  }

  function renderPrices(run) {
    $("no-run").hidden = run !== null;
    $("prices-table").hidden = run === null;
    $("above-note").hidden = true;
    if (run === null) {
      $("latest-run").textContent = "";
      $("price-plot").hidden = true;
      return;
    }
    const top = run.intervals[run.argmax_t];
    $("latest-run").textContent = `run ${run.id}, finished ${when(run.finished_at)}; highest price ${fmt(run.max_price)} at ${top ? when(top.start) : `interval ${run.argmax_t}`}; threshold ${fmt(run.price_threshold, 2)}`;
    $("latest-run").dataset.runId = String(run.id);
    const body = $("prices-table").tBodies[0];
    let high = 0;
    fill(body, run.intervals, (tr, iv) => {
      tr.dataset.t = String(iv.t);
      if (iv.binding) tr.className = "binding";
      cell(tr, String(iv.t));
      cell(tr, when(iv.start), "when");
      const td = cell(tr, fmt(iv.price), "price");
      td.dataset.price = String(iv.price);
      if (above(iv.price, run.price_threshold)) {
        high += 1;
        td.classList.add("above");
        td.title = `above the price threshold ${run.price_threshold} (λ†)`;
      }
      cell(tr, fmt(iv.demand_kwh, 3));
      cell(tr, fmt(iv.supply_kwh, 3));
      cell(tr, iv.binding ? "yes" : "no");
      // the exchange with the grid connection (a community without one shows a dash)
      cell(tr, iv.import_kwh === null || iv.import_kwh === undefined ? "–" : fmt(iv.import_kwh, 3), "import");
      cell(tr, iv.export_kwh === null || iv.export_kwh === undefined ? "–" : fmt(iv.export_kwh, 3), "export");
    });
    if (high) {
      $("above-note").textContent = `${high} of ${run.intervals.length} intervals priced above the threshold ${run.price_threshold} (highlighted).`;
      $("above-note").hidden = false;
    }
    if (shownRun !== run.id) {
      shownRun = run.id;
      showPlot(run).catch((e) => showError(`price plot: ${e.message}`));
    }
  }

  async function showPayments(run) {
    const r = await api(`/clearings/${run.id}/payments.svg?tz=${encodeURIComponent(tz)}`);
    const url = URL.createObjectURL(await r.blob());
    const img = $("payments-plot");
    img.src = url;
    img.hidden = false;
    if (paymentsUrl) URL.revokeObjectURL(paymentsUrl);
    paymentsUrl = url;
  }

  function gridText(grid, cur) {
    if (!grid) return "";
    const cost = grid.cost === null ? "" : `, cost ${grid.cost} ${cur} (> 0: paid to the grid)`;
    return `Grid: ${fmt(grid.import_kwh, 3)} kWh imported, ${fmt(grid.export_kwh, 3)} kWh exported${cost}.`;
  }

  function renderMoney(money) {
    const cur = money.currency;
    $("money-currency").textContent = `in ${cur}`;
    $("currency").textContent = cur;
    const last = money.last_run;
    $("no-money-run").hidden = last !== null;
    $("money-run-table").hidden = last === null;
    $("money-run-grid").textContent = last === null ? "" : gridText(last.grid, cur);
    $("money-today-grid").textContent = gridText(money.today.grid, cur);
    if (last === null) {
      $("money-run").textContent = "";
      $("payments-plot").hidden = true;
    } else {
      $("money-run").textContent = `run ${last.run_id}, ${when(last.start)} – ${when(last.end)}`;
      $("money-run").dataset.runId = String(last.run_id);
      fill($("money-run-table").tBodies[0], last.buildings, (tr, b) => {
        tr.dataset.agent = b.name;
        cell(tr, memberName(b));
        cell(tr, fmt(b.trade_kwh, 3));
        cell(tr, `${b.payment} ${cur}`, "payment").dataset.payment = b.payment;
      });
      if (shownPayments !== last.run_id) {
        shownPayments = last.run_id;
        showPayments({ id: last.run_id }).catch((e) => showError(`payments plot: ${e.message}`));
      }
    }
    const day = money.today;
    $("money-today").textContent = `${when(day.start)} – ${when(day.end)}${day.unsettled_intervals ? `; ${day.unsettled_intervals} intervals not cleared yet` : ""}`;
    fill($("money-today-table").tBodies[0], day.buildings, (tr, b) => {
      tr.dataset.agent = b.name;
      cell(tr, memberName(b));
      cell(tr, fmt(b.trade_kwh, 3));
      cell(tr, `${b.payment} ${cur}`);
      cell(tr, `${b.imbalance} ${cur}`);
      cell(tr, `${b.total} ${cur}`, "total").dataset.total = b.total;
    });
    $("money-balance").textContent =
      day.community_balance === null ? "" : `The community keeps ${day.community_balance} ${cur} today (what the members and the grid do not).`;
  }

  // a series drawn small: its shape as a line, with its length and range beside it (never every value)
  const SVG = "http://www.w3.org/2000/svg";
  function sparkline(values) {
    const span = document.createElement("span");
    span.className = "spark";
    const lo = Math.min(...values);
    const hi = Math.max(...values);
    const w = 120;
    const h = 24;
    const svg = document.createElementNS(SVG, "svg");
    svg.setAttribute("width", String(w));
    svg.setAttribute("height", String(h));
    svg.setAttribute("viewBox", `0 0 ${w} ${h}`);
    svg.setAttribute("role", "img");
    const line = document.createElementNS(SVG, "polyline");
    const x = (k) => (values.length > 1 ? (k * (w - 2)) / (values.length - 1) + 1 : w / 2);
    const y = (v) => (hi > lo ? h - 2 - ((v - lo) * (h - 4)) / (hi - lo) : h / 2);
    line.setAttribute("points", values.map((v, k) => `${x(k).toFixed(1)},${y(v).toFixed(1)}`).join(" "));
    line.setAttribute("fill", "none");
    line.setAttribute("stroke", "#1f77b4");
    line.setAttribute("stroke-width", "1.2");
    svg.appendChild(line);
    const label = `${values.length} values, ${fmt(lo, 2)}–${fmt(hi, 2)} kWh`;
    const title = document.createElementNS(SVG, "title");
    title.textContent = label;
    svg.appendChild(title);
    span.appendChild(svg);
    span.appendChild(document.createTextNode(` ${label}`));
    span.dataset.count = String(values.length);
    return span;
  }

  // a device's kind after its name; an EV's next charging session or "away"
  function describeKind(a) {
    const label = { battery: "battery", heat_pump: "heat pump", ev: "EV" }[a.kind];
    if (!label) return "";
    if (a.kind !== "ev") return ` (${label})`;
    const next = a.sessions && a.sessions[0];
    return next
      ? ` (EV: plugged in ${when(next.arrival)} – ${when(next.departure)}, ${next.soc_at_arrival_kwh} → ${next.target_soc_kwh} kWh)`
      : " (EV: no session ahead)";
  }

  function renderCap(data) {
    const cap = data.community.shaping_cap;
    const stale = cap && cap.stale ? "; stale: recomputed before the next clearing" : "";
    $("cap").textContent = !cap
      ? "No shaping cap yet (the admin computes it)."
      : cap.needed
        ? `Shaping cap ${cap.delta_max.toPrecision(6)}: a comfort weight above it is cleared at the cap, which keeps every price within the threshold (${cap.method}, computed ${when(cap.computed_at)})${stale}`
        : `Shaping cap: not needed — ${cap.reason || "the grid's unlimited import bounds every price"} (computed ${when(cap.computed_at)})${stale}`;
    $("cap").title = "δ_max";
    $("cap").dataset.needed = cap ? String(cap.needed) : "";
    $("cap").dataset.deltaMax = cap && cap.needed ? String(cap.delta_max) : "";
    const dmax = cap && cap.needed ? cap.delta_max : null;
    fill($("agents-table").tBodies[0], data.agents, (tr, a) => {
      tr.dataset.agent = a.name;
      tr.dataset.kind = a.kind;
      if (a.household) tr.dataset.household = a.household;
      cell(tr, a.name + describeKind(a) + (a.household ? ` · household ${a.household}` : ""));
      cell(tr, a.q_norm.toPrecision(4));
      const td = cell(tr, "");
      if (dmax) {
        const bar = document.createElement("span");
        bar.className = a.above_shaping_cap ? "bar over" : "bar";
        bar.title = `comfort weight / shaping cap, q / δ_max = ${(a.q_norm / dmax).toFixed(3)}`;
        const fillEl = document.createElement("span");
        fillEl.style.width = `${Math.min(100, (100 * a.q_norm) / dmax).toFixed(1)}%`;
        bar.appendChild(fillEl);
        td.appendChild(bar);
        td.appendChild(document.createTextNode(` ${((100 * a.q_norm) / dmax).toFixed(0)}%${a.above_shaping_cap ? " (capped)" : ""}`));
      } else {
        td.textContent = cap && !cap.needed ? "not needed" : "–";
      }
      const f = a.forecast;
      cell(tr, f ? `v${f.version}, recorded ${when(f.recorded_at)}` : "none");
      const series = cell(tr, f ? "" : "–", "series");
      if (f) series.appendChild(sparkline(f.supply_kwh));
    });
  }

  function renderAlerts(alerts, admin) {
    $("alerts-section").hidden = !admin;
    $("no-alerts").hidden = alerts.length > 0;
    $("alerts").replaceChildren(
      ...alerts.map((a) => {
        const li = document.createElement("li");
        li.dataset.alertId = String(a.id);
        li.className = `alert-${a.kind}`;
        li.textContent = `${when(a.at)}: ${a.detail}`;
        return li;
      }),
    );
  }

  function renderRuns(runs) {
    $("no-runs").hidden = runs.length > 0;
    $("runs-table").hidden = runs.length === 0;
    fill($("runs-table").tBodies[0], runs, (tr, r) => {
      tr.dataset.runId = String(r.id);
      cell(tr, String(r.id));
      cell(tr, r.status, `status-${r.status}`).title = r.failure_detail || "";
      cell(tr, when(r.created_at), "when");
      cell(tr, when(r.finished_at), "when");
      cell(tr, fmt(r.max_price));
      cell(tr, r.within_threshold === null ? "–" : r.within_threshold ? "yes" : "no");
    });
  }

  function progressText(job) {
    const p = job.progress;
    if (!p) return job.status === "queued" ? "queued" : "running";
    return `${p.phase}: step ${p.step} of ${p.steps}, shaping cap between ${p.bracket[0].toPrecision(6)} and ${p.bracket[1].toPrecision(6)}; at ${p.delta.toPrecision(4)} the highest price is ${p.lambda_bar.toFixed(3)}`;
  }

  function renderJob(job) {
    let li = document.querySelector(`#jobs li[data-job-id="${job.id}"]`);
    if (!li) {
      li = document.createElement("li");
      li.dataset.jobId = String(job.id);
      li.append(document.createElement("b"), " ", document.createElement("progress"), " ", document.createElement("span"));
      $("jobs").appendChild(li);
    }
    const [label, bar, text] = [li.querySelector("b"), li.querySelector("progress"), li.querySelector("span")];
    label.textContent = `job ${job.id} (${job.kind})`;
    bar.max = job.progress ? job.progress.steps : 1;
    if (job.progress) bar.value = job.progress.step;
    else bar.removeAttribute("value");
    text.textContent = progressText(job);
  }

  function renderJobs(jobs) {
    const ids = new Set(jobs.map((j) => String(j.id)));
    for (const li of [...$("jobs").children]) if (!ids.has(li.dataset.jobId)) li.remove();
    for (const job of jobs) {
      renderJob(job);
      if (job.status === "running" && !streams.has(job.id)) follow(job.id);
    }
    $("no-jobs").hidden = jobs.length > 0;
  }

  function showError(message) {
    $("error").textContent = message;
    $("error").hidden = !message;
  }

  function render(data) {
    $("login").hidden = true;
    $("board").hidden = false;
    $("forget").hidden = false;
    const c = data.community;
    if (c.timezone && c.timezone !== tz) {
      tz = c.timezone;
      $("tz").textContent = tz;
      shownRun = null; // redraw the plots in the community's zone
      shownPayments = null;
    }
    $("community-name").textContent = `${c.name} (community ${c.id})`;
    const who = data.viewer.role === "admin" ? "admin" : `agent ${data.viewer.agent_id}`;
    // the latest run's own window (the community's start is only its grid's origin)
    const w = data.latest_run && data.latest_run.window;
    const span = w
      ? `latest run: ${w.interval_count} intervals of ${c.interval_minutes} min from ${when(w.start)}`
      : `windows of ${c.horizon} intervals of ${c.interval_minutes} min; no run yet`;
    $("summary").textContent = `${span}; price threshold ${c.price_threshold} ${c.currency}/kWh; ${c.agent_count} members; signed in as ${who}.`;
    $("summary").title = `λ† = ${c.price_threshold}`;
    renderPrices(data.latest_run);
    renderMoney(data.money);
    renderCap(data);
    renderRuns(data.runs);
    renderJobs(data.jobs);
    admin = data.viewer.role === "admin";
    renderAlerts(data.alerts, admin);
    const after = data.latest_run ? data.latest_run.id : null;
    if (historyAfter !== after) {
      historyAfter = after; // a new run may have set prices in the days shown
      loadHistory();
    }
    document.body.dataset.loaded = "true";
  }

  // --- the history: chosen local days ----------------------------------------------------

  // an alert's cause in words (the API's slugs are for programs)
  const CAUSES = {
    tariff: "the grid's tariff sets the price",
    feeder_limit: "the feeder's limit binds",
    supply: "the supply is short of the demand",
    tracking: "the members' own use exceeds the supply",
  };

  function showHistoryError(message) {
    $("history-error").textContent = message;
    $("history-error").hidden = !message;
  }

  async function loadHistory() {
    const q = new URLSearchParams();
    if ($("history-from").value) q.set("from", $("history-from").value);
    if ($("history-to").value) q.set("to", $("history-to").value);
    const mine = session;
    try {
      // no-cache: the browser revalidates its copy with the ETag (a 304 while nothing changed)
      const h = await (await api(`/communities/${cid}/dashboard/history?${q}`, { cache: "no-cache" })).json();
      if (mine !== session) return;
      showHistoryError("");
      renderHistory(h);
    } catch (e) {
      if (mine === session) showHistoryError(`Could not load the history: ${e.message}`);
    }
  }

  function renderHistory(h) {
    $("history-from").value = h.first_day;
    $("history-to").value = h.last_day;
    const curve = h.prices.intervals;
    const priced = curve.filter((i) => i.price !== null).length;
    $("history-range").textContent = `${h.first_day} – ${h.last_day}: ${curve.length} intervals, ${priced} with a price`;
    $("no-history").hidden = priced > 0;
    const step = curve.length ? Date.parse(curve[0].end) - Date.parse(curve[0].start) : 3600e3;
    const t0 = curve.length ? Date.parse(curve[0].start) : 0;
    const marks = h.marks.map((m) => {
      const k = Math.round((Date.parse(m.start) - t0) / step);
      return { from: k, to: k + 1, label: `alert ${m.alert_id}: ${CAUSES[m.cause] || m.kind.replace(/_/g, " ")}`, cause: m.cause, kind: m.kind };
    });
    const markAt = new Map(marks.map((m) => [m.from, m]));
    const series = [
      { key: "price", label: "price", className: "price", values: curve.map((i) => i.price) },
      { key: "threshold", label: "price threshold", className: "threshold", values: curve.map((i) => i.price_threshold) },
      { key: "import", label: "grid import price", className: "import", values: curve.map((i) => i.import_price) },
      { key: "export", label: "grid export price", className: "export", values: curve.map((i) => i.export_price) },
    ].filter((s) => s.values.some((v) => v !== null));
    const day = 86400e3;
    $("history-chart").hidden = priced === 0;
    window.MicroclearChart.create($("history-chart"), {
      title: `prices from ${h.first_day} to ${h.last_day} against the price threshold and the grid's prices`,
      starts: curve.map((i) => i.start),
      end: h.prices.end,
      series,
      marks,
      minIntervals: Math.max(1, Math.round(3600e3 / step)),
      tip: $("history-tip"),
      buttons: { zoomIn: $("zoom-in"), zoomOut: $("zoom-out"), reset: $("zoom-reset") },
      label: (k, span) => (span * step > day ? when(curve[k].start).slice(5) : when(curve[k].start).slice(11)),
      describe: (k) => {
        const i = curve[k];
        const parts = series.map((s) => `${s.label} ${fmt(s.values[k])}`).join(", ");
        const m = markAt.get(k);
        const run = i.run_id === null ? "no run cleared it before it began" : `run ${i.run_id}`;
        return `${when(i.start)} – ${when(i.end).slice(11)}: ${parts} (${run})${m ? `; ${m.label}` : ""}`;
      },
      onView: (a, b) => {
        $("history-view").textContent = curve.length ? `showing ${when(curve[a].start)} – ${when(curve[b - 1].end)}` : "";
      },
    });
    $("history-chart").dataset.marks = String(marks.length);
    const cur = h.currency;
    const money = (x) => (x === null || x === undefined ? "–" : `${x} ${cur}`);
    fill($("history-days").tBodies[0], h.days, (tr, d) => {
      tr.dataset.day = d.day;
      cell(tr, d.day);
      cell(tr, String(d.intervals));
      cell(tr, String(d.unsettled_intervals));
      const side = d.community;
      cell(tr, money(side ? side.payments : d.own && d.own.payment), "payments");
      cell(tr, money(side ? side.imbalance : d.own && d.own.imbalance));
      cell(tr, money(side && side.grid_cost));
      cell(tr, money(side && side.balance));
      const td = cell(tr, "");
      const button = document.createElement("button");
      button.type = "button";
      button.className = "download";
      button.textContent = "Download CSV";
      button.title = `the statement of ${d.day}, line by line`;
      button.addEventListener("click", () => download(d).catch((e) => showHistoryError(`statement of ${d.day}: ${e.message}`)));
      td.appendChild(button);
    });
    $("history-alerts-part").hidden = !admin; // an agent sees no alerts
    $("history-no-alerts").hidden = h.alerts.length > 0;
    $("history-alerts").replaceChildren(
      ...h.alerts.map((a) => {
        const li = document.createElement("li");
        li.dataset.alertId = String(a.id);
        li.className = `alert-${a.kind}`;
        li.textContent = `${when(a.at)}: ${a.detail}`;
        return li;
      }),
    );
  }

  // a day's statement as CSV, fetched with the token (never in the address) and saved as a file
  async function download(d) {
    const q = new URLSearchParams({ from: d.start, to: d.end, format: "csv" });
    const blob = await (await api(`/communities/${cid}/statements?${q}`)).blob();
    const url = URL.createObjectURL(blob);
    const a = document.createElement("a");
    a.href = url;
    a.download = `statement-${cid}-${d.day}.csv`;
    document.body.appendChild(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(url), 1000);
  }

  // --- a job's progress as server-sent events -------------------------------------------

  async function follow(jobId) {
    const controller = new AbortController();
    streams.set(jobId, controller);
    try {
      const r = await api(`/jobs/${jobId}/events`, { signal: controller.signal });
      const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
      let buffer = "";
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buffer += value;
        let cut;
        while ((cut = buffer.indexOf("\n\n")) >= 0) {
          const block = buffer.slice(0, cut);
          buffer = buffer.slice(cut + 2);
          const event = /^event: (.*)$/m.exec(block);
          const data = /^data: (.*)$/m.exec(block);
          if (!event || !data) continue;
          const job = JSON.parse(data[1]);
          if (event[1] === "end") {
            refresh();
          } else {
            renderJob(job);
          }
        }
      }
    } catch (e) {
      if (e.name !== "AbortError") console.warn(`job ${jobId}: progress stream closed (${e.message})`);
    } finally {
      streams.delete(jobId);
    }
  }

  // --- the loop -------------------------------------------------------------------------

  async function refresh() {
    if (!token || document.hidden) return; // a hidden tab asks again when it is shown
    const mine = session;
    inflight += 1;
    $("board").setAttribute("aria-busy", "true");
    try {
      const data = await (await api(`/communities/${cid}/dashboard/data`, { cache: "no-cache" })).json();
      if (mine !== session) return; // asked for before a sign-in or forget: not this viewer's
      showError("");
      render(data);
    } catch (e) {
      if (mine !== session) return;
      if (e instanceof ApiError && (e.status === 401 || e.status === 403)) {
        sessionStorage.removeItem(KEY);
        token = null;
        showLogin(`The token was refused: ${e.message}`);
      } else if (e instanceof ApiError && e.status === 404) {
        stop(); // nothing will appear at this address: say so once, stop asking
        $("board").hidden = true;
        $("units").hidden = true;
        $("summary").textContent = `There is no community ${cid}.`;
        showError(`Could not load the dashboard: ${e.message}. Check the address (the number after /communities/).`);
      } else {
        showError(`Could not load the dashboard: ${e.message}`);
      }
    } finally {
      inflight -= 1;
      if (inflight === 0) $("board").setAttribute("aria-busy", "false");
    }
  }

  function stop() {
    session += 1;
    if (timer !== null) clearInterval(timer);
    timer = null;
    for (const c of streams.values()) c.abort();
  }

  function start() {
    stop();
    refresh();
    timer = setInterval(refresh, REFRESH_MS);
  }

  $("tz").textContent = tz;
  $("forget").addEventListener("click", forget);
  $("history-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    loadHistory();
  });
  document.addEventListener("visibilitychange", () => {
    if (!document.hidden && timer !== null) refresh();
  });
  $("login-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const value = $("token-input").value.trim();
    $("token-input").value = "";
    if (!value) return;
    sessionStorage.setItem(KEY, value);
    token = value;
    start();
  });
  token = takeTokenFromAddress();
  if (token) start();
  else showLogin("");
})();
