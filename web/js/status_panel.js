// @ts-check
/* Status: the instrument state (current and desired), who holds control, each device, the control loop's timing,
   the servo and imaging readings, and the event log. Readings older than a second are greyed and say so. */

import { el, fill, setText } from "./dom.js";
import * as fmt from "./format.js";

/** @type {{label: string, path: string, command: import("./api_types").Command}[]} */
const LIFECYCLE = [
  { label: "Connect", path: "/api/instrument/connect", command: "connect" },
  { label: "Power on & home", path: "/api/instrument/power_on", command: "power_on" },
  { label: "Home", path: "/api/instrument/home", command: "home" },
  { label: "Power off", path: "/api/instrument/power_off", command: "power_off" },
  { label: "Reset", path: "/api/instrument/reset", command: "reset" },
];

const EVENT_FILTERS = [
  { value: "all", label: "All" },
  { value: "alerts", label: "Faults & refusals", kinds: ["fault", "refusal"] },
  { value: "scan", label: "Scans", kinds: ["scan"] },
  { value: "laser", label: "Laser", kinds: ["laser"] },
  { value: "calibration", label: "Calibration", kinds: ["calibration"] },
];

export class StatusPanel {
  /**
   * @param {HTMLElement} root
   * @param {import("./main.js").ConsoleApp} app
   */
  constructor(root, app) {
    this.root = root;
    this.app = app;
    this.filter = "all";
    this.keys = {};
    this.build();
    app.store.on("events", () => this.renderEvents());
  }

  build() {
    this.stateKv = el("dl", { className: "kv", id: "status-state" });
    this.lifecycle = el("div", { className: "button-row needs-control", id: "status-lifecycle" });
    this.leaseKv = el("dl", { className: "kv", id: "status-lease" });
    this.leaseButtons = el("div", { className: "button-row needs-control" });
    this.devices = el("div", { className: "devices", id: "status-devices" });
    this.timingKv = el("dl", { className: "kv", id: "status-timing" });
    this.motionKv = el("dl", { className: "kv", id: "status-motion" });
    this.imagingKv = el("dl", { className: "kv", id: "status-imaging" });
    this.staleNotes = [];
    const staleNote = () => {
      const note = el("span", { className: "stale-note", hidden: true });
      this.staleNotes.push(note);
      return note;
    };
    this.eventList = el("ul", { className: "events", id: "event-log" });
    this.filterRow = el("div", { className: "event-filters" }, ...EVENT_FILTERS.map((f) =>
      el("button", { type: "button", className: `btn btn-small${f.value === this.filter ? " on" : ""}`, dataset: { filter: f.value },
        onclick: (event) => {
          this.filter = f.value;
          for (const b of this.filterRow.children) b.classList.toggle("on", b === event.currentTarget);
          this.renderEvents();
        } }, f.label)));
    this.cards = {
      state: el("div", { className: "card" }, el("div", { className: "card-head" }, el("h2", {}, "Instrument"), staleNote()),
        this.stateKv, this.lifecycle),
      lease: el("div", { className: "card" }, el("h2", {}, "Control"), this.leaseKv, this.leaseButtons),
      devices: el("div", { className: "card" }, el("div", { className: "card-head" }, el("h2", {}, "Devices"), staleNote()), this.devices),
      motion: el("div", { className: "card" }, el("div", { className: "card-head" }, el("h2", {}, "Motion & servo"), staleNote()), this.motionKv),
      imaging: el("div", { className: "card" }, el("div", { className: "card-head" }, el("h2", {}, "Imaging"), staleNote()), this.imagingKv),
      timing: el("div", { className: "card" }, el("div", { className: "card-head" }, el("h2", {}, "Control loop (1 kHz)"), staleNote()), this.timingKv),
      events: el("div", { className: "card" }, el("h2", {}, "Event log"), this.filterRow, this.eventList),
    };
    fill(this.root, ...Object.values(this.cards));
  }

  changed(name, value) {
    const key = JSON.stringify(value);
    if (this.keys[name] === key) return false;
    this.keys[name] = key;
    return true;
  }

  kv(node, name, rows) {
    if (!this.changed(name, rows)) return;
    fill(node, ...rows.flatMap(([k, v]) => [el("dt", {}, k), el("dd", {}, v)]));
  }

