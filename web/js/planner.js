// @ts-check
/* The scan planner: pattern, size, speed, servo and centre (tapped on the workspace map). Every change is checked by
   the server (POST /api/plans) before anything can move, and its figures (duration, area, overlap) or its refusal
   reason are shown; Start uses the checked plan's id, so what runs is exactly what was shown. */

import { el, fill, setText } from "./dom.js";
import { segmented, stepper, toggle } from "./controls.js";
import * as fmt from "./format.js";
import { WorkspaceMap, previewPath } from "./workspace_map.js";

const CHECK_DELAY_MS = 200;

const PATTERNS = [
  { value: "spiral", label: "Spiral" },
  { value: "raster", label: "Raster" },
  { value: "linear", label: "Linear" },
];

export class Planner {
  /**
   * @param {HTMLElement} root
   * @param {import("./main.js").ConsoleApp} app
   */
  constructor(root, app) {
    this.root = root;
    this.app = app;
    this.plan = { pattern: "spiral", diameter_um: 1000, width_um: 800, height_um: 800, length_um: 1000,
      angle_deg: 0, speed_um_s: 1000, servo: true, centre_um: [0, 0] };
    /** @type {(import("./api_types").PlanDocument & {version: number, body: object}) | null} the plan as the server
        checked it, for the plan version it was made from */
    this.checked = null;
    this.error = null;
    this.checking = false;
    this.version = 0;
    this.timer = null;
    this.lastStarted = null;
    this.build();
    app.store.on("telemetry", (t) => this.onTelemetry(t));
    app.store.on("instrument", (i) => this.onInstrument(i));
  }

  /** The request body for the plan as the form shows it. */
  body() {
    const p = this.plan;
    const body = { pattern: p.pattern, speed_um_s: p.speed_um_s, servo: p.servo, centre_um: [...p.centre_um] };
    if (p.pattern === "spiral") body.diameter_um = p.diameter_um;
    if (p.pattern === "raster") Object.assign(body, { width_um: p.width_um, height_um: p.height_um });
    if (p.pattern === "linear") Object.assign(body, { length_um: p.length_um, angle_deg: p.angle_deg });
    return body;
  }

  /** A checked plan matching the form, ready to start. */
  get ready() {
    return Boolean(this.checked && !this.checking && this.checked.version === this.version);
  }

  build() {
    this.current = el("div", { className: "card", id: "current-scan", hidden: true });
    const sizeRow = el("div", { className: "grid2", id: "size-fields" });
    this.sizeRow = sizeRow;
    this.speedField = el("label", { className: "field" }, el("span", {}, "Speed µm/s"),
      stepper({ id: "speed_um_s", value: this.plan.speed_um_s, step: 250, min: 250, max: 5000,
        onChange: (v) => this.update({ speed_um_s: v }) }));
    this.servoField = el("div", { className: "field", style: "display:flex;flex-direction:column;gap:6px" },
      el("span", { className: "field-label" }, "Visual servoing"),
      toggle({ id: "servo", label: "Servo", checked: this.plan.servo, onChange: (v) => this.update({ servo: v }) }));
    this.canvas = el("canvas", { id: "workspace-map", "aria-label": "Workspace map: tap to place the scan centre" });
    this.centreText = el("span", { className: "num", id: "plan-centre" });
    this.verdict = el("div", { id: "plan-verdict", className: "verdict checking" });
    this.estimate = el("div", { id: "plan-estimate", className: "estimate pending" });
    const form = el("div", { className: "card needs-control", id: "planner" },
      el("div", { className: "card-head" }, el("h2", {}, "Plan a scan")),
      segmented({ id: "pattern", options: PATTERNS, value: this.plan.pattern, onChange: (v) => this.update({ pattern: v }) }),
      sizeRow,
      this.verdict,
      this.estimate,
      el("div", { className: "field" },
        el("div", { className: "card-head" },
          el("span", { className: "field-label" }, "Centre — tap the map"),
          this.centreText),
        el("div", { className: "workspace-map" }, this.canvas),
        el("div", { className: "map-legend" },
          el("span", {}, el("i", { style: "background:#4cc2ff" }), "planned path (band: field of view)"),
          el("span", {}, el("i", { style: "background:#2fd27a;border-radius:50%" }), "tip now")),
        el("div", { className: "button-row" },
          el("button", { type: "button", className: "btn btn-small", id: "centre-origin",
            onclick: () => this.update({ centre_um: [0, 0] }) }, "Centre of workspace"),
          el("button", { type: "button", className: "btn btn-small", id: "centre-tip",
            onclick: () => this.centreOnTip() }, "Where the tip is"))));
    const viewOnly = el("div", { className: "card observer-only", id: "view-only-note" },
      el("h2", {}, "View only"),
      el("p", { className: "dim" }, "This console shows the instrument live but cannot command it. Scans are planned, "
        + "started and stopped, and the laser is used, on the console that holds control (see the top bar)."));
    fill(this.root, this.current, viewOnly, form);
    this.map = new WorkspaceMap(this.canvas, {
      onPick: (centre, final) => {
        this.plan.centre_um = centre;
        this.showCentre();
        if (final) this.update({});
        else this.drawPlan();
      },
    });
    this.buildSizeFields();
    this.showCentre();
    this.update({});
  }

