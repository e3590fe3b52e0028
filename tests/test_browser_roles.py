"""The console with authentication: what each role is offered, who holds control, and a missing token, in a real
Chromium against a real `endoscan serve` with tokens (no scanning needed, so no calibration).
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from playwright.sync_api import Browser, Page, expect

from browser_support import browser, screenshot, tablet
from server_harness import ServerHandle, running_server

__all__ = ["browser"]  # a fixture, used by name

USERS = {"sue": "surgeon", "otto": ("automation", False), "olga": "observer"}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerHandle]:
    with running_server(tmp_path_factory.mktemp("browser-roles"), tokens=USERS) as handle:
        yield handle


@pytest.fixture
def open_as(browser: Browser, server: ServerHandle) -> Iterator:
    """open_as(user, path="/") -> a live page signed in with the user's token (None: no token)."""
    contexts = []

    def open_page(user: str | None, path: str = "/") -> Page:
        context = tablet(browser)
        contexts.append(context)
        page = context.new_page()
        fragment = f"#token={server.tokens[user]}" if user else ""
        page.goto(f"{server.url}{path}{fragment}")
        if user:
            page.wait_for_selector('#link-box[data-link="live"]', timeout=15_000)
        return page

    yield open_page
    for context in contexts:
        context.close()


def test_an_observer_token_gets_the_view_only_console(open_as) -> None:
    page = open_as("olga")
    page.wait_for_selector("#observer-note")
    expect(page.locator("#mode-tag")).to_have_text("VIEW ONLY")
    expect(page.locator('#tabs button[data-tab="laser"]')).to_be_hidden()
    expect(page.locator('#tabs button[data-tab="calibrate"]')).to_be_hidden()
    expect(page.locator("#lease-action")).to_be_hidden()
    expect(page.locator("#transport button")).to_have_count(0)
    screenshot(page, "20_role_observer")


def test_automation_without_fire_may_control_but_is_offered_no_laser(open_as, server: ServerHandle) -> None:
    page = open_as("otto")
    page.wait_for_selector("#lease-action", state="visible")
    expect(page.locator('#tabs button[data-tab="laser"]')).to_be_hidden()
    expect(page.locator('#tabs button[data-tab="calibrate"]')).to_be_visible()
    page.tap("#lease-action")
    page.wait_for_selector("#lease-box.mine")
    expect(page.locator("#lease-holder")).to_contain_text("otto")
    page.wait_for_selector("#action-connect:enabled")
    screenshot(page, "21_role_automation")
    page.tap("#lease-action")
    page.wait_for_selector("#lease-box:not(.mine)")


def test_a_surgeon_sees_who_else_holds_control_and_cannot_command_meanwhile(open_as, server: ServerHandle) -> None:
    page = open_as("sue")
    expect(page.locator('#tabs button[data-tab="laser"]')).to_be_visible()
    with server.client("otto") as otto:
        assert otto.post("/api/lease/take").status_code == 200
        try:
            expect(page.locator("#lease-holder")).to_contain_text("otto")
            expect(page.locator("#lease-box.other")).to_have_count(1)
            expect(page.locator("#lease-action")).to_be_hidden()
            expect(page.locator("#transport-take")).to_have_text("Control held by otto")
            expect(page.locator("#transport-take")).to_be_disabled()
            expect(page.locator("#action-connect:enabled")).to_have_count(0)
            screenshot(page, "22_role_surgeon_lease_elsewhere")
        finally:
            assert otto.post("/api/lease/release").status_code == 200
    page.wait_for_selector("#lease-action", state="visible")
    page.tap("#lease-action")
    page.wait_for_selector("#lease-box.mine")
    page.tap("#lease-action")


def test_without_a_valid_token_the_console_says_how_to_sign_in(open_as) -> None:
    page = open_as(None)
    expect(page.locator("#banner")).to_contain_text("Not signed in", timeout=10_000)
    expect(page.locator("#banner")).to_contain_text("#token=")
    expect(page.locator("#link-box")).to_have_attribute("data-link", "down")
    screenshot(page, "23_no_token")
