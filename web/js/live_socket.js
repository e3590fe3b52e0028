// @ts-check
/* A WebSocket that reconnects by itself (with backoff) and reports whether it is connected, so the console can say
   "reconnecting" and stop presenting old readings as live. */

const MIN_DELAY_MS = 250;
const MAX_DELAY_MS = 2000;
/** The server's close codes for a refused connection that retrying cannot help: no valid token (4401), a token in
 * the URL (4400). A lockout (4429) ends by itself: that one is retried. */
const FINAL_CLOSE_CODES = new Set([4400, 4401]);

export class LiveSocket {
  /**
   * url: a function returning the URL (re-evaluated at each attempt: a ticket is good for one connection's start). onMessage(data) gets strings or
   * ArrayBuffers; onOpen(socket) runs after every (re)connection (subscriptions are re-sent there);
   * onStatus(connected, attempts) on every change; onRefused(reason) when the server refuses the token (no retry).
   * @param {string} name
   * @param {() => Promise<string>} url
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
    this.attemptId = 0;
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

  async connect() {
    clearTimeout(this.timer);
    // Only the newest attempt may open a socket: a reconnect() while an older attempt waits for its ticket wins.
    this.attemptId += 1;
    const attempt = this.attemptId;
    let socket;
    try {
      const url = await this.url();
      if (this.closed || attempt !== this.attemptId) return;
      socket = new WebSocket(url);
    } catch (error) {
      // The ticket was refused (the token is not valid: no retry) or could not be had (the server is away).
      if (error && (error.status === 401 || error.status === 400)) {
        this.closed = true;
        this.setConnected(false);
        this.onRefused(error.reason || "a valid token is required");
      } else {
        this.scheduleRetry();
      }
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
      if (FINAL_CLOSE_CODES.has(event.code)) {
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
