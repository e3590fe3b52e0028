// @ts-check
/* The live probe frame: the newest decoded frame drawn to fit, repainted once per display frame at most. */

import { fitCanvas, onNextFrame } from "./dom.js";

export class ProbeView {
  /** onDrawn(frameHeader, nowMs) after each repaint that showed a new frame. */
  /**
   * @param {HTMLCanvasElement} canvas
   * @param {{onDrawn?: (header: import("./api_types").FrameHeader, nowMs: number) => void}} [options]
   */
  constructor(canvas, { onDrawn = () => {} } = {}) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d", { alpha: false });
    this.onDrawn = onDrawn;
    this.bitmap = null;
    this.header = null;
    this.fresh = false;
    this.latestSeq = -1;
    this.drawAtNextFrame = onNextFrame(() => this.draw());
    this.stale = false;
    new ResizeObserver(() => this.requestDraw()).observe(canvas);
  }

  /** Frames may finish decoding out of order; only a newer one replaces what is shown. */
  show(header, bitmap) {
    if (typeof header.seq === "number" && header.seq <= this.latestSeq) {
      bitmap.close?.();
      return;
    }
    this.latestSeq = typeof header.seq === "number" ? header.seq : this.latestSeq;
    this.bitmap?.close?.();
    this.bitmap = bitmap;
    this.header = header;
    this.fresh = true;
    this.requestDraw();
  }

  get visible() {
    return this.canvas.clientWidth > 0 && this.canvas.clientHeight > 0;
  }

  requestDraw() {
    this.drawAtNextFrame();
  }

  draw() {
    if (!this.visible) return;
    fitCanvas(this.canvas);
    const ctx = this.ctx;
    ctx.fillStyle = "#000000";
    ctx.fillRect(0, 0, this.canvas.width, this.canvas.height);
    if (!this.bitmap) {
      const ratio = window.devicePixelRatio || 1;
      ctx.fillStyle = "#7c8a9c";
      ctx.font = `600 ${18 * ratio}px system-ui, sans-serif`;
      ctx.textAlign = "center";
      ctx.textBaseline = "middle";
      ctx.fillText("No probe image", this.canvas.width / 2, this.canvas.height / 2);
      return;
    }
    const scale = Math.min(this.canvas.width / this.bitmap.width, this.canvas.height / this.bitmap.height);
    const w = this.bitmap.width * scale;
    const h = this.bitmap.height * scale;
    ctx.imageSmoothingEnabled = true;
    ctx.drawImage(this.bitmap, (this.canvas.width - w) / 2, (this.canvas.height - h) / 2, w, h);
    if (this.fresh) {
      this.fresh = false;
      this.onDrawn(this.header, performance.now());
    }
  }
}