  render() {
    const { store } = this.app;
    const instrument = store.instrument || {};
    const state = /** @type {Partial<import("./api_types").MachineState>} */ (instrument.state || {});
    const t = /** @type {Partial<import("./api_types").TelemetryMessage>} */ (store.telemetry || {});
    const fresh = store.telemetryFresh();
    const age = store.telemetryAgeS();
    for (const note of this.staleNotes) {
      note.hidden = fresh;
      if (!fresh) setText(note, age === null ? "no data yet" : `not live · ${age.toFixed(1)} s old`);
    }
    for (const name of ["state", "devices", "motion", "imaging", "timing"]) this.cards[name].classList.toggle("stale", !fresh);

    this.kv(this.stateKv, "state", [
      ["Current", fmt.stateName(state.current)],
      ["Desired", fmt.stateName(state.desired)],
      ["Since", fmt.isNum(state.since_s) && fmt.isNum(t.t_s) ? `${fmt.seconds(Math.max(0, t.t_s - state.since_s))} ago` : fmt.dash],
      ...(state.fault_cause ? [["Fault cause", state.fault_cause]] : []),
      ["Calibration", calibrationText(instrument.calibration)],
    ]);
    this.renderLifecycle();
    this.renderLease();
    this.renderDevices(instrument.devices, t);
    const timing = /** @type {Partial<import("./api_types").Timing>} */ (instrument.timing || {});
    const loop = /** @type {Partial<import("./api_types").LoopCounters>} */ (t.loop || {});
    this.kv(this.timingKv, "timing", [
      ["Lateness p50", fmt.microseconds(timing.lateness_p50_us)],
      ["Lateness p99", fmt.microseconds(timing.lateness_p99_us)],
      ["Lateness max", fmt.microseconds(timing.lateness_max_us)],
      ["Ticks run", fmt.fixed(loop.ticks_run ?? timing.ticks_run)],
      ["Ticks missed", fmt.fixed(loop.ticks_missed ?? timing.ticks_missed)],
    ]);
    this.kv(this.motionKv, "motion", [
      ["Planned", fmt.point(t.planned_um)],
      ["Commanded", fmt.point(t.commanded_um)],
      ["Measured", fmt.point(t.measured_um)],
      ["Estimated (registration)", fmt.point(t.estimated_um)],
      ["Servo error", servoError(t.servo_error_um)],
    ]);
    this.kv(this.imagingKv, "imaging", [
      ["Camera rate", fmt.isNum(t.frame_rate_hz) ? `${t.frame_rate_hz.toFixed(1)} fps` : fmt.dash],
      ["Registration quality", fmt.isNum(t.registration_quality) ? t.registration_quality.toFixed(3) : fmt.dash],
      ["Last frame registered", t.registration_accepted === true ? "accepted" : t.registration_accepted === false ? "REJECTED" : fmt.dash],
      ["Images dropped", `${this.app.images.droppedCount} by the server, ${this.app.images.skippedDecodes} here`],
    ]);
  }

  renderLifecycle() {
    const { store } = this.app;
    const valid = store.validCommands();
    const holds = store.holdsLease;
    if (!this.changed("lifecycle", [[...valid], holds])) return;
    fill(this.lifecycle, ...LIFECYCLE.map((a) => el("button", { type: "button", className: "btn btn-small",
      dataset: { command: a.command }, disabled: !(holds && valid.has(a.command)),
      onclick: async () => { await this.app.command(a.label, a.path); this.app.refreshState(); } }, a.label)));
  }

