"""The FastAPI application of one running server (its OpenAPI schema at /docs and /openapi.json).

The schema documents every REST response and error (server.api_responses) and, in its components, the WebSocket
messages (server.ws_messages, listed under x-websocket-messages): the web console's types are generated from it."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler, request_validation_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles
from pydantic.json_schema import models_json_schema
from starlette.exceptions import HTTPException as StarletteHTTPException

from server import routes_control, routes_laser, routes_logs, routes_scans, routes_tickets, ws
from server.guard import ApiError, CommandGuard, Credentials, command_name
from server.runtime import ServerRuntime
from server.ws_messages import STREAM_MESSAGES

WEB_DIR = Path(__file__).resolve().parent.parent / "web"
_UNPARSABLE_BODY = "There was an error parsing the body"
"""FastAPI's detail for a request body it could not decode."""


def create_app(runtime: ServerRuntime) -> FastAPI:
    """The app over a started runtime; its streaming pumps run for the app's lifespan."""
    guard = CommandGuard(runtime)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await runtime.hub.start()
        yield
        await runtime.hub.stop()

    app = ConsoleApp(
        title="endoscan console",
        version="0.1.0",
        lifespan=lifespan,
        description="The robotic endomicroscopy scanner's console API. Roles: surgeon, automation, "
        'observer; instrument commands need the control lease. Errors: {"detail": '
        '{"error", "reason"}}; POST /api/sim/* are simulation-only operator actions.',
    )

    @app.exception_handler(ApiError)
    async def api_error(request: Request, error: ApiError):
        return error.response()

    @app.exception_handler(RequestValidationError)
    async def invalid_request(request: Request, error: RequestValidationError):
        if request.method != "GET":
            principal = guard.authenticate(Credentials.of(request))
            first = error.errors()[0] if error.errors() else {}
            where = ".".join(str(part) for part in first.get("loc", ()))
            body = error.body if isinstance(error.body, (dict, list, str, int, float, bool)) else None
            guard.audit(principal, command_name(request), body, 422, f"{where}: {first.get('msg', 'invalid')}")
        return await request_validation_exception_handler(request, error)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, error: StarletteHTTPException):
        # FastAPI answers a body it cannot decode (bytes that are not UTF-8) with an undocumented 400 of its own;
        # it is an invalid body like any other, answered 422 in the documented shape and audited.
        if error.status_code == 400 and str(error.detail).startswith(_UNPARSABLE_BODY):
            issue = {"type": "json_invalid", "loc": ("body",), "msg": "the body is not JSON text (not UTF-8)"}
            return await invalid_request(request, RequestValidationError([{**issue, "input": None}]))
        return await http_exception_handler(request, error)

    for module in (routes_control, routes_scans, routes_laser, routes_logs, routes_tickets, ws):
        app.include_router(module.build_router(guard))

    def console() -> FileResponse:
        index = WEB_DIR / "index.html"
        if not index.is_file():
            raise ApiError(404, "no_console", f"the web console is not installed ({index} is missing)")
        return FileResponse(index)

    app.add_api_route("/", console, methods=["GET"], include_in_schema=False)
    app.add_api_route("/observer", console, methods=["GET"], include_in_schema=False)
    app.mount("/static", StaticFiles(directory=WEB_DIR, check_dir=False), name="static")
    return app


class ConsoleApp(FastAPI):
    """The console's FastAPI app: its schema has the WebSocket messages' models added to its components (OpenAPI has
    no words for WebSocket messages; their names are listed under x-websocket-messages)."""

    def openapi(self) -> dict[str, Any]:
        if self.openapi_schema is None:
            schema = super().openapi()
            _, definitions = models_json_schema(
                [(model, "serialization") for model in STREAM_MESSAGES], ref_template="#/components/schemas/{model}"
            )
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            for name, definition in definitions.get("$defs", {}).items():
                components.setdefault(name, definition)
            schema["x-websocket-messages"] = [model.__name__ for model in STREAM_MESSAGES]
            self.openapi_schema = schema
        return self.openapi_schema
