"""The 3D view in Chromium as a surgeon sees it: the console's dark theme, no developer controls or server address,
a legend naming every colour, touch-size controls, and the camera framed on the tip and on each new scan.

The view is a standalone TipScene fed with telemetry samples (no engine): what is checked is viser's page as the
browser draws it. The console's own 3D tab embeds this same page (tests/test_browser_console.py checks the
embedding with a stand-in, since headless Chromium draws WebGL in software on the console's renderer). Each test
leaves a screenshot in artifacts/browser/; scene3d.png is the one the README shows (docs/screenshots/).
"""

from __future__ import annotations

import io
import math
from collections.abc import Iterator

import numpy as np
import pytest
from PIL import Image
from playwright.sync_api import Browser, Page
from test_scene3d import telemetry

from browser_support import ARTIFACTS_DIR, MIN_TOUCH_PX, UI_WAIT_MS, browser, tablet
from endoscan.configuration import EndoscanConfig
from server.scene3d import VIEW_FOV_RAD, TipScene
from server.scene3d_style import BACKGROUND, FRAME_BUTTON_LABEL, LEGEND, PANEL
from sim_recordings import sim_config
from waiting import wait_until

__all__ = ["browser"]  # the module's Chromium, a fixture

VIEWPORT = {"width": 1160, "height": 700}
"""About the 3D tab's frame in the console on a 1180 x 820 tablet."""
SLOW_PAGE_WAIT_MS = 8 * UI_WAIT_MS
"""viser's page is heavy (its script is unpacked by WebAssembly) and headless Chromium draws its WebGL in software:
on a loaded 2-core machine loading it, or drawing one frame for a screenshot, can take tens of seconds."""
CAMERA_WAIT_S = SLOW_PAGE_WAIT_MS / 1000.0
PHONE = {"width": 390, "height": 844}
PANEL_TITLE = "endoscan 3D view"
FRAMED_WITHIN_MM = 0.05
"""How close the camera's look-at point must come to where the view frames (the tip, or the scan's centre)."""
START_TIP_UM = (420.0, -260.0)
SCAN_CENTRE_UM = (-650.0, 480.0)
SCAN_RADIUS_UM = 300.0
DEVELOPER_TEXT = ("Dev Settings", "Orbit Origin", "Save Canvas", "Scene tree", "Reset View", "ws://", "127.0.0.1")


def _spiral_um(centre_um: tuple[float, float], radius_um: float) -> np.ndarray:
    t = np.linspace(0.0, 24.0 * math.pi, 1500)
    r = radius_um * t / t[-1]
    return np.stack([centre_um[0] + r * np.cos(t), centre_um[1] + r * np.sin(t)], axis=1)


@pytest.fixture(scope="module")
def config() -> EndoscanConfig:
    return sim_config(phantom="cells", seed=3)


@pytest.fixture
def scene(config: EndoscanConfig) -> Iterator[TipScene]:
    """A view whose tip is away from the workspace's centre, so that framing on it is not framing on the origin."""
    with TipScene(config, port=0) as scene:
        scene.update_from([telemetry("ready", None, START_TIP_UM)])
        yield scene


def _open(browser: Browser, scene: TipScene) -> Page:
    """The view in a tablet-sized touch page, once its legend is shown (the scene and the GUI have arrived); the
    note headless Chromium gets about drawing WebGL in software (a tablet has a GPU) is dismissed."""
    context = tablet(browser, VIEWPORT)
    context.set_default_timeout(SLOW_PAGE_WAIT_MS)  # every action waits for a frame drawn in software
    page = context.new_page()
    page.goto(scene.url)
    page.wait_for_selector(".endoscan-legend", state="visible")
    note = page.locator(".mantine-Notification-root", has_text="Software WebGL")
    if note.count():
        note.locator("button").click()
        note.wait_for(state="detached")
    return page


def _visible_text(page: Page) -> str:
    """Everything a person can read on the page: its rendered text and the values of visible inputs."""
    return page.evaluate("""() => document.body.innerText + "\\n" + [...document.querySelectorAll("input, textarea")]
        .filter((node) => node.offsetParent !== null).map((node) => node.value).join("\\n")""")


def _visible_buttons(page: Page) -> list[dict]:
    return page.evaluate("""() => [...document.querySelectorAll("button, [role=button], input[type=checkbox]")]
        .filter((node) => node.offsetParent !== null && getComputedStyle(node).visibility !== "hidden")
        .map((node) => { const r = node.getBoundingClientRect();
            return {text: node.innerText.trim(), label: node.getAttribute("aria-label"), width: r.width,
                height: r.height, html: node.outerHTML.slice(0, 300)}; })""")


