/* shimmylab dashboard: the small client layer (fetch + DOM, no framework). Writes go to the REST API with the
   session cookie and the X-CSRF-Token header; errors of the API ({error: {code, message, field}}) are shown next
   to the form field they name. */
"use strict";
const shimmy = (() => {
  const csrf = document.querySelector('meta[name="csrf-token"]')?.content || "";
  const $ = (sel, root = document) => root.querySelector(sel);
  const fmt = (x, d = 4) => (x === null || x === undefined || !isFinite(x)) ? "–" : Number(x).toPrecision(d).replace(/\.?0+(e|$)/, "$1");
  const pm = (x, s, d = 4) => s === null || s === undefined ? fmt(x, d) : `${fmt(x, d)} ± ${fmt(s, 2)}`;
  const esc = (s) => String(s).replace(/[&<>"']/g, (c) => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}[c]));
  const plotCfg = {responsive: true, displaylogo: false};
  const layoutBase = {margin: {l: 60, r: 20, t: 20, b: 50}, font: {family: "system-ui, sans-serif", size: 12},
                      paper_bgcolor: "rgba(0,0,0,0)", plot_bgcolor: "#fff"};

  async function api(method, url, body) {
    const opts = {method, headers: {"Accept": "application/json"}, credentials: "same-origin"};
    if (method !== "GET") opts.headers["X-CSRF-Token"] = csrf;
    if (body instanceof FormData) opts.body = body;
    else if (body !== undefined) { opts.body = JSON.stringify(body); opts.headers["Content-Type"] = "application/json"; }
    const r = await fetch(url, opts);
    let data = null;
    try { data = await r.json(); } catch (e) { data = null; }
    return {status: r.status, ok: r.ok, data};
  }

  function errorOf(data) {
    const e = (data && (data.error || data.detail)) || {};
    if (Array.isArray(e)) return {message: e.map((d) => d.msg).join("; "), field: null};
    return {message: e.message || JSON.stringify(data), field: e.field || null};
  }

  function clearErrors(form) { form.querySelectorAll("[data-error-for]").forEach((el) => { el.textContent = ""; }); }

  function showError(form, data, fallback) {
    const {message, field} = errorOf(data);
    const name = field ? String(field).split(".").pop() : null;
    const slot = name && form.querySelector(`[data-error-for="${name}"]`);
    if (slot) { slot.textContent = message; slot.closest("label")?.classList.add("invalid"); }
    else if (fallback) fallback.textContent = message;
    return message;
  }

  // ------------------------------------------------------------------ run: the spectrum of each channel
  // Wired by data attributes (no inline script): #spectra[data-widget="channel-spectra"] names the run and the
  // bands; each channel is an element with data-channel (the rows of #channels-table, or #spectra itself for a
  // single-channel run) giving its title and the half widths of its feature bands, computed by the server.
  // The PSDs and features come from GET /api/v1/runs/{id}/channels/{n}/spectrum.
  const nearest = (xs, x) => xs.reduce((k, v, i) => (Math.abs(v - x) < Math.abs(xs[k] - x) ? i : k), 0);

  function bandPlot(el, psd, band, peak) {
    const [lo, hi] = band, f = psd.frequency, p = psd.psd;
    const shown = p.filter((v, i) => f[i] >= lo && f[i] <= hi && v > 0);
    const traces = [{x: f, y: p, type: "scatter", mode: "lines", name: "PSD", line: {color: "#1f5fa8", width: 1.3},
                     hovertemplate: "%{x:.2f} Hz<br>%{y:.3e} (m/s)²/Hz<extra></extra>"}];
    const shapes = [];
    if (peak && peak.f !== null && peak.f !== undefined) {
      const B = peak.half || 0;
      shapes.push({type: "rect", xref: "x", yref: "paper", x0: peak.f - B, x1: peak.f + B, y0: 0, y1: 1, layer: "below",
                   fillcolor: "rgba(230,140,20,0.18)", line: {width: 0}, showlegend: true, name: `${peak.sym} ± ${fmt(B, 2)} Hz`});
      shapes.push({type: "line", xref: "x", yref: "paper", x0: peak.f, x1: peak.f, y0: 0, y1: 1,
                   line: {color: "#c0392b", dash: "dash", width: 1.5}});
      const k = nearest(f, peak.f);
      traces.push({x: [peak.f], y: [p[k]], type: "scatter", mode: "markers", name: `${peak.sym} = ${pm(peak.f, peak.std)} Hz`,
                   marker: {color: "#c0392b", size: 10, symbol: "diamond"}, meta: "peak", hovertemplate: `${peak.hover}<extra></extra>`});
    }
    const lines = (peak.lines || []).filter((ln) => ln.frequency_hz >= f[0] && ln.frequency_hz <= f[f.length - 1]);
    if (lines.length) {
      lines.forEach((ln) => shapes.push({type: "line", xref: "x", yref: "paper", x0: ln.frequency_hz, x1: ln.frequency_hz,
                                          y0: 0, y1: 1, layer: "below", line: {color: "#7d3c98", dash: "dot", width: 1}}));
      traces.push({x: lines.map((ln) => ln.frequency_hz), y: lines.map((ln) => p[nearest(f, ln.frequency_hz)]),
                   type: "scatter", mode: "markers", name: `lines taken out (${lines.length})`, meta: "lines",
                   marker: {color: "#7d3c98", size: 9, symbol: "x-thin-open", line: {width: 2}},
                   text: lines.map((ln) => `${ln.source}: ${fmt(ln.frequency_hz, 3)} Hz, ${fmt(ln.amplitude, 3)} m/s`),
                   hovertemplate: "%{text}<extra>taken out</extra>"});
    }
    const logs = shown.map(Math.log10), range = logs.length ? [Math.min(...logs) - 0.3, Math.max(...logs) + 0.4] : undefined;
    const narrow = el.clientWidth < 440;  // a phone: the legend above the plot, not over the PSD
    return Plotly.newPlot(el, traces, {...layoutBase, shapes, margin: {l: 62, r: 12, t: narrow ? 10 : 34, b: 48}, showlegend: true,
      title: narrow ? undefined : {text: peak.title, font: {size: 13}, x: 0.01, xanchor: "left"},
      legend: narrow ? {orientation: "h", x: 0, y: 1.02, yanchor: "bottom"} : {x: 1, xanchor: "right", y: 1, bgcolor: "rgba(255,255,255,0.8)"},
      xaxis: {title: {text: "frequency [Hz]"}, range: [lo, hi]},
      yaxis: {title: {text: "velocity PSD [(m/s)²/Hz]"}, type: "log", exponentformat: "power", range,
              dtick: range && range[1] - range[0] > 2.5 ? 1 : undefined}}, plotCfg);
  }

  function channelSpectra(box) {
    const run = box.dataset.run, bands = (s) => s.split(",").map(Number);
    const mainBand = bands(box.dataset.mainBand), bendBand = bands(box.dataset.bendingBand);
    const rows = [...document.querySelectorAll("#channels-table tbody tr[data-channel]")];
    const defs = rows.length ? rows : [box];
    const mainEl = $("#spectrum", box), bendEl = $("#spectrum-bending", box), status = $("#spectrum-status", box);
    const title = $("#spectrum-title"), cache = new Map();
    let current = null;
    const num = (v) => (v === undefined ? null : Number(v));

    async function show(n) {
      const def = defs.find((d) => d.dataset.channel === String(n)) || defs[0];
      n = def.dataset.channel; current = n;
      rows.forEach((r) => { const on = r === def; r.classList.toggle("sel", on); r.querySelector("button.pick")?.setAttribute("aria-pressed", String(on)); });
      if (title) title.textContent = `Spectrum of ${def.dataset.title}`;
      delete box.dataset.drawn;
      status.textContent = cache.has(n) ? "" : `loading the spectrum of channel ${n}…`;
      let d = cache.get(n);
      if (!d) {
        const r = await api("GET", `/api/v1/runs/${run}/channels/${n}/spectrum`);
        if (current !== n) return;
        if (!r.ok) { status.textContent = `channel ${n}: ${errorOf(r.data).message}`; status.className = "error small"; return; }
        d = r.data; cache.set(n, d);
      }
      status.textContent = ""; status.className = "muted small";
      const feats = d.channel.features || {}, m = feats.main, b = feats.bending;
      const lines = (feats.conditioning || {}).lines || [];
      const peaks = [];
      const mainPeak = m ? {f: m.frequency_hz, std: m.frequency_std, sym: "f_d", half: num(def.dataset.mainHalfBand), lines,
        title: `main band ${mainBand[0]}–${mainBand[1]} Hz`,
        hover: `f_d = ${pm(m.frequency_hz, m.frequency_std)} Hz<br>A_d = ${pm(m.amplitude, m.amplitude_std, 3)} m/s<br>ζ_d = ${m.zeta === null ? "unresolved" : pm(m.zeta, m.zeta_std, 3)}`}
        : {f: null, lines, title: `main band ${mainBand[0]}–${mainBand[1]} Hz (${d.channel.role} channel: not fitted)`};
      if (m && m.frequency_hz !== null) peaks.push("f_d");
      const withBending = Boolean(d.bending_psd && b && b.available);
      bendEl.hidden = !withBending;
      box.querySelector(".spectra").classList.toggle("two", withBending);
      const drawn = [bandPlot(mainEl, d.psd, mainBand, mainPeak)];
      if (withBending) {
        peaks.push("f_b");
        drawn.push(bandPlot(bendEl, d.bending_psd, bendBand, {f: b.frequency_hz, std: b.frequency_std, sym: "f_b", lines,
          half: num(def.dataset.bendingHalfBand), title: `bending band ${bendBand[0]}–${bendBand[1]} Hz`,
          hover: `f_b = ${pm(b.frequency_hz, b.frequency_std)} Hz<br>A_b = ${pm(b.amplitude, b.amplitude_std, 3)} m/s<br>ζ_b = ${pm(b.zeta, b.zeta_std, 3)}`}));
      } else {
        Plotly.purge(bendEl);
        if (b && !b.available) status.textContent = `No bending peak: ${b.reason || "unavailable"}.`;
      }
      await Promise.all(drawn);
      if (current !== n) return;
      box.dataset.drawn = n;
      box.dataset.peaks = peaks.join(",");
    }

    rows.forEach((r) => r.addEventListener("click", (e) => {
      if (e.target.closest("a")) return;
      show(r.dataset.channel);
      history.replaceState(null, "", `#channel-${r.dataset.channel}`);
      const at = box.getBoundingClientRect(), vh = window.innerHeight;  // bring the plots into view (a phone)
      if (at.top < 0 || at.bottom > vh) (at.height <= vh ? box : title || box).scrollIntoView({behavior: "smooth", block: at.height <= vh ? "end" : "start"});
    }));
    const wanted = /^#channel-(\d+)$/.exec(location.hash);
    show(wanted ? wanted[1] : (defs.find((d) => d.dataset.primary === "true") || defs[0]).dataset.channel);
  }

  // ------------------------------------------------------------------ upload
  // A multi-record UFF file (a PSV scan) is listed by POST /api/v1/runs/inspect into #records-table: one row per
  // record (label, point, signal kind, quantity, samples). Only vibrometer time records ("response") get a role and
  // a position (pre-filled where the file's clamp-frame geometry rule applies); the upload then sends the mapping as
  // `channels`, by scan point (by record where a point has several vibrometer records).
  const ROLES = [["", "not used"], ["lateral", "lateral"], ["torsion", "torsion"], ["other", "other"]];

  function recordRow(rec, onePerPoint) {
    const tr = document.createElement("tr");
    tr.dataset.record = rec.record; tr.dataset.point = rec.point; tr.dataset.kind = rec.kind;
    tr.className = rec.vibration ? "vib" : (rec.kind === "reference" ? "ref" : "spec");
    const quantity = rec.unit ? `${rec.quantity} [${rec.unit}]` : rec.quantity;
    tr.innerHTML = `<td class="num">${rec.record}</td><td class="num">${rec.point}</td><td class="label">${esc(rec.label || "–")}</td>` +
      `<td class="kind">${esc(rec.kind_name)}</td><td>${esc(quantity)}</td><td class="num">${rec.n_samples}</td>`;
    const roleCell = document.createElement("td"), posCell = document.createElement("td");
    if (rec.vibration) {
      const sel = document.createElement("select");
      sel.className = "role-select"; sel.setAttribute("aria-label", `role of record ${rec.record} (point ${rec.point})`);
      ROLES.forEach(([v, t]) => sel.insertAdjacentHTML("beforeend", `<option value="${v}">${t}</option>`));
      sel.value = rec.role || "";
      const pos = document.createElement("input");
      pos.className = "position"; pos.inputMode = "decimal"; pos.setAttribute("aria-label", `position of record ${rec.record} [m]`);
      if (rec.position !== null && rec.position !== undefined) pos.value = String(rec.position);
      roleCell.append(sel); posCell.append(pos);
      tr.dataset.by = onePerPoint ? "point" : "record";
    } else {
      roleCell.innerHTML = `<span class="muted small">${rec.kind === "reference" ? "reference: goes with point " + rec.point : "not a vibration record"}</span>`;
    }
    tr.append(roleCell, posCell);
    const err = document.createElement("td"); err.className = "err small"; err.colSpan = 8; err.hidden = true;
    const errRow = document.createElement("tr"); errRow.className = "row-error"; errRow.append(err);
    return [tr, errRow];
  }

  function upload(defaults) {
    const form = $("#upload-form"), drop = $("#drop"), input = $("#file"), gear = $("#gear");
    const bar = $("#progress"), barText = $("#progress-text"), msg = $("#upload-message");
    const box = $("#records"), tbody = $("#records-table tbody"), note = $("#records-note"), status = $("#records-status");
    let file = null, listing = null, token = 0;
    const zm = () => { const v = form.elements.z_m.value.trim(); return v || String((defaults[gear.value] || {}).z_m ?? ""); };

    async function inspect(f) {
      listing = null; box.hidden = true; tbody.innerHTML = ""; status.textContent = "";
      if (!f || /\.(csv|txt)$/i.test(f.name)) return;
      const mine = ++token, body = new FormData();
      body.append("file", f, f.name);
      if (zm()) body.append("z_m", zm());
      status.textContent = "reading the file's records…";
      const r = await api("POST", "/api/v1/runs/inspect", body);
      if (mine !== token) return;
      status.textContent = "";
      if (!r.ok) { status.className = "error small"; status.textContent = errorOf(r.data).message; return; }
      status.className = "muted small";
      if (r.data.n_records < 2) return;  // one record: nothing to choose
      listing = r.data;
      const perPoint = {};
      listing.records.filter((x) => x.vibration).forEach((x) => { perPoint[x.point] = (perPoint[x.point] || 0) + 1; });
      listing.records.forEach((rec) => tbody.append(...recordRow(rec, perPoint[rec.point] === 1)));
      const nVib = listing.records.filter((x) => x.vibration).length;
      note.textContent = `${listing.n_records} records, ${nVib} vibrometer time record(s) at ${listing.points.length} scan point(s). ` +
        (listing.geometry === "scanning_head" ? "The file's geometry is in the scanning head's frame, not the clamp frame: give each record you use a role and a position."
          : listing.geometry === "clamp" ? "Roles and positions are pre-filled from the file's geometry (clamp frame); change them as needed."
          : "The file has no geometry: give each record you use a role and a position.");
      box.dataset.geometry = listing.geometry;
      box.hidden = false;
    }

    function mapping() {
      if (!listing) return null;
      const out = [];
      tbody.querySelectorAll("tr.vib").forEach((tr) => {
        const role = tr.querySelector("select.role-select").value;
        if (!role) return;
        const pos = tr.querySelector("input.position").value.trim();
        const spec = tr.dataset.by === "point" ? {point: Number(tr.dataset.point)} : {record: Number(tr.dataset.record)};
        spec.role = role;
        if (pos !== "") spec.position = Number(pos);
        spec._row = tr;
        out.push(spec);
      });
      return out;
    }

    function channelError(data, specs) {
      const {message, field} = errorOf(data);
      const m = /^channels\[(\d+)\]/.exec(field || "");
      const row = m && specs && specs[Number(m[1])] && specs[Number(m[1])]._row;
      if (!row) return false;
      const cell = row.nextElementSibling.querySelector("td.err");
      cell.textContent = message; cell.hidden = false;
      return true;
    }

    const setFile = (f) => { file = f; $("#file-name").textContent = f ? `${f.name} (${(f.size / 1048576).toFixed(2)} MiB)` : ""; inspect(f); };
    const applyDefaults = () => {
      const d = defaults[gear.value] || {};
      form.querySelectorAll("[data-default]").forEach((el) => {
        const v = d[el.dataset.default];
        if (v !== undefined) el.placeholder = `${v} (gear default)`;
        else if (!el.dataset.fallback) el.placeholder = "";
        else el.placeholder = el.dataset.fallback;
      });
    };
    form.querySelectorAll("[data-default]").forEach((el) => { if (el.placeholder) el.dataset.fallback = el.placeholder; });
    gear.addEventListener("change", applyDefaults); applyDefaults();
    input.addEventListener("change", () => setFile(input.files[0] || null));
    ["dragenter", "dragover"].forEach((ev) => drop.addEventListener(ev, (e) => { e.preventDefault(); drop.classList.add("over"); }));
    ["dragleave", "drop"].forEach((ev) => drop.addEventListener(ev, (e) => { e.preventDefault(); drop.classList.remove("over"); }));
    drop.addEventListener("drop", (e) => { if (e.dataTransfer.files.length) setFile(e.dataTransfer.files[0]); });
    form.addEventListener("submit", (e) => {
      e.preventDefault(); clearErrors(form); form.querySelectorAll(".invalid").forEach((el) => el.classList.remove("invalid"));
      tbody.querySelectorAll("td.err").forEach((td) => { td.textContent = ""; td.hidden = true; });
      msg.textContent = ""; msg.className = "";
      if (!file) { $('[data-error-for="file"]').textContent = "Choose or drop a record file first."; return; }
      const specs = mapping();
      if (specs && !specs.length && listing.geometry !== "clamp") {
        $('[data-error-for="channels"]').textContent = "Give at least one vibrometer record a role (one of them lateral).";
        return;
      }
      const body = new FormData();
      body.append("file", file, file.name);
      new FormData(form).forEach((v, k) => { if (k !== "file" && String(v).trim() !== "") body.append(k, v); });
      if (specs && specs.length) body.append("channels", JSON.stringify(specs.map(({_row, ...s}) => s)));
      const xhr = new XMLHttpRequest();
      xhr.open("POST", "/api/v1/runs");
      xhr.setRequestHeader("X-CSRF-Token", csrf);
      xhr.setRequestHeader("Accept", "application/json");
      bar.hidden = false; bar.value = 0;
      xhr.upload.addEventListener("progress", (ev) => {
        if (ev.lengthComputable) { bar.value = 100 * ev.loaded / ev.total; barText.textContent = `${Math.round(bar.value)} % of ${(ev.total / 1048576).toFixed(2)} MiB sent`; }
      });
      xhr.upload.addEventListener("load", () => { barText.textContent = "sent; computing the features…"; });
      xhr.addEventListener("load", () => {
        let data = null; try { data = JSON.parse(xhr.responseText); } catch (err) { data = null; }
        if (xhr.status === 201) { barText.textContent = "stored"; window.location.assign(`/runs/${data.run_id}`); }
        else if (xhr.status === 200 && data) {
          msg.className = "warn";
          msg.innerHTML = `This file was already uploaded with the same metadata: <a id="existing-run" href="/runs/${data.run_id}">run ${data.run_id}</a>.`;
          barText.textContent = "";
        } else {
          msg.className = "error"; barText.textContent = "";
          if (channelError(data, specs)) msg.textContent = "A record's role or position was refused: see the table.";
          else showError(form, data, msg);
        }
      });
      xhr.addEventListener("error", () => { msg.className = "error"; msg.textContent = "The upload failed (network)."; });
      xhr.send(body);
    });
  }

  // ------------------------------------------------------------------ calibrations
  function heat(el, names, z, title) {
    Plotly.newPlot(el, [{type: "heatmap", x: names, y: names, z, zmin: -1, zmax: 1, colorscale: "RdBu", reversescale: true,
      text: z.map((row) => row.map((v) => v === null ? "" : v.toFixed(2))), texttemplate: "%{text}", hovertemplate: "%{y} / %{x}: %{z:.3f}<extra></extra>"}],
      {...layoutBase, margin: {l: 90, r: 10, t: 10, b: 80}, yaxis: {autorange: "reversed"}, title}, plotCfg);
  }

  // Every feature a calibration can weigh, in the order of calibration.fit.FEATURE_NAMES, and its label.
  const FEATURE_ORDER = ["lateral.frequency", "lateral.amplitude", "lateral.zeta", "bending.frequency", "bending.amplitude",
                         "bending.zeta", "torsion.frequency", "torsion.amplitude", "torsion.zeta"];
  const FEATURE_LABEL = {"lateral.frequency": "f_d", "lateral.amplitude": "A_d", "lateral.zeta": "ζ_d",
                         "bending.frequency": "f_b", "bending.amplitude": "A_b", "bending.zeta": "ζ_b",
                         "torsion.frequency": "f_d torsion", "torsion.amplitude": "A_d torsion", "torsion.zeta": "ζ_d torsion"};

  // A run's normalised residuals by feature name: every channel's (the calibration result's ``channels`` rows), or the
  // legacy first-lateral keys of results stored before channels.
  function featureResiduals(r) {
    const out = {};
    if (Array.isArray(r.channels) && r.channels.length) {
      // a second channel of the same role is named by its place in the run (the same across runs)
      r.channels.forEach((ch, i) => Object.entries(ch.residuals || {}).forEach(([name, v]) => {
        if (typeof v !== "number") return;
        out[name in out ? `${name} (channel ${i + 1})` : name] = v;
      }));
      return out;
    }
    ["frequency", "amplitude", "zeta"].forEach((k) => { if (typeof r[k] === "number") out[`lateral.${k}`] = r[k]; });
    return out;
  }

  function calibration(corr, residuals) {
    const names = Object.keys(corr);
    if (names.length) heat(document.getElementById("correlation"), names, names.map((a) => names.map((b) => corr[a][b] ?? null)));
    else $("#correlation").textContent = "No correlation matrix (fewer than two parameters, or no covariance).";
    const el = document.getElementById("residuals");
    if (!residuals.length) { el.textContent = "No residuals."; return; }
    const runLabel = (r) => `run ${r.run ?? r.run_id}`;
    const cond = (r) => `L1 ${fmt(r.strut_outer_length, 3)} m, V ${fmt(r.speed, 3)} m/s`;
    const perRun = residuals.map(featureResiduals);
    const features = FEATURE_ORDER.filter((k) => perRun.some((m) => k in m))
      .concat([...new Set(perRun.flatMap(Object.keys))].filter((k) => !FEATURE_ORDER.includes(k)));
    const traces = features.map((k) => ({type: "bar", name: FEATURE_LABEL[k] || k, meta: k, x: residuals.map(runLabel),
                                         y: perRun.map((m) => m[k] ?? null), text: residuals.map(cond), textposition: "none",
                                         hovertemplate: "%{x}: %{text}<br>%{y:.2f} σ<extra>%{fullData.name}</extra>"}));
    Plotly.newPlot(el, traces, {...layoutBase, barmode: "group", yaxis: {title: {text: "(model − measured) / σ"}, zeroline: true}, xaxis: {automargin: true},
      shapes: [-2, 2].map((y) => ({type: "line", xref: "paper", x0: 0, x1: 1, y0: y, y1: y, line: {dash: "dot", color: "#999"}}))}, plotCfg);
  }

  function pollJob(id, statusEl, onDone) {
    const tick = async () => {
      const r = await api("GET", `/api/v1/jobs/${id}`);
      if (!r.ok) { statusEl.textContent = `job ${id}: ${errorOf(r.data).message}`; return; }
      const j = r.data, p = j.progress || {};
      statusEl.innerHTML = `job <a href="/jobs">${j.id}</a>: <span class="status status-${j.status}" data-job-status>${j.status}</span>` +
        (p.stage ? ` · ${esc(p.stage)}` : "") + (p.evaluations ? ` · ${p.evaluations} evaluations` : "") +
        (j.calibration_id ? ` · <a href="/calibrations/${j.calibration_id}">calibration ${j.calibration_id}</a>` : "") +
        (j.error ? ` · <span class="error">${esc(j.error)}</span>` : "");
      if (["succeeded", "failed", "skipped"].includes(j.status)) { if (onDone) onDone(j); } else setTimeout(tick, 500);
    };
    tick();
  }

  function recalibrate() {
    const form = $("#recalibrate"), status = $("#job-status");
    form.addEventListener("submit", async (e) => {
      e.preventDefault(); clearErrors(form);
      const fd = new FormData(form), body = {gear: fd.get("gear")};
      const vary = String(fd.get("vary") || "").split(/[\s,]+/).filter(Boolean);
      if (vary.length) body.vary = vary;
      status.textContent = "submitting…";
      const r = await api("POST", "/api/v1/calibrations", body);
      if (r.status !== 202) { status.textContent = ""; showError(form, r.data, status); return; }
      pollJob(r.data.job_id, status);
    });
  }

  function jobs() {
    document.querySelectorAll('#jobs tr[data-status="queued"], #jobs tr[data-status="running"]').forEach((row) => {
      const cell = row.querySelector("td:nth-child(4)");
      pollJob(row.dataset.jobId, cell, (j) => {
        row.dataset.status = j.status;
        const cancel = row.querySelector("form.cancel-job");  // finished: nothing left to cancel
        if (cancel) cancel.remove();
      });
    });
  }

  // ------------------------------------------------------------------ gears
  function gearForm() {
    const form = $("#gear-form"), msg = $("#gear-message");
    form.addEventListener("submit", async (e) => {
      e.preventDefault(); clearErrors(form); msg.textContent = "";
      const fd = new FormData(form);
      if (!String(fd.get("name") || "").trim()) fd.delete("name");
      const r = await api("POST", "/api/v1/gears", fd);
      if (r.status === 201 || r.status === 200) {
        msg.className = "ok";
        msg.innerHTML = `${r.status === 201 ? "Registered" : "Already registered as"} <a href="/gears/${esc(r.data.name)}?version=${r.data.version}">${esc(r.data.name)} v${r.data.version}</a>.`;
      } else {
        const {message, field} = errorOf(r.data);
        $('[data-error-for="file"]', form).textContent = field && field !== "file" ? `${field}: ${message}` : message;
      }
    });
  }

  // ------------------------------------------------------------------ predictions
  function fillGears(select, gears) {
    Object.keys(gears).forEach((g) => { const o = document.createElement("option"); o.textContent = g; select.appendChild(o); });
    // the gear asked for in the address, else the first calibrated gear (its "latest" calibration exists)
    const want = new URLSearchParams(location.search).get("gear");
    const calibrated = Object.keys(gears).find((g) => gears[g].calibrated);
    if (want && gears[want]) select.value = want;
    else if (calibrated) select.value = calibrated;
  }

  // a horizontal legend under the x axis's title, at the bottom of the figure in pixels (a legend placed in plot
  // fractions lands on the axis title when the plot is short, as on a phone), with the bottom margin to hold both
  function legendBelow(el, margin) {
    const narrow = el.clientWidth < 440;
    return {margin: {...margin, b: narrow ? 120 : 90},
            legend: {orientation: "h", x: 0, xanchor: "left", y: 0, yref: "container", yanchor: "bottom"}};
  }

  function linspace(lo, hi, n) { return Array.from({length: n}, (_, i) => lo + (hi - lo) * i / (n - 1)); }

  function predictions(gears, tested) {
    const form = $("#predict-form"), gear = $("#p-gear"), err = $("#p-error"), busy = $("#p-busy");
    fillGears(gear, gears);
    const qs = new URLSearchParams(location.search);
    if (qs.get("calibration")) $("#p-cal").value = qs.get("calibration");
    const init = () => {
      const g = gears[gear.value], env = g.envelope;
      const mid = (env.strut_outer_length.lo + env.strut_outer_length.hi) / 2;
      if (!$("#p-length").value) $("#p-length").value = Number(mid.toFixed(4));
      if (!$("#p-speed").value) $("#p-speed").value = Number(((env.speed.lo + env.speed.hi) / 2).toFixed(3));
      $("#p-load").placeholder = `${g.load} (gear default)`;
    };
    gear.addEventListener("change", () => { $("#p-length").value = ""; $("#p-speed").value = ""; init(); });
    init();
    let curveKey = null, requestToken = 0;
    form.addEventListener("submit", async (e) => {
      e.preventDefault(); clearErrors(form); err.textContent = ""; busy.textContent = "computing…";
      const fd = new FormData(form), params = new URLSearchParams();
      for (const [k, v] of fd) if (String(v).trim() !== "") params.set(k, String(v).trim());
      // the verdict, critical speeds and modes first (no bench features: tens of ms), then the predicted
      // bench features in a second request (the spectra and peak fits), so the form answers at once
      const token = ++requestToken;
      params.set("features", "false");
      const r = await api("GET", `/api/v1/predictions?${params}`);
      if (token !== requestToken) return;  // a newer request owns the form
      busy.textContent = "";
      if (!r.ok) { showError(form, r.data, err); return; }
      showPrediction(r.data);
      drawCycles(gears[params.get("gear")], params, r.data, token, () => requestToken);
      const key = `${params.get("gear")}|${params.get("load") || ""}|${params.get("calibration")}`;
      if (key !== curveKey) { curveKey = key; drawCurve(gears[params.get("gear")], params, tested[params.get("gear")] || [], r.data); }
      else markCondition(r.data);
      $("#p-fd").textContent = $("#p-ad").textContent = "computing…";
      params.set("features", "true");
      params.set("calibration", String(r.data.calibration_id));  // the verdict's calibration, not a newer one
      const rf = await api("GET", `/api/v1/predictions?${params}`);
      if (token !== requestToken) return;
      showFeatures(rf.ok ? rf.data.predicted : null);
      if (!rf.ok) $("#p-fd").textContent = `not available: ${errorOf(rf.data).message}`;
    });
    form.requestSubmit();
  }

  function showFeatures(q) {
    $("#p-fd").textContent = q ? `${pm(q.frequency_hz, q.frequency_std)} Hz` : "–";
    $("#p-ad").textContent = q ? `${pm(q.amplitude, q.amplitude_std, 3)} m/s` : "–";
    $("#p-fd").dataset.ready = $("#p-ad").dataset.ready = String(Boolean(q));
    $("#p-fd").dataset.value = q ? String(q.frequency_hz) : "";
    $("#p-ad").dataset.value = q ? String(q.amplitude) : "";
  }

  function showPrediction(p) {
    $("#verdict-card").hidden = false;
    const v = $("#verdict");
    v.textContent = p.stable ? "Stable" : "Shimmy (unstable)";
    v.className = `verdict ${p.stable ? "ok" : "bad"}`;
    v.dataset.stable = String(p.stable);
    const c = p.condition;
    v.insertAdjacentHTML("beforeend", ` <span class="small muted">at L1 = ${fmt(c.strut_outer_length)} m, V = ${fmt(c.speed)} m/s, F_z = ${fmt(c.load)} N</span>`);
    $("#p-stable").textContent = `${(100 * p.probability_stable).toFixed(1)} % (${p.n_samples} samples, ${p.uncertainty})`;
    $("#p-calid").innerHTML = `<a href="/calibrations/${p.calibration_id}">${p.calibration_id}</a> (${esc(p.variant)} variant)`;
    showFeatures(p.predicted);
    const crit = $("#critical tbody"); crit.innerHTML = "";
    (p.critical_speeds || []).forEach((s) => {
      const ci = s.ci95 || [null, null];
      crit.insertAdjacentHTML("beforeend", `<tr class="crit"><td>${esc(s.label)}</td><td class="num vcrit" data-speed="${s.speed}">${pm(s.speed, s.std)}</td>` +
        `<td class="num">${fmt(ci[0])} – ${fmt(ci[1])}</td><td>${esc(s.direction)}</td><td class="num">${fmt(s.frequency_hz)}</td></tr>`);
    });
    if (!(p.critical_speeds || []).length) crit.innerHTML = `<tr><td colspan="5" class="muted">No critical speed in ${fmt(p.speed_range[0])}–${fmt(p.speed_range[1])} m/s.</td></tr>`;
    const modes = $("#modes tbody"); modes.innerHTML = "";
    (p.modes || []).forEach((m) => modes.insertAdjacentHTML("beforeend",
      `<tr><td>${esc(m.label || "")}</td><td class="num">${fmt(m.frequency_hz)}</td><td class="num ${m.damping_ratio < 0 ? "bad" : ""}">${fmt(m.damping_ratio, 3)}</td></tr>`));
  }

  // the condition the curve's diamond marks, and the newest curve request: an older curve that answers late is
  // dropped, so the curve, its diamond and its note always come from the same request
  let curveCondition = null, curveToken = 0;
  function markCondition(p) {
    const el = document.getElementById("curve");
    curveCondition = p.condition;
    if (!el.data) return;
    const c = p.condition, i = el.data.findIndex((t) => t.name === "your condition");
    if (i >= 0) Plotly.restyle(el, {x: [[c.strut_outer_length]], y: [[c.speed]]}, [i]);
  }

  async function drawCurve(g, params, tested, first) {
    const el = document.getElementById("curve"), note = $("#curve-note");
    const env = g.envelope.strut_outer_length, lengths = linspace(env.lo, env.hi, 9);
    const conditions = lengths.map((L) => { const c = {strut_outer_length: Number(L.toFixed(5)), speed: Number(params.get("speed"))};
                                            if (params.get("load")) c.load = Number(params.get("load")); return c; });
    const token = ++curveToken;
    curveCondition = first.condition;
    if (el.data) Plotly.purge(el);
    delete el.dataset.points;
    el.textContent = "computing the curve…";
    note.textContent = note.dataset.text || (note.dataset.text = note.textContent);
    delete note.dataset.load;
    const r = await api("POST", "/api/v1/predictions", {gear: params.get("gear"), calibration: params.get("calibration") || "latest", features: false, conditions});
    if (token !== curveToken) return;  // a newer curve owns the box and its note
    el.textContent = "";
    if (!r.ok) { el.textContent = errorOf(r.data).message; return; }
    const byLabel = {};
    r.data.items.forEach((p) => (p.critical_speeds || []).forEach((s) => {
      const ci = s.ci95 || [null, null];
      const key = `${s.label}: shimmy ${s.direction === "stabilising" ? "below" : "above"} V_crit`;
      (byLabel[key] = byLabel[key] || []).push({L: p.condition.strut_outer_length, v: s.speed, lo: ci[0], hi: ci[1]});
    }));
    const colors = ["#1f5fa8", "#c0392b", "#2a8a4a", "#8e44ad"], traces = [];
    if (!Object.keys(byLabel).length) note.textContent = `No critical speed between ${fmt(r.data.items[0].speed_range[0])} and ${fmt(r.data.items[0].speed_range[1])} m/s at any strut length of the envelope for this load: straight rolling is predicted stable throughout. Try another load.`;
    Object.entries(byLabel).forEach(([label, pts], n) => {
      const col = colors[n % colors.length];
      const withCi = pts.filter((q) => q.lo !== null && q.hi !== null);
      if (withCi.length) traces.push({x: withCi.map((q) => q.L).concat(withCi.map((q) => q.L).reverse()), y: withCi.map((q) => q.hi).concat(withCi.map((q) => q.lo).reverse()),
        fill: "toself", fillcolor: col + "30", line: {width: 0}, mode: "lines", hoverinfo: "skip", name: "95 % interval", type: "scatter"});
      traces.push({x: pts.map((q) => q.L), y: pts.map((q) => q.v), mode: "lines+markers", name: label, line: {color: col}, type: "scatter",
        hovertemplate: "L1 = %{x:.4f} m<br>V_crit = %{y:.2f} m/s<extra>" + label + "</extra>"});
    });
    const c = curveCondition;
    traces.push({x: [c.strut_outer_length], y: [c.speed], mode: "markers", name: "your condition", type: "scatter",
                 marker: {symbol: "diamond", size: 12, color: "#222"}});
    const sp = g.envelope.speed;
    const shapes = tested.map((L) => ({type: "line", xref: "x", yref: "paper", x0: L, x1: L, y0: 0, y1: 1, line: {dash: "dot", color: "#888"}}));
    const annotations = tested.map((L) => ({x: L, y: 1, xref: "x", yref: "paper", text: "tested", showarrow: false, yanchor: "bottom", font: {size: 10, color: "#666"}}));
    Plotly.newPlot(el, traces, {...layoutBase, shapes, annotations, ...legendBelow(el, {l: 60, r: 20, t: 30}),
      xaxis: {title: {text: "strut outer length L1 [m]"}}, yaxis: {title: {text: "critical speed [m/s]"}, range: [0, sp.hi * 1.6]}},
      plotCfg);
    el.dataset.points = String(r.data.items.length);
    note.dataset.load = String(r.data.items[0]?.condition.load ?? "");
  }

  // ------------------------------------------------------------------ limit cycles (bifurcation diagram)
  async function drawCycles(g, params, p, token, current) {
    const el = document.getElementById("cycles"), note = $("#cycles-note");
    if (!el) return;
    const sp = g.envelope.speed, c = p.condition;
    // the envelope's speeds, widened to the condition's critical speeds (a Hopf point past the envelope's end
    // still starts the branch through the condition: then the diagram is marked extrapolated)
    const vc = (p.critical_speeds || []).map((s) => s.speed).filter((v) => Number.isFinite(v));
    const lo = Math.min(Math.max(sp.lo, sp.hi / 40), ...vc.map((v) => 0.8 * v), 0.9 * c.speed);
    const hi = Math.max(sp.hi, ...vc.map((v) => 1.25 * v), 1.1 * c.speed);
    const q = new URLSearchParams({gear: params.get("gear"), calibration: p.calibration, strut_outer_length: c.strut_outer_length,
                                   speed_min: Number(lo.toPrecision(4)), speed_max: Number(hi.toPrecision(4)), points: 60});
    if (lo < sp.lo || hi > sp.hi) q.set("extrapolate", "true");
    if (params.get("load")) q.set("load", params.get("load"));
    el.style.display = "";
    el.textContent = "computing the limit cycles…";
    const r = await api("GET", `/api/v1/limit-cycles?${q}`);
    if (token !== current()) return;
    el.textContent = "";
    el.dataset.branches = "0";
    if (!r.ok) { el.style.display = "none"; note.textContent = errorOf(r.data).message; return; }
    const traces = [], colors = {torsional: "#b2182b", lateral: "#2166ac"}, fills = {torsional: "rgba(178,24,43,0.15)", lateral: "rgba(33,102,172,0.15)"};
    let banded = 0;
    r.data.branches.forEach((b, n) => {
      const col = colors[b.hopf.label] || "#444";
      // a calibration's band: theta amplitude +- one standard deviation (clipped at zero), over each run of orbits
      // that have one (none near a Hopf point or a fold, where the linearised band does not hold)
      const runs = [[]];
      b.points.forEach((pt) => {
        if (pt.amplitude_std && Number.isFinite(pt.amplitude_std.theta)) runs[runs.length - 1].push(pt);
        else if (runs[runs.length - 1].length) runs.push([]);
      });
      runs.filter((run) => run.length > 1).forEach((withStd) => {
        const up = withStd.map((pt) => 1e3 * (pt.amplitudes.theta + pt.amplitude_std.theta));
        const down = withStd.map((pt) => 1e3 * Math.max(pt.amplitudes.theta - pt.amplitude_std.theta, 0)).reverse();
        const xs = withStd.map((pt) => pt.parameter);
        traces.push({x: xs.concat(xs.slice().reverse()), y: up.concat(down), mode: "lines", type: "scatter", fill: "toself",
                     fillcolor: fills[b.hopf.label] || "rgba(68,68,68,0.15)", line: {width: 0}, hoverinfo: "skip",
                     name: `±1 std (${esc(b.hopf.label)})`, showlegend: banded === 0});
        banded += 1;
      });
      const pts = [{v: b.hopf.parameter, a: 0, s: b.points.length ? b.points[0].stable : false}].concat(
        b.points.map((pt) => ({v: pt.parameter, a: 1e3 * pt.amplitudes.theta, s: pt.stable})));
      let start = 0;
      for (let k = 1; k <= pts.length; k++) {
        if (k === pts.length || pts[k].s !== pts[k - 1].s) {
          const seg = pts.slice(start, Math.min(k + 1, pts.length)), stable = pts[start].s;
          traces.push({x: seg.map((q) => q.v), y: seg.map((q) => q.a), mode: "lines", type: "scatter", showlegend: false,
                       line: {color: col, dash: stable ? "solid" : "dash"},
                       hovertemplate: `V = %{x:.3f} m/s<br>theta = %{y:.2f} mrad<extra>${esc(b.hopf.label)}, ${stable ? "stable" : "unstable"}</extra>`});
          start = k;
        }
      }
      traces.push({x: [b.hopf.parameter], y: [0], mode: "markers", type: "scatter", name: `Hopf ${fmt(b.hopf.parameter)} m/s (${esc(b.hopf.criticality)})`,
                   marker: {symbol: "circle-open", size: 11, color: col}});
      (b.events || []).filter((e) => e.kind === "fold").forEach((e) => traces.push({x: [e.parameter], y: [1e3 * e.amplitudes.theta],
        mode: "markers", type: "scatter", name: `fold ${fmt(e.parameter)} m/s`, marker: {symbol: "diamond", size: 10, color: "#222"}}));
    });
    const shapes = [{type: "line", xref: "x", yref: "paper", x0: c.speed, x1: c.speed, y0: 0, y1: 1, line: {dash: "dot", color: "#888"}}];
    // shaded: the hysteresis interval of a branch that has a hysteresis speed (a stable large cycle coexists with
    // straight rolling there); a subcritical branch without one (the cycle past its fold unstable) is not shaded
    const hyst = r.data.branches.filter((b) => b.hysteresis_speed !== null && b.hysteresis_interval);
    hyst.forEach((b) => shapes.push({type: "rect", xref: "x", yref: "paper", x0: b.hysteresis_interval[0], x1: b.hysteresis_interval[1],
      y0: 0, y1: 1, fillcolor: "#fee08b", opacity: 0.5, line: {width: 0}}));
    Plotly.newPlot(el, traces, {...layoutBase, shapes, ...legendBelow(el, {l: 60, r: 20, t: 20}),
      xaxis: {title: {text: "speed V [m/s]"}}, yaxis: {title: {text: "theta amplitude [mrad]"}, rangemode: "tozero"}},
      plotCfg);
    el.dataset.range = `${q.get("speed_min")}:${q.get("speed_max")}`;
    el.dataset.load = String(c.load);
    el.dataset.shaded = String(hyst.length);
    el.dataset.banded = String(banded);
    el.dataset.branches = String(r.data.branches.length);
    // each branch's hysteresis: its speed (shaded), or the reason why it has none
    const why = r.data.branches.map((b) => `${b.hopf.label} Hopf point at ${fmt(b.hopf.parameter)} m/s: ` +
      (b.hysteresis_speed !== null ? `shimmy once started survives up to the fold at ${fmt(b.hysteresis_speed)} m/s (hysteresis, shaded)`
                                   : (b.hysteresis_reason || "no hysteresis")) + ".");
    note.textContent = `Limit-cycle branches from every Hopf point in ${fmt(q.get("speed_min"))}–${fmt(q.get("speed_max"))} m/s: stable solid, unstable dashed; dotted: your speed.` +
      (why.length ? ` ${why.join(" ")}` : "") +
      // one short sentence on the band: shaded where some orbit has one; nominal coefficients have none
      (banded ? " Shaded along a branch: theta amplitude ± 1 std from the calibration (linearised; not near a Hopf point or a fold, where it does not hold)."
              : r.data.calibration === "nominal" ? " No band (nominal coefficients)." : "");
  }

  // ------------------------------------------------------------------ stability map
  function map(gears, tested) {
    const form = $("#map-form"), gear = $("#m-gear"), err = $("#m-error"), busy = $("#m-busy");
    fillGears(gear, gears);
    const ranges = (name) => {
      const env = gears[gear.value].envelope;
      const r = env[name];  // the envelope's keys are the conditions' names
      if (name === "strut_outer_length") return [r.lo, r.hi];  // the envelope (tick "extrapolate" to go past it)
      if (name === "speed") return [Math.max(r.lo, r.hi / 40), r.hi];
      if (name === "load") return [Math.max(r.lo, r.hi / 40), r.hi];
      return [r.lo, r.hi];
    };
    const setAxis = (axis) => { const [lo, hi] = ranges($(`#m-${axis}`).value); $(`#m-${axis}lo`).value = Number(lo.toPrecision(4)); $(`#m-${axis}hi`).value = Number(hi.toPrecision(4)); };
    ["x", "y"].forEach((a) => $(`#m-${a}`).addEventListener("change", () => setAxis(a)));
    const setLoad = () => { $("#m-load").placeholder = `${gears[gear.value].load} (gear default)`; };
    gear.addEventListener("change", () => { setAxis("x"); setAxis("y"); setLoad(); });
    setLoad();
    setAxis("x"); setAxis("y");
    form.addEventListener("submit", async (e) => {
      e.preventDefault(); err.textContent = ""; busy.textContent = "computing…";
      const n = Math.max(5, Math.min(81, Number($("#m-n").value) || 41));
      const q = new URLSearchParams({gear: gear.value, x: `${$("#m-x").value}:${$("#m-xlo").value}:${$("#m-xhi").value}`,
                                     y: `${$("#m-y").value}:${$("#m-ylo").value}:${$("#m-yhi").value}`, nx: n, ny: n});
      const load = $("#m-load").value.trim();
      if (load && ![$("#m-x").value, $("#m-y").value].includes("load")) q.set("load", load);
      if ($("#m-extrapolate").checked) q.set("extrapolate", "true");
      $("#m-csv").href = `/api/v1/stability-map?${q}&format=csv`;
      const r = await api("GET", `/api/v1/stability-map?${q}`);
      busy.textContent = "";
      if (!r.ok) { err.textContent = errorOf(r.data).message; return; }
      drawMap(r.data, $("#m-y").value === "strut_outer_length" ? tested[gear.value] || [] : []);
    });
    form.requestSubmit();
  }

  function drawMap(m, tested) {
    const el = document.getElementById("map");
    const xs = m.x.values, ys = m.y.values, xn = m.x.name, yn = m.y.name, xu = m.x.unit || "", yu = m.y.unit || "";
    const z = m.least_damping_ratio, freqs = m.least_damped_frequency_hz, cls = m.classification;
    const text = z.map((row, i) => row.map((v, j) => `least-damped mode: ${fmt(freqs[i][j])} Hz, ζ = ${fmt(v, 3)}` +
      `<br>${esc(m.classes[String(cls[i][j])] || "")}`));
    const zmax = Math.max(0.02, ...z.flat().filter((v) => v !== null).map(Math.abs));
    const traces = [{type: "heatmap", x: xs, y: ys, z, text, hovertemplate: `${xn} = %{x:.4g} ${xu}<br>${yn} = %{y:.4g} ${yu}<br>%{text}<extra></extra>`,
                     colorscale: [[0, "#b2182b"], [0.5, "#f7f7f7"], [1, "#2166ac"]], zmid: 0, zmin: -zmax, zmax, colorbar: {title: {text: "ζ"}}}];
    let nHopf = 0;
    (m.curves || []).forEach((c, i) => {
      const pts = c.points || [];
      const cx = pts.map((p) => p[0]), cy = pts.map((p) => p[1]);
      if (!cx.length) return;
      nHopf += 1;
      traces.push({type: "scatter", mode: "lines", x: cx, y: cy, name: `Hopf: ${c.label || "curve " + (i + 1)}`, line: {color: c.label === "lateral" ? "#7b3294" : "#111", width: 2.5},
                   hovertemplate: `Hopf (${c.label || ""})<br>%{x:.4g}, %{y:.4g}<extra></extra>`, meta: "hopf"});
    });
    const band = m.band;
    if (band && band.boundaries) band.boundaries.forEach((b, i) => {
      const y = b.y || band.y || ys, lo = b.lo || b.lower, hi = b.hi || b.upper;
      if (!lo || !hi) return;
      const ok = y.map((_, k) => lo[k] !== null && hi[k] !== null);
      const yy = y.filter((_, k) => ok[k]);
      traces.push({type: "scatter", x: lo.filter((_, k) => ok[k]).concat(hi.filter((_, k) => ok[k]).reverse()), y: yy.concat([...yy].reverse()),
                   fill: "toself", fillcolor: "rgba(0,0,0,0.15)", line: {width: 0}, mode: "lines", name: `95 % band ${b.label || i + 1}`, hoverinfo: "skip"});
    });
    const shapes = tested.map((L) => ({type: "line", xref: "paper", yref: "y", x0: 0, x1: 1, y0: L, y1: L, line: {dash: "dot", color: "#555", width: 1}}));
    Plotly.newPlot(el, traces, {...layoutBase, shapes, xaxis: {title: {text: `${xn} [${xu}]`}}, yaxis: {title: {text: `${yn} [${yu}]`}},
      legend: {orientation: "h", y: -0.2}}, plotCfg);
    el.dataset.hopfCurves = String(nHopf);
  }

  // Widgets wired by data attributes: <div data-widget="name" data-...> (no inline script needed).
  const widgets = {"channel-spectra": channelSpectra};
  document.querySelectorAll("[data-widget]").forEach((el) => widgets[el.dataset.widget]?.(el));

  return {api, upload, calibration, recalibrate, jobs, gearForm, predictions, map};
})();
