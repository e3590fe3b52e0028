"""The console server's contracts: the OpenAPI schema documents every field of every response and the refusals
of every command, and what a real server sends (REST responses, errors, result files, WebSocket messages) fits
its model with no field the model leaves out (tests/server_harness.py runs the server)."""

from __future__ import annotations

import json
import time
from typing import Any

import pytest
from pydantic import BaseModel
from websockets.sync.client import connect

from endoscan.openapi_types import openapi_schema
from server import api_responses as api
from server import ws_messages as ws
from server.messages import unpack
from server_harness import SMALL_SPIRAL, alice, command, scan_completed, server_calibration_dir, token_server

__all__ = ["alice", "server_calibration_dir", "token_server"]

REF_PREFIX = "#/components/schemas/"
ANY_VALUE_FIELDS = {("AuditRow", "body"), ("ValidationIssue", "input")}
"""Fields that hold whatever JSON was sent (a request body as received): the only schemas without a type."""
FREE_FORM_FIELDS = {"details", "ctx"}
"""Objects with keys of their own: an event's details (its code says which), a validation error's context."""
COMMAND_REFUSALS = ("401", "403", "409", "422")


@pytest.fixture(scope="module")
def schema() -> dict[str, Any]:
    return openapi_schema()


def resolve(schema: dict[str, Any], components: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in schema:
        schema = components[schema["$ref"].removeprefix(REF_PREFIX)]
    return schema


def has_properties(schema: dict[str, Any], components: dict[str, Any]) -> bool:
    schema = resolve(schema, components)
    if schema.get("type") == "array":
        return has_properties(schema["items"], components)
    return bool(schema.get("properties"))


def undeclared(value: Any, schema: dict[str, Any], components: dict[str, Any], where: str = "$") -> list[str]:
    """The fields of value (JSON) that its schema does not declare, as paths; [] when everything is declared."""
    schema = resolve(schema, components)
    options = schema.get("anyOf") or schema.get("oneOf")
    if options is not None:
        if value is None:
            return []
        return min(
            (undeclared(value, option, components, where) for option in options if option.get("type") != "null"),
            key=len,
        )
    if isinstance(value, dict):
        properties = schema.get("properties")
        if properties is None:
            return []
        found = [f"{where}.{key}" for key in value if key not in properties]
        for key, item in value.items():
            if key in properties:
                found += undeclared(item, properties[key], components, f"{where}.{key}")
        return found
    if isinstance(value, list):
        items = schema.get("prefixItems") or [schema.get("items", {})] * len(value)
        return [
            path
            for index, (item, item_schema) in enumerate(zip(value, items))
            for path in undeclared(item, item_schema, components, f"{where}[{index}]")
        ]
    return []


def check(value: Any, model: type[BaseModel], components: dict[str, Any]) -> None:
    """value validates against model, and every field of it is one the model declares."""
    model.model_validate(value)
    missing = undeclared(value, {"$ref": REF_PREFIX + model.__name__}, components)
    assert not missing, f"{model.__name__} does not declare {missing}"


# ------------------------------------------------------------------------------------------------ the schema


def test_every_route_documents_its_response_with_its_fields(schema):
    components = schema["components"]["schemas"]
    for path, operations in schema["paths"].items():
        for method, operation in operations.items():
            content = operation["responses"]["200"]["content"]
            assert content, f"{method} {path}: no response content"
            for media_type, body in content.items():
                response = resolve(body["schema"], components)
                if media_type == "application/json":
                    assert has_properties(response, components), f"{method} {path}: a bare schema {response}"
                else:
                    assert response == {"type": "string", "format": "binary"}, f"{method} {path} {media_type}"


def test_every_route_documents_its_refusals_with_their_body(schema):
    components = schema["components"]["schemas"]
    for path, operations in schema["paths"].items():
        for method, operation in operations.items():
            responses = operation["responses"]
            assert "401" in responses, f"{method} {path}: 401 undocumented"
            if method == "post":
                assert "500" in responses, f"{method} {path}: 500 undocumented"
            for status, response in responses.items():
                if status == "200":
                    continue
                error = response["content"]["application/json"]["schema"]
                assert has_properties(error, components), f"{method} {path} {status}: a bare schema"


def test_instrument_commands_document_the_common_refusals(schema):
    for path in (
        "/api/instrument/{action}",
        "/api/scans",
        "/api/scans/current/{action}",
        "/api/laser/{action}",
        "/api/laser/target",
        "/api/calibration/{routine}",
        "/api/sim/probe",
        "/api/lease/take",
    ):
        responses = schema["paths"][path]["post"]["responses"]
        assert set(COMMAND_REFUSALS) <= set(responses), f"{path}: {sorted(responses)}"
        assert responses["422"]["content"]["application/json"]["schema"]["$ref"].endswith("/InvalidRequest")


def test_no_schema_leaves_a_field_undescribed(schema):
    components = schema["components"]["schemas"]
    for name, component in components.items():
        for field, field_schema in component.get("properties", {}).items():
            if (name, field) in ANY_VALUE_FIELDS or field in FREE_FORM_FIELDS:
                continue
            assert set(field_schema) - {"title", "description", "default"}, f"{name}.{field} has no type"
            resolved = resolve(field_schema, components)
            if resolved.get("type") == "object":
                assert resolved.get("properties"), f"{name}.{field} is an object of unknown fields"


def test_the_websocket_messages_are_in_the_components(schema):
    names = schema["x-websocket-messages"]
    assert set(names) <= set(schema["components"]["schemas"])
    assert {"HelloMessage", "EventMessage", "TelemetryMessage", "TileHeader"} <= set(names)


# -------------------------------------------------------------------------------------- what a real server sends


def receive_for(websocket, duration_s: float) -> list:
    messages = []
    deadline = time.monotonic() + duration_s
    while (remaining := deadline - time.monotonic()) > 0:
        try:
            messages.append(websocket.recv(timeout=remaining))
        except TimeoutError:
            break
    return messages


def test_rest_responses_errors_and_result_files_fit_their_models(token_server, alice, schema):
    components = schema["components"]["schemas"]
    check(alice.get("/api/session").json(), api.SessionDocument, components)
    check(alice.get("/api/state").json(), api.StateDocument, components)
    check(command(alice, "/api/lease/take"), api.Lease, components)
    check(command(alice, "/api/instrument/home"), api.CommandAccepted, components)
    check(command(alice, "/api/sim/stage", {"moving": False}), api.SimState, components)
    check(command(alice, "/api/plans", SMALL_SPIRAL), api.PlanDocument, components)
    check(alice.get("/api/viewer").json(), api.ViewerAddress, components)

    scan = scan_completed(alice, SMALL_SPIRAL)
    scan_id = scan["scan_id"]
    check(scan, api.ScanDetail, components)
    for listed in alice.get("/api/scans").json():
        check(listed, api.ScanDocument, components)
    summary = alice.get(f"/api/scans/{scan_id}/summary.json").json()
    check(summary, api.StoredScanSummary, components)
    events_file = alice.get(f"/api/scans/{scan_id}/events.jsonl").text.splitlines()
    assert events_file
    for line in events_file:
        check(json.loads(line), api.StoredEvent, components)
    events = alice.get("/api/events").json()
    assert events
    for event in events:
        check(event, api.StoredEvent, components)
    check(
        command(alice, "/api/laser/target", {"x_um": 0.0, "y_um": 0.0, "scan_id": scan_id}),
        api.CommandAccepted,
        components,
    )

    with token_server.client("eve") as eve, token_server.client("bob") as bob, token_server.client() as nobody:
        refusals = {
            401: nobody.get("/api/state"),
            403: eve.post("/api/instrument/home"),
            409: alice.post("/api/scans/current/pause"),
            422: alice.post("/api/plans", json={"pattern": "spiral", "diameter_um": 9000.0}),
        }
        no_lease = bob.post("/api/instrument/home")
        lease_held = bob.post("/api/lease/take")
        unknown_scan = alice.get("/api/scans/999999")
        malformed = alice.post("/api/plans", json={"pattern": "hexagon"})
    for status, response in refusals.items():
        assert response.status_code == status, response.text
        check(response.json(), api.ErrorResponse, components)
    assert no_lease.status_code == 403 and no_lease.json()["detail"]["lease"]["holder"] == "alice"
    assert lease_held.status_code == 409
    assert unknown_scan.status_code == 404
    for response in (no_lease, lease_held, unknown_scan):
        check(response.json(), api.ErrorResponse, components)
    assert malformed.status_code == 422
    check(malformed.json(), api.InvalidRequest, components)

    for row in alice.get("/api/audit").json():
        check(row, api.AuditRow, components)


def test_websocket_messages_fit_their_models(token_server, alice, schema):
    components = schema["components"]["schemas"]
    alice.post("/api/lease/release")
    with (
        connect(token_server.ws_url("state", "eve")) as state_socket,
        connect(token_server.ws_url("telemetry", "eve")) as telemetry_socket,
        connect(token_server.ws_url("images", "eve"), max_size=None) as image_socket,
    ):
        hello = json.loads(state_socket.recv(timeout=10))
        check(hello, ws.HelloMessage, components)
        telemetry_socket.send(json.dumps({"type": "subscribe", "telemetry_hz": 20}))
        telemetry_socket.send(json.dumps({"type": "ping"}))
        telemetry_socket.send(json.dumps({"type": "hover"}))
        telemetry_messages = [json.loads(text) for text in receive_for(telemetry_socket, 1.0)]
        scan_completed(alice, SMALL_SPIRAL)
        state_messages = [json.loads(text) for text in receive_for(state_socket, 2.0)]
        telemetry_messages += [json.loads(text) for text in receive_for(telemetry_socket, 1.0)]
        images = receive_for(image_socket, 2.0)
    image_messages = [unpack(data)[0] for data in images if isinstance(data, bytes)]
    state_messages += [json.loads(text) for text in images if isinstance(text, str)]

    models: dict[str, type[BaseModel]] = {
        "state": ws.StateMessage,
        "lease": ws.LeaseMessage,
        "event": ws.EventMessage,
        "dropped": ws.DroppedMessage,
        "telemetry": ws.TelemetryMessage,
        "subscribed": ws.SubscribedMessage,
        "pong": ws.PongMessage,
        "error": ws.ErrorMessage,
    }
    for message in state_messages + telemetry_messages:
        check(message, models[message["type"]], components)
    seen = {message["type"] for message in state_messages + telemetry_messages}
    assert {"state", "lease", "event", "telemetry", "subscribed", "pong", "error"} <= seen, seen

    headers: dict[str, type[BaseModel]] = {
        "frame": ws.FrameHeader,
        "tile": ws.TileHeader,
        "mosaic_reset": ws.MosaicResetHeader,
    }
    for header in image_messages:
        check(header, headers[header["kind"]], components)
    assert {"frame", "tile"} <= {header["kind"] for header in image_messages}
