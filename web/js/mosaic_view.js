// @ts-check
/* The mosaic on a canvas: tiles placed in the mosaic frame (um, x right, y down), pan with one finger, pinch or wheel
   to zoom, a scale bar in um, the tip's field of view and path, and the laser target drawn over it. The tiles and
   the overlay are on two stacked canvases, so the tip moving at telemetry rate redraws only the overlay.

   Coordinates: tile (tx, ty) holds mosaic pixels gx in [tx * tile_px, (tx + 1) * tile_px) (likewise y); pixel g is
   centred on origin_um + g * um_per_px, so a tile's left edge lies half a pixel before its first pixel's centre. */

import { fitCanvas, onNextFrame } from "./dom.js";

const TAP_SLOP_PX = 10;
const TAP_MAX_MS = 700;
const MIN_PX_PER_UM = 0.01;
const MAX_PX_PER_UM = 40;
const SCALE_BAR_STEPS = [1, 2, 5];

export class MosaicView {
  /**
   * onTap(x_um, y_um): a tap (not a drag) at a mosaic position. onDrawn(shownTiles, nowMs): after each repaint, with
   * the tiles that became visible in it ({t_acq_s, t_acq_first_s, received_ms}).
   */
  /**
   * @param {HTMLCanvasElement} canvas
   * @param {{onTap?: (xUm: number, yUm: number) => void, onDrawn?: (shown: any[], nowMs: number) => void,
   *   emptyText?: string}} [options]
   */
  constructor(canvas, { onTap = () => {}, onDrawn = () => {}, emptyText = "No mosaic yet — plan and start a scan" } = {}) {
    this.umPerPx = null;
    this.showScale = true;
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d", { alpha: false });
    this.overlay = document.createElement("canvas");
    this.overlay.className = canvas.className;
    this.overlay.style.pointerEvents = "none";
    this.overlay.setAttribute("aria-hidden", "true");
    canvas.after(this.overlay);
    this.overlayCtx = this.overlay.getContext("2d");
    this.tilesDirty = true;
    this.overlayDirty = true;
    this.onTap = onTap;
    this.onDrawn = onDrawn;
    this.emptyText = emptyText;
    this.tiles = new Map();
    this.bounds = null;
    this.scanId = null;
    this.view = { cx: 0, cy: 0, pxPerUm: 1 };
    this.autoFit = true;
    this.path = [];
    this.tip = null;
    this.tipLive = false;
    this.fovUm = 240;
    this.target = null;
    this.targetSpotUm = 104;
    this.stale = false;
    this.pendingShown = [];
    this.drawAtNextFrame = onNextFrame(() => this.draw());
    this.pointers = new Map();
    this.gesture = null;
    this.installGestures();
    new ResizeObserver(() => this.requestDraw("all")).observe(canvas);
  }

  // ---- content

  reset(scanId = null) {
    for (const tile of this.tiles.values()) tile.bitmap.close?.();
    this.tiles.clear();
    this.bounds = null;
    this.scanId = scanId;
    this.path = [];
    this.autoFit = true;
    this.requestDraw("all");
  }

  /** Show a decoded tile (replacing the tile's previous image). */
  putTile(header, bitmap, receivedMs) {
    const key = `${header.tx},${header.ty}`;
    const umPerPx = header.um_per_px;
    this.umPerPx = umPerPx;
    const origin = header.origin_um || [0, 0];
    const x0 = origin[0] + (header.tx * header.tile_px - 0.5) * umPerPx;
    const y0 = origin[1] + (header.ty * header.tile_px - 0.5) * umPerPx;
    const tile = { bitmap, x0, y0, w: bitmap.width * umPerPx, h: bitmap.height * umPerPx };
    const old = this.tiles.get(key);
    if (old) old.bitmap.close?.();
    this.tiles.set(key, tile);
    this.growBounds(tile);
    this.pendingShown.push({ t_acq_s: header.t_acq_s, t_acq_first_s: header.t_acq_first_s, received_ms: receivedMs });
    this.requestDraw("tiles");
  }

