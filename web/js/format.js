// @ts-check
/* Number and time formatting with units, so every readout names what it measures. */

const DASH = "—";

export function isNum(value) {
  return typeof value === "number" && Number.isFinite(value);
}

export function fixed(value, digits = 0) {
  return isNum(value) ? value.toFixed(digits) : DASH;
}

/** Lengths: um below 1 mm, mm above (the scan sizes span 100 um to several mm). */
export function length(um) {
  if (!isNum(um)) return DASH;
  return Math.abs(um) >= 1000 ? `${(um / 1000).toFixed(2)} mm` : `${um.toFixed(0)} µm`;
}

export function micrometres(um, digits = 0) {
  return isNum(um) ? `${um.toFixed(digits)} µm` : DASH;
}

export function seconds(s) {
  if (!isNum(s)) return DASH;
  if (s < 10) return `${s.toFixed(1)} s`;
  if (s < 120) return `${s.toFixed(0)} s`;
  return `${Math.floor(s / 60)} min ${Math.round(s % 60)} s`;
}

export function percent(fraction, digits = 0) {
  return isNum(fraction) ? `${(fraction * 100).toFixed(digits)} %` : DASH;
}

export function point(xy, digits = 0) {
  if (!Array.isArray(xy) || !isNum(xy[0]) || !isNum(xy[1])) return DASH;
  return `${xy[0].toFixed(digits)}, ${xy[1].toFixed(digits)} µm`;
}

export function microseconds(us) {
  if (!isNum(us)) return DASH;
  return us >= 1000 ? `${(us / 1000).toFixed(2)} ms` : `${us.toFixed(0)} µs`;
}

/** Human state names: the engine's enum values with spaces. */
export function stateName(state) {
  if (state === "estop") return "e-stop";
  return state ? String(state).replaceAll("_", " ") : DASH;
}

export function clockTime(wallTime) {
  if (!wallTime) return "";
  const date = typeof wallTime === "number" ? new Date(wallTime * 1000) : new Date(wallTime);
  if (Number.isNaN(date.getTime())) return String(wallTime);
  return date.toLocaleTimeString([], { hour: "2-digit", minute: "2-digit", second: "2-digit", hour12: false });
}

export function dateTime(wallTime) {
  if (!wallTime) return DASH;
  const date = typeof wallTime === "number" ? new Date(wallTime * 1000) : new Date(wallTime);
  if (Number.isNaN(date.getTime())) return String(wallTime);
  return date.toLocaleString([], { month: "short", day: "numeric", hour: "2-digit", minute: "2-digit",
    second: "2-digit", hour12: false });
}

/** How much of a scan the camera tracked (the rest rested on the scanner's motion alone), from the scan summary's
    fractions of its frames and of its time. */
export function trackedByCamera(framesFraction, timeFraction) {
  if (!isNum(framesFraction)) return DASH;
  const time = isNum(timeFraction) ? `, ${(100 * timeFraction).toFixed(0)} % of the time` : "";
  return `${(100 * framesFraction).toFixed(0)} % of frames${time}`;
}

export const dash = DASH;
