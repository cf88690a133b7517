"""Global setpoints into the local frame: ``localise_target``.

ArduPilot sends its setpoints as POSITION_TARGET_GLOBAL_INT (``GlobalPositionTarget``): the
forecaster works in the local NED frame of the estimate, so a global target is mapped through
the geodetic origin the estimator's GPS positions use (``EstimatorState.origin``), which puts
both in one frame (docs/architecture.md §6).

Altitude frames: ``msl`` maps exactly (down = alt0 - alt). ``relative`` (above home) takes home
to be at the origin's altitude: ArduPilot sets its EKF origin when it sets home, and the two
differ by the barometer's drift since (0.3 m in a real ArduCopter 4.1 log); the vertical error of
the forecast is that offset at most. ``terrain`` needs a terrain model the twin does not have:
the vertical component is taken as not controlled (NaN).
"""

from __future__ import annotations

import math

from twin.geodesy import geodetic_to_ned
from twin.messages import ALT_MSL, ALT_RELATIVE, GlobalPositionTarget, PositionTarget


def localise_target(
    target: GlobalPositionTarget, origin: tuple[float, float, float] | None
) -> PositionTarget | None:
    """The local-NED setpoint (m, relative to ``origin`` = (lat deg, lon deg, alt m MSL)) of a
    global target; None when there is no origin yet. Velocity, acceleration, yaw and yaw rate
    are NED already and pass unchanged; absent parts stay NaN."""
    if origin is None:
        return None
    alt0 = origin[2]
    north = east = math.nan
    if math.isfinite(target.lat_deg) and math.isfinite(target.lon_deg):
        ned = geodetic_to_ned(target.lat_deg, target.lon_deg, alt0, origin)
        north, east = float(ned[0]), float(ned[1])
    down = math.nan
    if math.isfinite(target.alt_m):
        if target.alt_frame == ALT_MSL:
            down = alt0 - target.alt_m
        elif target.alt_frame == ALT_RELATIVE:
            down = -target.alt_m
    return PositionTarget(
        target.t_ns,
        (north, east, down),
        target.yaw_rad,
        target.vel_ned_mps,
        target.acc_ned_mps2,
        target.yaw_rate_rps,
    )


__all__ = ["localise_target"]