  renderLease() {
    const { store } = this.app;
    const lease = /** @type {Partial<import("./api_types").Lease>} */ (store.lease || {});
    const session = /** @type {Partial<import("./api_types").SessionDocument>} */ (store.session || {});
    const user = /** @type {Partial<import("./api_types").User>} */ (session.user || {});
    this.kv(this.leaseKv, "lease", [
      ["Held by", lease.holder ? `${lease.holder}${lease.role ? ` (${lease.role})` : ""}` : "nobody"],
      ["You are", user.name ? `${user.name} (${user.role})` : fmt.dash],
      ["Authentication", session.auth === "none" ? "none (local loopback)" : session.auth || fmt.dash],
      ["May fire laser", session.can_fire ? "yes" : "no"],
    ]);
    if (!this.changed("leaseButtons", [lease.holder, store.holdsLease, store.mayControl])) return;
    fill(this.leaseButtons,
      store.holdsLease
        ? el("button", { type: "button", className: "btn btn-small", id: "status-release", onclick: () => this.app.releaseLease() }, "Release control")
        : el("button", { type: "button", className: "btn btn-small btn-primary", id: "status-take", disabled: Boolean(lease.holder),
          onclick: () => this.app.takeLease() }, lease.holder ? `Held by ${lease.holder}` : "Take control"));
  }

  renderDevices(devices, t) {
    const entries = devices && typeof devices === "object" ? Object.entries(devices) : [];
    const rows = entries.map(([name, value]) => deviceRow(name, value));
    if (fmt.isNum(t.frame_rate_hz)) rows.push({ name: "camera rate", ok: t.frame_rate_hz > 0, detail: `${t.frame_rate_hz.toFixed(1)} fps` });
    if (t.laser && t.laser.hardware_enable_ok !== undefined) {
      rows.push({ name: "laser interlock", ok: Boolean(t.laser.hardware_enable_ok),
        detail: t.laser.hardware_enable_ok ? "enable closed" : "enable OPEN" });
    }
    if (!this.changed("devices", rows)) return;
    if (!rows.length) {
      fill(this.devices, el("p", { className: "muted" }, "No device report yet."));
      return;
    }
    fill(this.devices, ...rows.map((row) => el("div", { className: "device", dataset: { ok: row.ok === null ? "unknown" : String(row.ok) } },
      el("span", { className: "dot" }), el("span", { className: "device-name" }, row.name.replaceAll("_", " ")),
      el("span", { className: "device-detail" }, row.detail))));
  }

  renderEvents() {
    const spec = EVENT_FILTERS.find((f) => f.value === this.filter);
    const events = this.app.store.events.filter((e) => !spec.kinds || spec.kinds.includes(e.kind));
    const shown = events.slice(-150).reverse();
    fill(this.eventList, ...shown.map((e) => el("li", { dataset: { kind: e.kind } },
      el("span", { className: "ev-time" }, e.wall_time ? fmt.clockTime(e.wall_time) : fmt.isNum(e.t_s) ? `${e.t_s.toFixed(1)} s` : ""),
      el("span", { className: "ev-kind" }, e.kind),
      el("span", { className: "ev-message" }, e.message))));
    if (!shown.length) fill(this.eventList, el("li", {}, el("span"), el("span"), el("span", { className: "muted" }, "No events.")));
  }
}

function calibrationText(calibration) {
  if (!calibration) return fmt.dash;
  const background = calibration.background ? "darkfield ✓" : "darkfield —";
  const phi = calibration.phi ? `phi ${fmt.isNum(calibration.phi_deg) ? calibration.phi_deg.toFixed(2) : "?"}° ✓` : "phi —";
  return `${background} · ${phi}`;
}

function servoError(error) {
  if (Array.isArray(error)) return `${Math.hypot(error[0], error[1]).toFixed(1)} µm`;
  return fmt.micrometres(error, 1);
}

/** One device line from whatever the server reports for it: a bool, a status string, or an object with ok/status. */
function deviceRow(name, value) {
  if (typeof value === "boolean") return { name, ok: value, detail: value ? "ok" : "not ok" };
  if (typeof value === "string") return { name, ok: /^(ok|open|connected|ready|enabled|running|sim)/i.test(value) ? true : null, detail: value };
  if (value && typeof value === "object") {
    const ok = "ok" in value ? Boolean(value.ok) : "connected" in value ? Boolean(value.connected) : null;
    const parts = Object.entries(value).filter(([k]) => k !== "ok").slice(0, 4)
      .map(([k, v]) => `${k.replaceAll("_", " ")}: ${typeof v === "number" ? (Number.isInteger(v) ? v : v.toFixed(2)) : typeof v === "object" ? JSON.stringify(v) : v}`);
    return { name, ok, detail: parts.join(" · ") };
  }
  return { name, ok: null, detail: String(value) };
}
