"""The surgeon console in a real Chromium at tablet size with touch, against a real `endoscan serve` (live engine on
the simulated instrument): plan, scan, e-stop, laser, observer, calibration, layouts and reconnection.

One server for the module, started on a copy of the session's calibration directory (phi and darkfield, so it can
scan after connect and power on). Each test first brings the instrument to the state it starts from through the
REST API, then does what it is about through the page. Every test leaves screenshots in artifacts/browser/.
"""

from __future__ import annotations

import re
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import Browser, Page, expect
from playwright.sync_api import Error as PlaywrightError

from browser_support import (
    DESKTOP,
    ENGINE_WAIT_MS,
    TABLET_LANDSCAPE,
    TABLET_PORTRAIT,
    bright_pixel_count,
    browser,
    estop_uncovered,
    hold,
    open_console,
    pinch,
    screenshot,
    shown_state,
    small_touch_targets,
    tablet,
    wait_state,
    watch_console,
)
from server_harness import (
    ServerHandle,
    bring_to_ready,
    command,
    running_server,
    server_calibration_dir,
    state,
    wait_for,
)

__all__ = ["browser", "server_calibration_dir"]

SPIRAL_UM = 800.0
SCAN_PLAN = {"pattern": "spiral", "diameter_um": SPIRAL_UM, "speed_um_s": 1000.0, "centre_um": [0.0, 0.0]}
MOSAIC_FILLED_PX = 20_000
"""Bright pixels on the mosaic canvas that mean tiles are being drawn (an 800 um spiral fills ~200k at tablet size)."""


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, server_calibration_dir: Path) -> Iterator[ServerHandle]:
    base = tmp_path_factory.mktemp("browser")
    calibration = base / "calibration"
    shutil.copytree(server_calibration_dir, calibration)
    with running_server(base, calibration_dir=calibration, viewer=True) as handle:
        yield handle


@pytest.fixture(scope="module")
def rest(server: ServerHandle) -> Iterator[httpx.Client]:
    with server.client() as client:
        yield client


@pytest.fixture
def page(browser: Browser, server: ServerHandle) -> Iterator[Page]:
    context = tablet(browser)
    page = context.new_page()
    errors = watch_console(page)
    page.goto(server.url + "/")
    page.wait_for_selector('#link-box[data-link="live"]', timeout=15_000)
    yield page
    context.close()
    # Failed connections are expected while a server restarts; nothing else may be reported.
    assert not [e for e in errors if "Failed to load resource" not in e and "WebSocket connection" not in e], errors


def take_control(page: Page) -> None:
    """Tap "Take control" in the top bar unless this console already holds the lease."""
    if page.locator("#lease-box.mine").count() == 0:
        page.tap("#lease-action")
        page.wait_for_selector("#lease-box.mine")


def tap_map(page: Page, x_um: float, y_um: float) -> None:
    """Tap the planner's workspace map at a drive-frame position."""
    page.locator("#workspace-map").scroll_into_view_if_needed()
    box = page.locator("#workspace-map").bounding_box()
    x, y = page.evaluate("([x, y]) => window.endoscanConsole.planner.map.toCss(x, y)", [x_um, y_um])
    page.touchscreen.tap(box["x"] + x, box["y"] + y)


def tap_mosaic(page: Page, x_um: float, y_um: float) -> None:
    """Tap the mosaic at a mosaic-frame position."""
    box = page.locator("#mosaic-canvas").bounding_box()
    x, y = page.evaluate("([x, y]) => window.endoscanConsole.mosaic.umToCss(x, y)", [x_um, y_um])
    page.touchscreen.tap(box["x"] + x, box["y"] + y)


def wait_plan_checked(page: Page) -> None:
    page.wait_for_selector("#plan-verdict.ok, #plan-verdict.refused", timeout=10_000)


def wait_new_mosaic(page: Page, previous_scan_id: int | None) -> None:
    """Wait until the mosaic on the page is a new scan's and has its first tiles."""
    page.wait_for_function(
        "([previous]) => { const m = window.endoscanConsole.mosaic; "
        "return m.scanId !== null && m.scanId !== previous && m.hasContent; }",
        arg=[previous_scan_id],
        timeout=20_000,
    )


