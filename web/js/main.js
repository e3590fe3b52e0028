// @ts-check
/* The surgeon console: wires the server's REST API and its three WebSockets (state, telemetry, images) to the
   panels, keeps the top bar (state, control, link, e-stop) current, and never presents a reading older than a
   second as live. /observer (or ?observer=1) is the same page with every control left out. */

import { Api } from "./api.js";
import { CalibrationPanel } from "./calibration_panel.js";
import { DisplayTiming } from "./display_timing.js";
import { byId, childElements, setText } from "./dom.js";
import * as fmt from "./format.js";
import { HistoryPanel } from "./history_panel.js";
import { ImageStream } from "./image_stream.js";
import { LaserPanel } from "./laser_panel.js";
import { LiveSocket } from "./live_socket.js";
import { MosaicView } from "./mosaic_view.js";
import { Notifier } from "./notify.js";
import { Planner } from "./planner.js";
import { ProbeView } from "./probe_view.js";
import { StatusPanel } from "./status_panel.js";
import { STALE_AFTER_MS, Store } from "./store.js";
import { Transport } from "./transport.js";
import { Viewer3d } from "./viewer3d.js";

/** @typedef {import("./api_types").StateDocument} StateDocument */
/** @typedef {import("./api_types").SessionDocument} SessionDocument */
/** @typedef {import("./api_types").Lease} Lease */
/** @typedef {import("./api_types").StoredEvent} StoredEvent */
/** @typedef {import("./api_types").StreamedEvent} StreamedEvent */
/** @typedef {import("./api_types").TelemetryMessage} TelemetryMessage */
/** @typedef {import("./api_types").HelloMessage | import("./api_types").StateMessage | import("./api_types").LeaseMessage
    | import("./api_types").EventMessage | import("./api_types").DroppedMessage | import("./api_types").ErrorMessage}
    StateChannelMessage What /ws/state sends. */
/** @typedef {TelemetryMessage | import("./api_types").DroppedMessage | import("./api_types").SubscribedMessage
    | import("./api_types").PongMessage | import("./api_types").ErrorMessage} TelemetryChannelMessage What
    /ws/telemetry sends. */

const TICK_MS = 150;
const TELEMETRY_HZ = 30;
const HISTORY_REFRESH_MS = 3000;
const EVENTS_PAGE = 1000;
const FRAME_ADAPT_MS = 1000;
const SILENT_TELEMETRY_MS = 3000;
const SILENT_STATE_MS = 4000;
const SCAN_END_CODES = new Set(["scan.completed", "scan.stopped", "scan.aborted", "scan.faulted", "scan.interrupted"]);
const TIP_STATES = new Set(["scanning", "paused", "moving_to_target", "laser_armed", "firing", "ready", "calibrating"]);
const TONES = {
  ready: "ok", scanning: "busy", homing: "busy", calibrating: "busy", moving_to_target: "busy", paused: "warn",
  laser_armed: "danger", firing: "danger", fault: "danger", estop: "danger", idle: "idle", disconnected: "idle",
};

function isObserverPage() {
  const path = window.location.pathname.replace(/\/+$/, "");
  return path.endsWith("/observer") || new URLSearchParams(window.location.search).get("observer") === "1";
}

