// @ts-check
/* The laser's automatic ends and refusals in the words a surgeon reads, with the engine's own sentence kept for the
   "details" disclosure. The engine's reasons (engine.laser_interlock, the laser events of engine.events) name
   readings and limits for an engineer; the panel says what happened and what to do next. */

import { el } from "./dom.js";

/** @typedef {{ code: string, message: string, details: Record<string, any> }} LaserEvent */
/** @typedef {{ text: string, detail: string }} Explained */

/** The operator's own Disarm (the engine's reason when the state machine leaves laser_armed by disarm_laser). */
const OPERATOR_DISARM = "left laser_armed (disarm_laser)";

const MOVED = "The probe was commanded to move.";
const LOCKED = "The laser stays locked off until the instrument is reset.";

/** Engine reason (its start) -> what the surgeon reads, in the order they are tried. */
const DISARM_WORDS = [
  ["tip position reading is stale", "The probe's position reading came in late (the computer is busy), so the "
    + "laser could not be sure it was still over the target. Hold to arm again."],
  ["probe tip left the aim point", "The probe moved off the target. Move to the target again, then arm."],
  ["hardware enable input opened", "The laser's hardware safety enable opened (key switch, door or foot-switch "
    + "interlock). Close it, then arm again."],
  ["a scan started", "A scan was started."],
  ["the probe started moving", MOVED],
  ["motion command", MOVED],
  ["target changed", "The target was changed. Move to the new target, then arm."],
  ["estop", `The emergency stop was pressed. ${LOCKED}`],
  ["fault", `The instrument stopped with a fault. ${LOCKED}`],
  ["the console fed the laser's watchdog too late", "The computer was too busy to keep the laser's safety watchdog "
    + "fed. Hold to arm again."],
];

/** What left laser_armed ("left laser_armed (trigger)") -> what the surgeon reads. */
const LEFT_ARMED_WORDS = {
  estop: `The emergency stop was pressed. ${LOCKED}`,
  fault: `The instrument stopped with a fault. ${LOCKED}`,
  set_target: "The target was changed. Move to the new target, then arm.",
  start_scan: "A scan was started.",
  power_off: "The instrument was powered off.",
};

/** @param {string} reason the engine's reason for a disarm */
function disarmWords(reason) {
  const left = /^left laser_armed \((\w+)\)/.exec(reason);
  if (left) return LEFT_ARMED_WORDS[left[1]] || MOVED;
  const words = DISARM_WORDS.find(([start]) => reason.startsWith(start));
  return words ? words[1] : "Arm again when ready.";
}

/** Laser events that begin or end an arming: the newest of them says whether the last arming ended by itself. */
const ARMING_CODES = new Set(["laser.armed", "laser.disarmed", "laser.arm_expired", "laser.fire_permitted",
  "laser.pulse"]);

/**
 * Why the last arming ended without the surgeon's FIRE or Disarm, or null: from the newest arming event of the log
 * (live from /ws/state, and from GET /api/events after a reload).
 * @param {LaserEvent[]} events the console's events, oldest first
 * @returns {Explained | null}
 */
export function automaticDisarm(events) {
  for (let i = events.length - 1; i >= 0; i -= 1) {
    const event = events[i];
    if (!ARMING_CODES.has(event.code)) continue;
    if (event.code === "laser.arm_expired") {
      return { text: "Disarmed by the safety interlock. The arming ran out before FIRE was pressed. Hold to arm "
        + "again when ready.",
        detail: event.message };
    }
    if (event.code !== "laser.disarmed") return null;
    const reason = String((event.details && event.details.reason) || "");
    if (reason === OPERATOR_DISARM) return null;
    return { text: `Disarmed by the safety interlock. ${disarmWords(reason)}`, detail: event.message };
  }
  return null;
}

/** Refusal code of POST /api/laser/target -> what the surgeon reads. */
const TARGET_WORDS = {
  target_not_imaged: "No image there: place the target on the imaged tissue of the mosaic.",
  target_out_of_reach: "The laser cannot reach that point: pick one nearer the middle of the workspace.",
  not_latest_scan: "The laser aims on the latest scan's mosaic only: re-scan this area to aim here.",
};

/**
 * A refused target in plain words.
 * @param {{ code?: string, reason?: string, message?: string }} error
 * @returns {Explained}
 */
export function targetRefusal(error) {
  const detail = error.reason || error.message || "";
  return { text: TARGET_WORDS[error.code] || "The target was not set.", detail };
}

/**
 * The plain sentence with the engine's sentence behind a small "details" disclosure.
 * @param {Explained} explained
 * @param {string} id
 */
export function explanation(explained, id) {
  return el("div", { className: "explained", id },
    el("span", { className: "explained-text" }, explained.text),
    explained.detail ? el("details", { className: "explained-details" },
      el("summary", {}, "details"), el("code", {}, explained.detail)) : null);
}
