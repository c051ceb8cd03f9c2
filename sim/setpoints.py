"""Offboard setpoints as PX4's mavlink receiver accepts them, or the reason they are refused.

A refused setpoint is never integrated and does not refresh the offboard-loss timer (PX4 drops it before
it reaches the offboard control mode). Pure functions of the message fields: no clock, no state.
Frames: MAVLink local NED (the autopilot's own local frame) and body FRD.
"""

from __future__ import annotations

import math
from typing import NamedTuple

NAN = float("nan")

# SET_ATTITUDE_TARGET type_mask bits.
ATT_IGNORE_ROLL_RATE = 1
ATT_IGNORE_PITCH_RATE = 2
ATT_IGNORE_YAW_RATE = 4
ATT_IGNORE_THRUST = 64
ATT_IGNORE_ATTITUDE = 128
_ATT_IGNORE_RATES = ATT_IGNORE_ROLL_RATE | ATT_IGNORE_PITCH_RATE | ATT_IGNORE_YAW_RATE

# SET_POSITION_TARGET_LOCAL_NED type_mask bits.
POS_IGNORE = (1, 2, 4)
VEL_IGNORE = (8, 16, 32)
ACC_IGNORE = (64, 128, 256)
FORCE_SETPOINT = 512
YAW_IGNORE = 1024
YAW_RATE_IGNORE = 2048

FRAME_LOCAL_NED = 1
FRAME_BODY_NED = 8

# Plausibility bounds: beyond these a setpoint is a bug in the sender, not a command.
Q_NORM_TOLERANCE = 0.1
BODY_RATE_MAX_RAD_S = 20.0
POSITION_MAX_M = 1.0e4
VELOCITY_MAX_M_S = 50.0
ACCEL_MAX_M_S2 = 50.0


class SetpointRejected(ValueError):
    """The setpoint is malformed or out of range; the message says which field."""


class AttitudeSetpoint(NamedTuple):
    """One accepted SET_ATTITUDE_TARGET. The setpoints are NamedTuples, immutable like frozen dataclasses: one is
    built per received setpoint, and a frozen dataclass's __init__ costs ~4x as much."""

    q: tuple[float, float, float, float] | None  # body FRD -> NED, w first, unit; None = rates only
    thrust: float | None  # normalised collective [0, 1]; None = keep the previous one
    body_rates: tuple[float, float, float] | None  # FRD rad/s; None = from the attitude loop


class LocalSetpoint(NamedTuple):
    frame: int  # FRAME_LOCAL_NED or FRAME_BODY_NED (x, y rotated by the current heading)
    pos: tuple[float, float, float]  # m, NaN = not controlled
    vel: tuple[float, float, float]  # m/s, NaN = not controlled
    acc: tuple[float, float, float]  # m/s^2 kinematic (no gravity), NaN = none
    yaw: float  # rad from north towards east, NaN = hold
    yaw_rate: float  # rad/s, NaN = none


_NUMBER = (float, int)


def _finite(x: float) -> bool:
    return isinstance(x, _NUMBER) and math.isfinite(x)


def parse_attitude_target(type_mask: int, q, body_rates, thrust) -> AttitudeSetpoint:
    # Runs for every setpoint (100 Hz): the checks are written out rather than generator expressions,
    # in the same order, so the same message is refused with the same reason.
    out_q = None
    if not type_mask & ATT_IGNORE_ATTITUDE:
        if len(q) != 4:
            raise SetpointRejected("q: not finite")
        q0, q1, q2, q3 = q
        if not (_finite(q0) and _finite(q1) and _finite(q2) and _finite(q3)):
            raise SetpointRejected("q: not finite")
        n = math.sqrt(sum((q0 * q0, q1 * q1, q2 * q2, q3 * q3)))
        if abs(n - 1.0) > Q_NORM_TOLERANCE:
            raise SetpointRejected(f"q: norm {n:.3f} is not 1")
        out_q = (float(q0) / n, float(q1) / n, float(q2) / n, float(q3) / n)
    rates = None
    if out_q is None or type_mask & _ATT_IGNORE_RATES != _ATT_IGNORE_RATES:
        r0, r1, r2 = body_rates
        vals = []
        for bit, r in ((ATT_IGNORE_ROLL_RATE, r0), (ATT_IGNORE_PITCH_RATE, r1), (ATT_IGNORE_YAW_RATE, r2)):
            if type_mask & bit:
                vals.append(0.0)
                continue
            if not _finite(r) or abs(r) > BODY_RATE_MAX_RAD_S:
                raise SetpointRejected(f"body rate {r!r} out of range")
            vals.append(float(r))
        rates = tuple(vals)
    out_thrust = None
    if not type_mask & ATT_IGNORE_THRUST:
        if not _finite(thrust) or not 0.0 <= thrust <= 1.0:
            raise SetpointRejected(f"thrust {thrust!r} outside [0, 1]")
        out_thrust = float(thrust)
    if out_q is None and rates is None:
        raise SetpointRejected("type_mask ignores attitude and rates")
    return AttitudeSetpoint(out_q, out_thrust, rates)


def _group(type_mask, bits, values, bound, name):
    out = []
    for bit, v in zip(bits, values, strict=True):
        if type_mask & bit:
            out.append(NAN)
            continue
        if not _finite(v) or abs(v) > bound:
            raise SetpointRejected(f"{name} {v!r} out of range")
        out.append(float(v))
    return tuple(out)


def parse_local_target(frame: int, type_mask: int, pos, vel, acc, yaw, yaw_rate) -> LocalSetpoint:
    if type_mask & FORCE_SETPOINT:
        raise SetpointRejected("force setpoints are not supported")
    if frame not in (FRAME_LOCAL_NED, FRAME_BODY_NED):
        raise SetpointRejected(f"coordinate_frame {frame} not supported")
    p = _group(type_mask, POS_IGNORE, pos, POSITION_MAX_M, "position")
    v = _group(type_mask, VEL_IGNORE, vel, VELOCITY_MAX_M_S, "velocity")
    a = _group(type_mask, ACC_IGNORE, acc, ACCEL_MAX_M_S2, "acceleration")
    for x in p + v + a:  # a loop, not all(...): a generator closed early costs a GeneratorExit per setpoint
        if x == x:  # one component set (not NaN) is enough
            break
    else:
        raise SetpointRejected("type_mask ignores position, velocity and acceleration")
    y = NAN
    if not type_mask & YAW_IGNORE:
        if not _finite(yaw) or abs(yaw) > 4.0 * math.pi:
            raise SetpointRejected(f"yaw {yaw!r} out of range")
        y = float(yaw)
    yr = NAN
    if not type_mask & YAW_RATE_IGNORE:
        if not _finite(yaw_rate) or abs(yaw_rate) > BODY_RATE_MAX_RAD_S:
            raise SetpointRejected(f"yaw_rate {yaw_rate!r} out of range")
        yr = float(yaw_rate)
    return LocalSetpoint(frame, p, v, a, y, yr)
