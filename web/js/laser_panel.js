// @ts-check
/* The laser procedure as five steps: tap a target on the mosaic, move the fibre over it, arm (held for 1.5 s, a
   deliberate act), fire, and re-scan to see the mark. Each step's button exists only when the engine would accept
   it; otherwise the step says what is missing (the interlock's own reason for arming). The panel is not shown at all
   to a role that cannot fire. */

import { el, fill, setText } from "./dom.js";
import { holdButton } from "./controls.js";
import * as fmt from "./format.js";

// Where a tap on the mosaic places the target. Not while armed: a stray tap would re-aim (and so disarm).
const AIM_STATES = new Set(["ready", "scanning", "paused"]);

export class LaserPanel {
  /**
   * @param {HTMLElement} root
   * @param {import("./main.js").ConsoleApp} app
   */
  constructor(root, app) {
    this.root = root;
    this.app = app;
    this.target = null;
    this.pulses = 0;
    this.lastShotTargetUm = null;
    this.renderedKey = null;
    this.build();
  }

  /** The panel is open and the state allows placing a target: taps on the mosaic then aim the laser. */
  get aiming() {
    const { store } = this.app;
    return this.app.activeTab === "laser" && store.mayFire && store.holdsLease && AIM_STATES.has(store.current);
  }

  build() {
    this.targetText = el("span", { className: "num", id: "laser-target" }, "none");
    this.moveBody = el("div", { className: "step-body" });
    this.armBody = el("div", { className: "step-body" });
    this.fireBody = el("div", { className: "step-body" });
    this.rescanBody = el("div", { className: "step-body" });
    this.armButton = holdButton({ id: "laser-arm", label: "Hold to arm the laser", holdingLabel: "Keep holding…",
      onHeld: () => this.arm() });
    this.steps = [
      this.step(1, "Target", el("div", { className: "step-body" },
        el("div", { className: "step-title" }, "Tap the mosaic where the mark should go"),
        el("div", { className: "dim" }, "Target (mosaic frame): ", this.targetText))),
      this.step(2, "Move", this.moveBody),
      this.step(3, "Arm", this.armBody),
      this.step(4, "Fire", this.fireBody),
      this.step(5, "Re-scan", this.rescanBody),
    ];
    this.armedCountdown = el("div", { className: "armed-count", id: "laser-countdown" }, "--");
    this.armedCard = el("div", { className: "card armed-card", id: "laser-armed-card", hidden: true },
      el("div", { className: "card-head" }, el("h2", { style: "color:#ffb3c4" }, "⚠ Laser armed"),
        el("span", { className: "dim" }, "expires in")),
      this.armedCountdown,
      el("button", { type: "button", className: "fire-btn", id: "laser-fire", onclick: () => this.fire() }, "FIRE"),
      el("button", { type: "button", className: "btn btn-warn btn-wide", id: "laser-disarm", onclick: () => this.disarm() },
        "Disarm"));
    this.info = el("dl", { className: "kv", id: "laser-info" });
    // The armed panel comes first: while armed, FIRE and the countdown are at the top, never below the fold.
    fill(this.root,
      this.armedCard,
      el("div", { className: "card needs-control" },
        el("div", { className: "card-head" }, el("h2", {}, "Laser marking")),
        el("div", { className: "steps" }, ...this.steps.map((s) => s.node))),
      el("div", { className: "card" }, el("h2", {}, "Interlock"), this.info));
  }

  step(n, name, body) {
    const node = el("div", { className: "step", dataset: { step: name.toLowerCase() } },
      el("span", { className: "step-n" }, String(n)), body);
    return { node, name };
  }

  mark(index, status) {
    const node = this.steps[index].node;
    node.classList.toggle("done", status === "done");
    node.classList.toggle("current", status === "current");
  }

  async placeTarget(xUm, yUm) {
    if (!this.aiming) return;
    const scan = this.app.mosaic.scanId;
    const body = { x_um: xUm, y_um: yUm };
    if (scan !== null && scan !== undefined) body.scan_id = scan;
    const result = await this.app.command("Set laser target", "/api/laser/target", body);
    if (result === null) return;
    this.target = [xUm, yUm];
    this.app.mosaic.setTarget(this.target);
    this.render();
  }

  clearTarget() {
    this.target = null;
    this.pulses = 0;
    this.app.mosaic.setTarget(null);
    this.render();
  }

  async move() {
    await this.app.command("Move to target", "/api/laser/move");
    this.app.refreshState();
  }

  async arm() {
    await this.app.command("Arm laser", "/api/laser/arm");
    this.app.refreshState();
  }

  async fire() {
    const result = await this.app.command("Fire", "/api/laser/fire");
    if (result !== null) {
      this.pulses += 1;
      this.lastShotTargetUm = this.target;
    }
    this.app.refreshState();
  }

  async disarm() {
    await this.app.command("Disarm", "/api/laser/disarm");
    this.app.refreshState();
  }

  async rescan() {
    await this.app.planner.rescan();
    this.app.refreshState();
  }

  /** Called at telemetry rate: the countdown and the interlock readings. */
  tick() {
    const { store } = this.app;
    const laser = /** @type {Partial<import("./api_types").LaserStatus>} */ (store.laser || {});
    const armed = store.current === "laser_armed" || store.current === "firing";
    const wasHidden = this.armedCard.hidden;
    this.armedCard.hidden = !(armed && store.mayFire);
    if (wasHidden && !this.armedCard.hidden) this.root.closest(".tab-panels").scrollTop = 0;
    if (armed) setText(this.armedCountdown, fmt.isNum(laser.remaining_arm_s) ? `${laser.remaining_arm_s.toFixed(1)} s` : "--");
    this.render();
  }

