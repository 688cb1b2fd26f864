// The admin pages' shared code: authenticated fetches, the server-sent-event reader, and SVG plots
// with axes, units, legends and labelled markers. Plain JavaScript, no build step, no network.
"use strict";

const Rewind = (() => {
  const SVG = "http://www.w3.org/2000/svg";
  const COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22"];
  const DETECTOR_COLORS = { tide: "#d62728", progress: "#9467bd", change: "#e377c2" };

  function token() {
    const el = document.getElementById("token");
    const t = el ? el.value : "";
    if (el && t) sessionStorage.setItem("rewind-token", t);
    return t || sessionStorage.getItem("rewind-token") || "";
  }
  function headers(extra) {
    const t = token();
    return Object.assign(t ? { Authorization: "Bearer " + t } : {}, extra || {});
  }
  async function getJSON(url) {
    const r = await fetch(url, { headers: headers() });
    if (!r.ok) throw new Error(url + ": HTTP " + r.status + " " + (await r.text()));
    return r.json();
  }
  async function send(method, url, body) {
    const r = await fetch(url, {
      method, headers: headers(body === undefined ? {} : { "Content-Type": "application/json" }),
      body: body === undefined ? undefined : JSON.stringify(body),
    });
    if (!r.ok) throw new Error(method + " " + url + ": HTTP " + r.status + " " + (await r.text()));
    return r.status === 204 ? null : r.json();
  }

  // A link that downloads with the bearer token when one is given (a plain link cannot send it).
  function authLink(a, url, filename) {
    a.href = url;
    a.onclick = async ev => {
      if (!token()) return;
      ev.preventDefault();
      const r = await fetch(url, { headers: headers() });
      if (!r.ok) { alert(url + ": HTTP " + r.status); return; }
      const obj = URL.createObjectURL(await r.blob()), tmp = document.createElement("a");
      tmp.href = obj; tmp.download = filename; tmp.click();
      setTimeout(() => URL.revokeObjectURL(obj), 10000);
    };
  }

  // Server-sent events over fetch (EventSource cannot send the Authorization header). Calls
  // handlers[event](data) per message until the stream ends or `signal` aborts.
  async function stream(url, handlers, signal) {
    const r = await fetch(url, { headers: headers(), signal });
    if (!r.ok) throw new Error(url + ": HTTP " + r.status);
    const reader = r.body.getReader(), dec = new TextDecoder();
    let buf = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) return;
      buf += dec.decode(value, { stream: true });
      let i;
      while ((i = buf.indexOf("\n\n")) >= 0) {
        const block = buf.slice(0, i);
        buf = buf.slice(i + 2);
        let ev = "message", data = "";
        for (const line of block.split("\n")) {
          if (line.startsWith("event: ")) ev = line.slice(7);
          else if (line.startsWith("data: ")) data += line.slice(6);
        }
        if (data && handlers[ev]) handlers[ev](JSON.parse(data));
      }
    }
  }

  function num(v) { return v === null || v === undefined ? NaN : (v === "inf" ? Infinity : v === "-inf" ? -Infinity : Number(v)); }
  function fmt(v, digits) {
    const x = num(v);
    if (Number.isNaN(x)) return "–";
    if (!Number.isFinite(x)) return x > 0 ? "∞" : "-∞";
    return x.toPrecision(digits || 4).replace(/\.?0+$/, "").replace(/\.?0+e/, "e");
  }
  function el(tag, attrs, text) {
    const e = document.createElementNS(SVG, tag);
    for (const k in attrs || {}) e.setAttribute(k, attrs[k]);
    if (text !== undefined) e.textContent = text;
    return e;
  }
  function h(tag, attrs, ...children) {
    const e = document.createElement(tag);
    for (const k in attrs || {}) {
      if (k === "class") e.className = attrs[k]; else if (k.startsWith("on")) e[k] = attrs[k]; else e.setAttribute(k, attrs[k]);
    }
    for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(c === undefined || c === null ? "" : String(c)));
    return e;
  }
  function ticks(lo, hi, n) {
    const span = hi - lo, raw = span / Math.max(1, n), mag = Math.pow(10, Math.floor(Math.log10(raw)));
    const step = [1, 2, 2.5, 5, 10].map(m => m * mag).find(s => s >= raw) || raw;
    const out = [];
    for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(Math.abs(v) < step * 1e-9 ? 0 : v);
    return out;
  }

  // plot(svg, {xs, series: [{name, ys, color, dash}], marks: [{x, color, label, cls, title}],
  //            spans: [{x0, x1, color, title, cls}], xlabel, ylabel, ymin, ymax})
  function plot(svg, spec) {
    const W = Number(svg.getAttribute("width")), H = Number(svg.getAttribute("height"));
    const L = 58, R = 150, T = 18, B = 38;
    svg.replaceChildren();
    svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
    const xs = spec.xs;
    svg.dataset.points = String(xs.length);
    let lo = spec.ymin !== undefined ? spec.ymin : Infinity, hi = spec.ymax !== undefined ? spec.ymax : -Infinity;
    if (spec.ymin === undefined || spec.ymax === undefined) {
      for (const s of spec.series) for (const v of s.ys) if (Number.isFinite(v)) {
        if (spec.ymin === undefined) lo = Math.min(lo, v);
        if (spec.ymax === undefined) hi = Math.max(hi, v);
      }
    }
    if (!Number.isFinite(lo) || !Number.isFinite(hi)) { lo = 0; hi = 1; }
    if (hi - lo < 1e-9) { hi = lo + 1; }
    const pad = (hi - lo) * 0.05;
    if (spec.ymin === undefined) lo -= pad;
    if (spec.ymax === undefined) hi += pad;
    const x0 = xs.length ? xs[0] : 0, x1 = xs.length > 1 ? xs[xs.length - 1] : x0 + 1;
    const X = x => L + (W - L - R) * (x - x0) / Math.max(1e-9, x1 - x0);
    const Y = y => T + (H - T - B) * (1 - (Math.min(Math.max(y, lo), hi) - lo) / (hi - lo));
    // spans (respawn trajectories, holds) under everything
    for (const s of spec.spans || []) {
      const r = el("rect", { x: X(s.x0), y: T, width: Math.max(1.5, X(s.x1) - X(s.x0)), height: H - T - B, fill: s.color, class: s.cls || "span" });
      if (s.title) r.append(el("title", {}, s.title));
      svg.append(r);
    }
    // axes and grid
    for (const v of ticks(lo, hi, 5)) {
      svg.append(el("line", { x1: L, x2: W - R, y1: Y(v), y2: Y(v), class: "grid" }));
      svg.append(el("text", { x: L - 6, y: Y(v) + 4, class: "tick", "text-anchor": "end" }, fmt(v, 3)));
    }
    for (const v of ticks(x0, x1, 10)) {
      svg.append(el("line", { x1: X(v), x2: X(v), y1: H - B, y2: H - B + 4, class: "axis" }));
      svg.append(el("text", { x: X(v), y: H - B + 16, class: "tick", "text-anchor": "middle" }, fmt(v, 4)));
    }
    svg.append(el("rect", { x: L, y: T, width: W - L - R, height: H - T - B, class: "frame" }));
    svg.append(el("text", { x: L + (W - L - R) / 2, y: H - 4, class: "label", "text-anchor": "middle" }, spec.xlabel || ""));
    svg.append(el("text", { x: 12, y: T + (H - T - B) / 2, class: "label", "text-anchor": "middle",
                            transform: `rotate(-90 12 ${T + (H - T - B) / 2})` }, spec.ylabel || ""));
    // series
    spec.series.forEach((s, k) => {
      let d = "", pen = false;
      xs.forEach((x, i) => {
        const v = s.ys[i];
        if (!Number.isFinite(v)) { pen = false; return; }
        d += (pen ? "L" : "M") + X(x).toFixed(1) + " " + Y(v).toFixed(1);
        pen = true;
      });
      const p = el("path", { d, stroke: s.color, fill: "none", "stroke-width": s.width || 1.6, class: "series",
                             "data-name": s.name });
      if (s.dash) p.setAttribute("stroke-dasharray", s.dash);
      svg.append(p);
      // legend on the right
      const ly = T + 12 + 16 * k;
      svg.append(el("line", { x1: W - R + 10, x2: W - R + 30, y1: ly - 4, y2: ly - 4, stroke: s.color, "stroke-width": 2,
                              "stroke-dasharray": s.dash || "" }));
      svg.append(el("text", { x: W - R + 34, y: ly, class: "legend" }, s.name));
    });
    // markers (alarms, respawns) on top, with their labels
    let lastLabelX = -Infinity, row = 0;
    for (const m of spec.marks || []) {
      const x = X(m.x);
      const g = el("g", { class: "marker " + (m.cls || ""), "data-step": m.step === undefined ? "" : m.step,
                          "data-detector": m.detector || "" });
      g.append(el("line", { x1: x, x2: x, y1: T, y2: H - B, stroke: m.color, "stroke-width": 1.5, "stroke-dasharray": m.dash || "" }));
      g.append(el("path", { d: `M${x - 5} ${T - 1}L${x + 5} ${T - 1}L${x} ${T + 7}Z`, fill: m.color }));
      if (m.label) {
        row = x - lastLabelX < 90 ? row + 1 : 0;
        lastLabelX = x;
        const right = x > W - R - 110;  // near the right edge: the label goes to the left of the line
        g.append(el("text", { x: right ? x - 3 : x + 3, y: T + 18 + 12 * (row % 4), class: "marklabel", fill: m.color,
                              "text-anchor": right ? "end" : "start" }, m.label));
      }
      if (m.title) g.append(el("title", {}, m.title));
      svg.append(g);
    }
  }

  // The plots of a session (live or from the history) from its trace columns: TIDE, the slot
  // similarities, and the progress clock and change score against the thresholds the session's
  // calibration alarms at (`detectors`: name -> threshold).
  function sessionPlots(ids, trace, slotNames, detectors) {
    detectors = detectors || {};
    const t = trace.t_s;
    const marks = [], spans = [];
    const n = t.length;
    for (let i = 0; i < n; i++) {
      const ev = trace.event[i], det = trace.detector[i];
      if (trace.respawn_slot[i] > -2) {
        const end = Math.min(n - 1, i + Math.max(1, trace.respawn_steps[i]));
        spans.push({ x0: t[i], x1: t[end], color: "rgba(44,160,44,0.13)", cls: "span respawn-span",
                     title: `respawn trajectory to ${trace.respawn_slot_name[i]} (${trace.respawn_steps[i]} steps)` });
        const rung = trace.rung[i] ? `, rung ${trace.rung[i]}` : "";
        marks.push({ x: t[i], step: trace.step_index[i], detector: det, cls: "respawn" + (ev === "fallback" ? " fallback" : ""),
                     color: "#2ca02c", label: `↺ ${trace.respawn_slot_name[i]} (${trace.respawn_steps[i]} steps${rung})`,
                     title: trace.reason[i] });
      }
      if (det && (ev === "respawn" || ev === "alarm" || ev === "fallback" || ev === "hold")) {
        marks.push({ x: t[i], step: trace.step_index[i], detector: det, cls: "alarm", color: DETECTOR_COLORS[det.split("+")[0]] || "#d62728",
                     dash: "3 2", label: "⚠ " + det, title: trace.reason[i] });
      }
      if (trace.kind[i] === "HOLD" && (i === 0 || trace.kind[i - 1] !== "HOLD")) {
        let j = i;
        while (j + 1 < n && trace.kind[j + 1] === "HOLD") j++;
        spans.push({ x0: t[i], x1: t[j], color: "rgba(255,127,14,0.22)", cls: "span hold-span", title: "hold: " + trace.reason[i] });
        marks.push({ x: t[i], step: trace.step_index[i], cls: "hold", color: "#ff7f0e", label: "⏸ hold", title: trace.reason[i] });
      }
    }
    const alarms = marks.filter(m => m.cls === "alarm"), respawns = marks.filter(m => m.cls.startsWith("respawn") || m.cls === "hold");
    const X = "episode time (s)";
    const tideAlarms = "tide" in detectors || Object.keys(detectors).length === 0;
    plot(document.getElementById(ids.tide), {
      xs: t, marks, spans, xlabel: X, ylabel: "TIDE",
      series: [{ name: "TIDE", ys: trace.tide.map(num), color: "#1f77b4" },
               { name: tideAlarms ? "threshold" : "threshold (off)", ys: trace.threshold.map(num), color: "#d62728", dash: tideAlarms ? "6 3" : "2 4" }],
    });
    const S = trace.similarities.length ? Math.max(...trace.similarities.map(r => r.length)) : slotNames.length;
    const sims = [];
    for (let k = 0; k < S; k++) {
      sims.push({ name: slotNames[k] || "slot " + k, ys: trace.similarities.map(r => num(r[k])), color: COLORS[k % COLORS.length] });
    }
    plot(document.getElementById(ids.sims), { xs: t, series: sims, marks: respawns, spans, xlabel: X, ylabel: "cosine similarity" });
    for (const [key, col, label, name] of [["progress", "progress_s", "no progress (s)", "progress clock"],
                                           ["change", "change_score", "change score", "change score"]]) {
      if (!ids[key]) continue;
      const series = [{ name, ys: trace[col].map(num), color: DETECTOR_COLORS[key] }];
      if (key in detectors) series.push({ name: "threshold", ys: t.map(() => num(detectors[key])), color: "#d62728", dash: "6 3" });
      plot(document.getElementById(ids[key]), { xs: t, series, marks: alarms.filter(m => m.detector.split("+").includes(key)),
                                                spans, xlabel: X, ylabel: label, ymin: 0 });
    }
  }

  function concatTrace(a, b) {
    if (!a) return b;
    for (const k in b) a[k] = a[k].concat(b[k]);
    return a;
  }

  function eventsTable(tbody, events) {
    tbody.replaceChildren();
    for (const e of events) {
      const target = e.target_slot_name ? `${e.target_slot_name}${e.rung ? " (rung " + e.rung + ")" : ""}, ${e.trajectory_steps} steps` : "";
      tbody.append(h("tr", { class: "event event-" + e.event },
        h("td", {}, e.step), h("td", {}, e.event), h("td", {}, e.detector || ""), h("td", {}, fmt(e.tide)),
        h("td", {}, fmt(e.threshold)), h("td", {}, fmt(e.progress_s)), h("td", {}, fmt(e.change_score)),
        h("td", {}, target), h("td", { class: "reason" }, e.reason)));
    }
  }

  // Events from trace columns (the live view; the history serves them ready-made).
  function eventsFromTrace(trace) {
    const out = [];
    for (let i = 0; i < trace.event.length; i++) {
      if (!trace.event[i]) continue;
      const respawn = trace.respawn_slot[i] > -2;
      out.push({ event: trace.event[i], step: trace.step_index[i], detector: trace.detector[i], tide: trace.tide[i],
                 threshold: trace.threshold[i], progress_s: trace.progress_s[i], change_score: trace.change_score[i],
                 target_slot_name: respawn ? trace.respawn_slot_name[i] : null, rung: respawn ? trace.rung[i] : null,
                 trajectory_steps: respawn ? trace.respawn_steps[i] : null, reason: trace.reason[i] });
    }
    return out;
  }

  function when(ms) { return ms ? new Date(ms).toLocaleString() : "–"; }

  return { getJSON, send, stream, authLink, num, fmt, h, plot, sessionPlots, concatTrace, eventsTable, eventsFromTrace, when, COLORS };
})();
