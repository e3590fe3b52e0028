// @ts-check
/* /ws/images: live probe frames and mosaic tiles as binary messages, decoded off the main thread and handed to the
   two views. The console asks for the frame rate it can show; the server drops (and says so) when it falls behind.

   Decoding keeps up the same way: at most one decode in flight per tile (and one for the live frame); what arrives
   meanwhile waits, and a newer version replaces a waiting one, which is then never decoded. A slow tablet thus
   shows the newest picture a little less often instead of an ever older one. For the same reason the live frame rate
   it asks for adapts: down when frames reach the screen late after the server sent them (a queue is building up in
   front of this page), back up when they are prompt again. */

import { decodeImageMessage, decodeJpeg } from "./image_messages.js";
import { LiveSocket } from "./live_socket.js";

const FRAME_HZ = 30;
const MIN_FRAME_HZ = 5;
/** Live frames shown later than this after the server took them mean a queue in the network or in front of this
    page: it asks for fewer. Measured from the server, not the camera: fewer frames would not make an instrument
    that delivers its frames late any quicker, only the picture poorer. */
const FRAME_LAG_HIGH_MS = 120;
const FRAME_LAG_LOW_MS = 50;

/** @typedef {import("./api_types").DroppedMessage | import("./api_types").SubscribedMessage
    | import("./api_types").ErrorMessage} ImageChannelText What /ws/images sends as text (images are binary). */

export class ImageStream {
  /**
   * @param {{api: import("./api.js").Api, store: import("./store.js").Store, mosaic: import("./mosaic_view.js").MosaicView,
   *   probe: import("./probe_view.js").ProbeView, onMosaicReset?: (scanId: number | null) => void}} options
   */
  constructor({ api, store, mosaic, probe, onMosaicReset = () => {} }) {
    this.store = store;
    this.mosaic = mosaic;
    this.probe = probe;
    this.onMosaicReset = onMosaicReset;
    this.lastFrameMs = 0;
    this.droppedCount = 0;
    this.skippedDecodes = 0;
    this.tileSlots = new Map();
    this.frameSlot = { decoding: false, pending: null };
    this.frameHz = FRAME_HZ;
    this.framesWanted = true;
    this.frameDelaysMs = [];
    this.socket = new LiveSocket("images", () => api.socketUrl("/ws/images"), {
      binary: true,
      onMessage: (data) => this.handle(data),
      onOpen: (socket) => socket.send({ type: "subscribe", frame_hz: this.frameHz, tiles: true }),
      onStatus: (connected) => store.setLink("images", connected),
    });
  }

  start() {
    this.socket.start();
  }

  /** Live frames only while the probe view is on screen: decoding them costs the tablet's battery and CPU. */
  setFramesWanted(wanted) {
    if (wanted === this.framesWanted) return;
    this.framesWanted = wanted;
    this.requestFrameHz(wanted ? FRAME_HZ : 0);
  }

  requestFrameHz(frameHz) {
    if (frameHz === this.frameHz) return;
    this.frameHz = frameHz;
    this.frameDelaysMs = [];
    this.socket.send({ type: "subscribe", frame_hz: frameHz });
  }

  /** A live frame reached the screen delayMs after the server took it (null when the clocks are not tied yet). */
  noteFrameDelay(delayMs) {
    if (delayMs !== null) this.frameDelaysMs.push(delayMs);
  }

  /** About once a second: ask for fewer live frames while they arrive late, more again once they are prompt. */
  adaptFrameRate() {
    const delays = this.frameDelaysMs;
    if (!this.framesWanted || delays.length < 3) return;
    this.frameDelaysMs = [];
    const median = [...delays].sort((a, b) => a - b)[Math.floor(delays.length / 2)];
    if (median > FRAME_LAG_HIGH_MS && this.frameHz > MIN_FRAME_HZ) {
      this.requestFrameHz(Math.max(MIN_FRAME_HZ, Math.round(this.frameHz * 0.6)));
    } else if (median < FRAME_LAG_LOW_MS && this.frameHz < FRAME_HZ) {
      this.requestFrameHz(Math.min(FRAME_HZ, this.frameHz + 5));
    }
  }

  /** @param {string | ArrayBuffer} data */
  handle(data) {
    if (typeof data === "string") {
      /** @type {ImageChannelText} */
      let message;
      try {
        message = JSON.parse(data);
      } catch {
        return;
      }
      if (message.type === "dropped") this.droppedCount += Number(message.count) || 0;
      else if (message.type === "error") console.warn("image stream:", message.reason);
      return;
    }
    let decoded;
    try {
      decoded = decodeImageMessage(data);
    } catch (error) {
      console.warn("image stream: undecodable message", error);
      return;
    }
    const { header, image } = decoded;
    const receivedMs = performance.now();
    if (header.kind === "mosaic_reset") {
      this.reset(header.scan_id);
    } else if (header.kind === "tile") {
      if (this.mosaic.scanId !== header.scan_id) this.reset(header.scan_id);
      const key = `${header.tx},${header.ty}`;
      if (!this.tileSlots.has(key)) this.tileSlots.set(key, { decoding: false, pending: null });
      this.decodeNewest(this.tileSlots.get(key), { header, image, receivedMs }, (item, bitmap) => {
        if (this.mosaic.scanId === item.header.scan_id) this.mosaic.putTile(item.header, bitmap, item.receivedMs);
        else bitmap.close();
      });
    } else if (header.kind === "frame") {
      this.lastFrameMs = receivedMs;
      this.decodeNewest(this.frameSlot, { header, image, receivedMs }, (item, bitmap) => this.probe.show(item.header, bitmap));
    }
  }

  /** Decode item now, or after the decode in flight for the same slot (replacing any item already waiting). */
  decodeNewest(slot, item, show) {
    if (slot.decoding) {
      if (slot.pending) this.skippedDecodes += 1;
      slot.pending = item;
      return;
    }
    slot.decoding = true;
    decodeJpeg(item.image).then((bitmap) => show(item, bitmap))
      .catch((error) => console.warn(`${item.header.kind} could not be decoded`, error))
      .finally(() => {
        slot.decoding = false;
        const next = slot.pending;
        slot.pending = null;
        if (next) this.decodeNewest(slot, next, show);
      });
  }

  reset(scanId) {
    this.tileSlots.clear();
    this.mosaic.reset(scanId ?? null);
    this.onMosaicReset(scanId ?? null);
  }
}
