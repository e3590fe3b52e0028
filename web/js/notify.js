// @ts-check
/* Toasts for command outcomes: a refusal stays until dismissed (it explains why nothing happened), information fades. */

import { el } from "./dom.js";

export class Notifier {
  constructor(container) {
    this.container = container;
  }

  show(text, { tone = "info", timeoutMs = tone === "refused" ? 12000 : 4000, action = null } = {}) {
    const close = () => toast.remove();
    const toast = el("div", { className: `toast ${tone}`, role: tone === "refused" ? "alert" : "status" },
      el("span", { className: "toast-text", text }),
      action ? el("button", { className: "btn btn-small btn-primary", type: "button",
        onclick: () => { close(); action.run(); } }, action.label) : null,
      el("button", { className: "btn btn-small btn-ghost", type: "button", "aria-label": "Dismiss", onclick: close }, "✕"));
    this.container.append(toast);
    while (this.container.children.length > 3) this.container.firstElementChild.remove();
    if (timeoutMs) setTimeout(close, timeoutMs);
    return toast;
  }

  refused(what, error) {
    return this.show(`${what}: ${error.reason || error.message}`, { tone: "refused" });
  }
}
