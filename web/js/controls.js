// @ts-check
/* Touch controls built from code: steppers, switches, segmented choices and the hold-to-confirm button. */

import { el } from "./dom.js";

/** A number with big - / + buttons; onChange(value) after every change (typed values on commit). */
export function stepper({ id, value, step, min, max, digits = 0, onChange }) {
  const input = el("input", { id, type: "text", inputmode: "decimal", value: value.toFixed(digits),
    "aria-label": id });
  const set = (next) => {
    const clamped = Math.min(max, Math.max(min, next));
    input.value = clamped.toFixed(digits);
    onChange(clamped);
  };
  const current = () => {
    const parsed = Number.parseFloat(input.value);
    return Number.isFinite(parsed) ? parsed : value;
  };
  input.addEventListener("change", () => {
    const parsed = Number.parseFloat(input.value);
    // A typed value outside the limits is passed on unclamped, so the server names the limit it breaks.
    if (Number.isFinite(parsed)) onChange(parsed);
  });
  const node = el("div", { className: "stepper" },
    el("button", { type: "button", "aria-label": `decrease ${id}`, onclick: () => set(current() - step) }, "−"),
    input,
    el("button", { type: "button", "aria-label": `increase ${id}`, onclick: () => set(current() + step) }, "+"));
  return node;
}

/** A two-state switch; onChange(checked). */
export function toggle({ id, label, checked, onChange }) {
  const stateText = el("span", { className: "switch-state" }, checked ? "On" : "Off");
  const node = el("button", { id, type: "button", className: "switch", role: "switch", "aria-checked": String(checked) },
    el("span", {}, label), el("span", { className: "row", style: "flex:none;gap:10px" }, stateText, el("span", { className: "knob" })));
  node.addEventListener("click", () => {
    const next = node.getAttribute("aria-checked") !== "true";
    node.setAttribute("aria-checked", String(next));
    stateText.textContent = next ? "On" : "Off";
    onChange(next);
  });
  return node;
}

/** One choice of several; onChange(value). */
export function segmented({ id, options, value, onChange, full = true }) {
  const node = el("div", { id, className: `segmented${full ? " full" : ""}`, role: "radiogroup" });
  for (const option of options) {
    const button = el("button", { type: "button", role: "radio", dataset: { value: option.value },
      className: option.value === value ? "on" : "", "aria-checked": String(option.value === value) }, option.label);
    button.addEventListener("click", () => {
      for (const other of node.children) {
        other.classList.toggle("on", other === button);
        other.setAttribute("aria-checked", String(other === button));
      }
      onChange(option.value);
    });
    node.append(button);
  }
  return node;
}

/**
 * A button that acts only after being held down for holdMs (a deliberate act, for arming the laser); letting go
 * early cancels. onHeld() runs once when the hold completes.
 */
export function holdButton({ id, label, holdingLabel, holdMs = 1500, onHeld }) {
  const fill = el("span", { className: "hold-fill" });
  const text = el("span", { className: "hold-label" }, label);
  const node = el("button", { id, type: "button", className: "hold" }, fill, text);
  let startMs = null;
  let frame = null;
  const cancel = () => {
    startMs = null;
    cancelAnimationFrame(frame);
    fill.style.width = "0";
    node.classList.remove("holding");
    text.textContent = label;
  };
  const tick = () => {
    if (startMs === null) return;
    const progress = Math.min(1, (performance.now() - startMs) / holdMs);
    fill.style.width = `${progress * 100}%`;
    if (progress >= 1) {
      cancel();
      onHeld();
      return;
    }
    frame = requestAnimationFrame(tick);
  };
  node.addEventListener("pointerdown", (event) => {
    if (node.disabled) return;
    node.setPointerCapture(event.pointerId);
    startMs = performance.now();
    node.classList.add("holding");
    text.textContent = holdingLabel;
    frame = requestAnimationFrame(tick);
  });
  node.addEventListener("pointerup", cancel);
  node.addEventListener("pointercancel", cancel);
  node.addEventListener("contextmenu", (event) => event.preventDefault());
  return node;
}
