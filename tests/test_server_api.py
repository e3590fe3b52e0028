"""The console server's REST API against a real `endoscan serve` on loopback (tests/server_harness.py): a harness
automates a whole scan and downloads its results; roles, the lease and tokens are enforced; bad bodies get 422
naming the field; engine refusals are 409 with the engine's reason; every command is audited."""

from __future__ import annotations

import csv
import io
import json
import re
import time

import cv2
import httpx
import numpy as np
import pytest
import tifffile

from server_harness import (
    ENGINE_FAILURES,
    SMALL_SPIRAL,
    alice,
    bring_to_ready,
    command,
    scan_completed,
    server_calibration_dir,
    state,
    token_server,
    wait_for,
)

__all__ = ["alice", "server_calibration_dir", "token_server"]  # fixtures used through token_server


def test_a_harness_plans_starts_and_completes_a_scan_and_downloads_its_results(alice):
    planned = alice.post("/api/plans", json=SMALL_SPIRAL)
    assert planned.status_code == 200
    estimate = planned.json()["estimate"]
    assert 0.5 < estimate["duration_s"] < 2.0 and estimate["area_mm2"] > 0.1
    assert 2 <= len(planned.json()["outline_um"]) <= 400

    scan = scan_completed(alice, SMALL_SPIRAL)
    scan_id = scan["scan_id"]
    # How many frames a live scan gets is the engine's business (on a loaded machine it loses many); the server
    # must report and export what there is.
    assert scan["frames"] > 0 and scan["coverage_mm2"] > 0
    assert set(scan["results"]) == {"mosaic.png", "mosaic.ome.tif", "trajectory.csv", "events.jsonl", "summary.json"}

    png = alice.get(f"/api/scans/{scan_id}/mosaic.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    mosaic = cv2.imdecode(np.frombuffer(png.content, np.uint8), cv2.IMREAD_UNCHANGED)
    # A 400 um spiral (pitch 160 um) through a 240 um field of view, at 1.2 um per pixel: its last turn reaches
    # the 200 um radius on one side only, so the mosaic spans 2 (200 - 160) + 240 = 320 um to 640 um (267-533 px).
    assert mosaic.ndim == 2 and all(190 < side < 560 for side in mosaic.shape), mosaic.shape
    assert (mosaic > 0).mean() > 0.2

    tiff = tifffile.TiffFile(io.BytesIO(alice.get(f"/api/scans/{scan_id}/mosaic.ome.tif").content))
    size_um = float(re.search(r'PhysicalSizeX="([0-9.]+)"', tiff.ome_metadata).group(1))
    assert size_um == pytest.approx(1.2) and tiff.asarray().shape == mosaic.shape
    summary = alice.get(f"/api/scans/{scan_id}/summary.json").json()
    final = alice.get(f"/api/scans/{scan_id}").json()  # after the final write (a frame may land after the end)
    assert summary["status"] == "completed" and summary["frames"] == final["frames"] and not summary["partial"]

    rows = list(csv.DictReader(io.StringIO(alice.get(f"/api/scans/{scan_id}/trajectory.csv").text)))
    assert len(rows) > 500 and {"planned_x_um", "measured_x_um", "estimated_x_um"} <= set(rows[0])

    events = [json.loads(line) for line in alice.get(f"/api/scans/{scan_id}/events.jsonl").text.splitlines()]
    assert events[0]["code"] == "scan.started" and events[0]["details"]["scan_id"] == scan_id
    assert events[-1]["code"] == "scan.completed" and events[-1]["details"]["scan_id"] == scan_id
    assert alice.get(f"/api/events?scan_id={scan_id}").json() == events

    listed = {entry["scan_id"]: entry for entry in alice.get("/api/scans").json()}
    assert listed[scan_id]["status"] == "completed" and not listed[scan_id]["partial"]
    audit = alice.get(f"/api/audit?scan_id={scan_id}&user=alice").json()
    assert {"command": "scans", "outcome": "accepted"}.items() <= audit[0].items()
    print("engine failures retried:", ENGINE_FAILURES)


def test_the_calibration_routines_run_through_the_api_and_report_their_outcome(alice):
    """The server starts each routine and relays its outcome; whether a live phi fit is accepted on a loaded
    machine is the engine's business (it refuses scans that disagree), so either outcome is reported."""
    outcomes = {}
    for routine, lifted in (("background", True), ("phi", False)):
        for _ in range(3):
            since = time.time()
            command(alice, "/api/sim/probe", {"lifted": lifted})
            command(alice, f"/api/calibration/{routine}")
            wait_for(alice, lambda s: s["state"]["current"] != "calibrating", 60.0, routine)
            events = alice.get(f"/api/events?since_s={since}").json()
            reports = [event["code"] for event in events if event["kind"] == "calibration"]
            if reports:
                outcomes[routine] = reports[0]
                break
            ENGINE_FAILURES.append(f"{routine} calibration: {[event['message'] for event in events][-3:]}")
            bring_to_ready(alice)
        command(alice, "/api/sim/probe", {"lifted": False})
    assert outcomes["background"] == "calibration.background_captured"
    assert outcomes["phi"] in ("calibration.phi_calibrated", "calibration.phi_rejected")
    calibration = state(alice)["calibration"]
    assert calibration["background"] and calibration["phi"]  # a refused fit keeps the loaded calibration
    audit = alice.get(f"/api/audit?user=alice&since_s={since}").json()
    assert ("calibration/phi", "accepted") in [(entry["command"], entry["outcome"]) for entry in audit]


def test_observers_are_read_only_but_may_press_estop(token_server, alice):
    with token_server.client("eve") as eve:
        session = eve.get("/api/session").json()
        assert session["user"] == {"name": "eve", "role": "observer"} and not session["can_control"]
        assert session["lease"]["holder"] == "alice"
        refused = eve.post("/api/lease/take")
        assert refused.status_code == 403 and refused.json()["detail"]["error"] == "forbidden_role"
        home = eve.post("/api/instrument/home")
        assert home.status_code == 403 and "read-only" in home.json()["detail"]["reason"]
        assert eve.get("/api/state").status_code == 200
        assert eve.post("/api/estop").status_code == 200
    assert state(alice)["state"]["current"] == "estop"
    bring_to_ready(alice)


def test_commands_without_the_lease_are_refused_naming_its_holder(token_server, alice):
    since = time.time()
    with token_server.client("bot") as bot:
        taken = bot.post("/api/lease/take")
        assert taken.status_code == 409 and "alice (surgeon)" in taken.json()["detail"]["reason"]
        scan = bot.post("/api/scans", json=SMALL_SPIRAL)
        assert scan.status_code == 403
        detail = scan.json()["detail"]
        assert detail["error"] == "no_lease" and "alice" in detail["reason"]
        assert detail["lease"]["holder"] == "alice"
    audit = alice.get(f"/api/audit?user=bot&since_s={since}").json()
    assert [(entry["command"], entry["outcome"]) for entry in audit] == [
        ("lease/take", "refused"),
        ("scans", "forbidden"),
    ]


def test_a_surgeon_may_take_the_lease_over(token_server, alice):
    with token_server.client("bob") as bob:
        assert bob.post("/api/lease/take").status_code == 409
        taken = bob.post("/api/lease/take", json={"force": True})
        assert taken.status_code == 200 and taken.json()["holder"] == "bob"
        assert alice.post("/api/instrument/home").status_code == 403
        command(bob, "/api/lease/release")


def test_firing_needs_a_role_that_may_fire(token_server):
    with token_server.client("bot") as bot:
        command(bot, "/api/lease/take")
        fire = bot.post("/api/laser/fire")
        assert fire.status_code == 403 and fire.json()["detail"]["error"] == "forbidden_fire"
        command(bot, "/api/lease/release")
    with token_server.client("robo") as robo:
        command(robo, "/api/lease/take")
        fire = robo.post("/api/laser/fire")
        # May fire, but the engine refuses: nothing is armed.
        assert fire.status_code == 409 and "fire_laser refused in" in fire.json()["detail"]["reason"]
        command(robo, "/api/lease/release")


def test_requests_without_a_valid_token_are_401(token_server):
    with token_server.client() as nobody:
        assert nobody.get("/api/state").status_code == 401
        assert nobody.post("/api/estop").status_code == 401
    with token_server.client() as forger:
        forger.headers["Authorization"] = "Bearer not-a-token"
        response = forger.get("/api/session")
        assert response.status_code == 401 and response.json()["detail"]["reason"] == "unknown token"


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"pattern": "spiral", "diameter_um": "wide"}, "diameter_um"),
        ({"pattern": "spiral", "diametre_um": 400}, "diametre_um"),
        ({"pattern": "helix", "diameter_um": 400}, "pattern"),
        ({"pattern": "spiral", "diameter_um": 400, "centre_um": [0]}, "centre_um"),
    ],
)
def test_malformed_plan_bodies_get_422_naming_the_field(alice, body, field):
    response = alice.post("/api/plans", json=body)
    assert response.status_code == 422
    assert any(field in error["loc"] for error in response.json()["detail"]), response.json()