  /** A whole mosaic as one image (a past scan's PNG); origin_um is the centre of its pixel (0, 0). Without a known
      umPerPx the image is shown at 1 um per pixel and no scale bar is drawn, rather than a wrong one. */
  setImage(bitmap, originUm, umPerPx) {
    this.reset();
    this.showScale = Boolean(umPerPx);
    umPerPx = umPerPx || 1;
    const tile = { bitmap, x0: originUm[0] - 0.5 * umPerPx, y0: originUm[1] - 0.5 * umPerPx,
      w: bitmap.width * umPerPx, h: bitmap.height * umPerPx };
    this.tiles.set("image", tile);
    this.growBounds(tile);
    this.fit();
  }

  growBounds(tile) {
    const b = this.bounds;
    const x1 = tile.x0 + tile.w;
    const y1 = tile.y0 + tile.h;
    this.bounds = b ? { x0: Math.min(b.x0, tile.x0), y0: Math.min(b.y0, tile.y0), x1: Math.max(b.x1, x1),
      y1: Math.max(b.y1, y1) } : { x0: tile.x0, y0: tile.y0, x1, y1 };
  }

  get hasContent() {
    return this.tiles.size > 0;
  }

  /** The tip's position (mosaic frame), whether it is current, and whether it belongs on the scan's path (while
      scanning); repaints only when that shows on screen. */
  setTip(xyUm, live, onPath = live) {
    const old = this.tip;
    const moved = (xyUm === null) !== (old === null)
      || (xyUm && old && Math.hypot(xyUm[0] - old[0], xyUm[1] - old[1]) * this.view.pxPerUm > 0.5);
    const changed = moved || live !== this.tipLive;
    this.tip = xyUm;
    this.tipLive = live;
    if (xyUm && onPath) {
      const last = this.path[this.path.length - 1];
      if (!last || Math.hypot(last[0] - xyUm[0], last[1] - xyUm[1]) > 2) this.path.push(xyUm);
      if (this.path.length > 20000) this.path.splice(0, this.path.length - 20000);
    }
    if (changed) this.requestDraw("overlay");
  }

  setTarget(xyUm) {
    this.target = xyUm;
    this.requestDraw("overlay");
  }

  setStale(stale) {
    if (stale !== this.stale) {
      this.stale = stale;
      this.requestDraw("overlay");
    }
  }

  // ---- view

  get cssWidth() {
    return this.canvas.clientWidth || 1;
  }

  get cssHeight() {
    return this.canvas.clientHeight || 1;
  }

  umToCss(x, y) {
    const v = this.view;
    return [(x - v.cx) * v.pxPerUm + this.cssWidth / 2, (y - v.cy) * v.pxPerUm + this.cssHeight / 2];
  }

  cssToUm(px, py) {
    const v = this.view;
    return [(px - this.cssWidth / 2) / v.pxPerUm + v.cx, (py - this.cssHeight / 2) / v.pxPerUm + v.cy];
  }

  /** Show the whole mosaic (and the tip, when it is known), with a margin. */
  fit() {
    this.autoFit = true;
    this.fitNow();
    this.requestDraw("all");
  }

  fitNow() {
    let b = this.bounds;
    if (!b) {
      const half = this.fovUm * 2;
      const [cx, cy] = this.tip || [0, 0];
      b = { x0: cx - half, y0: cy - half, x1: cx + half, y1: cy + half };
    }
    const margin = 1.08;
    const w = Math.max(b.x1 - b.x0, 50) * margin;
    const h = Math.max(b.y1 - b.y0, 50) * margin;
    this.view = { cx: (b.x0 + b.x1) / 2, cy: (b.y0 + b.y1) / 2,
      pxPerUm: clamp(Math.min(this.cssWidth / w, this.cssHeight / h), MIN_PX_PER_UM, MAX_PX_PER_UM) };
  }

