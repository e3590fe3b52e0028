// @ts-check
/* A WebSocket that reconnects by itself (with backoff) and reports whether it is connected, so the console can say
   "reconnecting" and stop presenting old readings as live. */

const MIN_DELAY_MS = 250;
const MAX_DELAY_MS = 2000;
/** The server's close code for a connection without a valid token: retrying with the same token cannot help. */
const UNAUTHENTICATED_CLOSE_CODE = 4401;

export class LiveSocket {
  /**
   * url: a function returning the URL (re-evaluated at each attempt). onMessage(data) gets strings or
   * ArrayBuffers; onOpen(socket) runs after every (re)connection (subscriptions are re-sent there);
   * onStatus(connected, attempts) on every change; onRefused(reason) when the server refuses the token (no retry).
   * @param {string} name
   * @param {() => string} url
   * @param {{onMessage?: (data: string | ArrayBuffer) => void, onOpen?: (socket: LiveSocket) => void,
   *   onStatus?: (connected: boolean, attempts: number) => void, onRefused?: (reason: string) => void,
   *   binary?: boolean}} [options]
   */
  constructor(name, url, { onMessage, onOpen = () => {}, onStatus = () => {}, onRefused = () => {}, binary = false } = {}) {
    this.name = name;
    this.url = url;
    this.onMessage = onMessage;
    this.onOpen = onOpen;
    this.onStatus = onStatus;
    this.onRefused = onRefused;
    this.binary = binary;
    this.socket = null;
    this.connected = false;
    this.attempts = 0;
    this.lastMessageMs = 0;
    this.timer = null;
    this.closed = false;
  }

  start() {
    this.closed = false;
    this.connect();
  }

  stop() {
    this.closed = true;
    clearTimeout(this.timer);
    if (this.socket) this.socket.close();
  }

  /** @param {import("./api_types").SubscribeMessage | import("./api_types").PingMessage} message */
  send(message) {
    if (this.socket && this.socket.readyState === WebSocket.OPEN) this.socket.send(JSON.stringify(message));
  }

  connect() {
    clearTimeout(this.timer);
    let socket;
    try {
      socket = new WebSocket(this.url());
    } catch (error) {
      this.scheduleRetry();
      return;
    }
    if (this.binary) socket.binaryType = "arraybuffer";
    this.socket = socket;
    socket.addEventListener("open", () => {
      if (socket !== this.socket) return;
      this.attempts = 0;
      this.setConnected(true);
      this.onOpen(this);
    });
    socket.addEventListener("message", (event) => {
      if (socket !== this.socket) return;
      this.lastMessageMs = performance.now();
      this.onMessage(event.data);
    });
    socket.addEventListener("close", (event) => {
      if (socket !== this.socket) return;
      this.setConnected(false);
      if (event.code === UNAUTHENTICATED_CLOSE_CODE) {
        this.closed = true;
        this.onRefused(event.reason || "a valid token is required");
      } else if (!this.closed) {
        this.scheduleRetry();
      }
    });
    socket.addEventListener("error", () => {
      // "close" follows every "error"; the retry is scheduled there.
    });
  }

  /** Drop the connection and connect again at once (the console uses it when a stream has gone silent). */
  reconnect() {
    if (this.socket) {
      const old = this.socket;
      this.socket = null;
      old.close();
    }
    this.setConnected(false);
    this.connect();
  }

  scheduleRetry() {
    this.attempts += 1;
    this.onStatus(false, this.attempts);
    const delay = Math.min(MAX_DELAY_MS, MIN_DELAY_MS * 2 ** Math.min(this.attempts - 1, 4));
    this.timer = setTimeout(() => this.connect(), delay);
  }

  setConnected(connected) {
    const changed = connected !== this.connected;
    this.connected = connected;
    if (changed) this.onStatus(connected, this.attempts);
  }
}
