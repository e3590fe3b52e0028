// @ts-check
/* FIRE, as a gesture of its own. A pulse is requested only by a press that began on FIRE itself, after FIRE was on
   screen for FIRE_SETTLE_MS, and ended on it: a finger (or mouse button) already down when FIRE appeared, one that
   went down elsewhere (the hold-to-arm button that FIRE replaces) and slid or was lifted over FIRE, or a tap in the
   first moments after FIRE appeared (a tap meant for what was there before) never fires. The keyboard keeps the same
   rule: Enter or Space pressed on the focused FIRE after the settle time and released on it. The button's click
   event is not used at all, because a browser delivers a click for a press that began on another element. */

import { el } from "./dom.js";

/** How long FIRE must have been on screen before a press on it counts. */
export const FIRE_SETTLE_MS = 400;

const FIRE_KEYS = new Set(["Enter", " "]);

export class FireButton {
  /**
   * @param {{ id: string, label: string, onFire: () => void }} options
   */
  constructor({ id, label, onFire }) {
    this.onFire = onFire;
    /** The settle time in force (a test may lengthen it to press before it is over on any machine). */
    this.settleMs = FIRE_SETTLE_MS;
    /** @type {number | null} when FIRE was first painted since it was last made live (performance.now() ms) */
    this.shownMs = null;
    this.live = false;
    /** @type {{ pointerId: number, counts: boolean } | { key: string, counts: boolean } | null} the press under
        way that began on FIRE, and whether it began after the settle time */
    this.press = null;
    this.node = el("button", { id, type: "button", className: "fire-btn", dataset: { ready: "false", verdict: "none" },
      "aria-disabled": "true" }, label);
    this.node.addEventListener("pointerdown", (event) => this.pointerDown(event));
    this.node.addEventListener("pointerup", (event) => this.pointerUp(event));
    this.node.addEventListener("pointercancel", () => { this.press = null; });
    this.node.addEventListener("click", (event) => event.preventDefault());
    this.node.addEventListener("keydown", (event) => this.keyDown(event));
    this.node.addEventListener("keyup", (event) => this.keyUp(event));
    this.node.addEventListener("blur", () => { this.press = null; });
    this.node.addEventListener("contextmenu", (event) => event.preventDefault());
  }

  /** Make FIRE usable (shown, armed) or not. The settle time counts from the first display frame after it became
      live, so a page held back by a busy machine does not count time FIRE was not yet visible. */
  setLive(live) {
    if (live === this.live) return;
    this.live = live;
    this.press = null;
    this.shownMs = null;
    if (live) {
      requestAnimationFrame((frameMs) => {
        if (!this.live) return;
        this.shownMs = frameMs;
        setTimeout(() => this.refresh(), this.settleMs);
      });
    }
    this.refresh();
  }

  /** Whether a press beginning at timeMs (an event's timeStamp) counts. */
  settledAt(timeMs) {
    return this.live && this.shownMs !== null && timeMs - this.shownMs >= this.settleMs;
  }

  /** The look follows the rule: dimmed until a press would count. */
  refresh() {
    const ready = this.settledAt(performance.now());
    this.node.dataset.ready = String(ready);
    this.node.setAttribute("aria-disabled", String(!ready));
  }

  /** What became of the last press (for the record and for tests): fired, too_early, began_elsewhere, left. */
  judge(verdict) {
    this.node.dataset.verdict = verdict;
  }

  /** @param {PointerEvent} event */
  pointerDown(event) {
    this.press = null;
    if (!event.isPrimary || (event.pointerType === "mouse" && event.button !== 0)) return;
    this.press = { pointerId: event.pointerId, counts: this.settledAt(event.timeStamp) };
    if (!this.press.counts) this.judge("too_early");
  }

  /** @param {PointerEvent} event */
  pointerUp(event) {
    const press = this.press;
    this.press = null;
    if (press === null || !("pointerId" in press) || press.pointerId !== event.pointerId) {
      this.judge("began_elsewhere");
      return;
    }
    if (!press.counts) return;
    const box = this.node.getBoundingClientRect();
    const inside = event.clientX >= box.left && event.clientX <= box.right && event.clientY >= box.top
      && event.clientY <= box.bottom;
    if (inside) this.fire();
    else this.judge("left");
  }

  /** @param {KeyboardEvent} event */
  keyDown(event) {
    if (!FIRE_KEYS.has(event.key)) return;
    event.preventDefault();
    if (event.repeat) return;
    this.press = { key: event.key, counts: this.settledAt(event.timeStamp) };
    if (!this.press.counts) this.judge("too_early");
  }

  /** @param {KeyboardEvent} event */
  keyUp(event) {
    if (!FIRE_KEYS.has(event.key)) return;
    event.preventDefault();
    const press = this.press;
    this.press = null;
    if (press === null || !("key" in press) || press.key !== event.key) this.judge("began_elsewhere");
    else if (press.counts) this.fire();
  }

  fire() {
    if (!this.live) return;
    this.judge("fired");
    this.setLive(false);
    this.onFire();
  }
}