  zoomBy(factor, atCssX = this.cssWidth / 2, atCssY = this.cssHeight / 2) {
    const [ux, uy] = this.cssToUm(atCssX, atCssY);
    const pxPerUm = clamp(this.view.pxPerUm * factor, MIN_PX_PER_UM, MAX_PX_PER_UM);
    // Keep the mosaic point under the fingers where it is.
    this.view = { pxPerUm, cx: ux - (atCssX - this.cssWidth / 2) / pxPerUm, cy: uy - (atCssY - this.cssHeight / 2) / pxPerUm };
    this.autoFit = false;
    this.requestDraw("all");
  }

  panBy(dxCss, dyCss) {
    this.view = { ...this.view, cx: this.view.cx - dxCss / this.view.pxPerUm, cy: this.view.cy - dyCss / this.view.pxPerUm };
    this.autoFit = false;
    this.requestDraw("all");
  }

  // ---- gestures

  installGestures() {
    const canvas = this.canvas;
    canvas.addEventListener("pointerdown", (event) => {
      canvas.setPointerCapture(event.pointerId);
      this.pointers.set(event.pointerId, { x: event.offsetX, y: event.offsetY });
      if (this.pointers.size === 1) {
        this.gesture = { tap: true, startX: event.offsetX, startY: event.offsetY, startMs: performance.now() };
      } else if (this.gesture) {
        this.gesture.tap = false;
      }
    });
    canvas.addEventListener("pointermove", (event) => {
      const previous = this.pointers.get(event.pointerId);
      if (!previous) return;
      const now = { x: event.offsetX, y: event.offsetY };
      if (this.pointers.size === 1) {
        const g = this.gesture;
        if (g && g.tap && Math.hypot(now.x - g.startX, now.y - g.startY) < TAP_SLOP_PX) return;
        if (g) g.tap = false;
        this.panBy(now.x - previous.x, now.y - previous.y);
      } else if (this.pointers.size === 2) {
        const [a, b] = [...this.pointers.entries()].map(([id, p]) => (id === event.pointerId ? now : p));
        const [pa, pb] = [...this.pointers.values()];
        const before = Math.hypot(pa.x - pb.x, pa.y - pb.y);
        const after = Math.hypot(a.x - b.x, a.y - b.y);
        const midBefore = [(pa.x + pb.x) / 2, (pa.y + pb.y) / 2];
        const midAfter = [(a.x + b.x) / 2, (a.y + b.y) / 2];
        if (before > 0) this.zoomBy(after / before, midAfter[0], midAfter[1]);
        this.panBy(midAfter[0] - midBefore[0], midAfter[1] - midBefore[1]);
      }
      this.pointers.set(event.pointerId, now);
    });
    const end = (event) => {
      if (!this.pointers.has(event.pointerId)) return;
      this.pointers.delete(event.pointerId);
      const g = this.gesture;
      if (event.type === "pointerup" && g && g.tap && this.pointers.size === 0
          && performance.now() - g.startMs < TAP_MAX_MS) {
        const [x, y] = this.cssToUm(event.offsetX, event.offsetY);
        this.onTap(x, y);
      }
      if (this.pointers.size === 0) this.gesture = null;
    };
    canvas.addEventListener("pointerup", end);
    canvas.addEventListener("pointercancel", end);
    canvas.addEventListener("wheel", (event) => {
      event.preventDefault();
      this.zoomBy(Math.exp(-event.deltaY * 0.0015), event.offsetX, event.offsetY);
    }, { passive: false });
  }

  // ---- drawing

  /** Repaint at the next display frame: "tiles", "overlay" or "all" (a change of view moves both). */
  requestDraw(what = "all") {
    if (what !== "overlay") this.tilesDirty = true;
    if (what !== "tiles") this.overlayDirty = true;
    this.drawAtNextFrame();
  }

