"""The laser panel's gestures in a real Chromium against a real `endoscan serve`: FIRE is never triggered by a gesture
that began before it appeared or elsewhere, with touch and with mouse, at any scroll offset of the panel; nothing
moves under the finger that arms; an arming that ends by itself says why; a target is refused off the imaged
tissue; a reload shows the target and the arming the server still holds.

Pulses and fire requests are counted from the server's event log (GET /api/events), not from the page. Every wait
is for a condition (Playwright's expect, or the server's state), never a fixed sleep, so a busy machine only makes
the tests slower. The interlock may refuse an arming or end one by itself on a loaded machine (a late tip reading);
the tests then arm again, and say so.
"""

from __future__ import annotations

import re
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import Browser, BrowserContext, CDPSession, Page, expect
from test_browser_console import take_control, tap_mosaic

from browser_support import TABLET_PORTRAIT, browser, screenshot, tablet, wait_state, watch_console
from server_harness import (
    ENGINE_FAILURES,
    ServerHandle,
    bring_to_ready,
    command,
    running_server,
    scan_completed,
    server_calibration_dir,
    state,
    tolerant_config,
    wait_for,
)

__all__ = ["browser", "server_calibration_dir"]

SCROLL_OFFSETS_PX = range(0, 251, 50)
"""Offsets of the laser panel's scroll at which arming is tried: the original misfire was at about 190 px."""
FIRE_CODES = ("laser.fire_permitted", "laser.fire_refused", "laser.pulse")
"""Events of a fire request reaching the engine (accepted or not) and of a pulse."""
ARMING_ATTEMPTS = 6
ARM_TIMEOUT_S = 90.0
"""The arming's expiry on the test server (20 s shipped): a reload on the loaded machine takes 20-25 s before its
streams are live, and the reloaded page must find the laser still armed."""
WAIT_MS = 60_000
"""How long the page may take to show what the server did: 20-25 s to go live were measured on the shared 2-core
machine at a load of 15 (a wait that ends early costs nothing)."""


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, server_calibration_dir: Path) -> Iterator[ServerHandle]:
    base = tmp_path_factory.mktemp("laser-gestures")
    calibration = shutil.copytree(server_calibration_dir, base / "calibration")
    config = tolerant_config(base / "config")
    text, count = re.subn(r"^arm_timeout_s = .*$", f"arm_timeout_s = {ARM_TIMEOUT_S}", config.read_text(), flags=re.M)
    assert count == 1, "the shipped configuration has no arm_timeout_s line"
    config.write_text(text)
    with running_server(base, calibration_dir=calibration, config=config) as handle:
        yield handle


@pytest.fixture(scope="module")
def rest(server: ServerHandle) -> Iterator[httpx.Client]:
    with server.client() as client:
        yield client


@pytest.fixture
def context(browser: Browser) -> Iterator[BrowserContext]:
    """Portrait tablet with touch: the laser panel is below the images, its contents about 400 px taller than it."""
    context = tablet(browser, TABLET_PORTRAIT)
    context.set_default_timeout(WAIT_MS)
    yield context
    context.close()


@pytest.fixture
def page(context: BrowserContext, server: ServerHandle) -> Iterator[Page]:
    page = context.new_page()
    errors = watch_console(page)
    page.goto(server.url + "/")
    page.wait_for_selector('#link-box[data-link="live"]', timeout=WAIT_MS)
    yield page
    assert not [e for e in errors if "Failed to load resource" not in e and "WebSocket connection" not in e], errors


# ------------------------------------------------------------------------------------------- the server's record


def last_seq(rest: httpx.Client) -> int:
    events = rest.get("/api/events", params={"limit": 1000, "since_seq": 0}).json()
    seq = 0
    while events:
        seq = events[-1]["seq"]
        events = rest.get("/api/events", params={"limit": 1000, "since_seq": seq}).json()
    return seq


def events_since(rest: httpx.Client, seq: int, codes: tuple[str, ...]) -> list[dict]:
    return [e for e in rest.get("/api/events", params={"since_seq": seq}).json() if e["code"] in codes]


