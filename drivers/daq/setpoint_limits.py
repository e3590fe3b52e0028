"""The last check on every analog setpoint before it reaches a motor controller.

Kept apart from the driver so the rule is one piece of code that runs (and is tested) without a DAQ present.
"""

from __future__ import annotations

import math

from engine.config import ActuatorConfig


def output_limit_v(actuator: ActuatorConfig) -> float:
    """The largest magnitude any analog output may carry: the hard clamp, never beyond the controllers' input span."""
    return min(actuator.v_limit_v, actuator.voltage_range_v / 2.0)


def limit_setpoints_v(v1_v: float, v2_v: float, limit_v: float) -> tuple[float, float]:
    """Both setpoints clamped to +-limit_v; a non-finite value is refused rather than clamped, since it means the
    control computation is broken and no voltage derived from it is safe."""
    if not (math.isfinite(v1_v) and math.isfinite(v2_v)):
        raise ValueError(f"analog output refused a non-finite voltage ({v1_v}, {v2_v})")
    return min(max(v1_v, -limit_v), limit_v), min(max(v2_v, -limit_v), limit_v)