  draw() {
    const canvasResized = fitCanvas(this.canvas);
    const overlayResized = fitCanvas(this.overlay);
    const resized = canvasResized || overlayResized;
    const ratio = window.devicePixelRatio || 1;
    if (this.autoFit) {
      const before = this.view;
      this.fitNow();
      const v = this.view;
      if (v.cx !== before.cx || v.cy !== before.cy || v.pxPerUm !== before.pxPerUm) this.overlayDirty = true;
    }
    if (resized) this.tilesDirty = this.overlayDirty = true;
    if (this.tilesDirty) {
      this.tilesDirty = false;
      const ctx = this.ctx;
      ctx.setTransform(1, 0, 0, 1, 0, 0);
      ctx.fillStyle = "#000000";
      ctx.fillRect(0, 0, this.canvas.width, this.canvas.height);
      ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
      ctx.imageSmoothingEnabled = this.view.pxPerUm < 2;
      this.drawTiles(ctx);
    }
    if (this.overlayDirty) {
      this.overlayDirty = false;
      const ctx = this.overlayCtx;
      ctx.setTransform(1, 0, 0, 1, 0, 0);
      ctx.clearRect(0, 0, this.overlay.width, this.overlay.height);
      ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
      if (!this.hasContent) this.drawEmpty(ctx);
      this.drawPath(ctx);
      this.drawTarget(ctx);
      this.drawTip(ctx);
      this.drawScaleBar(ctx);
    }
    const shown = this.pendingShown;
    this.pendingShown = [];
    this.onDrawn(shown, performance.now());
  }

  drawTiles(ctx) {
    const pxPerUm = this.view.pxPerUm;
    for (const tile of this.tiles.values()) {
      const [sx, sy] = this.umToCss(tile.x0, tile.y0);
      const w = tile.w * pxPerUm;
      const h = tile.h * pxPerUm;
      if (sx > this.cssWidth || sy > this.cssHeight || sx + w < 0 || sy + h < 0) continue;
      // Half a CSS pixel of overlap hides the seams between neighbouring tiles.
      ctx.drawImage(tile.bitmap, sx, sy, w + 0.5, h + 0.5);
    }
  }

  drawEmpty(ctx) {
    ctx.fillStyle = "#7c8a9c";
    ctx.font = "600 18px system-ui, sans-serif";
    ctx.textAlign = "center";
    ctx.textBaseline = "middle";
    ctx.fillText(this.emptyText, this.cssWidth / 2, this.cssHeight / 2);
  }

  drawPath(ctx) {
    if (this.path.length < 2) return;
    ctx.beginPath();
    for (let i = 0; i < this.path.length; i += 1) {
      const [x, y] = this.umToCss(this.path[i][0], this.path[i][1]);
      if (i === 0) ctx.moveTo(x, y);
      else ctx.lineTo(x, y);
    }
    ctx.strokeStyle = this.stale ? "#8088924d" : "#4cc2ff8c";
    ctx.lineWidth = 2;
    ctx.lineJoin = "round";
    ctx.stroke();
  }

  drawTip(ctx) {
    // Without a mosaic the mosaic frame shows nothing to place the tip against.
    if (!this.tip || !this.hasContent) return;
    const [x, y] = this.umToCss(this.tip[0], this.tip[1]);
    const live = this.tipLive && !this.stale;
    const r = Math.max(6, (this.fovUm / 2) * this.view.pxPerUm);
    ctx.save();
    ctx.lineWidth = 2.5;
    ctx.strokeStyle = live ? "#4cc2ff" : "#8a95a3";
    if (!live) ctx.setLineDash([6, 6]);
    ctx.beginPath();
    ctx.arc(x, y, r, 0, Math.PI * 2);
    ctx.stroke();
    ctx.setLineDash([]);
    ctx.beginPath();
    ctx.moveTo(x - 8, y); ctx.lineTo(x + 8, y); ctx.moveTo(x, y - 8); ctx.lineTo(x, y + 8);
    ctx.stroke();
    if (!live) {
      ctx.fillStyle = "#c0c8d2";
      ctx.font = "600 13px system-ui, sans-serif";
      ctx.textAlign = "left";
      ctx.fillText("last known tip", x + r + 6, y);
    }
    ctx.restore();
  }