def wait_event(rest: httpx.Client, seq: int, codes: tuple[str, ...], what: str, timeout_s: float = 20.0) -> dict:
    """The first event of one of codes after seq (polling the server's log)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = events_since(rest, seq, codes)
        if found:
            return found[0]
        time.sleep(0.1)
    raise AssertionError(f"{what}: none of {codes} within {timeout_s:g} s")


# ------------------------------------------------------------------------------------------- the procedure


def aim_on_the_mosaic(page: Page, rest: httpx.Client, attempts: int = 4) -> list[float]:
    """A scan, a target tapped at its middle and the fibre moved over it, through the page; returns the target.

    The live engine on a loaded machine (its camera down to a few frames a second) can fault the aim: no frame
    registered in time after a move. That is recorded in ENGINE_FAILURES and done again from a fresh scan (after the
    reset's homing, the old mosaic no longer knows where the probe is)."""
    take_control(page)
    page.locator('#view-switch button[data-view="mosaic"]').tap()  # no live frames to draw: less load
    for _ in range(attempts):
        scan = scanned(page, rest)
        page.locator('#tabs button[data-tab="laser"]').tap()
        target = imaged_point(rest, scan["scan_id"], page.evaluate("window.endoscanConsole.mosaic.bounds"))
        tap_mosaic(page, *target)
        placed = page.locator("#laser-target-problem:not([hidden]), #laser-target:has-text('µm')")
        expect(placed.first).to_be_visible(timeout=WAIT_MS)
        assert page.locator("#laser-target-problem").is_hidden(), page.text_content("#laser-target-problem")
        seq = last_seq(rest)
        page.locator("#laser-move").tap()
        ended = wait_event(rest, seq, ("laser.aimed", "fault.entered"), "the move to the target", 40.0)
        if ended["code"] == "laser.aimed":
            wait_for(rest, lambda s: s["state"]["current"] != "moving_to_target", 10.0, "the end of the move")
            expect(page.locator("#laser-arm")).to_be_enabled(timeout=WAIT_MS)
            return target
        ENGINE_FAILURES.append(f"laser aim: {ended['message']}")
    raise AssertionError(f"no aim in {attempts} scans and moves: {ENGINE_FAILURES[-attempts:]}")


def scanned(page: Page, rest: httpx.Client) -> dict:
    """A completed scan (retried when the live engine faults it), its mosaic on the page."""
    scan = scan_completed(rest, {"pattern": "spiral", "diameter_um": 600.0, "speed_um_s": 1000.0})
    page.wait_for_function(
        f"window.endoscanConsole.mosaic.scanId === {scan['scan_id']} && window.endoscanConsole.mosaic.hasContent"
    )
    return scan


def imaged_point(rest: httpx.Client, scan_id: int, bounds: dict) -> list[float]:
    """A point of the scan's mosaic that the server accepts as a target (imaged tissue), nearest the middle of the
    mosaic's bounds: a scan on a loaded machine can leave holes, the middle among them."""
    cx, cy = (bounds["x0"] + bounds["x1"]) / 2, (bounds["y0"] + bounds["y1"]) / 2
    offsets = sorted(
        ((dx, dy) for dx in range(-200, 201, 50) for dy in range(-200, 201, 50)), key=lambda d: abs(d[0]) + abs(d[1])
    )
    for dx, dy in offsets:
        answer = rest.post("/api/laser/target", json={"x_um": cx + dx, "y_um": cy + dy, "scan_id": scan_id})
        if answer.status_code == 200:
            return [cx + dx, cy + dy]
    raise AssertionError(f"no imaged point within 200 um of the middle of scan {scan_id}'s mosaic")


def aimed_again_if_needed(page: Page, rest: httpx.Client) -> None:
    """Before an arming: aim again when the interlock would refuse it (the tip moved off, a fault)."""
    if state(rest)["state"]["current"] != "ready" or state(rest)["laser"]["arm_refusal"] is not None:
        disarm(rest)
        if state(rest)["laser"]["arm_refusal"] is not None:
            aim_on_the_mosaic(page, rest)


def scroll_panel(page: Page, offset_px: int) -> int:
    """Scroll the side panel to offset_px; returns where it is."""
    return page.evaluate(
        "(y) => { const p = document.querySelector('.tab-panels'); p.scrollTop = y; return p.scrollTop; }", offset_px
    )


def centre(page: Page, selector: str) -> tuple[float, float]:
    box = page.locator(selector).bounding_box()
    assert box is not None, f"{selector} is not on screen"
    return box["x"] + box["width"] / 2, box["y"] + box["height"] / 2


class Finger:
    """One finger (real touch input through Chromium's DevTools protocol) or the mouse's left button."""

    def __init__(self, page: Page, kind: str) -> None:
        self.page = page
        self.kind = kind
        self.cdp: CDPSession | None = page.context.new_cdp_session(page) if kind == "touch" else None

    def down(self, x: float, y: float) -> None:
        if self.cdp is not None:
            self.cdp.send("Input.dispatchTouchEvent", {"type": "touchStart", "touchPoints": [{"x": x, "y": y}]})
        else:
            self.page.mouse.move(x, y)
            self.page.mouse.down()

    def move(self, x: float, y: float) -> None:
        if self.cdp is not None:
            self.cdp.send("Input.dispatchTouchEvent", {"type": "touchMove", "touchPoints": [{"x": x, "y": y}]})
        else:
            self.page.mouse.move(x, y, steps=4)

    def up(self) -> None:
        if self.cdp is not None:
            self.cdp.send("Input.dispatchTouchEvent", {"type": "touchEnd", "touchPoints": []})
        else:
            self.page.mouse.up()

    def close(self) -> None:
        if self.cdp is not None:
            self.cdp.detach()


def armed_by_holding(page: Page, rest: httpx.Client, finger: Finger, while_down: Callable[[], None]) -> bool:
    """Hold "Hold to arm" with the finger until the page shows the laser armed, run while_down() with the finger
    still down, then lift it where it went down. False when the interlock refused this arming or ended it before the
    page showed it (a late tip reading on a busy machine)."""
    seq = last_seq(rest)
    x, y = centre(page, "#laser-arm")
    finger.down(x, y)
    try:
        outcome = wait_event(rest, seq, ("laser.armed", "laser.arm_refused"), "arming")
        if outcome["code"] != "laser.armed":
            print(f"arming refused: {outcome['message']}")
            return False
        page.wait_for_function(
            "() => !document.querySelector('#laser-armed-card').hidden "
            "|| document.querySelector('#state-box').dataset.state !== 'laser_armed'"
        )
        if page.locator("#laser-armed-card").is_hidden():
            print(f"arming ended before the page showed it: {events_since(rest, seq, ('laser.disarmed',))}")
            return False
        while_down()
        return True
    finally:
        finger.up()


def disarm(rest: httpx.Client) -> None:
    if state(rest)["state"]["current"] == "laser_armed":
        rest.post("/api/laser/disarm")
    bring_to_ready(rest)


# ------------------------------------------------------------------------------------------- the tests


def hold_to_arm_at(page: Page, rest: httpx.Client, finger: Finger, offset: int) -> dict | None:
    """With the panel scrolled to offset px: hold "Hold to arm" until armed and, with the finger still down, look
    at the arm box (where it is), the panel's scroll and the button under the finger; then lift. None when the
    interlock refused or ended this arming."""
    assert scroll_panel(page, offset) == offset, "the laser panel is too short to scroll this far"
    expect(page.locator("#laser-arm")).to_be_enabled(timeout=WAIT_MS)
    x, y = centre(page, "#laser-arm")
    seen: dict = {"box_before": page.locator("#laser-arm-box").bounding_box()}

    def look() -> None:
        seen["box"] = page.locator("#laser-arm-box").bounding_box()
        seen["scroll"] = page.evaluate("document.querySelector('.tab-panels').scrollTop")
        seen["under"] = page.evaluate(f"document.elementFromPoint({x}, {y}).closest('button')?.id ?? ''")

    return seen if armed_by_holding(page, rest, finger, look) else None


@pytest.mark.parametrize("kind", ["touch", "mouse"])
def test_holding_arm_then_lifting_never_fires_at_any_scroll_offset(page: Page, rest: httpx.Client, kind: str) -> None:
    aim_on_the_mosaic(page, rest)
    finger = Finger(page, kind)
    first_seq = last_seq(rest)
    tried = []
    try:
        for offset in SCROLL_OFFSETS_PX:
            for attempt in range(ARMING_ATTEMPTS):
                aimed_again_if_needed(page, rest)
                seen = hold_to_arm_at(page, rest, finger, offset)
                if seen is not None:
                    break
                print(f"offset {offset} px, {kind}: arming {attempt + 1} refused or ended; again")
            else:
                raise AssertionError(f"no arming at offset {offset} px in {ARMING_ATTEMPTS} attempts")
            # With the finger still down after arming: the box it is on did not move, the panel did not scroll,
            # and what is under the finger is the armed state's label, not FIRE.
            assert seen["box"] == seen["box_before"], (offset, seen)
            assert seen["scroll"] == offset, (offset, seen)
            assert seen["under"] != "laser-fire", (offset, seen)
            if offset == 200:
                screenshot(page, f"laser_gesture_lifted_{kind}_{offset}px")
            # Lifted: FIRE lights (its settle time over) and still nothing was fired.
            lit_or_ended = page.locator('#laser-fire[data-ready="true"], #laser-armed-card[hidden]')
            expect(lit_or_ended).to_have_count(1, timeout=WAIT_MS)
            assert events_since(rest, first_seq, FIRE_CODES) == [], f"offset {offset} px: a fire request"
            tried.append(offset)
            disarm(rest)
    finally:
        finger.close()
    assert tried == list(SCROLL_OFFSETS_PX)
    pulses = events_since(rest, first_seq, ("laser.pulse",))
    print(f"{kind}: armed and lifted at offsets {tried} px, pulses {len(pulses)}")
    assert pulses == []


def arm_through_the_page(page: Page, rest: httpx.Client, finger: Finger) -> None:
    """Armed by holding (and lifting) on the page, arming again after a refusal or an early end."""
    for _ in range(ARMING_ATTEMPTS):
        aimed_again_if_needed(page, rest)
        page.locator("#laser-arm-box").scroll_into_view_if_needed()
        if armed_by_holding(page, rest, finger, lambda: None):
            return
    raise AssertionError(f"no arming in {ARMING_ATTEMPTS} attempts")


def test_fire_counts_only_a_tap_of_its_own_after_the_settle_time(page: Page, rest: httpx.Client) -> None:
    aim_on_the_mosaic(page, rest)
    finger = Finger(page, "touch")
    seq = last_seq(rest)
    fire = page.locator("#laser-fire")
    try:
        for attempt in range(ARMING_ATTEMPTS):
            # A settle time no machine reaches during the test: every tap below is before it.
            page.evaluate("window.endoscanConsole.laser.fireButton.settleMs = 600000")
            arm_through_the_page(page, rest, finger)
            expect(fire).to_have_attribute("data-ready", "false", timeout=WAIT_MS)
            fire_x, fire_y = centre(page, "#laser-fire")
            finger.down(fire_x, fire_y)
            finger.up()
            expect(fire).to_have_attribute("data-verdict", "too_early", timeout=WAIT_MS)
            # A gesture begun on another element (the Disarm button's neighbour, the countdown) and released on
            # FIRE, with the settle time over.
            page.evaluate("window.endoscanConsole.laser.fireButton.settleMs = 400")
            expect(fire).to_have_attribute("data-ready", "true", timeout=WAIT_MS)
            status_x, status_y = centre(page, "#laser-armed-card .armed-status")
            mouse = Finger(page, "mouse")
            mouse.down(status_x, status_y)
            mouse.move(fire_x, fire_y)
            mouse.up()
            expect(fire).to_have_attribute("data-verdict", "began_elsewhere", timeout=WAIT_MS)
            assert events_since(rest, seq, FIRE_CODES) == []
            if state(rest)["state"]["current"] != "laser_armed":
                print(f"arming {attempt + 1} ended by the interlock before FIRE: again")
                continue
            # A tap of its own after the settle time: exactly one pulse.
            before = last_seq(rest)
            finger.down(fire_x, fire_y)
            finger.up()
            expect(fire).to_have_attribute("data-verdict", "fired", timeout=WAIT_MS)
            outcome = wait_event(rest, before, ("laser.pulse", "laser.fire_refused"), "fire")
            if outcome["code"] == "laser.fire_refused":
                print(f"fire refused by the interlock: {outcome['message']}; again")
                disarm(rest)
                continue
            wait_state(page, "ready")
            pulses = events_since(rest, seq, ("laser.pulse",))
            print(f"pulses after the early tap, the borrowed gesture and one tap of its own: {len(pulses)}")
            assert len(pulses) == 1
            return
    finally:
        finger.close()
    raise AssertionError(f"no pulse in {ARMING_ATTEMPTS} armings")


def keyboard_presses(page: Page, rest: httpx.Client, seq: int) -> None:
    """In one arming: Enter and Space on the focused FIRE before its settle time, Enter pressed elsewhere and
    released on FIRE after it (neither fires), then Enter pressed and released on FIRE (the request goes out)."""
    fire = page.locator("#laser-fire")
    fire.focus()
    page.keyboard.press("Enter")
    expect(fire).to_have_attribute("data-verdict", "too_early", timeout=WAIT_MS)
    page.keyboard.press(" ")
    expect(fire).to_have_attribute("data-verdict", "too_early", timeout=WAIT_MS)
    # Enter pressed on another control (the Laser tab, which it only re-selects) and released on FIRE.
    page.evaluate("window.endoscanConsole.laser.fireButton.settleMs = 400")
    expect(fire).to_have_attribute("data-ready", "true", timeout=WAIT_MS)
    page.locator('#tabs button[data-tab="laser"]').focus()
    page.keyboard.down("Enter")
    fire.focus()
    page.keyboard.up("Enter")
    expect(fire).to_have_attribute("data-verdict", "began_elsewhere", timeout=WAIT_MS)
    assert events_since(rest, seq, FIRE_CODES) == []
    page.keyboard.press("Enter")
    expect(fire).to_have_attribute("data-verdict", "fired", timeout=WAIT_MS)
    fired = wait_event(rest, seq, FIRE_CODES, "fire from the keyboard")
    print(f"keyboard fire: {fired['code']} {fired['message']}")


def test_fire_from_the_keyboard_needs_enter_pressed_and_released_on_it_after_the_settle_time(
    page: Page, rest: httpx.Client
) -> None:
    aim_on_the_mosaic(page, rest)
    finger = Finger(page, "mouse")
    try:
        for attempt in range(ARMING_ATTEMPTS):
            seq = last_seq(rest)
            page.evaluate("window.endoscanConsole.laser.fireButton.settleMs = 600000")
            arm_through_the_page(page, rest, finger)
            try:
                keyboard_presses(page, rest, seq)
                return
            except AssertionError:
                ended = events_since(rest, seq, ("laser.disarmed", "laser.arm_expired"))
                if not ended or events_since(rest, seq, FIRE_CODES):
                    raise
                print(f"arming {attempt + 1} ended by the interlock during the key presses: {ended[0]['message']}")
                disarm(rest)
    finally:
        finger.close()
        disarm(rest)
    raise AssertionError(f"no arming lasted through the key presses in {ARMING_ATTEMPTS} attempts")


def test_an_arming_that_ends_by_itself_says_why_in_the_panel(page: Page, rest: httpx.Client) -> None:
    aim_on_the_mosaic(page, rest)
    finger = Finger(page, "touch")
    try:
        arm_through_the_page(page, rest, finger)
    finally:
        finger.close()
    seq = last_seq(rest)
    # The e-stop from another client: the interlock disarms and latches, the page did not ask for it.
    command(rest, "/api/estop")
    ended = wait_event(rest, seq, ("laser.disarmed", "laser.arm_expired"), "automatic disarm")
    notice = page.locator("#laser-disarm-reason")
    expect(notice).to_be_visible(timeout=WAIT_MS)
    expect(notice).to_contain_text("Disarmed by the safety interlock", timeout=WAIT_MS)
    engine_words = re.compile(r"laser_armed|\bum\b|\d\.\d{3} s")
    expect(notice.locator(".explained-text")).not_to_have_text(engine_words, timeout=WAIT_MS)
    notice.locator("summary").tap()
    expect(notice.locator("code")).to_have_text(ended["message"], timeout=WAIT_MS)
    if ended["details"]["reason"] in ("estop", "left laser_armed (estop)"):
        expect(notice.locator(".explained-text")).to_contain_text("The emergency stop was pressed", timeout=WAIT_MS)
    screenshot(page, "laser_disarmed_with_reason")
    bring_to_ready(rest)


def test_a_target_off_the_imaged_tissue_is_refused_with_a_message(page: Page, rest: httpx.Client) -> None:
    take_control(page)
    scanned(page, rest)
    page.tap('#tabs button[data-tab="laser"]')
    before = state(rest)["laser_target"]
    bounds = page.evaluate("window.endoscanConsole.mosaic.bounds")
    # Inside the mosaic's bounding box, at its corner: outside the spiral's disc, nothing imaged there.
    tap_mosaic(page, bounds["x0"] + 15.0, bounds["y0"] + 15.0)
    problem = page.locator("#laser-target-problem")
    expect(problem).to_be_visible(timeout=WAIT_MS)
    expect(problem.locator(".explained-text")).to_have_text(re.compile("No image there"), timeout=WAIT_MS)
    expect(problem.locator("code")).to_contain_text("nothing was imaged at", timeout=WAIT_MS)
    expect(page.locator("#laser-target")).to_have_text("none yet", timeout=WAIT_MS)
    expect(page.locator('.step[data-step="target"].done')).to_have_count(0, timeout=WAIT_MS)
    assert state(rest)["laser_target"] == before
    screenshot(page, "laser_target_refused")


def test_a_reload_mid_arming_shows_the_same_target_and_the_arming(
    page: Page, context: BrowserContext, rest: httpx.Client
) -> None:
    aim_on_the_mosaic(page, rest)
    shown_target = page.text_content("#laser-target")
    finger = Finger(page, "touch")
    try:
        arm_through_the_page(page, rest, finger)
    finally:
        finger.close()
    page.reload()
    page.wait_for_selector('#link-box[data-link="live"]', timeout=WAIT_MS)
    page.tap('#tabs button[data-tab="laser"]')
    # Whichever the page shows first: the arming, or (the interlock having ended it meanwhile) why it ended.
    shown = page.locator("#laser-armed-card:not([hidden]), #laser-disarm-reason:not([hidden])")
    expect(shown.first).to_be_visible(timeout=WAIT_MS)
    if page.locator("#laser-armed-card").is_visible():
        expect(page.locator("#laser-countdown")).to_have_text(re.compile(r"\d+\.\d s"), timeout=WAIT_MS)
        expect(page.locator('.step[data-step="move"].done')).to_have_count(1, timeout=WAIT_MS)
        screenshot(page, "laser_reloaded_armed")
    else:
        print(f"the interlock ended the arming during the reload: {page.text_content('#laser-disarm-reason')}")
    expect(page.locator("#laser-target")).to_have_text(shown_target, timeout=WAIT_MS)
    expect(page.locator('.step[data-step="target"].done')).to_have_count(1, timeout=WAIT_MS)
    drawn = page.wait_for_function("window.endoscanConsole.mosaic.target").json_value()
    assert drawn == state(rest)["laser_target"]["target_um"]
    disarm(rest)