export class ConsoleApp {
  constructor() {
    this.api = new Api();
    this.store = new Store({ observerPage: isObserverPage() });
    this.notifier = new Notifier(byId("toasts"));
    this.timing = new DisplayTiming();
    this.activeTab = this.store.observerPage ? "status" : "scan";
    this.sessionId = null;
    this.stateRefresh = null;
    this.stateRefreshAgain = false;
    /** When the e-stop was last pressed and when the page first showed the instrument in estop after that. */
    this.lastEstop = null;
    this.lastTickMs = null;
    this.lastAdaptMs = 0;

    this.mosaic = new MosaicView(/** @type {HTMLCanvasElement} */ (byId("mosaic-canvas")), {
      onTap: (x, y) => this.laser && this.laser.placeTarget(x, y),
      onDrawn: (shown, nowMs) => this.timing.mosaicShown(shown, nowMs),
    });
    this.probe = new ProbeView(/** @type {HTMLCanvasElement} */ (byId("probe-canvas")), {
      onDrawn: (header, nowMs) => {
        this.timing.frameShown(header, nowMs);
        this.images.noteFrameDelay(this.timing.delayMs(header.t_server_s, nowMs));
      },
    });
    this.images = new ImageStream({ api: this.api, store: this.store, mosaic: this.mosaic, probe: this.probe,
      onMosaicReset: () => this.laser && this.laser.render() });
    this.planner = new Planner(byId("tab-scan"), this);
    this.transport = new Transport(byId("transport"), this);
    this.laser = new LaserPanel(byId("tab-laser"), this);
    this.calibration = new CalibrationPanel(byId("tab-calibrate"), this);
    this.status = new StatusPanel(byId("tab-status"), this);
    this.history = new HistoryPanel(byId("tab-history"), this, byId("modal"));
    this.viewer3d = new Viewer3d(byId("viewer3d-body"), this);

    this.authProblem = null;
    this.stateSocket = new LiveSocket("state", () => this.api.socketUrl("/ws/state"), {
      onMessage: (text) => this.onStateMessage(/** @type {string} */ (text)),
      onOpen: () => this.onStateOpen(),
      onStatus: (connected) => this.store.setLink("state", connected),
      onRefused: (reason) => { this.authProblem = reason; },
    });
    this.telemetrySocket = new LiveSocket("telemetry", () => this.api.socketUrl("/ws/telemetry"), {
      onMessage: (text) => this.onTelemetryMessage(/** @type {string} */ (text)),
      onOpen: (socket) => socket.send({ type: "subscribe", telemetry_hz: TELEMETRY_HZ }),
      onStatus: (connected) => this.store.setLink("telemetry", connected),
    });

    // State changes show at once (not at the next tick): the armed panel with FIRE, the transport's buttons.
    this.store.on("instrument", () => {
      this.renderTop();
      this.laser.tick();
      this.transport.render();
    });
    this.store.on("lease", () => this.renderTop());
    this.store.on("session", () => this.applyRole());
    this.store.on("links", () => this.renderTop());
    this.installChrome();
  }

  start() {
    this.applyRole();
    this.stateSocket.start();
    this.telemetrySocket.start();
    this.images.start();
    this.api.get("/api/session").then((/** @type {SessionDocument} */ s) => this.store.setSession(s)).catch((error) => {
      if (error.status === 401) this.authProblem = error.reason;
    });
    this.refreshState();
    setInterval(() => this.tick(), TICK_MS);
    document.body.classList.remove("booting");
  }

  // ---- commands

  /** POST a command; a refusal is shown with the server's reason. Returns the answer, or null when refused. */
  async command(what, path, body = {}) {
    try {
      const result = await this.api.post(path, body);
      return result ?? {};
    } catch (error) {
      const free = !(this.store.lease && this.store.lease.holder);
      if (error.code === "no_lease" && free && this.store.mayControl) {
        this.notifier.show(`${what}: ${error.reason}`, { tone: "refused", action: { label: "Take control", run: () => this.takeLease() } });
      } else {
        this.notifier.refused(what, error);
      }
      return null;
    }
  }

  async takeLease() {
    const lease = /** @type {Lease | null} */ (await this.command("Take control", "/api/lease/take"));
    if (lease) this.store.setLease(lease);
  }

  async releaseLease() {
    const lease = /** @type {Lease | null} */ (await this.command("Release control", "/api/lease/release"));
    if (lease) this.store.setLease(lease);
  }

  /** Fetch the whole state document now (after a command), at most one request in flight. A refresh asked for
      while one is in flight is run again when it ends: the answer in flight may predate the command that asked
      (a probe lowered after the state was read), and a stale document must not be the last one shown. */
  refreshState() {
    if (this.stateRefresh) {
      this.stateRefreshAgain = true;
      return this.stateRefresh;
    }
    this.stateRefresh = this.api.get("/api/state").then((/** @type {StateDocument} */ doc) => this.acceptStateDocument(doc))
      .catch(() => {})
      .finally(() => {
        this.stateRefresh = null;
        if (this.stateRefreshAgain) {
          this.stateRefreshAgain = false;
          this.refreshState();
        }
      });
    return this.stateRefresh;
  }