@pytest.mark.parametrize(
    ("body", "field", "limit"),
    [
        ({"pattern": "spiral", "diameter_um": -5}, "diameter_um", "greater than 0"),
        ({"pattern": "spiral"}, "diameter_um", "required"),
        ({"pattern": "spiral", "diameter_um": 400, "speed_um_s": 9000}, "speed_um_s", "5000"),
        ({"pattern": "spiral", "diameter_um": 3000, "centre_um": [800, 0]}, "diameter_um", "|x| <= 1850 um"),
        (
            {"pattern": "raster", "width_um": 600, "height_um": 600, "centre_um": [0, 1700]},
            "height_um",
            "|y| <= 1850 um",
        ),
    ],
)
def test_plans_beyond_the_instruments_limits_get_422_naming_field_and_limit(alice, body, field, limit):
    response = alice.post("/api/plans", json=body)
    assert response.status_code == 422
    detail = response.json()["detail"]
    assert detail["error"] == "invalid_plan" and detail["field"] == field and limit in detail["reason"]


@pytest.mark.parametrize(
    ("path", "body", "field"),
    [
        ("/api/laser/target", {"x_um": "left", "y_um": 0}, "x_um"),
        ("/api/laser/target", {"x_um": True, "y_um": 0}, "x_um"),
        ("/api/laser/target", {"x_um": 1e308, "y_um": -1e308}, "x_um"),
        ("/api/plans", {"pattern": "spiral", "diameter_um": True}, "diameter_um"),
        ("/api/plans", {"pattern": "spiral", "diameter_um": "1100"}, "diameter_um"),
        ("/api/plans", {"pattern": "spiral", "diameter_um": 400, "centre_um": [0, "1"]}, "centre_um"),
        ("/api/sim/probe", {"lifted": "maybe"}, "lifted"),
        ("/api/scans", {"plan_id": 12}, "plan_id"),
    ],
)
def test_other_bad_bodies_get_422_naming_the_field(alice, path, body, field):
    since = time.time()
    response = alice.post(path, json=body)
    assert response.status_code == 422
    assert any(field in error["loc"] for error in response.json()["detail"]), response.json()
    audit = alice.get(f"/api/audit?since_s={since}").json()
    assert [(entry["command"], entry["outcome"], entry["body"]) for entry in audit] == [
        (path.removeprefix("/api/"), "invalid", body)
    ]


