"""Session, lease, instrument state and commands, calibration, e-stop, the simulation's operator actions and
the 3D view's address."""

from __future__ import annotations

from collections.abc import Callable
from enum import Enum
from typing import Any

from fastapi import APIRouter, Depends, Request
from pydantic import BaseModel

from server.api_models import LeaseRequest, SimProbe, SimStage
from server.api_responses import (
    COMMAND_ERRORS,
    INTERNAL_ERROR,
    LEASE_HELD,
    NOT_FOUND,
    UNAUTHENTICATED,
    CommandAccepted,
    Lease,
    SessionDocument,
    SimState,
    StateDocument,
    ViewerAddress,
)
from server.auth import Principal
from server.guard import ApiError, CommandGuard, source_of
from server.lease import LeaseRefused


class InstrumentAction(str, Enum):
    connect = "connect"
    disconnect = "disconnect"
    power_on = "power_on"
    home = "home"
    power_off = "power_off"
    reset = "reset"


class CalibrationRoutine(str, Enum):
    background = "background"
    phi = "phi"


def build_router(guard: CommandGuard) -> APIRouter:
    runtime = guard.runtime
    router = APIRouter(prefix="/api")
    authenticated = Depends(guard.principal)

    @router.get("/session", tags=["session"], response_model=SessionDocument, responses=UNAUTHENTICATED)
    def get_session(principal: Principal = authenticated) -> dict:
        """Who you are, what your role allows and who holds the control lease."""
        return runtime.session_document(principal)

    def lease_action(request: Request, principal: Principal, body: dict | None, change) -> dict:
        def act() -> dict:
            try:
                change()
            except LeaseRefused as refused:
                raise ApiError(
                    refused.status, refused.error, refused.reason, lease=runtime.lease.state.as_dict()
                ) from None
            return runtime.lease.state.as_dict()

        return guard.run(request, principal, body, act, needs_control=False)

    @router.post("/lease/take", tags=["session"], response_model=Lease, responses=COMMAND_ERRORS)
    def take_lease(request: Request, body: LeaseRequest | None = None, principal: Principal = authenticated) -> dict:
        """Take the control lease (403 for observers; 409 naming the holder if someone else has it; a surgeon may
        take it over with {"force": true})."""
        force = bool(body and body.force)
        return lease_action(request, principal, {"force": force}, lambda: runtime.lease.take(principal, force=force))

    @router.post(
        "/lease/release",
        tags=["session"],
        response_model=Lease,
        responses={**UNAUTHENTICATED, **LEASE_HELD, **INTERNAL_ERROR},
    )
    def release_lease(request: Request, principal: Principal = authenticated) -> dict:
        return lease_action(request, principal, None, lambda: runtime.lease.release(principal))

    @router.get("/state", tags=["instrument"], response_model=StateDocument, responses=UNAUTHENTICATED)
    def get_state(principal: Principal = authenticated) -> dict:
        """Current and desired state, valid commands, devices, calibration, timing, laser and the current scan."""
        return runtime.state_document()

    @router.post("/instrument/{action}", tags=["instrument"], response_model=CommandAccepted, responses=COMMAND_ERRORS)
    def instrument(request: Request, action: InstrumentAction, principal: Principal = authenticated) -> dict:
        """connect, disconnect, power_on (enables and homes), home, power_off, reset (after a fault or e-stop)."""
        engine = runtime.engine
        method = getattr(engine, action.value)
        return guard.run(request, principal, None, lambda: method(source=source_of(principal)))

    @router.post(
        "/estop", tags=["instrument"], response_model=CommandAccepted, responses={**UNAUTHENTICATED, **INTERNAL_ERROR}
    )
    def estop(request: Request, principal: Principal = authenticated) -> dict:
        """Emergency stop: holds the tip and latches the laser off. Any authenticated user, no lease needed."""
        return guard.run(
            request, principal, None, lambda: runtime.engine.estop(source=source_of(principal)), needs_control=False
        )

    @router.post(
        "/calibration/{routine}", tags=["instrument"], response_model=CommandAccepted, responses=COMMAND_ERRORS
    )
    def calibrate(request: Request, routine: CalibrationRoutine, principal: Principal = authenticated) -> dict:
        """Start a routine: background (darkfield: lift the probe first) or phi (keep the specimen still).
        The result appears in /api/state's calibration and in the events."""
        engine = runtime.engine
        start = engine.capture_background if routine is CalibrationRoutine.background else engine.calibrate_phi
        return guard.run(request, principal, None, lambda: start(source=source_of(principal)))

    def sim_operator():
        sim = runtime.session.sim
        if sim is None:
            raise ApiError(
                409,
                "not_simulated",
                "no device of this instrument is simulated: the operator's actions are done by hand",
            )
        return sim.operator

    def operate(
        request: Request,
        principal: Principal,
        body: BaseModel,
        state_key: str,
        value: bool,
        action: Callable[[Any], None],
    ) -> dict:
        """Run one of the simulated operator's actions under the guard and note its outcome in the sim state."""

        def act() -> dict:
            action(sim_operator())
            runtime.sim_state[state_key] = value
            return dict(runtime.sim_state)

        return guard.run(request, principal, body.model_dump(), act)

    @router.post("/sim/probe", tags=["simulation"], response_model=SimState, responses=COMMAND_ERRORS)
    def sim_probe(request: Request, body: SimProbe, principal: Principal = authenticated) -> dict:
        """SIMULATION ONLY: the operator lifts the probe off the tissue (or lowers it back), as for the darkfield."""
        return operate(
            request,
            principal,
            body,
            "probe_lifted",
            body.lifted,
            lambda operator: operator.lift_probe() if body.lifted else operator.lower_probe(),
        )

    @router.post("/sim/stage", tags=["simulation"], response_model=SimState, responses=COMMAND_ERRORS)
    def sim_stage(request: Request, body: SimStage, principal: Principal = authenticated) -> dict:
        """SIMULATION ONLY: start or stop the specimen stage's random motion (configured in the simulation)."""
        return operate(
            request,
            principal,
            body,
            "stage_moving",
            body.moving,
            lambda operator: operator.start_stage() if body.moving else operator.stop_stage(),
        )

    @router.get("/viewer", tags=["session"], response_model=ViewerAddress, responses={**UNAUTHENTICATED, **NOT_FOUND})
    def viewer(principal: Principal = authenticated) -> dict:
        """Where the 3D view (viser, display only) is served."""
        if runtime.viewer is None:
            raise ApiError(404, "no_viewer", "the 3D view is not running (endoscan serve --no-viewer)")
        return {"url": runtime.viewer.url}

    return router
