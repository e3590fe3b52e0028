// @ts-check
/* The viser 3D view of the tip trajectory (display only), embedded while its tab is shown (a hidden WebGL view
   would keep drawing), with a link to open it on its own. */

import { el, fill } from "./dom.js";

export class Viewer3d {
  /**
   * @param {HTMLElement} root
   * @param {import("./main.js").ConsoleApp} app
   */
  constructor(root, app) {
    this.root = root;
    this.app = app;
    this.loaded = false;
  }

  hide() {
    if (!this.loaded) return;
    this.loaded = false;
    fill(this.root);
  }

  async show() {
    if (this.loaded) return;
    this.loaded = true;
    try {
      const { url } = /** @type {import("./api_types").ViewerAddress} */ (await this.app.api.get("/api/viewer"));
      fill(this.root,
        el("div", { className: "viewer3d-bar" },
          el("span", { className: "dim" }, "3D view of the tip trajectory (display only)"),
          el("a", { className: "btn btn-small", href: url, target: "_blank", rel: "noopener", id: "viewer3d-open" }, "Open in a new tab")),
        el("iframe", { src: url, title: "3D view of the tip trajectory", id: "viewer3d-frame" }));
    } catch (error) {
      this.loaded = false;
      fill(this.root, el("p", { className: "muted" }, `The 3D view is not available: ${error.reason || error.message}`),
        el("button", { type: "button", className: "btn", style: "margin:0 auto 24px", onclick: () => this.show() }, "Try again"));
    }
  }
}