def scan_through_rest(rest: httpx.Client, plan: dict = SCAN_PLAN) -> dict:
    """A completed scan, started through the REST API (for tests that need a mosaic to work on)."""
    bring_to_ready(rest)
    planned = rest.post("/api/plans", json=plan)
    assert planned.status_code == 200, planned.text
    scan_id = command(rest, "/api/scans", {"plan_id": planned.json()["plan_id"]})["scan_id"]
    wait_for(
        rest,
        lambda s: s["scan"] is not None and s["scan"]["scan_id"] == scan_id and s["state"]["current"] == "ready",
        60.0,
        f"scan {scan_id}",
    )
    return rest.get(f"/api/scans/{scan_id}").json()


def test_console_loads_live_with_touch_sized_controls(page: Page, rest: httpx.Client) -> None:
    bring_to_ready(rest)
    wait_state(page, "ready")
    take_control(page)
    page.wait_for_selector("#action-start:enabled", timeout=10_000)
    expect(page.locator("#state-current")).to_have_text(re.compile("ready", re.IGNORECASE))
    expect(page.locator("#banner")).to_be_hidden()
    assert estop_uncovered(page)
    assert small_touch_targets(page) == []
    assert page.evaluate("document.documentElement.scrollWidth <= innerWidth")
    screenshot(page, "01_console_ready")


def test_calibration_runs_as_guided_steps_with_results(page: Page, rest: httpx.Client) -> None:
    bring_to_ready(rest)
    command(rest, "/api/lease/release")
    take_control(page)
    page.tap('#tabs button[data-tab="calibrate"]')
    page.tap("#sim-lift")
    page.wait_for_selector("#sim-lower:enabled", timeout=ENGINE_WAIT_MS)
    screenshot(page, "02_calibration_probe_lifted")
    page.tap("#cal-background")
    page.wait_for_selector("#cal-darkfield .cal-result.ok, #cal-darkfield .cal-result.failed", timeout=ENGINE_WAIT_MS)
    wait_state(page, "ready")
    result = page.text_content("#cal-darkfield .cal-result")
    assert "darkfield background captured" in result, result
    page.tap("#sim-lower")
    page.wait_for_selector("#cal-phi-run:enabled", timeout=ENGINE_WAIT_MS)
    page.tap("#cal-phi-run")
    wait_state(page, "calibrating", 5.0)
    # phi slows its legs to the frames the engine receives: on a starved machine (a stress process on both cores)
    # that is minutes, not the quiet machine's 20 s.
    wait_state(page, "ready", 300.0)
    page.wait_for_selector("#cal-phi .cal-result.ok, #cal-phi .cal-result.failed", timeout=10_000)
    # The page shows the engine's own outcome, success or refusal (a specimen moving under a loaded machine's
    # scheduling can make the fit disagree), marked as such.
    outcome = [
        e
        for e in rest.get("/api/events").json()
        if e["code"] in ("calibration.phi_calibrated", "calibration.phi_failed", "calibration.phi_rejected")
    ][-1]
    expect(page.locator("#cal-phi .cal-result")).to_contain_text(outcome["message"])
    succeeded = outcome["code"] == "calibration.phi_calibrated"
    expect(page.locator("#cal-phi .cal-result.ok" if succeeded else "#cal-phi .cal-result.failed")).to_have_count(1)
    if succeeded:
        assert re.search(r"phi calibrated: -?\d+\.\d+ deg", outcome["message"]), outcome
    screenshot(page, "03_calibration_done")


