// @ts-check
/* Decoding of the /ws/images binary messages: a 4-byte big-endian header length N, N bytes of UTF-8 JSON header, then
   the image bytes (JPEG). */

const decoder = new TextDecoder("utf-8");

/** @typedef {import("./api_types").FrameHeader | import("./api_types").TileHeader
    | import("./api_types").MosaicResetHeader} ImageHeader */

/** Returns {header, image} where image is a Uint8Array view of the image bytes (possibly empty).
    @param {ArrayBuffer} buffer
    @returns {{header: ImageHeader, image: Uint8Array}} */
export function decodeImageMessage(buffer) {
  if (!(buffer instanceof ArrayBuffer) || buffer.byteLength < 4) {
    throw new Error(`image message too short (${buffer && buffer.byteLength} bytes)`);
  }
  const view = new DataView(buffer);
  const headerLength = view.getUint32(0, false);
  if (4 + headerLength > buffer.byteLength) {
    throw new Error(`image message header of ${headerLength} bytes does not fit in ${buffer.byteLength} bytes`);
  }
  const header = JSON.parse(decoder.decode(new Uint8Array(buffer, 4, headerLength)));
  const image = new Uint8Array(buffer, 4 + headerLength);
  return { header, image };
}

/** Decode JPEG bytes off the main thread into something drawImage() accepts. */
export function decodeJpeg(bytes) {
  return createImageBitmap(new Blob([bytes], { type: "image/jpeg" }));
}
