// @ts-check
/* How far the picture on screen lags the instrument. The engine stamps frames and tiles with its own clock (t_acq_s,
   seconds since the engine started); telemetry carries the same clock (t_s) and is sent as it is produced, so the
   smallest (arrival - t_s) over recent telemetry is the engine-to-page clock offset plus the smallest transport
   delay (sub-millisecond on a local network). A tile shown at page time T then lags by T - (t_acq_s + offset).

   With ?perf=1 in the address each repaint that shows new content leaves a performance mark (read by
   tests/bench/bench_display.py); without it nothing accumulates, so a console left open for hours does not grow. */

const WINDOW = 300;

export class DisplayTiming {
  constructor() {
    this.enabled = new URLSearchParams(window.location.search).get("perf") === "1";
    this.samples = new Float64Array(WINDOW);
    this.count = 0;
    this.offsetS = null;
  }

  /** Telemetry arrived at page time nowMs carrying engine time tS. */
  noteTelemetry(tS, nowMs) {
    if (typeof tS !== "number") return;
    const sample = nowMs / 1000 - tS;
    // An engine restart resets its clock: the offset jumps, and the old samples no longer apply.
    if (this.offsetS !== null && Math.abs(sample - this.offsetS) > 5) this.count = 0;
    this.samples[this.count % WINDOW] = sample;
    this.count += 1;
    let min = Infinity;
    for (let i = 0; i < Math.min(this.count, WINDOW); i += 1) min = Math.min(min, this.samples[i]);
    this.offsetS = min;
  }

  /** Delay (ms) from engine time tEngineS (a frame's acquisition, or when the server took it) to page time shownMs. */
  delayMs(tEngineS, shownMs) {
    if (this.offsetS === null || !Number.isFinite(tEngineS)) return null;
    return shownMs - (tEngineS + this.offsetS) * 1000;
  }

  /** A repaint showed new tiles. Each tile carries t_acq_s (the newest frame it shows) and, when the server sends
      it, t_acq_first_s (the oldest frame inserted since the previous batch): the newest and the worst delay. */
  mosaicShown(shownTiles, shownMs) {
    if (!this.enabled || shownTiles.length === 0) return;
    const newest = Math.max(...shownTiles.map((tile) => tile.t_acq_s ?? -Infinity));
    const firsts = shownTiles.map((tile) => tile.t_acq_first_s).filter((t) => typeof t === "number");
    const oldest = firsts.length ? Math.min(...firsts) : newest;
    performance.mark("endoscan:mosaic-shown", { detail: { tiles: shownTiles.length,
      delay_newest_ms: this.delayMs(newest, shownMs), delay_oldest_ms: this.delayMs(oldest, shownMs) } });
  }

  frameShown(header, shownMs) {
    if (!this.enabled) return;
    performance.mark("endoscan:frame-shown", { detail: { seq: header.seq, delay_ms: this.delayMs(header.t_acq_s, shownMs) } });
  }
}