def test_plan_a_spiral_by_tapping_the_workspace_map_shows_the_estimate(page: Page, rest: httpx.Client) -> None:
    bring_to_ready(rest)
    take_control(page)
    tap_map(page, 400.0, -300.0)
    wait_plan_checked(page)
    centre = page.text_content("#plan-centre")
    x_um, y_um = (float(v) for v in re.findall(r"-?\d+", centre)[:2])
    assert abs(x_um - 400.0) <= 30.0 and abs(y_um + 300.0) <= 30.0, centre
    expect(page.locator("#plan-verdict.ok")).to_have_count(1)
    duration_s = float(page.text_content("#est-duration b").split()[0])
    area_mm2 = float(page.text_content("#est-area b").split()[0])
    # The server's figures for the plan the map shows (1 mm spiral at 1 mm/s, the default size and speed).
    expected = rest.post(
        "/api/plans", json={"pattern": "spiral", "diameter_um": 1000.0, "speed_um_s": 1000.0, "centre_um": [x_um, y_um]}
    ).json()["estimate"]
    assert duration_s == pytest.approx(expected["duration_s"], abs=0.1)
    assert area_mm2 == pytest.approx(expected["area_mm2"], abs=0.01)
    assert page.text_content("#est-overlap b").strip().endswith("%")
    page.wait_for_selector("#action-start:enabled")
    screenshot(page, "04_planned_spiral")


def test_a_refused_plan_shows_the_servers_reason(page: Page, rest: httpx.Client) -> None:
    bring_to_ready(rest)
    take_control(page)
    page.fill("#diameter_um", "3900")
    page.press("#diameter_um", "Enter")
    page.wait_for_selector("#plan-verdict.refused", timeout=10_000)
    reason = page.text_content("#plan-reason")
    server_reason = rest.post(
        "/api/plans", json={"pattern": "spiral", "diameter_um": 3900.0, "speed_um_s": 1000.0, "centre_um": [0.0, 0.0]}
    ).json()["detail"]["reason"]
    assert reason == server_reason
    assert "workspace" in reason
    expect(page.locator("#action-start:enabled")).to_have_count(0)
    screenshot(page, "05_refused_plan")


def test_a_started_scan_fills_the_mosaic_while_the_state_reads_scanning(page: Page, rest: httpx.Client) -> None:
    bring_to_ready(rest)
    take_control(page)
    # Long enough (about 7 s) to pause, resume and look at it while it runs.
    page.fill("#diameter_um", "1200")
    page.press("#diameter_um", "Enter")
    wait_plan_checked(page)
    page.wait_for_selector("#action-start:enabled")
    previous = page.evaluate("window.endoscanConsole.mosaic.scanId")
    page.tap("#action-start")
    wait_state(page, "scanning", 5.0)
    wait_new_mosaic(page, previous)
    deadline = time.monotonic() + 30.0
    filled = 0
    while time.monotonic() < deadline:
        filled = bright_pixel_count(page, "#mosaic-canvas")
        if filled > MOSAIC_FILLED_PX and shown_state(page) == "scanning":
            break
        page.wait_for_timeout(100)
    assert filled > MOSAIC_FILLED_PX, filled
    assert shown_state(page) == "scanning"
    expect(page.locator("#mosaic-live")).to_have_text("LIVE")
    page.tap("#action-pause")
    wait_state(page, "paused", 3.0)
    expect(page.locator("#mosaic-live")).to_have_text("PAUSED")
    screenshot(page, "06a_paused")
    page.tap("#action-resume")
    wait_state(page, "scanning", 3.0)
    expect(page.locator("#mosaic-live")).to_have_text("LIVE")
    screenshot(page, "06_scanning")
    wait_state(page, "ready", 40.0)
    assert bright_pixel_count(page, "#mosaic-canvas") > filled
    expect(page.locator("#mosaic-live")).to_have_text("RECORDED")
    screenshot(page, "07_scan_completed")
    # Two fingers spreading zoom the mosaic in about the point between them.
    before = page.evaluate("window.endoscanConsole.mosaic.view.pxPerUm")
    pinch(page, "#mosaic-canvas", 160.0)
    page.wait_for_timeout(300)
    after = page.evaluate("window.endoscanConsole.mosaic.view.pxPerUm")
    assert after > 1.5 * before, (before, after)
    screenshot(page, "07b_mosaic_pinched")
    page.tap("#zoom-fit")


