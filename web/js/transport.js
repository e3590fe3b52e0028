// @ts-check
/* The bar under the images: what the instrument is doing now and the one or few commands that make sense in this
   state (connect, power on, start, pause, resume, stop, abort, reset). A button is enabled only when the engine
   lists its command as valid and this console holds the control lease; the engine still has the last word. */

import { el, fill, setText } from "./dom.js";
import * as fmt from "./format.js";

const ACTIONS = {
  connect: { label: "Connect instrument", path: "/api/instrument/connect", command: "connect", style: "btn-primary" },
  power_on: { label: "Power on & home", path: "/api/instrument/power_on", command: "power_on", style: "btn-primary" },
  power_off: { label: "Power off", path: "/api/instrument/power_off", command: "power_off", style: "" },
  start: { label: "Start scan", command: "start_scan", style: "btn-go btn-big" },
  pause: { label: "Pause", path: "/api/scans/current/pause", command: "pause", style: "btn-warn btn-big" },
  resume: { label: "Resume", path: "/api/scans/current/resume", command: "resume", style: "btn-go btn-big" },
  stop: { label: "Stop scan", path: "/api/scans/current/stop", command: "stop_scan", style: "btn-big" },
  abort: { label: "Abort", path: "/api/scans/current/abort", command: "abort_scan", style: "btn-big" },
  reset: { label: "Reset", path: "/api/instrument/reset", command: "reset", style: "btn-primary btn-big" },
  disarm: { label: "Disarm laser", path: "/api/laser/disarm", command: "disarm_laser", style: "btn-warn btn-big" },
};

const BY_STATE = {
  disconnected: { title: "Not connected", detail: "Connect to open the motors, camera, DAQ and laser.", actions: ["connect"] },
  idle: { title: "Motors off", detail: "Power on to enable the motors; they home to the workspace centre.", actions: ["power_on"] },
  homing: { title: "Homing…", detail: "The tip is moving to the workspace centre.", actions: ["power_off"] },
  ready: { title: "Ready", actions: ["start"] },
  calibrating: { title: "Calibrating…", detail: "Follow the steps on the Calibrate tab.", actions: ["abort"] },
  scanning: { title: "Scanning", actions: ["pause", "stop", "abort"] },
  paused: { title: "Paused", detail: "The tip holds still where it is.", actions: ["resume", "stop", "abort"] },
  moving_to_target: { title: "Moving the laser to the target…", actions: ["abort"] },
  laser_armed: { title: "Laser armed", detail: "Fire on the Laser tab, or disarm.", actions: ["disarm"] },
  firing: { title: "Firing", detail: "One pulse.", actions: [] },
  fault: { title: "Fault", actions: ["reset"] },
  estop: { title: "E-stop engaged — motion held", detail: "Reset, then power on (homes) to continue.", actions: ["reset"] },
};

export class Transport {
  /**
   * @param {HTMLElement} root
   * @param {import("./main.js").ConsoleApp} app
   */
  constructor(root, app) {
    this.root = root;
    this.app = app;
    this.title = el("div", { className: "t-title", id: "transport-title" });
    this.detail = el("div", { className: "t-detail", id: "transport-detail" });
    this.bar = el("div", { className: "progress", hidden: true }, el("div"));
    this.actions = el("div", { className: "t-actions" });
    fill(root, el("div", { className: "t-status" }, this.title, this.detail, this.bar), this.actions);
    this.renderedKey = null;
    this.progress = null;
  }

  render() {
    const { store } = this.app;
    const current = store.current;
    const spec = BY_STATE[current] || { title: current ? fmt.stateName(current) : "Waiting for the instrument…", actions: [] };
    const scan = store.instrument && store.instrument.scan;
    this.root.classList.toggle("fault", current === "fault" || current === "estop");
    let title = spec.title;
    const mosaic = this.app.mosaic;
    const imaging = scan && mosaic.hasContent && mosaic.scanId === scan.scan_id;
    if (current === "scanning" && scan && scan.status === "approaching" && !imaging) title = "Approaching the scan's start point…";
    else if ((current === "scanning" || current === "paused") && scan) title = `${spec.title} — scan ${scan.scan_id}`;
    setText(this.title, title);
    setText(this.detail, this.detailText(current, spec));
    this.showProgress(current, scan);
    this.renderActions(current, spec);
  }

