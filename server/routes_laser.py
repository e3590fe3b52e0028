"""The laser: a target on a scan's mosaic, the move that brings the fibre over it, arm, fire, disarm. Each is
refused with the engine's reason when its state does not allow it; firing also needs a role that may fire."""

from __future__ import annotations

from enum import Enum

from fastapi import APIRouter, Depends, Request

from server.api_models import LaserTarget
from server.api_responses import COMMAND_ERRORS, CommandAccepted
from server.auth import Principal
from server.guard import ApiError, CommandGuard, source_of


class LaserAction(str, Enum):
    move = "move"
    arm = "arm"
    fire = "fire"
    disarm = "disarm"


def build_router(guard: CommandGuard) -> APIRouter:
    runtime = guard.runtime
    router = APIRouter(prefix="/api/laser", tags=["laser"], responses=COMMAND_ERRORS)
    authenticated = Depends(guard.principal)

    @router.post("/target", response_model=CommandAccepted)
    def set_target(request: Request, body: LaserTarget, principal: Principal = authenticated) -> dict:
        """Aim at a point of the latest scan's mosaic (mosaic frame, um) where it holds imaged tissue (422
        target_not_imaged elsewhere: off the mosaic or in a hole of it)."""

        def act():
            latest = runtime.engine.current_scan
            if body.scan_id is not None and (latest is None or latest.scan_id != body.scan_id):
                raise ApiError(
                    409,
                    "not_latest_scan",
                    f"the laser aims on the latest scan's mosaic "
                    f"({'none yet' if latest is None else f'scan {latest.scan_id}'}), not scan "
                    f"{body.scan_id}: re-scan the area to aim there",
                )
            out_of_reach = runtime.engine.laser_reach_error(body.x_um, body.y_um)
            if out_of_reach is not None:
                raise ApiError(422, "target_out_of_reach", out_of_reach, field="x_um, y_um")
            not_imaged = runtime.engine.unimaged_target_error(body.x_um, body.y_um)
            if not_imaged is not None:
                raise ApiError(422, "target_not_imaged", not_imaged, field="x_um, y_um")
            return runtime.engine.set_target(body.x_um, body.y_um, source=source_of(principal))

        return guard.run(request, principal, body.model_dump(), act)

    @router.post("/{action}", response_model=CommandAccepted)
    def laser(request: Request, action: LaserAction, principal: Principal = authenticated) -> dict:
        """move (bring the fibre over the target), arm, fire (one super pulse), disarm."""
        engine = runtime.engine
        method = {
            LaserAction.move: engine.move_to_target,
            LaserAction.arm: engine.arm_laser,
            LaserAction.fire: engine.fire_laser,
            LaserAction.disarm: engine.disarm_laser,
        }[action]
        return guard.run(
            request, principal, None, lambda: method(source=source_of(principal)), needs_fire=action is LaserAction.fire
        )

    return router