def test_a_laser_target_beyond_the_fibres_reach_gets_422_naming_the_workspace(alice):
    bring_to_ready(alice)
    response = alice.post("/api/laser/target", json={"x_um": 6000.0, "y_um": 0.0})
    assert response.status_code == 422, response.json()
    detail = response.json()["detail"]
    assert detail["error"] == "target_out_of_reach"
    assert "out of the laser's reach" in detail["reason"] and "|x| <= 1850 um" in detail["reason"]


@pytest.mark.parametrize(
    ("url", "parameter"),
    [
        ("/api/scans/99999999999999999999999", "scan_id"),
        ("/api/scans/0/summary.json", "scan_id"),
        ("/api/audit?scan_id=-3117903009526385305714688", "scan_id"),
        ("/api/events?since_s=inf", "since_s"),
        ("/api/events?until_s=1e300", "until_s"),
        ("/api/scans?limit=0", "limit"),
    ],
)
def test_ids_and_times_beyond_what_the_records_hold_get_422_naming_the_parameter(alice, url, parameter):
    response = alice.get(url)
    assert response.status_code == 422, response.text
    assert [issue["loc"][-1] for issue in response.json()["detail"]] == [parameter]


def test_a_body_that_is_not_utf8_gets_422_and_is_audited(alice):
    since = time.time()
    response = alice.post("/api/plans", content=b"\xff\xfe{", headers={"content-type": "application/json"})
    assert response.status_code == 422, response.text
    assert response.json()["detail"][0]["type"] == "json_invalid"
    audit = alice.get(f"/api/audit?since_s={since}").json()
    assert [(entry["command"], entry["outcome"], entry["body"]) for entry in audit] == [("plans", "invalid", None)]