def _dominant_colour(page: Page) -> tuple[int, int, int]:
    """The most frequent colour of a screenshot of the page: the background, whatever the scene draws over it."""
    image = Image.open(io.BytesIO(page.screenshot(timeout=SLOW_PAGE_WAIT_MS))).convert("RGB")
    _count, colour = max(image.getcolors(maxcolors=image.width * image.height) or [])
    return colour


def _screenshot(page: Page, name: str) -> None:
    """browser_support.screenshot with room for a software-drawn WebGL frame on a loaded machine."""
    ARTIFACTS_DIR.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS_DIR / f"{name}.png"), timeout=SLOW_PAGE_WAIT_MS)


def _framed_on(scene: TipScene, point_mm: np.ndarray) -> float | None:
    """The distance from point_mm of the browser's camera look-at point, once it is within FRAMED_WITHIN_MM."""
    for camera in scene.client_cameras():
        distance = float(np.linalg.norm(np.asarray(camera.look_at) - point_mm))
        if distance <= FRAMED_WITHIN_MM:
            return distance or 1e-12  # truthy for wait_until
    return None


def test_the_view_has_the_console_dark_theme_and_no_developer_controls(browser: Browser, scene: TipScene) -> None:
    page = _open(browser, scene)
    background = _dominant_colour(page)
    assert all(abs(a - b) <= 3 for a, b in zip(background, BACKGROUND, strict=True)), background
    panel_colour = page.evaluate("""() => { let node = document.querySelector(".endoscan-legend");
        while (node && getComputedStyle(node).backgroundColor === "rgba(0, 0, 0, 0)") node = node.parentElement;
        return node ? getComputedStyle(node).backgroundColor : null; }""")
    red, green, blue = (int(PANEL[i : i + 2], 16) for i in (1, 3, 5))
    assert panel_colour == f"rgb({red}, {green}, {blue})"
    text = _visible_text(page)
    assert not [word for word in DEVELOPER_TEXT if word in text], text
    # Every control on the page is pressed once: none of them opens the developer controls, and each is touch-size.
    buttons = _visible_buttons(page)
    assert [b for b in buttons if min(b["width"], b["height"]) < MIN_TOUCH_PX - 0.5] == [], buttons
    for button in page.query_selector_all("button"):
        if button.is_visible():
            name = button.inner_text() or button.get_attribute("aria-label") or button.get_attribute("class")
            button.click()
            text = _visible_text(page)
            assert not [word for word in DEVELOPER_TEXT if word in text], (name, text)
    _screenshot(page, "scene3d_controls_pressed")
    page.context.close()


def test_the_legend_names_every_colour_the_scene_draws(browser: Browser, scene: TipScene) -> None:
    plan_um = _spiral_um(START_TIP_UM, SCAN_RADIUS_UM)
    scene.set_plan(plan_um)
    scene.update_from([telemetry("scanning", 3, (float(x), float(y))) for x, y in plan_um[:300:10]])
    scene.set_target(START_TIP_UM)
    scene.add_ablation_mark(START_TIP_UM)
    page = _open(browser, scene)
    entries = page.evaluate("""() => [...document.querySelectorAll(".endoscan-legend li")].map((li) => {
        const swatch = getComputedStyle(li.querySelector(".swatch"));
        const colour = swatch.backgroundColor === "rgba(0, 0, 0, 0)" ? swatch.borderTopColor : swatch.backgroundColor;
        return {label: li.innerText.trim(), colour, visible: li.offsetParent !== null}; })""")
    assert [entry["label"] for entry in entries] == [entry.label for entry in LEGEND]
    assert all(entry["visible"] for entry in entries)
    assert [entry["colour"] for entry in entries] == [f"rgb({r}, {g}, {b})" for r, g, b in (e.colour for e in LEGEND)]
    font_px = page.evaluate("parseFloat(getComputedStyle(document.querySelector('.endoscan-legend li')).fontSize)")
    assert font_px >= 14
    # The legend's colours are the scene's: each drawn thing in the colour its entry shows.
    drawn = {
        "Tube": scene.tube.color,
        "Tip": scene.tip.color,
        "Planned path": scene.plan.colors,
        "Measured path": scene.trail.colors,
        "Linear workspace": scene.linear_workspace.colors,
        "Reachable workspace": scene.reachable_workspace.colors,
        "Laser target": scene.target.colors,
        "Ablation mark": scene.marks.colors,
    }
    for entry in LEGEND:
        (colour,) = (value for name, value in drawn.items() if entry.label.startswith(name))
        colours = np.asarray(colour).reshape(-1, 3)
        assert len(colours) and np.all(colours == entry.colour), entry
    page.context.close()


