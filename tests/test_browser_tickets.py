"""The console keeps its token out of every URL it opens, in a real Chromium against a real `endoscan serve` with
tokens: REST requests carry it in their Authorization header, the three streams and a result download a ticket
(POST /api/tickets), and the token is taken out of the address bar once read. Calibrated, for the one scan whose
result is downloaded.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Browser

from browser_support import browser, screenshot, tablet
from server_harness import SMALL_SPIRAL, ServerHandle, running_server, scan_completed, server_calibration_dir

__all__ = ["browser", "server_calibration_dir"]  # fixtures, used by name


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, server_calibration_dir: Path) -> Iterator[ServerHandle]:
    base = tmp_path_factory.mktemp("browser-tickets")
    calibration = shutil.copytree(server_calibration_dir, base / "calibration")
    with running_server(base, tokens={"sue": "surgeon"}, calibration_dir=calibration) as handle:
        yield handle


def test_the_token_stays_out_of_every_url_the_console_opens(browser: Browser, server: ServerHandle) -> None:
    """The page's REST requests carry the token in their header; its three streams and a result download carry a
    ticket; no URL the browser requests (or keeps in its address bar) holds the token."""
    with server.client("sue") as sue:
        scan_id = scan_completed(sue, SMALL_SPIRAL)["scan_id"]
        sue.post("/api/lease/release")
    token = server.tokens["sue"]
    context = tablet(browser)
    try:
        page = context.new_page()
        urls: list[str] = []
        sockets: list[str] = []
        page.on("request", lambda request: urls.append(request.url))
        page.on("websocket", lambda socket: sockets.append(socket.url))
        page.goto(f"{server.url}/#token={token}")
        page.wait_for_selector('#link-box[data-link="live"]', timeout=15_000)
        assert token not in page.url
        page.tap('#tabs button[data-tab="history"]')
        item = page.locator(f'#scan-list .scan-item[data-scan-id="{scan_id}"]')
        with page.expect_download() as saving:
            item.locator('button[data-download="mosaic.png"]').tap()
        download = saving.value
        assert Path(download.path()).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"/api/scans/{scan_id}/mosaic.png?ticket=" in download.url, download.url
        urls.append(download.url)
        assert sorted(socket.split("?")[0].rsplit("/", 1)[1] for socket in sockets[:3]) == [
            "images",
            "state",
            "telemetry",
        ]
        assert all("ticket=" in socket for socket in sockets), sockets
        assert not [url for url in urls + sockets if token in url]
        screenshot(page, "24_ticketed_download")
    finally:
        context.close()