def test_stop_ends_a_scan_which_the_past_scans_list_then_offers(page: Page, rest: httpx.Client) -> None:
    bring_to_ready(rest)
    take_control(page)
    wait_plan_checked(page)
    previous = page.evaluate("window.endoscanConsole.mosaic.scanId")
    page.tap("#action-start")
    wait_new_mosaic(page, previous)
    page.tap("#action-stop")
    wait_state(page, "ready", 5.0)
    scan_id = page.evaluate("window.endoscanConsole.mosaic.scanId")
    page.tap('#tabs button[data-tab="history"]')
    item = page.locator(f'#scan-list .scan-item[data-scan-id="{scan_id}"]')
    item.wait_for(timeout=10_000)
    assert item.locator(".scan-status").text_content() == "stopped"
    with page.expect_download() as saving:
        item.locator('button[data-download="mosaic.png"]').tap()
    download = saving.value
    assert download.suggested_filename == f"scan-{scan_id:06d}-mosaic.png"  # as the server names it
    assert Path(download.path()).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    screenshot(page, "08a_past_scans")


def test_estop_stops_a_scan_and_the_state_changes_within_a_second(page: Page, rest: httpx.Client) -> None:
    bring_to_ready(rest)
    take_control(page)
    wait_plan_checked(page)
    page.tap("#action-start")
    wait_state(page, "scanning", 5.0)
    page.wait_for_timeout(800)
    page.tap("#estop")
    page.wait_for_selector('#state-box[data-state="estop"]')
    # Measured in the page: from the finger landing on the e-stop to the top bar showing the new state.
    timing = page.evaluate("window.endoscanConsole.lastEstop")
    shown_ms = timing["shown_ms"] - timing["pressed_ms"]
    print(f"e-stop shown {shown_ms:.0f} ms after the press")
    assert shown_ms < 1000.0
    assert state(rest)["state"]["current"] == "estop"
    assert estop_uncovered(page)
    screenshot(page, "08_estop")
    # Recovery through the page: reset (to idle), then power on (homes) back to ready.
    page.tap("#action-reset")
    wait_state(page, "idle", 5.0)
    page.tap("#action-power_on")
    wait_state(page, "ready", 20.0)


def test_laser_target_move_arm_fire_and_the_mark_in_the_rescan(page: Page, rest: httpx.Client) -> None:
    first = scan_through_rest(rest)
    take_control(page)
    page.wait_for_function(
        f"window.endoscanConsole.mosaic.scanId === {first['scan_id']} && window.endoscanConsole.mosaic.hasContent",
        timeout=10_000,
    )
    page.tap('#tabs button[data-tab="laser"]')
    page.wait_for_selector("#aim-hint", state="visible")
    bounds = page.evaluate("window.endoscanConsole.mosaic.bounds")
    target = [(bounds["x0"] + bounds["x1"]) / 2 + 80.0, (bounds["y0"] + bounds["y1"]) / 2 - 60.0]
    tap_mosaic(page, *target)
    page.wait_for_function("document.querySelector('#laser-target').textContent.includes('µm')")
    screenshot(page, "09_laser_target")
    page.tap("#laser-move")
    wait_state(page, "moving_to_target", 5.0)
    wait_state(page, "ready", 30.0)
    page.wait_for_selector("#laser-arm", state="visible", timeout=10_000)
    hold(page, "#laser-arm", 0.5)
    assert shown_state(page) == "ready", "a short press must not arm the laser"
    arm_and_fire(page, rest)
    assert not page.is_visible("#armed-banner")
    page.wait_for_selector("#laser-rescan")
    page.tap("#laser-rescan")
    wait_state(page, "scanning", 5.0)
    wait_state(page, "ready", 40.0)
    page.wait_for_function(f"window.endoscanConsole.mosaic.scanId > {first['scan_id']}")
    page.wait_for_timeout(1500)
    spot, around = page.evaluate(
        """([x, y]) => {
        const m = window.endoscanConsole.mosaic;
        const spot = m.meanBrightnessAround(x, y, 35);
        const disc = m.meanBrightnessAround(x, y, 160);
        // The annulus 35-160 um around the target, from the two disc means and their areas.
        return [spot, (disc * 160 * 160 - spot * 35 * 35) / (160 * 160 - 35 * 35)];
    }""",
        target,
    )
    print(f"re-scan brightness at the target {spot:.1f}, around it {around:.1f}")
    assert spot < 0.7 * around, (spot, around)
    screenshot(page, "11_laser_mark_in_rescan")


