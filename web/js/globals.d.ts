// What the console adds to the page's globals.

interface Window {
  /** The running console (tests and the browser's developer tools reach it here). */
  endoscanConsole: object;
}
