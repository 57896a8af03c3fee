// Static charts (uPlot): ROM per joint over weeks with the target line and the normal
// range band, and a session's angle curves with the repetitions marked.
import uPlot from 'uplot';
import 'uplot/dist/uPlot.min.css';
import { SERIES_COLOURS } from './stripchart.js';

const AXIS = { stroke: '#1f2933', grid: { stroke: '#d9dee4' } };

/** Keeps a plot as wide as its container (print layout included); destroy() stops it. */
function fitWidth(plot, el, fixed) {
  if (fixed) return plot;
  const ro = new ResizeObserver(() => {
    const w = Math.floor(el.clientWidth);
    if (w > 100 && Math.abs(w - plot.width) > 2) plot.setSize({ width: w, height: plot.height });
  });
  ro.observe(el);
  const destroy = plot.destroy.bind(plot);
  plot.destroy = () => {
    ro.disconnect();
    destroy();
  };
  return plot;
}

/** Draws a horizontal band [lo, hi] in y units and a dashed line at `target` behind the series. */
function bandsPlugin(getBands) {
  return {
    hooks: {
      drawClear: [
        (u) => {
          const { ctx } = u;
          const { left, top, width, height } = u.bbox;
          ctx.save();
          ctx.beginPath();
          ctx.rect(left, top, width, height);
          ctx.clip();
          for (const b of getBands()) {
            if (b.lo !== undefined) {
              const y0 = u.valToPos(b.hi, 'y', true), y1 = u.valToPos(b.lo, 'y', true);
              ctx.fillStyle = b.fill;
              ctx.fillRect(left, y0, width, y1 - y0);
            } else {
              const y = u.valToPos(b.y, 'y', true);
              ctx.strokeStyle = b.stroke;
              ctx.lineWidth = 2 * devicePixelRatio;
              ctx.setLineDash([8 * devicePixelRatio, 5 * devicePixelRatio]);
              ctx.beginPath();
              ctx.moveTo(left, y);
              ctx.lineTo(left + width, y);
              ctx.stroke();
            }
          }
          ctx.restore();
        },
      ],
    },
  };
}

/**
 * One joint over the sessions: the robust maximum and minimum reached in each session (the
 * ROM is the gap between the two lines), the prescribed target range as an orange band
 * with dashed edges, and the normal range (AAOS, from the server) as a green band.
 * @param {HTMLElement} el
 * @param {{t:number[] (unix s), min:number[], max:number[], target:[number,number]|null,
 *   normal:[number,number]|null, width?:number}} d
 */
export function progressChart(el, d) {
  const vals = [...d.min, ...d.max, ...(d.target || []), ...(d.normal || [])].filter(Number.isFinite);
  const yMin = Math.min(-10, ...vals) - 5;
  const yMax = Math.max(30, ...vals) + 5;
  const bands = [];
  if (d.normal) bands.push({ lo: d.normal[0], hi: d.normal[1], fill: 'rgba(46, 160, 67, 0.13)' });
  if (d.target) {
    bands.push({ lo: d.target[0], hi: d.target[1], fill: 'rgba(179, 92, 0, 0.12)' });
    bands.push({ y: d.target[0], stroke: '#b35c00' }, { y: d.target[1], stroke: '#b35c00' });
  }
  // a single session still shows its points: pad the time axis by a day each side
  const t0 = d.t.length ? d.t[0] : Date.now() / 1000;
  const t1 = d.t.length ? d.t[d.t.length - 1] : t0;
  const pad = t1 - t0 < 86400 ? 86400 : 0;
  const plot = new uPlot(
    {
      width: d.width || Math.max(280, el.clientWidth || 420),
      height: 220,
      plugins: [bandsPlugin(() => bands)],
      scales: { x: { time: true, range: () => [t0 - pad, t1 + pad] }, y: { range: [yMin, yMax] } },
      axes: [AXIS, { ...AXIS, label: 'angle (deg)' }],
      series: [
        {},
        { label: 'max', stroke: '#1d4ed8', width: 2, points: { show: true, size: 7 } },
        { label: 'min', stroke: '#7c3aed', width: 2, dash: [4, 3], points: { show: true, size: 6 } },
      ],
      legend: { show: false }, // the caption and the page text explain the lines
      cursor: { drag: { x: false, y: false } },
    },
    [d.t, d.max, d.min],
    el,
  );
  return fitWidth(plot, el, d.width);
}

