// @ts-check
/* The laser procedure as five steps: tap a target on the mosaic, move the fibre over it, arm (held for 1.5 s, a
   deliberate act), fire, and re-scan to see the mark. Each step's button exists only when the engine would accept
   it; otherwise the step says what is missing (the interlock's own reason for arming). The panel is not shown at all
   to a role that cannot fire.

   Nothing moves under a finger that is down: the armed state (countdown, FIRE, Disarm) takes the place of the
   hold-to-arm control in one box of fixed size, so arming changes no control's position, and while any pointer is
   down the rest of the panel is not re-laid out (it catches up when the pointer is lifted). FIRE takes only a press
   of its own (fire_button.js). The target and the arming shown are the server's (the state document), so a reload
   shows what the engine still holds; an arming that ended by itself says why (laser_reasons.js). */

import { el, fill, setText } from "./dom.js";
import { holdButton } from "./controls.js";
import { FireButton } from "./fire_button.js";
import * as fmt from "./format.js";
import { automaticDisarm, explanation, targetRefusal } from "./laser_reasons.js";

// Where a tap on the mosaic places the target. Not while armed: a stray tap would re-aim (and so disarm).
const AIM_STATES = new Set(["ready", "scanning", "paused"]);
const ARMED_STATES = new Set(["laser_armed", "firing"]);

export class LaserPanel {
  /**
   * @param {HTMLElement} root
   * @param {import("./main.js").ConsoleApp} app
   */
  constructor(root, app) {
    this.root = root;
    this.app = app;
    this.pulses = 0;
    /** @type {import("./laser_reasons.js").Explained | null} why the last tap on the mosaic set no target */
    this.targetProblem = null;
    /** @type {string | null} the target last drawn on the mosaic (JSON), to draw it again only when it changes */
    this.drawnTarget = null;
    /** FIRE was pressed in this arming: it stays dead until the arming ends. */
    this.fireSent = false;
    this.renderedKey = null;
    this.noticeKey = null;
    /** Pointers down anywhere on the page: while there are any, only the fixed-size arm box is redrawn. */
    this.pointersDown = new Set();
    this.build();
    this.watchPointers();
  }

  /** The panel is open and the state allows placing a target: taps on the mosaic then aim the laser. */
  get aiming() {
    const { store } = this.app;
    return this.app.activeTab === "laser" && store.mayFire && store.holdsLease && AIM_STATES.has(store.current);
  }

  /** The target the engine holds on the mosaic shown (mosaic frame, um), or null: the server's, so that a reload
      shows it, and a target placed on an earlier scan is not drawn on a newer scan's mosaic.
      @returns {[number, number] | null} */
  get target() {
    const placed = this.app.store.instrument && this.app.store.instrument.laser_target;
    if (!placed || (placed.scan_id !== null && placed.scan_id !== this.app.mosaic.scanId)) return null;
    return placed.target_um;
  }

  watchPointers() {
    const down = (/** @type {PointerEvent} */ event) => this.pointersDown.add(event.pointerId);
    const up = (/** @type {PointerEvent} */ event) => {
      this.pointersDown.delete(event.pointerId);
      if (this.pointersDown.size === 0) this.render();
    };
    document.addEventListener("pointerdown", down, true);
    document.addEventListener("pointerup", up, true);
    document.addEventListener("pointercancel", up, true);
    window.addEventListener("blur", () => {
      this.pointersDown.clear();
      this.render();
    });
  }