  /** @param {StateDocument} doc */
  acceptStateDocument(doc) {
    if (!doc) return;
    if (doc.session_id !== undefined && doc.session_id !== this.sessionId) {
      // A new server session: its event numbers start again, and the old mosaic (and a target placed on it) belong
      // to an engine that is gone.
      if (this.sessionId !== null) {
        this.store.events = [];
        this.store.lastEventSeq = -1;
        this.fetchEvents();
        this.mosaic.reset();
        this.laser.forgetSession();
      }
      this.sessionId = doc.session_id;
    }
    this.store.setInstrument(doc);
    if (doc.lease && JSON.stringify(doc.lease) !== JSON.stringify(this.store.lease)) this.store.setLease(doc.lease);
  }

  refreshControls() {
    if (this.transport) this.transport.render();
    if (this.laser) this.laser.render();
  }

  // ---- sockets

  onStateOpen() {
    this.fetchEvents();
    this.refreshState();
    this.history.refresh();
  }

  /** The session's events up to now, page by page (GET /api/events answers the oldest first, EVENTS_PAGE at a
      time): the newest are the ones the panels read (the laser's last disarm after a reload). */
  async fetchEvents() {
    try {
      for (;;) {
        const since = this.store.lastEventSeq;
        /** @type {StoredEvent[]} */
        const events = await this.api.get(`/api/events?limit=${EVENTS_PAGE}${since >= 0 ? `&since_seq=${since}` : ""}`);
        this.store.addEvents(events);
        if (events.length < EVENTS_PAGE) return;
      }
    } catch {
      // The state socket delivers new events anyway; the gap is filled at the next reconnection.
    }
  }

  /** @param {string} text */
  onStateMessage(text) {
    /** @type {StateChannelMessage} */
    let message;
    try {
      message = JSON.parse(text);
    } catch {
      return;
    }
    if (message.type === "hello") {
      if (message.session) this.store.setSession(message.session);
      if (message.state) this.acceptStateDocument(message.state);
      if (message.lease) this.store.setLease(message.lease);
    } else if (message.type === "state") {
      this.acceptStateDocument(message.state);
    } else if (message.type === "lease") {
      this.store.setLease(message.lease);
    } else if (message.type === "event") {
      this.store.addEvents([message.event]);
      this.onEvent(message.event);
    } else if (message.type === "dropped") {
      this.fetchEvents();
    }
  }

  /** @param {StreamedEvent} event */
  onEvent(event) {
    if (SCAN_END_CODES.has(event.code)) {
      this.history.refresh();
    }
  }

  /** @param {string} text */
  onTelemetryMessage(text) {
    /** @type {TelemetryChannelMessage} */
    let message;
    try {
      message = JSON.parse(text);
    } catch {
      return;
    }
    if (message.type !== "telemetry") return;
    const now = performance.now();
    this.timing.noteTelemetry(message.t_s, now);
    this.store.setTelemetry(message);
    this.updateTip(message);
    // The state socket pushes every change; telemetry is 60 Hz, so a disagreement means a push is on its way or
    // was lost: fetch the document rather than wait.
    if (message.state && message.state !== this.store.current) this.refreshState();
  }

  /** The tip on the mosaic: the estimate, from the rotated drive frame back to the mosaic frame (phi).
      @param {TelemetryMessage} t */
  updateTip(t) {
    const estimate = mosaicFrame(t.estimated_um, this.store.instrument);
    if (!estimate || !TIP_STATES.has(t.state) || (t.scan_id !== null && t.scan_id !== undefined && t.scan_id !== this.mosaic.scanId)) {
      this.mosaic.setTip(null, false);
      return;
    }
    // The path is the scan's own: from its first tile on (the approach to the start point is left out).
    const onPath = t.state === "scanning" && this.mosaic.hasContent && this.mosaic.scanId === t.scan_id;
    this.mosaic.setTip(estimate, this.store.telemetryFresh(), onPath);
  }

  // ---- page chrome