  render() {
    const { store } = this.app;
    const laser = /** @type {Partial<import("./api_types").LaserStatus>} */ (store.laser || {});
    const current = store.current;
    const valid = store.validCommands();
    const holds = store.holdsLease;
    const fresh = store.telemetryFresh();
    setText(this.targetText, this.target ? fmt.point(this.target) : "none yet");
    this.targetText.classList.toggle("num", Boolean(this.target));
    this.renderInfo(laser, fresh);
    const key = JSON.stringify([current, [...valid], holds, Boolean(this.target), laser.arm_refusal, this.pulses,
      Math.round(laser.distance_um || 0), fresh]);
    if (key === this.renderedKey) return;
    this.renderedKey = key;

    const targetSet = Boolean(this.target);
    const inPosition = targetSet && current === "ready" && laser.arm_refusal === null;
    this.mark(0, targetSet ? "done" : "current");

    // Move.
    const armedNow = current === "laser_armed" || current === "firing";
    if (armedNow) {
      fill(this.moveBody, el("div", { className: "step-title" }, "In position over the target"),
        el("div", { className: "dim" }, "Any motion now disarms the laser."));
      this.mark(1, "done");
    } else if (current === "moving_to_target") {
      fill(this.moveBody, el("div", { className: "step-title" }, "Moving the laser fibre over the target…"),
        el("div", { className: "row", style: "flex:none" }, el("span", { className: "spinner" }),
          el("span", { className: "dim" }, fmt.isNum(laser.distance_um) ? `${laser.distance_um.toFixed(0)} µm to go` : "")));
      this.mark(1, "current");
    } else if (targetSet && holds && valid.has("move_to_target")) {
      fill(this.moveBody, el("div", { className: "step-title" }, "Move the laser fibre over the target"),
        el("button", { type: "button", className: "btn btn-primary btn-wide", id: "laser-move", onclick: () => this.move() },
          inPosition ? "Move again" : "Move to target"));
      this.mark(1, inPosition ? "done" : "current");
    } else {
      fill(this.moveBody, el("div", { className: "step-title" }, "Move to the target"),
        el("div", { className: "why" }, this.whyNot(targetSet, holds, "move_to_target")));
      this.mark(1, "");
    }

    // Arm.
    if (armedNow) {
      fill(this.armBody, el("div", { className: "step-title" }, "Armed"), el("div", { className: "dim" }, "FIRE is in the red panel above."));
      this.mark(2, "done");
    } else if (holds && current === "ready" && laser.arm_refusal === null && targetSet) {
      this.armButton.disabled = false;
      fill(this.armBody, el("div", { className: "step-title" }, "Arm: press and hold for 1.5 s"), this.armButton,
        el("div", { className: "dim" }, `Arming expires after ${fmt.fixed(laser.arm_timeout_s)} s or on any motion.`));
      this.mark(2, "current");
    } else {
      fill(this.armBody, el("div", { className: "step-title" }, "Arm"),
        el("div", { className: "why", id: "laser-arm-why" },
          !targetSet ? "Place a target first." : laser.arm_refusal || this.whyNot(targetSet, holds, "arm_laser")));
      this.mark(2, "");
    }

    // Fire.
    fill(this.fireBody, el("div", { className: "step-title" }, "Fire one pulse"),
      el("div", { className: armedNow || this.pulses ? "dim" : "why" }, armedNow ? "Use FIRE in the armed panel." :
        this.pulses ? `${this.pulses} pulse${this.pulses > 1 ? "s" : ""} fired from this console.` : "Only once armed."));
    this.mark(3, armedNow ? "current" : this.pulses ? "done" : "");

    // Re-scan.
    if (this.pulses && holds && valid.has("start_scan")) {
      fill(this.rescanBody, el("div", { className: "step-title" }, "Re-scan the same area to see the mark"),
        el("button", { type: "button", className: "btn btn-go btn-wide", id: "laser-rescan", onclick: () => this.rescan() },
          "Re-scan"));
      this.mark(4, "current");
    } else {
      fill(this.rescanBody, el("div", { className: "step-title" }, "Re-scan"),
        el("div", { className: "why" }, this.pulses ? this.whyNot(true, holds, "start_scan") : "After firing."));
      this.mark(4, "");
    }
  }

  whyNot(targetSet, holds, command) {
    const { store } = this.app;
    if (!holds) return "Take control first.";
    if (!targetSet && command === "move_to_target") return "Place a target first.";
    if (!store.validCommands().has(command)) return `Not possible while ${fmt.stateName(store.current)}.`;
    return "";
  }

  renderInfo(laser, fresh) {
    const rows = [
      ["State", laser.armed ? "ARMED" : "safe"],
      ["Hardware enable", laser.hardware_enable_ok === undefined ? fmt.dash : laser.hardware_enable_ok ? "closed (ok)" : "OPEN"],
      ["Fibre to aim point", fmt.micrometres(laser.distance_um, 1)],
      ["Settled for", fmt.isNum(laser.settled_for_s) ? `${laser.settled_for_s.toFixed(2)} s of ${fmt.fixed(laser.settle_time_s, 2)} s` : fmt.dash],
      ["Latched by", laser.latched_by || "—"],
    ];
    const key = JSON.stringify(rows) + fresh;
    if (key === this.infoKey) return;
    this.infoKey = key;
    fill(this.info, ...rows.flatMap(([k, v]) => [el("dt", {}, k), el("dd", {}, v)]));
    this.info.parentElement.classList.toggle("stale", !fresh);
  }
}