  detailText(current, spec) {
    const { store, planner } = this.app;
    if (current === "fault") {
      const cause = store.instrument && store.instrument.state && store.instrument.state.fault_cause;
      return `${cause || "cause not reported"} — reset, then power on to continue.`;
    }
    if (current === "ready") {
      if (!store.mayControl) return "Holding still.";
      if (planner.error) return `Plan refused: ${planner.error.reason}`;
      if (!planner.ready) return "Checking the plan…";
      const e = planner.checked.estimate;
      return `${planner.plan.pattern} plan checked · ${fmt.seconds(e.duration_s)} · ${fmt.isNum(e.area_mm2) ? e.area_mm2.toFixed(2) : "—"} mm²`;
    }
    if (current === "moving_to_target") {
      const laser = store.laser;
      return laser && fmt.isNum(laser.distance_um) ? `${laser.distance_um.toFixed(0)} µm from the aim point` : "";
    }
    return spec.detail || "";
  }

  /** Progress of the running scan: time since it began scanning (the approach not counted; a pause stops the
      clock) against its planned duration. */
  showProgress(current, scan) {
    const t = this.app.store.telemetry;
    const duration = scan && scan.figures ? scan.figures.duration_s : null;
    // Scanning proper begins with the scan's first mosaic tile (the state document may report it up to a second late).
    const mosaic = this.app.mosaic;
    const running = scan && (current === "scanning" || current === "paused") && scan.status !== "approaching"
      || (scan && current === "scanning" && mosaic.hasContent && mosaic.scanId === scan.scan_id);
    if (!running || !t || !fmt.isNum(duration)) {
      this.bar.hidden = true;
      this.progress = null;
      return;
    }
    if (!this.progress || this.progress.scanId !== scan.scan_id) {
      this.progress = { scanId: scan.scan_id, elapsedS: 0, lastT: t.t_s };
    }
    if (current === "scanning") this.progress.elapsedS += Math.max(0, t.t_s - this.progress.lastT);
    this.progress.lastT = t.t_s;
    const elapsed = this.progress.elapsedS;
    this.bar.hidden = false;
    this.bar.firstElementChild.style.width = `${Math.min(100, (elapsed / duration) * 100)}%`;
    if (current === "scanning") {
      setText(this.detail, `${fmt.seconds(elapsed)} of ${fmt.seconds(duration)} · ${scan.frames ?? 0} frames`);
    }
  }

  renderActions(current, spec) {
    const { store, planner } = this.app;
    if (!store.mayControl) {
      const holder = store.lease && store.lease.holder;
      const key = `observer:${holder}`;
      if (key === this.renderedKey) return;
      this.renderedKey = key;
      fill(this.actions, el("span", { className: "observer-note", id: "observer-note" },
        `View only · control held by ${holder || "nobody"}`));
      return;
    }
    const valid = store.validCommands();
    const holds = store.holdsLease;
    const startReady = planner.ready;
    const key = JSON.stringify([current, [...valid], holds, startReady, store.lease && store.lease.holder]);
    if (key === this.renderedKey) return;
    this.renderedKey = key;
    const buttons = [];
    if (!holds) {
      const holder = store.lease && store.lease.holder;
      buttons.push(el("button", { type: "button", className: "btn btn-primary btn-big", id: "transport-take",
        disabled: Boolean(holder), onclick: () => this.app.takeLease() },
        holder ? `Control held by ${holder}` : "Take control"));
    }
    for (const name of spec.actions) {
      const action = ACTIONS[name];
      const enabled = holds && valid.has(action.command) && (name !== "start" || startReady);
      buttons.push(el("button", { type: "button", id: `action-${name}`, className: `btn ${action.style}`,
        disabled: !enabled, onclick: () => this.run(name) }, action.label));
    }
    fill(this.actions, ...buttons);
  }

  async run(name) {
    const action = ACTIONS[name];
    if (name === "start") {
      await this.app.planner.start();
    } else {
      await this.app.command(action.label, action.path);
    }
    this.app.refreshState();
  }
}
