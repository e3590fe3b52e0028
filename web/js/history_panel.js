// @ts-check
/* Past scans: the list from the server, each with its figures, a mosaic viewer (pan / pinch zoom, scale bar) and
   downloads (PNG, OME-TIFF, trajectory CSV, events). */

import { el, fill } from "./dom.js";
import * as fmt from "./format.js";
import { MosaicView } from "./mosaic_view.js";

export class HistoryPanel {
  /**
   * @param {HTMLElement} root
   * @param {import("./main.js").ConsoleApp} app
   * @param {HTMLElement} modal
   */
  constructor(root, app, modal) {
    this.root = root;
    this.app = app;
    this.modal = modal;
    /** @type {import("./api_types").ScanDocument[]} */
    this.scans = [];
    this.error = null;
    this.loadedMs = 0;
    this.list = el("ul", { className: "scan-list", id: "scan-list" });
    this.note = el("p", { className: "muted" });
    fill(root, el("div", { className: "card" },
      el("div", { className: "card-head" }, el("h2", {}, "Past scans"),
        el("button", { type: "button", className: "btn btn-small", onclick: () => this.refresh() }, "Refresh")),
      this.note, this.list));
  }

  async refresh() {
    this.loadedMs = performance.now();
    try {
      this.scans = /** @type {import("./api_types").ScanDocument[]} */ (await this.app.api.get("/api/scans"));
      this.error = null;
    } catch (error) {
      this.error = error;
    }
    this.render();
  }

  render() {
    // Redrawn only when something changed, so a refresh never swaps a button under a finger.
    const key = JSON.stringify([this.scans, this.error && this.error.reason]);
    if (key === this.renderedKey) return;
    this.renderedKey = key;
    this.note.textContent = this.error ? `Could not load the scans: ${this.error.reason}`
      : this.scans.length ? "" : "No scans yet.";
    const items = [...this.scans].sort((a, b) => (b.scan_id ?? 0) - (a.scan_id ?? 0));
    fill(this.list, ...items.map((scan) => this.item(scan)));
  }

  /** @param {import("./api_types").ScanDocument} scan */
  item(scan) {
    const f = scan.figures;
    const plan = scan.plan;
    const id = scan.scan_id;
    // Only what the server says exists for this scan (a scan that never scanned has no mosaic or trajectory).
    const results = scan.results || {};
    const download = (name, label) => (results[name] || !scan.results ? this.downloadButton(id, name, label) : null);
    const duration = fmt.isNum(scan.duration_s) ? scan.duration_s : f.duration_s;
    const meta = [
      plan.pattern || f.pattern,
      fmt.dateTime(scan.started_at),
      fmt.seconds(duration),
      fmt.isNum(scan.coverage_mm2) ? `${scan.coverage_mm2.toFixed(2)} mm² imaged`
        : fmt.isNum(f.area_mm2) ? `${f.area_mm2.toFixed(2)} mm² planned` : null,
      fmt.isNum(scan.frames) ? `${scan.frames} frames` : null,
      fmt.isNum(scan.tracked_visually_fraction)
        ? `tracked by camera: ${fmt.trackedByCamera(scan.tracked_visually_fraction, scan.tracked_visually_time_fraction)}` : null,
    ].filter(Boolean).join(" · ");
    return el("li", { className: "scan-item", dataset: { scanId: id } },
      el("span", { className: "scan-title" }, `Scan ${id}`),
      el("span", { className: "scan-status", dataset: { status: scan.status } }, scan.status),
      el("span", { className: "scan-meta" }, meta),
      el("div", { className: "button-row" },
        results["mosaic.png"] || !scan.results
          ? el("button", { type: "button", className: "btn btn-small btn-primary", onclick: () => this.open(scan) }, "View")
          : el("span", { className: "muted" }, "no mosaic"),
        download("mosaic.png", "PNG"), download("mosaic.ome.tif", "TIFF"), download("trajectory.csv", "CSV"),
        download("events.jsonl", "Log")));
  }

  /**
   * A button saving one result file: the ticket its URL needs is fetched when it is tapped (a ticket is good for a
   * minute, a list of scans stays on screen far longer). A refusal shows in the list's note.
   */
  downloadButton(id, name, label) {
    const save = () => this.app.api.download(`/api/scans/${id}/${name}`).catch((error) => {
      this.note.textContent = `Could not download ${name}: ${error.reason || error.message}`;
    });
    return el("button", { type: "button", className: "btn btn-small", dataset: { download: name }, onclick: save }, label);
  }

  /** The scan's mosaic full-screen (below the top bar: the e-stop stays visible). */
  /** @param {import("./api_types").ScanDocument} scan */
  async open(scan) {
    const id = scan.scan_id;
    const canvas = el("canvas", { className: "pane-canvas", id: "history-canvas" });
    const status = el("span", { className: "muted" }, "Loading…");
    const close = () => {
      this.modal.hidden = true;
      fill(this.modal);
    };
    fill(this.modal, el("div", { className: "modal-box" },
      el("div", { className: "modal-head" }, el("h3", {}, `Scan ${id} · ${scan.status}`), status,
        this.downloadButton(id, "mosaic.png", "PNG"), this.downloadButton(id, "mosaic.ome.tif", "OME-TIFF"),
        this.downloadButton(id, "trajectory.csv", "CSV"),
        el("button", { type: "button", className: "btn btn-small btn-primary", id: "history-close", onclick: close }, "Close")),
      el("div", { className: "modal-body" }, canvas)));
    this.modal.hidden = false;
    const view = new MosaicView(canvas, { emptyText: "No mosaic for this scan" });
    try {
      const bitmap = await createImageBitmap(await this.app.api.blob(`/api/scans/${id}/mosaic.png`));
      // The pixel size of this session's live mosaics (fixed by the probe's optics): the scan document does not
      // carry its mosaic's; before a live mosaic has been seen no scale bar is drawn.
      const umPerPx = this.app.mosaic.umPerPx;
      view.setImage(bitmap, [0, 0], umPerPx);
      status.textContent = umPerPx ? `${bitmap.width} × ${bitmap.height} px · ${umPerPx.toFixed(2)} µm/px`
        : `${bitmap.width} × ${bitmap.height} px (pixel size not known: no scale bar)`;
    } catch (error) {
      status.textContent = `The mosaic could not be loaded (${error.message}).`;
    }
  }
}
