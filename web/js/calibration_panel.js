// @ts-check
/* Calibration as guided steps: the darkfield background (probe lifted off the tissue, then put back) and phi (the
   rotation between mosaic and drive axes, from short linear scans on still tissue). Each shows its last result. */

import { el, fill } from "./dom.js";
import * as fmt from "./format.js";

/* The engine's event codes of a routine's end: which result each one is, and which ones are failures. */
const RESULT_OF_CODE = {
  "calibration.background_captured": "background", "calibration.background_failed": "background",
  "calibration.phi_calibrated": "phi", "calibration.phi_failed": "phi", "calibration.phi_rejected": "phi",
};
const FAILURE_CODES = new Set(["calibration.background_failed", "calibration.phi_failed", "calibration.phi_rejected"]);

export class CalibrationPanel {
  /**
   * @param {HTMLElement} root
   * @param {import("./main.js").ConsoleApp} app
   */
  constructor(root, app) {
    this.root = root;
    this.app = app;
    this.results = { background: null, phi: null };
    this.running = null;
    this.renderedKey = null;
    app.store.on("events", (events) => this.noteEvents(events));
  }

  /** The simulated instrument reports where the probe is (lifted or on the tissue); real hardware does not. */
  get sim() {
    const devices = this.app.store.instrument && this.app.store.instrument.devices;
    return devices && devices.sim ? devices.sim : null;
  }

  /** @param {import("./store.js").AnyEvent[]} events */
  noteEvents(events) {
    for (const event of events.slice(-30)) {
      const result = RESULT_OF_CODE[event.code];
      if (result) this.results[result] = event;
    }
    this.render();
  }

  async simulateProbe(lifted) {
    await this.app.command(lifted ? "Lift the probe" : "Lower the probe", "/api/sim/probe", { lifted });
    this.app.refreshState();
  }

  async run(routine) {
    this.running = routine;
    const result = await this.app.command(routine === "background" ? "Darkfield capture" : "Phi calibration",
      `/api/calibration/${routine}`);
    if (result === null) this.running = null;
    this.app.refreshState();
  }

  render() {
    const { store } = this.app;
    const calibration = /** @type {Partial<import("./api_types").CalibrationStatus>} */ (
      (store.instrument && store.instrument.calibration) || {});
    const current = store.current;
    const valid = store.validCommands();
    const holds = store.holdsLease;
    const sim = this.sim;
    if (current !== "calibrating") this.running = null;
    const key = JSON.stringify([calibration, current, [...valid], holds, sim, this.running,
      this.results.background && this.results.background.seq, this.results.phi && this.results.phi.seq]);
    if (key === this.renderedKey) return;
    this.renderedKey = key;
    const canCalibrate = holds && valid.has("calibrate");
    const busy = current === "calibrating";
    const why = !holds ? "Take control first." : !valid.has("calibrate") ? `Not possible while ${fmt.stateName(current)} (needs ready).` : "";
    const lifted = sim ? Boolean(sim.probe_lifted) : null;

    const darkfield = el("div", { className: "card", id: "cal-darkfield" },
      el("div", { className: "card-head" }, el("h2", {}, "1 · Darkfield background"),
        el("span", { className: calibration.background ? "ok-text" : "warn-text" }, calibration.background ? "done" : "needed")),
      el("p", { className: "dim" }, "The bundle's own pattern, captured with the probe off the tissue, is subtracted from every frame."),
      el("div", { className: "instruction" }, el("span", { className: "big-icon" }, "▲"),
        el("span", {}, lifted === null ? "Lift the probe off the tissue, hold it still, then capture."
          : lifted ? "Probe is lifted off the tissue: capture now." : "Lift the probe off the tissue first.")),
      sim ? el("div", { className: "button-row needs-control" },
        el("button", { type: "button", className: "btn btn-small", id: "sim-lift", disabled: !holds || lifted,
          onclick: () => this.simulateProbe(true) }, "Lift probe (simulator)"),
        el("button", { type: "button", className: "btn btn-small", id: "sim-lower", disabled: !holds || !lifted,
          onclick: () => this.simulateProbe(false) }, "Lower probe (simulator)")) : null,
      el("button", { type: "button", className: "btn btn-primary btn-wide needs-control", id: "cal-background",
        disabled: !canCalibrate || lifted === false, onclick: () => this.run("background") },
      busy && this.running === "background" ? "Capturing…" : "Capture darkfield"),
      why ? el("div", { className: "why warn-text needs-control" }, why) : null,
      this.resultLine(this.results.background, calibration.background ? "Background installed." : "No background yet."),
      calibration.background && lifted ? el("div", { className: "instruction" }, el("span", { className: "big-icon" }, "▼"),
        el("span", {}, "Put the probe back on the tissue before the next step.")) : null);

    const phi = el("div", { className: "card", id: "cal-phi" },
      el("div", { className: "card-head" }, el("h2", {}, "2 · Phi (mosaic ↔ drive rotation)"),
        el("span", { className: calibration.phi ? "ok-text" : "warn-text" },
          calibration.phi ? `${fmt.isNum(calibration.phi_deg) ? calibration.phi_deg.toFixed(2) : "?"}°` : "needed")),
      el("p", { className: "dim" }, "Three short out-and-back scans along x on still tissue; the fitted rotation maps the mosaic onto the motors."),
      el("div", { className: "instruction" }, el("span", { className: "big-icon" }, "■"),
        el("span", {}, "Probe on the tissue; keep the specimen still.")),
      el("button", { type: "button", className: "btn btn-primary btn-wide needs-control", id: "cal-phi-run",
        disabled: !canCalibrate || !calibration.background || lifted === true, onclick: () => this.run("phi") },
      busy && this.running === "phi" ? "Calibrating…" : "Calibrate phi"),
      !calibration.background ? el("div", { className: "why warn-text needs-control" }, "Capture the darkfield first.") : null,
      this.resultLine(this.results.phi, calibration.phi ? `Calibrated: phi ${fmt.fixed(calibration.phi_deg, 2)}°` : "Not calibrated yet."));

    fill(this.root, darkfield, phi,
      busy ? el("div", { className: "card" }, el("div", { className: "row" }, el("span", { className: "spinner", style: "flex:none" }),
        el("span", {}, "Calibration running — the instrument reports the result when done."))) : null);
  }

  /** @param {import("./store.js").AnyEvent | null | undefined} event @param {string} fallback */
  resultLine(event, fallback) {
    if (!event) return el("div", { className: "cal-result" }, fallback);
    const failed = FAILURE_CODES.has(event.code);
    const d = event.details || {};
    const extras = [];
    if (fmt.isNum(d.frames)) extras.push(`${d.frames} frames`);
    if (fmt.isNum(d.bundle_radius_px)) extras.push(`bundle radius ${d.bundle_radius_px.toFixed(0)} px`);
    if (fmt.isNum(d.residual_um)) extras.push(`residual ${d.residual_um.toFixed(1)} µm`);
    if (fmt.isNum(d.fitted_scale)) extras.push(`scale ${d.fitted_scale.toFixed(3)}`);
    return el("div", { className: `cal-result ${failed ? "failed" : "ok"}` }, event.message,
      extras.length ? el("div", { className: "dim" }, extras.join(" · ")) : null);
  }
}
