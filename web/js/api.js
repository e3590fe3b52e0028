// @ts-check
/* REST client for the endoscan server. Every refusal comes back as an ApiError carrying the server's own reason, so
   the console can show the surgeon exactly why a command was not carried out. */

const TOKEN_KEY = "endoscan.token";

/**
 * The access token: #token= in the address wins (and is remembered for this tab), else the remembered one. The
 * fragment never leaves the browser (no request carries it), and it is taken out of the address bar at once so the
 * history keeps the console's address without it. The token then travels only in the Authorization header.
 */
export function accessToken() {
  const fragment = new URLSearchParams(window.location.hash.replace(/^#/, ""));
  const fromUrl = fragment.get("token");
  if (fromUrl) {
    sessionStorage.setItem(TOKEN_KEY, fromUrl);
    fragment.delete("token");
    const rest = fragment.toString();
    window.history.replaceState(null, "", window.location.pathname + window.location.search + (rest ? `#${rest}` : ""));
    return fromUrl;
  }
  return sessionStorage.getItem(TOKEN_KEY);
}

export class ApiError extends Error {
  /**
   * status: HTTP status (0 when the server could not be reached); code: the server's error code ("no_lease",
   * "invalid_plan", ...); reason: the human sentence to show; field: the offending plan field, when named.
   */
  constructor(status, code, reason, field = null) {
    super(reason);
    this.status = status;
    this.code = code;
    this.reason = reason;
    this.field = field;
  }
}

/** Turn a server error body into (code, reason, field), whichever of the contract's shapes it has. */
export function parseErrorBody(status, body) {
  const detail = body && typeof body === "object" ? body.detail : null;
  if (detail && typeof detail === "object" && !Array.isArray(detail)) {
    return new ApiError(status, detail.error || `http_${status}`, detail.reason || detail.message || `HTTP ${status}`,
      detail.field || null);
  }
  if (Array.isArray(detail) && detail.length) {
    // FastAPI's own validation body: a list of {loc, msg, type}.
    const first = detail[0];
    const loc = Array.isArray(first.loc) ? first.loc.filter((part) => part !== "body").join(".") : "";
    return new ApiError(status, "validation", loc ? `${loc}: ${first.msg}` : String(first.msg), loc || null);
  }
  if (typeof detail === "string") return new ApiError(status, `http_${status}`, detail);
  return new ApiError(status, `http_${status}`, `the server answered HTTP ${status}`);
}

export class Api {
  constructor(base = "") {
    this.base = base;
    this.token = accessToken();
  }

  headers(json) {
    /** @type {Record<string, string>} */
    const headers = {};
    if (json) headers["Content-Type"] = "application/json";
    if (this.token) headers.Authorization = `Bearer ${this.token}`;
    return headers;
  }

  async request(method, path, body) {
    let response;
    try {
      response = await fetch(this.base + path, {
        method,
        headers: this.headers(body !== undefined),
        body: body === undefined ? undefined : JSON.stringify(body),
        cache: "no-store",
      });
    } catch (error) {
      throw new ApiError(0, "unreachable", "the instrument server cannot be reached");
    }
    const text = await response.text();
    let data = null;
    if (text) {
      try {
        data = JSON.parse(text);
      } catch {
        data = text;
      }
    }
    if (!response.ok) throw parseErrorBody(response.status, data);
    return data;
  }

  get(path) {
    return this.request("GET", path);
  }

  post(path, body = {}) {
    return this.request("POST", path, body);
  }

  /**
   * A short-lived ticket for one URL the browser opens without our headers (a stream, a download): the token itself
   * never goes into a URL. Without a token (the loopback console) there is nothing to exchange: null.
   * @param {string} path
   * @returns {Promise<string | null>}
   */
  async ticket(path) {
    if (!this.token) return null;
    /** @type {import("./api_types").TicketDocument} */
    const issued = await this.post("/api/tickets", { path });
    return issued.ticket;
  }

  /** ws:// or wss:// URL of a socket path on this server, with a fresh ticket for it. */
  async socketUrl(path) {
    const origin = this.base || window.location.origin;
    const url = new URL(origin.replace(/^http/, "ws") + path);
    const ticket = await this.ticket(path);
    if (ticket) url.searchParams.set("ticket", ticket);
    return url.toString();
  }

  /** Save a result file (the browser's download, named by the server) through a ticket made for it now. */
  async download(path) {
    const ticket = await this.ticket(path);
    const link = document.createElement("a");
    link.href = this.base + path + (ticket ? `?ticket=${encodeURIComponent(ticket)}` : "");
    link.download = "";
    document.body.append(link);
    link.click();
    link.remove();
  }

  /** A file of the server as a Blob (fetched with the Authorization header, like every REST request). */
  async blob(path) {
    let response;
    try {
      response = await fetch(this.base + path, { headers: this.headers(false), cache: "no-store" });
    } catch (error) {
      throw new ApiError(0, "unreachable", "the instrument server cannot be reached");
    }
    if (!response.ok) throw parseErrorBody(response.status, await response.json().catch(() => null));
    return response.blob();
  }
}