  drawTarget(ctx) {
    if (!this.target) return;
    const [x, y] = this.umToCss(this.target[0], this.target[1]);
    // The ring has twice the spot's radius and the ticks stay outside it, so a mark at the target stays visible.
    const r = Math.max(10, this.targetSpotUm * this.view.pxPerUm);
    ctx.save();
    ctx.strokeStyle = "#000";
    ctx.lineWidth = 6;
    this.targetShape(ctx, x, y, r);
    ctx.strokeStyle = "#ff3b6b";
    ctx.lineWidth = 3;
    this.targetShape(ctx, x, y, r);
    ctx.fillStyle = "#ff9ab2";
    ctx.font = "700 14px system-ui, sans-serif";
    ctx.textAlign = "left";
    ctx.textBaseline = "bottom";
    ctx.fillText("TARGET", x + r + 6, y - 4);
    ctx.restore();
  }

  targetShape(ctx, x, y, r) {
    ctx.beginPath();
    ctx.arc(x, y, r, 0, Math.PI * 2);
    ctx.moveTo(x - r - 14, y); ctx.lineTo(x - r + 4, y);
    ctx.moveTo(x + r - 4, y); ctx.lineTo(x + r + 14, y);
    ctx.moveTo(x, y - r - 14); ctx.lineTo(x, y - r + 4);
    ctx.moveTo(x, y + r - 4); ctx.lineTo(x, y + r + 14);
    ctx.stroke();
  }

  drawScaleBar(ctx) {
    if (!this.hasContent || !this.showScale) return;
    const pxPerUm = this.view.pxPerUm;
    let lengthUm = 1;
    outer: for (let exponent = -1; exponent < 6; exponent += 1) {
      for (const step of SCALE_BAR_STEPS) {
        lengthUm = step * 10 ** exponent;
        if (lengthUm * pxPerUm >= 90) break outer;
      }
    }
    const w = lengthUm * pxPerUm;
    const x = 16;
    const y = this.cssHeight - 22;
    ctx.save();
    ctx.fillStyle = "#000b";
    ctx.fillRect(x - 8, y - 30, w + 16, 42);
    ctx.fillStyle = "#fff";
    ctx.fillRect(x, y, w, 5);
    ctx.fillRect(x, y - 6, 2, 11);
    ctx.fillRect(x + w - 2, y - 6, 2, 11);
    ctx.font = "700 15px system-ui, sans-serif";
    ctx.textAlign = "center";
    ctx.textBaseline = "bottom";
    ctx.fillText(lengthUm >= 1000 ? `${lengthUm / 1000} mm` : `${lengthUm} µm`, x + w / 2, y - 4);
    ctx.restore();
  }

  /** Mean brightness (0-255) of the mosaic within radiusUm of a mosaic point, as drawn at the current view but
      without the overlays (tip, path, target): what the surgeon sees of the tissue there. */
  meanBrightnessAround(xUm, yUm, radiusUm) {
    const scratch = document.createElement("canvas");
    scratch.width = Math.ceil(this.cssWidth);
    scratch.height = Math.ceil(this.cssHeight);
    const ctx = scratch.getContext("2d", { willReadFrequently: true });
    ctx.imageSmoothingEnabled = this.view.pxPerUm < 2;
    this.drawTiles(ctx);
    const [cx, cy] = this.umToCss(xUm, yUm);
    const r = radiusUm * this.view.pxPerUm;
    const x0 = Math.max(0, Math.floor(cx - r));
    const y0 = Math.max(0, Math.floor(cy - r));
    const size = Math.max(1, Math.ceil(2 * r));
    const data = ctx.getImageData(x0, y0, size, size).data;
    let sum = 0;
    let count = 0;
    for (let j = 0; j < size; j += 1) {
      for (let i = 0; i < size; i += 1) {
        const dx = x0 + i + 0.5 - cx;
        const dy = y0 + j + 0.5 - cy;
        if (dx * dx + dy * dy > r * r) continue;
        const k = (j * size + i) * 4;
        if (data[k + 3] === 0) continue;
        sum += (data[k] + data[k + 1] + data[k + 2]) / 3;
        count += 1;
      }
    }
    return count ? sum / count : null;
  }
}

function clamp(value, lo, hi) {
  return Math.min(hi, Math.max(lo, value));
}