  installChrome() {
    const estop = byId("estop");
    const send = async () => {
      this.lastEstop = { pressed_ms: performance.now(), shown_ms: null };
      estop.classList.add("pressed");
      try {
        await this.api.post("/api/estop", {});
        estop.classList.add("sent");
        setTimeout(() => estop.classList.remove("sent"), 2500);
      } catch (error) {
        this.notifier.show(`E-STOP NOT DELIVERED: ${error.reason}. Use the hardware stop.`, { tone: "refused", timeoutMs: 0 });
      } finally {
        estop.classList.remove("pressed");
        this.refreshState();
      }
    };
    // Pointer-down, not click: the stop goes out the moment the finger lands. Keyboard activation uses click.
    estop.addEventListener("pointerdown", (event) => { event.preventDefault(); send(); });
    estop.addEventListener("click", (event) => { if (event.detail === 0) send(); });

    for (const button of childElements("view-switch")) {
      button.addEventListener("click", () => this.setView(button.dataset.view));
    }
    for (const button of childElements("tabs")) {
      button.addEventListener("click", () => this.setTab(button.dataset.tab));
    }
    byId("zoom-in").addEventListener("click", () => this.mosaic.zoomBy(1.5));
    byId("zoom-out").addEventListener("click", () => this.mosaic.zoomBy(1 / 1.5));
    byId("zoom-fit").addEventListener("click", () => this.mosaic.fit());
    byId("lease-action").addEventListener("click", () => (this.store.holdsLease ? this.releaseLease() : this.takeLease()));
    const wide = byId("viewer").clientWidth >= 640;
    this.setView(wide ? "both" : "mosaic");
    this.setTab(this.activeTab);
  }

  setView(view) {
    byId("stage").dataset.view = view;
    for (const button of childElements("view-switch")) button.classList.toggle("on", button.dataset.view === view);
    if (view === "3d") this.viewer3d.show();
    else this.viewer3d.hide();
    this.images.setFramesWanted(view === "probe" || view === "both");
    this.mosaic.requestDraw();
    this.probe.requestDraw();
  }

  setTab(tab) {
    this.activeTab = tab;
    for (const button of childElements("tabs")) button.classList.toggle("on", button.dataset.tab === tab);
    for (const panel of document.querySelectorAll(".tab-panel")) panel.classList.toggle("on", panel.id === `tab-${tab}`);
    if (tab === "history") this.history.refresh();
    this.renderAim();
  }

  /** Show or leave out what the role (and the observer page) may not use. */
  applyRole() {
    const { store } = this;
    document.body.classList.toggle("observer", store.observerPage);
    document.body.classList.toggle("read-only", !store.mayControl);
    byId("mode-tag").hidden = store.mayControl;
    byId("mode-tag").textContent = store.observerPage ? "OBSERVER · VIEW ONLY" : "VIEW ONLY";
    for (const button of childElements("tabs")) {
      const needs = button.dataset.needs;
      const hidden = (needs === "fire" && !store.mayFire) || (needs === "control" && !store.mayControl);
      button.hidden = hidden;
      if (hidden && this.activeTab === button.dataset.tab) this.setTab("status");
    }
    this.renderTop();
  }

  renderAim() {
    const aiming = this.laser.aiming;
    byId("mosaic-pane").classList.toggle("aiming", aiming);
    byId("aim-hint").hidden = !aiming || !this.mosaic.hasContent || Boolean(this.laser.target);
  }

  renderTop() {
    const { store } = this;
    const current = store.current;
    const fresh = store.stateFresh();
    const box = byId("state-box");
    box.dataset.tone = TONES[current] || "idle";
    box.dataset.state = current || "unknown";
    box.classList.toggle("stale", !fresh);
    setText(byId("state-current"), current ? fmt.stateName(current) : "unknown");
    if (current === "estop" && this.lastEstop && this.lastEstop.shown_ms === null) this.lastEstop.shown_ms = performance.now();
    const desired = store.desired;
    let desiredText = desired && desired !== current ? `→ ${fmt.stateName(desired)}` : "";
    if (!fresh) desiredText = current ? "last known · not live" : "waiting for the instrument";
    setText(byId("state-desired"), desiredText);

    /** @type {Partial<Lease>} */
    const lease = store.lease || {};
    const leaseBox = byId("lease-box");
    leaseBox.classList.toggle("mine", store.holdsLease && store.mayControl);
    leaseBox.classList.toggle("other", Boolean(lease.holder) && !(store.holdsLease && store.mayControl));
    const mine = store.holdsLease && store.mayControl;
    setText(byId("lease-holder"), lease.holder ? (mine ? `you (${lease.holder})` : `${lease.holder}${lease.role ? ` · ${lease.role}` : ""}`) : "nobody");
    const action = byId("lease-action");
    action.hidden = !store.mayControl || (Boolean(lease.holder) && !store.holdsLease);
    setText(action, store.holdsLease ? "Release" : "Take control");

    const armed = current === "laser_armed" || current === "firing";
    document.body.classList.toggle("laser-armed", armed);
    byId("armed-banner").hidden = !armed;
    this.renderLink();
  }

