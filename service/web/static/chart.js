// microclear dashboard: an interactive step chart of a price curve, drawn as SVG in the browser
// from the JSON it is given (no library, no build step; the server's PNG/SVG plots stay for
// export and reports).
//
// MicroclearChart.create(container, spec) draws spec.series — each {key, label, className,
// values: [number | null], dashed} over the intervals spec.starts[k] … spec.starts[k + 1] (the
// last ends at spec.end) — as step lines, spec.marks ({from, to, label}: interval indices, `to`
// exclusive) as shaded bands, and returns {setView(from, to), view(), reset()}.
// Hover (or touch) shows the interval and every series' value in spec.tip; dragging across the
// plot zooms to that range, the wheel zooms about the pointer, a double-click shows it all, and
// spec.buttons ({zoomIn, zoomOut, reset}) do the same from the keyboard or a phone. The view is
// never shorter than spec.minIntervals intervals. The SVG carries data-from / data-to (the
// intervals shown) and the tip data-t (the interval under the pointer) for tests and scripts.
"use strict";

window.MicroclearChart = (() => {
  const SVG = "http://www.w3.org/2000/svg";
  const HEIGHT = 260;
  const PAD = { left: 48, right: 12, top: 12, bottom: 34 };

  function el(name, attrs = {}, parent = null) {
    const node = document.createElementNS(SVG, name);
    for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
    if (parent) parent.appendChild(node);
    return node;
  }

  // ~5 round steps between lo and hi (1, 2 or 5 times a power of ten)
  function ticks(lo, hi) {
    if (!(hi > lo)) return [lo];
    const raw = (hi - lo) / 5;
    const power = 10 ** Math.floor(Math.log10(raw));
    const step = [1, 2, 5, 10].map((m) => m * power).find((s) => s >= raw);
    const out = [];
    for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(Number(v.toPrecision(12)));
    return out;
  }

  function create(container, spec) {
    const n = spec.starts.length;
    const times = [...spec.starts.map((s) => Date.parse(s)), Date.parse(spec.end)];
    const minSpan = Math.max(1, Math.min(n, spec.minIntervals || 1));
    let from = 0;
    let to = n;
    let drag = null; // {x0, k0} while the pointer is down

    container.replaceChildren();
    const svg = el("svg", { class: "chart-svg", height: HEIGHT, role: "img" }, container);
    el("title", {}, svg).textContent = spec.title || "";
    const plot = el("g", {}, svg);
    const overlay = el("rect", { class: "chart-overlay", fill: "transparent" }, svg);
    const cursor = el("line", { class: "chart-cursor", visibility: "hidden" }, svg);
    const band = el("rect", { class: "chart-selection", visibility: "hidden" }, svg);

    const width = () => Math.max(240, container.clientWidth);
    const values = () => spec.series.flatMap((s) => s.values.slice(from, to)).filter((v) => v !== null && v !== undefined);
    function scales() {
      const w = width();
      const vs = values();
      let lo = Math.min(0, ...vs);
      let hi = Math.max(...vs, lo + 1e-9);
      const pad = (hi - lo) * 0.05 || 1;
      hi += pad;
      if (lo < 0) lo -= pad;
      const x = (k) => PAD.left + ((k - from) * (w - PAD.left - PAD.right)) / (to - from);
      const y = (v) => PAD.top + ((hi - v) * (HEIGHT - PAD.top - PAD.bottom)) / (hi - lo);
      const kAt = (px) => from + ((px - PAD.left) * (to - from)) / (w - PAD.left - PAD.right);
      return { w, lo, hi, x, y, kAt };
    }

    let current = null; // the scales of the view drawn last: what the pointer handlers read

    function draw() {
      const s = scales();
      current = s;
      svg.setAttribute("width", String(s.w));
      svg.setAttribute("viewBox", `0 0 ${s.w} ${HEIGHT}`);
      svg.dataset.from = String(from);
      svg.dataset.to = String(to);
      plot.replaceChildren();
      for (const m of spec.marks || []) {
        const a = Math.max(m.from, from);
        const b = Math.min(m.to, to);
        if (b <= a) continue;
        const r = el("rect", { class: "chart-mark", x: s.x(a), y: PAD.top, width: s.x(b) - s.x(a), height: HEIGHT - PAD.top - PAD.bottom }, plot);
        el("title", {}, r).textContent = m.label;
      }
      for (const v of ticks(s.lo, s.hi)) {
        el("line", { class: "chart-grid", x1: PAD.left, x2: s.w - PAD.right, y1: s.y(v), y2: s.y(v) }, plot);
        el("text", { class: "chart-label", x: PAD.left - 6, y: s.y(v) + 4, "text-anchor": "end" }, plot).textContent = String(v);
      }
      // time labels: at most one per ~90 px, on interval starts
      const every = Math.max(1, Math.ceil((to - from) / Math.max(1, Math.floor((s.w - PAD.left - PAD.right) / 90))));
      for (let k = from; k < to; k += every) {
        const t = el("text", { class: "chart-label", x: s.x(k), y: HEIGHT - PAD.bottom + 16, "text-anchor": "start" }, plot);
        t.textContent = spec.label(k, to - from);
      }
      for (const series of spec.series) {
        let path = "";
        for (let k = from; k < to; k += 1) {
          const v = series.values[k];
          if (v === null || v === undefined) continue;
          const prev = series.values[k - 1];
          path += `${k === from || prev === null || prev === undefined ? "M" : "L"}${s.x(k).toFixed(1)},${s.y(v).toFixed(1)}H${s.x(k + 1).toFixed(1)}`;
        }
        if (path) el("path", { d: path, class: `chart-line ${series.className}`, "data-key": series.key }, plot);
      }
      el("line", { class: "chart-axis", x1: PAD.left, x2: s.w - PAD.right, y1: s.y(Math.max(s.lo, 0)), y2: s.y(Math.max(s.lo, 0)) }, plot);
      overlay.setAttribute("x", String(PAD.left));
      overlay.setAttribute("y", String(PAD.top));
      overlay.setAttribute("width", String(s.w - PAD.left - PAD.right));
      overlay.setAttribute("height", String(HEIGHT - PAD.top - PAD.bottom));
      cursor.setAttribute("y1", String(PAD.top));
      cursor.setAttribute("y2", String(HEIGHT - PAD.bottom));
    }

    function setView(a, b) {
      // whole intervals, the nearest ones (rounding outwards would stop a zoom short of one hour)
      let lo = Math.max(0, Math.round(a));
      let hi = Math.min(n, Math.round(b));
      if (hi - lo < minSpan) {
        const mid = (lo + hi) / 2;
        lo = Math.max(0, Math.min(n - minSpan, Math.round(mid - minSpan / 2)));
        hi = lo + minSpan;
      }
      from = lo;
      to = hi;
      draw();
      if (spec.onView) spec.onView(from, to);
    }

    function zoom(factor, centre) {
      const c = centre === undefined ? (from + to) / 2 : centre;
      setView(c - (c - from) * factor, c + (to - c) * factor);
    }

    function show(k) {
      if (k < from || k >= to) {
        cursor.setAttribute("visibility", "hidden");
        return;
      }
      const s = current;
      const mid = (s.x(k) + s.x(k + 1)) / 2;
      cursor.setAttribute("x1", String(mid));
      cursor.setAttribute("x2", String(mid));
      cursor.setAttribute("visibility", "visible");
      if (spec.tip) {
        spec.tip.dataset.t = String(k);
        spec.tip.textContent = spec.describe(k);
      }
    }

    const localX = (ev) => ev.clientX - svg.getBoundingClientRect().left;
    overlay.addEventListener("pointermove", (ev) => {
      const s = current;
      const k = Math.floor(s.kAt(localX(ev)));
      show(Math.min(to - 1, Math.max(from, k)));
      if (drag) {
        const a = Math.min(drag.x0, localX(ev));
        const b = Math.max(drag.x0, localX(ev));
        band.setAttribute("x", String(a));
        band.setAttribute("y", String(PAD.top));
        band.setAttribute("width", String(b - a));
        band.setAttribute("height", String(HEIGHT - PAD.top - PAD.bottom));
        band.setAttribute("visibility", "visible");
      }
    });
    overlay.addEventListener("pointerdown", (ev) => {
      if (ev.pointerType === "touch") return; // a touch shows the value; a phone zooms with the buttons
      drag = { x0: localX(ev) };
      overlay.setPointerCapture(ev.pointerId);
    });
    overlay.addEventListener("pointerup", (ev) => {
      if (!drag) return;
      const s = current;
      const [a, b] = [drag.x0, localX(ev)].sort((p, q) => p - q);
      drag = null;
      band.setAttribute("visibility", "hidden");
      if (b - a >= 8) setView(s.kAt(a), s.kAt(b)); // a click is not a zoom
    });
    overlay.addEventListener("pointerleave", () => cursor.setAttribute("visibility", "hidden"));
    overlay.addEventListener("dblclick", () => setView(0, n));
    overlay.addEventListener(
      "wheel",
      (ev) => {
        ev.preventDefault();
        zoom(ev.deltaY < 0 ? 0.8 : 1.25, current.kAt(localX(ev)));
      },
      { passive: false },
    );
    if (spec.buttons) {
      spec.buttons.zoomIn.onclick = () => zoom(0.5);
      spec.buttons.zoomOut.onclick = () => zoom(2);
      spec.buttons.reset.onclick = () => setView(0, n);
    }
    // one observer per container: a chart drawn again (other days) replaces the one before
    if (container.chartObserver) container.chartObserver.disconnect();
    container.chartObserver = new ResizeObserver(() => draw());
    container.chartObserver.observe(container);
    setView(0, n);
    return { setView, view: () => [from, to], reset: () => setView(0, n), times };
  }

  return { create, ticks };
})();
