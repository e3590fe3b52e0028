"""The WebSocket endpoints: /ws/state, /ws/telemetry, /ws/images (see server.streams for what each carries).

Authentication: an Authorization header, or (browsers cannot set headers on a WebSocket) a ticket for the stream's
path from POST /api/tickets as ?ticket= (server.tickets); a ?token= is refused like on REST. A refused connection
is accepted and closed at once with the reason and a code a script can act on (a refused handshake reaches it only
as 1006): 4401 no valid credentials, 4400 a token in the URL, 4429 locked out after too many failures (retry
later). Client -> server messages are JSON
text: {"type": "subscribe", "frame_hz": 15, "tiles": true, "telemetry_hz": 30} sets the client's own decimation
(any subset of the fields; answered {"type": "subscribed", ...}), {"type": "ping"} is answered {"type": "pong"}.
Anything else gets {"type": "error", "reason": ...} and the stream goes on. server.ws_messages has every
message's model.
"""

from __future__ import annotations

import asyncio
import json
import logging

from fastapi import APIRouter, WebSocket
from pydantic import ValidationError

from engine.config import validation_error_line
from server.guard import ApiError, CommandGuard, Credentials
from server.messages import to_json
from server.streams import Channel, Outbox, StreamClient, new_client
from server.ws_messages import SubscribeMessage

log = logging.getLogger(__name__)

UNAUTHENTICATED_CLOSE_CODE = 4401
CLOSE_CODES = {400: 4400, 401: UNAUTHENTICATED_CLOSE_CODE, 429: 4429}
"""The close code of each refusal: 4000 + the HTTP status REST would answer."""


def _reply(client: StreamClient, text: str) -> str:
    """The answer to one client message."""
    try:
        message = json.loads(text)
    except json.JSONDecodeError as error:
        return to_json({"type": "error", "reason": f"not JSON: {error}"})
    if not isinstance(message, dict) or not isinstance(message.get("type"), str):
        return to_json({"type": "error", "reason": 'a message is a JSON object with a "type" string'})
    if message["type"] == "ping":
        return to_json({"type": "pong"})
    if message["type"] != "subscribe":
        return to_json({"type": "error", "reason": f"unknown message type {message['type']!r}; known: subscribe, ping"})
    try:
        subscribe = SubscribeMessage.model_validate(message)
    except ValidationError as error:
        return to_json({"type": "error", "reason": f"subscribe: {validation_error_line(error)}"})
    if subscribe.frame_hz is not None:
        client.frame_hz = subscribe.frame_hz
    if subscribe.tiles is not None:
        client.tiles = subscribe.tiles
    if subscribe.telemetry_hz is not None:
        client.telemetry_hz = subscribe.telemetry_hz
    return to_json({"type": "subscribed", **client.subscription()})


async def _send(websocket: WebSocket, outbox: Outbox) -> None:
    while True:
        for message in await outbox.take():
            if isinstance(message, bytes):
                await websocket.send_bytes(message)
            else:
                await websocket.send_text(message)


async def _receive(websocket: WebSocket, client: StreamClient) -> None:
    while True:
        message = await websocket.receive()
        if message["type"] == "websocket.disconnect":
            return
        text = message.get("text")
        if text is None:
            client.outbox.put(
                to_json({"type": "error", "reason": "binary messages are not understood: send JSON text"})
            )
        else:
            client.outbox.put(_reply(client, text))


def build_router(guard: CommandGuard) -> APIRouter:
    runtime = guard.runtime
    router = APIRouter()

    async def serve(websocket: WebSocket, channel: Channel) -> None:
        try:
            principal = guard.identify(Credentials.of(websocket))
        except ApiError as refused:
            await websocket.accept()
            await websocket.send_text(to_json({"type": "error", "error": refused.error, "reason": refused.reason}))
            # A close reason is at most 123 bytes: the code and the error name; the sentence is in the message.
            await websocket.close(
                code=CLOSE_CODES.get(refused.status, UNAUTHENTICATED_CLOSE_CODE), reason=refused.error
            )
            return
        await websocket.accept()
        hub = runtime.hub
        client = new_client(principal, channel)
        if channel is Channel.state:
            client.outbox.put(
                to_json(
                    {
                        "type": "hello",
                        "session": runtime.session_document(principal),
                        "state": runtime.state_document(),
                        "lease": runtime.lease.state.as_dict(),
                    }
                )
            )
        hub.add(client)
        tasks = [asyncio.create_task(_send(websocket, client.outbox)), asyncio.create_task(_receive(websocket, client))]
        try:
            done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for task in done:
                if not task.cancelled() and task.exception() is not None:
                    log.debug("%s stream of %s ended: %r", channel.value, principal.name, task.exception())
        finally:
            hub.remove(client)
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    @router.websocket("/ws/state")
    async def state_stream(websocket: WebSocket) -> None:
        await serve(websocket, Channel.state)

    @router.websocket("/ws/telemetry")
    async def telemetry_stream(websocket: WebSocket) -> None:
        await serve(websocket, Channel.telemetry)

    @router.websocket("/ws/images")
    async def image_stream(websocket: WebSocket) -> None:
        await serve(websocket, Channel.images)

    return router