/**
 * A session's seven angle curves, repetitions marked as vertical lines, the sets as shaded
 * bands, the magnetic-field spans as hatched strips along the bottom (one lane per sensor).
 * @param {HTMLElement} el
 * @param {{t:number[] (s from start), series:{label:string, values:number[]}[], reps:number[] (s), spans?:object[],
 *   field?:{start:number, end:number, lane:number, kind:string, label:string}[] (timeline.js fieldMarks), cursor?:(t:number)=>void}} d
 */
export function sessionChart(el, d) {
  const reps = d.reps || [];
  const extra = d.spans && d.spans.length ? [spansPlugin(d.spans)] : [];
  if (d.field && d.field.length) extra.push(fieldPlugin(d.field));
  const marker = {
    hooks: {
      draw: [
        (u) => {
          const { ctx } = u;
          const { top, height } = u.bbox;
          ctx.save();
          ctx.strokeStyle = 'rgba(120, 50, 160, 0.6)';
          ctx.lineWidth = 1 * devicePixelRatio;
          for (const r of reps) {
            const x = u.valToPos(r, 'x', true);
            ctx.beginPath();
            ctx.moveTo(x, top);
            ctx.lineTo(x, top + height);
            ctx.stroke();
          }
          ctx.restore();
        },
      ],
    },
  };
  const plot = new uPlot(
    {
      width: Math.max(300, el.clientWidth || 800),
      height: 300,
      plugins: [...extra, marker],
      scales: { x: { time: false } },
      axes: [{ ...AXIS, label: 'time (s)' }, { ...AXIS, label: 'angle (deg)' }],
      series: [{ label: 't (s)' }, ...d.series.map((s, i) => ({ label: s.label, stroke: SERIES_COLOURS[i % 7], width: 1.5 }))],
      cursor: { drag: { x: true, y: false } },
      hooks: d.cursor ? { setCursor: [(u) => { if (u.cursor.idx != null) d.cursor(u.data[0][u.cursor.idx]); }] } : {},
    },
    [d.t, ...d.series.map((s) => s.values)],
    el,
  );
  return fitWidth(plot, el);
}

/**
 * A small chart of one value per session (an exercise's peak, pain, QuickDASH): points
 * joined by a line, an optional goal line (dashed) with its tolerance band.
 * @param {HTMLElement} el
 * @param {{t:number[] (unix s), series:{label:string, values:(number|null)[], stroke:string, dash?:number[]}[],
 *   goal?:number|null, tolerance?:number|null, y?:[number,number], yLabel?:string, width?:number, height?:number}} d
 */
export function valueChart(el, d) {
  const vals = d.series.flatMap((s) => s.values).filter(Number.isFinite);
  if (Number.isFinite(d.goal)) vals.push(d.goal);
  const y = d.y || [Math.min(0, ...vals), Math.max(30, ...vals) + 10];
  const bands = [];
  if (Number.isFinite(d.goal)) {
    if (Number.isFinite(d.tolerance) && d.tolerance > 0) bands.push({ lo: d.goal - d.tolerance, hi: d.goal + 1e6, fill: 'rgba(46, 160, 67, 0.12)' });
    bands.push({ y: d.goal, stroke: '#b35c00' });
  }
  const t0 = d.t.length ? d.t[0] : Date.now() / 1000;
  const t1 = d.t.length ? d.t[d.t.length - 1] : t0;
  const pad = t1 - t0 < 86400 ? 86400 : 0;
  const plot = new uPlot(
    {
      width: d.width || Math.max(240, el.clientWidth || 320),
      height: d.height || 160,
      plugins: [bandsPlugin(() => bands)],
      scales: { x: { time: true, range: () => [t0 - pad, t1 + pad] }, y: { range: y } },
      axes: [{ ...AXIS, size: 44 }, { ...AXIS, label: d.yLabel || 'deg', size: 50 }],
      series: [{}, ...d.series.map((s) => ({ label: s.label, stroke: s.stroke, width: 2, dash: s.dash, spanGaps: true, points: { show: true, size: 7 } }))],
      legend: { show: d.series.length > 1, live: false },
      cursor: { drag: { x: false, y: false } },
    },
    [d.t, ...d.series.map((s) => s.values.map((v) => (Number.isFinite(v) ? v : null)))],
    el,
  );
  return fitWidth(plot, el, d.width);
}