  buildSizeFields() {
    const p = this.plan;
    const field = (label, key, step, min, max) => el("label", { className: "field" }, el("span", {}, label),
      stepper({ id: key, value: p[key], step, min, max, onChange: (v) => this.update({ [key]: v }) }));
    // Size fields first, then speed and servo: two per row whatever the pattern.
    if (p.pattern === "spiral") fill(this.sizeRow, field("Diameter µm", "diameter_um", 100, 100, 4000));
    if (p.pattern === "raster") fill(this.sizeRow, field("Width µm", "width_um", 100, 200, 4000),
      field("Height µm", "height_um", 100, 100, 4000));
    if (p.pattern === "linear") fill(this.sizeRow, field("Length µm", "length_um", 100, 100, 4000),
      field("Angle °", "angle_deg", 15, -180, 180));
    this.sizeRow.append(this.speedField, this.servoField);
  }

  update(changes) {
    const patternChanged = changes.pattern && changes.pattern !== this.plan.pattern;
    Object.assign(this.plan, changes);
    if (patternChanged) this.buildSizeFields();
    this.showCentre();
    this.version += 1;
    this.checking = true;
    this.error = null;
    this.showVerdict();
    this.drawPlan();
    clearTimeout(this.timer);
    this.timer = setTimeout(() => this.check(), CHECK_DELAY_MS);
    this.app.refreshControls();
  }

  async check() {
    const version = this.version;
    const body = this.body();
    try {
      const result = /** @type {import("./api_types").PlanDocument} */ (await this.app.api.post("/api/plans", body));
      if (version !== this.version) return;
      this.checked = { ...result, version, body };
      this.error = null;
    } catch (error) {
      if (version !== this.version) return;
      this.checked = null;
      this.error = error;
    }
    this.checking = false;
    this.showVerdict();
    this.drawPlan();
    this.app.refreshControls();
  }

  showCentre() {
    setText(this.centreText, fmt.point(this.plan.centre_um));
  }

  drawPlan() {
    const fresh = this.checked && this.checked.version === this.version;
    const fov = fresh && this.checked.estimate ? this.checked.estimate.fov_um : undefined;
    this.map.setPlan({ centre: this.plan.centre_um, outline: fresh ? this.checked.outline_um : null,
      preview: previewPath(this.plan), refused: Boolean(this.error), fovUm: fov });
  }

  showVerdict() {
    const v = this.verdict;
    if (this.checking) {
      v.className = "verdict checking";
      fill(v, el("span", { className: "spinner" }), el("span", {}, "Checking the plan with the instrument…"));
      this.estimate.classList.add("pending");
      return;
    }
    if (this.error) {
      v.className = "verdict refused";
      fill(v, el("span", { className: "verdict-icon" }, "✕"),
        el("div", {}, el("div", {}, "Plan refused"),
          el("div", { id: "plan-reason" }, this.error.reason),
          this.error.field ? el("div", { className: "verdict-field" }, `field: ${this.error.field}`) : null));
      fill(this.estimate);
      return;
    }
    if (!this.checked) return;
    v.className = "verdict ok";
    fill(v, el("span", { className: "verdict-icon" }, "✓"),
      el("div", {}, "Plan checked: inside the workspace. Nothing moves until you press Start."));
    this.showEstimate(this.checked.estimate || {});
  }

