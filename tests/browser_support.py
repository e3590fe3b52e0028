"""Helpers for the browser tests of the surgeon console: a real Chromium (Debian's /usr/bin/chromium driven by
Playwright) at tablet size with touch, readings of what the page shows, and the screenshots every test leaves in
artifacts/browser/ (ignored by git) for a person to look at. The server side is tests/server_harness.py.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Browser, BrowserContext, Page, Playwright, expect, sync_playwright
from playwright.sync_api import TimeoutError as PlaywrightTimeout

REPO_ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS_DIR = REPO_ROOT / "artifacts" / "browser"
CHROMIUM = Path("/usr/bin/chromium")
TABLET_LANDSCAPE = {"width": 1180, "height": 820}
TABLET_PORTRAIT = {"width": 820, "height": 1180}
DESKTOP = {"width": 1920, "height": 1080}
MIN_TOUCH_PX = 44
# How long a browser test waits for something the console must show: generous, because these machines are shared and
# a loaded 2-core host can hold a page's rendering back for seconds; a wait that ends early costs nothing.
UI_WAIT_MS = 15_000
expect.set_options(timeout=UI_WAIT_MS)
ENGINE_WAIT_MS = 60_000
"""How long a browser test waits for the simulated instrument to do something (lift the probe, a darkfield): the
deadlines' grace and the camera's ladder let a busy machine take seconds where a quiet one takes a fraction."""


def launch_chromium(playwright: Playwright) -> Browser:
    """Headless Debian Chromium (Playwright's own browser download is not used)."""
    if not CHROMIUM.is_file():
        raise FileNotFoundError(f"the browser tests need Chromium at {CHROMIUM} (apt-get install -y chromium)")
    return playwright.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox", "--disable-gpu"])


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    """One headless Chromium for a test module (imported by the browser test modules as their fixture)."""
    with sync_playwright() as playwright:
        chromium = launch_chromium(playwright)
        yield chromium
        chromium.close()


def tablet(
    browser: Browser, viewport: dict[str, int] = TABLET_LANDSCAPE, *, touch: bool = True, mobile: bool = False
) -> BrowserContext:
    """A browser context the size of a tablet, with a touch screen (taps and touch events)."""
    context = browser.new_context(viewport=viewport, has_touch=touch, is_mobile=mobile, device_scale_factor=1)
    context.set_default_timeout(UI_WAIT_MS)
    return context


def screenshot(page: Page, name: str) -> Path:
    """Save the page as artifacts/browser/<name>.png and say where (pytest -s shows it)."""
    ARTIFACTS_DIR.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS_DIR / f"{name}.png"
    page.screenshot(path=str(path))
    print(f"screenshot: {path}")
    return path


def watch_console(page: Page) -> list[str]:
    """Collect the page's script errors, so a test can assert the console ran without any."""
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.on("console", lambda message: errors.append(message.text) if message.type == "error" else None)
    return errors


def open_console(context: BrowserContext, base_url: str, path: str = "/") -> Page:
    """Open the console and wait until its three streams are live."""
    page = context.new_page()
    page.goto(base_url + path)
    page.wait_for_selector('#link-box[data-link="live"]', timeout=15_000)
    return page


def wait_state(page: Page, state: str, timeout_s: float = 20.0) -> None:
    """Wait until the console's top bar shows the instrument in `state` (and live, not greyed); on timeout the
    AssertionError says what the page showed instead (state, and the transport bar's explanation)."""
    try:
        page.wait_for_selector(f'#state-box[data-state="{state}"]:not(.stale)', timeout=timeout_s * 1000)
    except PlaywrightTimeout:
        shown = page.get_attribute("#state-box", "data-state")
        detail = page.text_content("#transport")
        raise AssertionError(
            f"the console did not show {state} within {timeout_s:g} s: it shows {shown} ({detail.strip()})"
        ) from None


def shown_state(page: Page) -> str:
    return page.get_attribute("#state-box", "data-state") or ""


def bright_pixel_count(page: Page, selector: str, threshold: int = 40) -> int:
    """Pixels of a canvas brighter than threshold (0-255): how much of the mosaic has been drawn."""
    return page.evaluate(
        """([selector, threshold]) => {
        const canvas = document.querySelector(selector);
        const data = canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height).data;
        let count = 0;
        for (let i = 0; i < data.length; i += 4) {
            if ((data[i] + data[i + 1] + data[i + 2]) / 3 > threshold) count += 1;
        }
        return count;
    }""",
        [selector, threshold],
    )


def hold(page: Page, selector: str, seconds: float) -> None:
    """Press and hold an element (the hold-to-arm button) for `seconds`, then let go."""
    box = page.locator(selector).bounding_box()
    if box is None:
        raise AssertionError(f"{selector} is not visible, cannot hold it")
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()
    page.wait_for_timeout(seconds * 1000)
    page.mouse.up()


def pinch(page: Page, selector: str, spread_px: float, steps: int = 8) -> None:
    """Two fingers on the element's centre moving apart by spread_px (negative: together), as real touch input
    through Chromium's DevTools protocol (Playwright's touchscreen has one finger only)."""
    box = page.locator(selector).bounding_box()
    if box is None:
        raise AssertionError(f"{selector} is not visible, cannot pinch it")
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    cdp = page.context.new_cdp_session(page)

    def points(half: float) -> list[dict]:
        return [{"x": cx - half, "y": cy, "id": 1}, {"x": cx + half, "y": cy, "id": 2}]

    start = 40.0
    cdp.send("Input.dispatchTouchEvent", {"type": "touchStart", "touchPoints": points(start)})
    for step in range(1, steps + 1):
        touch_points = points(start + spread_px / 2 * step / steps)
        cdp.send("Input.dispatchTouchEvent", {"type": "touchMove", "touchPoints": touch_points})
    cdp.send("Input.dispatchTouchEvent", {"type": "touchEnd", "touchPoints": []})
    cdp.detach()


def small_touch_targets(page: Page) -> list[str]:
    """Visible, enabled buttons, links and inputs smaller than MIN_TOUCH_PX in either direction."""
    return page.evaluate(
        """(min) => {
        const small = [];
        for (const node of document.querySelectorAll("button, a.btn, input, [role=switch]")) {
            const rect = node.getBoundingClientRect();
            const style = getComputedStyle(node);
            if (!rect.width || !rect.height || style.visibility === "hidden" || node.disabled) continue;
            if (node.closest(".stepper") && node.tagName === "INPUT") continue;  // the typed value sits between +/-
            if (rect.width < min - 0.5 || rect.height < min - 0.5) {
                const name = node.id || node.textContent.trim().slice(0, 20);
                small.push(`${name} ${rect.width.toFixed(0)}x${rect.height.toFixed(0)}`);
            }
        }
        return small;
    }""",
        MIN_TOUCH_PX,
    )


def estop_uncovered(page: Page) -> bool:
    """The e-stop is on screen and the topmost element at its centre (nothing covers it)."""
    return page.evaluate("""() => {
        const estop = document.getElementById("estop");
        const r = estop.getBoundingClientRect();
        if (r.width < 44 || r.height < 44 || r.right > innerWidth || r.bottom > innerHeight) return false;
        const hit = document.elementFromPoint(r.left + r.width / 2, r.top + r.height / 2);
        return hit !== null && estop.contains(hit);
    }""")