/**
 * Marks spans of time (a session's sets) as shaded bands with their labels on a session chart.
 * Returns a uPlot plugin: spans [{start, end, label, reached}] in the chart's x units.
 */
export function spansPlugin(spans) {
  return {
    hooks: {
      drawClear: [
        (u) => {
          const { ctx } = u;
          const { top, height } = u.bbox;
          ctx.save();
          ctx.font = `${12 * devicePixelRatio}px system-ui, sans-serif`;
          spans.forEach((s, i) => {
            const x0 = u.valToPos(s.start, 'x', true), x1 = u.valToPos(s.end, 'x', true);
            ctx.fillStyle = i % 2 ? 'rgba(29, 78, 216, 0.08)' : 'rgba(179, 92, 0, 0.09)';
            ctx.fillRect(x0, top, Math.max(1, x1 - x0), height);
            ctx.fillStyle = '#1f2933';
            ctx.fillText(s.label, x0 + 4 * devicePixelRatio, top + 14 * devicePixelRatio);
          });
          ctx.restore();
        },
      ],
    },
  };
}

/**
 * The magnetic-field spans (timeline.js fieldMarks) as strips along the bottom of a session
 * chart, one lane per sensor (thorax lowest): red hatching where the field was rejected,
 * amber where it was bent, each labelled, so that the curves above a strip read as angles
 * the disturbance may have touched (the Magnetic field section gives the figures).
 */
export function fieldPlugin(marks) {
  const LANE_PX = 15;
  return {
    hooks: {
      draw: [
        (u) => {
          const { ctx } = u;
          const { top, height } = u.bbox;
          const dpr = devicePixelRatio;
          ctx.save();
          ctx.font = `${10 * dpr}px system-ui, sans-serif`;
          ctx.textBaseline = 'middle';
          ctx.textAlign = 'left';
          for (const m of marks) {
            const x0 = u.valToPos(m.start, 'x', true), x1 = u.valToPos(m.end, 'x', true);
            const hgt = (LANE_PX - 2) * dpr;
            const y = top + height - (m.lane + 1) * LANE_PX * dpr;
            const w = Math.max(1, x1 - x0);
            const colour = m.kind === 'rejected' ? '180, 35, 24' : '179, 92, 0';
            ctx.fillStyle = `rgba(${colour}, 0.18)`;
            ctx.fillRect(x0, y, w, hgt);
            // hatching: the strip stays legible where curves cross it and in grey print
            ctx.strokeStyle = `rgba(${colour}, 0.55)`;
            ctx.lineWidth = 1 * dpr;
            ctx.beginPath();
            ctx.rect(x0, y, w, hgt);
            ctx.save();
            ctx.clip();
            for (let x = x0 - hgt; x < x0 + w; x += 7 * dpr) {
              ctx.moveTo(x, y + hgt);
              ctx.lineTo(x + hgt, y);
            }
            ctx.stroke();
            ctx.restore();
            // the label inside the strip, on a light box, squeezed to the strip's length
            const text = m.label;
            const tw = Math.min(ctx.measureText(text).width + 6 * dpr, w);
            ctx.fillStyle = 'rgba(255, 255, 255, 0.85)';
            ctx.fillRect(x0, y + 1 * dpr, tw, hgt - 2 * dpr);
            ctx.fillStyle = `rgb(${colour})`;
            ctx.fillText(text, x0 + 3 * dpr, y + hgt / 2, tw - 6 * dpr);
          }
          ctx.restore();
        },
      ],
    },
  };
}