  build() {
    this.targetText = el("span", { className: "num", id: "laser-target" }, "none");
    this.targetNote = el("div", { className: "step-note", id: "laser-target-problem", hidden: true });
    this.moveBody = el("div", { className: "step-body" });
    this.fireBody = el("div", { className: "step-body" });
    this.rescanBody = el("div", { className: "step-body" });
    this.armButton = holdButton({ id: "laser-arm", label: "Hold to arm the laser", holdingLabel: "Keep holding…",
      onHeld: () => this.arm() });
    this.armNote = el("div", { className: "arm-note why", id: "laser-arm-why" });
    this.armView = el("div", { className: "arm-view", id: "laser-arm-view" }, this.armButton, this.armNote);
    this.armedCountdown = el("span", { className: "armed-count", id: "laser-countdown" }, "--");
    this.fireButton = new FireButton({ id: "laser-fire", label: "FIRE", onFire: () => this.fire() });
    this.armedView = el("div", { className: "arm-view armed-view", id: "laser-armed-card", hidden: true },
      el("div", { className: "armed-status", role: "status" }, el("span", {}, "⚠ Laser armed"), this.armedCountdown),
      el("div", { className: "armed-actions" }, this.fireButton.node,
        el("button", { type: "button", className: "btn btn-warn", id: "laser-disarm", onclick: () => this.disarm() },
          "Disarm")));
    this.disarmNotice = el("div", { className: "step-note", id: "laser-disarm-reason", role: "status", hidden: true });
    this.steps = [
      this.step(1, "Target", el("div", { className: "step-body" },
        el("div", { className: "step-title" }, "Tap the mosaic where the mark should go"),
        el("div", { className: "dim" }, "Target (mosaic frame): ", this.targetText), this.targetNote)),
      this.step(2, "Move", this.moveBody),
      this.step(3, "Arm", el("div", { className: "step-body" },
        el("div", { className: "step-title" }, "Arm: press and hold for 1.5 s"),
        el("div", { className: "arm-box", id: "laser-arm-box" }, this.armView, this.armedView),
        this.disarmNotice)),
      this.step(4, "Fire", this.fireBody),
      this.step(5, "Re-scan", this.rescanBody),
    ];
    this.info = el("dl", { className: "kv", id: "laser-info" });
    fill(this.root,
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

  /** A tap on the mosaic: the engine decides (a point off the imaged tissue is refused, and the step says why). */
  async placeTarget(xUm, yUm) {
    if (!this.aiming) return;
    const scan = this.app.mosaic.scanId;
    const body = { x_um: xUm, y_um: yUm };
    if (scan !== null && scan !== undefined) body.scan_id = scan;
    try {
      await this.app.api.post("/api/laser/target", body);
      this.targetProblem = null;
    } catch (error) {
      this.targetProblem = targetRefusal(error);
    }
    await this.app.refreshState();
    this.render();
  }

  /** A new server session: nothing fired from this console in it yet. */
  forgetSession() {
    this.pulses = 0;
    this.targetProblem = null;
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
    this.fireSent = true;
    const result = await this.app.command("Fire", "/api/laser/fire");
    if (result !== null) this.pulses += 1;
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

  /** Called at telemetry rate and on every state change. */
  tick() {
    this.render();
  }

  render() {
    const { store } = this.app;
    const laser = /** @type {Partial<import("./api_types").LaserStatus>} */ (store.laser || {});
    const target = this.target;
    const targetKey = JSON.stringify(target);
    if (targetKey !== this.drawnTarget) {
      this.drawnTarget = targetKey;
      this.app.mosaic.setTarget(target);
    }
    this.renderArmBox(laser, Boolean(target));
    if (this.pointersDown.size > 0) return;
    const fresh = store.telemetryFresh();
    setText(this.targetText, target ? fmt.point(target) : "none yet");
    this.targetText.classList.toggle("num", Boolean(target));
    this.renderNotes();
    this.renderInfo(laser, fresh);
    const current = store.current;
    const valid = store.validCommands();
    const holds = store.holdsLease;
    // The distance only while it is shown (moving): a re-render replaces the step's buttons, and one replaced under
    // a tap loses the tap.
    const distance = current === "moving_to_target" ? Math.round(laser.distance_um || 0) : null;
    const key = JSON.stringify([current, [...valid], holds, target, laser.arm_refusal, this.pulses, distance, fresh]);
    if (key === this.renderedKey) return;
    this.renderedKey = key;
    this.renderSteps(laser, Boolean(target), current, valid, holds);
  }

  /** The arm box: hold-to-arm, or in its place (same box, same size) the countdown with FIRE and Disarm. */
  renderArmBox(laser, targetSet) {
    const { store } = this.app;
    const current = store.current;
    const armed = ARMED_STATES.has(current) && store.mayFire;
    if (!armed) this.fireSent = false;
    this.armView.hidden = armed;
    this.armedView.hidden = !armed;
    this.fireButton.setLive(armed && current === "laser_armed" && store.holdsLease && !this.fireSent);
    this.fireButton.refresh();
    if (armed) {
      setText(this.armedCountdown, current === "firing" ? "firing…"
        : fmt.isNum(laser.remaining_arm_s) ? `${laser.remaining_arm_s.toFixed(1)} s` : "--");
      return;
    }
    const holds = store.holdsLease;
    const armable = holds && current === "ready" && laser.arm_refusal === null && targetSet;
    this.armButton.disabled = !armable;
    setText(this.armNote, armable ? `Arming lasts ${fmt.fixed(laser.arm_timeout_s)} s; any motion disarms.`
      : !targetSet ? "Place a target first." : laser.arm_refusal || this.whyNot(targetSet, holds, "arm_laser"));
    this.armNote.classList.toggle("why", !armable);
    this.armNote.classList.toggle("dim", armable);
  }

  /** The target's refusal and the last arming's automatic end, each in plain words with the engine's behind
      "details" (redrawn only when they change, so an open disclosure stays open). */
  renderNotes() {
    const { store } = this.app;
    const notice = ARMED_STATES.has(store.current) ? null
      : automaticDisarm(/** @type {import("./laser_reasons.js").LaserEvent[]} */ (store.events));
    const key = JSON.stringify([this.targetProblem, notice]);
    if (key === this.noticeKey) return;
    this.noticeKey = key;
    this.targetNote.hidden = this.targetProblem === null;
    fill(this.targetNote, this.targetProblem && explanation(this.targetProblem, "laser-target-why"));
    this.disarmNotice.hidden = notice === null;
    fill(this.disarmNotice, notice && explanation(notice, "laser-disarm-why"));
  }

  renderSteps(laser, targetSet, current, valid, holds) {
    const armedNow = ARMED_STATES.has(current);
    const inPosition = targetSet && current === "ready" && laser.arm_refusal === null;
    this.mark(0, targetSet ? "done" : "current");

    // Move.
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

    this.mark(2, armedNow ? "done" : holds && current === "ready" && laser.arm_refusal === null && targetSet ? "current" : "");

    // Fire.
    fill(this.fireBody, el("div", { className: "step-title" }, "Fire one pulse"),
      el("div", { className: armedNow || this.pulses ? "dim" : "why" }, armedNow ? "Press FIRE in the arm box once it lights." :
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