def test_the_camera_is_framed_on_the_tip_then_on_each_new_scan(browser: Browser, scene: TipScene) -> None:
    page = _open(browser, scene)
    tip_mm = scene.surface_points_mm(np.array(START_TIP_UM))
    wait_until(lambda: _framed_on(scene, tip_mm), CAMERA_WAIT_S, "the camera looking at the tip")
    (camera,) = scene.client_cameras()
    # Far enough for the linear workspace around the tip to be in view.
    distance_mm = float(np.linalg.norm(np.subtract(camera.position, camera.look_at)))
    assert distance_mm * math.tan(VIEW_FOV_RAD / 2.0) >= scene.config.workspace.half_width_x_um / 1000.0

    # A scan starts elsewhere in the workspace: the camera moves onto it, the tip at the scan's start.
    plan_um = _spiral_um(SCAN_CENTRE_UM, SCAN_RADIUS_UM)
    scene.update_from([telemetry("scanning", 12, tuple(plan_um[0]))])
    scene.set_plan(plan_um)
    scan_centre_mm = scene.surface_points_mm(np.array(SCAN_CENTRE_UM))
    wait_until(lambda: _framed_on(scene, scan_centre_mm), CAMERA_WAIT_S, "the camera looking at the new scan")
    (camera,) = scene.client_cameras()
    tip_mm = scene.surface_points_mm(np.asarray(scene.tip_um))
    assert np.linalg.norm(np.asarray(camera.look_at) - tip_mm) <= SCAN_RADIUS_UM / 1000.0 + FRAMED_WITHIN_MM
    distance_mm = float(np.linalg.norm(np.subtract(camera.position, camera.look_at)))
    assert distance_mm * math.tan(VIEW_FOV_RAD / 2.0) >= SCAN_RADIUS_UM / 1000.0  # the whole scan fits
    scene.update_from([telemetry("scanning", 12, (float(x), float(y))) for x, y in plan_um[:900:4]])
    _screenshot(page, "scene3d")

    # The surgeon pans away (two fingers would; here the right mouse button); one tap frames the scan again.
    box = page.locator("canvas").first.bounding_box()
    assert box is not None
    page.mouse.move(box["x"] + box["width"] * 0.4, box["y"] + box["height"] * 0.6)
    page.mouse.down(button="right")
    page.mouse.move(box["x"] + box["width"] * 0.1, box["y"] + box["height"] * 0.9, steps=8)
    page.mouse.up(button="right")
    wait_until(lambda: not _framed_on(scene, scan_centre_mm), CAMERA_WAIT_S, "the camera panned off the scan")
    page.get_by_role("button", name=FRAME_BUTTON_LABEL).tap()
    wait_until(lambda: _framed_on(scene, scan_centre_mm), CAMERA_WAIT_S, "the camera framed on the scan again")
    page.context.close()


def test_on_a_phone_the_legend_opens_from_the_bottom_sheet_without_developer_controls(
    browser: Browser, scene: TipScene
) -> None:
    """viser lays its panel out as a bottom sheet on a narrow screen (a supervisor's phone): the same page rules."""
    context = tablet(browser, PHONE, mobile=True)
    context.set_default_timeout(SLOW_PAGE_WAIT_MS)
    page = context.new_page()
    page.goto(scene.url)
    title = page.get_by_text(PANEL_TITLE).first
    title.wait_for(state="visible")
    if not page.locator(".endoscan-legend li").first.is_visible():
        title.click()
    page.locator(".endoscan-legend li").last.wait_for(state="visible")
    text = _visible_text(page)
    assert not [word for word in DEVELOPER_TEXT if word in text], text
    assert all(entry.label in text for entry in LEGEND)
    buttons = [b for b in _visible_buttons(page) if "Notification" not in b["html"]]  # the software-WebGL note
    assert buttons and [b for b in buttons if min(b["width"], b["height"]) < MIN_TOUCH_PX - 0.5] == [], buttons
    _screenshot(page, "scene3d_phone")
    context.close()
