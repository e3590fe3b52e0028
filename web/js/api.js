// @ts-check
/* REST client for the endoscan server. Every refusal comes back as an ApiError carrying the server's own reason, so
   the console can show the surgeon exactly why a command was not carried out. */

const TOKEN_KEY = "endoscan.token";

/** The access token: ?token= in the address wins (and is remembered for this tab), else the remembered one. */
export function accessToken() {
  const fromUrl = new URLSearchParams(window.location.search).get("token");
  if (fromUrl) {
    sessionStorage.setItem(TOKEN_KEY, fromUrl);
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

  /** URL for a browser download or <img>: the token travels as a query parameter. */
  url(path) {
    if (!this.token) return this.base + path;
    const joiner = path.includes("?") ? "&" : "?";
    return `${this.base}${path}${joiner}token=${encodeURIComponent(this.token)}`;
  }

  /** ws:// or wss:// URL of a socket path on this server, with the token. */
  socketUrl(path) {
    const origin = this.base || window.location.origin;
    const wsOrigin = origin.replace(/^http/, "ws");
    const url = new URL(wsOrigin + path);
    if (this.token) url.searchParams.set("token", this.token);
    return url.toString();
  }
}