  renderLink() {
    const { store } = this;
    const links = store.links;
    const allUp = links.state && links.telemetry && links.images;
    const fresh = store.telemetryFresh();
    const linkBox = byId("link-box");
    const banner = byId("banner");
    if (allUp && fresh) {
      linkBox.dataset.link = "live";
      setText(byId("link-text"), "live");
      banner.hidden = true;
      return;
    }
    if (this.authProblem) {
      linkBox.dataset.link = "down";
      setText(byId("link-text"), "not signed in");
      banner.hidden = false;
      const text = `Not signed in: ${this.authProblem}. Open the console with the access token you were given: `
        + `${window.location.origin}${window.location.pathname}#token=YOUR_TOKEN`;
      if (banner.dataset.text !== text) {
        banner.dataset.text = text;
        banner.textContent = text;
      }
      return;
    }
    linkBox.dataset.link = allUp ? "connecting" : "down";
    const age = store.telemetryAgeS();
    const down = Object.entries(links).filter(([, up]) => !up).map(([name]) => name);
    setText(byId("link-text"), allUp ? "no data" : "reconnecting");
    banner.hidden = false;
    const text = allUp
      ? `No data from the instrument for ${age === null ? "a while" : `${age.toFixed(1)} s`} — readings shown are not live.`
      : `Connection to the instrument lost (${down.join(", ")}) — reconnecting… Readings shown are not live.`;
    if (banner.dataset.text !== text) {
      banner.dataset.text = text;
      banner.replaceChildren(Object.assign(document.createElement("span"), { className: "spinner" }), text);
    }
  }

  /** Every TICK_MS: staleness labels, countdowns, progress, and the panels that show telemetry. */
  tick() {
    const now = performance.now();
    const { store } = this;
    // A stream silent for seconds is a dead connection, unless this page itself was stalled (its messages are then
    // still queued behind the tick): reconnect only after a tick that ran on time.
    const stalled = this.lastTickMs !== null && now - this.lastTickMs > 1000;
    this.lastTickMs = now;
    if (!stalled) {
      if (this.telemetrySocket.connected && now - this.telemetrySocket.lastMessageMs > SILENT_TELEMETRY_MS) this.telemetrySocket.reconnect();
      if (this.stateSocket.connected && now - this.stateSocket.lastMessageMs > SILENT_STATE_MS) this.stateSocket.reconnect();
    }
    if (now - this.lastAdaptMs > FRAME_ADAPT_MS) {
      this.lastAdaptMs = now;
      this.images.adaptFrameRate();
    }
    this.renderTop();
    this.renderViews(now);
    this.renderAim();
    const laser = store.laser;
    if (store.current === "laser_armed" && laser) {
      setText(byId("armed-countdown"), fmt.isNum(laser.remaining_arm_s) ? `${laser.remaining_arm_s.toFixed(1)} s` : "--");
    }
    this.transport.render();
    this.laser.tick();
    if (this.activeTab === "calibrate") this.calibration.render();
    if (this.activeTab === "status") this.status.render();
    // A scan's files are archived a moment after it ends, without an event: the open list looks again now and then.
    if (this.activeTab === "history" && now - this.history.loadedMs > HISTORY_REFRESH_MS) this.history.refresh();
  }