  showEstimate(e) {
    const overlap = e.overlap;
    const frameOverlap = typeof overlap === "number" ? overlap : overlap && overlap.frame_to_frame;
    const turnOverlap = overlap && typeof overlap === "object" ? overlap.turn_to_turn : null;
    const fig = (id, value, label) => el("div", { className: "fig", id }, el("b", {}, value), el("span", {}, label));
    this.estimate.classList.remove("pending");
    fill(this.estimate,
      fig("est-duration", fmt.seconds(e.duration_s), "duration"),
      fig("est-area", fmt.isNum(e.area_mm2) ? `${e.area_mm2.toFixed(2)} mm²` : fmt.dash, "area"),
      fig("est-overlap", fmt.percent(frameOverlap), "frame overlap"),
      fig("est-turn", turnOverlap === null || turnOverlap === undefined ? "n/a" : fmt.percent(turnOverlap),
        this.plan.pattern === "raster" ? "line overlap" : "turn overlap"),
      fig("est-length", fmt.length(e.length_um), "path length"),
      fig("est-pitch", fmt.isNum(e.pitch_um) ? fmt.micrometres(e.pitch_um) : "n/a", "pitch"));
  }

  centreOnTip() {
    const t = this.app.store.telemetry;
    const tip = t && (t.commanded_um || t.measured_um);
    if (tip) this.update({ centre_um: [Math.round(tip[0] / 10) * 10, Math.round(tip[1] / 10) * 10] });
  }

  /** Start the checked plan; returns the server's answer or null when refused. */
  async start() {
    if (!this.ready) return null;
    const checked = this.checked;
    const result = /** @type {import("./api_types").ScanStarted | null} */ (
      await this.app.command("Start scan", "/api/scans", { plan_id: checked.plan_id }));
    if (result) this.lastStarted = { body: checked.body, plan_id: checked.plan_id, scan_id: result.scan_id };
    return result;
  }

  /** Scan the latest scan's area again (after a laser pulse, to see the mark): its plan as the engine ran it. */
  async rescan() {
    const scan = this.app.store.instrument && this.app.store.instrument.scan;
    const body = scan && scan.plan ? requestFromPlan(scan.plan) : this.lastStarted ? this.lastStarted.body : this.body();
    return this.app.command("Re-scan", "/api/scans", body);
  }

  onTelemetry(t) {
    const live = this.app.store.telemetryFresh();
    this.map.setTip(t.commanded_um || t.measured_um || null, live);
  }

  onInstrument(instrument) {
    const ws = instrument.workspace;
    if (ws) this.map.setWorkspace(ws.half_width_x_um, ws.half_width_y_um);
    this.showCurrentScan(instrument.scan);
  }

  /** @param {import("./api_types").ScanSummary | null | undefined} scan */
  showCurrentScan(scan) {
    if (!scan) {
      this.current.hidden = true;
      return;
    }
    this.current.hidden = false;
    const plan = scan.plan;
    const size = plan.pattern === "spiral" ? `⌀ ${fmt.micrometres(plan.diameter_um)}`
      : plan.pattern === "raster" ? `${fmt.fixed(plan.width_um)} × ${fmt.micrometres(plan.height_um)}`
        : plan.pattern === "linear" ? fmt.micrometres(plan.length_um) : "";
    const figures = scan.figures;
    fill(this.current,
      el("div", { className: "card-head" }, el("h2", {}, `Scan ${scan.scan_id ?? ""}`),
        el("span", { className: "scan-status", dataset: { status: scan.status } }, scan.status)),
      el("dl", { className: "kv" },
        el("dt", {}, "Plan"), el("dd", {}, `${plan.pattern || ""} ${size} at ${fmt.fixed(plan.speed_um_s)} µm/s`),
        el("dt", {}, "Servo"), el("dd", {}, plan.servo === false ? "off" : "on"),
        el("dt", {}, "Planned duration"), el("dd", {}, fmt.seconds(figures.duration_s)),
        el("dt", {}, "Frames"), el("dd", {}, `${scan.frames ?? fmt.dash} (${scan.rejected_frames ?? 0} rejected)`),
        el("dt", {}, "Mosaic area"), el("dd", {}, fmt.isNum(scan.mosaic_coverage_mm2) ? `${scan.mosaic_coverage_mm2.toFixed(2)} mm²` : fmt.dash),
        el("dt", {}, "Tracked by camera"), el("dd", {}, fmt.trackedByCamera(scan.tracked_visually_fraction, scan.tracked_visually_time_fraction))));
  }
}

/** A POST /api/plans body from an engine plan (centre_x_um / centre_y_um; resolved point rate left to the server). */
function requestFromPlan(plan) {
  const body = { centre_um: [plan.centre_x_um || 0, plan.centre_y_um || 0] };
  for (const key of ["pattern", "diameter_um", "width_um", "height_um", "length_um", "angle_deg", "pitch_um",
    "speed_um_s", "servo"]) {
    if (plan[key] !== null && plan[key] !== undefined) body[key] = plan[key];
  }
  return body;
}