def arm(page: Page, attempts: int = 3) -> bool:
    """Hold to arm until the page shows the laser armed; False if every try was refused. The interlock may refuse
    (a position reading that came late on a loaded machine); the surgeon then holds again, and so does this."""
    for attempt in range(attempts):
        for close in page.locator(".toast.refused button[aria-label=Dismiss]").all():
            close.tap()
        page.wait_for_selector("#laser-arm", state="visible", timeout=10_000)
        hold(page, "#laser-arm", 1.8)
        page.wait_for_function(
            "document.querySelector('#state-box').dataset.state === 'laser_armed' "
            "|| document.querySelector('.toast.refused') !== null",
            timeout=5000,
        )
        refusal = page.locator(".toast.refused .toast-text")
        if refusal.count() == 0:
            return True
        print(f"arming {attempt + 1} refused: {refusal.first.text_content()}")
        page.locator(".toast.refused button[aria-label=Dismiss]").last.tap()
    return False


def arm_and_fire(page: Page, rest: httpx.Client, attempts: int = 4) -> None:
    """Arm, look at the armed state, disarm; then arm and fire. The interlock may also end an arming on its own
    before FIRE is tapped (a late position reading); that arming is then done again, saying why."""
    for attempt in range(attempts):
        assert arm(page)
        try:
            page.wait_for_selector("#armed-banner", state="visible", timeout=1000)
            assert re.fullmatch(r"\d+\.\d s", page.text_content("#armed-countdown").strip())
            page.wait_for_selector("#laser-fire", state="visible", timeout=1000)
            screenshot(page, "10_laser_armed")
            page.tap("#laser-disarm", force=True, timeout=3000)
            break
        except PlaywrightError:  # a timeout, or the armed card gone between seeing FIRE and the tap
            print(f"arming {attempt + 1} ended by the interlock: {last_laser_event(rest)}")
    wait_state(page, "ready", 5.0)
    assert not page.is_visible("#armed-banner")
    for attempt in range(attempts):
        if shown_state(page) != "laser_armed":
            assert arm(page)
        try:
            # FIRE is tapped as soon as it takes a tap: once lit, its settle time after appearing over (fire_button.js).
            page.wait_for_selector('#laser-fire[data-ready="true"]', state="visible", timeout=3000)
            page.tap("#laser-fire", force=True, timeout=2000)
        except PlaywrightError:
            print(f"arming {attempt + 1} ended before FIRE could be tapped: {last_laser_event(rest)}")
            continue
        wait_state(page, "ready", 5.0)
        if any(event["code"] == "laser.pulse" for event in laser_events(rest)):
            return
    raise AssertionError(f"no pulse after {attempts} armings")


def laser_events(rest: httpx.Client) -> list[dict]:
    return [e for e in rest.get("/api/events").json() if e["kind"] == "laser"]


def last_laser_event(rest: httpx.Client) -> str:
    return laser_events(rest)[-1]["message"]


def test_observer_page_shows_the_scan_with_no_usable_controls(
    browser: Browser, server: ServerHandle, rest: httpx.Client
) -> None:
    bring_to_ready(rest)
    context = tablet(browser)
    try:
        page = open_console(context, server.url, "/observer")
        page.tap('#tabs button[data-tab="scan"]')
        planned = rest.post("/api/plans", json=SCAN_PLAN).json()
        command(rest, "/api/scans", {"plan_id": planned["plan_id"]})
        wait_state(page, "scanning", 5.0)
        page.wait_for_function(
            f"() => {{ const c = document.querySelector('#mosaic-canvas'); "
            "const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let n = 0; "
            "for (let i = 0; i < d.length; i += 4) if (d[i] > 40) n++; "
            f"return n > {MOSAIC_FILLED_PX}; }}",
            timeout=30_000,
        )
        expect(page.locator("#mosaic-live")).to_have_text("LIVE")
        screenshot(page, "12_observer_scanning")
        expect(page.locator("#mode-tag")).to_be_visible()
        expect(page.locator("#observer-note")).to_contain_text("control held by local")
        # Nothing that commands the instrument is on the page: no transport buttons, no planner, no laser or
        # calibration tab, no lease button. What is left is navigation (tabs, views, zoom, event filters) and the
        # e-stop, which any authenticated user may press.
        usable = page.evaluate("""() => [...document.querySelectorAll("button, input, a.btn")].filter((n) => {
            const r = n.getBoundingClientRect();
            return r.width > 0 && r.height > 0 && !n.disabled;
        }).filter((n) => !n.closest("#tabs, #view-switch, .zoom-tools, .event-filters, #estop"))
          .map((n) => n.id || n.textContent.trim())""")
        assert usable == [], usable
        expect(page.locator('#tabs button[data-tab="laser"]')).to_be_hidden()
        expect(page.locator('#tabs button[data-tab="calibrate"]')).to_be_hidden()
        expect(page.locator("#lease-action")).to_be_hidden()
        expect(page.locator("#planner")).to_be_hidden()
        expect(page.locator("#view-only-note")).to_be_visible()
        wait_state(page, "ready", 40.0)
    finally:
        context.close()