  renderViews(now) {
    const { store } = this;
    const t = store.telemetry;
    const fresh = store.telemetryFresh(now);
    const imagesUp = store.links.images;

    // Probe view: live when a frame arrived within the last second on a live connection.
    const frameAge = this.images.lastFrameMs ? now - this.images.lastFrameMs : null;
    const probeLive = imagesUp && frameAge !== null && frameAge < STALE_AFTER_MS;
    const probeTag = byId("probe-live");
    probeTag.dataset.live = probeLive ? "live" : frameAge === null ? "none" : "stale";
    setText(probeTag, probeLive ? "LIVE" : frameAge === null ? "NO SIGNAL" : `NOT LIVE · ${(frameAge / 1000).toFixed(1)} s old`);
    byId("probe-pane").classList.toggle("stale", !probeLive && frameAge !== null);
    const rate = t && fmt.isNum(t.frame_rate_hz)
      ? `camera ${t.frame_rate_hz.toFixed(0)} fps · shown up to ${this.images.frameHz}/s` : "";
    setText(byId("probe-caption"), probeLive ? rate : "");

    // Mosaic: live only while this scan is acquiring and everything is current.
    const mosaicTag = byId("mosaic-live");
    const scan = store.instrument && store.instrument.scan;
    const current = store.current;
    const acquiring = (current === "scanning" || current === "paused") && scan && scan.scan_id === this.mosaic.scanId;
    let live = "none";
    let label = "NO MOSAIC";
    if (this.mosaic.hasContent || acquiring) {
      if (acquiring && current === "paused") {
        live = "paused"; label = "PAUSED";
      } else if (acquiring && fresh && imagesUp) {
        live = "live"; label = "LIVE";
      } else if (acquiring) {
        const age = store.telemetryAgeS(now);
        live = "stale"; label = `NOT LIVE · ${age === null ? "?" : age.toFixed(1)} s old`;
      } else {
        live = "record"; label = "RECORDED";
      }
    }
    mosaicTag.dataset.live = live;
    setText(mosaicTag, label);
    byId("mosaic-pane").classList.toggle("stale", live === "stale");
    this.mosaic.setStale(!fresh);
    const scanStatus = scan && scan.scan_id === this.mosaic.scanId ? ` · ${scan.status}` : "";
    setText(byId("mosaic-caption"), this.mosaic.scanId !== null && this.mosaic.scanId !== undefined
      ? `scan ${this.mosaic.scanId}${scanStatus}` : "");

    // Registration quality chip.
    const chip = byId("reg-chip");
    const quality = t ? t.registration_quality : null;
    let level = "none";
    if (!fresh) level = fmt.isNum(quality) ? "stale" : "none";
    else if (fmt.isNum(quality)) level = t.registration_accepted === false ? "poor" : quality >= 0.6 ? "good" : quality >= 0.35 ? "fair" : "poor";
    chip.dataset.level = level;
    setText(byId("reg-value"), fmt.isNum(quality) ? `${quality.toFixed(2)}${t.registration_accepted === false ? " rejected" : ""}${fresh ? "" : " (old)"}` : "—");

    // Position estimate chip: what it rests on and its 1-sigma.
    const posChip = byId("pos-chip");
    const source = t ? t.position_source : null;
    const sigma = t ? t.position_sigma_um : null;
    posChip.dataset.level = !source ? "none" : !fresh ? "stale" : POSITION_LEVEL[source];
    posChip.dataset.source = source || "none";
    setText(byId("pos-value"), source
      ? `${POSITION_SOURCE[source]}${fmt.isNum(sigma) ? ` ±${sigma < 10 ? sigma.toFixed(1) : sigma.toFixed(0)} µm` : ""}${fresh ? "" : " (old)"}`
      : "—");
  }
}

/** The position chip's words and colour per estimate source (engine.position_filter.EstimateSource). */
const POSITION_SOURCE = { vision: "camera", fused: "camera + scanner", kinematics: "scanner only" };
const POSITION_LEVEL = { vision: "good", fused: "fair", kinematics: "poor" };

/** mosaic = R(-phi) drive / L: the inverse of the calibration's image-to-drive similarity (engine.servo.ImageToDrive).
    The state document carries phi but not the scale L (drive um per mosaic um), which is taken as 1.
    @param {[number, number] | null} estimatedUm the tip estimate, drive frame
    @param {Partial<StateDocument> | null} instrument
    @returns {[number, number] | null} */
function mosaicFrame(estimatedUm, instrument) {
  if (!Array.isArray(estimatedUm) || !fmt.isNum(estimatedUm[0])) return null;
  const calibration = instrument && instrument.calibration;
  const phiDeg = calibration && fmt.isNum(calibration.phi_deg) && calibration.phi ? calibration.phi_deg : 0;
  const phi = (phiDeg * Math.PI) / 180;
  const c = Math.cos(phi);
  const s = Math.sin(phi);
  const [x, y] = estimatedUm;
  return [c * x - s * y, s * x + c * y];
}

const app = new ConsoleApp();
window.endoscanConsole = app;
app.start();