def test_engine_refusals_are_409_with_the_engines_reason(alice):
    response = alice.post("/api/scans/current/pause")
    assert response.status_code == 409
    detail = response.json()["detail"]
    assert detail["state"] == "ready" and detail["reason"].startswith("pause refused in ready: valid only in")
    unknown = alice.post("/api/scans", json={"plan_id": "p999999"})
    assert unknown.status_code == 404 and unknown.json()["detail"]["error"] == "unknown_plan"


def test_the_openapi_schema_documents_the_api(token_server):
    with token_server.client("eve") as eve:
        paths = eve.get("/openapi.json").json()["paths"]
    for path in (
        "/api/plans",
        "/api/scans",
        "/api/scans/{scan_id}/mosaic.png",
        "/api/laser/{action}",
        "/api/lease/take",
        "/api/sim/probe",
        "/api/events",
        "/api/audit",
    ):
        assert path in paths


def test_the_3d_view_is_linked_and_served_on_loopback(token_server):
    with token_server.client("eve") as eve:
        url = eve.get("/api/viewer").json()["url"]
    assert url.startswith("http://127.0.0.1:")
    assert httpx.get(url, timeout=10.0).status_code == 200


def test_the_web_console_is_served_at_the_root_and_for_observers(token_server):
    with token_server.client() as browser:
        for path in ("/", "/observer"):
            page = browser.get(path)
            assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert browser.get("/static/js/main.js").status_code == 200


def test_a_laser_target_off_the_imaged_tissue_gets_422_and_the_state_keeps_the_placed_one(alice):
    """A target only on imaged mosaic: beside the scanned disc is refused with its reason and sets nothing; one on
    the disc is held by the engine with its scan, which the state document gives back (a reloaded console shows it)."""
    scan_id = scan_completed(alice, SMALL_SPIRAL)["scan_id"]
    beside = alice.post("/api/laser/target", json={"x_um": 700.0, "y_um": 0.0, "scan_id": scan_id})
    assert beside.status_code == 422, beside.json()
    detail = beside.json()["detail"]
    assert detail["error"] == "target_not_imaged"
    assert f"nothing was imaged at (700, 0) um of scan {scan_id}'s mosaic" in detail["reason"]
    assert state(alice)["laser_target"] is None or state(alice)["laser_target"]["scan_id"] != scan_id
    # On the disc: a starved machine's mosaic may have holes, so the first of a few points near its centre that was
    # imaged is the target.
    on_disc = [(x_um, y_um) for x_um in (10.0, -60.0, 80.0) for y_um in (-5.0, 70.0, -90.0)]
    placed = next(
        (x_um, y_um)
        for x_um, y_um in on_disc
        if alice.post("/api/laser/target", json={"x_um": x_um, "y_um": y_um, "scan_id": scan_id}).status_code == 200
    )
    assert state(alice)["laser_target"] == {"target_um": list(placed), "scan_id": scan_id}