@pytest.mark.parametrize(
    "name, viewport", [("portrait", TABLET_PORTRAIT), ("desktop", DESKTOP), ("landscape", TABLET_LANDSCAPE)]
)
def test_layouts_keep_the_estop_uncovered_and_targets_touch_sized(
    browser: Browser, server: ServerHandle, rest: httpx.Client, name: str, viewport: dict[str, int]
) -> None:
    bring_to_ready(rest)
    context = tablet(browser, viewport)
    try:
        page = open_console(context, server.url)
        take_control(page)
        wait_plan_checked(page)
        assert estop_uncovered(page)
        assert small_touch_targets(page) == []
        assert page.evaluate("document.documentElement.scrollWidth <= innerWidth")
        screenshot(page, f"13_layout_{name}")
        page.tap('#tabs button[data-tab="status"]')
        page.wait_for_timeout(400)
        assert estop_uncovered(page)
        screenshot(page, f"14_status_{name}")
        if name == "landscape":
            # The 3D view is embedded from the address the server gives, and viser serves it there. In the page it
            # is replaced by a stand-in: headless Chromium draws viser's WebGL in software, on the page's own
            # renderer, which on a loaded test machine stalls the console for tens of seconds.
            url = rest.get("/api/viewer").json()["url"]
            page.route(
                lambda address: address.startswith(url),
                lambda route: route.fulfill(
                    status=200, content_type="text/html", body="<body style='background:#222;color:#ccc'>3D view</body>"
                ),
            )
            page.tap('#view-switch button[data-view="3d"]')
            page.wait_for_selector("#viewer3d-frame", state="attached", timeout=10_000)
            assert page.get_attribute("#viewer3d-frame", "src") == url
            assert page.get_attribute("#viewer3d-open", "href") == url
            assert httpx.get(url, timeout=10.0).status_code == 200
            page.tap('#view-switch button[data-view="mosaic"]')
            assert page.locator("#viewer3d-frame").count() == 0
            page.tap('#tabs button[data-tab="history"]')
            page.wait_for_selector("#scan-list .scan-item", timeout=10_000)
            page.tap("#scan-list .scan-item .btn-primary")
            page.wait_for_function(
                "document.querySelector('#modal .modal-head .muted').textContent.includes('px')", timeout=10_000
            )
            assert estop_uncovered(page)
            screenshot(page, "16_past_scan")
            page.tap("#history-close")
    finally:
        context.close()


def test_the_console_says_it_is_reconnecting_and_recovers_after_a_server_restart(
    page: Page, server: ServerHandle
) -> None:
    server.stop()
    expect(page.locator("#banner")).to_contain_text("reconnecting")
    page.wait_for_selector("#state-box.stale")
    expect(page.locator("#state-desired")).to_contain_text("not live")
    page.wait_for_function("document.querySelector('#probe-live').textContent.startsWith('NOT LIVE')")
    expect(page.locator("#probe-pane.stale")).to_have_count(1)
    screenshot(page, "17_reconnecting")
    server.start()
    page.wait_for_selector('#link-box[data-link="live"]', timeout=30_000)
    expect(page.locator("#banner")).to_be_hidden()
    # A new server session: a fresh engine, not connected yet.
    wait_state(page, "disconnected", 10.0)
    screenshot(page, "18_reconnected")
