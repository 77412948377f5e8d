// The run report's page: reads the embedded JSON, builds the tables, and draws an episode's
// map (SVG) only when the episode is opened.
"use strict";
(function () {
  const data = JSON.parse(document.getElementById("report-data").textContent);
  const SVG = "http://www.w3.org/2000/svg";
  const COLORS = {
    success: "#2e9d4c", wrong_turn: "#d9822b", missed_turn: "#c94f7c",
    wrong_direction: "#7a4fc9", stopped_early: "#3d8fc4", walked_past: "#b5a21a",
    step_cap: "#7d7d7d",
  };
  const labels = {};
  data.categories.forEach((c) => { labels[c.key] = c.label; });
  const state = { filter: null, sortKey: null, sortDesc: false, selected: null };

  function el(tag, attrs, children) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (k === "text") e.textContent = v; else e.setAttribute(k, v);
    }
    (children || []).forEach((c) => e.appendChild(c));
    return e;
  }
  function svg(tag, attrs) {
    const e = document.createElementNS(SVG, tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    return e;
  }
  const pct = (x) => (x * 100).toFixed(1);

  // Aggregate metrics, as `eval` prints them.
  function aggregate() {
    const a = data.aggregate;
    document.getElementById("subtitle").textContent =
      data.split + ": " + a.episodes + " episodes, " + a.correct + " reached the target";
    const head = ["episodes", "TC", "SPD", "KPA", "nDTW", "SED"].map((h) => el("th", { text: h }));
    const vals = [a.episodes, a.tc.toFixed(2), a.spd.toFixed(2), a.kpa.toFixed(2),
      a.ndtw.toFixed(2), a.sed.toFixed(2)].map((v) => el("td", { text: String(v) }));
    document.getElementById("aggregate").appendChild(
      el("table", {}, [el("tr", {}, head), el("tr", {}, vals)]));
  }

  // One button per category; clicking one shows only its episodes, clicking again all.
  function breakdown() {
    const box = document.getElementById("breakdown");
    data.categories.forEach((c) => {
      const b = el("button", { "data-cat": c.key }, [
        el("span", { class: "swatch", style: "background:" + COLORS[c.key] }),
        document.createTextNode(c.label + ": " + c.count),
      ]);
      b.addEventListener("click", () => {
        state.filter = state.filter === c.key ? null : c.key;
        box.querySelectorAll("button").forEach((x) =>
          x.classList.toggle("active", x.dataset.cat === state.filter));
        table();
      });
      box.appendChild(b);
    });
  }

  const COLUMNS = [
    ["id", "id"], ["cat", "outcome"], ["tc", "TC"], ["spd", "SPD"], ["kpa", "KPA"],
    ["ndtw", "nDTW"], ["sed", "SED"], ["steps", "steps"],
  ];

  function table() {
    const box = document.getElementById("episodes");
    box.textContent = "";
    let rows = data.episodes.map((e, i) => i);
    if (state.filter) rows = rows.filter((i) => data.episodes[i].cat === state.filter);
    if (state.sortKey) {
      const k = state.sortKey;
      rows.sort((a, b) => {
        const x = data.episodes[a][k], y = data.episodes[b][k];
        const c = typeof x === "string" ? x.localeCompare(y) : (x ?? -1) - (y ?? -1);
        return state.sortDesc ? -c : c;
      });
    }
    const head = el("tr", {}, COLUMNS.map(([k, name]) => {
      const arrow = state.sortKey === k ? (state.sortDesc ? " ▼" : " ▲") : "";
      const th = el("th", { text: name + arrow, "data-key": k });
      th.addEventListener("click", () => {
        state.sortDesc = state.sortKey === k ? !state.sortDesc : k !== "id" && k !== "cat";
        state.sortKey = k;
        table();
      });
      return th;
    }));
    const t = el("table", { id: "episode-table" }, [el("thead", {}, [head])]);
    const body = el("tbody");
    rows.forEach((i) => {
      const e = data.episodes[i];
      const tr = el("tr", { class: "row", "data-id": e.id }, [
        el("td", { class: "episode-id", text: e.id }),
        el("td", { class: "text" }, [
          el("span", { class: "swatch", style: "display:inline-block;width:8px;height:8px;" +
            "border-radius:4px;margin-right:4px;background:" + COLORS[e.cat] }),
          document.createTextNode(labels[e.cat]),
        ]),
        el("td", { text: String(e.tc) }), el("td", { text: String(e.spd) }),
        el("td", { text: pct(e.kpa) }), el("td", { text: pct(e.ndtw) }),
        el("td", { text: pct(e.sed) }),
        el("td", { text: e.steps === null ? "" : String(e.steps) + (e.stopped ? "" : " (cap)") }),
      ]);
      if (state.selected === i) tr.classList.add("selected");
      tr.addEventListener("click", () => open(i));
      body.appendChild(tr);
    });
    t.appendChild(body);
    box.appendChild(t);
  }

  // The instruction with every landmark phrase marked (case-insensitive, a leading article
  // left out so "a bagel shop" marks "the bagel shop", overlaps merged).
  function instruction(e) {
    const text = e.text, lower = text.toLowerCase();
    const spans = [];
    e.marks.forEach((m) => {
      const p = m.toLowerCase().trim().replace(/^(a|an|the) /, "");
      if (!p) return;
      for (let at = lower.indexOf(p); at >= 0; at = lower.indexOf(p, at + p.length)) {
        spans.push([at, at + p.length]);
      }
    });
    spans.sort((a, b) => a[0] - b[0]);
    const box = el("div", { class: "instruction" });
    let pos = 0;
    spans.forEach(([s, t]) => {
      if (t <= pos) return;
      s = Math.max(s, pos);
      box.appendChild(document.createTextNode(text.slice(pos, s)));
      box.appendChild(el("mark", { text: text.slice(s, t) }));
      pos = t;
    });
    box.appendChild(document.createTextNode(text.slice(pos)));
    return box;
  }

  const SIZE = 560;

  // The street graph around the episode, gold and agent paths, start, target and stop.
  function map(e) {
    const N = data.nodes, X = (i) => N[2 * i], Y = (i) => N[2 * i + 1];
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    e.gold.concat(e.path).forEach((i) => {
      x0 = Math.min(x0, X(i)); x1 = Math.max(x1, X(i));
      y0 = Math.min(y0, Y(i)); y1 = Math.max(y1, Y(i));
    });
    // The square of data::view_box (MAP_MARGIN_FRACTION, MAP_MARGIN_MIN_M).
    const extent = Math.max(x1 - x0, y1 - y0);
    const span = extent + 2 * Math.max(extent * 0.2, 60);
    const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2, k = SIZE / span;
    const px = (i) => ((X(i) - cx) * k + SIZE / 2).toFixed(1);
    const py = (i) => ((cy - Y(i)) * k + SIZE / 2).toFixed(1);
    const inside = (i) => Math.abs(X(i) - cx) <= span / 2 && Math.abs(Y(i) - cy) <= span / 2;
    const s = svg("svg", { class: "map", width: SIZE, height: SIZE, viewBox: "0 0 " + SIZE + " " + SIZE });
    let d = "";
    for (let j = 0; j < data.edges.length; j += 2) {
      const a = data.edges[j], b = data.edges[j + 1];
      if (inside(a) || inside(b)) d += "M" + px(a) + " " + py(a) + "L" + px(b) + " " + py(b);
    }
    s.appendChild(svg("path", { d: d, stroke: "#c8c8c8", "stroke-width": 1.5, fill: "none" }));
    const line = (p, color, w, dash) => {
      const pts = p.map((i) => px(i) + "," + py(i)).join(" ");
      const l = svg("polyline", { points: pts, stroke: color, "stroke-width": w, fill: "none",
        "stroke-linejoin": "round", "stroke-linecap": "round" });
      if (dash) l.setAttribute("stroke-dasharray", dash);
      s.appendChild(l);
    };
    line(e.gold, "#2e9d4c", 7);
    line(e.path, "#d23c3c", 3);
    const dot = (i, color, r, title) => {
      const c = svg("circle", { cx: px(i), cy: py(i), r: r, fill: color, stroke: "#fff", "stroke-width": 1.5 });
      const t = svg("title"); t.textContent = title; c.appendChild(t);
      s.appendChild(c);
      return c;
    };
    dot(e.gold[0], "#2c5fb3", 8, "start");
    dot(e.gold[e.gold.length - 1], "#f09600", 8, "target");
    const last = e.path[e.path.length - 1];
    const stop = svg("rect", { x: px(last) - 6, y: py(last) - 6, width: 12, height: 12,
      fill: "#d23c3c", stroke: "#fff", "stroke-width": 1.5 });
    s.appendChild(stop);
    const marker = dot(e.gold[0], "none", 11, "step");
    marker.setAttribute("stroke", "#111");
    marker.setAttribute("stroke-width", 2.5);
    marker.setAttribute("visibility", "hidden");
    marker.setAttribute("id", "step-marker");
    // Legend.
    const items = [["gold route", "#2e9d4c", "line"], ["agent path", "#d23c3c", "line"],
      ["start", "#2c5fb3", "dot"], ["target", "#f09600", "dot"], ["agent stop", "#d23c3c", "square"]];
    s.appendChild(svg("rect", { x: 8, y: 8, width: 118, height: 16 * items.length + 8,
      fill: "#fff", "fill-opacity": 0.85, stroke: "#ccc" }));
    items.forEach(([name, color, kind], n) => {
      const y = 22 + 16 * n;
      if (kind === "line") s.appendChild(svg("line", { x1: 14, y1: y - 4, x2: 34, y2: y - 4, stroke: color, "stroke-width": 4 }));
      else if (kind === "dot") s.appendChild(svg("circle", { cx: 24, cy: y - 4, r: 5, fill: color }));
      else s.appendChild(svg("rect", { x: 19, y: y - 9, width: 10, height: 10, fill: color }));
      const t = svg("text", { x: 40, y: y, "font-size": 12 }); t.textContent = name; s.appendChild(t);
    });
    // Scale bar: a round length near a fifth of the view.
    const want = span / 5, p10 = Math.pow(10, Math.floor(Math.log10(want)));
    const len = [1, 2, 5, 10].map((m) => m * p10).filter((v) => v <= want).pop() || p10;
    const bx = SIZE - 16 - len * k, by = SIZE - 16;
    s.appendChild(svg("path", { d: "M" + bx + " " + (by - 5) + "v5h" + (len * k) + "v-5",
      stroke: "#222", "stroke-width": 2, fill: "none" }));
    const st = svg("text", { x: bx + len * k / 2, y: by - 8, "font-size": 12, "text-anchor": "middle" });
    st.textContent = len + " m"; s.appendChild(st);
    s.markStep = (i) => {
      if (i === null) { marker.setAttribute("visibility", "hidden"); return; }
      marker.setAttribute("cx", px(i)); marker.setAttribute("cy", py(i));
      marker.setAttribute("visibility", "visible");
    };
    return s;
  }

  // Each step: the observation shown, the choice (and the action the environment took) and
  // the most likely options; without records, the actions alone.
  function steps(e, m) {
    const box = el("div");
    if (!e.actions && !e.decisions) {
      box.appendChild(el("p", { class: "note", text: "This file holds only the path: no steps to show." }));
      return box;
    }
    if (!e.decisions) {
      box.appendChild(el("p", { class: "note", text: "No decision records in this file (an agent without a model, or an older file): actions only." }));
    }
    const rows = [el("tr", {}, ["step", "observation", "chose", "taken", "top candidates"].map((h) => el("th", { text: h })))];
    const n = e.decisions ? e.decisions.length : e.actions.length;
    for (let k = 0; k < n; k++) {
      const d = e.decisions ? e.decisions[k] : null;
      const step = d ? d.step : k;
      const taken = e.actions && step < e.actions.length ? e.actions[step] : "";
      const cands = el("td", { class: "text" });
      (d ? d.top : []).forEach(([tok, p], j) => {
        cands.appendChild(el("span", { class: "cand" + (j === 0 ? " top" : ""), text: JSON.stringify(tok) + " " + pct(p) + "%" }));
      });
      const tr = el("tr", {}, [
        el("td", { text: String(step) }),
        el("td", { class: "text", text: d ? d.observation.join(" ") : "" }),
        el("td", { class: "text", text: d ? d.chosen : "" }),
        el("td", { class: "text", text: taken }),
        cands,
      ]);
      const at = e.at && step < e.at.length ? e.at[step] : null;
      tr.addEventListener("mouseenter", () => m.markStep(at));
      tr.addEventListener("mouseleave", () => m.markStep(null));
      rows.push(tr);
    }
    box.appendChild(el("table", { class: "decisions" }, rows));
    return box;
  }

  function open(i) {
    state.selected = i;
    document.querySelectorAll("#episodes tr.row").forEach((r) =>
      r.classList.toggle("selected", r.dataset.id === data.episodes[i].id));
    const e = data.episodes[i];
    const box = document.getElementById("detail");
    box.textContent = "";
    box.appendChild(el("h2", { text: "Episode " + e.id + ": " + labels[e.cat] +
      " (TC " + e.tc + ", SPD " + e.spd + ", KPA " + pct(e.kpa) + ")" }));
    box.appendChild(instruction(e));
    const m = map(e);
    box.appendChild(el("p", {}, [m]));
    box.appendChild(steps(e, m));
  }

  aggregate();
  breakdown();
  table();
  if (data.episodes.length > 0) open(0);
})();
