// @ts-check
/* The map of the linear workspace (drive frame, um, x right, y down) on which the surgeon taps the scan's centre. It
   shows the workspace limits, the planned path swept by the probe's field of view, and where the tip is now. */

import { fitCanvas, onNextFrame } from "./dom.js";

const MARGIN_PX = 30;
const GRID_UM = 500;
const SNAP_UM = 10;

export class WorkspaceMap {
  /** onPick([x_um, y_um]) while the finger moves and once more when it lifts (final = true). */
  /**
   * @param {HTMLCanvasElement} canvas
   * @param {{onPick?: (centreUm: [number, number], final: boolean) => void}} [options]
   */
  constructor(canvas, { onPick = () => {} } = {}) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.onPick = onPick;
    this.halfX = 1850;
    this.halfY = 1850;
    this.centre = [0, 0];
    this.outline = null;
    this.preview = null;
    this.fovUm = 240;
    this.tip = null;
    this.tipLive = false;
    this.refused = false;
    this.enabled = true;
    this.dragging = false;
    this.drawAtNextFrame = onNextFrame(() => this.draw());
    this.installPointer();
    new ResizeObserver(() => this.requestDraw()).observe(canvas);
  }

  setWorkspace(halfX, halfY) {
    if (halfX > 0 && halfY > 0 && (halfX !== this.halfX || halfY !== this.halfY)) {
      this.halfX = halfX;
      this.halfY = halfY;
      this.requestDraw();
    }
  }

  setPlan({ centre, outline, preview, refused, fovUm }) {
    if (centre) this.centre = centre;
    this.outline = outline ?? null;
    this.preview = preview ?? null;
    this.refused = Boolean(refused);
    if (fovUm) this.fovUm = fovUm;
    this.requestDraw();
  }

  setTip(xyUm, live) {
    const old = this.tip;
    const moved = (xyUm === null) !== (old === null)
      || (xyUm && old && Math.hypot(xyUm[0] - old[0], xyUm[1] - old[1]) * this.scale > 0.5);
    const changed = moved || live !== this.tipLive;
    this.tip = xyUm;
    this.tipLive = live;
    if (changed) this.requestDraw();
  }

  get scale() {
    const size = Math.min(this.canvas.clientWidth, this.canvas.clientHeight);
    return (size - 2 * MARGIN_PX) / (2 * Math.max(this.halfX, this.halfY));
  }

  toCss(x, y) {
    const s = this.scale;
    return [this.canvas.clientWidth / 2 + x * s, this.canvas.clientHeight / 2 + y * s];
  }

  toUm(px, py) {
    const s = this.scale;
    return [(px - this.canvas.clientWidth / 2) / s, (py - this.canvas.clientHeight / 2) / s];
  }

  installPointer() {
    const pick = (event, final) => {
      if (!this.enabled) return;
      let [x, y] = this.toUm(event.offsetX, event.offsetY);
      x = Math.round(Math.max(-this.halfX, Math.min(this.halfX, x)) / SNAP_UM) * SNAP_UM;
      y = Math.round(Math.max(-this.halfY, Math.min(this.halfY, y)) / SNAP_UM) * SNAP_UM;
      this.centre = [x, y];
      this.requestDraw();
      this.onPick([x, y], final);
    };
    this.canvas.addEventListener("pointerdown", (event) => {
      if (!this.enabled) return;
      this.canvas.setPointerCapture(event.pointerId);
      this.dragging = true;
      pick(event, false);
    });
    this.canvas.addEventListener("pointermove", (event) => {
      if (this.dragging) pick(event, false);
    });
    const end = (event) => {
      if (!this.dragging) return;
      this.dragging = false;
      pick(event, true);
    };
    this.canvas.addEventListener("pointerup", end);
    this.canvas.addEventListener("pointercancel", end);
  }

  requestDraw() {
    this.drawAtNextFrame();
  }

  draw() {
    if (!this.canvas.clientWidth) return;
    fitCanvas(this.canvas);
    const ctx = this.ctx;
    const ratio = window.devicePixelRatio || 1;
    ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
    const w = this.canvas.clientWidth;
    const h = this.canvas.clientHeight;
    ctx.fillStyle = "#070a0e";
    ctx.fillRect(0, 0, w, h);
    this.drawGrid(ctx);
    const [x0, y0] = this.toCss(-this.halfX, -this.halfY);
    const [x1, y1] = this.toCss(this.halfX, this.halfY);
    ctx.fillStyle = "#0d141c";
    ctx.fillRect(x0, y0, x1 - x0, y1 - y0);
    this.drawGrid(ctx, true);
    ctx.strokeStyle = "#4a6380";
    ctx.lineWidth = 2;
    ctx.strokeRect(x0, y0, x1 - x0, y1 - y0);
    ctx.fillStyle = "#7c8a9c";
    ctx.font = "600 12px system-ui, sans-serif";
    ctx.textAlign = "left";
    ctx.textBaseline = "bottom";
    ctx.fillText(`linear workspace ±${(this.halfX / 1000).toFixed(2)} mm`, x0 + 6, y0 - 4);
    this.drawPlan(ctx);
    this.drawCentre(ctx);
    this.drawTip(ctx);
  }

  drawGrid(ctx, inside = false) {
    const limitX = Math.floor(this.halfX / GRID_UM) * GRID_UM;
    const limitY = Math.floor(this.halfY / GRID_UM) * GRID_UM;
    ctx.lineWidth = 1;
    for (let x = -limitX; x <= limitX; x += GRID_UM) {
      const [px, top] = this.toCss(x, -this.halfY);
      const [, bottom] = this.toCss(x, this.halfY);
      ctx.strokeStyle = x === 0 ? "#2e4157" : "#18222d";
      if (inside) {
        ctx.beginPath(); ctx.moveTo(px, top); ctx.lineTo(px, bottom); ctx.stroke();
      } else if (x % 1000 === 0) {
        ctx.fillStyle = "#6b7787";
        ctx.font = "11px system-ui, sans-serif";
        ctx.textAlign = "center";
        ctx.textBaseline = "top";
        ctx.fillText(`${x / 1000}`, px, bottom + 6);
      }
    }
    for (let y = -limitY; y <= limitY; y += GRID_UM) {
      const [left, py] = this.toCss(-this.halfX, y);
      const [right] = this.toCss(this.halfX, y);
      ctx.strokeStyle = y === 0 ? "#2e4157" : "#18222d";
      if (inside) {
        ctx.beginPath(); ctx.moveTo(left, py); ctx.lineTo(right, py); ctx.stroke();
      } else if (y % 1000 === 0) {
        ctx.fillStyle = "#6b7787";
        ctx.font = "11px system-ui, sans-serif";
        ctx.textAlign = "right";
        ctx.textBaseline = "middle";
        ctx.fillText(`${y / 1000}`, left - 6, py);
      }
    }
    if (!inside) {
      const [, bottom] = this.toCss(0, this.halfY);
      const [right] = this.toCss(this.halfX, 0);
      ctx.fillStyle = "#6b7787";
      ctx.textAlign = "right";
      ctx.textBaseline = "top";
      ctx.fillText("x mm", right, bottom + 6);
    }
  }

  polyline(ctx, points) {
    ctx.beginPath();
    points.forEach(([x, y], i) => {
      const [px, py] = this.toCss(x, y);
      if (i === 0) ctx.moveTo(px, py);
      else ctx.lineTo(px, py);
    });
  }

  drawPlan(ctx) {
    const points = this.outline || this.preview;
    if (!points || points.length < 2) return;
    const colour = this.refused ? "255, 77, 77" : "76, 194, 255";
    ctx.save();
    ctx.lineJoin = "round";
    ctx.lineCap = "round";
    // The band the probe's field of view sweeps, then the path of its centre.
    this.polyline(ctx, points);
    ctx.strokeStyle = `rgba(${colour}, ${this.outline ? 0.22 : 0.12})`;
    ctx.lineWidth = Math.max(2, this.fovUm * this.scale);
    ctx.stroke();
    this.polyline(ctx, points);
    ctx.strokeStyle = `rgba(${colour}, ${this.outline ? 0.95 : 0.6})`;
    ctx.lineWidth = 1.5;
    if (!this.outline) ctx.setLineDash([5, 5]);
    ctx.stroke();
    ctx.restore();
  }

  drawCentre(ctx) {
    const [x, y] = this.toCss(this.centre[0], this.centre[1]);
    ctx.save();
    ctx.strokeStyle = "#000";
    ctx.lineWidth = 5;
    this.cross(ctx, x, y, 13);
    ctx.strokeStyle = this.refused ? "#ff4d4d" : "#ffffff";
    ctx.lineWidth = 2;
    this.cross(ctx, x, y, 13);
    ctx.restore();
  }

  cross(ctx, x, y, r) {
    ctx.beginPath();
    ctx.moveTo(x - r, y); ctx.lineTo(x + r, y); ctx.moveTo(x, y - r); ctx.lineTo(x, y + r);
    ctx.stroke();
  }

  drawTip(ctx) {
    if (!this.tip) return;
    const [x, y] = this.toCss(this.tip[0], this.tip[1]);
    ctx.save();
    ctx.beginPath();
    ctx.arc(x, y, 7, 0, Math.PI * 2);
    ctx.fillStyle = this.tipLive ? "#2fd27a" : "#6b7686";
    ctx.fill();
    ctx.lineWidth = 2;
    ctx.strokeStyle = "#000";
    ctx.stroke();
    ctx.restore();
  }
}

/** A local sketch of a plan's path (drive frame, um), drawn dashed until the server's outline arrives. */
export function previewPath(plan) {
  const [cx, cy] = plan.centre_um;
  if (plan.pattern === "spiral") {
    const r = plan.diameter_um / 2;
    return Array.from({ length: 97 }, (_, i) => {
      const a = (i / 96) * Math.PI * 2;
      return [cx + r * Math.cos(a), cy + r * Math.sin(a)];
    });
  }
  if (plan.pattern === "raster") {
    const hw = plan.width_um / 2;
    const hh = plan.height_um / 2;
    return [[cx - hw, cy - hh], [cx + hw, cy - hh], [cx + hw, cy + hh], [cx - hw, cy + hh], [cx - hw, cy - hh]];
  }
  const a = ((plan.angle_deg || 0) * Math.PI) / 180;
  const half = plan.length_um / 2;
  return [[cx - half * Math.cos(a), cy - half * Math.sin(a)], [cx + half * Math.cos(a), cy + half * Math.sin(a)]];
}
