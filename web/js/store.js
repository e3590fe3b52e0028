// @ts-check
/* What the console knows about the instrument, with when it learnt it. Panels read from here and subscribe to the
   topics they draw; nothing is shown as live unless it arrived within STALE_AFTER_MS. */

export const STALE_AFTER_MS = 1000;

/** @typedef {import("./api_types").StateDocument} StateDocument */
/** @typedef {import("./api_types").MachineState} MachineState */
/** @typedef {import("./api_types").StoredEvent | import("./api_types").StreamedEvent} AnyEvent An event from
    GET /api/events or from /ws/state. */

export class Store {
  constructor({ observerPage }) {
    this.observerPage = observerPage;
    this.listeners = new Map();
    /** @type {import("./api_types").SessionDocument | null} */
    this.session = null;
    /** @type {import("./api_types").Lease | null} */
    this.lease = null;
    /** @type {Partial<StateDocument> | null} what is known of the state document */
    this.instrument = null;
    /** @type {import("./api_types").TelemetryMessage | null} */
    this.telemetry = null;
    this.telemetryMs = 0;
    this.links = { state: false, telemetry: false, images: false };
    /** @type {AnyEvent[]} */
    this.events = [];
    this.lastEventSeq = -1;
  }

  on(topic, listener) {
    if (!this.listeners.has(topic)) this.listeners.set(topic, new Set());
    this.listeners.get(topic).add(listener);
    return () => this.listeners.get(topic).delete(listener);
  }

  emit(topic, value) {
    for (const listener of this.listeners.get(topic) || []) {
      try {
        listener(value);
      } catch (error) {
        console.error(`listener of ${topic} failed`, error);
      }
    }
  }

  /** @param {import("./api_types").SessionDocument} session */
  setSession(session) {
    this.session = session;
    if (session && session.lease) this.lease = session.lease;
    this.emit("session", session);
    this.emit("lease", this.lease);
  }

  /** @param {import("./api_types").Lease} lease */
  setLease(lease) {
    this.lease = lease;
    this.emit("lease", lease);
  }

  /** Accepts either a whole GET /api/state body or only its "state" part (current, desired, ...).
      @param {StateDocument | MachineState} payload */
  setInstrument(payload) {
    if (!payload || typeof payload !== "object") return;
    if ("current" in payload) {
      this.instrument = { ...(this.instrument || {}), state: payload };
    } else {
      this.instrument = { ...(this.instrument || {}), ...payload };
    }
    this.emit("instrument", this.instrument);
  }

  /** @param {import("./api_types").TelemetryMessage} message */
  setTelemetry(message) {
    this.telemetry = message;
    this.telemetryMs = performance.now();
    this.emit("telemetry", message);
  }

  setLink(name, connected) {
    this.links = { ...this.links, [name]: connected };
    this.emit("links", this.links);
  }

  /** @param {AnyEvent[]} events */
  addEvents(events) {
    let added = false;
    for (const event of events) {
      if (typeof event.seq === "number") {
        if (event.seq <= this.lastEventSeq) continue;
        this.lastEventSeq = event.seq;
      }
      this.events.push(event);
      added = true;
    }
    if (this.events.length > 500) this.events.splice(0, this.events.length - 500);
    if (added) this.emit("events", this.events);
  }

  // ---- derived readings

  get current() {
    return this.instrument && this.instrument.state ? this.instrument.state.current : null;
  }

  get desired() {
    return this.instrument && this.instrument.state ? this.instrument.state.desired : null;
  }

  validCommands() {
    const state = this.instrument && this.instrument.state;
    return new Set(state && Array.isArray(state.valid_commands) ? state.valid_commands : []);
  }

  /** The page may command the instrument at all (not the observer page, not a read-only role). */
  get mayControl() {
    return !this.observerPage && Boolean(this.session && this.session.can_control);
  }

  get mayFire() {
    return this.mayControl && Boolean(this.session && this.session.can_fire);
  }

  get userName() {
    return this.session && this.session.user ? this.session.user.name : null;
  }

  get holdsLease() {
    return Boolean(this.lease && this.lease.holder && this.lease.holder === this.userName);
  }

  /** Whether live readings may be presented as live: connected and heard from within the last second. */
  telemetryFresh(nowMs = performance.now()) {
    return this.links.telemetry && this.telemetry !== null && nowMs - this.telemetryMs < STALE_AFTER_MS;
  }

  telemetryAgeS(nowMs = performance.now()) {
    return this.telemetryMs ? (nowMs - this.telemetryMs) / 1000 : null;
  }

  /** The state display is trustworthy when its socket is up (it pushes every change) and telemetry agrees it is
      alive. */
  stateFresh(nowMs = performance.now()) {
    return this.links.state && this.instrument !== null && this.telemetryFresh(nowMs);
  }

  /** @returns {import("./api_types").LaserStatus | null} */
  get laser() {
    if (this.telemetry && this.telemetry.laser) return this.telemetry.laser;
    return this.instrument ? this.instrument.laser : null;
  }
}
