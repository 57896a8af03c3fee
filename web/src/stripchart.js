// Rolling strip chart of the live joint angles (uPlot). Samples go into a fixed ring
// (src/ring.js); the chart redraws from preallocated arrays at most `fps` times a second,
// so a 100 Hz stream costs a bounded amount of work and memory however long it runs.
import uPlot from 'uplot';
import 'uplot/dist/uPlot.min.css';
import { SampleRing } from './ring.js';
import { DEFAULT_Y_RANGE, ticks } from './axis.js';

export const SERIES_COLOURS = ['#ff9f1c', '#2ec4b6', '#e71d36', '#7bd389', '#a0c4ff', '#ffd166', '#f78fb3'];

export class StripChart {
  /**
   * @param {HTMLElement} container
   * @param {{key:string,label:string}[]} channels
   * @param {{seconds?:number, rateHz?:number, fps?:number, height?:number}} opts
   */
  constructor(container, channels, opts = {}) {
    this.seconds = opts.seconds ?? 10;
    this.yRange = opts.yRange || DEFAULT_Y_RANGE;
    const capacity = Math.ceil(this.seconds * (opts.rateHz ?? 100) * 1.2);
    this.ring = new SampleRing(capacity, channels.length);
    this.outT = new Float64Array(capacity);
    this.outV = channels.map(() => new Float64Array(capacity));
    this.minInterval = 1000 / (opts.fps ?? 20);
    this.lastDraw = 0;
    this.pending = false;
    this.container = container;
    const width = Math.max(300, container.clientWidth || 600);
    this.plot = new uPlot(
      {
        width,
        height: opts.height ?? 200,
        legend: { show: true, live: false },
        cursor: { show: false },
        scales: { x: { time: false }, y: { auto: false, range: () => this.yRange } },
        axes: [
          { stroke: '#c8d0da', grid: { stroke: '#2a3440' }, label: 's' },
          // explicit ticks over the whole range (uPlot's own stopped at 100 on -100..180)
          { stroke: '#c8d0da', grid: { stroke: '#2a3440' }, label: 'deg', splits: () => ticks(this.yRange) },
        ],
        series: [{}, ...channels.map((c, i) => ({ label: c.label, stroke: SERIES_COLOURS[i % 7], width: 1.5, spanGaps: false }))],
      },
      [new Float64Array(0), ...channels.map(() => new Float64Array(0))],
      container,
    );
    this.resizeObserver = new ResizeObserver(() => {
      const w = Math.max(300, container.clientWidth);
      if (Math.abs(w - this.plot.width) > 2) this.plot.setSize({ width: w, height: this.plot.height });
    });
    this.resizeObserver.observe(container);
  }

  /** The y axis from lo to hi degrees (e.g. the exercise joint's normal range). */
  setRange(lo, hi) {
    this.yRange = [lo, hi];
    this.plot.setScale('y', { min: lo, max: hi });
    this.pending = true;
  }

  push(t, values) {
    this.ring.push(t, values);
    this.pending = true;
  }

  clear() {
    this.ring.clear();
    this.pending = true;
  }

  /** Call once per animation frame; redraws when due. Returns whether it redrew. */
  tick(nowMs) {
    if (!this.pending || nowMs - this.lastDraw < this.minInterval) return false;
    this.lastDraw = nowMs;
    this.pending = false;
    const n = this.ring.copyOrdered(this.outT, this.outV);
    const t1 = n ? this.outT[n - 1] : 0;
    this.plot.batch(() => {
      this.plot.setData([this.outT.subarray(0, n), ...this.outV.map((v) => v.subarray(0, n))], false);
      this.plot.setScale('x', { min: t1 - this.seconds, max: t1 });
    });
    return true;
  }

  dispose() {
    this.resizeObserver.disconnect();
    this.plot.destroy();
  }
}
